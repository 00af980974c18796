//! SGM tests on synthetic pairs built in the test: the fast matcher against the scalar oracle, recovery
//! of a known sub-pixel shift, occlusion removal by the left-right check, and named errors.

use prop3d_depth::DepthError;
use prop3d_depth::sgm::{
    INVALID_DISP, Paths, Search, Sgm, SgmConfig, SimdChoice, pyramid, reference,
};

/// xorshift64*: deterministic test noise.
struct Rng(u64);
impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_f491_4f6c_dd1d)
    }
    fn unit(&mut self) -> f32 {
        (self.next() >> 40) as f32 / (1u64 << 24) as f32
    }
}

/// A smooth random texture `t(u, v)`, sampled bilinearly from a coarse random grid.
struct Texture {
    g: Vec<f32>,
    gw: usize,
    gh: usize,
    cell: f32,
}
impl Texture {
    fn new(seed: u64, w: usize, h: usize, cell: f32) -> Self {
        let mut rng = Rng(seed | 1);
        let gw = (w as f32 / cell) as usize + 4;
        let gh = (h as f32 / cell) as usize + 4;
        let g = (0..gw * gh).map(|_| rng.unit() * 255.0).collect();
        Self { g, gw, gh, cell }
    }
    fn at(&self, u: f32, v: f32) -> f32 {
        let (gu, gv) = (u / self.cell + 1.0, v / self.cell + 1.0);
        let (i, j) = (gu.floor() as usize, gv.floor() as usize);
        let (fu, fv) = (gu - gu.floor(), gv - gv.floor());
        let i = i.min(self.gw - 2);
        let j = j.min(self.gh - 2);
        let g = |a: usize, b: usize| self.g[b * self.gw + a];
        let top = g(i, j) * (1.0 - fu) + g(i + 1, j) * fu;
        let bot = g(i, j + 1) * (1.0 - fu) + g(i + 1, j + 1) * fu;
        top * (1.0 - fv) + bot * fv
    }
}

fn quant(v: f32) -> u8 {
    v.round().clamp(0.0, 255.0) as u8
}

/// A pair whose true disparity is `disp(x, y)` (right(x - d) = left(x)), rendered by inverse lookup
/// from the textures of each layer; layers later in `layers` are in front.
fn render(
    w: usize,
    h: usize,
    seed: u64,
    noise: f32,
    disp_of: impl Fn(f32, f32) -> f32,
) -> (Vec<u8>, Vec<u8>) {
    let tex = Texture::new(seed, w + 64, h, 2.5);
    let mut rng = Rng(seed.wrapping_mul(7) | 1);
    let mut l = vec![0u8; w * h];
    let mut r = vec![0u8; w * h];
    for y in 0..h {
        for x in 0..w {
            let n = (rng.unit() - 0.5) * noise;
            l[y * w + x] = quant(tex.at(x as f32 + 32.0, y as f32) + n);
        }
    }
    // Right image: for each right pixel, the frontmost (largest disparity) left point that lands on it.
    for y in 0..h {
        for xr in 0..w {
            let mut best: Option<(f32, f32)> = None; // (disparity, left u)
            for xl in 0..w + 64 {
                let d = disp_of(xl as f32, y as f32);
                let u = xr as f32 + d; // left coordinate that maps to xr
                if (u - xl as f32).abs() < 0.5 && best.is_none_or(|(bd, _)| d > bd) {
                    best = Some((d, u));
                }
            }
            let u = best
                .map(|(_, u)| u)
                .unwrap_or(xr as f32 + disp_of(xr as f32, y as f32));
            let n = (rng.unit() - 0.5) * noise;
            r[y * w + xr] = quant(tex.at(u + 32.0, y as f32) + n);
        }
    }
    (l, r)
}

/// The first pixel whose bits differ between two maps.
fn first_diff(got: &[f32], want: &[f32]) -> Option<usize> {
    got.iter()
        .zip(want)
        .position(|(a, b)| a.to_bits() != b.to_bits())
}

fn raw_cfg(nd: usize, paths: Paths) -> SgmConfig {
    SgmConfig {
        num_disparities: nd,
        search: Search::Full,
        paths,
        speckle_size: 0,
        median: false,
        fill_holes: false,
        ..SgmConfig::default()
    }
}

fn reference_raw(l: &[u8], r: &[u8], w: usize, h: usize, cfg: &SgmConfig) -> Vec<f32> {
    let cl = reference::census(l, w, h);
    let cr = reference::census(r, w, h);
    let cost = reference::cost_volume(&cl, &cr, w, h, cfg.num_disparities);
    let sum = reference::aggregate(l, &cost, w, h, cfg);
    reference::select(&sum, w, h, cfg)
}

#[test]
fn fast_matches_reference_on_random_images() {
    let mut rng = Rng(99);
    for case in 0..6u64 {
        let (w, h) = (
            37 + (rng.next() % 40) as usize,
            9 + (rng.next() % 20) as usize,
        );
        let nd = [32usize, 64, 32, 96, 64, 32][case as usize];
        let paths = if case % 2 == 0 {
            Paths::Four
        } else {
            Paths::Eight
        };
        // Half the cases: pure noise; half: a shifted texture with noise (meaningful matches).
        let (l, r) = if case < 3 {
            let l: Vec<u8> = (0..w * h).map(|_| rng.next() as u8).collect();
            let r: Vec<u8> = (0..w * h).map(|_| rng.next() as u8).collect();
            (l, r)
        } else {
            render(w, h, case, 8.0, |x, _| 3.0 + x * 0.1)
        };
        for simd in [SimdChoice::Portable, SimdChoice::Avx2, SimdChoice::Auto] {
            let mut cfg = raw_cfg(nd, paths);
            cfg.simd = simd;
            cfg.uniqueness = (case * 5) as u8;
            cfg.p2_gamma = if case == 4 { 0 } else { 32 };
            let want = reference_raw(&l, &r, w, h, &cfg);
            let mut sgm = Sgm::new(w, h, cfg.clone()).expect("config");
            let mut got = vec![0f32; w * h];
            sgm.compute_raw(&l, &r, &mut got).expect("compute");
            for (i, (a, b)) in got.iter().zip(&want).enumerate() {
                assert!(
                    a.to_bits() == b.to_bits(),
                    "case {case} {w}x{h} nd {nd} {paths:?} {:?}: pixel ({}, {}) fast {a} reference {b}",
                    sgm.isa(),
                    i % w,
                    i / w
                );
            }
            // The post-processed outputs agree too (same filters after the same raw map).
            let mut full = vec![0f32; w * h];
            let mut cfg_post = cfg.clone();
            cfg_post.speckle_size = 10;
            cfg_post.median = true;
            cfg_post.fill_holes = true;
            let mut sgm = Sgm::new(w, h, cfg_post.clone()).expect("config");
            sgm.compute(&l, &r, &mut full).expect("compute");
            let want = reference::sgm(&l, &r, w, h, &cfg_post).expect("reference");
            assert_eq!(full, want, "case {case}: post-processed maps differ");
        }
    }
}

/// The fast SGM splits its work by the rayon thread count it is built under (column stripes, upper
/// row blocks swept bottom-up and lower ones top-down, each starting from a vertical-path state
/// carried across its boundary; 3, 5 and 8 threads give several blocks on both sides): every count
/// gives the reference's map, bit for bit.
#[test]
fn fast_matches_reference_for_every_thread_count() {
    let (w, h) = (71, 23);
    let (l, r) = render(w, h, 7, 8.0, |x, y| 4.0 + x * 0.08 + y * 0.05);
    for paths in [Paths::Four, Paths::Eight] {
        let cfg = raw_cfg(64, paths);
        let want = reference_raw(&l, &r, w, h, &cfg);
        for threads in [1, 2, 3, 5, 8] {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .expect("pool");
            let got = pool.install(|| {
                let mut sgm = Sgm::new(w, h, cfg.clone()).expect("config");
                let mut got = vec![0f32; w * h];
                sgm.compute_raw(&l, &r, &mut got).expect("compute");
                got
            });
            assert_eq!(
                first_diff(&got, &want),
                None,
                "{paths:?}, {threads} threads: first differing pixel"
            );
        }
    }
}

#[test]
fn recovers_a_subpixel_shift_of_a_textured_plane() {
    let (w, h) = (160, 48);
    for &d in &[5.0f32, 9.3, 17.75] {
        let (l, r) = render(w, h, 7, 0.0, |_, _| d);
        let mut sgm = Sgm::new(w, h, raw_cfg(32, Paths::Four)).expect("config");
        let mut out = vec![0f32; w * h];
        sgm.compute_raw(&l, &r, &mut out).expect("compute");
        // Interior pixels (away from the left border where x - d < 0 and the census borders).
        let mut errs: Vec<f32> = Vec::new();
        for y in 4..h - 4 {
            for x in 40..w - 5 {
                let v = out[y * w + x];
                assert!(
                    v >= 0.0,
                    "d {d}: pixel ({x},{y}) invalid on a fully visible plane"
                );
                errs.push((v - d).abs());
            }
        }
        let mean = errs.iter().sum::<f32>() / errs.len() as f32;
        let max = errs.iter().copied().fold(0.0, f32::max);
        eprintln!("d {d}: mean {mean} max {max}");
        assert!(mean <= 0.25, "d {d}: mean error {mean} px > 0.25");
        assert!(max <= 0.6, "d {d}: max error {max} px");
    }
}

#[test]
fn left_right_check_removes_occluded_pixels() {
    // Background at disparity 4, a foreground block at disparity 16 over x in [80, 130) (left image).
    let (w, h) = (200, 40);
    let fg = |x: f32, y: f32| (80.0..130.0).contains(&x) && (8.0..32.0).contains(&y);
    let disp = |x: f32, y: f32| if fg(x, y) { 16.0 } else { 4.0 };
    let (l, r) = render(w, h, 11, 2.0, disp);
    let mut cfg = raw_cfg(32, Paths::Four);
    cfg.uniqueness = 0;
    let mut sgm = Sgm::new(w, h, cfg.clone()).expect("config");
    let mut out = vec![0f32; w * h];
    sgm.compute_raw(&l, &r, &mut out).expect("compute");
    // Left pixels whose scene point is hidden in the right view: background x in [68, 80) (its right
    // position x - 4 falls under the foreground, which covers right x in [64, 114)).
    let (mut occ, mut occ_removed, mut occ_wrong, mut vis, mut vis_ok) = (0, 0, 0, 0, 0);
    for y in 12..28 {
        for x in 40..190 {
            let v = out[y * w + x];
            if (69..79).contains(&x) {
                occ += 1;
                occ_removed += usize::from(v == INVALID_DISP);
                occ_wrong += usize::from(v >= 0.0 && (v - 4.0).abs() > 2.0);
            } else if !(66..83).contains(&x) && !(127..133).contains(&x) {
                vis += 1;
                vis_ok += usize::from(v >= 0.0 && (v - disp(x as f32, y as f32)).abs() <= 1.0);
            }
        }
    }
    let removed = occ_removed as f32 / occ as f32;
    let kept = vis_ok as f32 / vis as f32;
    // The band's edge pixels keep near-background estimates (a valid guess); what must not survive is a
    // wrong one.
    assert!(
        removed >= 0.75,
        "only {:.0}% of occluded pixels removed",
        removed * 100.0
    );
    assert!(
        occ_wrong * 20 <= occ,
        "{occ_wrong} of {occ} occluded pixels kept a wrong disparity"
    );
    assert!(
        kept >= 0.95,
        "only {:.0}% of visible pixels kept and correct",
        kept * 100.0
    );
    // Without the check, the occluded band gets (wrong) estimates.
    cfg.lr_max_diff = -1;
    let mut sgm = Sgm::new(w, h, cfg).expect("config");
    sgm.compute_raw(&l, &r, &mut out).expect("compute");
    let filled = (12..28)
        .flat_map(|y| (69..79).map(move |x| (x, y)))
        .filter(|&(x, y)| out[y * w + x] >= 0.0)
        .count();
    assert!(
        filled as f32 >= 0.9 * occ as f32,
        "without the check the band should be matched"
    );
}

#[test]
fn bad_frames_and_configs_give_named_errors() {
    let mut sgm = Sgm::new(64, 32, SgmConfig::default()).expect("config");
    let img = vec![0u8; 64 * 32];
    let mut out = vec![0f32; 64 * 32];
    let err = sgm
        .compute(&img[..100], &img, &mut out)
        .expect_err("short left image");
    assert!(matches!(
        err,
        DepthError::BadSize {
            what: "left image",
            expected: 2048,
            actual: 100,
            ..
        }
    ));
    assert!(err.to_string().contains("left image"), "{err}");
    let err = sgm
        .compute(&img, &img, &mut out[..5])
        .expect_err("short output");
    assert!(matches!(
        err,
        DepthError::BadSize {
            what: "disparity map",
            ..
        }
    ));

    let cfg = SgmConfig {
        p2: 200,
        ..SgmConfig::default()
    };
    let err = Sgm::new(64, 32, cfg).expect_err("p2 too large");
    assert!(
        matches!(
            err,
            DepthError::BadConfig {
                field: "p2",
                value: 200,
                ..
            }
        ),
        "{err}"
    );
    let cfg = SgmConfig {
        num_disparities: 1,
        ..SgmConfig::default()
    };
    assert!(matches!(
        Sgm::new(64, 32, cfg),
        Err(DepthError::BadConfig {
            field: "num_disparities",
            ..
        })
    ));
}

/// The windowed oracle with one window of every disparity (start 0, 32 disparities) is the textbook
/// reference, bit for bit: the infinity outside a window changes nothing when nothing is outside.
#[test]
fn windowed_oracle_with_every_disparity_is_the_reference() {
    let (w, h) = (53, 17);
    let (l, r) = render(w, h, 11, 8.0, |x, y| 4.0 + x * 0.1 + y * 0.05);
    let mut cfg = raw_cfg(32, Paths::Four);
    cfg.lr_max_diff = -1;
    let want = reference_raw(&l, &r, w, h, &cfg);
    let got = pyramid::reference_windowed(&l, &r, w, h, &cfg, &vec![0; w * h]);
    assert_eq!(got.len(), want.len());
    for (i, (a, b)) in got.iter().zip(&want).enumerate() {
        assert_eq!(a.to_bits(), b.to_bits(), "pixel ({}, {})", i % w, i / w);
    }
}

/// The fast fine pass over windows that move between neighbours (by 0, a few lanes, more than a
/// window) equals the windowed oracle bit for bit, on every instruction set and thread count.
#[test]
fn coarse_to_fine_fine_pass_matches_the_windowed_oracle() {
    let mut rng = Rng(5);
    for case in 0..4u64 {
        let (w, h) = (
            41 + (rng.next() % 40) as usize,
            9 + (rng.next() % 16) as usize,
        );
        let nd = [64usize, 128, 64, 128][case as usize];
        let (l, r) = if case == 0 {
            let l: Vec<u8> = (0..w * h).map(|_| rng.next() as u8).collect();
            let r: Vec<u8> = (0..w * h).map(|_| rng.next() as u8).collect();
            (l, r)
        } else {
            render(w, h, case, 6.0, |x, y| 5.0 + x * 0.3 + y * 0.2)
        };
        let limit = (nd - pyramid::WIN) as u64;
        // Starts in 2x2 blocks as the guide makes them, every fourth block jumping anywhere, the rest
        // moving by up to 3 from a smooth ramp.
        let starts: Vec<u16> = (0..w * h)
            .map(|i| {
                let (x, y) = ((i % w) as u64, (i / w) as u64);
                let mut b = Rng((x / 2 + 1000 * (y / 2) + case) * 2 + 1);
                let v = if b.next().is_multiple_of(4) {
                    b.next() % (limit + 1)
                } else {
                    ((x + y) / 3 + b.next() % 4).min(limit)
                };
                v as u16
            })
            .collect();
        let mut cfg = raw_cfg(nd, Paths::Four);
        cfg.search = Search::CoarseToFine;
        cfg.p2_gamma = if case == 2 { 0 } else { 32 };
        let want = pyramid::reference_windowed(&l, &r, w, h, &cfg, &starts);
        for simd in [SimdChoice::Portable, SimdChoice::Avx2, SimdChoice::Auto] {
            for threads in [1, 2, 3] {
                let pool = rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .build()
                    .expect("pool");
                let cfg = SgmConfig {
                    simd,
                    ..cfg.clone()
                };
                let got = pool.install(|| {
                    let mut sgm = Sgm::new(w, h, cfg).expect("config");
                    let mut got = vec![0f32; w * h];
                    sgm.compute_fine_raw(&l, &r, &starts, &mut got)
                        .expect("compute");
                    got
                });
                assert_eq!(
                    first_diff(&got, &want),
                    None,
                    "case {case} {w}x{h} nd {nd} {simd:?} {threads} threads: first differing pixel"
                );
            }
        }
    }
}

/// Coarse-to-fine end to end on a slanted textured plane with a nearer box in front (a 35-pixel
/// step): the guide puts each pixel's window around its true disparity on both sides of the step, and
/// the map is as dense and as right as the full search's.
#[test]
fn coarse_to_fine_follows_a_scene_with_a_step_like_the_full_search() {
    let (w, h) = (160, 48);
    let inside = |x: f32, y: f32| (60.0..110.0).contains(&x) && (10.0..40.0).contains(&y);
    let disp = |x: f32, y: f32| {
        if inside(x, y) {
            41.0
        } else {
            6.0 + x * 0.05 + y * 0.1
        }
    };
    let (l, r) = render(w, h, 3, 4.0, disp);
    // 64 disparities: a 2x2 coarse level; 128: 4x4.
    for nd in [64, 128] {
        step_scene_case(&l, &r, w, h, nd, &disp);
    }
}

fn step_scene_case(
    l: &[u8],
    r: &[u8],
    w: usize,
    h: usize,
    nd: usize,
    disp: &dyn Fn(f32, f32) -> f32,
) {
    let full_cfg = SgmConfig {
        num_disparities: nd,
        search: Search::Full,
        fill_holes: false,
        ..SgmConfig::default()
    };
    let ctf_cfg = SgmConfig {
        search: Search::CoarseToFine,
        ..full_cfg.clone()
    };
    // (valid pixels, valid pixels within a pixel of the truth) over the interior, per matcher.
    let score = |d: &[f32]| {
        let (mut n, mut good) = (0, 0);
        for y in 6..h - 6 {
            for x in 40..w - 6 {
                let v = d[y * w + x];
                if v > 0.0 {
                    n += 1;
                    good += usize::from((v - disp(x as f32, y as f32)).abs() <= 1.0);
                }
            }
        }
        (n, good)
    };
    let mut a = vec![0f32; w * h];
    let mut b = vec![0f32; w * h];
    Sgm::new(w, h, full_cfg)
        .expect("config")
        .compute(l, r, &mut a)
        .expect("full");
    let mut ctf = Sgm::new(w, h, ctf_cfg).expect("config");
    ctf.compute(l, r, &mut b).expect("coarse-to-fine");
    // The windows follow the scene: around 41 on the box, around the plane's 7-15 elsewhere.
    let starts = ctf.window_starts().expect("coarse-to-fine has starts");
    let covers = |x: usize, y: usize| {
        let s = f32::from(starts[y * w + x]);
        let t = disp(x as f32, y as f32);
        t > s && t < s + (pyramid::WIN - 1) as f32
    };
    assert!(
        covers(85, 25) && covers(30, 25) && covers(140, 5),
        "windows around the truth"
    );
    let ((na, ga), (nb, gb)) = (score(&a), score(&b));
    eprintln!("{nd} disparities: full {ga}/{na}, coarse-to-fine {gb}/{nb}");
    assert!(
        na > 3000 && ga * 100 >= na * 75,
        "full search: {ga} of {na}"
    );
    assert!(
        nb * 100 >= na * 90,
        "coarse-to-fine: {nb} valid against {na}"
    );
    assert!(
        gb * na * 100 >= ga * nb * 97,
        "coarse-to-fine: {gb} of {nb} within a pixel, full {ga} of {na}"
    );
}

/// A coarse-to-fine configuration that cannot have a coarse level is refused, naming the field.
#[test]
fn coarse_to_fine_configs_are_checked() {
    let ctf = SgmConfig {
        search: Search::CoarseToFine,
        ..SgmConfig::default()
    };
    let bad = [
        (
            "num_disparities",
            SgmConfig {
                num_disparities: 96,
                ..ctf.clone()
            },
        ),
        (
            "paths",
            SgmConfig {
                paths: Paths::Eight,
                ..ctf.clone()
            },
        ),
        (
            "uniqueness",
            SgmConfig {
                uniqueness: 10,
                ..ctf.clone()
            },
        ),
    ];
    for (field, cfg) in bad {
        let e = Sgm::new(64, 32, cfg).expect_err(field);
        assert!(e.to_string().contains(field), "{field}: {e}");
    }
    let full = SgmConfig {
        search: Search::Full,
        ..SgmConfig::default()
    };
    let mut sgm = Sgm::new(64, 32, full).expect("full");
    let (l, mut d) = (vec![0u8; 64 * 32], vec![0f32; 64 * 32]);
    let e = sgm
        .compute_fine_raw(&l, &l, &vec![0; 64 * 32], &mut d)
        .expect_err("full search has no fine pass");
    assert!(e.to_string().contains("search"), "{e}");
}
