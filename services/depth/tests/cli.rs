//! The offline commands on real KITTI files (skipped with a message when the data is absent).

use prop3d_depth::cli::{self, Args, Split};
use prop3d_depth::config::Mode;
use prop3d_depth::sgm::SgmConfig;

fn read_cloud(path: &std::path::Path) -> Vec<[f32; 4]> {
    let bytes = std::fs::read(path).expect("cloud file");
    assert_eq!(bytes.len() % 16, 0, "cloud is whole x y z i records");
    bytes
        .chunks_exact(16)
        .map(|r| {
            std::array::from_fn(|i| {
                f32::from_le_bytes([r[4 * i], r[4 * i + 1], r[4 * i + 2], r[4 * i + 3]])
            })
        })
        .collect()
}

#[test]
fn depth_command_writes_disparity_png_and_both_clouds() {
    let Some(root) = prop3d_kitti::kitti_root() else {
        eprintln!("skipping: shared/data/kitti not found");
        return;
    };
    let dir = root.join("object/training");
    let tmp = tempfile::tempdir().expect("tempdir");
    let args = Args {
        left: Some(dir.join("image_2/000107.png")),
        right: Some(dir.join("image_3/000107.png")),
        calib: dir.join("calib/000107.txt"),
        out: Some(tmp.path().join("disp.png")),
        cloud: Some(tmp.path().join("stereo.bin")),
        velodyne: Some(dir.join("velodyne/000107.bin")),
        lidar_cloud: Some(tmp.path().join("lidar.bin")),
        config: None,
        mode: None,
    };
    cli::run(&args).expect("prop3d depth");

    let disp =
        prop3d_kitti::read_disparity_png(&tmp.path().join("disp.png")).expect("disparity png");
    assert_eq!((disp.width, disp.height), (1242, 375));
    let valid = disp.data.iter().filter(|&&d| d > 0.0).count();
    assert!(
        valid as f64 > 0.9 * disp.data.len() as f64,
        "hole-filled map is dense: {valid}"
    );
    assert!(
        disp.data.iter().all(|&d| d <= 128.0),
        "disparities within the searched range"
    );

    let stereo = read_cloud(&tmp.path().join("stereo.bin"));
    let lidar = read_cloud(&tmp.path().join("lidar.bin"));
    assert!(stereo.len() > 100_000, "{} stereo points", stereo.len());
    let scan = prop3d_kitti::read_velodyne(&dir.join("velodyne/000107.bin")).expect("scan");
    // A full 360-degree sweep: the camera sees a fraction of it.
    assert!(
        lidar.len() > 5_000 && lidar.len() < scan.len() / 2,
        "{} of {}",
        lidar.len(),
        scan.len()
    );
    for p in stereo.iter().chain(&lidar) {
        assert!(
            p[2] >= 0.5 && p[2] <= 80.0 && p[1] >= -3.0 && p[1] <= 2.5,
            "cropped: {p:?}"
        );
    }
    // The two clouds describe the same road: their lowest points (the road, y down) agree within 0.5 m.
    let road = |c: &[[f32; 4]]| {
        let mut y: Vec<f32> = c.iter().filter(|p| p[2] < 20.0).map(|p| p[1]).collect();
        y.sort_by(f32::total_cmp);
        y[y.len() * 95 / 100]
    };
    assert!(
        (road(&stereo) - road(&lidar)).abs() < 0.5,
        "{} vs {}",
        road(&stereo),
        road(&lidar)
    );

    // LIDAR-only mode needs no images.
    let args = Args {
        left: None,
        right: None,
        out: None,
        cloud: Some(tmp.path().join("lidar_only.bin")),
        lidar_cloud: None,
        mode: Some(Mode::Lidar),
        ..args
    };
    cli::run(&args).expect("lidar mode");
    assert_eq!(
        read_cloud(&tmp.path().join("lidar_only.bin")).len(),
        lidar.len()
    );
}

#[test]
fn depth_command_names_a_missing_input() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let calib = tmp.path().join("calib.txt");
    std::fs::write(&calib, "P2: 1 2 3\n").expect("write");
    let args = Args {
        left: Some(tmp.path().join("nope.png")),
        right: Some(tmp.path().join("nope.png")),
        calib: calib.clone(),
        out: None,
        cloud: None,
        velodyne: None,
        lidar_cloud: None,
        config: None,
        mode: None,
    };
    let err = cli::run(&args).expect_err("bad calib");
    assert!(format!("{err:#}").contains("calib.txt"), "{err:#}");
}

#[test]
fn depth_eval_scores_a_real_frame() {
    let Some(root) = prop3d_kitti::kitti_root() else {
        eprintln!("skipping: shared/data/kitti not found");
        return;
    };
    let (rows, extra) =
        cli::evaluate(&root, &SgmConfig::default(), Split::Train, 1, false).expect("eval");
    assert_eq!((rows.len(), extra.len()), (1, 0));
    let c = &rows[0].counts;
    assert!(c.gt > 50_000, "ground-truth pixels: {}", c.gt);
    // A sanity bound far above the documented numbers; a broken matcher scores > 50 %.
    assert!(c.d1() < 20.0, "D1 {:.1} %", c.d1());
    assert!(rows[0].counts_nofill.density() < c.density());
}
