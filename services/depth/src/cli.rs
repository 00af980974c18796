//! Offline commands: `prop3d depth` (one frame through the depth stage's processor -> KITTI disparity PNG
//! + point clouds) and `prop3d
//! depth-eval` (D1 / density on the KITTI frames with ground-truth disparity).

use crate::config::{DepthConfig, Mode};
use crate::eval::{D1Counts, d1_counts};
use crate::sgm::{INVALID_DISP, Sgm, SgmConfig, rgb_to_gray};
use crate::stage::{DepthInput, DepthProcessor};
use anyhow::{Context, bail};
use prop3d_frames::{Calib, FrameHeader, LidarHeader, LidarPoint, PixelFormat, StereoHeader};
use prop3d_geometry::Calibration;
use prop3d_kitti::Image;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// `prop3d depth`: disparity and point clouds of one frame.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Left (image_2) rectified image, PNG.
    #[arg(long)]
    pub left: Option<PathBuf>,
    /// Right (image_3) rectified image, PNG.
    #[arg(long)]
    pub right: Option<PathBuf>,
    /// Calibration: object layout (P2, P3, R0_rect, Tr_velo_to_cam), stereo-2015 calib_cam_to_cam, or
    /// odometry / stereo-2012 (P0..P3; the colour pair is used).
    #[arg(long)]
    pub calib: PathBuf,
    /// Output disparity, KITTI PNG (uint16, disparity * 256, 0 = invalid).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Output cloud, float32 little-endian `x y z intensity` in rectified camera coordinates: the stereo
    /// cloud (stereo and hybrid mode) or the LIDAR cloud (lidar mode).
    #[arg(long)]
    pub cloud: Option<PathBuf>,
    /// Velodyne scan (.bin) for the LIDAR cloud.
    #[arg(long)]
    pub velodyne: Option<PathBuf>,
    /// Output LIDAR cloud in hybrid mode (same format as --cloud).
    #[arg(long)]
    pub lidar_cloud: Option<PathBuf>,
    /// Depth configuration TOML (defaults otherwise).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Mode; default: hybrid with --velodyne and images, lidar with --velodyne only, else stereo.
    #[arg(long, value_enum)]
    pub mode: Option<Mode>,
}

/// Reads a calibration in any of the KITTI layouts this project uses.
pub fn read_any_calib(path: &Path) -> anyhow::Result<Calibration> {
    let object = prop3d_kitti::read_object_calib(path);
    if let Ok(c) = object {
        return Ok(c);
    }
    if let Ok(c) = prop3d_kitti::read_cam_to_cam_calib(path, None) {
        return Ok(c);
    }
    if let Ok(c) = prop3d_kitti::read_odometry_calib(path).and_then(|o| o.color()) {
        return Ok(c);
    }
    object
        .map_err(anyhow::Error::from)
        .with_context(|| format!("calibration {} is in no known KITTI layout", path.display()))
}

fn load_config(path: Option<&Path>) -> anyhow::Result<DepthConfig> {
    match path {
        Some(p) => Ok(DepthConfig::read(p)?),
        None => Ok(DepthConfig::default()),
    }
}

/// Reads a PNG as grey (RGB converted with [`rgb_to_gray`]).
pub fn read_gray(path: &Path) -> anyhow::Result<(Vec<u8>, usize, usize)> {
    let img = prop3d_kitti::read_png(path)?;
    let (w, h) = (img.width as usize, img.height as usize);
    let data = match img.channels {
        1 => img.data,
        3 => {
            let mut g = vec![0u8; w * h];
            rgb_to_gray(&img.data, &mut g).with_context(|| format!("image {}", path.display()))?;
            g
        }
        c => bail!("image {}: {c} channels, expected 1 or 3", path.display()),
    };
    Ok((data, w, h))
}

/// Writes points as float32 little-endian `x y z intensity` records.
pub fn write_cloud(path: &Path, pts: &[[f32; 4]]) -> anyhow::Result<()> {
    let f = std::fs::File::create(path).with_context(|| format!("create {}", path.display()))?;
    let mut w = std::io::BufWriter::new(f);
    for p in pts {
        for v in p {
            w.write_all(&v.to_le_bytes())?;
        }
    }
    w.flush()
        .with_context(|| format!("write {}", path.display()))
}

/// Runs `prop3d depth`.
/// Reads a PNG as the source publishes it: its bytes (grey or RGB), width, height and pixel format.
fn read_image(path: &Path) -> anyhow::Result<(Vec<u8>, u32, u32, PixelFormat)> {
    let img = prop3d_kitti::read_png(path)?;
    let format = match img.channels {
        1 => PixelFormat::Gray8,
        3 => PixelFormat::Rgb8,
        c => bail!("image {}: {c} channels, expected 1 or 3", path.display()),
    };
    Ok((img.data, img.width, img.height, format))
}

/// `prop3d depth`: the depth stage's own processor ([`DepthProcessor`], as the daemon runs it) on one
/// frame, and its depth frame written out as a KITTI disparity PNG and point clouds.
pub fn run(args: &Args) -> anyhow::Result<()> {
    let cfg = load_config(args.config.as_deref())?;
    let calibration = read_any_calib(&args.calib)?;
    let (p2, p3, r0_rect, tr_velo_to_cam) = calibration.to_arrays();
    let calib = Calib {
        p2,
        p3,
        r0_rect,
        tr_velo_to_cam,
    };
    let have_images = args.left.is_some() || args.right.is_some();
    let mode = args
        .mode
        .or(cfg.mode)
        .unwrap_or(match (have_images, args.velodyne.is_some()) {
            (true, true) => Mode::Hybrid,
            (false, true) => Mode::Lidar,
            _ => Mode::Stereo,
        });
    let frame = FrameHeader::new(0, 0);
    let mut pair = Vec::new();
    let mut stereo = None;
    if mode != Mode::Lidar {
        let (Some(l), Some(r)) = (&args.left, &args.right) else {
            bail!("{mode:?} mode needs --left and --right");
        };
        let (left, w, h, format) = read_image(l)?;
        let (right, rw, rh, rformat) = read_image(r)?;
        if (w, h, format) != (rw, rh, rformat) {
            bail!(
                "left {} is {w}x{h} {format:?} but right {} is {rw}x{rh} {rformat:?}",
                l.display(),
                r.display()
            );
        }
        pair = left;
        pair.extend_from_slice(&right);
        stereo = Some(StereoHeader {
            frame,
            width: w,
            height: h,
            format: format as u32,
            views: 2,
            calib,
        });
    }
    let mut points = Vec::new();
    let mut lidar = None;
    if mode != Mode::Stereo {
        let Some(v) = &args.velodyne else {
            bail!("{mode:?} mode needs --velodyne");
        };
        points = prop3d_kitti::read_velodyne(v)?
            .iter()
            .map(|p| LidarPoint {
                x: p[0],
                y: p[1],
                z: p[2],
                reflectance: p[3],
            })
            .collect();
        lidar = Some(LidarHeader {
            frame,
            n_points: points.len() as u32,
            _reserved: 0,
            calib,
        });
    }
    let input = DepthInput {
        stereo: stereo.as_ref().map(|h| (h, &pair[..])),
        lidar: lidar.as_ref().map(|h| (h, &points[..])),
    };
    let mut processor = DepthProcessor::new(cfg.clone(), mode).context("[depth]")?;
    let mut payload = Vec::new();
    let t0 = Instant::now();
    let header = processor
        .frame_into(frame, &input, &mut payload)
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let ms = t0.elapsed().as_secs_f64() * 1e3;
    let view = prop3d_frames::DepthFrame::view(&header, &payload)?;
    let (stereo_pts, _) = view.stereo_points.as_chunks::<4>();
    let (lidar_pts, _) = view.lidar_points.as_chunks::<4>();
    if mode != Mode::Lidar {
        let (w, h) = (header.width as usize, header.height as usize);
        let valid = view.disparity.iter().filter(|&&d| d > 0.0).count();
        println!(
            "disparity {w}x{h}, {} disparities, {:?}: {:.1} ms (the depth stage's whole frame), {:.1}% valid",
            cfg.sgm.num_disparities,
            processor.isa(),
            ms,
            100.0 * valid as f64 / (w * h).max(1) as f64
        );
        if let Some(out) = &args.out {
            let img = Image {
                width: w as u32,
                height: h as u32,
                channels: 1,
                data: view.disparity.to_vec(),
            };
            prop3d_kitti::write_disparity_png(out, &img)?;
            println!("wrote {}", out.display());
        }
        if let Some(path) = &args.cloud {
            write_cloud(path, stereo_pts)?;
            println!(
                "wrote {} ({} stereo points)",
                path.display(),
                stereo_pts.len()
            );
        }
    }
    if mode != Mode::Stereo {
        let n = lidar_pts.len();
        let out = if mode == Mode::Lidar {
            &args.cloud
        } else {
            &args.lidar_cloud
        };
        match out {
            Some(path) => {
                write_cloud(path, lidar_pts)?;
                println!(
                    "wrote {} ({n} of {} LIDAR points)",
                    path.display(),
                    points.len()
                );
            }
            None => println!(
                "{n} of {} LIDAR points in view (no output path)",
                points.len()
            ),
        }
    }
    Ok(())
}

/// Which frames `prop3d depth-eval` reports.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Split {
    Train,
    Val,
    All,
}

/// `prop3d depth-eval`: D1 and density of the SGM on the KITTI frames with ground-truth disparity.
#[derive(clap::Args, Debug)]
pub struct EvalArgs {
    /// KITTI root (the folder with object/, stereo2015/, stereo2012/); found automatically otherwise.
    #[arg(long)]
    pub kitti: Option<PathBuf>,
    /// Object frames of `stereo2015_to_object.txt` to evaluate (tune on train, report val).
    #[arg(long, value_enum, default_value = "val")]
    pub split: Split,
    /// Depth configuration TOML (its [sgm] section is used).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Evaluate at most this many object frames (0 = all).
    #[arg(long, default_value_t = 0)]
    pub limit: usize,
    /// Print one row per frame.
    #[arg(long)]
    pub per_frame: bool,
    /// Skip the stereo2015 000000_10 / stereo2012 000070_10 extra frames.
    #[arg(long)]
    pub no_extra: bool,
}

/// One evaluated frame.
#[derive(Debug, Clone)]
pub struct EvalRow {
    pub name: String,
    /// With the configured post-processing (hole filling as configured).
    pub counts: D1Counts,
    /// Same frame without hole filling (what the matcher itself is sure of).
    pub counts_nofill: D1Counts,
    pub ms: f64,
}

struct Matchers {
    cfg: SgmConfig,
    cache: Vec<(usize, usize, Sgm, Sgm)>,
}

impl Matchers {
    fn get(&mut self, w: usize, h: usize) -> anyhow::Result<(&mut Sgm, &mut Sgm)> {
        let pos = match self.cache.iter().position(|c| c.0 == w && c.1 == h) {
            Some(p) => p,
            None => {
                let nofill = SgmConfig {
                    fill_holes: false,
                    ..self.cfg.clone()
                };
                let a = Sgm::new(w, h, self.cfg.clone())?;
                let b = Sgm::new(w, h, nofill)?;
                self.cache.push((w, h, a, b));
                self.cache.len() - 1
            }
        };
        let c = &mut self.cache[pos];
        Ok((&mut c.2, &mut c.3))
    }
}

fn eval_pair(
    m: &mut Matchers,
    name: String,
    left: &Path,
    right: &Path,
    gt: &Path,
) -> anyhow::Result<EvalRow> {
    let (l, w, h) = read_gray(left)?;
    let (r, rw, rh) = read_gray(right)?;
    let g = prop3d_kitti::read_disparity_png(gt)?;
    if (rw, rh) != (w, h) || (g.width as usize, g.height as usize) != (w, h) {
        bail!(
            "{name}: left {w}x{h}, right {rw}x{rh} and ground truth {}x{} differ",
            g.width,
            g.height
        );
    }
    let (full, nofill) = m.get(w, h)?;
    let mut d = vec![INVALID_DISP; w * h];
    let t0 = Instant::now();
    full.compute(&l, &r, &mut d).with_context(|| name.clone())?;
    let ms = t0.elapsed().as_secs_f64() * 1e3;
    let counts = d1_counts(&d, &g.data);
    nofill
        .compute(&l, &r, &mut d)
        .with_context(|| name.clone())?;
    let counts_nofill = d1_counts(&d, &g.data);
    Ok(EvalRow {
        name,
        counts,
        counts_nofill,
        ms,
    })
}

/// Evaluates the object frames of `split` (and the two extra stereo frames unless `extra` is false).
/// Returns `(object rows, extra rows)`.
pub fn evaluate(
    root: &Path,
    cfg: &SgmConfig,
    split: Split,
    limit: usize,
    extra: bool,
) -> anyhow::Result<(Vec<EvalRow>, Vec<EvalRow>)> {
    let list = root.join("object/stereo2015_to_object.txt");
    let text =
        std::fs::read_to_string(&list).with_context(|| format!("read {}", list.display()))?;
    let mut m = Matchers {
        cfg: cfg.clone(),
        cache: Vec::new(),
    };
    let obj = root.join("object/training");
    let mut rows = Vec::new();
    // The pairs of the split, for the progress bar (the loop below checks each line).
    let in_split = |l: &&str| {
        let s = l.split_whitespace().nth(2).unwrap_or("");
        !l.starts_with('#')
            && !l.trim().is_empty()
            && match split {
                Split::All => true,
                Split::Train => s == "train",
                Split::Val => s == "val",
            }
    };
    let total = text.lines().filter(in_split).count();
    let total = if limit > 0 { total.min(limit) } else { total } + if extra { 2 } else { 0 };
    let bar = prop3d_telemetry::progress::bar(total as u64, "pairs");
    for (i, line) in text.lines().enumerate() {
        if line.starts_with('#') || line.trim().is_empty() {
            continue;
        }
        let f: Vec<&str> = line.split_whitespace().collect();
        let [stereo_id, id, s] = f.as_slice() else {
            bail!(
                "{}:{}: expected `stereo_id object_id split`",
                list.display(),
                i + 1
            );
        };
        let keep = match split {
            Split::All => true,
            Split::Train => *s == "train",
            Split::Val => *s == "val",
        };
        if !keep {
            continue;
        }
        if limit > 0 && rows.len() >= limit {
            break;
        }
        let png = format!("{id}.png");
        bar.inc();
        rows.push(eval_pair(
            &mut m,
            format!("object {id} ({stereo_id}, {s})"),
            &obj.join("image_2").join(&png),
            &obj.join("image_3").join(&png),
            &obj.join("disp_occ_0").join(&png),
        )?);
    }
    let mut extras = Vec::new();
    if extra {
        bar.inc();
        let s15 = root.join("stereo2015");
        extras.push(eval_pair(
            &mut m,
            "stereo2015 000000_10".into(),
            &s15.join("image_2/000000_10.png"),
            &s15.join("image_3/000000_10.png"),
            &s15.join("disp_occ_0/000000_10.png"),
        )?);
        bar.inc();
        let s12 = root.join("stereo2012");
        extras.push(eval_pair(
            &mut m,
            "stereo2012 000070_10".into(),
            &s12.join("image_0/000070_10.png"),
            &s12.join("image_1/000070_10.png"),
            &s12.join("disp_occ/000070_10.png"),
        )?);
    }
    Ok((rows, extras))
}

fn print_row(name: &str, n: usize, c: &D1Counts, nf: &D1Counts, ms: f64) {
    println!(
        "| {name} | {n} | {:.2} | {:.1} | {:.2} | {:.2} | {:.1} | {:.2} | {ms:.1} |",
        c.d1(),
        c.density(),
        c.epe(),
        nf.d1(),
        nf.density(),
        nf.d1_estimated(),
    );
}

/// Runs `prop3d depth-eval`.
pub fn run_eval(args: &EvalArgs) -> anyhow::Result<()> {
    let cfg = load_config(args.config.as_deref())?;
    let root = match &args.kitti {
        Some(p) => p.clone(),
        None => prop3d_kitti::kitti_root()
            .context("KITTI data not found (pass --kitti or set PROP3D_KITTI)")?,
    };
    let (rows, extras) = evaluate(&root, &cfg.sgm, args.split, args.limit, !args.no_extra)?;
    println!(
        "SGM: {} disparities, {:?} search, {:?} paths, P1 {} P2 {} (gamma {}), uniqueness {}%, LR {}, speckle {}/{}, \
         median {}, fill {}",
        cfg.sgm.num_disparities,
        cfg.sgm.search,
        cfg.sgm.paths,
        cfg.sgm.p1,
        cfg.sgm.p2,
        cfg.sgm.p2_gamma,
        cfg.sgm.uniqueness,
        cfg.sgm.lr_max_diff,
        cfg.sgm.speckle_size,
        cfg.sgm.speckle_range,
        cfg.sgm.median,
        cfg.sgm.fill_holes
    );
    println!(
        "| frames | n | D1 % | density % | EPE px | D1 % (no fill) | density % (no fill) | D1 % of estimated (no fill) | ms/frame |"
    );
    println!("|---|---|---|---|---|---|---|---|---|");
    let mut all = D1Counts::default();
    let mut all_nf = D1Counts::default();
    let mut ms = 0.0;
    for r in &rows {
        if args.per_frame {
            print_row(&r.name, 1, &r.counts, &r.counts_nofill, r.ms);
        }
        all.add(&r.counts);
        all_nf.add(&r.counts_nofill);
        ms += r.ms;
    }
    let split = format!("object {:?} split (pixel-weighted)", args.split).to_lowercase();
    if !rows.is_empty() {
        print_row(&split, rows.len(), &all, &all_nf, ms / rows.len() as f64);
        let mean = |f: fn(&EvalRow) -> f64| rows.iter().map(f).sum::<f64>() / rows.len() as f64;
        println!(
            "| object {:?} split (mean of frames) | {} | {:.2} | | | {:.2} | | | |",
            args.split,
            rows.len(),
            mean(|r| r.counts.d1()),
            mean(|r| r.counts_nofill.d1())
        );
    }
    for r in &extras {
        print_row(&r.name, 1, &r.counts, &r.counts_nofill, r.ms);
    }
    Ok(())
}
