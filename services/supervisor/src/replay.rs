//! `prop3d run --replay BAG`: the effective config of a ROS 2 bag replay. The source reads the bag
//! (`[source] layout = "mcap"`); the ground and proposal stages get the image size of the bag's left
//! camera info, which they otherwise take as KITTI's 1242 x 375 (the proposal stage projects LIDAR boxes
//! into it).

use std::path::Path;

use anyhow::Context;

/// Sets `[source]` dataset and layout, and `[ground]` / `[proposals]` image_width and image_height.
pub fn apply(
    bag: &Path,
    dataset: &toml::Value,
    source: &mut toml::Table,
    ground: &mut toml::Table,
    proposals: &mut toml::Table,
) -> anyhow::Result<()> {
    source.insert("dataset".into(), dataset.clone());
    source.insert("layout".into(), toml::Value::String("mcap".into()));
    let topic = source
        .get("mcap")
        .and_then(|m| m.get("left_info"))
        .and_then(toml::Value::as_str)
        .map_or_else(
            || prop3d_rosbag::Topics::default().left_info,
            str::to_string,
        );
    let info = prop3d_rosbag::replay::first_camera_info(bag, &topic, 256 << 20)
        .with_context(|| format!("--replay {}: reading its camera info", bag.display()))?;
    match info {
        Some(i) => {
            for t in [ground, proposals] {
                t.insert(
                    "image_width".into(),
                    toml::Value::Integer(i64::from(i.width)),
                );
                t.insert(
                    "image_height".into(),
                    toml::Value::Integer(i64::from(i.height)),
                );
            }
        }
        None => tracing::warn!(
            bag = %bag.display(),
            topic,
            "no camera info in the bag: the stages keep their configured image size"
        ),
    }
    Ok(())
}
