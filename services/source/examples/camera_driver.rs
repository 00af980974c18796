//! A sensor driver that publishes into a running prop3d pipeline through the driver API
//! (`prop3d_source::driver`, docs/driver.md). Its "sensor" is a KITTI object folder: each frame's PNGs
//! are decoded straight into the loaned shared memory, as a camera's DMA would write its buffer, and
//! the Velodyne scan is converted into the loan. Replace `grab_*` with your camera and LIDAR SDK.
//!
//! Start the pipeline without its source, then the driver, on the same bus prefix:
//!
//! ```sh
//! prop3d run --stages depth,ground,proposals,scoring,sink --bus-prefix car &
//! cargo run --release -p prop3d-source --example camera_driver -- \
//!     --bus-prefix car --mode stereo --rate 10 --frames 40
//! ```
//!
//! Options: `--dataset DIR` (a KITTI object split folder; the bundled sample by default), `--mode
//! stereo|lidar|hybrid`, `--rate HZ` (0: as fast as the pipeline takes them, waiting for room),
//! `--frames N`, `--bus-prefix P`.

use std::io::Read;
use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::Context;
use prop3d_config::InputMode;
use prop3d_frames::{LidarPoint, PixelFormat};
use prop3d_source::driver::{Capture, Driver, DriverConfig, Image};
use prop3d_source::{Layout, read_calib};

struct Args {
    dataset: PathBuf,
    mode: InputMode,
    rate: f64,
    frames: u64,
    prefix: String,
}

fn args() -> anyhow::Result<Args> {
    let mut a = Args {
        dataset: prop3d_source::embedded_sample().join("object-val/training"),
        mode: InputMode::Stereo,
        rate: 10.0,
        frames: 20,
        prefix: String::new(),
    };
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        let mut value = || it.next().with_context(|| format!("{flag} needs a value"));
        match flag.as_str() {
            "--dataset" => a.dataset = value()?.into(),
            "--mode" => {
                a.mode = match value()?.as_str() {
                    "stereo" => InputMode::Stereo,
                    "lidar" => InputMode::Lidar,
                    "hybrid" => InputMode::Hybrid,
                    m => anyhow::bail!("--mode {m}: stereo, lidar or hybrid"),
                }
            }
            "--rate" => a.rate = value()?.parse().context("--rate")?,
            "--frames" => a.frames = value()?.parse().context("--frames")?,
            "--bus-prefix" => a.prefix = value()?,
            f => anyhow::bail!("unknown option {f}"),
        }
    }
    Ok(a)
}

/// The camera: writes frame `id`'s rectified images into `left` and `right` (empty in LIDAR mode).
fn grab_images(dir: &Path, id: &str, left: &mut [u8], right: &mut [u8]) -> anyhow::Result<()> {
    prop3d_kitti::decode_png_into(&dir.join("image_2").join(format!("{id}.png")), left)?;
    if !right.is_empty() {
        prop3d_kitti::decode_png_into(&dir.join("image_3").join(format!("{id}.png")), right)?;
    }
    Ok(())
}

/// The LIDAR: reads frame `id`'s sweep into `raw` (reused: no allocation once it has grown).
fn grab_sweep(dir: &Path, id: &str, raw: &mut Vec<u8>) -> anyhow::Result<usize> {
    let path = dir.join("velodyne").join(format!("{id}.bin"));
    raw.clear();
    std::fs::File::open(&path)
        .and_then(|mut f| f.read_to_end(raw))
        .with_context(|| format!("reading {}", path.display()))?;
    anyhow::ensure!(
        raw.len().is_multiple_of(16),
        "{}: not whole points",
        path.display()
    );
    Ok(raw.len() / 16)
}

fn main() -> anyhow::Result<()> {
    let a = args()?;
    prop3d_bus::install_signal_handlers();
    let ids: Vec<String> = std::fs::read_dir(a.dataset.join("image_2"))
        .with_context(|| format!("listing {}", a.dataset.display()))?
        .filter_map(|e| e.ok())
        .filter_map(|e| {
            let name = e.file_name().into_string().ok()?;
            name.strip_suffix(".png").map(str::to_owned)
        })
        .collect::<std::collections::BTreeSet<_>>()
        .into_iter()
        .collect();
    anyhow::ensure!(!ids.is_empty(), "{}: no image_2/*.png", a.dataset.display());
    let bus = prop3d_bus::Bus::with_prefix("camera-driver", &a.prefix)?;
    let mut driver = Driver::open(&bus, DriverConfig::new(a.mode))?;
    let period = (a.rate > 0.0).then(|| Duration::from_secs_f64(1.0 / a.rate));
    let mut raw = Vec::new();
    for k in 0..a.frames {
        if prop3d_bus::shutdown_requested() {
            break;
        }
        let id = &ids[(k % ids.len() as u64) as usize];
        let capture = Capture::now().with_sample_id(id.parse().unwrap_or(u64::MAX));
        // A sensor at a fixed rate drops a frame the pipeline has no room for; a file can wait.
        let frame = match period {
            Some(_) => driver.begin(capture),
            None => driver.begin_waiting(capture),
        };
        if let Some(mut frame) = frame {
            let calib = read_calib(
                Layout::Object,
                &a.dataset.join("calib").join(format!("{id}.txt")),
            )?;
            let sent = (|| -> anyhow::Result<()> {
                if matches!(a.mode, InputMode::Lidar | InputMode::Hybrid) {
                    let n = grab_sweep(&a.dataset, id, &mut raw)?;
                    frame.lidar(n, calib, |points: &mut [LidarPoint]| {
                        for (p, rec) in points.iter_mut().zip(raw.chunks_exact(16)) {
                            let g = |i: usize| {
                                f32::from_le_bytes([rec[i], rec[i + 1], rec[i + 2], rec[i + 3]])
                            };
                            *p = LidarPoint {
                                x: g(0),
                                y: g(4),
                                z: g(8),
                                reflectance: g(12),
                            };
                        }
                        Ok::<(), std::convert::Infallible>(())
                    })?;
                }
                let (w, h, c) =
                    prop3d_kitti::png_info(&a.dataset.join("image_2").join(format!("{id}.png")))?;
                let format = if c == 3 {
                    PixelFormat::Rgb8
                } else {
                    PixelFormat::Gray8
                };
                let image = Image {
                    width: w,
                    height: h,
                    format,
                };
                frame.stereo(image, calib, |l, r| {
                    grab_images(&a.dataset, id, l, r).map_err(|e| e.to_string())
                })?;
                Ok(())
            })();
            match sent {
                Ok(()) => frame.commit()?,
                Err(e) => frame.reject(&format!("{e:#}")),
            }
        }
        if let Some(p) = period {
            std::thread::sleep(p);
        }
    }
    let s = *driver.stats();
    driver.finish();
    println!(
        "driver: {} frames sent, {} skipped (pipeline full), {} rejected",
        s.frames_out, s.skipped, s.rejected
    );
    Ok(())
}
