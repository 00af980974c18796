//! Writes one bag of every type prop3d's writer knows, from the rosbags-made KITTI fixture: its frames
//! (mono8 images, camera infos, sweeps, /tf_static) again, plus the ground-truth boxes of 000107 as
//! detections, markers (edges and cubes) and 2D image annotations, and a ground plane.
//! `scripts/check-mcap-roundtrip` decodes the result with third-party readers.
//!
//!   cargo run -p prop3d-rosbag --example write_sample -- OUT.mcap

use std::path::{Path, PathBuf};

use prop3d_rosbag::msgs::{CameraInfo, Header, Stamp, Transform};
use prop3d_rosbag::{
    BagWriter, Box2, Box3, Calibration, Compression, FrameLatency, MarkerStyle, MsgType, Replay,
    ReplayConfig,
};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let out: PathBuf = std::env::args_os()
        .nth(1)
        .ok_or("usage: write_sample OUT.mcap")?
        .into();
    let here = Path::new(env!("CARGO_MANIFEST_DIR"));
    let labels = std::fs::read_to_string(
        here.join("../../deploy/sample/kitti/object/training/label_2_partial/000107.txt"),
    )?;
    // KITTI label rows: class, trunc, occl, alpha, 2D box (4), h w l, x y z, ry.
    let rows: Vec<(String, Vec<f64>)> = labels
        .lines()
        .filter_map(|l| {
            let mut it = l.split_whitespace();
            let class = it.next()?.to_string();
            let v: Vec<f64> = it.filter_map(|x| x.parse().ok()).collect();
            (v.len() == 14).then_some((class, v))
        })
        .collect();

    let cfg = ReplayConfig {
        lidar: true,
        ..ReplayConfig::default()
    };
    let mut replay = Replay::open(&here.join("tests/data/kitti_stereo_lidar"), cfg)?;
    let mut w = BagWriter::create(&out, Compression::Zstd)?;
    let t_left = w.topic("/camera/left/image_rect", MsgType::Image)?;
    let t_right = w.topic("/camera/right/image_rect", MsgType::Image)?;
    let t_li = w.topic("/camera/left/camera_info", MsgType::CameraInfo)?;
    let t_ri = w.topic("/camera/right/camera_info", MsgType::CameraInfo)?;
    let t_pts = w.topic("/lidar/points", MsgType::PointCloud2)?;
    let t_tf = w.topic("/tf_static", MsgType::TfMessage)?;
    let t_det = w.topic("/prop3d/detections", MsgType::Detection3DArray)?;
    let t_mk = w.topic("/prop3d/markers", MsgType::MarkerArray)?;
    let t_cube = w.topic("/prop3d/markers_cubes", MsgType::MarkerArray)?;
    let t_ann = w.topic("/prop3d/annotations", MsgType::ImageAnnotations)?;
    let t_gp = w.topic("/prop3d/ground_plane", MsgType::GroundPlane)?;
    let t_cal = w.topic("/prop3d/calibration", MsgType::Calibration)?;
    let t_lat = w.topic("/prop3d/latency", MsgType::FrameLatency)?;
    let mut pixels = Vec::new();
    let mut points = Vec::new();
    let mut wrote_tf = false;
    while let Some(f) = replay.next_frame()? {
        let stamp = Stamp::from_ns(f.stamp_ns);
        let cam = Header {
            stamp,
            frame_id: "cam0",
        };
        let t = f.stamp_ns;
        if !wrote_tf {
            let tf = Transform::from_matrix(&f.calib.lidar_to_camera, "cam0", "velodyne", stamp);
            w.transforms(t_tf, t, &[tf])?;
            wrote_tf = true;
        }
        let s = f.calib.stereo;
        for (topic, p) in [(t_li, s.p_left), (t_ri, s.p_right)] {
            let info = CameraInfo {
                stamp,
                frame_id: "cam0".into(),
                width: f.calib.width,
                height: f.calib.height,
                r: s.r_left,
                p,
            };
            w.camera_info(topic, t, &info)?;
        }
        let exact = Calibration {
            stamp,
            p_left: s.p_left,
            p_right: s.p_right,
            r_rect: s.r_left,
            lidar_to_camera: f.calib.lidar_to_camera,
        };
        w.calibration(t_cal, t, &exact, "cam0")?;
        for (topic, img) in [(t_left, f.left), (t_right, f.right)] {
            let img = img.ok_or("a stereo frame")?;
            pixels.resize(img.out_len(), 0);
            img.convert_into(&mut pixels);
            w.image(topic, t, cam, img.width, img.height, img.encoding, &pixels)?;
        }
        if let Some(c) = f.cloud {
            points.clear();
            points.extend(c.finite_points());
            let h = Header {
                stamp,
                frame_id: "velodyne",
            };
            w.point_cloud(t_pts, t, h, &points)?;
        }
        if f.index == 0 {
            let b3: Vec<Box3<'_>> = rows
                .iter()
                .map(|(c, v)| {
                    Box3::from_kitti(c, 0.9, v[7], v[8], v[9], v[10], v[11], v[12], v[13])
                })
                .collect();
            let b2: Vec<Box2<'_>> = rows
                .iter()
                .map(|(c, v)| Box2 {
                    class_id: c,
                    score: 0.9,
                    left: v[3],
                    top: v[4],
                    right: v[5],
                    bottom: v[6],
                })
                .collect();
            w.detections(t_det, t, cam, &b3)?;
            w.markers(t_mk, t, cam, &b3, MarkerStyle::Edges)?;
            w.markers(t_cube, t, cam, &b3, MarkerStyle::Cube)?;
            w.annotations(t_ann, t, stamp, &b2)?;
            w.ground_plane(t_gp, t, cam, [0.0, -1.0, 0.0], 1.65, 0.02, 0.75, 1)?;
            let latency = FrameLatency {
                frame_id: 7,
                source_seq: 0,
                sample_id: 107,
                sensor_ts_ns: 1_000,
                end_to_end_ms: 101.5,
                stamps: &[("source", 1_000, 2_000), ("depth", 3_000, 60_000_000)],
            };
            w.latency(t_lat, t, cam, &latency)?;
        }
    }
    w.finish()?;
    println!("{}", out.display());
    Ok(())
}
