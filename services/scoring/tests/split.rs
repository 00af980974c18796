//! Split models (`MODEL_CONTRACT.md`, "Split models"): a backbone, RoIAlign in Rust, a head. The tiny
//! pairs in tests/data were made from tiny-rgb.onnx and tiny-rgbhha.onnx by
//! `services/scoring/train/split_roi_align.py`; they must score exactly what the fused models score
//! (ONNX Runtime's RoiAlign in the graph), and a pair that does not belong together is refused.

mod common;

use prop3d_frames::Proposal;
use prop3d_scoring::contract::Channels;
use prop3d_scoring::{Scorer, ScoringParams};

fn params(upscale: f32) -> ScoringParams {
    ScoringParams {
        score_threshold: 0.0,
        upscale,
        threads: 1,
        ..ScoringParams::default()
    }
}

/// The frame's proposals plus boxes that reach past every border, tiny boxes and one-pixel-wide boxes,
/// so that the pooling's clamping and its out-of-map samples are all exercised.
fn proposals(f: &common::Frame) -> Vec<Proposal> {
    let mut out = f.proposals.clone();
    let (w, h) = (f.width as f32, f.height as f32);
    let template = out[0];
    let mut push = |b: [f32; 4]| {
        out.push(Proposal {
            bbox2d: b,
            ..template
        })
    };
    for k in 0..40 {
        let t = k as f32 / 40.0;
        push([t * w - 30.0, t * h - 20.0, t * w + 60.0, t * h + 40.0]);
        push([w - 10.0 - t * 50.0, h - 5.0, w + 20.0, h + 30.0]);
        push([-25.0, -15.0 + t * 100.0, 5.0 + t * 300.0, 10.0 + t * 200.0]);
        push([t * w, 150.0, t * w + 1.0, 151.0]);
    }
    push([0.0, 0.0, w, h]);
    out
}

#[test]
fn a_split_model_scores_exactly_what_its_fused_model_scores() {
    let f = common::frame();
    let props = proposals(&f);
    // A disparity ramp, so that the HHA model's extra inputs matter.
    let disparity: Vec<f32> = (0..f.width * f.height)
        .map(|i| 5.0 + ((i % f.width) as f32 * 0.03) + (i / f.width) as f32 * 0.1)
        .collect();
    for (fused, split, channels) in [
        ("tiny-rgb.onnx", "tiny-rgb.backbone.onnx", Channels::Rgb),
        (
            "tiny-rgbhha.onnx",
            "tiny-rgbhha.backbone.onnx",
            Channels::RgbHha,
        ),
    ] {
        for upscale in [1.0, 1.5] {
            let p = ScoringParams {
                top_n: props.len(),
                ..params(upscale)
            };
            let mut a = Scorer::load(&common::model(fused), &p, None).expect("fused");
            let mut b = Scorer::load(&common::model(split), &p, None).expect("split");
            assert_eq!(b.info().channels, channels);
            assert_eq!(a.head_path(), None);
            let head = b.head_path().expect("a split model has a head");
            assert!(
                head.ends_with(split.replace("backbone", "head")),
                "{head:?}"
            );
            let (mut da, mut db) = (Vec::new(), Vec::new());
            let input = common::input(&f, Some(&disparity));
            a.score(&input, &props, &mut da).expect("score fused");
            b.score(&input, &props, &mut db).expect("score split");
            assert_eq!(a.last_outputs().selected.len(), props.len());
            // The pooling repeats ONNX Runtime's arithmetic term for term; allow the last bit.
            common::assert_outputs_close(&a, &b, 1e-5, &format!("{fused} s={upscale}"));
            assert_eq!(da, db, "{fused} s={upscale}: the detections differ");
        }
    }
}

fn copy_pair(dir: &std::path::Path, backbone: &str, head_from: &str, head_as: &str) {
    std::fs::copy(common::model(backbone), dir.join(backbone)).expect("copy backbone");
    std::fs::copy(common::model(head_from), dir.join(head_as)).expect("copy head");
}

#[test]
fn a_head_that_does_not_belong_to_its_backbone_is_refused() {
    let dir = tempfile::tempdir().expect("tempdir");
    // The HHA model's head under the name the RGB backbone expects.
    copy_pair(
        dir.path(),
        "tiny-rgb.backbone.onnx",
        "tiny-rgbhha.head.onnx",
        "tiny-rgb.head.onnx",
    );
    let e = Scorer::load(
        &dir.path().join("tiny-rgb.backbone.onnx"),
        &params(1.0),
        None,
    )
    .expect_err("a foreign head");
    let msg = format!("{e:#}");
    assert!(
        msg.contains("tiny-rgb.head.onnx") && msg.contains("sha256") && msg.contains("belong"),
        "{msg}"
    );
}

#[test]
fn a_missing_head_and_a_head_loaded_alone_get_named_errors() {
    let dir = tempfile::tempdir().expect("tempdir");
    std::fs::copy(
        common::model("tiny-rgb.backbone.onnx"),
        dir.path().join("tiny-rgb.backbone.onnx"),
    )
    .expect("copy");
    let e = Scorer::load(
        &dir.path().join("tiny-rgb.backbone.onnx"),
        &params(1.0),
        None,
    )
    .expect_err("no head");
    let msg = format!("{e:#}");
    assert!(
        msg.contains("tiny-rgb.head.onnx") && msg.contains("prop3d.head"),
        "{msg}"
    );
    let e = Scorer::load(&common::model("tiny-rgb.head.onnx"), &params(1.0), None)
        .expect_err("a head alone");
    let msg = format!("{e:#}");
    assert!(
        msg.contains("tiny-rgb.head.onnx") && msg.contains("load its backbone"),
        "{msg}"
    );
}

/// The row band (`row_band`): the network runs on the rows the boxes need. The tiny models see about
/// 20 pixels around a feature, less than the margin, so the band must give what the whole image gives;
/// for the HHA models that also checks the camera's principal point moves with the band.
#[test]
fn the_row_band_scores_what_the_whole_image_scores() {
    let f = common::frame();
    // The frame's boxes only (they lie between rows ~150 and ~300), so that the band is a real cut.
    let props = f.proposals.clone();
    let disparity: Vec<f32> = (0..f.width * f.height)
        .map(|i| 5.0 + ((i % f.width) as f32 * 0.03) + (i / f.width) as f32 * 0.1)
        .collect();
    for model in [
        "tiny-rgb.onnx",
        "tiny-rgb.backbone.onnx",
        "tiny-rgbhha.onnx",
        "tiny-rgbhha.backbone.onnx",
    ] {
        for upscale in [1.0, 1.5] {
            let whole = ScoringParams {
                top_n: props.len(),
                row_band: false,
                ..params(upscale)
            };
            let band = ScoringParams {
                row_band: true,
                row_band_margin: 32.0,
                ..whole.clone()
            };
            let mut a = Scorer::load(&common::model(model), &whole, None).expect("load");
            let mut b = Scorer::load(&common::model(model), &band, None).expect("load");
            let (mut da, mut db) = (Vec::new(), Vec::new());
            let input = common::input(&f, Some(&disparity));
            let sa = a.score(&input, &props, &mut da).expect("whole");
            let sb = b.score(&input, &props, &mut db).expect("band");
            let full = (f.height as f32 * upscale) as usize;
            assert_eq!(sa.rows, full, "{model}");
            assert!(
                sb.rows < full * 3 / 4,
                "{model} s={upscale}: the band has {} of {full} rows",
                sb.rows
            );
            common::assert_outputs_close(&a, &b, 1e-4, &format!("{model} s={upscale}"));
        }
    }
}
