//! Times the SGM on one KITTI pair and prints p50/p99/max.
//!
//! `cargo run --release -p prop3d-depth --example sgm_time -- [iterations] [paths 4|8] [simd auto|avx2|portable] [search coarse-to-fine|full]`

use prop3d_depth::cli::read_gray;
use prop3d_depth::sgm::{Paths, Search, Sgm, SgmConfig, SimdChoice};
use std::time::Instant;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let iters: usize = args.get(1).map(|s| s.parse()).transpose()?.unwrap_or(20);
    let paths = if args.get(2).map(String::as_str) == Some("8") {
        Paths::Eight
    } else {
        Paths::Four
    };
    let simd = match args.get(3).map(String::as_str) {
        Some("portable") => SimdChoice::Portable,
        Some("avx2") => SimdChoice::Avx2,
        _ => SimdChoice::Auto,
    };
    let search = match args.get(4).map(String::as_str) {
        Some("full") => Search::Full,
        _ => Search::CoarseToFine,
    };
    let root =
        prop3d_kitti::kitti_root().ok_or_else(|| anyhow::anyhow!("shared/data/kitti not found"))?;
    let dir = root.join("object/training");
    let (l, w, h) = read_gray(&dir.join("image_2/000107.png"))?;
    let (r, _, _) = read_gray(&dir.join("image_3/000107.png"))?;
    let cfg = SgmConfig {
        paths,
        simd,
        search,
        ..SgmConfig::default()
    };
    let mut sgm = Sgm::new(w, h, cfg)?;
    let mut out = vec![0f32; w * h];
    sgm.compute(&l, &r, &mut out)?;
    let mut t = Vec::with_capacity(iters);
    // Per phase: census, vertical, horizontal, LR check, post.
    let mut phases: [Vec<f64>; 5] = Default::default();
    for _ in 0..iters {
        let t0 = Instant::now();
        sgm.compute(&l, &r, &mut out)?;
        t.push(t0.elapsed().as_secs_f64() * 1e3);
        let p = sgm.timings();
        let all = [p.census, p.vertical, p.horizontal, p.lr_check, p.post];
        for (v, d) in phases.iter_mut().zip(all) {
            v.push(d.as_secs_f64() * 1e3);
        }
    }
    t.sort_by(f64::total_cmp);
    let q = |p: f64| t[((t.len() - 1) as f64 * p).round() as usize];
    println!(
        "sgm {w}x{h} d128 {paths:?} {search:?} {:?} threads {}: min {:.1} ms  p50 {:.1} ms  p99 {:.1} ms  max {:.1} ms  (n={iters})",
        sgm.isa(),
        rayon::current_num_threads(),
        t[0],
        q(0.5),
        q(0.99),
        t[t.len() - 1]
    );
    let med = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let [c, v, hz, lr, post] = &mut phases;
    println!(
        "  phase medians: census {:.1}  vertical {:.1}  horizontal {:.1}  lr-check {:.1}  post {:.1} ms",
        med(c),
        med(v),
        med(hz),
        med(lr),
        med(post)
    );
    Ok(())
}
