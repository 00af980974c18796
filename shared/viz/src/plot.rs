//! Line plots as PNG: the same figure as `prop3d_kitti::eval::svg::Plot` (axes, grid, log x, legend),
//! rasterised, for viewers that do not show SVG; and latency over time from a run.

use crate::VizError;
use crate::canvas::{Canvas, Pen, Rgba};

/// One curve.
#[derive(Debug, Clone, PartialEq)]
pub struct ChartSeries {
    pub name: String,
    /// Points `(x, y)`; a non-finite point breaks the line.
    pub points: Vec<(f64, f64)>,
}

/// A line plot.
#[derive(Debug, Clone, PartialEq)]
pub struct Chart {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    pub x_range: (f64, f64),
    pub y_range: (f64, f64),
    /// Logarithmic x axis (range must be positive).
    pub log_x: bool,
    /// Legend at the bottom right instead of the top right.
    pub legend_bottom: bool,
    pub series: Vec<ChartSeries>,
}

/// The curve colours (those of the SVGs).
pub const COLORS: [Rgba; 6] = [
    Rgba::rgb(0x1f, 0x77, 0xb4),
    Rgba::rgb(0xd6, 0x27, 0x28),
    Rgba::rgb(0x2c, 0xa0, 0x2c),
    Rgba::rgb(0xff, 0x7f, 0x0e),
    Rgba::rgb(0x94, 0x67, 0xbd),
    Rgba::rgb(0x8c, 0x56, 0x4b),
];

// Twice the SVG's 480 x 340 layout.
const W: f32 = 960.0;
const H: f32 = 680.0;
const L: f32 = 120.0;
const R: f32 = 40.0;
const T: f32 = 60.0;
const B: f32 = 100.0;
const BLACK: Rgba = Rgba::rgb(0, 0, 0);

impl Chart {
    fn check(&self) -> Result<(), VizError> {
        let bad = |(a, b): (f64, f64), log: bool| {
            !(a.is_finite() && b.is_finite() && b > a && (!log || a > 0.0))
        };
        if bad(self.x_range, self.log_x) {
            return Err(VizError::Range {
                title: self.title.clone(),
                axis: "x",
                range: self.x_range,
            });
        }
        if bad(self.y_range, false) {
            return Err(VizError::Range {
                title: self.title.clone(),
                axis: "y",
                range: self.y_range,
            });
        }
        Ok(())
    }

    /// The canvas x of data x.
    pub fn tx(&self, x: f64) -> f32 {
        let (a, b) = self.x_range;
        let f = if self.log_x {
            (x.max(1e-300).ln() - a.ln()) / (b.ln() - a.ln())
        } else {
            (x - a) / (b - a)
        };
        L + f as f32 * (W - L - R)
    }

    /// The canvas y of data y.
    pub fn ty(&self, y: f64) -> f32 {
        let (a, b) = self.y_range;
        H - B - ((y - a) / (b - a)) as f32 * (H - T - B)
    }

    fn x_ticks(&self) -> Vec<f64> {
        let (a, b) = self.x_range;
        if self.log_x {
            let mut t = Vec::new();
            let mut v = 10f64.powf(a.log10().floor());
            while v <= b * 1.0001 {
                for m in [1.0, 2.0, 5.0] {
                    let x = v * m;
                    if x >= a * 0.9999 && x <= b * 1.0001 {
                        t.push(x);
                    }
                }
                v *= 10.0;
            }
            t
        } else {
            (0..=5).map(|i| a + (b - a) * f64::from(i) / 5.0).collect()
        }
    }

    /// Draws the plot.
    pub fn render(&self) -> Result<Canvas, VizError> {
        self.check()?;
        let mut c = Canvas::new(W as u32, H as u32, Rgba::rgb(255, 255, 255))?;
        let tw = c.text_width(&self.title, 26.0);
        c.text((W - tw) / 2.0, 12.0, 26.0, BLACK, &self.title);
        let (x0, x1) = (L, W - R);
        let (y0, y1) = (H - B, T);
        let grid = Pen::solid(Rgba::rgb(0xdd, 0xdd, 0xdd), 2.0);
        for xt in self.x_ticks() {
            let x = self.tx(xt);
            c.line((x, y0), (x, y1), grid);
            let s = fmt_tick(xt);
            let w = c.text_width(&s, 22.0);
            c.text(x - w / 2.0, y0 + 8.0, 22.0, BLACK, &s);
        }
        let (ya, yb) = self.y_range;
        for i in 0..=5 {
            let yt = ya + (yb - ya) * f64::from(i) / 5.0;
            let y = self.ty(yt);
            c.line((x0, y), (x1, y), grid);
            let s = fmt_tick(yt);
            let w = c.text_width(&s, 22.0);
            c.text(x0 - 8.0 - w, y - 12.0, 22.0, BLACK, &s);
        }
        c.polyline(
            &[(x0, y1), (x1, y1), (x1, y0), (x0, y0)],
            true,
            Pen::solid(BLACK, 2.0),
        );
        let w = c.text_width(&self.x_label, 22.0);
        c.text(
            (x0 + x1) / 2.0 - w / 2.0,
            H - 50.0,
            22.0,
            BLACK,
            &self.x_label,
        );
        // The y label, written vertically a character at a time (no rotated text).
        let n = self.y_label.chars().count() as f32;
        let mut y = (y0 + y1) / 2.0 - n * 22.0 / 2.0;
        for ch in self.y_label.chars() {
            let mut b = [0u8; 4];
            c.text(12.0, y, 20.0, BLACK, ch.encode_utf8(&mut b));
            y += 22.0;
        }
        c.set_clip(Some((
            x0 as u32,
            y1 as u32,
            (x1 - x0) as u32 + 1,
            (y0 - y1) as u32 + 1,
        )));
        let mut piece: Vec<(f32, f32)> = Vec::new();
        for (i, s) in self.series.iter().enumerate() {
            let pen = Pen::solid(COLORS[i % COLORS.len()], 4.0);
            piece.clear();
            for &(x, y) in &s.points {
                if !(x.is_finite() && y.is_finite()) || (self.log_x && x <= 0.0) {
                    if piece.len() > 1 {
                        c.polyline(&piece, false, pen);
                    }
                    piece.clear();
                    continue;
                }
                piece.push((self.tx(x), self.ty(y)));
            }
            if piece.len() > 1 {
                c.polyline(&piece, false, pen);
            }
        }
        c.set_clip(None);
        if !self.series.is_empty() {
            let lw = self
                .series
                .iter()
                .map(|s| c.text_width(&s.name, 20.0))
                .fold(0.0f32, f32::max)
                + 60.0;
            let lh = 30.0 * self.series.len() as f32 + 12.0;
            let ly = if self.legend_bottom {
                y0 - 8.0 - lh
            } else {
                T + 8.0
            };
            let lx = x1 - 10.0 - lw;
            c.fill_rect(lx, ly, lw, lh, Rgba(255, 255, 255, 220));
            c.polyline(
                &[(lx, ly), (lx + lw, ly), (lx + lw, ly + lh), (lx, ly + lh)],
                true,
                Pen::solid(Rgba::rgb(0x99, 0x99, 0x99), 2.0),
            );
            for (i, s) in self.series.iter().enumerate() {
                let y = ly + 20.0 + 30.0 * i as f32;
                c.line(
                    (lx + 10.0, y),
                    (lx + 45.0, y),
                    Pen::solid(COLORS[i % COLORS.len()], 4.0),
                );
                c.text(lx + 52.0, y - 12.0, 20.0, BLACK, &s.name);
            }
        }
        Ok(c)
    }

    /// Draws the plot and writes it as a PNG file.
    pub fn write_png(&self, path: &std::path::Path) -> Result<(), VizError> {
        self.render()?.write_png(path)
    }
}

fn fmt_tick(v: f64) -> String {
    if v.abs() >= 1000.0 || (v.fract() == 0.0 && v.abs() >= 1.0) {
        format!("{v:.0}")
    } else {
        let t = format!("{v:.2}");
        t.trim_end_matches('0').trim_end_matches('.').to_string()
    }
}

/// A latency-over-time chart: one series per row of `series` (name, `(seconds since start, ms)`), the
/// y range from 0 to the largest value (rounded up).
pub fn latency_chart(title: &str, series: Vec<ChartSeries>) -> Chart {
    let (mut t_max, mut y_max) = (0.0f64, 0.0f64);
    for s in &series {
        for &(t, y) in &s.points {
            if t.is_finite() && y.is_finite() {
                t_max = t_max.max(t);
                y_max = y_max.max(y);
            }
        }
    }
    let step = if y_max > 200.0 { 50.0 } else { 10.0 };
    Chart {
        title: title.into(),
        x_label: "time since the first frame (s)".into(),
        y_label: "ms".into(),
        x_range: (0.0, t_max.max(1.0)),
        y_range: (0.0, ((y_max / step).ceil() * step).max(step)),
        log_x: false,
        legend_bottom: false,
        series,
    }
}
