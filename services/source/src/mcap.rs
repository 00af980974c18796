//! The `mcap` layout: a ROS 2 bag (a `.mcap` file or a `ros2 bag record` directory) replayed as the
//! vehicle recorded it, through `prop3d_rosbag::Replay` (stereo pairs matched by header stamp, a sweep
//! matched to the left image, the calibration from the camera infos and the LIDAR -> camera transform).
//!
//! A frame's images are converted (grey stays grey, BGR becomes RGB, row padding goes) and its finite
//! points copied straight into the loaned shared memory, as the KITTI layouts decode PNGs there. A frame
//! is numbered by its place in the bag (`sample_id` 0, 1, ...), so result files are `000000.txt`, ...

use std::path::PathBuf;

use prop3d_config::{ConfigFile, InputMode};
use prop3d_frames::Calib;
use prop3d_rosbag::{Replay, ReplayConfig, ReplayError, Topics};

/// `[source.mcap]`: topics, matching and limits of a bag replay.
#[derive(Debug, Clone, PartialEq, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct McapSection {
    /// `sensor_msgs/msg/Image`, rectified.
    pub left_image: String,
    pub right_image: String,
    /// `sensor_msgs/msg/CameraInfo` of the rectified images (P, R).
    pub left_info: String,
    pub right_info: String,
    /// `sensor_msgs/msg/PointCloud2`.
    pub lidar: String,
    /// `tf2_msgs/msg/TFMessage` or `geometry_msgs/msg/TransformStamped` with LIDAR -> camera.
    pub transform: String,
    /// `prop3d_msgs/msg/Calibration` (in prop3d's recordings): the exact calibration, used when present.
    pub calibration: String,
    /// LIDAR -> left camera as a row-major 4x4 (16 numbers), instead of the bag's transform.
    pub lidar_to_camera: Option<Vec<f64>>,
    /// Largest stamp difference within a stereo pair.
    pub stereo_tolerance_ms: f64,
    /// Largest stamp difference between the left image and its sweep.
    pub lidar_tolerance_ms: f64,
}

impl Default for McapSection {
    fn default() -> Self {
        let t = Topics::default();
        let r = ReplayConfig::default();
        Self {
            left_image: t.left,
            right_image: t.right,
            left_info: t.left_info,
            right_info: t.right_info,
            lidar: t.lidar,
            transform: t.transform,
            calibration: t.calibration,
            lidar_to_camera: None,
            stereo_tolerance_ms: r.stereo_tolerance_ns as f64 / 1e6,
            lidar_tolerance_ms: r.lidar_tolerance_ns as f64 / 1e6,
        }
    }
}

impl McapSection {
    /// Checks the values; an error names the key.
    pub fn check(&self, file: &ConfigFile) -> anyhow::Result<()> {
        let bad = |key: &str, why: String| -> anyhow::Error {
            file.bad_value("source.mcap", key, why).into()
        };
        for (key, v) in [
            ("stereo_tolerance_ms", self.stereo_tolerance_ms),
            ("lidar_tolerance_ms", self.lidar_tolerance_ms),
        ] {
            if !(v.is_finite() && (0.0..10_000.0).contains(&v)) {
                return Err(bad(key, format!("{v}: expected milliseconds >= 0")));
            }
        }
        if let Some(m) = &self.lidar_to_camera {
            let rigid_bottom = m.len() == 16 && m[12..] == [0.0, 0.0, 0.0, 1.0];
            if !rigid_bottom || m.iter().any(|v| !v.is_finite()) {
                return Err(bad(
                    "lidar_to_camera",
                    "expected 16 finite numbers, a row-major 4x4 ending in 0, 0, 0, 1".into(),
                ));
            }
        }
        Ok(())
    }

    /// The replay of `mode`: stereo needs both images, LIDAR the sweep (and the left image when
    /// `left_image` is set: the scoring stage needs it), hybrid all three.
    /// Images and sweeps larger than `limits` are refused from their message headers, before anything
    /// is copied or loaned.
    pub fn replay_config(
        &self,
        mode: InputMode,
        left_image: bool,
        limits: prop3d_rosbag::Limits,
    ) -> ReplayConfig {
        let lidar_to_camera = self
            .lidar_to_camera
            .as_ref()
            .map(|m| std::array::from_fn(|i| m[i]));
        let ms = |v: f64| (v * 1e6) as u64;
        ReplayConfig {
            topics: Topics {
                left: self.left_image.clone(),
                right: self.right_image.clone(),
                left_info: self.left_info.clone(),
                right_info: self.right_info.clone(),
                lidar: self.lidar.clone(),
                transform: self.transform.clone(),
                calibration: self.calibration.clone(),
            },
            left: mode != InputMode::Lidar || left_image,
            right: mode != InputMode::Lidar,
            lidar: mode != InputMode::Stereo,
            stereo_tolerance_ns: ms(self.stereo_tolerance_ms),
            lidar_tolerance_ns: ms(self.lidar_tolerance_ms),
            limits,
            lidar_to_camera,
            ..ReplayConfig::default()
        }
    }
}

/// What advancing the bag gave.
#[derive(Debug)]
pub enum Next {
    /// A frame is ready in [`Replay::current`].
    Frame,
    /// A message of the next frame was refused: that frame is lost (reported rejected).
    Rejected(ReplayError),
    /// The end of the bag (or a fatal error, already logged).
    End,
}

/// A bag being replayed.
#[derive(Debug)]
pub struct BagInput {
    pub path: PathBuf,
    pub replay: Replay,
    /// The stamp of the first frame handed out and when (`--rate bag`).
    pub pace: Option<(u64, u64)>,
}

impl BagInput {
    pub fn open(
        path: PathBuf,
        section: &McapSection,
        mode: InputMode,
        left_image: bool,
        limits: prop3d_rosbag::Limits,
    ) -> anyhow::Result<Self> {
        let replay = Replay::open(&path, section.replay_config(mode, left_image, limits))
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        Ok(Self {
            path,
            replay,
            pace: None,
        })
    }

    /// Reads up to the next frame; at the end of the bag starts again when `looping`.
    pub fn advance(&mut self, looping: bool) -> Next {
        let mut rewound = false;
        loop {
            let failed = match self.replay.next_frame() {
                Ok(Some(_)) => return Next::Frame,
                Ok(None) => None,
                Err(e) => Some(e),
            };
            match failed {
                None if looping && !rewound && self.replay.stats().frames > 0 => {
                    rewound = true;
                    if let Err(e) = self.replay.rewind() {
                        tracing::error!(bag = %self.path.display(), "cannot replay the bag again: {e}");
                        return Next::End;
                    }
                    self.pace = None;
                }
                None => return Next::End,
                Some(e) if e.is_fatal() => {
                    // Data is lost: the rest of the bag cannot be read (a truncated or corrupt file).
                    tracing::error!(bag = %self.path.display(), "replay ends: {e}");
                    return Next::End;
                }
                Some(e) => return Next::Rejected(e),
            }
        }
    }

    /// Skips `n` frames (a restarted source continuing where its predecessor stopped).
    pub fn skip(&mut self, n: u64, looping: bool) {
        for _ in 0..n {
            if matches!(self.advance(looping), Next::End) {
                return;
            }
        }
    }

    /// `--rate bag`: how long to wait before the current frame, to keep the bag's own pace.
    pub fn wait_ns(&mut self, now_ns: u64) -> u64 {
        let Some(f) = self.replay.current() else {
            return 0;
        };
        match self.pace {
            None => {
                self.pace = Some((f.stamp_ns, now_ns));
                0
            }
            Some((stamp0, wall0)) => {
                let due = wall0 + f.stamp_ns.saturating_sub(stamp0);
                due.saturating_sub(now_ns)
            }
        }
    }
}

/// `[source] max_width`, `max_height` and `max_lidar_points` (within the wire's limits) as the bag
/// reader's limits: the same bounds as for KITTI files, checked from each message's header.
pub fn limits(cfg: &crate::SourceConfig) -> prop3d_rosbag::Limits {
    prop3d_rosbag::Limits {
        max_width: cfg.max_width.min(prop3d_frames::MAX_IMAGE_SIDE),
        max_height: cfg.max_height.min(prop3d_frames::MAX_IMAGE_SIDE),
        max_points: cfg.max_lidar_points.min(prop3d_frames::MAX_LIDAR_POINTS) as usize,
    }
}

/// The wire calibration of a bag frame: P2 / P3 the rectified projections, R0_rect the left
/// rectification, Tr_velo_to_cam the LIDAR -> camera transform.
pub fn wire_calib(c: &prop3d_rosbag::FrameCalib) -> Calib {
    Calib {
        p2: c.stereo.p_left,
        p3: c.stereo.p_right,
        r0_rect: c.stereo.r_left,
        tr_velo_to_cam: c.lidar_to_camera,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use prop3d_rosbag::Limits;
    use std::path::Path;

    fn file(text: &str) -> ConfigFile {
        ConfigFile::parse(Path::new("/cfg/p.toml"), text).expect("toml")
    }

    #[test]
    fn the_mode_picks_the_streams_a_frame_needs() {
        let s = McapSection::default();
        let c = s.replay_config(InputMode::Stereo, false, Limits::default());
        assert_eq!((c.left, c.right, c.lidar), (true, true, false));
        assert_eq!(c.topics.left, "/camera/left/image_rect");
        let c = s.replay_config(InputMode::Lidar, false, Limits::default());
        assert_eq!((c.left, c.right, c.lidar), (false, false, true));
        let c = s.replay_config(InputMode::Lidar, true, Limits::default());
        assert_eq!((c.left, c.right, c.lidar), (true, false, true));
        let c = s.replay_config(InputMode::Hybrid, false, Limits::default());
        assert_eq!((c.left, c.right, c.lidar), (true, true, true));
        assert_eq!(c.stereo_tolerance_ns, 10_000_000);
    }

    #[test]
    fn replay_overrides_dataset_and_layout_and_bad_values_name_their_key() {
        let f = file(
            "[source]\ndataset = \"kitti\"\nlayout = \"object\"\n[source.mcap]\nlidar = \"/velodyne_points\"\n",
        );
        let o = crate::Overrides {
            replay: Some("/bags/drive".into()),
            ..Default::default()
        };
        let (cfg, _) = crate::resolve_config(&f, &o).expect("config");
        assert_eq!(cfg.layout, crate::Layout::Mcap);
        assert_eq!(cfg.dataset, Path::new("/bags/drive"));
        assert_eq!(cfg.mcap.lidar, "/velodyne_points");
        let e = crate::resolve_config(&file("[source.mcap]\nlidar_to_camera = [1.0, 0.0]\n"), &o)
            .expect_err("4x4");
        assert!(format!("{e:#}").contains("lidar_to_camera"), "{e:#}");
        let e = crate::resolve_config(&file("[source]\nrate = \"bag\"\n"), &Default::default())
            .expect_err("bag pace of a KITTI folder");
        assert!(
            format!("{e:#}").contains("needs layout = \"mcap\""),
            "{e:#}"
        );
        let e =
            crate::resolve_config(&file("[source.mcap]\nleft = \"/x\"\n"), &o).expect_err("key");
        assert!(format!("{e:#}").contains("left"), "{e:#}");
    }
}
