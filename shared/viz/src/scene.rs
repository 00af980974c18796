//! One frame as a picture: the left image with the boxes, and a bird's-eye view (BEV) beside it.
//!
//! Layout (see [`Layout`]): a title bar across the top; below it on the left the camera image with the
//! 2D boxes (thin) and the projected 3D boxes (the eight KITTI corners through `P2`, clipped at the near
//! plane, the front face crossed), a label `class score` on each; under the image a table of the drawn
//! detections. On the right the BEV: camera at the bottom centre, x to the right, z (forward) up, range
//! arcs every 10 m, the camera's field of view, the ground plane's visible extent (the part of the
//! plane between the image's bottom row and the BEV's far edge, inside the field of view), the point
//! cloud coloured by height above that plane, and the box footprints with a heading tick.
//! Ground-truth boxes, when given, are dashed white in both views.

use prop3d_geometry::{Box3d, Calibration, Plane};

use crate::VizError;
use crate::canvas::{Canvas, Pen, Rgba};

/// The classes the pictures colour.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Class {
    Car,
    Pedestrian,
    Cyclist,
    /// Any other KITTI type (Van, Truck, ...).
    Other,
}

impl Class {
    /// The class of a KITTI type name (`Car`, `Pedestrian`, `Cyclist`; anything else is `Other`).
    pub fn from_kitti(name: &str) -> Self {
        match name {
            "Car" => Self::Car,
            "Pedestrian" => Self::Pedestrian,
            "Cyclist" => Self::Cyclist,
            _ => Self::Other,
        }
    }

    /// The class of a wire class index (`prop3d_frames::ObjectClass`: 0 Car, 1 Pedestrian, 2 Cyclist).
    pub fn from_index(i: u32) -> Self {
        match i {
            0 => Self::Car,
            1 => Self::Pedestrian,
            2 => Self::Cyclist,
            _ => Self::Other,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::Car => "Car",
            Self::Pedestrian => "Pedestrian",
            Self::Cyclist => "Cyclist",
            Self::Other => "Other",
        }
    }

    /// The colour of the class's boxes.
    pub fn color(self) -> Rgba {
        match self {
            Self::Car => Rgba::rgb(40, 255, 90),
            Self::Pedestrian => Rgba::rgb(255, 60, 60),
            Self::Cyclist => Rgba::rgb(255, 200, 0),
            Self::Other => Rgba::rgb(190, 130, 255),
        }
    }
}

/// The colour of ground-truth boxes.
pub const TRUTH: Rgba = Rgba::rgb(255, 255, 255);

/// One box to draw.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Object {
    pub class: Class,
    /// Detection score; `None` for ground truth.
    pub score: Option<f32>,
    /// The 3D box in the rectified camera frame (KITTI location, h w l, rotation_y).
    pub box3d: Box3d,
    /// The 2D box `x1 y1 x2 y2` in image_2, if any.
    pub bbox2d: Option<[f64; 4]>,
    /// Ground truth (dashed white) rather than a detection.
    pub truth: bool,
}

/// An 8-bit grey or RGB image, row-major.
#[derive(Debug, Clone, Copy)]
pub struct ImageRef<'a> {
    pub width: u32,
    pub height: u32,
    /// 1 (grey) or 3 (RGB).
    pub channels: u32,
    pub pixels: &'a [u8],
}

/// What to draw for one frame.
#[derive(Debug, Clone, Copy)]
pub struct Scene<'a> {
    /// The title bar's text (frame id, mode, counts).
    pub title: &'a str,
    pub image: ImageRef<'a>,
    pub calib: &'a Calibration,
    /// Points in the rectified camera frame, `x y z w` quadruples (the depth frame's layout).
    pub points: &'a [f32],
    /// The cloud's name in the BEV legend (`stereo`, `LIDAR`).
    pub cloud: &'a str,
    /// The road plane (KITTI `planes` convention), if known.
    pub plane: Option<Plane>,
    /// Detections and ground truth.
    pub objects: &'a [Object],
}

/// Drawing options.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Options {
    /// Detections below this score are not drawn.
    pub min_score: f32,
    /// The BEV's depth range (m, forward from the camera).
    pub bev_forward_m: f32,
    /// The BEV's half width (m, to each side of the camera).
    pub bev_side_m: f32,
}

impl Default for Options {
    fn default() -> Self {
        Self {
            min_score: 0.3,
            bev_forward_m: 60.0,
            bev_side_m: 25.0,
        }
    }
}

/// Where the panes are on the canvas.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Layout {
    pub width: u32,
    pub height: u32,
    /// Top-left corner of the camera image.
    pub image_origin: (u32, u32),
    /// Top-left corner and size of the BEV.
    pub bev_origin: (u32, u32),
    pub bev_size: (u32, u32),
    /// BEV scale.
    pub px_per_m: f32,
}

const BAR: u32 = 26;
const GAP: u32 = 8;
const BACKGROUND: Rgba = Rgba::rgb(24, 24, 28);
const BEV_BACKGROUND: Rgba = Rgba::rgb(12, 12, 16);
const GRID: Rgba = Rgba(255, 255, 255, 60);
const TEXT: Rgba = Rgba::rgb(235, 235, 235);
const GROUND: Rgba = Rgba(60, 140, 255, 45);
/// Corners 0-1 are the front (local +x, the heading) of a KITTI box; the edges of the box.
const EDGES: [(usize, usize); 12] = [
    (0, 1),
    (1, 2),
    (2, 3),
    (3, 0),
    (4, 5),
    (5, 6),
    (6, 7),
    (7, 4),
    (0, 4),
    (1, 5),
    (2, 6),
    (3, 7),
];
/// Camera-2 depth below which a box edge is cut (m).
const NEAR_M: f64 = 0.2;

impl Layout {
    /// The layout for an image of `w x h` pixels.
    pub fn new(w: u32, h: u32, opts: &Options) -> Self {
        let bev_h = (2 * h).max(500);
        let px_per_m = bev_h as f32 / opts.bev_forward_m;
        let bev_w = (2.0 * opts.bev_side_m * px_per_m).round() as u32;
        let height = BAR + bev_h.max(h + 120);
        Self {
            width: w + GAP + bev_w,
            height,
            image_origin: (0, BAR),
            bev_origin: (w + GAP, BAR),
            bev_size: (bev_w, bev_h),
            px_per_m,
        }
    }

    /// The canvas pixel of BEV point `(x, z)` (rectified camera frame, metres).
    pub fn bev_px(&self, x: f64, z: f64) -> (f32, f32) {
        let (ox, oy) = self.bev_origin;
        let (w, h) = self.bev_size;
        (
            ox as f32 + w as f32 / 2.0 + x as f32 * self.px_per_m,
            oy as f32 + h as f32 - z as f32 * self.px_per_m,
        )
    }
}

/// Draws frames; keeps its canvas between frames of one size.
#[derive(Debug)]
pub struct Renderer {
    canvas: Canvas,
    opts: Options,
    layout: Layout,
    /// Scratch for the table lines.
    line: String,
    order: Vec<usize>,
}

impl Renderer {
    pub fn new(opts: Options) -> Result<Self, VizError> {
        let layout = Layout::new(1242, 375, &opts);
        Ok(Self {
            canvas: Canvas::new(layout.width, layout.height, BACKGROUND)?,
            opts,
            layout,
            line: String::with_capacity(128),
            order: Vec::with_capacity(64),
        })
    }

    pub fn options(&self) -> &Options {
        &self.opts
    }

    /// The layout of the last picture.
    pub fn layout(&self) -> &Layout {
        &self.layout
    }

    /// The last picture.
    pub fn canvas(&self) -> &Canvas {
        &self.canvas
    }

    /// Draws `scene`; [`Renderer::canvas`] then holds the picture.
    pub fn render(&mut self, s: &Scene<'_>) -> Result<(), VizError> {
        if !s.points.len().is_multiple_of(4) {
            return Err(VizError::Cloud {
                len: s.points.len(),
            });
        }
        let img = s.image;
        self.layout = Layout::new(img.width, img.height, &self.opts);
        let l = self.layout;
        self.canvas.set_clip(None);
        self.canvas.reset(l.width, l.height, BACKGROUND)?;
        self.canvas.blit(
            l.image_origin.0,
            l.image_origin.1,
            img.width,
            img.height,
            img.channels,
            img.pixels,
        )?;
        // The drawn objects: ground truth first, then detections above the threshold, best last (on top).
        self.order.clear();
        self.order.extend(
            s.objects
                .iter()
                .enumerate()
                .filter(|(_, o)| o.truth || o.score.unwrap_or(1.0) >= self.opts.min_score)
                .map(|(i, _)| i),
        );
        self.order.sort_by(|&a, &b| {
            let key = |o: &Object| (!o.truth, o.score.unwrap_or(0.0));
            key(&s.objects[a])
                .partial_cmp(&key(&s.objects[b]))
                .unwrap_or(std::cmp::Ordering::Equal)
        });
        self.title(s);
        self.image_boxes(s);
        self.table(s);
        self.bev(s);
        Ok(())
    }

    /// Renders and writes `path`.
    pub fn write(&mut self, s: &Scene<'_>, path: &std::path::Path) -> Result<(), VizError> {
        self.render(s)?;
        self.canvas.write_png(path)
    }

    fn title(&mut self, s: &Scene<'_>) {
        let c = &mut self.canvas;
        c.text(6.0, 5.0, 15.0, TEXT, s.title);
        // Legend, right-aligned.
        let mut x = self.layout.width as f32 - 6.0;
        let items = [
            ("ground truth", TRUTH, true),
            (Class::Cyclist.name(), Class::Cyclist.color(), false),
            (Class::Pedestrian.name(), Class::Pedestrian.color(), false),
            (Class::Car.name(), Class::Car.color(), false),
        ];
        for (name, color, dashed) in items {
            let w = c.text_width(name, 13.0);
            x -= w;
            c.text(x, 7.0, 13.0, TEXT, name);
            x -= 26.0;
            let pen = if dashed {
                Pen::dashed(color, 2.0, 4.0, 3.0)
            } else {
                Pen::solid(color, 3.0)
            };
            c.line((x, 14.0), (x + 20.0, 14.0), pen);
            x -= 14.0;
        }
    }

    fn image_boxes(&mut self, s: &Scene<'_>) {
        let l = self.layout;
        let (ox, oy) = (l.image_origin.0 as f32, l.image_origin.1 as f32);
        self.canvas.set_clip(Some((
            l.image_origin.0,
            l.image_origin.1,
            s.image.width,
            s.image.height,
        )));
        for &i in &self.order {
            let o = &s.objects[i];
            let (color, width) = if o.truth {
                (TRUTH, 1.5)
            } else {
                (o.class.color(), 2.0)
            };
            let pen = if o.truth {
                Pen::dashed(color, width, 5.0, 4.0)
            } else {
                Pen::solid(color, width)
            };
            if let Some(b) = o.bbox2d
                && !o.truth
            {
                let r = [
                    (ox + b[0] as f32, oy + b[1] as f32),
                    (ox + b[2] as f32, oy + b[1] as f32),
                    (ox + b[2] as f32, oy + b[3] as f32),
                    (ox + b[0] as f32, oy + b[3] as f32),
                ];
                self.canvas
                    .polyline(&r, true, Pen::solid(color.with_alpha(150), 1.0));
            }
            let corners = o.box3d.corners();
            for &(a, b) in &EDGES {
                if let Some((p, q)) = project_edge(s.calib, corners[a], corners[b]) {
                    self.canvas
                        .line((ox + p.0, oy + p.1), (ox + q.0, oy + q.1), pen);
                }
            }
            // The front face crossed: the heading.
            for (a, b) in [(0, 5), (1, 4)] {
                if let Some((p, q)) = project_edge(s.calib, corners[a], corners[b]) {
                    self.canvas.line(
                        (ox + p.0, oy + p.1),
                        (ox + q.0, oy + q.1),
                        Pen::solid(color.with_alpha(140), 1.0),
                    );
                }
            }
        }
        // Labels last, so no line crosses them.
        for &i in &self.order {
            let o = &s.objects[i];
            let Some(score) = o.score.filter(|_| !o.truth) else {
                continue;
            };
            let anchor = o
                .bbox2d
                .map(|b| (b[0] as f32, b[1] as f32))
                .or_else(|| top_left(s.calib, &o.box3d));
            let Some((x, y)) = anchor else { continue };
            self.line.clear();
            use std::fmt::Write as _;
            let _ = write!(self.line, "{} {score:.2}", short(o.class));
            let y = (oy + y - 17.0).max(oy);
            self.canvas.label(
                ox + x.max(0.0),
                y,
                12.0,
                Rgba::rgb(0, 0, 0),
                o.class.color(),
                &self.line,
            );
        }
        self.canvas.set_clip(None);
    }

    fn table(&mut self, s: &Scene<'_>) {
        use std::fmt::Write as _;
        let l = self.layout;
        let x = 8.0;
        let mut y = (l.image_origin.1 + s.image.height + 8) as f32;
        let bottom = l.height as f32 - 16.0;
        let n_truth = s.objects.iter().filter(|o| o.truth).count();
        let n_det = s.objects.iter().filter(|o| !o.truth).count();
        let n_drawn = self.order.iter().filter(|&&i| !s.objects[i].truth).count();
        self.line.clear();
        let _ = write!(
            self.line,
            "{n_drawn} of {n_det} detections with score >= {:.2}; {n_truth} ground-truth boxes",
            self.opts.min_score
        );
        self.canvas.text(x, y, 14.0, TEXT, &self.line);
        y += 20.0;
        for k in (0..self.order.len()).rev() {
            let o = s.objects[self.order[k]];
            if o.truth {
                continue;
            }
            if y > bottom {
                break;
            }
            let b = &o.box3d;
            self.line.clear();
            let _ = write!(
                self.line,
                "{:<10} {:.2}   x {:6.1} m  z {:5.1} m   l w h {:.1} {:.1} {:.1}   yaw {:5.2}",
                o.class.name(),
                o.score.unwrap_or(0.0),
                b.location[0],
                b.location[2],
                b.l,
                b.w,
                b.h,
                b.rotation_y
            );
            self.canvas.fill_rect(x, y + 3.0, 8.0, 8.0, o.class.color());
            self.canvas.text(x + 14.0, y, 13.0, TEXT, &self.line);
            y += 17.0;
        }
    }

    fn bev(&mut self, s: &Scene<'_>) {
        use std::fmt::Write as _;
        let l = self.layout;
        let (bx, by) = l.bev_origin;
        let (bw, bh) = l.bev_size;
        self.canvas
            .fill_rect(bx as f32, by as f32, bw as f32, bh as f32, BEV_BACKGROUND);
        self.canvas.set_clip(Some((bx, by, bw, bh)));
        let far = f64::from(self.opts.bev_forward_m);
        let (fx, cx) = (s.calib.fx(), s.calib.principal_point().0);
        // The field of view: x = (u - cx) z / fx at the image's left and right edges.
        let fov = |u: f64, z: f64| (u - cx) * z / fx;
        let w_img = f64::from(s.image.width.max(1) - 1);
        // The ground plane's extent: from where the bottom image row meets the plane to the far edge.
        if let Some(p) = s.plane {
            let v = f64::from(s.image.height.max(1) - 1);
            let hit = |u: f64| ray_plane(s.calib, &p, u, v);
            if let (Some(a), Some(b)) = (hit(0.0), hit(w_img))
                && a[2] < far
                && b[2] < far
            {
                let poly = [
                    l.bev_px(a[0], a[2]),
                    l.bev_px(b[0], b[2]),
                    l.bev_px(fov(w_img, far), far),
                    l.bev_px(fov(0.0, far), far),
                ];
                self.canvas.fill_polygon(&poly, GROUND);
                self.canvas
                    .polyline(&poly, true, Pen::solid(GROUND.with_alpha(140), 1.0));
            }
        }
        // Range grid: arcs every 10 m, lines every 10 m to the sides.
        let origin = l.bev_px(0.0, 0.0);
        let mut r = 10.0;
        while r <= far * 1.5 {
            self.canvas.circle(
                origin.0,
                origin.1,
                r as f32 * l.px_per_m,
                Pen::solid(GRID, 1.0),
            );
            r += 10.0;
        }
        let side = f64::from(self.opts.bev_side_m);
        let mut x = -((side / 10.0).floor() * 10.0);
        while x <= side {
            let a = l.bev_px(x, 0.0);
            let b = l.bev_px(x, far);
            self.canvas
                .line(a, b, Pen::dashed(GRID.with_alpha(35), 1.0, 2.0, 4.0));
            x += 10.0;
        }
        for (u, _) in [(0.0, 0), (w_img, 1)] {
            let b = l.bev_px(fov(u, far), far);
            self.canvas
                .line(origin, b, Pen::solid(Rgba(255, 255, 255, 90), 1.0));
        }
        // The cloud, coloured by height above the plane (or below the camera without one).
        for q in s.points.chunks_exact(4) {
            let (x, y, z) = (f64::from(q[0]), f64::from(q[1]), f64::from(q[2]));
            if !(x.is_finite() && y.is_finite() && z.is_finite()) || z <= 0.0 || z > far {
                continue;
            }
            let h = match s.plane {
                Some(p) => p.signed_distance([x, y, z]),
                None => 1.65 - y,
            };
            let (px, py) = l.bev_px(x, z);
            self.canvas
                .point(px as i32, py as i32, height_color(h as f32));
        }
        // Boxes: footprints, and a tick from the centre to the front edge.
        for &i in &self.order {
            let o = &s.objects[i];
            let c = o.box3d.bev_corners();
            let poly: [(f32, f32); 4] = std::array::from_fn(|k| l.bev_px(c[k][0], c[k][1]));
            let (pen, tick) = if o.truth {
                (Pen::dashed(TRUTH, 1.5, 4.0, 3.0), Pen::solid(TRUTH, 1.0))
            } else {
                (
                    Pen::solid(o.class.color(), 2.0),
                    Pen::solid(o.class.color(), 2.0),
                )
            };
            self.canvas.polyline(&poly, true, pen);
            let centre = l.bev_px(o.box3d.location[0], o.box3d.location[2]);
            let front = ((poly[0].0 + poly[1].0) / 2.0, (poly[0].1 + poly[1].1) / 2.0);
            self.canvas.line(centre, front, tick);
        }
        // Range labels and the legend.
        let mut r = 10.0;
        while r < far {
            let (px, py) = l.bev_px(0.0, r);
            self.line.clear();
            let _ = write!(self.line, "{r:.0} m");
            self.canvas.text(
                px + 3.0,
                py - 14.0,
                11.0,
                Rgba(255, 255, 255, 160),
                &self.line,
            );
            r += 10.0;
        }
        self.line.clear();
        let n = s.points.len() / 4;
        let _ = write!(self.line, "bird's-eye view, {} cloud, {n} points", s.cloud);
        self.canvas
            .text(bx as f32 + 6.0, by as f32 + 4.0, 12.0, TEXT, &self.line);
        self.line.clear();
        match s.plane {
            Some(p) => {
                let pitch = p.normal[2].atan2(-p.normal[1]).to_degrees();
                let _ = write!(
                    self.line,
                    "ground plane: camera {:.2} m above, pitch {pitch:.1} deg (blue: its visible extent)",
                    p.offset
                );
            }
            None => {
                let _ = write!(self.line, "no ground plane");
            }
        }
        self.canvas
            .text(bx as f32 + 6.0, by as f32 + 20.0, 12.0, TEXT, &self.line);
        // Colour bar of the heights.
        let (x0, y0) = (bx as f32 + 6.0, by as f32 + 40.0);
        for k in 0..100 {
            let h = -0.5 + 3.0 * k as f32 / 99.0;
            self.canvas
                .fill_rect(x0 + k as f32 * 1.2, y0, 1.3, 8.0, height_color(h));
        }
        self.canvas.text(
            x0 + 126.0,
            y0 - 3.0,
            11.0,
            TEXT,
            "height above ground -0.5 .. 2.5 m",
        );
        self.canvas.set_clip(None);
    }
}

fn short(c: Class) -> &'static str {
    match c {
        Class::Car => "Car",
        Class::Pedestrian => "Ped",
        Class::Cyclist => "Cyc",
        Class::Other => "Obj",
    }
}

/// The height colour map: blue (below the ground) to green to yellow to red (2.5 m and above).
pub fn height_color(h: f32) -> Rgba {
    const STOPS: [(f32, [f32; 3]); 5] = [
        (-0.5, [40.0, 60.0, 200.0]),
        (0.0, [40.0, 150.0, 220.0]),
        (0.5, [60.0, 210.0, 120.0]),
        (1.5, [240.0, 220.0, 60.0]),
        (2.5, [240.0, 80.0, 50.0]),
    ];
    let h = h.clamp(STOPS[0].0, STOPS[4].0);
    let k = STOPS.iter().position(|s| s.0 >= h).unwrap_or(4).max(1);
    let (a, b) = (STOPS[k - 1], STOPS[k]);
    let t = ((h - a.0) / (b.0 - a.0)).clamp(0.0, 1.0);
    let c: [u8; 3] = std::array::from_fn(|i| (a.1[i] + (b.1[i] - a.1[i]) * t) as u8);
    Rgba::rgb(c[0], c[1], c[2])
}

/// Projects the segment `a -> b` (rectified camera frame) into image_2, cut at the near plane; `None`
/// when it lies behind it.
pub fn project_edge(
    calib: &Calibration,
    a: [f64; 3],
    b: [f64; 3],
) -> Option<((f32, f32), (f32, f32))> {
    let hom = |p: [f64; 3]| -> [f64; 3] {
        let m = &calib.p2;
        std::array::from_fn(|r| m[(r, 0)] * p[0] + m[(r, 1)] * p[1] + m[(r, 2)] * p[2] + m[(r, 3)])
    };
    let (mut ha, mut hb) = (hom(a), hom(b));
    if ha[2] < NEAR_M && hb[2] < NEAR_M {
        return None;
    }
    // Homogeneous coordinates are linear in the 3D point, so cutting them cuts the segment.
    let cut = |p: [f64; 3], q: [f64; 3]| -> [f64; 3] {
        let t = (NEAR_M - p[2]) / (q[2] - p[2]);
        std::array::from_fn(|i| p[i] + t * (q[i] - p[i]))
    };
    if ha[2] < NEAR_M {
        ha = cut(ha, hb);
    } else if hb[2] < NEAR_M {
        hb = cut(hb, ha);
    }
    let px = |h: [f64; 3]| ((h[0] / h[2]) as f32, (h[1] / h[2]) as f32);
    Some((px(ha), px(hb)))
}

/// The top-left corner of a box's projection (the label's anchor), if any corner is in front.
fn top_left(calib: &Calibration, b: &Box3d) -> Option<(f32, f32)> {
    let mut best: Option<(f32, f32)> = None;
    for c in b.corners() {
        let (u, v, w) = calib.rect_to_image(c);
        if w > NEAR_M {
            let (u, v) = (u as f32, v as f32);
            best = Some(best.map_or((u, v), |(bu, bv)| (bu.min(u), bv.min(v))));
        }
    }
    best
}

/// Where the ray through pixel `(u, v)` of image_2 meets the plane (in front of the camera).
fn ray_plane(calib: &Calibration, p: &Plane, u: f64, v: f64) -> Option<[f64; 3]> {
    let c = calib.image_to_rect(u, v, 0.0);
    let f = calib.image_to_rect(u, v, 1.0);
    let d = [f[0] - c[0], f[1] - c[1], f[2] - c[2]];
    let nd = p.normal[0] * d[0] + p.normal[1] * d[1] + p.normal[2] * d[2];
    if nd.abs() < 1e-9 {
        return None;
    }
    let t = -p.signed_distance(c) / nd;
    (t > 0.0).then(|| [c[0] + t * d[0], c[1] + t * d[1], c[2] + t * d[2]])
}
