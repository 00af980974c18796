//! The Rust side against the Python side: the tiny models' raw outputs on the bundled frame, computed by
//! `train/make_golden.py` with PyTorch's bilinear upscale and onnxruntime, must match what `Scorer`
//! computes from the same image and boxes (image preparation, box scaling, context boxes, the camera
//! and disparity inputs of RGB-HHA models).

mod common;

use prop3d_frames::Proposal;
use prop3d_scoring::{FrameInput, Scorer, ScoringParams};

#[test]
fn raw_outputs_match_the_python_reference() {
    let text = std::fs::read_to_string(common::model("golden-tiny.json")).expect("golden file");
    let golden: serde_json::Value = serde_json::from_str(&text).expect("json");
    let scale = golden["scale"].as_f64().expect("scale") as f32;
    let boxes: Vec<[f32; 4]> = golden["boxes"]
        .as_array()
        .expect("boxes")
        .iter()
        .map(|b| {
            let v: Vec<f32> = b
                .as_array()
                .expect("box")
                .iter()
                .map(|x| x.as_f64().expect("number") as f32)
                .collect();
            [v[0], v[1], v[2], v[3]]
        })
        .collect();
    let proposals: Vec<Proposal> = boxes
        .iter()
        .map(|b| Proposal {
            class: 0,
            location: [0.0, 1.6, 20.0],
            size: [1.5, 1.6, 3.9],
            bbox2d: *b,
            ..Default::default()
        })
        .collect();
    let f = common::frame();
    let disp: Vec<f32> = (0..(f.width * f.height) as usize)
        .map(|i| 5.0 + 40.0 * (i / f.width as usize) as f32 / f.height as f32)
        .collect();
    let params = ScoringParams {
        upscale: scale,
        score_threshold: 0.0,
        threads: 1,
        ..ScoringParams::default()
    };
    for name in ["tiny-rgb.onnx", "tiny-rgbhha.onnx"] {
        let mut s = Scorer::load(&common::model(name), &params, None).expect("load");
        let input = FrameInput {
            pixels: &f.pixels,
            width: f.width,
            height: f.height,
            channels: 3,
            calib: &f.calib,
            disparity: Some(&disp),
            plane: Some([0.0, -1.0, 0.0, 1.65]),
            lidar_points: None,
        };
        let mut out = Vec::new();
        s.score(&input, &proposals, &mut out).expect("score");
        let raw = s.last_outputs();
        assert_eq!(raw.selected, &[0, 1, 2, 3]);
        for (key, got) in [
            ("cls_prob", raw.cls_prob),
            ("box_deltas", raw.box_deltas),
            ("orientation", raw.orientation),
        ] {
            let want: Vec<f32> = golden["models"][name][key]
                .as_array()
                .expect("values")
                .iter()
                .map(|x| x.as_f64().expect("number") as f32)
                .collect();
            assert_eq!(got.len(), want.len(), "{name} {key}");
            let worst = got
                .iter()
                .zip(&want)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0f32, f32::max);
            eprintln!("{name} {key}: max |rust - python| = {worst:e}");
            assert!(worst < 1e-5, "{name} {key}: max |rust - python| = {worst}");
        }
    }
}
