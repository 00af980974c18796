//! Per-part timing of the ground stage's stereo path on one real frame (its depth frame by the depth
//! stage's processor; minimum over 50 runs): a quick profile for development; the criterion bench
//! `benches/ground.rs` is the reported number.
//! `cargo run --release -p prop3d-pipeline --example ground_timing`

/// Process CPU time (all threads), less sensitive than wall time to other processes on a shared VM.
struct Instant(f64);
impl Instant {
    fn now() -> Self {
        let mut ts = libc::timespec {
            tv_sec: 0,
            tv_nsec: 0,
        };
        // SAFETY: clock_gettime writes one timespec through a valid pointer.
        unsafe { libc::clock_gettime(libc::CLOCK_PROCESS_CPUTIME_ID, &mut ts) };
        Self(ts.tv_sec as f64 + ts.tv_nsec as f64 * 1e-9)
    }
    fn elapsed(&self) -> Elapsed {
        Elapsed(Self::now().0 - self.0)
    }
}
struct Elapsed(f64);
impl Elapsed {
    fn as_secs_f64(&self) -> f64 {
        self.0
    }
}

use prop3d_config::InputMode;
use prop3d_ground::cli::load_model;
use prop3d_ground::data::DepthFrames;
use prop3d_ground::slic::Slic;
use prop3d_ground::{GroundConfig, GroundEstimator};
use prop3d_pipeline::{OfflineFrames, PlaneSource, Sections};

fn p50(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[0]
}

fn main() -> anyhow::Result<()> {
    let kitti = prop3d_kitti::kitti_root().ok_or_else(|| anyhow::anyhow!("no kitti"))?;
    let obj = kitti.join("object/training");
    let mut frames = OfflineFrames::new(Sections::default(), PlaneSource::Estimate);
    let frame = frames.depth_frame(&obj, "000035", InputMode::Stereo, None)?;
    let cam = frame.camera()?;
    let input = frame.stereo_input()?;
    let (width, height) = frame.size();
    let (image, disp) = (input.image, input.disparity.unwrap_or_default());
    let cfg = GroundConfig::default();
    let mut slic = Slic::new(cfg.slic, width, height)?;
    let mut est = GroundEstimator::new(cfg, load_model(None)?, width, height)?;
    let (mut a, mut b, mut c) = (Vec::new(), Vec::new(), Vec::new());
    for _ in 0..50 {
        let t = Instant::now();
        slic.segment(image, 3, Some(disp))?;
        a.push(t.elapsed().as_secs_f64() * 1e3);
        let t = Instant::now();
        est.compute_features(&input, &cam)?;
        b.push(t.elapsed().as_secs_f64() * 1e3);
        let t = Instant::now();
        est.process_stereo(0, &input, &cam)?;
        c.push(t.elapsed().as_secs_f64() * 1e3);
    }
    println!(
        "CPU min ms: slic {:.2}  slic+features {:.2}  stereo total {:.2}",
        p50(a),
        p50(b),
        p50(c)
    );
    for it in [1u32, 2, 4] {
        let mut s = Slic::new(
            prop3d_ground::slic::SlicConfig {
                iterations: it,
                ..cfg.slic
            },
            width,
            height,
        )?;
        let mut v = Vec::new();
        for _ in 0..30 {
            let t = Instant::now();
            s.segment(image, 3, Some(disp))?;
            v.push(t.elapsed().as_secs_f64() * 1e3);
        }
        println!("slic iterations {it}: min {:.2} ms", p50(v));
    }
    Ok(())
}
