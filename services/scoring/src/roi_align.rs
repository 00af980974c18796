//! RoIAlign on the host, for split models (`MODEL_CONTRACT.md`, "Split models").
//!
//! ONNX Runtime's CPU RoiAlign walks the NCHW feature map one channel at a time in scalar code: on the
//! shipped RGB network (64 channels, 300 proposals and their context boxes) it is about a quarter of the
//! stage's CPU. Here the features are transposed once to channels-last, so that each bilinear sample reads
//! four contiguous channel vectors and the inner loop vectorises. The arithmetic is ONNX Runtime's
//! (`avg` mode, `half_pixel` coordinates, a fixed sampling ratio), term for term and in the same order,
//! so the pooled values equal the in-graph ones; the tests compare the two.

use prop3d_simd::{Isa, SimdChoice, multiversion};

/// What the backbone's `prop3d.roi_align` metadata asks for.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RoiAlignSpec {
    pub out_h: usize,
    pub out_w: usize,
    /// Feature pixels per image pixel (1/16 for a stride-16 backbone).
    pub spatial_scale: f32,
    /// Samples per bin side.
    pub sampling_ratio: usize,
}

impl RoiAlignSpec {
    /// Parses "output_h,output_w,spatial_scale,sampling_ratio,avg".
    pub fn parse(s: &str) -> Result<Self, String> {
        let parts: Vec<&str> = s.split(',').map(str::trim).collect();
        let [h, w, scale, ratio, mode] = parts[..] else {
            return Err(format!(
                "{s:?}: expected output_h,output_w,spatial_scale,sampling_ratio,avg"
            ));
        };
        let int = |v: &str, what: &str| {
            v.parse::<usize>()
                .ok()
                .filter(|n| (1..=64).contains(n))
                .ok_or_else(|| format!("{s:?}: {what} {v:?} is not an integer in 1..=64"))
        };
        let spatial_scale: f32 = scale
            .parse()
            .ok()
            .filter(|v: &f32| v.is_finite() && *v > 0.0 && *v <= 1.0)
            .ok_or_else(|| format!("{s:?}: spatial_scale {scale:?} is not in (0, 1]"))?;
        if mode != "avg" {
            return Err(format!("{s:?}: mode {mode:?}, only avg is supported"));
        }
        Ok(Self {
            out_h: int(h, "output_h")?,
            out_w: int(w, "output_w")?,
            spatial_scale,
            sampling_ratio: int(ratio, "sampling_ratio")?,
        })
    }

    /// Pooled values per box and channel.
    pub fn bins(&self) -> usize {
        self.out_h * self.out_w
    }
}

/// Reusable buffers: the channels-last copy of the features and one bin's accumulator.
#[derive(Debug)]
pub struct RoiAlign {
    nhwc: Vec<f32>,
    acc: Vec<f32>,
    /// The build of the pooling loop (AVX2 where the CPU has it; every build gives the same bits: Rust
    /// never contracts `a * b + c` into a fused multiply-add).
    isa: Isa,
}

impl Default for RoiAlign {
    fn default() -> Self {
        Self::with_isa(Isa::detect(SimdChoice::Auto))
    }
}

impl RoiAlign {
    /// With the pooling loop built for `isa` (tests compare the builds).
    pub fn with_isa(isa: Isa) -> Self {
        Self {
            nhwc: Vec::new(),
            acc: Vec::new(),
            isa,
        }
    }

    /// Loads the features of one image, NCHW with N = 1 (`c * h * w` values).
    pub fn set_features(&mut self, nchw: &[f32], c: usize, h: usize, w: usize) {
        debug_assert_eq!(nchw.len(), c * h * w);
        self.nhwc.clear();
        self.nhwc.resize(c * h * w, 0.0);
        let plane = h * w;
        for (ch, src) in nchw.chunks_exact(plane).enumerate() {
            for (p, &v) in src.iter().enumerate() {
                self.nhwc[p * c + ch] = v;
            }
        }
        self.acc.clear();
        self.acc.resize(c, 0.0);
    }

    /// Pools every box (`x1 y1 x2 y2` in image pixels, 4 values each) into `out`, laid out
    /// `[boxes, c, out_h, out_w]` as the head's input expects. `c, h, w` are those of the last
    /// [`Self::set_features`].
    pub fn pool(
        &mut self,
        spec: &RoiAlignSpec,
        dims: (usize, usize, usize),
        boxes: &[f32],
        out: &mut [f32],
    ) {
        pool_boxes(self.isa, spec, dims, &self.nhwc, &mut self.acc, boxes, out);
    }
}

multiversion! {
    /// [`RoiAlign::pool`]'s loop, over `nhwc` features with `acc` (`c` values) as scratch.
    fn pool_boxes(
        spec: &RoiAlignSpec,
        dims: (usize, usize, usize),
        nhwc: &[f32],
        acc: &mut [f32],
        boxes: &[f32],
        out: &mut [f32],
    ) {
        let (c, h, w) = dims;
        let bins = spec.bins();
        let per_box = c * bins;
        let ratio = spec.sampling_ratio;
        let count = (ratio * ratio).max(1) as f32;
        let (hf, wf) = (h as f32, w as f32);
        for (b, o) in boxes.chunks_exact(4).zip(out.chunks_exact_mut(per_box)) {
            // half_pixel: shift by half a feature pixel; no minimum RoI size.
            let x0 = b[0] * spec.spatial_scale - 0.5;
            let y0 = b[1] * spec.spatial_scale - 0.5;
            let bin_w = (b[2] * spec.spatial_scale - 0.5 - x0) / spec.out_w as f32;
            let bin_h = (b[3] * spec.spatial_scale - 0.5 - y0) / spec.out_h as f32;
            for ph in 0..spec.out_h {
                for pw in 0..spec.out_w {
                    acc.iter_mut().for_each(|a| *a = 0.0);
                    for iy in 0..ratio {
                        let y = y0 + ph as f32 * bin_h + (iy as f32 + 0.5) * bin_h / ratio as f32;
                        for ix in 0..ratio {
                            let x =
                                x0 + pw as f32 * bin_w + (ix as f32 + 0.5) * bin_w / ratio as f32;
                            if y < -1.0 || y > hf || x < -1.0 || x > wf {
                                continue;
                            }
                            let (yl, yh, ly) = corner(y, h);
                            let (xl, xh, lx) = corner(x, w);
                            let (hy, hx) = (1.0 - ly, 1.0 - lx);
                            let (w1, w2, w3, w4) = (hy * hx, hy * lx, ly * hx, ly * lx);
                            let p1 = &nhwc[(yl * w + xl) * c..][..c];
                            let p2 = &nhwc[(yl * w + xh) * c..][..c];
                            let p3 = &nhwc[(yh * w + xl) * c..][..c];
                            let p4 = &nhwc[(yh * w + xh) * c..][..c];
                            let acc = &mut acc[..c];
                            for k in 0..c {
                                acc[k] += w1 * p1[k] + w2 * p2[k] + w3 * p3[k] + w4 * p4[k];
                            }
                        }
                    }
                    let bin = ph * spec.out_w + pw;
                    for (ch, &a) in acc.iter().enumerate() {
                        o[ch * bins + bin] = a / count;
                    }
                }
            }
        }
    }
}

/// The low and high neighbour of a sample coordinate and its weight toward the high one, clamped as
/// ONNX Runtime clamps (a coordinate in (-1, 0) reads row 0; at or past the last row, the last row).
#[inline(always)]
fn corner(v: f32, n: usize) -> (usize, usize, f32) {
    let v = v.max(0.0);
    let lo = v as usize;
    if lo >= n - 1 {
        (n - 1, n - 1, 0.0)
    } else {
        (lo, lo + 1, v - lo as f32)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_spec_parses_and_names_what_is_wrong() {
        let s = RoiAlignSpec::parse("7,7,0.0625,2,avg").expect("parse");
        assert_eq!((s.out_h, s.out_w, s.sampling_ratio), (7, 7, 2));
        assert_eq!(s.spatial_scale, 0.0625);
        for (bad, word) in [
            ("7,7,0.0625,2", "expected"),
            ("7,7,0.0625,2,max", "mode"),
            ("0,7,0.0625,2,avg", "output_h"),
            ("7,7,nan,2,avg", "spatial_scale"),
            ("7,7,0.0625,x,avg", "sampling_ratio"),
        ] {
            let e = RoiAlignSpec::parse(bad).expect_err(bad);
            assert!(e.contains(word), "{bad}: {e}");
        }
    }

    /// A box over a linear ramp pools to the ramp's value at each bin centre (bilinear sampling is exact
    /// on a linear function), and a box off the map pools to zero.
    #[test]
    fn a_linear_ramp_pools_to_its_bin_centres() {
        let (c, h, w) = (3usize, 10usize, 12usize);
        let mut nchw = vec![0.0f32; c * h * w];
        for ch in 0..c {
            for y in 0..h {
                for x in 0..w {
                    nchw[(ch * h + y) * w + x] = (ch + 1) as f32 * (x as f32 + 2.0 * y as f32);
                }
            }
        }
        let spec = RoiAlignSpec {
            out_h: 2,
            out_w: 2,
            spatial_scale: 0.5,
            sampling_ratio: 2,
        };
        let mut ra = RoiAlign::default();
        ra.set_features(&nchw, c, h, w);
        // Image box (5, 5)-(13, 13) is feature (2.5, 2.5)-(6.5, 6.5) less the half-pixel shift:
        // (2, 2)-(6, 6), bins of 2, bin centres at 3 and 5.
        let boxes = [5.0, 5.0, 13.0, 13.0, 100.0, 100.0, 120.0, 120.0];
        let mut out = vec![f32::NAN; 2 * c * 4];
        ra.pool(&spec, (c, h, w), &boxes, &mut out);
        for ch in 0..c {
            let k = (ch + 1) as f32;
            let want = [
                k * (3.0 + 6.0),
                k * (5.0 + 6.0),
                k * (3.0 + 10.0),
                k * (5.0 + 10.0),
            ];
            assert_eq!(&out[ch * 4..ch * 4 + 4], &want, "channel {ch}");
        }
        assert!(
            out[c * 4..].iter().all(|&v| v == 0.0),
            "{:?}",
            &out[c * 4..]
        );
    }

    #[test]
    fn every_instruction_set_pools_the_same_bits() {
        let (c, h, w) = (64usize, 6usize, 9usize);
        let nchw: Vec<f32> = (0..c * h * w).map(|i| (i as f32 * 0.37).sin()).collect();
        let spec = RoiAlignSpec::parse("7,7,0.0625,2,avg").expect("spec");
        let boxes = [
            -20.0, -8.0, 90.0, 70.0, 3.0, 5.0, 140.0, 95.0, 60.0, 30.0, 61.0, 31.0,
        ];
        let mut want = vec![0.0f32; 3 * c * 49];
        let mut ra = RoiAlign::with_isa(Isa::Portable);
        ra.set_features(&nchw, c, h, w);
        ra.pool(&spec, (c, h, w), &boxes, &mut want);
        for isa in Isa::available() {
            let mut got = vec![f32::NAN; want.len()];
            let mut ra = RoiAlign::with_isa(isa);
            ra.set_features(&nchw, c, h, w);
            ra.pool(&spec, (c, h, w), &boxes, &mut got);
            assert!(
                got.iter()
                    .zip(&want)
                    .all(|(a, b)| a.to_bits() == b.to_bits()),
                "{isa:?}"
            );
        }
    }
}
