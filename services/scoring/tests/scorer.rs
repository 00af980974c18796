//! The scorer through ONNX Runtime with the tiny contract models (random weights) on the bundled KITTI
//! frame: detections are well formed, HHA models read the disparity, bad models give named errors.

mod common;

use prop3d_frames::{Detection, DetectionHeader, DetectionSet, FrameHeader, Message};
use prop3d_geometry::iou2d;
use prop3d_scoring::contract::Channels;
use prop3d_scoring::{FrameInput, Scorer, ScoringParams};

fn params() -> ScoringParams {
    ScoringParams {
        score_threshold: 0.0,
        upscale: 1.5,
        threads: 1,
        ..ScoringParams::default()
    }
}

use common::input;

#[test]
fn tiny_rgb_model_scores_a_real_frame() {
    let f = common::frame();
    let p = params();
    let mut s = Scorer::load(&common::model("tiny-rgb.onnx"), &p, None).expect("load");
    assert_eq!(s.info().channels, Channels::Rgb);
    assert_eq!(s.info().version, "tiny-rgb-test");
    let mut out = Vec::new();
    let stats = s
        .score(&input(&f, None), &f.proposals, &mut out)
        .expect("score");
    assert_eq!(stats.scored, f.proposals.len());
    assert!(!out.is_empty(), "threshold 0 keeps every class's best box");
    assert!(out.len() <= p.max_detections);
    // The published message validates, scores are probabilities, best first.
    let header = DetectionHeader {
        frame: FrameHeader::new(1, 1),
        count: out.len() as u32,
        _reserved: 0,
    };
    DetectionSet::validate(&header, &out).expect("valid DetectionSet");
    for w in out.windows(2) {
        assert!(w[0].score >= w[1].score);
    }
    for d in &out {
        assert!((0.0..=1.0).contains(&d.score));
        assert!(d.bbox2d[0] >= 0.0 && d.bbox2d[2] <= f.width as f32);
        assert!(d.size.iter().all(|v| *v > 0.0));
        // alpha and rotation_y agree with the location.
        let a = prop3d_geometry::alpha(d.rotation_y, d.location[0], d.location[2]);
        assert!((a - d.alpha).abs() < 1e-4);
    }
    // Per-class NMS left no overlapping pair.
    for (i, a) in out.iter().enumerate() {
        for b in &out[i + 1..] {
            if a.class == b.class {
                assert!(iou2d(&a.bbox2d, &b.bbox2d) <= p.nms_iou + 1e-6);
            }
        }
    }
    // The same frame again gives the same detections (no state leaks between frames).
    let mut again = Vec::new();
    s.score(&input(&f, None), &f.proposals, &mut again)
        .expect("score");
    assert_eq!(out, again);
}

#[test]
fn top_n_limits_the_scored_proposals_and_no_proposals_means_no_detections() {
    let f = common::frame();
    let p = ScoringParams {
        top_n: 2,
        ..params()
    };
    let mut s = Scorer::load(&common::model("tiny-rgb.onnx"), &p, None).expect("load");
    let mut out: Vec<Detection> = Vec::new();
    let stats = s
        .score(&input(&f, None), &f.proposals, &mut out)
        .expect("score");
    assert_eq!(stats.scored, 2);
    let stats = s.score(&input(&f, None), &[], &mut out).expect("score");
    assert_eq!((stats.scored, out.len()), (0, 0));
}

#[test]
fn rgbhha_model_reads_the_disparity() {
    let f = common::frame();
    let mut s = Scorer::load(&common::model("tiny-rgbhha.onnx"), &params(), None).expect("load");
    assert_eq!(s.info().channels, Channels::RgbHha);
    let n = (f.width * f.height) as usize;
    // A slanted disparity field (nearer at the bottom), as a road would give.
    let disp: Vec<f32> = (0..n)
        .map(|i| 5.0 + 40.0 * (i / f.width as usize) as f32 / f.height as f32)
        .collect();
    let (mut a, mut b) = (Vec::new(), Vec::new());
    s.score(&input(&f, None), &f.proposals, &mut a)
        .expect("score");
    s.score(&input(&f, Some(&disp)), &f.proposals, &mut b)
        .expect("score");
    assert!(!a.is_empty() && !b.is_empty());
    assert_ne!(
        a, b,
        "the disparity must change the output of an RGB-HHA model"
    );
    let wrong = vec![1.0f32; 10];
    let e = s
        .score(&input(&f, Some(&wrong)), &f.proposals, &mut b)
        .expect_err("wrong disparity size");
    assert!(e.to_string().contains("disparity"), "{e}");
}

#[test]
fn missing_and_mismatched_models_give_named_errors() {
    let p = params();
    let missing = common::model("no-such-model.onnx");
    let e = Scorer::load(&missing, &p, None).expect_err("missing");
    let msg = e.to_string();
    assert!(
        msg.contains("no-such-model.onnx") && msg.contains("no such file"),
        "{msg}"
    );

    let e = Scorer::load(&common::model("bad-contract.onnx"), &p, None).expect_err("contract");
    let msg = e.to_string();
    assert!(
        msg.contains("bad-contract.onnx") && msg.contains("`cls_prob`"),
        "{msg}"
    );

    let dir = tempfile::tempdir().expect("tempdir");
    let garbage = dir.path().join("garbage.onnx");
    std::fs::write(&garbage, b"this is not an ONNX model").expect("write");
    let e = Scorer::load(&garbage, &p, None).expect_err("garbage");
    assert!(e.to_string().contains("garbage.onnx"), "{e}");

    let bad = ScoringParams {
        upscale: 0.0,
        ..p.clone()
    };
    let e = Scorer::load(&common::model("tiny-rgb.onnx"), &bad, None).expect_err("upscale");
    assert!(e.to_string().contains("upscale"), "{e}");
}

#[test]
fn a_bad_frame_is_a_named_error() {
    let f = common::frame();
    let mut s = Scorer::load(&common::model("tiny-rgb.onnx"), &params(), None).expect("load");
    let short = &f.pixels[..100];
    let mut frame = input(&f, None);
    frame.pixels = short;
    let mut out = Vec::new();
    let e = s
        .score(&frame, &f.proposals, &mut out)
        .expect_err("short image");
    assert!(e.to_string().contains("image"), "{e}");
}

/// LIDAR mode: the depth frame has no disparity map, only the sweep. An RGB-HHA model must get the
/// sweep's sparse disparity (as in training), not zeros, through the same constructor the scoring daemon
/// and the offline pipeline use (`FrameInput::of_depth`).
#[test]
fn rgbhha_input_is_the_lidar_disparity_in_lidar_mode() {
    let f = common::frame();
    let dir = common::repo().join("deploy/sample/kitti/object/training");
    let velo = prop3d_kitti::read_velodyne(&dir.join("velodyne/000107.bin")).expect("velodyne");
    let cal = prop3d_kitti::read_object_calib(&dir.join("calib/000107.txt")).expect("calib");
    let mut rect = vec![[0.0f32; 4]; velo.len()];
    let n = cal.velo_points_to_rect(&velo, &mut rect);
    rect.truncate(n);
    // A LIDAR-mode depth frame: no map, the points, then the left image packed four bytes an element.
    let header = prop3d_frames::DepthHeader {
        frame: FrameHeader::new(7, 7),
        source: prop3d_frames::DepthSource::Lidar as u32,
        n_lidar_points: rect.len() as u32,
        image_format: prop3d_frames::PixelFormat::Rgb8 as u32,
        image_width: f.width,
        image_height: f.height,
        calib: f.calib,
        ..Default::default()
    };
    let mut payload: Vec<f32> = rect.iter().flatten().copied().collect();
    for c in f.pixels.chunks(4) {
        let mut b = [0u8; 4];
        b[..c.len()].copy_from_slice(c);
        payload.push(f32::from_ne_bytes(b));
    }
    let view = prop3d_frames::DepthFrame::view(&header, &payload).expect("depth frame");
    let plane = Some([0.0, -1.0, 0.0, 1.65]);
    assert!(
        FrameInput::of_depth(&view, false, plane)
            .lidar_points
            .is_none()
    );
    let with_points = FrameInput::of_depth(&view, true, plane);
    assert!(with_points.disparity.is_none() && with_points.lidar_points.is_some());

    let mut s = Scorer::load(&common::model("tiny-rgbhha.onnx"), &params(), None).expect("load");
    let mut out = Vec::new();
    s.score(&with_points, &f.proposals, &mut out)
        .expect("score");
    let nonzero = s.hha_disparity().iter().filter(|d| **d > 0.0).count();
    // ~20k of the sweep's points fall in the image (upscaled 1.5x here, so more pixels are touched).
    assert!(
        nonzero > 10_000,
        "HHA disparity from the LIDAR sweep: {nonzero} non-zero pixels"
    );
    let max = s.hha_disparity().iter().fold(0.0f32, |a, b| a.max(*b));
    // fx * baseline / z for z > 1 m: at most ~390 px at KITTI's 721 px focal length and 0.54 m baseline.
    assert!(max > 10.0 && max < 400.0, "max disparity {max}");
    let mut zeros = Vec::new();
    let no_points = FrameInput {
        lidar_points: None,
        ..with_points
    };
    s.score(&no_points, &f.proposals, &mut zeros)
        .expect("score");
    assert!(s.hha_disparity().iter().all(|d| *d == 0.0));
    assert_ne!(
        out, zeros,
        "the sweep's disparity must change the RGB-HHA output"
    );
}
