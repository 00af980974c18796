//! Hand-written SVG line plots (no plotting crate): the devkit's precision-recall figures and the paper's
//! recall figures; [`Plot::write_png`] draws the same figure as PNG (prop3d-viz).

use std::fmt::Write as _;

/// One curve of a plot.
#[derive(Debug, Clone)]
pub struct Series {
    /// Legend text.
    pub name: String,
    /// Points `(x, y)`; non-finite points break the line.
    pub points: Vec<(f64, f64)>,
}

/// A line plot.
#[derive(Debug, Clone)]
pub struct Plot {
    /// Title.
    pub title: String,
    /// X-axis label.
    pub x_label: String,
    /// Y-axis label.
    pub y_label: String,
    /// X range.
    pub x_range: (f64, f64),
    /// Y range.
    pub y_range: (f64, f64),
    /// Logarithmic x axis (range must be positive).
    pub log_x: bool,
    /// Legend in the bottom-right corner instead of the top-right one.
    pub legend_bottom: bool,
    /// Curves.
    pub series: Vec<Series>,
}

const COLORS: [&str; 6] = [
    "#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b",
];
const W: f64 = 480.0;
const H: f64 = 340.0;
const L: f64 = 60.0;
const R: f64 = 20.0;
const T: f64 = 30.0;
const B: f64 = 50.0;

fn esc(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
}

impl Plot {
    fn tx(&self, x: f64) -> f64 {
        let (a, b) = self.x_range;
        let f = if self.log_x {
            (x.max(1e-300).ln() - a.ln()) / (b.ln() - a.ln())
        } else {
            (x - a) / (b - a)
        };
        L + f * (W - L - R)
    }

    fn ty(&self, y: f64) -> f64 {
        let (a, b) = self.y_range;
        H - B - (y - a) / (b - a) * (H - T - B)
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
            (0..=5).map(|i| a + (b - a) * i as f64 / 5.0).collect()
        }
    }

    /// Renders the plot as an SVG document.
    pub fn to_svg(&self) -> String {
        let mut s = String::new();
        let _ = writeln!(
            s,
            r#"<svg xmlns="http://www.w3.org/2000/svg" width="{W}" height="{H}" viewBox="0 0 {W} {H}" font-family="Helvetica,Arial,sans-serif" font-size="11">"#
        );
        let _ = writeln!(s, r#"<rect width="{W}" height="{H}" fill="white"/>"#);
        let _ = writeln!(
            s,
            r#"<text x="{}" y="18" text-anchor="middle" font-size="13">{}</text>"#,
            W / 2.0,
            esc(&self.title)
        );
        // Axes and grid.
        let (x0, x1) = (L, W - R);
        let (y0, y1) = (H - B, T);
        for xt in self.x_ticks() {
            let x = self.tx(xt);
            let _ = writeln!(
                s,
                r##"<line x1="{x:.1}" y1="{y0}" x2="{x:.1}" y2="{y1}" stroke="#ddd"/><text x="{x:.1}" y="{}" text-anchor="middle">{}</text>"##,
                y0 + 14.0,
                fmt_tick(xt)
            );
        }
        let (ya, yb) = self.y_range;
        for i in 0..=5 {
            let yt = ya + (yb - ya) * i as f64 / 5.0;
            let y = self.ty(yt);
            let _ = writeln!(
                s,
                r##"<line x1="{x0}" y1="{y:.1}" x2="{x1}" y2="{y:.1}" stroke="#ddd"/><text x="{}" y="{:.1}" text-anchor="end">{}</text>"##,
                x0 - 4.0,
                y + 4.0,
                fmt_tick(yt)
            );
        }
        let _ = writeln!(
            s,
            r#"<rect x="{x0}" y="{y1}" width="{}" height="{}" fill="none" stroke="black"/>"#,
            x1 - x0,
            y0 - y1
        );
        let _ = writeln!(
            s,
            r#"<text x="{}" y="{}" text-anchor="middle">{}</text>"#,
            (x0 + x1) / 2.0,
            H - 12.0,
            esc(&self.x_label)
        );
        let _ = writeln!(
            s,
            r#"<text x="14" y="{}" text-anchor="middle" transform="rotate(-90 14 {})">{}</text>"#,
            (y0 + y1) / 2.0,
            (y0 + y1) / 2.0,
            esc(&self.y_label)
        );
        // Curves.
        for (i, ser) in self.series.iter().enumerate() {
            let color = COLORS[i % COLORS.len()];
            let mut d = String::new();
            let mut pen_down = false;
            for &(x, y) in &ser.points {
                if !(x.is_finite() && y.is_finite()) || (self.log_x && x <= 0.0) {
                    pen_down = false;
                    continue;
                }
                let _ = write!(
                    d,
                    "{}{:.1},{:.1} ",
                    if pen_down { "L" } else { "M" },
                    self.tx(x),
                    self.ty(y)
                );
                pen_down = true;
            }
            let _ = writeln!(
                s,
                r#"<path d="{}" fill="none" stroke="{color}" stroke-width="2"/>"#,
                d.trim_end()
            );
        }
        // Legend on top of the curves, on a light background.
        let legend_h = 15.0 * self.series.len() as f64 + 6.0;
        let legend_y = if self.legend_bottom {
            y0 - 4.0 - legend_h
        } else {
            T + 4.0
        };
        if !self.series.is_empty() {
            let _ = writeln!(
                s,
                r##"<rect x="{}" y="{}" width="120" height="{}" fill="white" fill-opacity="0.85" stroke="#999"/>"##,
                x1 - 125.0,
                legend_y,
                legend_h
            );
        }
        for (i, ser) in self.series.iter().enumerate() {
            let color = COLORS[i % COLORS.len()];
            let ly = legend_y + 10.0 + 15.0 * i as f64;
            let _ = writeln!(
                s,
                r#"<line x1="{}" y1="{ly}" x2="{}" y2="{ly}" stroke="{color}" stroke-width="2"/><text x="{}" y="{}">{}</text>"#,
                x1 - 120.0,
                x1 - 100.0,
                x1 - 95.0,
                ly + 4.0,
                esc(&ser.name)
            );
        }
        s.push_str("</svg>\n");
        s
    }
}

impl Plot {
    /// The same figure for the PNG renderer (`prop3d_viz::plot`).
    pub fn to_chart(&self) -> prop3d_viz::Chart {
        prop3d_viz::Chart {
            title: self.title.clone(),
            x_label: self.x_label.clone(),
            y_label: self.y_label.clone(),
            x_range: self.x_range,
            y_range: self.y_range,
            log_x: self.log_x,
            legend_bottom: self.legend_bottom,
            series: self
                .series
                .iter()
                .map(|s| prop3d_viz::ChartSeries {
                    name: s.name.clone(),
                    points: s.points.clone(),
                })
                .collect(),
        }
    }

    /// Writes the plot as a PNG file (the SVG's figure, rasterised at twice its size).
    pub fn write_png(&self, path: &std::path::Path) -> Result<(), prop3d_viz::VizError> {
        self.to_chart().write_png(path)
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn renders_curves_and_breaks() {
        let p = Plot {
            title: "Car <test>".into(),
            x_label: "# candidates".into(),
            y_label: "recall".into(),
            x_range: (1.0, 1000.0),
            y_range: (0.0, 1.0),
            log_x: true,
            legend_bottom: false,
            series: vec![Series {
                name: "moderate".into(),
                points: vec![(1.0, 0.0), (10.0, 0.5), (f64::NAN, 0.1), (1000.0, 1.0)],
            }],
        };
        let s = p.to_svg();
        assert!(s.starts_with("<svg") && s.ends_with("</svg>\n"));
        assert!(s.contains("Car &lt;test&gt;"));
        // Two path pieces: the NaN breaks the line.
        assert_eq!(s.matches(" M").count() + s.matches("\"M").count(), 2);
        // x = 1 maps to the left edge, y = 1 to the top.
        assert!(s.contains(&format!("M{:.1},{:.1}", L, H - B)));
        assert!(s.contains(&format!("M{:.1},{:.1}", W - R, T)));
    }
}
