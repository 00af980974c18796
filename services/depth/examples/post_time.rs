//! Times each post-processing step (speckle filter, median, hole filling) on the raw SGM map of one KITTI
//! pair and prints their p50, and the p50 of the whole [`PostProcessor::run`].
//!
//! `cargo run --release -p prop3d-depth --example post_time -- [iterations]`

use prop3d_depth::cli::read_gray;
use prop3d_depth::sgm::post::{PostProcessor, fill_holes};
use prop3d_depth::sgm::{Sgm, SgmConfig};
use std::time::Instant;

fn main() -> anyhow::Result<()> {
    let iters: usize = std::env::args()
        .nth(1)
        .map(|s| s.parse())
        .transpose()?
        .unwrap_or(30)
        .max(1);
    let root =
        prop3d_kitti::kitti_root().ok_or_else(|| anyhow::anyhow!("shared/data/kitti not found"))?;
    let dir = root.join("object/training");
    let (l, w, h) = read_gray(&dir.join("image_2/000107.png"))?;
    let (r, _, _) = read_gray(&dir.join("image_3/000107.png"))?;
    let cfg = SgmConfig::default();
    let mut sgm = Sgm::new(w, h, cfg.clone())?;
    let mut raw = vec![0f32; w * h];
    sgm.compute_raw(&l, &r, &mut raw)?;
    let mut post = PostProcessor::new(w, h);
    let mut map = raw.clone();
    // Per step: speckle, median, fill, the whole run.
    let mut t: [Vec<f64>; 4] = Default::default();
    for _ in 0..iters {
        map.copy_from_slice(&raw);
        let a = Instant::now();
        post.speckle(&mut map, cfg.speckle_size, cfg.speckle_range);
        let b = Instant::now();
        post.median(&mut map);
        let c = Instant::now();
        fill_holes(&mut map, w, h);
        let d = Instant::now();
        map.copy_from_slice(&raw);
        let e = Instant::now();
        post.run(&mut map, &cfg);
        let ms = |x: std::time::Duration| x.as_secs_f64() * 1e3;
        t[0].push(ms(b - a));
        t[1].push(ms(c - b));
        t[2].push(ms(d - c));
        t[3].push(ms(e.elapsed()));
    }
    print!(
        "post {w}x{h} threads {} (n={iters}) p50:",
        rayon::current_num_threads()
    );
    for (name, v) in ["speckle", "median", "fill", "run"]
        .iter()
        .zip(t.iter_mut())
    {
        v.sort_by(f64::total_cmp);
        print!("  {name} {:.2} ms", v[v.len() / 2]);
    }
    println!();
    Ok(())
}
