//! Fuzz entry points for the KITTI readers (prop3d-kitti): labels and result files, calibrations,
//! Velodyne scans and the PNG path the source takes (header first, then a bounded decode into a
//! caller buffer). Shared by the cargo-fuzz targets (`fuzz/fuzz_targets/kitti_*.rs`) and the stable
//! smoke test (`shared/kitti/tests/fuzz_smoke.rs`), which include this file by path.
//!
//! Each entry point gives the input to the in-memory form of a reader (the file readers call the same
//! functions on the file's contents). A reader either returns an error that names the file, or a value
//! that keeps its promises (finite numbers, the counts it reports); it never panics, and its memory is
//! bounded by the limits of the header it read.

#![allow(dead_code)]

use std::path::Path;

/// The name every error must carry.
const FILE: &str = "fuzz-input.txt";

fn names_file(e: &prop3d_kitti::KittiError) {
    let text = e.to_string();
    assert!(
        text.contains(FILE),
        "an error that does not name the file: {text:?}"
    );
}

/// Label and result files (`label_2/*.txt`, results, `labels_carpedcyc_all_training.txt`).
pub fn labels(data: &[u8]) {
    // The file readers refuse text that is not UTF-8 (an I/O error naming the file).
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let path = Path::new(FILE);
    match prop3d_kitti::parse_labels(path, text) {
        Ok(objects) => {
            for o in &objects {
                let b = &o.box3d;
                let v = [
                    o.truncated,
                    o.alpha,
                    o.bbox.x1,
                    o.bbox.y1,
                    o.bbox.x2,
                    o.bbox.y2,
                    b.h,
                    b.w,
                    b.l,
                ];
                assert!(v.iter().chain(&b.location).all(|x| x.is_finite()));
                // What is written can be read back (result files are written by `to_line`).
                let again = prop3d_kitti::Object::parse(path, 1, &o.to_line())
                    .unwrap_or_else(|e| panic!("{:?} does not read back: {e}", o.to_line()));
                assert_eq!(again.kind, o.kind);
                assert_eq!(again.score.is_some(), o.score.is_some());
            }
        }
        Err(e) => names_file(&e),
    }
    match prop3d_kitti::parse_results(path, text) {
        Ok(objects) => assert!(objects.iter().all(|o| o.score.is_some_and(f64::is_finite))),
        Err(e) => names_file(&e),
    }
    match prop3d_kitti::parse_labels_all(path, text) {
        Ok(frames) => assert!(frames.keys().all(|k| k.bytes().all(|b| b.is_ascii_digit()))),
        Err(e) => names_file(&e),
    }
    if let Err(e) = prop3d_kitti::parse_id_list(path, text) {
        names_file(&e);
    }
}

/// Calibration files: object layout, odometry / stereo-2012, raw `calib_cam_to_cam.txt` (+
/// `calib_velo_to_cam.txt`), and `planes/*.txt`.
pub fn calib(data: &[u8]) {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let path = Path::new(FILE);
    let finite = |c: &prop3d_kitti::Calibration| {
        let (p2, p3, r0, tr) = c.to_arrays();
        assert!(
            p2.iter()
                .chain(&p3)
                .chain(&r0)
                .chain(&tr)
                .all(|v| v.is_finite())
        );
        assert!(c.baseline().is_finite());
    };
    match prop3d_kitti::parse_object_calib(path, text) {
        Ok(c) => finite(&c),
        Err(e) => names_file(&e),
    }
    match prop3d_kitti::parse_odometry_calib(path, text) {
        Ok(o) => {
            for c in [o.color(), o.gray()] {
                match c {
                    Ok(c) => finite(&c),
                    Err(e) => names_file(&e),
                }
            }
        }
        Err(e) => names_file(&e),
    }
    // The same text as both files of the raw pair.
    match prop3d_kitti::parse_cam_to_cam_calib((path, text), Some((path, text))) {
        Ok(c) => finite(&c),
        Err(e) => names_file(&e),
    }
    match prop3d_kitti::parse_plane(path, text) {
        Ok(p) => assert!(p.iter().all(|v| v.is_finite())),
        Err(e) => names_file(&e),
    }
}

/// Velodyne `.bin` scans.
pub fn velodyne(data: &[u8]) {
    let mut points = Vec::new();
    match prop3d_kitti::parse_velodyne_into(Path::new(FILE), data, &mut points) {
        Ok(n) => {
            assert_eq!(n * 16, data.len());
            assert_eq!(points.len(), n);
            assert!(points.iter().any(|p| p[..3].iter().all(|v| v.is_finite())));
        }
        Err(e) => names_file(&e),
    }
}

/// The source's bound on a decoded image (`[source] max_width x max_height`, default 2048 x 1024).
const SOURCE_MAX: (u32, u32) = (2048, 1024);

/// PNG images: the header path of the source (`png_info`, the size check, then a decode into a
/// buffer of exactly the header's size, as into the loan), the allocating readers (`read_png`,
/// `read_disparity_png`), and a stereo pair's check.
pub fn png(data: &[u8]) {
    let path = Path::new(FILE);
    match prop3d_kitti::png_info_bytes(path, data) {
        Ok((w, h, c)) => {
            assert!(c == 1 || c == 3);
            prop3d_kitti::check_pair(path, path, (w, h, c), (w, h, c)).expect("a pair with itself");
            if w <= SOURCE_MAX.0 && h <= SOURCE_MAX.1 {
                let mut dst = vec![0u8; w as usize * h as usize * c as usize];
                match prop3d_kitti::decode_png_bytes_into(path, data, &mut dst) {
                    Ok(got) => assert_eq!(got, (w, h, c)),
                    Err(e) => names_file(&e),
                }
                if w > 1 {
                    // A buffer of another size than the header's image is refused, not written past.
                    dst.truncate((w as usize - 1) * h as usize * c as usize);
                    let e = prop3d_kitti::decode_png_bytes_into(path, data, &mut dst)
                        .expect_err("a buffer smaller than the header's image");
                    names_file(&e);
                }
            }
        }
        Err(e) => names_file(&e),
    }
    match prop3d_kitti::parse_png(path, data) {
        Ok(img) => {
            assert!(
                img.width <= prop3d_kitti::MAX_IMAGE_SIDE
                    && img.height <= prop3d_kitti::MAX_IMAGE_SIDE
            );
            assert_eq!(
                img.data.len(),
                (img.width * img.height * img.channels) as usize
            );
        }
        Err(e) => names_file(&e),
    }
    match prop3d_kitti::parse_disparity_png(path, data) {
        Ok(d) => {
            assert_eq!(d.data.len(), d.width as usize * d.height as usize);
            assert!(d.data.iter().all(|v| (0.0..=256.0).contains(v)));
        }
        Err(e) => names_file(&e),
    }
}

/// Every KITTI reader's entry point, by target name.
/// One fuzz entry point: its target name and the function that checks one input.
pub type Target = (&'static str, fn(&[u8]));

pub const TARGETS: [Target; 4] = [
    ("kitti_labels", labels),
    ("kitti_calib", calib),
    ("kitti_velodyne", velodyne),
    ("kitti_png", png),
];
