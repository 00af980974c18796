//! The depth daemon loop over real iceoryx2 services (unique prefix per test): a pair over the size limit
//! is rejected and counted, a good pair comes out as a DepthFrame with its disparity, stereo cloud and
//! left image, and a pair of another size within the limit is adapted to.

use prop3d_bus::{Bus, DEPTH, STEREO, TELEMETRY};
use prop3d_depth::config::{DepthConfig, Mode};
use prop3d_depth::stage::daemon::run_on;
use prop3d_frames::{Calib, DepthFrame, FrameHeader, PixelFormat, StageId, StereoHeader};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

const W: u32 = 160;
const H: u32 = 48;

fn calib() -> Calib {
    Calib {
        p2: [
            700.0, 0.0, 80.0, 0.0, 0.0, 700.0, 24.0, 0.0, 0.0, 0.0, 1.0, 0.0,
        ],
        p3: [
            700.0, 0.0, 80.0, -350.0, 0.0, 700.0, 24.0, 0.0, 0.0, 0.0, 1.0, 0.0,
        ],
        tr_velo_to_cam: [0.0, -1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0],
        ..Calib::default()
    }
}

/// Left: noise; right: the left shifted by 8 px (disparity 8 = 43.75 m with fb = 350).
fn pair(w: usize, h: usize) -> Vec<u8> {
    let mut s = 0x9e37_79b9_7f4a_7c15u64;
    let left: Vec<u8> = (0..w * h)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 56) as u8
        })
        .collect();
    let mut right = vec![0u8; w * h];
    for y in 0..h {
        for x in 0..w {
            right[y * w + x] = left[y * w + (x + 8).min(w - 1)];
        }
    }
    [left, right].concat()
}

#[test]
fn daemon_rejects_oversize_adapts_to_size_changes_and_publishes_depth_frames() {
    let prefix = format!("depth-test-{}", std::process::id());
    let stop = Arc::new(AtomicBool::new(false));
    let daemon = {
        let (prefix, stop) = (prefix.clone(), stop.clone());
        std::thread::Builder::new()
            .name("depth-daemon".into())
            .spawn(move || {
                let bus = Bus::with_prefix("depth-under-test", &prefix).expect("bus");
                let mut cfg = DepthConfig {
                    width: W,
                    height: H,
                    ..DepthConfig::default()
                };
                cfg.sgm.num_disparities = 64;
                run_on(&bus, cfg, Mode::Stereo, false, "depth-test", || {
                    stop.load(Ordering::Relaxed)
                })
            })
            .expect("spawn")
    };
    let bus = Bus::with_prefix("depth-test-driver", &prefix).expect("bus");
    let mut stereo = bus
        .publisher(STEREO, StageId::Source, 2 * (W * H) as usize)
        .expect("publisher");
    let depth = bus.subscriber(DEPTH).expect("depth subscriber");
    let telemetry = bus.subscriber(TELEMETRY).expect("telemetry subscriber");
    let good = pair(W as usize, H as usize);
    // Over the limit [depth] width x height = W x H.
    let (bw, bh) = (W + 40, H + 16);
    let bad = pair(bw as usize, bh as usize);

    let send = |p: &mut prop3d_bus::Pub<prop3d_frames::StereoFrame>,
                id: u64,
                w: u32,
                h: u32,
                data: &[u8]| {
        let header = StereoHeader {
            frame: FrameHeader::new(id, id * 1000),
            width: w,
            height: h,
            format: PixelFormat::Gray8 as u32,
            views: 2,
            calib: calib(),
        };
        p.publish_copy(header, prop3d_frames::now_ns(), data)
            .expect("publish");
    };

    let t0 = Instant::now();
    let mut got = None;
    let mut id = 0u64;
    while got.is_none() && t0.elapsed() < Duration::from_secs(20) {
        id += 2;
        send(&mut stereo, id - 1, bw, bh, &bad);
        send(&mut stereo, id, W, H, &good);
        let t1 = Instant::now();
        while t1.elapsed() < Duration::from_millis(300) {
            if let Some(r) = depth.receive().expect("receive") {
                let v = DepthFrame::view(r.header(), r.payload()).expect("valid depth frame");
                let n_disp = v.disparity.len();
                let interior: Vec<f32> = (8..40)
                    .flat_map(|y| (48..150).map(move |x| y * W as usize + x))
                    .map(|i| v.disparity[i])
                    .collect();
                let ok = interior.iter().filter(|&&d| (d - 8.0).abs() < 0.5).count();
                assert_eq!(
                    v.image,
                    &good[..(W * H) as usize],
                    "the left image travels on"
                );
                got = Some((
                    r.frame().frame_id,
                    n_disp,
                    ok,
                    interior.len(),
                    v.stereo_points.len() / 4,
                    v.stereo_points[2],
                ));
                break;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }
    let (frame_id, n_disp, ok, n, n_pts, z0) = got.expect("a depth frame within 20 s");
    assert_eq!(frame_id % 2, 0, "only the pairs within the limit come out");
    assert_eq!(n_disp, (W * H) as usize);
    assert!(
        ok * 10 >= n * 9,
        "{ok} of {n} interior pixels at disparity 8"
    );
    assert!(n_pts > 1000, "{n_pts} stereo points");
    assert!(
        (z0 - 43.75).abs() < 5.0,
        "depth of a disparity-8 point: {z0}"
    );

    // The rejected pairs are counted in the stage's telemetry.
    let t0 = Instant::now();
    let mut rejected = 0;
    while rejected == 0 && t0.elapsed() < Duration::from_secs(5) {
        send(&mut stereo, id + 1, bw, bh, &bad);
        id += 2;
        while let Some(r) = telemetry.receive().expect("telemetry") {
            let s = r.payload()[0];
            if s.stage == StageId::Depth as u32 {
                rejected = s.rejected;
            }
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    assert!(rejected >= 1, "oversize frames are counted as rejected");

    // A smaller frame: the stage reallocates and serves it at its own size.
    let small = pair(64, 32);
    let t0 = Instant::now();
    let mut adapted = None;
    while adapted.is_none() && t0.elapsed() < Duration::from_secs(20) {
        id += 2;
        send(&mut stereo, id, 64, 32, &small);
        let t1 = Instant::now();
        while adapted.is_none() && t1.elapsed() < Duration::from_millis(300) {
            while let Some(r) = depth.receive().expect("receive") {
                if r.frame().frame_id == id {
                    let v = DepthFrame::view(r.header(), r.payload()).expect("valid");
                    adapted = Some((v.header.width, v.header.height, v.image.len()));
                }
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }
    assert_eq!(
        adapted,
        Some((64, 32, 64 * 32)),
        "a size change is adapted to"
    );
    stop.store(true, Ordering::Relaxed);
    daemon
        .join()
        .expect("daemon thread")
        .expect("daemon exits cleanly");
}
