//! The ground daemon loop over real iceoryx2 services (unique prefix per test).

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use prop3d_bus::{Bus, DEPTH, GROUND};
use prop3d_config::InputMode;
use prop3d_frames::{Calib, DepthHeader, FrameHeader, GroundPlane, PixelFormat, StageId};
use prop3d_ground::daemon::{GroundSection, run_on};
use prop3d_ground::plane::SplitMix64;

fn calib() -> Calib {
    Calib::kitti_2011_09_26()
}

/// Flattened LIDAR points: on the plane y = 1.7 + 0.01 z (with ground) or only a wall and a roof slab.
fn cloud(ground: bool, seed: u64) -> Vec<f32> {
    let mut rng = SplitMix64::new(seed);
    let mut v = Vec::new();
    for i in 0..20_000 {
        let x = (rng.unit_f64() * 14.0 - 7.0) as f32;
        let z = (rng.unit_f64() * 35.0 + 4.0) as f32;
        let p = if ground {
            [
                x,
                1.7 + 0.01 * z + (rng.unit_f64() as f32 - 0.5) * 0.04,
                z,
                0.3,
            ]
        } else if i % 2 == 0 {
            [6.0, (rng.unit_f64() * 3.0 - 1.5) as f32, z, 0.3]
        } else {
            [x, (rng.unit_f64() * 0.6 - 0.2) as f32, z, 0.3]
        };
        v.extend_from_slice(&p);
    }
    v
}

fn spawn(
    prefix: &str,
    mode: InputMode,
    stop: Arc<AtomicBool>,
) -> std::thread::JoinHandle<anyhow::Result<()>> {
    let prefix = prefix.to_owned();
    std::thread::Builder::new()
        .name("ground-daemon".into())
        .spawn(move || {
            let bus = Bus::with_prefix("ground-under-test", &prefix)?;
            run_on(&bus, &GroundSection::default(), mode, "ground-test", || {
                stop.load(Ordering::Relaxed)
            })
        })
        .expect("spawn")
}

/// Receive the plane of frame `id`, re-sending with `send` until it arrives (the daemon may still be
/// connecting).
fn plane_of(
    sub: &prop3d_bus::Sub<prop3d_frames::GroundPlaneMsg>,
    id: u64,
    mut send: impl FnMut(),
) -> GroundPlane {
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_secs(30) {
        send();
        let t1 = Instant::now();
        while t1.elapsed() < Duration::from_millis(500) {
            if let Some(r) = sub.receive().expect("receive")
                && r.frame().frame_id == id
            {
                return r.payload()[0];
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }
    panic!("no plane for frame {id} within 30 s");
}

#[test]
fn lidar_mode_publishes_fallback_then_valid_planes() {
    let prefix = format!("ground-test-lidar-{}", std::process::id());
    let stop = Arc::new(AtomicBool::new(false));
    let daemon = spawn(&prefix, InputMode::Lidar, stop.clone());
    let bus = Bus::with_prefix("ground-test-driver", &prefix).expect("bus");
    let mut depth = bus
        .publisher(DEPTH, StageId::Depth, 4 * 20_000)
        .expect("publisher");
    let ground = bus.subscriber(GROUND).expect("subscriber");
    let mut send = |id: u64, pts: &[f32]| {
        let h = DepthHeader {
            frame: FrameHeader::new(id, id * 100),
            source: 2,
            n_lidar_points: (pts.len() / 4) as u32,
            calib: calib(),
            ..DepthHeader::default()
        };
        depth
            .publish_copy(h, prop3d_frames::now_ns(), pts)
            .expect("publish");
    };
    let (bad, good) = (cloud(false, 1), cloud(true, 2));
    let p = plane_of(&ground, 1, || send(1, &bad));
    assert_eq!(
        p.flags,
        GroundPlane::FALLBACK,
        "no ground: the prior, marked fallback"
    );
    assert_eq!(p.offset, 1.65);
    let p = plane_of(&ground, 2, || send(2, &good));
    assert_eq!(p.flags, GroundPlane::VALID);
    assert!((p.offset - 1.7).abs() < 0.03, "{p:?}");
    assert!(p.sigma > 0.0 && p.inlier_fraction > 0.8, "{p:?}");
    let p2 = plane_of(&ground, 3, || send(3, &bad));
    assert_eq!(p2.flags, GroundPlane::FALLBACK);
    assert_eq!(
        (p2.normal, p2.offset),
        (p.normal, p.offset),
        "the last good plane"
    );
    stop.store(true, Ordering::Relaxed);
    daemon
        .join()
        .expect("daemon thread")
        .expect("daemon exits cleanly");
}

/// A real frame in stereo mode: its left image and its ground-truth disparity (KITTI stereo 2015,
/// `disp_occ_0`; this crate does not run the depth stage, whose SGM output `prop3d-pipeline`'s tests
/// feed to this stage instead), against the LIDAR fit of the same frame.
#[test]
fn stereo_mode_pairs_image_and_depth_of_a_real_frame() {
    let Some(kitti) = prop3d_kitti::kitti_root() else {
        eprintln!("shared/data/kitti not found: skipping");
        return;
    };
    // 007322 = stereo 2015 000046_10, a val-split frame with image_3, velodyne and disp_occ_0.
    let layout = prop3d_kitti::ObjectLayout::new(kitti.join("object/training"));
    let id = "007322";
    let left = prop3d_kitti::read_png(&layout.image_2(id)).expect("image_2");
    let disp = prop3d_kitti::read_disparity_png(
        &kitti
            .join("object/training/disp_occ_0")
            .join(format!("{id}.png")),
    )
    .expect("disp_occ_0");
    let c = prop3d_kitti::read_object_calib(&layout.calib(id)).expect("calib");
    let (p2, p3, r0, tr) = c.to_arrays();
    let calib = Calib {
        p2,
        p3,
        r0_rect: r0,
        tr_velo_to_cam: tr,
    };
    let (w, h) = (left.width, left.height);
    assert_eq!((disp.width, disp.height), (w, h));
    let prefix = format!("ground-test-stereo-{}", std::process::id());
    let stop = Arc::new(AtomicBool::new(false));
    let daemon = spawn(&prefix, InputMode::Stereo, stop.clone());
    let bus = Bus::with_prefix("ground-test-driver", &prefix).expect("bus");
    let mut depth = bus
        .publisher(DEPTH, StageId::Depth, (w * h * 2) as usize)
        .expect("publisher");
    let ground = bus.subscriber(GROUND).expect("subscriber");
    // Wire v2: the depth frame carries the left image the ground stage classifies.
    let mut payload = disp.data.clone();
    prop3d_frames::DepthFrame::append_image(&mut payload, &left.data);
    let p = plane_of(&ground, 10, || {
        let dh = DepthHeader {
            frame: FrameHeader::new(10, 1000),
            source: 1,
            width: w,
            height: h,
            image_format: PixelFormat::Rgb8 as u32,
            image_width: w,
            image_height: h,
            focal_px: p2[0],
            baseline_m: 0.54,
            calib,
            ..DepthHeader::default()
        };
        depth
            .publish_copy(dh, prop3d_frames::now_ns(), &payload)
            .expect("publish");
    });
    assert_eq!(p.flags, GroundPlane::VALID, "{p:?}");
    // Against the LIDAR fit of the same frame.
    let velo = prop3d_kitti::read_velodyne(&layout.velodyne(id)).expect("velodyne");
    let mut rect = vec![[0f32; 4]; velo.len()];
    c.velo_points_to_rect(&velo, &mut rect);
    let mut est = prop3d_ground::GroundEstimator::new(
        Default::default(),
        prop3d_ground::data::unused_mlp(),
        w as usize,
        h as usize,
    )
    .expect("estimator");
    let lidar = est.process_lidar(0, &rect);
    let plane = [p.normal[0], p.normal[1], p.normal[2], p.offset];
    assert!(
        prop3d_ground::plane::normal_angle_deg(&plane, &lidar.plane) < 2.0,
        "{plane:?} vs {:?}",
        lidar.plane
    );
    stop.store(true, Ordering::Relaxed);
    daemon
        .join()
        .expect("daemon thread")
        .expect("daemon exits cleanly");
}
