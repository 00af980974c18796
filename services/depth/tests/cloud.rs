//! Point-cloud tests: a hand-computed LIDAR point, field-of-view and box cropping, and the stereo
//! back-projection against the calibration's own projection, on a real KITTI calibration.

use prop3d_depth::cloud::{CloudConfig, LidarProjector, StereoProjector};
use prop3d_geometry::Calibration;

/// A KITTI-like calibration with exactly representable numbers: fx = fy = 700, principal point
/// (600, 180), baseline 0.5 m, Velodyne axes (x fwd, y left, z up) -> camera (x right, y down, z fwd)
/// with translation (0.25, -0.5, 0.125), R0_rect = identity.
fn calib() -> Calibration {
    let p2 = [
        700.0, 0.0, 600.0, 0.0, 0.0, 700.0, 180.0, 0.0, 0.0, 0.0, 1.0, 0.0,
    ];
    let p3 = [
        700.0, 0.0, 600.0, -350.0, 0.0, 700.0, 180.0, 0.0, 0.0, 0.0, 1.0, 0.0,
    ];
    let r0 = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];
    let tr = [
        0.0, -1.0, 0.0, 0.25, 0.0, 0.0, -1.0, -0.5, 1.0, 0.0, 0.0, 0.125,
    ];
    Calibration::from_arrays(&p2, &p3, &r0, &tr).expect("calibration")
}

#[test]
fn lidar_transform_maps_a_hand_computed_point_exactly() {
    let proj = LidarProjector::new(&calib());
    // Velodyne (10, 2, -1): camera x = -y + 0.25 = -1.75, y = -z - 0.5 = 0.5, z = x + 0.125 = 10.125.
    assert_eq!(proj.to_rect([10.0, 2.0, -1.0]), [-1.75, 0.5, 10.125]);

    let scan = [
        [10.0, 2.0, -1.0, 0.5], // in view: u = 600 + 700 * -1.75 / 10.125 = 479, v = 214.6
        [-10.0, 0.0, 0.0, 0.1], // behind the camera
        [10.0, 30.0, 0.0, 0.2], // far left: u < 0
        [100.0, 0.0, 0.0, 0.3], // beyond max depth 80 m
        [10.0, 0.0, -5.0, 0.4], // 4.5 m below the camera: below max_y
    ];
    let mut out = [[0f32; 4]; 5];
    let n = proj.project(&scan, 1242, 375, &CloudConfig::default(), &mut out);
    assert_eq!(n, 1);
    assert_eq!(out[0], [-1.75, 0.5, 10.125, 0.5]);
    // The output is bounded by the caller's buffer.
    let n = proj.project(&scan[..1], 1242, 375, &CloudConfig::default(), &mut []);
    assert_eq!(n, 0);
}

#[test]
fn stereo_points_project_back_to_their_pixels() {
    let c = calib();
    let proj = StereoProjector::new(&c);
    assert!((proj.fb - 350.0).abs() < 1e-3, "fx * b = {}", proj.fb);
    let (w, h) = (64usize, 40usize);
    // A fronto-parallel plane at z = 10 m: disparity 35 px everywhere, one invalid pixel.
    let mut disp = vec![35.0f32; w * h];
    disp[5] = -1.0;
    let gray = vec![255u8; w * h];
    let mut out = vec![[0f32; 4]; w * h];
    let n = proj.project(&disp, w, Some(&gray), &CloudConfig::default(), &mut out);
    assert_eq!(n, w * h - 1);
    for (i, p) in out[..n].iter().enumerate() {
        let idx = if i < 5 { i } else { i + 1 };
        let (u, v) = ((idx % w) as f64, (idx / w) as f64);
        assert!((p[2] - 10.0).abs() < 1e-4, "depth {}", p[2]);
        let (pu, pv, _) = c.rect_to_image([p[0].into(), p[1].into(), p[2].into()]);
        assert!(
            (pu - u).abs() < 1e-3 && (pv - v).abs() < 1e-3,
            "({u},{v}) -> ({pu},{pv})"
        );
        assert_eq!(p[3], 1.0);
    }
    // Subsampling keeps every 4th pixel in x and y; cropping by depth drops everything.
    let cfg = CloudConfig {
        subsample: 4,
        ..CloudConfig::default()
    };
    let n = proj.project(&disp, w, None, &cfg, &mut out);
    assert_eq!(
        n,
        (w / 4) * (h / 4),
        "pixel 5 (invalid) is off the subsampling grid"
    );
    let cfg = CloudConfig {
        max_depth_m: 5.0,
        ..CloudConfig::default()
    };
    assert_eq!(proj.project(&disp, w, None, &cfg, &mut out), 0);
}

#[test]
fn stereo_back_projection_agrees_with_the_calibration_on_real_kitti() {
    let Some(root) = prop3d_kitti::kitti_root() else {
        eprintln!("skipping: shared/data/kitti not found");
        return;
    };
    let c = prop3d_kitti::read_object_calib(&root.join("object/training/calib/000107.txt"))
        .expect("calib");
    let proj = StereoProjector::new(&c);
    for &(u, v, d) in &[(0.0, 0.0, 1.0), (620.5, 187.25, 40.0), (1241.0, 374.0, 3.5)] {
        let p = proj.point(u as f32, v as f32, d as f32);
        let q = c.disparity_to_rect(u, v, d).expect("valid disparity");
        for i in 0..3 {
            assert!(
                (f64::from(p[i]) - q[i]).abs() < 1e-3 * q[2].abs().max(1.0),
                "{p:?} vs {q:?}"
            );
        }
    }
}
