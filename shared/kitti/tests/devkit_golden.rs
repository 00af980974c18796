//! Golden tests against the official KITTI devkit (`evaluate_object.cpp`, compiled with boost and run on
//! the same files): the numbers below are its output, 6 decimals, and ours must match them.
//!
//! 1. The worked example of `docs/evaluation.md`: the third-party sample results on frames 000000-000009.
//! 2. A synthetic set built deterministically from real KITTI labels (frames of
//!    `labels_carpedcyc_all_training.txt`, with Van / Person_sitting / DontCare rows, occlusion and
//!    truncation changes, noisy, missed, misclassified, flipped and spurious detections), written to a
//!    temporary folder. Set `PROP3D_SYNTH_DIR=<dir>` to keep the files there, to run the devkit on them.

use prop3d_kitti::cli::{EvalArgs, evaluate};
use prop3d_kitti::{kitti_root, read_labels_all};
use std::path::{Path, PathBuf};

fn args(labels: PathBuf, results: PathBuf, ids: PathBuf) -> EvalArgs {
    EvalArgs {
        labels,
        results,
        ids: Some(ids),
        json: None,
        plots: None,
        proposals: false,
        allow_missing: false,
        class_agnostic: false,
    }
}

/// `(class, json metric stem, [easy, moderate, hard] for r11, r40, aos r11, aos r40)` as the devkit printed.
type Golden = [(&'static str, &'static str, [[f64; 3]; 4]); 9];

fn check(json: &serde_json::Value, golden: &Golden) {
    let diffs = ["easy", "moderate", "hard"];
    let mut n = 0;
    for (class, stem, vals) in golden {
        let keys = [
            format!("{stem}_r11"),
            format!("{stem}_r40"),
            "aos_r11".to_string(),
            "aos_r40".to_string(),
        ];
        for (k, key) in keys.iter().enumerate() {
            if k >= 2 && *stem != "ap2d" {
                continue;
            }
            for (d, diff) in diffs.iter().enumerate() {
                let got = json[class][key][diff]
                    .as_f64()
                    .unwrap_or_else(|| panic!("{class} {key} {diff} missing"));
                let want = vals[k][d];
                assert!(
                    (got - want).abs() < 2e-6,
                    "{class} {key} {diff}: ours {got}, devkit {want}"
                );
                n += 1;
            }
        }
    }
    assert_eq!(n, 72);
}

#[test]
fn sample_results_frames_0_to_9_match_devkit() {
    let Some(root) = kitti_root() else {
        eprintln!("skipping: shared/data/kitti not found");
        return;
    };
    let dir = tempfile::tempdir().expect("tempdir");
    let ids = dir.path().join("ids.txt");
    let list: String = (0..10).map(|i| format!("{i:06}\n")).collect();
    std::fs::write(&ids, list).expect("write ids");
    let obj = root.join("object");
    let out = evaluate(&args(
        obj.join("training/label_2"),
        obj.join("sample_results_third_party"),
        ids,
    ))
    .expect("evaluate");
    const Z: [f64; 3] = [0.0; 3];
    let car = |r11: [f64; 3], r40: [f64; 3]| [r11, r40, Z, Z];
    let golden: Golden = [
        (
            "car",
            "ap2d",
            [
                [18.181818, 27.272727, 27.272727],
                [10.0, 24.791667, 24.791667],
                [18.178336, 27.269377, 27.269377],
                [9.998305, 24.786702, 24.786702],
            ],
        ),
        (
            "pedestrian",
            "ap2d",
            [[9.090909; 3], [2.5; 3], [9.084926; 3], [2.489455; 3]],
        ),
        (
            "cyclist",
            "ap2d",
            [
                [0.0, 9.090909, 9.090909],
                [0.0; 3],
                [0.0, 9.090695, 9.090695],
                [0.0; 3],
            ],
        ),
        (
            "car",
            "apbev",
            car([18.181818, 27.272727, 27.272727], [10.0, 27.5, 27.5]),
        ),
        ("pedestrian", "apbev", car([9.090909; 3], [2.5; 3])),
        ("cyclist", "apbev", car([0.0, 9.090909, 9.090909], [0.0; 3])),
        (
            "car",
            "ap3d",
            car(
                [18.181818, 27.272727, 27.272727],
                [10.0, 24.791667, 24.791667],
            ),
        ),
        ("pedestrian", "ap3d", car([9.090909; 3], [2.5; 3])),
        ("cyclist", "ap3d", car([0.0, 9.090909, 9.090909], [0.0; 3])),
    ];
    check(&out.json, &golden);
    assert!(out.table.contains("Pedestrian") && out.table.contains("AP3D@0.25"));
}

/// A small deterministic generator (64-bit LCG), so the synthetic set is the same on every machine.
struct Lcg(u64);

impl Lcg {
    fn next(&mut self) -> f64 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }
    fn range(&mut self, a: f64, b: f64) -> f64 {
        a + (b - a) * self.next()
    }
    /// Approximately normal (sum of 4 uniforms), standard deviation `s`.
    fn gauss(&mut self, s: f64) -> f64 {
        let u: f64 = (0..4).map(|_| self.next()).sum::<f64>() - 2.0;
        u * s * 3f64.sqrt()
    }
}

/// Writes `gt/`, `det/` and `ids.txt` for the first `n` frames of the all-labels file.
fn write_synthetic(all: &Path, n: usize, out: &Path) {
    let labels = read_labels_all(all).expect("all labels");
    std::fs::create_dir_all(out.join("gt")).expect("mkdir");
    std::fs::create_dir_all(out.join("det")).expect("mkdir");
    let mut rng = Lcg(20_241_213);
    let mut ids = String::new();
    for (id, objs) in labels.iter().take(n) {
        ids.push_str(id);
        ids.push('\n');
        let mut gt = Vec::new();
        for o in objs {
            let mut g = o.clone();
            if rng.next() < 0.1 {
                g.kind = match g.kind {
                    prop3d_kitti::ObjectType::Car => prop3d_kitti::ObjectType::Van,
                    prop3d_kitti::ObjectType::Pedestrian => prop3d_kitti::ObjectType::PersonSitting,
                    k => k,
                };
            }
            if rng.next() < 0.3 {
                g.occluded = (rng.next() * 4.0) as i32;
                g.truncated = [0.0, 0.1, 0.2, 0.4, 0.6][(rng.next() * 5.0) as usize % 5];
            }
            gt.push(g);
        }
        if rng.next() < 0.5 {
            let x1 = rng.range(0.0, 1000.0);
            let y1 = rng.range(100.0, 250.0);
            gt.push(prop3d_kitti::Object {
                kind: prop3d_kitti::ObjectType::DontCare,
                truncated: -1.0,
                occluded: -1,
                alpha: -10.0,
                bbox: prop3d_kitti::Box2d::new(
                    x1,
                    y1,
                    x1 + rng.range(10.0, 120.0),
                    y1 + rng.range(10.0, 80.0),
                ),
                box3d: prop3d_kitti::Box3d::new([-1000.0; 3], -1.0, -1.0, -1.0, -10.0),
                score: None,
            });
        }
        let mut det = Vec::new();
        for g in &gt {
            if rng.next() < 0.2 {
                continue;
            }
            let mut d = g.clone();
            d.truncated = -1.0;
            d.occluded = -1;
            d.kind = match g.kind {
                prop3d_kitti::ObjectType::Van => prop3d_kitti::ObjectType::Car,
                prop3d_kitti::ObjectType::PersonSitting => prop3d_kitti::ObjectType::Pedestrian,
                prop3d_kitti::ObjectType::DontCare => prop3d_kitti::ObjectType::Car,
                k => k,
            };
            if rng.next() < 0.05 {
                d.kind = [
                    prop3d_kitti::ObjectType::Car,
                    prop3d_kitti::ObjectType::Pedestrian,
                    prop3d_kitti::ObjectType::Cyclist,
                ][(rng.next() * 3.0) as usize % 3];
            }
            let s = [1.0, 3.0, 6.0, 12.0][(rng.next() * 4.0) as usize % 4];
            d.bbox.x1 += rng.gauss(s);
            d.bbox.x2 += rng.gauss(s);
            d.bbox.y1 += rng.gauss(s / 2.0);
            d.bbox.y2 += rng.gauss(s / 2.0);
            let b = &mut d.box3d;
            if g.kind == prop3d_kitti::ObjectType::DontCare {
                *b = prop3d_kitti::Box3d::new(
                    [rng.range(-10.0, 10.0), 1.6, rng.range(5.0, 50.0)],
                    1.5,
                    1.6,
                    3.9,
                    0.0,
                );
            } else {
                let z_noise = [0.1, 0.3, 1.0][(rng.next() * 3.0) as usize % 3];
                b.location[0] += rng.gauss(0.1);
                b.location[1] += rng.gauss(0.05);
                b.location[2] += rng.gauss(z_noise);
                b.h *= rng.range(0.95, 1.05);
                b.w *= rng.range(0.95, 1.05);
                b.l *= rng.range(0.95, 1.05);
                b.rotation_y += rng.gauss(0.1);
                if rng.next() < 0.1 {
                    b.rotation_y += std::f64::consts::PI;
                }
            }
            d.alpha = b.alpha();
            d.score = Some(rng.next());
            det.push(d);
        }
        for _ in 0..(rng.next() * 5.0) as usize {
            let x1 = rng.range(0.0, 1100.0);
            let y1 = rng.range(100.0, 300.0);
            let hh = rng.range(10.0, 100.0);
            det.push(prop3d_kitti::Object {
                kind: [
                    prop3d_kitti::ObjectType::Car,
                    prop3d_kitti::ObjectType::Pedestrian,
                    prop3d_kitti::ObjectType::Cyclist,
                ][(rng.next() * 3.0) as usize % 3],
                truncated: -1.0,
                occluded: -1,
                alpha: rng.range(-3.0, 3.0),
                bbox: prop3d_kitti::Box2d::new(x1, y1, x1 + 1.5 * hh, y1 + hh),
                box3d: prop3d_kitti::Box3d::new(
                    [rng.range(-15.0, 15.0), 1.6, rng.range(3.0, 60.0)],
                    1.5,
                    1.6,
                    3.9,
                    rng.range(-3.0, 3.0),
                ),
                score: Some(rng.next()),
            });
        }
        prop3d_kitti::write_labels(&out.join(format!("gt/{id}.txt")), &gt).expect("write gt");
        prop3d_kitti::write_labels(&out.join(format!("det/{id}.txt")), &det).expect("write det");
    }
    std::fs::write(out.join("ids.txt"), ids).expect("write ids");
}

#[test]
fn synthetic_set_matches_devkit() {
    let Some(root) = kitti_root() else {
        eprintln!("skipping: shared/data/kitti not found");
        return;
    };
    let tmp = tempfile::tempdir().expect("tempdir");
    let dir = std::env::var_os("PROP3D_SYNTH_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| tmp.path().to_path_buf());
    write_synthetic(
        &root.join("object/labels_carpedcyc_all_training.txt"),
        400,
        &dir,
    );
    let out =
        evaluate(&args(dir.join("gt"), dir.join("det"), dir.join("ids.txt"))).expect("evaluate");
    let golden: Golden = GOLDEN_SYNTH;
    check(&out.json, &golden);
    // The paper's AP3D at IoU 0.25 is the devkit's 3D evaluation with MIN_OVERLAP 0.25: these are the
    // devkit's R40 numbers with that one constant changed.
    let want = [
        ("car", [29.491160, 39.460522, 47.624293]),
        ("pedestrian", [10.923506, 10.464040, 14.040321]),
        ("cyclist", [7.354234, 10.062567, 10.562221]),
    ];
    for (class, v) in want {
        for (d, diff) in ["easy", "moderate", "hard"].iter().enumerate() {
            let got = out.json[class]["ap3d025_r40"][diff]
                .as_f64()
                .expect("ap3d025");
            assert!(
                (got - v[d]).abs() < 2e-6,
                "{class} {diff}: {got} vs {}",
                v[d]
            );
        }
    }
}

// Output of the devkit on the synthetic set (`PROP3D_SYNTH_DIR=/tmp/s cargo test ...`, then
// evaluate_object on /tmp/s/gt, /tmp/s/det, /tmp/s/ids.txt). AOS entries of BEV/3D are unused.
const GOLDEN_SYNTH: Golden = [
    (
        "car",
        "ap2d",
        [
            [24.227517, 35.895165, 40.975078],
            [23.780892, 30.741094, 36.615896],
            [22.064716, 33.525286, 38.296121],
            [21.686474, 28.108462, 33.650069],
        ],
    ),
    (
        "pedestrian",
        "ap2d",
        [
            [21.223575, 22.037099, 25.438460],
            [15.638179, 14.899351, 19.145646],
            [20.954318, 21.003511, 23.594272],
            [15.308060, 13.714392, 16.874648],
        ],
    ),
    (
        "cyclist",
        "ap2d",
        [
            [17.535734, 20.735261, 20.504095],
            [10.162656, 15.377591, 16.601634],
            [17.516962, 19.868167, 19.685337],
            [10.141370, 14.609670, 15.798199],
        ],
    ),
    (
        "car",
        "apbev",
        [
            [12.262212, 24.792608, 28.907274],
            [11.808273, 17.323608, 21.944933],
            [0.0, 0.0, 0.0],
            [0.0, 0.0, 0.0],
        ],
    ),
    (
        "pedestrian",
        "apbev",
        [
            [12.714466, 12.675335, 13.710346],
            [4.936500, 4.201652, 5.433593],
            [0.0, 0.0, 0.0],
            [0.0, 0.0, 0.0],
        ],
    ),
    (
        "cyclist",
        "apbev",
        [
            [11.998662, 14.397254, 13.901706],
            [4.917322, 6.975119, 7.534569],
            [0.0, 0.0, 0.0],
            [0.0, 0.0, 0.0],
        ],
    ),
    (
        "car",
        "ap3d",
        [
            [7.521490, 19.247652, 22.092671],
            [7.044580, 11.940623, 15.259574],
            [0.0, 0.0, 0.0],
            [0.0, 0.0, 0.0],
        ],
    ),
    (
        "pedestrian",
        "ap3d",
        [
            [12.364407, 12.277024, 13.153765],
            [4.340635, 3.643018, 4.806050],
            [0.0, 0.0, 0.0],
            [0.0, 0.0, 0.0],
        ],
    ),
    (
        "cyclist",
        "ap3d",
        [
            [11.860356, 13.379187, 13.625555],
            [4.554213, 6.558941, 7.081419],
            [0.0, 0.0, 0.0],
            [0.0, 0.0, 0.0],
        ],
    ),
];
