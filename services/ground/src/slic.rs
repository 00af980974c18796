//! SLIC superpixels on a downsampled left image, with disparity as an extra cue (in the spirit of the
//! stereo slanted-plane superpixels, SPS, that the paper uses: Sec. 3.2 cites Yamaguchi et al.).
//!
//! Differences from textbook SLIC, for speed and determinism on a 2-core ECU:
//! - runs on the image downsampled by `downsample` (2x2 box filter for colour, mean of the valid
//!   disparities for depth);
//! - assignment is pixel-centric (as in gSLICr): each pixel compares itself with the centres of its own
//!   grid cell and of the three neighbours on the side of the cell centre it lies on (2x2 instead of
//!   3x3), so rows are independent and run in parallel, and the fast version streams each half cell
//!   through its 4 candidates in branch-free loops;
//! - the centre update sums in integers (colour, position, disparity in 1/16 px fixed point), so the
//!   parallel version gives bit-identical labels to the scalar reference;
//! - RGB instead of CIELAB, no connectivity post-pass (a disconnected fragment only adds pixels to its
//!   superpixel's statistics) and no gradient-based seed perturbation.
//!
//! All buffers are allocated in [`Slic::new`]; [`Slic::segment`] allocates nothing.

use rayon::prelude::*;

/// Disparity fixed point: 1/16 px, as SGM implementations usually produce.
const DISP_SCALE: f32 = 16.0;
/// Fixed number of row chunks for the parallel update: independent of the thread count, so results do
/// not depend on the machine.
const N_CHUNKS: usize = 8;
/// Largest grid step: the fast assignment keeps one grid cell's row segment (< 2 steps) on the stack.
pub const MAX_STEP: u32 = 32;

/// SLIC settings.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SlicConfig {
    /// Integer downsampling factor of the input image (1 = full resolution).
    pub downsample: u32,
    /// Grid spacing S of the initial centres, in downsampled pixels.
    pub step: u32,
    /// Compactness m: weight of the spatial distance against the colour distance (RGB levels).
    pub compactness: f32,
    /// Weight of one pixel of disparity difference, in RGB levels.
    pub disparity_weight: f32,
    /// Assignment/update iterations.
    pub iterations: u32,
}

impl Default for SlicConfig {
    fn default() -> Self {
        Self {
            downsample: 2,
            step: 12,
            compactness: 12.0,
            disparity_weight: 4.0,
            iterations: 3,
        }
    }
}

/// Errors building a segmenter.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SlicError {
    #[error("slic: image {width}x{height} too small for downsample {downsample} and step {step}")]
    TooSmall {
        width: usize,
        height: usize,
        downsample: u32,
        step: u32,
    },
    #[error("slic: field {field} must be positive, got {value}")]
    BadConfig { field: &'static str, value: f64 },
}

/// Errors for one frame (wrong buffer sizes).
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum FrameError {
    #[error("{what}: expected {expected} elements, got {got}")]
    Size {
        what: &'static str,
        expected: usize,
        got: usize,
    },
    #[error("channels must be 1 or 3, got {0}")]
    Channels(usize),
}

#[derive(Debug, Clone, Copy, Default, PartialEq)]
struct Center {
    c: [f32; 3],
    x: f32,
    y: f32,
    /// Disparity (px), or negative when the superpixel has no valid disparity.
    d: f32,
}

#[derive(Debug, Clone, Copy, Default, PartialEq)]
struct Acc {
    c: [u64; 3],
    x: u64,
    y: u64,
    n: u64,
    d: i64,
    nd: u64,
}

impl Acc {
    fn merge(&mut self, o: &Acc) {
        for k in 0..3 {
            self.c[k] += o.c[k];
        }
        self.x += o.x;
        self.y += o.y;
        self.n += o.n;
        self.d += o.d;
        self.nd += o.nd;
    }
}

/// A SLIC segmenter for one image size.
#[derive(Debug)]
pub struct Slic {
    cfg: SlicConfig,
    full_w: usize,
    full_h: usize,
    w: usize,
    h: usize,
    grid_w: usize,
    grid_h: usize,
    /// Downsampled RGB, interleaved.
    rgb: Vec<u8>,
    /// Downsampled disparity (px), negative = invalid.
    disp: Vec<f32>,
    /// The downsampled colour as f32, planar per row (`R[w] G[w] B[w]` for each row): what the fast
    /// assignment streams through.
    planar: Vec<f32>,
    labels: Vec<u32>,
    /// Best distance so far per pixel (fast assignment).
    best: Vec<f32>,
    /// `x as f32` per downsampled column.
    xcoord: Vec<f32>,
    centers: Vec<Center>,
    chunk_acc: Vec<Vec<Acc>>,
}

impl Slic {
    /// Allocate a segmenter for `width x height` input images.
    pub fn new(cfg: SlicConfig, width: usize, height: usize) -> Result<Self, SlicError> {
        if cfg.downsample == 0 {
            return Err(SlicError::BadConfig {
                field: "downsample",
                value: 0.0,
            });
        }
        if cfg.step < 2 || cfg.step > MAX_STEP {
            return Err(SlicError::BadConfig {
                field: "step",
                value: f64::from(cfg.step),
            });
        }
        if !(cfg.compactness > 0.0) {
            return Err(SlicError::BadConfig {
                field: "compactness",
                value: f64::from(cfg.compactness),
            });
        }
        if !(cfg.disparity_weight >= 0.0) {
            return Err(SlicError::BadConfig {
                field: "disparity_weight",
                value: f64::from(cfg.disparity_weight),
            });
        }
        let ds = cfg.downsample as usize;
        let (w, h) = (width / ds, height / ds);
        let step = cfg.step as usize;
        if w < step || h < step {
            return Err(SlicError::TooSmall {
                width,
                height,
                downsample: cfg.downsample,
                step: cfg.step,
            });
        }
        let (grid_w, grid_h) = (w / step, h / step);
        let n = grid_w * grid_h;
        Ok(Self {
            cfg,
            full_w: width,
            full_h: height,
            w,
            h,
            grid_w,
            grid_h,
            rgb: vec![0; w * h * 3],
            planar: vec![0.0; w * h * 3],
            disp: vec![-1.0; w * h],
            labels: vec![0; w * h],
            best: vec![0.0; w * h],
            xcoord: (0..w).map(|x| x as f32).collect(),
            centers: vec![Center::default(); n],
            chunk_acc: vec![vec![Acc::default(); n]; N_CHUNKS],
        })
    }

    pub fn config(&self) -> &SlicConfig {
        &self.cfg
    }
    /// Downsampled width.
    pub fn width(&self) -> usize {
        self.w
    }
    /// Downsampled height.
    pub fn height(&self) -> usize {
        self.h
    }
    pub fn full_size(&self) -> (usize, usize) {
        (self.full_w, self.full_h)
    }
    /// Number of superpixels (labels are `0..count()`; some may be empty).
    pub fn count(&self) -> usize {
        self.centers.len()
    }
    /// Label of each downsampled pixel, row-major.
    pub fn labels(&self) -> &[u32] {
        &self.labels
    }
    /// Downsampled RGB image (interleaved).
    pub fn rgb(&self) -> &[u8] {
        &self.rgb
    }
    /// Downsampled disparity, negative where invalid.
    pub fn disparity(&self) -> &[f32] {
        &self.disp
    }

    /// Downsample the inputs: `image` has `channels` (1 or 3) interleaved, full size; `disparity` is the
    /// full-size disparity map (<= 0 or non-finite = invalid), or `None`.
    fn load(
        &mut self,
        image: &[u8],
        channels: usize,
        disparity: Option<&[f32]>,
    ) -> Result<(), FrameError> {
        if channels != 1 && channels != 3 {
            return Err(FrameError::Channels(channels));
        }
        let expected = self.full_w * self.full_h * channels;
        if image.len() != expected {
            return Err(FrameError::Size {
                what: "image",
                expected,
                got: image.len(),
            });
        }
        if let Some(d) = disparity {
            let expected = self.full_w * self.full_h;
            if d.len() != expected {
                return Err(FrameError::Size {
                    what: "disparity",
                    expected,
                    got: d.len(),
                });
            }
        }
        let ds = self.cfg.downsample as usize;
        let (w, fw) = (self.w, self.full_w);
        let area = (ds * ds) as u32;
        self.rgb
            .par_chunks_mut(w * 3)
            .zip(self.disp.par_chunks_mut(w))
            .zip(self.planar.par_chunks_mut(w * 3))
            .enumerate()
            .for_each(|(y, ((rgb_row, disp_row), planar_row))| {
                // Colour: the common case (RGB, 2x2) with fixed offsets; any other case generically.
                if channels == 3 && ds == 2 {
                    let r0 = &image[2 * y * fw * 3..(2 * y + 1) * fw * 3];
                    let r1 = &image[(2 * y + 1) * fw * 3..(2 * y + 2) * fw * 3];
                    for x in 0..w {
                        for k in 0..3 {
                            let i = 6 * x + k;
                            let s = u32::from(r0[i])
                                + u32::from(r0[i + 3])
                                + u32::from(r1[i])
                                + u32::from(r1[i + 3]);
                            let c = ((s + 2) / 4) as u8;
                            rgb_row[x * 3 + k] = c;
                            planar_row[k * w + x] = f32::from(c);
                        }
                    }
                } else {
                    for x in 0..w {
                        let mut s = [0u32; 3];
                        for yy in y * ds..(y + 1) * ds {
                            for xx in x * ds..(x + 1) * ds {
                                let i = yy * fw + xx;
                                if channels == 3 {
                                    s[0] += u32::from(image[i * 3]);
                                    s[1] += u32::from(image[i * 3 + 1]);
                                    s[2] += u32::from(image[i * 3 + 2]);
                                } else {
                                    let g = u32::from(image[i]);
                                    s = [s[0] + g, s[1] + g, s[2] + g];
                                }
                            }
                        }
                        for k in 0..3 {
                            let c = ((s[k] + area / 2) / area) as u8;
                            rgb_row[x * 3 + k] = c;
                            planar_row[k * w + x] = f32::from(c);
                        }
                    }
                }
                // Disparity: mean of the valid samples, quantised to the fixed point used by the update
                // so both assignment paths see the same values.
                match disparity {
                    None => disp_row.iter_mut().for_each(|d| *d = -1.0),
                    Some(d) => {
                        for (x, out) in disp_row.iter_mut().enumerate() {
                            let (mut dsum, mut dn) = (0.0f32, 0u32);
                            for yy in y * ds..(y + 1) * ds {
                                for &v in &d[yy * fw + x * ds..yy * fw + (x + 1) * ds] {
                                    if v > 0.0 && v.is_finite() {
                                        dsum += v;
                                        dn += 1;
                                    }
                                }
                            }
                            *out = if dn > 0 {
                                (dsum / dn as f32 * DISP_SCALE).round() / DISP_SCALE
                            } else {
                                -1.0
                            };
                        }
                    }
                }
            });
        Ok(())
    }

    fn init_centers(&mut self) {
        let step = self.cfg.step as usize;
        for gy in 0..self.grid_h {
            for gx in 0..self.grid_w {
                let x = gx * step + step / 2;
                let y = gy * step + step / 2;
                let i = y * self.w + x;
                self.centers[gy * self.grid_w + gx] = Center {
                    c: [
                        f32::from(self.rgb[i * 3]),
                        f32::from(self.rgb[i * 3 + 1]),
                        f32::from(self.rgb[i * 3 + 2]),
                    ],
                    x: x as f32,
                    y: y as f32,
                    d: self.disp[i],
                };
            }
        }
    }

    /// Segment one frame (parallel over rows). Allocation-free.
    pub fn segment(
        &mut self,
        image: &[u8],
        channels: usize,
        disparity: Option<&[f32]>,
    ) -> Result<(), FrameError> {
        self.load(image, channels, disparity)?;
        self.init_centers();
        let iterations = self.cfg.iterations.max(1);
        for it in 0..iterations {
            let ctx = Ctx::new(
                &self.xcoord,
                &self.cfg,
                &self.rgb,
                &self.disp,
                self.w,
                self.grid_w,
                self.grid_h,
            );
            let (w, h) = (self.w, self.h);
            let centers = &self.centers;
            let planar = &self.planar;
            let band = h.div_ceil(N_CHUNKS);
            self.labels
                .par_chunks_mut(band * w)
                .zip(self.best.par_chunks_mut(band * w))
                .enumerate()
                .for_each(|(k, (labels, best))| {
                    ctx.assign_band_fast(centers, k * band, labels, best, planar)
                });
            if it + 1 < iterations {
                self.update(true);
            }
        }
        Ok(())
    }

    /// Scalar single-threaded reference of [`Slic::segment`] (the test oracle).
    pub fn segment_reference(
        &mut self,
        image: &[u8],
        channels: usize,
        disparity: Option<&[f32]>,
    ) -> Result<(), FrameError> {
        self.load(image, channels, disparity)?;
        self.init_centers();
        let iterations = self.cfg.iterations.max(1);
        for it in 0..iterations {
            let ctx = Ctx::new(
                &self.xcoord,
                &self.cfg,
                &self.rgb,
                &self.disp,
                self.w,
                self.grid_w,
                self.grid_h,
            );
            let w = self.w;
            for y in 0..self.h {
                let (centers, labels) = (&self.centers, &mut self.labels);
                ctx.assign_row(centers, y, &mut labels[y * w..(y + 1) * w]);
            }
            // The centres after the last assignment are not used: no final update.
            if it + 1 < iterations {
                self.update(false);
            }
        }
        Ok(())
    }

    fn update(&mut self, parallel: bool) {
        let (w, h) = (self.w, self.h);
        let rows_per_chunk = h.div_ceil(N_CHUNKS);
        let labels = &self.labels;
        let rgb = &self.rgb;
        let disp = &self.disp;
        let work = |(k, acc): (usize, &mut Vec<Acc>)| {
            acc.iter_mut().for_each(|a| *a = Acc::default());
            let y0 = (k * rows_per_chunk).min(h);
            let y1 = ((k + 1) * rows_per_chunk).min(h);
            for y in y0..y1 {
                for x in 0..w {
                    let i = y * w + x;
                    let a = &mut acc[labels[i] as usize];
                    a.c[0] += u64::from(rgb[i * 3]);
                    a.c[1] += u64::from(rgb[i * 3 + 1]);
                    a.c[2] += u64::from(rgb[i * 3 + 2]);
                    a.x += x as u64;
                    a.y += y as u64;
                    a.n += 1;
                    if disp[i] > 0.0 {
                        a.d += (disp[i] * DISP_SCALE) as i64;
                        a.nd += 1;
                    }
                }
            }
        };
        if parallel {
            self.chunk_acc.par_iter_mut().enumerate().for_each(work);
        } else {
            self.chunk_acc.iter_mut().enumerate().for_each(work);
        }
        let (first, rest) = self.chunk_acc.split_at_mut(1);
        let total = &mut first[0];
        for other in rest.iter() {
            for (t, o) in total.iter_mut().zip(other.iter()) {
                t.merge(o);
            }
        }
        for (c, a) in self.centers.iter_mut().zip(total.iter()) {
            if a.n == 0 {
                continue;
            }
            let n = a.n as f32;
            c.c = [a.c[0] as f32 / n, a.c[1] as f32 / n, a.c[2] as f32 / n];
            c.x = a.x as f32 / n;
            c.y = a.y as f32 / n;
            c.d = if a.nd > 0 {
                a.d as f32 / (a.nd as f32 * DISP_SCALE)
            } else {
                -1.0
            };
        }
    }
}

/// The candidate grid cells along one axis for a pixel at `pos` in cell `g` (of `n` cells of `step`):
/// its own cell and the neighbour on the side of the cell centre it lies on (2 instead of 3, so 4
/// candidate centres per pixel instead of 9; a centre rarely drifts by more than half a cell).
#[inline]
fn candidates(pos: usize, g: usize, n: usize, step: usize) -> (usize, usize) {
    if pos < g * step + step / 2 {
        (g.saturating_sub(1), g)
    } else {
        (g, (g + 1).min(n - 1))
    }
}

/// Read-only context for the assignment step.
struct Ctx<'a> {
    /// `x as f32` for every column (the fast path streams it like the image rows).
    xcoord: &'a [f32],
    rgb: &'a [u8],
    disp: &'a [f32],
    w: usize,
    grid_w: usize,
    grid_h: usize,
    step: usize,
    spatial: f32,
    wd2: f32,
}

impl<'a> Ctx<'a> {
    fn new(
        xcoord: &'a [f32],
        cfg: &SlicConfig,
        rgb: &'a [u8],
        disp: &'a [f32],
        w: usize,
        grid_w: usize,
        grid_h: usize,
    ) -> Self {
        let m = cfg.compactness;
        let step = cfg.step as usize;
        Self {
            xcoord,
            rgb,
            disp,
            w,
            grid_w,
            grid_h,
            step,
            spatial: (m / step as f32) * (m / step as f32),
            wd2: cfg.disparity_weight * cfg.disparity_weight,
        }
    }

    /// Pixel range `[lo, hi)` along one axis whose candidates (see [`candidates`]) include cell `g`.
    #[inline]
    fn window(g: usize, n: usize, step: usize, len: usize) -> (usize, usize) {
        let lo = if g == 0 { 0 } else { (g - 1) * step + step / 2 };
        let hi = if g + 1 >= n {
            len
        } else {
            (g + 1) * step + step / 2
        };
        (lo, hi.min(len))
    }

    /// The assignment of the pixel rows `y0..y0 + labels.len() / w`, centre by centre (as textbook
    /// SLIC) over each centre's window: long contiguous row runs, branch-free, so they vectorise. Each
    /// pixel meets its candidate centres in increasing index with a strict `<`, exactly the order of the
    /// pixel-centric [`Ctx::assign_row`], and every distance uses the same operations, so the labels are
    /// identical.
    fn assign_band_fast(
        &self,
        centers: &[Center],
        y0: usize,
        labels: &mut [u32],
        best: &mut [f32],
        planar: &[f32],
    ) {
        let w = self.w;
        let rows = labels.len() / w;
        let y1 = y0 + rows;
        best.iter_mut().for_each(|b| *b = f32::INFINITY);
        let (spatial, wd2) = (self.spatial, self.wd2);
        for cy in 0..self.grid_h {
            let (wy0, wy1) = Self::window(cy, self.grid_h, self.step, self.disp.len() / w);
            let (ya, yb) = (wy0.max(y0), wy1.min(y1));
            if ya >= yb {
                continue;
            }
            for cx in 0..self.grid_w {
                let k = cy * self.grid_w + cx;
                let ctr = centers[k];
                let (xa, xb) = Self::window(cx, self.grid_w, self.step, w);
                let cvalid = if ctr.d > 0.0 { 1.0f32 } else { 0.0 };
                let ku = k as u32;
                for y in ya..yb {
                    let dyy = (y as f32 - ctr.y) * (y as f32 - ctr.y);
                    let pr = &planar[y * 3 * w..(y + 1) * 3 * w];
                    let (rs, gs, bs) = (
                        &pr[xa..xb],
                        &pr[w + xa..w + xb],
                        &pr[2 * w + xa..2 * w + xb],
                    );
                    let ds = &self.disp[y * w + xa..y * w + xb];
                    let o = (y - y0) * w;
                    let be = &mut best[o + xa..o + xb];
                    let la = &mut labels[o + xa..o + xb];
                    let xs = &self.xcoord[xa..xb];
                    let px = rs.iter().zip(gs).zip(bs).zip(ds).zip(xs);
                    for (((((&r, &g), &b), &d), &xf), (be, la)) in
                        px.zip(be.iter_mut().zip(la.iter_mut()))
                    {
                        let dc = (r - ctr.c[0]) * (r - ctr.c[0])
                            + (g - ctr.c[1]) * (g - ctr.c[1])
                            + (b - ctr.c[2]) * (b - ctr.c[2]);
                        let dsp = (xf - ctr.x) * (xf - ctr.x) + dyy;
                        let m = if d > 0.0 { cvalid } else { 0.0 };
                        let dd = m * ((d - ctr.d) * (d - ctr.d));
                        let dist = dc + spatial * dsp + wd2 * dd;
                        let better = dist < *be;
                        *be = if better { dist } else { *be };
                        *la = if better { ku } else { *la };
                    }
                }
            }
        }
    }

    #[inline]
    fn assign_row(&self, centers: &[Center], y: usize, row: &mut [u32]) {
        let gy = (y / self.step).min(self.grid_h - 1);
        let (gy0, gy1) = candidates(y, gy, self.grid_h, self.step);
        let yf = y as f32;
        for (x, out) in row.iter_mut().enumerate() {
            let i = y * self.w + x;
            let c = [
                f32::from(self.rgb[i * 3]),
                f32::from(self.rgb[i * 3 + 1]),
                f32::from(self.rgb[i * 3 + 2]),
            ];
            let d = self.disp[i];
            let gx = (x / self.step).min(self.grid_w - 1);
            let (gx0, gx1) = candidates(x, gx, self.grid_w, self.step);
            let xf = x as f32;
            let mut best = f32::INFINITY;
            let mut best_k = (gy * self.grid_w + gx) as u32;
            for cy in gy0..=gy1 {
                for cx in gx0..=gx1 {
                    let k = cy * self.grid_w + cx;
                    let ctr = &centers[k];
                    let dc = (c[0] - ctr.c[0]) * (c[0] - ctr.c[0])
                        + (c[1] - ctr.c[1]) * (c[1] - ctr.c[1])
                        + (c[2] - ctr.c[2]) * (c[2] - ctr.c[2]);
                    let ds = (xf - ctr.x) * (xf - ctr.x) + (yf - ctr.y) * (yf - ctr.y);
                    let dd = if d > 0.0 && ctr.d > 0.0 {
                        (d - ctr.d) * (d - ctr.d)
                    } else {
                        0.0
                    };
                    let dist = dc + self.spatial * ds + self.wd2 * dd;
                    if dist < best {
                        best = dist;
                        best_k = k as u32;
                    }
                }
            }
            *out = best_k;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plane::SplitMix64;

    fn random_frame(w: usize, h: usize, seed: u64) -> (Vec<u8>, Vec<f32>) {
        let mut rng = SplitMix64::new(seed);
        // Smooth-ish blobs plus noise, so superpixels have something to follow.
        let img: Vec<u8> = (0..w * h * 3)
            .map(|i| {
                let p = i / 3;
                let (x, y) = (p % w, p / w);
                let base = if (x / 17 + y / 11) % 2 == 0 { 60 } else { 180 };
                (base + rng.below(40) as i32 - 20).clamp(0, 255) as u8
            })
            .collect();
        let disp: Vec<f32> = (0..w * h)
            .map(|p| {
                if rng.below(5) == 0 {
                    -1.0
                } else {
                    1.0 + (p / w) as f32 * 0.2
                }
            })
            .collect();
        (img, disp)
    }

    #[test]
    fn parallel_matches_scalar_reference() {
        for (seed, (w, h)) in [(1u64, (200usize, 90usize)), (2, (123, 77)), (3, (64, 64))] {
            let (img, disp) = random_frame(w, h, seed);
            let cfg = SlicConfig {
                step: 8,
                ..SlicConfig::default()
            };
            let mut a = Slic::new(cfg, w, h).expect("slic");
            let mut b = Slic::new(cfg, w, h).expect("slic");
            a.segment(&img, 3, Some(&disp)).expect("segment");
            b.segment_reference(&img, 3, Some(&disp)).expect("segment");
            assert_eq!(a.labels(), b.labels());
            assert_eq!(a.centers, b.centers);
            a.segment(&img, 3, None).expect("segment");
            b.segment_reference(&img, 3, None).expect("segment");
            assert_eq!(a.labels(), b.labels());
        }
    }

    #[test]
    fn labels_follow_a_colour_edge_and_stay_in_range() {
        let (w, h) = (96, 48);
        let img: Vec<u8> = (0..w * h * 3)
            .map(|i| if (i / 3) % w < 45 { 20 } else { 230 })
            .collect();
        let mut s = Slic::new(
            SlicConfig {
                downsample: 1,
                step: 12,
                ..SlicConfig::default()
            },
            w,
            h,
        )
        .expect("slic");
        s.segment(&img, 3, None).expect("segment");
        assert!(s.labels().iter().all(|&l| (l as usize) < s.count()));
        // No superpixel straddles the edge at x = 45 (a grid cell of 12 spans 36..48).
        for y in 0..h {
            for x in 0..w - 1 {
                if x != 44 {
                    continue;
                }
                assert_ne!(s.labels()[y * w + x], s.labels()[y * w + x + 1], "row {y}");
            }
        }
    }

    #[test]
    fn wrong_sizes_are_errors() {
        let mut s = Slic::new(SlicConfig::default(), 100, 60).expect("slic");
        assert!(matches!(
            s.segment(&[0; 10], 3, None),
            Err(FrameError::Size { what: "image", .. })
        ));
        let img = vec![0u8; 100 * 60];
        assert!(matches!(
            s.segment(&img, 1, Some(&[1.0; 3])),
            Err(FrameError::Size {
                what: "disparity",
                ..
            })
        ));
        assert!(matches!(
            s.segment(&img, 2, None),
            Err(FrameError::Channels(2))
        ));
        assert!(Slic::new(SlicConfig::default(), 10, 10).is_err());
    }
}
