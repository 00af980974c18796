//! Pictures (`prop3d_viz`, `prop3d view`) of the repository's real KITTI frame 000107: its labelled
//! boxes, projected through the frame's own `P2`, land in the picture in their class colour where the
//! projection says; the bird's-eye view shows the LIDAR cloud; bad input is refused by name.

use std::path::{Path, PathBuf};

use prop3d_config::InputMode as Mode;
use prop3d_geometry::Calibration;
use prop3d_pipeline::view::{ViewArgs, kitti_objects, run};
use prop3d_viz::scene::project_edge;
use prop3d_viz::{Class, ImageRef, Object, Options, Renderer, Rgba, Scene};

fn sample() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../deploy/sample/kitti/object/training")
}

struct Frame {
    image: prop3d_kitti::Image<u8>,
    calib: Calibration,
    labels: Vec<prop3d_kitti::Object>,
    points: Vec<f32>,
}

fn frame_107() -> Frame {
    let dir = sample();
    let image = prop3d_kitti::read_png(&dir.join("image_2/000107.png")).expect("image");
    let calib = prop3d_kitti::read_object_calib(&dir.join("calib/000107.txt")).expect("calib");
    let labels =
        prop3d_kitti::read_labels(&dir.join("label_2_partial/000107.txt")).expect("labels");
    let scan = prop3d_kitti::read_velodyne(&dir.join("velodyne/000107.bin")).expect("velodyne");
    let mut rect = vec![[0f32; 4]; scan.len()];
    calib.velo_points_to_rect(&scan, &mut rect);
    Frame {
        image,
        calib,
        labels,
        points: rect.into_iter().flatten().collect(),
    }
}

fn scene<'a>(f: &'a Frame, objects: &'a [Object], points: &'a [f32]) -> Scene<'a> {
    Scene {
        title: "000107",
        image: ImageRef {
            width: f.image.width,
            height: f.image.height,
            channels: f.image.channels,
            pixels: &f.image.data,
        },
        calib: &f.calib,
        points,
        cloud: "LIDAR",
        plane: prop3d_geometry::Plane::from_coeffs([0.0, -1.0, 0.0, 1.65]),
        objects,
    }
}

fn near(a: Rgba, b: Rgba, tol: i32) -> bool {
    (i32::from(a.0) - i32::from(b.0)).abs() <= tol
        && (i32::from(a.1) - i32::from(b.1)).abs() <= tol
        && (i32::from(a.2) - i32::from(b.2)).abs() <= tol
}

/// Whether a pixel within 1 px of `(x, y)` has colour `c`.
fn colour_near(r: &Renderer, x: f32, y: f32, c: Rgba) -> bool {
    let (x, y) = (x.round() as i64, y.round() as i64);
    (-1..=1).any(|dy| {
        (-1..=1).any(|dx| {
            let (px, py) = (x + dx, y + dy);
            px >= 0
                && py >= 0
                && r.canvas()
                    .pixel(px as u32, py as u32)
                    .is_some_and(|p| near(p, c, 30))
        })
    })
}

#[test]
fn a_labelled_box_is_drawn_in_its_class_colour_where_it_projects() {
    let f = frame_107();
    // The ground-truth rows drawn as detections (solid, in class colour).
    let mut objects = Vec::new();
    kitti_objects(&f.labels, false, &mut objects);
    for o in &mut objects {
        o.score = Some(1.0);
    }
    let cars: Vec<&Object> = objects.iter().filter(|o| o.class == Class::Car).collect();
    assert!(!cars.is_empty(), "000107 has labelled cars");
    let mut r = Renderer::new(Options::default()).expect("renderer");
    r.render(&scene(&f, &objects, &f.points)).expect("render");
    let (ox, oy) = r.layout().image_origin;
    let (w, h) = (f.image.width as f32, f.image.height as f32);
    let mut bare = Renderer::new(Options::default()).expect("renderer");
    bare.render(&scene(&f, &[], &f.points)).expect("render");
    let car = Class::Car.color();
    let mut judged = 0;
    for o in &cars {
        let c = o.box3d.corners();
        let mut checked = 0;
        let mut hit = 0;
        for (a, b) in [
            (0, 1),
            (1, 2),
            (2, 3),
            (3, 0),
            (4, 5),
            (6, 7),
            (0, 4),
            (2, 6),
        ] {
            let Some((p, q)) = project_edge(&f.calib, c[a], c[b]) else {
                continue;
            };
            // The edge's midpoint, where it is inside the image (and away from its border).
            let m = ((p.0 + q.0) / 2.0, (p.1 + q.1) / 2.0);
            if !(m.0 > 3.0 && m.1 > 20.0 && m.0 < w - 3.0 && m.1 < h - 3.0) {
                continue;
            }
            checked += 1;
            let (x, y) = (ox as f32 + m.0, oy as f32 + m.1);
            if colour_near(&r, x, y, car) {
                hit += 1;
                // The colour is the drawing's, not the photo's.
                assert!(
                    !colour_near(&bare, x, y, car),
                    "box colour at ({x}, {y}) without boxes"
                );
            }
        }
        if checked < 4 {
            // A car truncated by the image border (000107 has one 4 m away at the right edge).
            continue;
        }
        judged += 1;
        assert!(
            hit * 4 >= checked * 3,
            "{hit} of {checked} projected edges of {:?} in the car colour",
            o.box3d
        );
    }
    assert!(judged >= 2, "only {judged} cars with enough visible edges");
    // Far from every box the image is the photo, unchanged.
    let img = |x: u32, y: u32| {
        let i = ((y * f.image.width + x) * f.image.channels) as usize;
        let d = &f.image.data;
        if f.image.channels == 3 {
            Rgba::rgb(d[i], d[i + 1], d[i + 2])
        } else {
            Rgba::rgb(d[i], d[i], d[i])
        }
    };
    let clear = |x: u32, y: u32| {
        objects.iter().all(|o| {
            o.bbox2d.is_none_or(|b| {
                let (x, y) = (f64::from(x), f64::from(y));
                x < b[0] - 25.0 || x > b[2] + 25.0 || y < b[1] - 45.0 || y > b[3] + 25.0
            })
        })
    };
    let mut compared = 0;
    for y in (5..f.image.height - 5).step_by(37) {
        for x in (5..f.image.width - 5).step_by(41) {
            if clear(x, y) {
                assert_eq!(
                    r.canvas().pixel(ox + x, oy + y),
                    Some(img(x, y)),
                    "({x}, {y})"
                );
                compared += 1;
            }
        }
    }
    assert!(compared > 50, "{compared} pixels away from the boxes");
    // In the bird's-eye view the footprint's corners are in the car colour too.
    let l = *r.layout();
    for o in &cars {
        if o.box3d.location[2] > 55.0 || o.box3d.location[0].abs() > 22.0 {
            continue;
        }
        let c = o.box3d.bev_corners();
        let hits = c
            .iter()
            .filter(|p| {
                let (x, y) = l.bev_px(p[0], p[1]);
                colour_near(&r, x, y, car)
            })
            .count();
        assert!(hits >= 3, "{hits} of 4 BEV corners of {:?}", o.box3d);
    }
}

#[test]
fn the_birds_eye_view_shows_the_cloud() {
    let f = frame_107();
    let mut with = Renderer::new(Options::default()).expect("renderer");
    with.render(&scene(&f, &[], &f.points)).expect("render");
    let mut without = Renderer::new(Options::default()).expect("renderer");
    without.render(&scene(&f, &[], &[])).expect("render");
    let l = *with.layout();
    let (bx, by) = l.bev_origin;
    let (bw, bh) = l.bev_size;
    let mut changed = 0;
    for y in by + 60..by + bh {
        for x in bx..bx + bw {
            if with.canvas().pixel(x, y) != without.canvas().pixel(x, y) {
                changed += 1;
            }
        }
    }
    // A 360-degree Velodyne sweep, ~60 m deep in front of the camera: thousands of BEV pixels.
    assert!(changed > 5000, "{changed} BEV pixels from the cloud");
    // ... and nothing of it lands on the camera image.
    let (ox, oy) = l.image_origin;
    for y in (oy..oy + f.image.height).step_by(7) {
        for x in (ox..ox + f.image.width).step_by(7) {
            assert_eq!(with.canvas().pixel(x, y), without.canvas().pixel(x, y));
        }
    }
}

#[test]
fn bad_buffers_and_ranges_are_named_errors() {
    let f = frame_107();
    let mut r = Renderer::new(Options::default()).expect("renderer");
    let mut s = scene(&f, &[], &f.points[..7]);
    let e = r.render(&s).expect_err("7 floats");
    assert!(e.to_string().contains("7 floats"), "{e}");
    s.points = &[];
    s.image.pixels = &f.image.data[..100];
    let e = r.render(&s).expect_err("short image");
    assert!(e.to_string().contains("got 100"), "{e}");
    let chart = prop3d_viz::Chart {
        title: "recall".into(),
        x_label: "n".into(),
        y_label: "r".into(),
        x_range: (0.0, 1000.0),
        y_range: (0.0, 1.0),
        log_x: true,
        legend_bottom: false,
        series: Vec::new(),
    };
    let e = chart.render().expect_err("log axis from 0");
    assert!(e.to_string().contains("bad x range"), "{e}");
}

fn args(frame: PathBuf, out: &Path) -> ViewArgs {
    ViewArgs {
        frame: vec![frame],
        results: None,
        out: out.to_path_buf(),
        mode: Mode::Lidar,
        min_score: 0.3,
        no_truth: false,
        range: 60.0,
        config: None,
        model: None,
    }
}

#[test]
fn view_draws_result_files_and_names_bad_input() {
    let d = tempfile::tempdir().expect("tmp");
    let results = d.path().join("results");
    std::fs::create_dir(&results).expect("mkdir");
    // The labels as a result file (a score appended to each row).
    let text: String = std::fs::read_to_string(sample().join("label_2_partial/000107.txt"))
        .expect("labels")
        .lines()
        .map(|l| format!("{l} 0.9\n"))
        .collect();
    std::fs::write(results.join("000107.txt"), text).expect("write");
    let out = d.path().join("out");
    let mut a = args(sample().join("000107"), &out);
    a.results = Some(results.clone());
    run(&a).expect("prop3d view --results");
    let png = image::open(out.join("000107.png"))
        .expect("a PNG")
        .to_rgb8();
    let l = prop3d_viz::Layout::new(1242, 375, &Options::default());
    assert_eq!((png.width(), png.height()), (l.width, l.height));
    // The first labelled car's bottom-front edge, in the car colour, in the written file too.
    let f = frame_107();
    let car = f
        .labels
        .iter()
        .find(|o| o.kind.name() == "Car")
        .expect("a car");
    let c = car.box3d.corners();
    let ((ax, ay), (bx, by)) = project_edge(&f.calib, c[0], c[1]).expect("in front");
    let (x, y) = ((ax + bx) / 2.0, (ay + by) / 2.0 + l.image_origin.1 as f32);
    let want = Class::Car.color();
    let found = (-1..=1).any(|dy: i32| {
        (-1..=1).any(|dx: i32| {
            let p = png.get_pixel((x as i32 + dx) as u32, (y as i32 + dy) as u32);
            near(Rgba::rgb(p[0], p[1], p[2]), want, 30)
        })
    });
    assert!(found, "no car colour at ({x}, {y})");

    // A frame that does not exist: the file is named.
    let e = run(&args(d.path().join("nowhere/000107"), &out)).expect_err("missing frame");
    assert!(format!("{e:#}").contains("nowhere"), "{e:#}");
    // A result file with a bad row: file and line are named.
    std::fs::write(results.join("000107.txt"), "Car -1 -1 0.1 1 2 3\n").expect("write");
    let e = run(&a).expect_err("bad results");
    let msg = format!("{e:#}");
    assert!(msg.contains("000107.txt:1"), "{msg}");
    // A missing result file is named.
    std::fs::remove_file(results.join("000107.txt")).expect("rm");
    let e = run(&a).expect_err("no results");
    assert!(format!("{e:#}").contains("000107.txt"), "{e:#}");
}
