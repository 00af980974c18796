//! Image preparation: the left image bilinearly upscaled into the model's planar float input, and the
//! disparity map resized to match.
//!
//! The resampling follows PyTorch's `F.interpolate(scale_factor=s, mode="bilinear",
//! align_corners=False)`, which the training code uses: output size floor(n s), source coordinate
//! (i + 0.5) / s - 0.5 clamped at 0. The per-column weights are computed once per image size and scale.

/// Output size of an upscaled side (as `F.interpolate` with a scale factor).
pub fn scaled_len(n: u32, s: f32) -> usize {
    ((n as f64) * (s as f64)).floor().max(1.0) as usize
}

/// One source tap pair and weight.
#[derive(Debug, Clone, Copy, Default)]
struct Tap {
    i0: u32,
    i1: u32,
    w1: f32,
}

fn taps(src: u32, dst: usize, s: f32, out: &mut Vec<Tap>) {
    out.clear();
    let inv = 1.0 / s as f64;
    for i in 0..dst {
        let x = ((i as f64 + 0.5) * inv - 0.5).max(0.0);
        let i0 = (x.floor() as u32).min(src - 1);
        let i1 = (i0 + 1).min(src - 1);
        out.push(Tap {
            i0,
            i1,
            w1: (x - i0 as f64) as f32,
        });
    }
}

/// Reusable buffers for one image size and scale (grown only when the size or scale changes).
#[derive(Debug, Default)]
pub struct Resampler {
    key: (u32, u32, u32),
    xs: Vec<Tap>,
    ys: Vec<Tap>,
    /// Planar RGB, [3, H, W], values in [0, 1].
    pub image: Vec<f32>,
    /// [H, W] disparity in output pixels (0 = none).
    pub disparity: Vec<f32>,
    pub out_w: usize,
    pub out_h: usize,
}

impl Resampler {
    fn prepare(&mut self, w: u32, h: u32, s: f32) {
        let key = (w, h, s.to_bits());
        if key == self.key && !self.xs.is_empty() {
            return;
        }
        self.key = key;
        self.out_w = scaled_len(w, s);
        self.out_h = scaled_len(h, s);
        taps(w, self.out_w, s, &mut self.xs);
        taps(h, self.out_h, s, &mut self.ys);
        self.image.resize(3 * self.out_w * self.out_h, 0.0);
    }

    /// Sizes the buffers for a `w x h` image upscaled by `s` and returns the upscaled size.
    pub fn prepare_for(&mut self, w: u32, h: u32, s: f32) -> (usize, usize) {
        self.prepare(w, h, s);
        (self.out_w, self.out_h)
    }

    /// Upscales an interleaved 8-bit image with `channels` 1 (grey, replicated) or 3 (RGB) into
    /// [`Self::image`]. `pixels.len()` must be `w * h * channels`.
    pub fn upscale(&mut self, pixels: &[u8], w: u32, h: u32, channels: usize, s: f32) {
        let (_, oh) = self.prepare_for(w, h, s);
        self.upscale_band(pixels, w, h, channels, s, 0..oh);
    }

    /// As [`Self::upscale`], but only the upscaled image's rows `band` (clamped to it), packed at the start
    /// of [`Self::image`] as `[3, rows, out_w]`: the network's input when it runs on a row band (the
    /// rows outside it are never computed).
    pub fn upscale_band(
        &mut self,
        pixels: &[u8],
        w: u32,
        h: u32,
        channels: usize,
        s: f32,
        band: std::ops::Range<usize>,
    ) {
        self.prepare(w, h, s);
        let ow = self.out_w;
        let top = band.start.min(self.out_h);
        let rows = band.end.min(self.out_h).saturating_sub(top);
        let plane = ow * rows;
        let stride = w as usize * channels;
        const INV: f32 = 1.0 / 255.0;
        let (r_plane, rest) = self.image.split_at_mut(plane);
        let (g_plane, rest) = rest.split_at_mut(plane);
        let b_plane = &mut rest[..plane];
        if s == 1.0 {
            // Every tap is the pixel itself with weight 1 (`x * 1 + y * 0` is exactly `x`): the same
            // values as the general loop, without the arithmetic.
            for y in 0..rows {
                let src = &pixels[(top + y) * stride..][..stride];
                let base = y * ow;
                let (r, g, b) = (
                    &mut r_plane[base..base + ow],
                    &mut g_plane[base..base + ow],
                    &mut b_plane[base..base + ow],
                );
                if channels == 3 {
                    for (((px, r), g), b) in src.chunks_exact(3).zip(r).zip(g).zip(b) {
                        *r = px[0] as f32 * INV;
                        *g = px[1] as f32 * INV;
                        *b = px[2] as f32 * INV;
                    }
                } else {
                    for (((&v, r), g), b) in src.iter().zip(r).zip(g).zip(b) {
                        let v = v as f32 * INV;
                        (*r, *g, *b) = (v, v, v);
                    }
                }
            }
            return;
        }
        for (y, ty) in self.ys[top..top + rows].iter().enumerate() {
            let row0 = &pixels[ty.i0 as usize * stride..][..stride];
            let row1 = &pixels[ty.i1 as usize * stride..][..stride];
            let wy1 = ty.w1;
            let wy0 = 1.0 - wy1;
            let base = y * ow;
            for (x, tx) in self.xs.iter().enumerate() {
                let (a, b) = (tx.i0 as usize * channels, tx.i1 as usize * channels);
                let wx1 = tx.w1;
                let wx0 = 1.0 - wx1;
                let mut px = [0.0f32; 3];
                for (c, v) in px.iter_mut().enumerate().take(channels.min(3)) {
                    let top = row0[a + c] as f32 * wx0 + row0[b + c] as f32 * wx1;
                    let bot = row1[a + c] as f32 * wx0 + row1[b + c] as f32 * wx1;
                    *v = (top * wy0 + bot * wy1) * INV;
                }
                if channels == 1 {
                    px = [px[0]; 3];
                }
                r_plane[base + x] = px[0];
                g_plane[base + x] = px[1];
                b_plane[base + x] = px[2];
            }
        }
    }

    /// Resizes a `w x h` disparity map (source pixels, 0 = none) to the upscaled size by nearest
    /// neighbour, scaling the values by `s` (disparity in output pixels). Call after [`Self::upscale`]
    /// with the same size and scale.
    pub fn resize_disparity(&mut self, disparity: &[f32], w: u32, h: u32, s: f32) {
        self.prepare(w, h, s);
        let (ow, oh) = (self.out_w, self.out_h);
        self.disparity.resize(ow * oh, 0.0);
        let inv = 1.0 / s;
        for y in 0..oh {
            let sy = (((y as f32 + 0.5) * inv) as usize).min(h as usize - 1);
            let src = &disparity[sy * w as usize..][..w as usize];
            let dst = &mut self.disparity[y * ow..][..ow];
            for (x, d) in dst.iter_mut().enumerate() {
                let sx = (((x as f32 + 0.5) * inv) as usize).min(w as usize - 1);
                let v = src[sx];
                *d = if v.is_finite() && v > 0.0 { v * s } else { 0.0 };
            }
        }
    }

    /// Clears the disparity map to "none" at the upscaled size (a frame without depth).
    pub fn clear_disparity(&mut self) {
        let n = self.out_w * self.out_h;
        self.disparity.resize(n, 0.0);
        self.disparity.fill(0.0);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scale_one_is_a_plain_conversion() {
        let px: Vec<u8> = (0..4 * 3 * 3).map(|i| (i * 7 % 256) as u8).collect();
        let mut r = Resampler::default();
        r.upscale(&px, 4, 3, 3, 1.0);
        assert_eq!((r.out_w, r.out_h), (4, 3));
        for y in 0..3 {
            for x in 0..4 {
                for c in 0..3 {
                    let want = px[(y * 4 + x) * 3 + c] as f32 / 255.0;
                    let got = r.image[c * 12 + y * 4 + x];
                    assert!((got - want).abs() < 1e-6);
                }
            }
        }
    }

    #[test]
    fn upscale_by_two_matches_pytorch_bilinear() {
        // F.interpolate(torch.tensor([[[[0., 255.]]]]), scale_factor=2, mode="bilinear",
        // align_corners=False) gives [0, 63.75, 191.25, 255] on each of its two rows.
        let px = [0u8, 255];
        let mut r = Resampler::default();
        r.upscale(&px, 2, 1, 1, 2.0);
        assert_eq!((r.out_w, r.out_h), (4, 2));
        let want = [0.0, 63.75, 191.25, 255.0];
        for y in 0..2 {
            for (x, w) in want.iter().enumerate() {
                assert!(
                    (r.image[y * 4 + x] * 255.0 - w).abs() < 1e-3,
                    "{:?}",
                    r.image
                );
            }
        }
    }

    #[test]
    fn disparity_scales_with_the_image() {
        let d = [10.0, 0.0, f32::NAN, 4.0];
        let mut r = Resampler::default();
        r.upscale(&[0u8; 4], 2, 2, 1, 1.5);
        r.resize_disparity(&d, 2, 2, 1.5);
        assert_eq!((r.out_w, r.out_h), (3, 3));
        assert_eq!(r.disparity[0], 15.0);
        assert_eq!(r.disparity[2], 0.0);
        assert_eq!(r.disparity[6], 0.0);
        assert_eq!(r.disparity[8], 6.0);
    }

    /// A band is the same rows as the whole upscale, packed, for the direct path (s = 1, RGB and grey)
    /// and the interpolating one.
    #[test]
    fn a_band_is_the_whole_images_rows() {
        let (w, h) = (7u32, 9u32);
        for channels in [1usize, 3] {
            let px: Vec<u8> = (0..(w * h) as usize * channels)
                .map(|i| (i * 37 % 251) as u8)
                .collect();
            for s in [1.0f32, 1.5] {
                let mut whole = Resampler::default();
                whole.upscale(&px, w, h, channels, s);
                let (ow, oh) = (whole.out_w, whole.out_h);
                let (top, rows) = (2usize, oh - 5);
                let mut band = Resampler::default();
                band.upscale_band(&px, w, h, channels, s, top..top + rows);
                for c in 0..3 {
                    for y in 0..rows {
                        let a = &whole.image[c * ow * oh + (top + y) * ow..][..ow];
                        let b = &band.image[c * ow * rows + y * ow..][..ow];
                        assert_eq!(a, b, "channels {channels} s {s} plane {c} row {y}");
                    }
                }
            }
        }
    }
}
