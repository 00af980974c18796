//! PNG images: 8-bit grey/RGB camera images (also decoded straight into a caller buffer, e.g. shared
//! memory), stereo pairs, 16-bit disparity maps (value / 256, 0 = invalid) and KITTI road masks.

use crate::error::{KittiError, Result, io_err};
use image::ImageDecoder;
use image::codecs::png::PngDecoder;
use std::io::{BufRead, BufReader, Cursor, Seek};
use std::path::Path;

/// A row-major interleaved image.
#[derive(Debug, Clone, PartialEq)]
pub struct Image<T> {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// Channels per pixel (1 grey, 3 RGB).
    pub channels: u32,
    /// `width * height * channels` samples, row-major.
    pub data: Vec<T>,
}

impl<T: Clone + Default> Image<T> {
    /// A zero-filled image.
    pub fn new(width: u32, height: u32, channels: u32) -> Self {
        Self {
            width,
            height,
            channels,
            data: vec![T::default(); width as usize * height as usize * channels as usize],
        }
    }
}

impl<T: Copy> Image<T> {
    /// Sample `(x, y, c)`, `None` outside the image.
    pub fn get(&self, x: u32, y: u32, c: u32) -> Option<T> {
        if x >= self.width || y >= self.height || c >= self.channels {
            return None;
        }
        let i =
            ((y as usize * self.width as usize) + x as usize) * self.channels as usize + c as usize;
        self.data.get(i).copied()
    }
}

fn decoder(path: &Path) -> Result<PngDecoder<BufReader<std::fs::File>>> {
    let f = std::fs::File::open(path).map_err(io_err(path))?;
    decoder_of(path, BufReader::new(f))
}

fn decoder_of<R: BufRead + Seek>(path: &Path, r: R) -> Result<PngDecoder<R>> {
    PngDecoder::new(r).map_err(|source| KittiError::Png {
        path: path.to_path_buf(),
        source,
    })
}

fn channels_of(path: &Path, ct: image::ColorType) -> Result<u32> {
    match ct {
        image::ColorType::L8 => Ok(1),
        image::ColorType::Rgb8 => Ok(3),
        other => Err(KittiError::UnsupportedImage {
            path: path.to_path_buf(),
            reason: format!("color type {other:?}, expected 8-bit grey or RGB"),
        }),
    }
}

fn info_of<R: BufRead + Seek>(path: &Path, d: &PngDecoder<R>) -> Result<(u32, u32, u32)> {
    let (w, h) = d.dimensions();
    let c = channels_of(path, d.color_type())?;
    Ok((w, h, c))
}

fn decode_into<R: BufRead + Seek>(
    path: &Path,
    d: PngDecoder<R>,
    dst: &mut [u8],
) -> Result<(u32, u32, u32)> {
    let (w, h, c) = info_of(path, &d)?;
    let need = w as usize * h as usize * c as usize;
    if dst.len() != need {
        return Err(KittiError::BufferSize {
            path: path.to_path_buf(),
            expected: need,
            found: dst.len(),
        });
    }
    d.read_image(dst).map_err(|source| KittiError::Png {
        path: path.to_path_buf(),
        source,
    })?;
    Ok((w, h, c))
}

/// Width, height and channels (1 or 3) of an 8-bit grey or RGB PNG, reading only its header.
pub fn png_info(path: &Path) -> Result<(u32, u32, u32)> {
    info_of(path, &decoder(path)?)
}

/// [`png_info`] of a PNG in memory (`path` names it in errors).
pub fn png_info_bytes(path: &Path, png: &[u8]) -> Result<(u32, u32, u32)> {
    info_of(path, &decoder_of(path, Cursor::new(png))?)
}

/// Decodes an 8-bit grey or RGB PNG into `dst`, which must hold exactly `width * height * channels`
/// bytes (see [`png_info`]). Returns `(width, height, channels)`. No allocation beyond the decoder's.
pub fn decode_png_into(path: &Path, dst: &mut [u8]) -> Result<(u32, u32, u32)> {
    decode_into(path, decoder(path)?, dst)
}

/// [`decode_png_into`] from a PNG in memory (`path` names it in errors).
pub fn decode_png_bytes_into(path: &Path, png: &[u8], dst: &mut [u8]) -> Result<(u32, u32, u32)> {
    decode_into(path, decoder_of(path, Cursor::new(png))?, dst)
}

/// Largest image side the allocating readers ([`read_png`], [`read_disparity_png`],
/// [`read_road_mask`]) accept: they size their buffer from the PNG header, so a 74-byte file claiming
/// 20000 x 20000 pixels would otherwise cost gigabytes. The same bound as the wire's
/// `prop3d_frames::MAX_IMAGE_SIDE` (KITTI images are 1242 x 375).
pub const MAX_IMAGE_SIDE: u32 = 8192;

fn check_side(path: &Path, (w, h): (u32, u32)) -> Result<()> {
    if w > MAX_IMAGE_SIDE || h > MAX_IMAGE_SIDE {
        return Err(KittiError::UnsupportedImage {
            path: path.to_path_buf(),
            reason: format!(
                "{w}x{h} pixels in the header, over the {MAX_IMAGE_SIDE}x{MAX_IMAGE_SIDE} limit"
            ),
        });
    }
    Ok(())
}

/// Reads an 8-bit grey or RGB PNG (at most [`MAX_IMAGE_SIDE`] a side).
pub fn read_png(path: &Path) -> Result<Image<u8>> {
    let (w, h, c) = png_info(path)?;
    check_side(path, (w, h))?;
    let mut img = Image::new(w, h, c);
    decode_png_into(path, &mut img.data)?;
    Ok(img)
}

/// [`read_png`] of a PNG in memory (`path` names it in errors).
pub fn parse_png(path: &Path, png: &[u8]) -> Result<Image<u8>> {
    let (w, h, c) = png_info_bytes(path, png)?;
    check_side(path, (w, h))?;
    let mut img = Image::new(w, h, c);
    decode_png_bytes_into(path, png, &mut img.data)?;
    Ok(img)
}

/// Reads the left and right images of a stereo pair, which must have the same size and channels.
pub fn read_stereo_pair(left: &Path, right: &Path) -> Result<(Image<u8>, Image<u8>)> {
    let a = png_info(left)?;
    let b = png_info(right)?;
    check_pair(left, right, a, b)?;
    Ok((read_png(left)?, read_png(right)?))
}

/// Checks that two images (given by their `png_info`) form a pair.
pub fn check_pair(
    left: &Path,
    right: &Path,
    left_size: (u32, u32, u32),
    right_size: (u32, u32, u32),
) -> Result<()> {
    if left_size != right_size {
        return Err(KittiError::PairMismatch {
            left: left.to_path_buf(),
            right: right.to_path_buf(),
            left_size,
            right_size,
        });
    }
    Ok(())
}

/// Decodes a stereo pair into one buffer, left image then right image (the `StereoFrame` payload layout).
/// `dst` must hold exactly `2 * width * height * channels` bytes. Returns `(width, height, channels)`.
pub fn decode_stereo_pair_into(
    left: &Path,
    right: &Path,
    dst: &mut [u8],
) -> Result<(u32, u32, u32)> {
    let a = png_info(left)?;
    let b = png_info(right)?;
    check_pair(left, right, a, b)?;
    let n = a.0 as usize * a.1 as usize * a.2 as usize;
    if dst.len() != 2 * n {
        return Err(KittiError::BufferSize {
            path: left.to_path_buf(),
            expected: 2 * n,
            found: dst.len(),
        });
    }
    let (l, r) = dst.split_at_mut(n);
    decode_png_into(left, l)?;
    decode_png_into(right, r)?;
    Ok(a)
}

/// Reads a KITTI disparity PNG (16-bit grey, disparity = value / 256, 0 = no ground truth; at most
/// [`MAX_IMAGE_SIDE`] a side). Invalid pixels are 0.0 in the result.
pub fn read_disparity_png(path: &Path) -> Result<Image<f32>> {
    disparity_of(path, decoder(path)?)
}

/// [`read_disparity_png`] of a PNG in memory (`path` names it in errors).
pub fn parse_disparity_png(path: &Path, png: &[u8]) -> Result<Image<f32>> {
    disparity_of(path, decoder_of(path, Cursor::new(png))?)
}

fn disparity_of<R: BufRead + Seek>(path: &Path, d: PngDecoder<R>) -> Result<Image<f32>> {
    let (w, h) = d.dimensions();
    check_side(path, (w, h))?;
    if d.color_type() != image::ColorType::L16 {
        return Err(KittiError::UnsupportedImage {
            path: path.to_path_buf(),
            reason: format!(
                "color type {:?}, disparity maps are 16-bit grey",
                d.color_type()
            ),
        });
    }
    let n = w as usize * h as usize;
    let mut raw = vec![0u8; n * 2];
    d.read_image(&mut raw).map_err(|source| KittiError::Png {
        path: path.to_path_buf(),
        source,
    })?;
    // The decoder returns 16-bit samples in native byte order.
    let data = raw
        .chunks_exact(2)
        .map(|b| f32::from(u16::from_ne_bytes([b[0], b[1]])) / 256.0)
        .collect();
    Ok(Image {
        width: w,
        height: h,
        channels: 1,
        data,
    })
}

/// Writes a disparity map as a KITTI disparity PNG: `round(d * 256)` clamped to `1..=65535`, and 0 for
/// invalid pixels (`d <= 0` or not finite).
pub fn write_disparity_png(path: &Path, disparity: &Image<f32>) -> Result<()> {
    let n = disparity.width as usize * disparity.height as usize;
    if disparity.channels != 1 || disparity.data.len() != n {
        return Err(KittiError::BufferSize {
            path: path.to_path_buf(),
            expected: n,
            found: disparity.data.len(),
        });
    }
    let v: Vec<u16> = disparity
        .data
        .iter()
        .map(|&d| {
            if d > 0.0 && d.is_finite() {
                (d * 256.0).round().clamp(1.0, 65535.0) as u16
            } else {
                0
            }
        })
        .collect();
    let buf = image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_raw(
        disparity.width,
        disparity.height,
        v,
    )
    .ok_or_else(|| KittiError::BufferSize {
        path: path.to_path_buf(),
        expected: n,
        found: disparity.data.len(),
    })?;
    buf.save_with_format(path, image::ImageFormat::Png)
        .map_err(|source| KittiError::Png {
            path: path.to_path_buf(),
            source,
        })
}

/// Road-mask label: not road.
pub const ROAD_NO: u8 = 0;
/// Road-mask label: road.
pub const ROAD_YES: u8 = 1;
/// Road-mask label: outside the evaluated area (black in the ground truth).
pub const ROAD_DONT_CARE: u8 = 255;

/// Reads a KITTI road ground-truth mask (`gt_image_2/*_road_*.png`): as the road devkit, a pixel is road
/// where the blue channel is > 0 (magenta), evaluated where the red channel is > 0. Returns a one-channel
/// image of [`ROAD_YES`] / [`ROAD_NO`] / [`ROAD_DONT_CARE`].
pub fn read_road_mask(path: &Path) -> Result<Image<u8>> {
    let img = read_png(path)?;
    if img.channels != 3 {
        return Err(KittiError::UnsupportedImage {
            path: path.to_path_buf(),
            reason: "road masks are RGB".into(),
        });
    }
    let data = img
        .data
        .chunks_exact(3)
        .map(|p| {
            if p[0] == 0 {
                ROAD_DONT_CARE
            } else if p[2] > 0 {
                ROAD_YES
            } else {
                ROAD_NO
            }
        })
        .collect();
    Ok(Image {
        width: img.width,
        height: img.height,
        channels: 1,
        data,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn disparity_round_trip() {
        let dir = tempfile::tempdir().expect("tempdir");
        let p = dir.path().join("d.png");
        let mut img = Image::<f32>::new(5, 3, 1);
        img.data = vec![
            0.0,
            1.0,
            2.5,
            100.25,
            -3.0,
            f32::NAN,
            300.0,
            0.001,
            0.5,
            7.0,
            8.0,
            9.0,
            10.0,
            11.0,
            12.0,
        ];
        write_disparity_png(&p, &img).expect("write");
        let back = read_disparity_png(&p).expect("read");
        assert_eq!((back.width, back.height), (5, 3));
        let want = [
            0.0,
            1.0,
            2.5,
            100.25,
            0.0,
            0.0,
            65535.0 / 256.0,
            1.0 / 256.0,
            0.5,
            7.0,
            8.0,
            9.0,
            10.0,
            11.0,
            12.0,
        ];
        for (g, w) in back.data.iter().zip(want) {
            assert!((g - w).abs() < 1.0 / 512.0, "{g} vs {w}");
        }
    }

    #[test]
    fn png_into_checks_buffer() {
        let dir = tempfile::tempdir().expect("tempdir");
        let p = dir.path().join("a.png");
        let buf = image::RgbImage::from_fn(4, 2, |x, y| image::Rgb([x as u8, y as u8, 7]));
        buf.save(&p).expect("save");
        assert_eq!(png_info(&p).expect("info"), (4, 2, 3));
        let mut dst = vec![0u8; 24];
        decode_png_into(&p, &mut dst).expect("decode");
        assert_eq!(&dst[..6], &[0, 0, 7, 1, 0, 7]);
        let mut small = vec![0u8; 23];
        assert!(matches!(
            decode_png_into(&p, &mut small),
            Err(KittiError::BufferSize {
                expected: 24,
                found: 23,
                ..
            })
        ));
        let q = dir.path().join("b.png");
        image::RgbImage::new(4, 3).save(&q).expect("save");
        let e = read_stereo_pair(&p, &q).expect_err("mismatch");
        assert!(e.to_string().contains("a.png") && e.to_string().contains("b.png"));
    }
}
