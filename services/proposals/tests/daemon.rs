//! The proposal daemon over real iceoryx2 services (unique prefix per test): a frame whose ground plane
//! points down is dropped (and counted), a good DepthFrame + GroundPlane pair comes out as one
//! ProposalSet whose best Car box sits on the synthetic car.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use prop3d_bus::{Bus, DEPTH, GROUND, PROPOSALS};
use prop3d_config::InputMode;
use prop3d_frames::{
    Calib, DepthHeader, DepthSource, FrameHeader, GroundHeader, GroundPlane, StageId,
};
use prop3d_geometry::{Box3d, box3d_iou};
use prop3d_proposals::daemon::{ProposalsSection, run_on};

const P2: [f64; 12] = [
    7.070493e2,
    0.0,
    6.040814e2,
    4.575831e1,
    0.0,
    7.070493e2,
    1.805066e2,
    -3.454157e-1,
    0.0,
    0.0,
    1.0,
    4.981016e-3,
];

/// A flat road 1.65 m below the camera (0.25 m lattice) and the visible faces of a car at (2, 15).
fn cloud() -> (Vec<f32>, Box3d) {
    let gt = Box3d::new([2.0, 1.65, 15.0], 1.5, 1.6, 3.9, 0.0);
    let mut p = Vec::new();
    let mut push = |x: f32, y: f32, z: f32| p.extend_from_slice(&[x, y, z, 0.0]);
    for iz in 0..160 {
        for ix in -48..48 {
            push(ix as f32 * 0.25, 1.65, 3.0 + iz as f32 * 0.25);
        }
    }
    let (x0, z0) = (2.0 - 1.95f32, 15.0 - 0.8f32);
    for i in 0..=78 {
        for j in 0..=30 {
            push(x0 + i as f32 * 0.05, 1.65 - j as f32 * 0.05, z0); // front face
        }
        for j in 0..=32 {
            push(x0 + i as f32 * 0.05, 0.15, z0 + j as f32 * 0.05); // roof
        }
    }
    for i in 0..=32 {
        for j in 0..=30 {
            push(x0, 1.65 - j as f32 * 0.05, z0 + i as f32 * 0.05); // side facing the camera
        }
    }
    (p, gt)
}

#[test]
fn daemon_drops_bad_planes_and_publishes_proposals() {
    let prefix = format!("proposals-test-{}", std::process::id());
    let stop = Arc::new(AtomicBool::new(false));
    let section = ProposalsSection {
        k: 100,
        ..ProposalsSection::default()
    };
    let daemon = {
        let (prefix, stop) = (prefix.clone(), stop.clone());
        std::thread::Builder::new()
            .name("proposals-daemon".into())
            .spawn(move || {
                let bus = Bus::with_prefix("proposals-under-test", &prefix).expect("bus");
                run_on(&bus, &section, InputMode::Lidar, "proposals-test", || {
                    stop.load(Ordering::Relaxed)
                })
            })
            .expect("spawn")
    };
    let bus = Bus::with_prefix("proposals-test-driver", &prefix).expect("bus");
    let (pts, gt) = cloud();
    let mut depth = bus
        .publisher(DEPTH, StageId::Depth, pts.len())
        .expect("depth publisher");
    let mut ground = bus
        .publisher(GROUND, StageId::Ground, 1)
        .expect("ground publisher");
    let proposals = bus.subscriber(PROPOSALS).expect("proposal subscriber");
    let calib = Calib {
        p2: P2,
        p3: P2,
        ..Calib::default()
    };
    let send = |depth: &mut prop3d_bus::Pub<prop3d_frames::DepthFrame>,
                ground: &mut prop3d_bus::Pub<prop3d_frames::GroundPlaneMsg>,
                id: u64,
                normal_y: f32| {
        let h = DepthHeader {
            frame: FrameHeader::new(id, id * 1000),
            source: DepthSource::Lidar as u32,
            n_lidar_points: (pts.len() / 4) as u32,
            focal_px: P2[0],
            calib,
            ..DepthHeader::default()
        };
        depth
            .publish_copy(h, prop3d_frames::now_ns(), &pts)
            .expect("publish depth");
        let plane = GroundPlane {
            normal: [0.0, normal_y, 0.0],
            offset: 1.65,
            sigma: 0.02,
            inlier_fraction: 0.9,
            flags: GroundPlane::VALID,
            _reserved: 0,
        };
        ground
            .publish_copy(
                GroundHeader {
                    frame: FrameHeader::new(id, id * 1000),
                },
                prop3d_frames::now_ns(),
                &[plane],
            )
            .expect("publish plane");
    };
    let t0 = Instant::now();
    let mut got = None;
    let mut id = 0u64;
    while got.is_none() && t0.elapsed() < Duration::from_secs(60) {
        id += 2;
        send(&mut depth, &mut ground, id - 1, 1.0); // normal pointing down: dropped
        send(&mut depth, &mut ground, id, -1.0);
        let t1 = Instant::now();
        while t1.elapsed() < Duration::from_secs(5) {
            if let Some(r) = proposals.receive().expect("receive") {
                got = Some((r.frame().frame_id, r.header().count, r.payload().to_vec()));
                break;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    }
    stop.store(true, Ordering::Relaxed);
    daemon.join().expect("daemon thread").expect("daemon loop");
    let (frame_id, count, boxes) = got.expect("a proposal set within 60 s");
    assert_eq!(
        frame_id % 2,
        0,
        "the frame with the bad plane must not come out"
    );
    assert_eq!(count as usize, boxes.len());
    assert!(count >= 100, "{count} proposals");
    let best_car = boxes.iter().find(|b| b.class == 0).expect("a Car proposal");
    let b = Box3d::new(
        best_car.location.map(f64::from),
        best_car.size[0] as f64,
        best_car.size[1] as f64,
        best_car.size[2] as f64,
        best_car.yaw as f64,
    );
    let iou = box3d_iou(&b, &gt);
    assert!(iou > 0.5, "best car proposal {best_car:?}: 3D IoU {iou}");
}
