//! [`Canvas`]: an RGBA pixmap (tiny-skia) with the few primitives the pictures need: anti-aliased lines
//! and polygons, filled rectangles, single-pixel points, and text in the shipped font.

use ab_glyph::{Font, FontRef, PxScale, ScaleFont, point};
use tiny_skia::{
    FillRule, Mask, Paint, PathBuilder, Pixmap, PixmapMut, Rect, Stroke, StrokeDash, Transform,
};

use crate::VizError;

/// DejaVu Sans Mono 2.37 (Bitstream Vera licence, `fonts/LICENSE-DejaVu.txt`), compiled in so that a
/// picture looks the same on every machine and needs no font installed.
pub const FONT: &[u8] = include_bytes!("../fonts/DejaVuSansMono.ttf");

/// An sRGB colour, opaque unless `a < 255`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Rgba(pub u8, pub u8, pub u8, pub u8);

impl Rgba {
    pub const fn rgb(r: u8, g: u8, b: u8) -> Self {
        Self(r, g, b, 255)
    }

    pub const fn with_alpha(self, a: u8) -> Self {
        Self(self.0, self.1, self.2, a)
    }

    fn paint(self) -> Paint<'static> {
        let mut p = Paint::default();
        p.set_color_rgba8(self.0, self.1, self.2, self.3);
        p.anti_alias = true;
        p
    }
}

/// Line style.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pen {
    pub color: Rgba,
    pub width: f32,
    /// Dash and gap length (pixels); solid when `None`.
    pub dash: Option<(f32, f32)>,
}

impl Pen {
    pub const fn solid(color: Rgba, width: f32) -> Self {
        Self {
            color,
            width,
            dash: None,
        }
    }

    pub const fn dashed(color: Rgba, width: f32, on: f32, off: f32) -> Self {
        Self {
            color,
            width,
            dash: Some((on, off)),
        }
    }

    fn stroke(&self) -> Stroke {
        Stroke {
            width: self.width,
            dash: self
                .dash
                .and_then(|(a, b)| StrokeDash::new(vec![a, b], 0.0)),
            ..Stroke::default()
        }
    }
}

/// A drawing surface with a font.
pub struct Canvas {
    pixmap: Pixmap,
    font: FontRef<'static>,
    /// The clip mask and its rectangle `x0, y0, x1, y1` (exclusive).
    clip: Option<(Mask, (i32, i32, i32, i32))>,
}

impl std::fmt::Debug for Canvas {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Canvas")
            .field("width", &self.pixmap.width())
            .field("height", &self.pixmap.height())
            .finish()
    }
}

impl Canvas {
    /// A `width x height` canvas filled with `background`.
    pub fn new(width: u32, height: u32, background: Rgba) -> Result<Self, VizError> {
        let mut pixmap =
            Pixmap::new(width, height).ok_or(VizError::CanvasSize { width, height })?;
        let font = FontRef::try_from_slice(FONT).map_err(|_| VizError::Font)?;
        pixmap.fill(tiny_skia::Color::from_rgba8(
            background.0,
            background.1,
            background.2,
            background.3,
        ));
        Ok(Self {
            pixmap,
            font,
            clip: None,
        })
    }

    pub fn width(&self) -> u32 {
        self.pixmap.width()
    }

    pub fn height(&self) -> u32 {
        self.pixmap.height()
    }

    /// Resizes (only when the size changes) and fills with `background`.
    pub fn reset(&mut self, width: u32, height: u32, background: Rgba) -> Result<(), VizError> {
        if self.pixmap.width() != width || self.pixmap.height() != height {
            self.pixmap =
                Pixmap::new(width, height).ok_or(VizError::CanvasSize { width, height })?;
        }
        self.pixmap.fill(tiny_skia::Color::from_rgba8(
            background.0,
            background.1,
            background.2,
            background.3,
        ));
        Ok(())
    }

    /// The pixel at `(x, y)` as RGBA (premultiplied; the pictures are opaque, so plain RGB).
    pub fn pixel(&self, x: u32, y: u32) -> Option<Rgba> {
        self.pixmap
            .pixel(x, y)
            .map(|p| Rgba(p.red(), p.green(), p.blue(), p.alpha()))
    }

    /// Copies an 8-bit grey (`channels` 1) or RGB (3) image with its top-left corner at `(x0, y0)`.
    pub fn blit(
        &mut self,
        x0: u32,
        y0: u32,
        width: u32,
        height: u32,
        channels: u32,
        pixels: &[u8],
    ) -> Result<(), VizError> {
        let need = width as usize * height as usize * channels as usize;
        if !(channels == 1 || channels == 3) || pixels.len() < need {
            return Err(VizError::Image {
                width,
                height,
                channels,
                bytes: pixels.len(),
            });
        }
        let cw = self.pixmap.width();
        let ch = self.pixmap.height();
        let data = self.pixmap.data_mut();
        for y in 0..height.min(ch.saturating_sub(y0)) {
            let row = &pixels[(y * width * channels) as usize..][..(width * channels) as usize];
            for x in 0..width.min(cw.saturating_sub(x0)) {
                let o = (((y0 + y) * cw + x0 + x) * 4) as usize;
                let (r, g, b) = if channels == 1 {
                    let v = row[x as usize];
                    (v, v, v)
                } else {
                    let i = (x * 3) as usize;
                    (row[i], row[i + 1], row[i + 2])
                };
                data[o..o + 4].copy_from_slice(&[r, g, b, 255]);
            }
        }
        Ok(())
    }

    /// Sets one pixel (opaque), if inside.
    pub fn point(&mut self, x: i32, y: i32, c: Rgba) {
        if !self.inside(x, y) {
            return;
        }
        let o = ((y * self.pixmap.width() as i32 + x) * 4) as usize;
        self.pixmap.data_mut()[o..o + 4].copy_from_slice(&[c.0, c.1, c.2, 255]);
    }

    /// A polyline through `pts` (closed when `close`).
    pub fn polyline(&mut self, pts: &[(f32, f32)], close: bool, pen: Pen) {
        let mut pb = PathBuilder::new();
        for (i, &(x, y)) in pts.iter().enumerate() {
            if i == 0 {
                pb.move_to(x, y);
            } else {
                pb.line_to(x, y);
            }
        }
        if close {
            pb.close();
        }
        if let Some(path) = pb.finish() {
            self.pixmap.stroke_path(
                &path,
                &pen.color.paint(),
                &pen.stroke(),
                Transform::identity(),
                self.clip.as_ref().map(|c| &c.0),
            );
        }
    }

    /// A straight line.
    pub fn line(&mut self, a: (f32, f32), b: (f32, f32), pen: Pen) {
        self.polyline(&[a, b], false, pen);
    }

    /// A filled polygon.
    pub fn fill_polygon(&mut self, pts: &[(f32, f32)], c: Rgba) {
        let mut pb = PathBuilder::new();
        for (i, &(x, y)) in pts.iter().enumerate() {
            if i == 0 {
                pb.move_to(x, y);
            } else {
                pb.line_to(x, y);
            }
        }
        pb.close();
        if let Some(path) = pb.finish() {
            self.pixmap.fill_path(
                &path,
                &c.paint(),
                FillRule::Winding,
                Transform::identity(),
                self.clip.as_ref().map(|c| &c.0),
            );
        }
    }

    /// A filled axis-aligned rectangle.
    pub fn fill_rect(&mut self, x: f32, y: f32, w: f32, h: f32, c: Rgba) {
        // Axis-aligned, so without anti-aliasing: tiny-skia 0.11's anti-aliased `fill_rect` trips a
        // debug assertion on a rectangle with no whole pixel inside (scan/hairline_aa.rs).
        if let Some(r) = Rect::from_xywh(x, y, w, h) {
            let mut paint = c.paint();
            paint.anti_alias = false;
            self.pixmap.fill_rect(
                r,
                &paint,
                Transform::identity(),
                self.clip.as_ref().map(|c| &c.0),
            );
        }
    }

    /// A circle outline.
    pub fn circle(&mut self, cx: f32, cy: f32, r: f32, pen: Pen) {
        if let Some(path) = PathBuilder::from_circle(cx, cy, r) {
            self.pixmap.stroke_path(
                &path,
                &pen.color.paint(),
                &pen.stroke(),
                Transform::identity(),
                self.clip.as_ref().map(|c| &c.0),
            );
        }
    }

    /// Restricts later drawing to the rectangle `x, y, w, h` (`None`: the whole canvas).
    pub fn set_clip(&mut self, rect: Option<(u32, u32, u32, u32)>) {
        self.clip = rect.and_then(|(x, y, w, h)| {
            let mut m = Mask::new(self.pixmap.width(), self.pixmap.height())?;
            let r = Rect::from_xywh(x as f32, y as f32, w as f32, h as f32)?;
            m.fill_path(
                &PathBuilder::from_rect(r),
                FillRule::Winding,
                false,
                Transform::identity(),
            );
            Some((m, (x as i32, y as i32, (x + w) as i32, (y + h) as i32)))
        });
    }

    fn inside(&self, x: i32, y: i32) -> bool {
        let (w, h) = (self.pixmap.width() as i32, self.pixmap.height() as i32);
        let in_canvas = x >= 0 && y >= 0 && x < w && y < h;
        in_canvas
            && self
                .clip
                .as_ref()
                .is_none_or(|(_, (x0, y0, x1, y1))| x >= *x0 && y >= *y0 && x < *x1 && y < *y1)
    }

    /// Width of `text` at `size` px.
    pub fn text_width(&self, text: &str, size: f32) -> f32 {
        text_width(&self.font, text, size)
    }

    /// `text` with its top-left corner at `(x, y)`, `size` px high.
    pub fn text(&mut self, x: f32, y: f32, size: f32, c: Rgba, text: &str) {
        let clip = self.clip.as_ref().map(|c| c.1);
        draw_text(
            &mut self.pixmap.as_mut(),
            &self.font,
            clip,
            (x, y),
            size,
            c,
            text,
        );
    }

    /// `text` on a filled box (a label), top-left at `(x, y)`; returns the box width.
    pub fn label(&mut self, x: f32, y: f32, size: f32, fg: Rgba, bg: Rgba, text: &str) -> f32 {
        let w = self.text_width(text, size) + 6.0;
        self.fill_rect(x, y, w, size + 4.0, bg);
        self.text(x + 3.0, y + 2.0, size, fg, text);
        w
    }

    /// The picture as 8-bit RGB (alpha dropped: the pictures are opaque).
    pub fn to_rgb(&self) -> image::RgbImage {
        let (w, h) = (self.pixmap.width(), self.pixmap.height());
        let mut out = image::RgbImage::new(w, h);
        for (o, p) in out.pixels_mut().zip(self.pixmap.pixels()) {
            *o = image::Rgb([p.red(), p.green(), p.blue()]);
        }
        out
    }

    /// Writes the picture as a PNG file.
    pub fn write_png(&self, path: &std::path::Path) -> Result<(), VizError> {
        self.to_rgb()
            .save_with_format(path, image::ImageFormat::Png)
            .map_err(|source| VizError::Write {
                path: path.to_path_buf(),
                source,
            })
    }
}

fn text_width(font: &FontRef<'static>, text: &str, size: f32) -> f32 {
    let sf = font.as_scaled(PxScale::from(size));
    let mut w = 0.0;
    let mut prev = None;
    for ch in text.chars() {
        let id = sf.glyph_id(ch);
        if let Some(p) = prev {
            w += sf.kern(p, id);
        }
        w += sf.h_advance(id);
        prev = Some(id);
    }
    w
}

/// Rasterises `text` (top-left at `(x, y)`) and blends its coverage in colour `c`.
fn draw_text(
    pixmap: &mut PixmapMut<'_>,
    font: &FontRef<'static>,
    clip: Option<(i32, i32, i32, i32)>,
    (x, y): (f32, f32),
    size: f32,
    c: Rgba,
    text: &str,
) {
    let scale = PxScale::from(size);
    let sf = font.as_scaled(scale);
    let (w, h) = (pixmap.width() as i32, pixmap.height() as i32);
    let (x0, y0, x1, y1) = clip.unwrap_or((0, 0, w, h));
    let data = pixmap.data_mut();
    let mut caret = x;
    let mut prev = None;
    for ch in text.chars() {
        let id = sf.glyph_id(ch);
        if let Some(p) = prev {
            caret += sf.kern(p, id);
        }
        let glyph = id.with_scale_and_position(scale, point(caret, y + sf.ascent()));
        caret += sf.h_advance(id);
        prev = Some(id);
        let Some(outline) = font.outline_glyph(glyph) else {
            continue;
        };
        let b = outline.px_bounds();
        outline.draw(|gx, gy, cov| {
            let px = b.min.x as i32 + gx as i32;
            let py = b.min.y as i32 + gy as i32;
            if px < x0.max(0) || py < y0.max(0) || px >= x1.min(w) || py >= y1.min(h) {
                return;
            }
            let a = (cov.clamp(0.0, 1.0) * f32::from(c.3) / 255.0).clamp(0.0, 1.0);
            let o = ((py * w + px) * 4) as usize;
            for (k, v) in [c.0, c.1, c.2].into_iter().enumerate() {
                let dst = f32::from(data[o + k]);
                data[o + k] = (dst + (f32::from(v) - dst) * a).round() as u8;
            }
            data[o + 3] = 255;
        });
    }
}
