//! The bags that third-party writers made (`scripts/make-mcap-fixture`: rosbags and mcap-ros2-support),
//! read back frame by frame and checked against the KITTI files they came from.

use std::path::{Path, PathBuf};

use prop3d_rosbag::{Encoding, Replay, ReplayConfig};

fn data(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data")
        .join(name)
}

/// KITTI's 2011_09_26 calibration (deploy/sample/kitti/object/training/calib/000107.txt).
const P2: [f64; 12] = [
    721.5377,
    0.0,
    609.5593,
    44.85728,
    0.0,
    721.5377,
    172.854,
    0.2163791,
    0.0,
    0.0,
    1.0,
    0.002745884,
];
const P3_TX: f64 = -339.5242;
const R0_RECT: [f64; 9] = [
    0.9999239,
    0.00983776,
    -0.007445048,
    -0.009869795,
    0.9999421,
    -0.004278459,
    0.007402527,
    0.004351614,
    0.9999631,
];
const TR_VELO_TO_CAM: [f64; 12] = [
    7.533745e-03,
    -9.999714e-01,
    -6.166020e-04,
    -4.069766e-03,
    1.480249e-02,
    7.280733e-04,
    -9.998902e-01,
    -7.631618e-02,
    9.998621e-01,
    7.523790e-03,
    1.480755e-02,
    -2.717806e-01,
];
/// Points of each sweep inside the left camera's view, as the script printed them (frame 1 has 3 NaN).
const POINTS: [usize; 3] = [17835, 17167, 19118];
const T0_NS: u64 = 1_317_049_200_000_000_000;

fn all_streams() -> ReplayConfig {
    ReplayConfig {
        lidar: true,
        ..ReplayConfig::default()
    }
}

#[test]
fn the_rosbags_kitti_bag_gives_three_calibrated_stereo_lidar_frames() {
    // The bag directory (metadata.yaml) and its .mcap file alone read the same.
    for path in [
        data("kitti_stereo_lidar"),
        data("kitti_stereo_lidar/kitti_stereo_lidar.mcap"),
    ] {
        let mut r = Replay::open(&path, all_streams()).expect("open");
        let mut n = 0;
        while let Some(f) = r.next_frame().expect("frame") {
            let i = f.index as usize;
            assert_eq!(i, n);
            n += 1;
            assert_eq!(f.stamp_ns, T0_NS + (i as u64 + 1) * 100_000_000);
            let (l, rt) = (f.left.expect("left"), f.right.expect("right"));
            assert_eq!(
                (l.width, l.height, l.encoding),
                (1242, 375, Encoding::Mono8)
            );
            assert_eq!(
                (rt.width, rt.height, rt.encoding),
                (1242, 375, Encoding::Mono8)
            );
            // Pairing: frame 1's right image came first and 0.5 ms late; it is still its partner.
            let dt = rt.header.stamp.ns() - l.header.stamp.ns();
            assert_eq!(dt, if i == 1 { 500_000 } else { 0 });
            let c = f.calib;
            assert_eq!(c.stereo.p_left, P2);
            assert_eq!(c.stereo.p_right[3], P3_TX);
            assert_eq!(c.stereo.r_left, R0_RECT);
            assert_eq!(c.stereo.principal_point(), (609.5593, 172.854));
            assert!((c.stereo.baseline() - (44.85728 + 339.5242) / 721.5377).abs() < 1e-12);
            // Through a quaternion of the orthonormalised rotation: KITTI's matrix within 1e-3.
            for (a, b) in c.lidar_to_camera.iter().zip(TR_VELO_TO_CAM) {
                assert!((a - b).abs() < 1e-3, "{:?}", c.lidar_to_camera);
            }
            let cloud = f.cloud.expect("cloud");
            assert_eq!(cloud.header.frame_id, "velodyne");
            assert_eq!(cloud.len(), POINTS[i]);
            let nan = if i == 1 { 3 } else { 0 };
            assert_eq!(f.finite_points(), POINTS[i] - nan);
        }
        assert_eq!(n, 3, "{}", path.display());
        let s = r.stats();
        assert_eq!((s.frames, s.unmatched, s.rejected), (3, [0; 3], 0));
        assert_eq!(s.non_finite_points, 3);
    }
}

#[test]
fn the_bags_pixels_are_the_sample_pngs_grey_levels() {
    let sample = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../deploy/sample/kitti/object/training/image_2/000107.png");
    let png = image::open(&sample).expect("png").to_rgb8();
    let mut r = Replay::open(&data("kitti_stereo_lidar"), ReplayConfig::default()).expect("open");
    let f = r.next_frame().expect("frame").expect("first frame");
    let left = f.left.expect("left");
    let mut grey = vec![0u8; left.out_len()];
    left.convert_into(&mut grey);
    let mut worst = 0i32;
    for (px, g) in png.pixels().zip(&grey) {
        let [r, g8, b] = px.0.map(i32::from);
        // ITU-R 601 luma, as Pillow's convert("L") computes it.
        let l = (r * 299 + g8 * 587 + b * 114 + 500) / 1000;
        worst = worst.max((l - i32::from(*g)).abs());
    }
    assert!(worst <= 1, "grey levels differ by up to {worst}");
    assert!(f.cloud.is_none(), "a stereo replay reads no cloud");
}

#[test]
fn a_lidar_replay_pairs_each_sweep_with_the_left_image_only() {
    let cfg = ReplayConfig {
        right: false,
        lidar: true,
        ..ReplayConfig::default()
    };
    let mut r = Replay::open(&data("kitti_stereo_lidar"), cfg).expect("open");
    let mut n = 0;
    while let Some(f) = r.next_frame().expect("frame") {
        assert!(f.right.is_none() && f.left.is_some());
        assert_eq!(f.cloud.expect("cloud").len(), POINTS[n]);
        // Monocular: the right projection is the left one.
        assert_eq!(f.calib.stereo.p_right, P2);
        n += 1;
    }
    assert_eq!(n, 3);
    // The sweep alone, when no image is wanted.
    let cfg = ReplayConfig {
        left: false,
        right: false,
        lidar: true,
        ..ReplayConfig::default()
    };
    let mut r = Replay::open(&data("kitti_stereo_lidar"), cfg).expect("open");
    let mut stamps = Vec::new();
    while let Some(f) = r.next_frame().expect("frame") {
        assert!(f.left.is_none());
        stamps.push(f.stamp_ns);
    }
    assert_eq!(stamps.len(), 3);
    assert_eq!(stamps[0], T0_NS + 90_000_000, "a sweep's own stamp");
}

#[test]
fn a_split_bag_is_read_in_order_with_unmatched_images_dropped_and_counted() {
    let mut r = Replay::open(&data("split_bag"), all_streams()).expect("open");
    assert_eq!(r.files().len(), 2);
    let mut frames = Vec::new();
    while let Some(f) = r.next_frame().expect("frame") {
        let (l, rt) = (f.left.expect("left"), f.right.expect("right"));
        // Frame number from the stamp (the script numbers frames 0..4 at 10 Hz).
        let fr = ((f.stamp_ns - T0_NS) / 100_000_000 - 1) as usize;
        for img in [l, rt] {
            assert_eq!((img.width, img.height), (64, 48));
            assert_eq!(img.step, 64 * 3 + 4, "rows are padded");
            let mut rgb = vec![0u8; img.out_len()];
            img.convert_into(&mut rgb);
            for (k, px) in rgb.chunks_exact(3).enumerate() {
                let (x, y) = (k % 64, k / 64);
                assert_eq!(px, [x as u8, y as u8, ((x + y + fr) % 256) as u8]);
            }
        }
        assert_eq!(
            rt.encoding,
            if fr == 1 {
                Encoding::Bgr8
            } else {
                Encoding::Rgb8
            }
        );
        let c = f.calib;
        assert_eq!(c.stereo.baseline(), 0.5);
        // /tf_static holds camera -> lidar (lidar 1 m along the camera's x): inverted here.
        assert_eq!(
            c.lidar_to_camera,
            [1.0, 0.0, 0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0]
        );
        let cloud = f.cloud.expect("cloud");
        let pts: Vec<[f32; 4]> = cloud.finite_points().collect();
        assert_eq!(pts.len(), 4, "one NaN point of five dropped");
        assert_eq!(pts[0], [1.0, 2.0, 10.0 + fr as f32, 0.5]);
        frames.push(fr);
    }
    assert_eq!(frames, [0, 1, 3, 4], "frame 2 has no right image");
    let s = r.stats();
    assert_eq!(s.unmatched, [1, 0, 1], "frame 2's left image and its sweep");
    assert_eq!(s.non_finite_points, 4);
    // A rewind replays the same frames, numbered from 0 again.
    r.rewind().expect("rewind");
    let f = r.next_frame().expect("frame").expect("again");
    assert_eq!(f.index, 0);
}
