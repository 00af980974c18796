//! The scoring daemon over real iceoryx2 services (unique prefix per test): a proposal set and its left
//! image come out as a DetectionSet; a malformed message and a frame without its image are dropped and
//! counted; a runtime swap to a model that breaks the contract is refused while the old model keeps
//! serving, and a swap to a good model switches between frames.

mod common;

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use prop3d_bus::{Bus, DEPTH, DETECTIONS, PROPOSALS, Sub, TELEMETRY};
use prop3d_frames::{
    DepthFrame, DepthHeader, DetectionSet, FrameHeader, PixelFormat, ProposalHeader, StageId,
    StatsMsg,
};
use prop3d_scoring::daemon::{ScoringSection, request_model_swap, run_on};

fn wait_detections(sub: &Sub<DetectionSet>, id: u64) -> Option<Vec<prop3d_frames::Detection>> {
    wait_detections_for(sub, id, Duration::from_secs(60))
}

fn wait_detections_for(
    sub: &Sub<DetectionSet>,
    id: u64,
    timeout: Duration,
) -> Option<Vec<prop3d_frames::Detection>> {
    let end = Instant::now() + timeout;
    while Instant::now() < end {
        while let Some(r) = sub.receive().expect("receive") {
            if r.frame().frame_id == id {
                return Some(r.payload().to_vec());
            }
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    None
}

#[test]
fn daemon_scores_frames_and_swaps_models_at_runtime() {
    let prefix = format!("scoring-test-{}", std::process::id());
    let stop = Arc::new(AtomicBool::new(false));
    let section = ScoringSection {
        model: Some(common::model("tiny-rgb.onnx")),
        params: prop3d_scoring::ScoringParams {
            threads: 1,
            score_threshold: 0.0,
            upscale: 1.0,
            ..Default::default()
        },
        ..ScoringSection::default()
    };
    // The config file SIGHUP re-reads.
    let dir = tempfile::tempdir().expect("tempdir");
    let config = dir.path().join("pipeline.toml");
    let write_config = |model: &str| {
        let text = format!(
            "[scoring]\nmodel = {:?}\nthreads = 1\nscore_threshold = 0.0\nupscale = 1.0\n",
            common::model(model).display().to_string()
        );
        std::fs::write(&config, text).expect("write config");
    };
    write_config("tiny-rgb.onnx");
    let daemon = {
        let (prefix, stop, section) = (prefix.clone(), stop.clone(), section.clone());
        let config = config.clone();
        std::thread::Builder::new()
            .name("scoring-daemon".into())
            .spawn(move || {
                let bus = Bus::with_prefix("scoring-under-test", &prefix).expect("bus");
                run_on(&bus, &section, "scoring-test", Some(&config), || {
                    stop.load(Ordering::Relaxed)
                })
            })
            .expect("spawn")
    };
    let bus = Bus::with_prefix("scoring-test-driver", &prefix).expect("bus");
    let f = common::frame();
    let bytes = f.pixels.len();
    let mut stereo = bus
        .publisher(DEPTH, StageId::Depth, bytes)
        .expect("depth publisher");
    let mut proposals = bus
        .publisher(PROPOSALS, StageId::Proposals, 64)
        .expect("proposal publisher");
    let detections = bus.subscriber(DETECTIONS).expect("detections");
    let telemetry = bus.subscriber(TELEMETRY).expect("telemetry");
    // Wire v2: the left image comes with the depth frame.
    let mut image = Vec::new();
    DepthFrame::append_image(&mut image, &f.pixels);

    let send = |stereo: &mut prop3d_bus::Pub<DepthFrame>,
                proposals: &mut prop3d_bus::Pub<prop3d_frames::ProposalSet>,
                id: u64,
                with_image: bool| {
        let h = DepthHeader {
            frame: FrameHeader::new(id, id * 1000),
            source: 1,
            image_format: if with_image {
                PixelFormat::Rgb8 as u32
            } else {
                0
            },
            image_width: if with_image { f.width } else { 0 },
            image_height: if with_image { f.height } else { 0 },
            calib: f.calib,
            ..DepthHeader::default()
        };
        let payload: &[f32] = if with_image { &image } else { &[] };
        stereo
            .publish_copy(h, prop3d_frames::now_ns(), payload)
            .expect("publish depth");
        // The depth frame travels while proposals are computed upstream.
        std::thread::sleep(Duration::from_millis(50));
        let h = ProposalHeader {
            frame: FrameHeader::new(id, id * 1000),
            count: f.proposals.len() as u32,
            _reserved: 0,
            image_width: f.width,
            image_height: f.height,
            calib: f.calib,
        };
        proposals
            .publish_copy(h, prop3d_frames::now_ns(), &f.proposals)
            .expect("publish proposals");
    };

    // The daemon needs a moment to load the model and subscribe.
    let end = Instant::now() + Duration::from_secs(60);
    let mut id = 1;
    let first = loop {
        send(&mut stereo, &mut proposals, id, true);
        if let Some(d) = wait_detections_for(&detections, id, Duration::from_millis(1500)) {
            break d;
        }
        assert!(Instant::now() < end, "no detections from the daemon");
        id += 1;
    };
    assert!(!first.is_empty());

    // A frame whose image never came: dropped and counted, nothing published.
    id += 1;
    send(&mut stereo, &mut proposals, id, false);
    // A malformed proposal set (count says 5, payload has 1): dropped by the subscriber, counted.
    id += 1;
    let bad = ProposalHeader {
        frame: FrameHeader::new(id, 0),
        count: 5,
        _reserved: 0,
        image_width: f.width,
        image_height: f.height,
        calib: f.calib,
    };
    proposals
        .publish_unvalidated(bad, &f.proposals[..1])
        .expect("publish bad");

    // Swap to a model that breaks the contract: refused, naming the output; the old model serves on.
    let e = request_model_swap(
        &bus,
        &common::model("bad-contract.onnx"),
        Duration::from_secs(60),
    )
    .expect_err("bad model refused");
    let msg = format!("{e:#}");
    assert!(
        msg.contains("cls_prob") && msg.contains("still serving"),
        "{msg}"
    );
    id += 1;
    send(&mut stereo, &mut proposals, id, true);
    let after_refusal = wait_detections(&detections, id).expect("old model still serving");
    assert_eq!(
        after_refusal, first,
        "same model, same frame, same detections"
    );

    // A missing file is refused too.
    let e = request_model_swap(
        &bus,
        &common::model("tiny-rgb.onnx").with_file_name("missing.onnx"),
        Duration::from_secs(10),
    )
    .expect_err("missing model");
    assert!(format!("{e:#}").contains("missing.onnx"), "{e:#}");

    // A good model: the stage switches, and the next frame is scored by it.
    let ok = request_model_swap(
        &bus,
        &common::model("tiny-rgbhha.onnx"),
        Duration::from_secs(60),
    )
    .expect("swap to the RGB-HHA model");
    assert!(ok.contains("tiny-rgbhha"), "{ok}");
    id += 1;
    send(&mut stereo, &mut proposals, id, true);
    let swapped = wait_detections(&detections, id).expect("new model serving");
    assert!(!swapped.is_empty());
    assert_ne!(swapped, first, "a different network gives different scores");

    // SIGHUP re-reads the config file: back to the RGB model, the first frame's detections again.
    write_config("tiny-rgb.onnx");
    // SAFETY: raising a signal whose handler (installed by the daemon) only stores to an atomic.
    unsafe {
        libc::raise(libc::SIGHUP);
    }
    let end = Instant::now() + Duration::from_secs(60);
    loop {
        id += 1;
        send(&mut stereo, &mut proposals, id, true);
        let d = wait_detections(&detections, id).expect("detections after SIGHUP");
        if d == first {
            break;
        }
        assert!(
            Instant::now() < end,
            "SIGHUP did not bring the RGB model back"
        );
        std::thread::sleep(Duration::from_millis(100));
    }

    // Telemetry counts the dropped frames.
    let end = Instant::now() + Duration::from_secs(10);
    let mut seen: Option<prop3d_frames::StageStats> = None;
    while Instant::now() < end {
        while let Some(r) = telemetry.receive().expect("telemetry") {
            let s: &prop3d_frames::StageStats = &r.payload()[0];
            if s.stage == StageId::Scoring as u32 {
                seen = Some(*s);
            }
        }
        if seen.is_some_and(|s| s.rejected >= 2 && s.frames_out >= 3) {
            break;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let s = seen.expect("scoring telemetry");
    assert!(
        s.rejected >= 2,
        "no-image frame and malformed set counted: {s:?}"
    );
    stop.store(true, Ordering::Relaxed);
    daemon.join().expect("join").expect("daemon ok");
    let _ = std::any::type_name::<StatsMsg>();
}
