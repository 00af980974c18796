//! Real KITTI files from `shared/data/kitti` parse, with the expected counts and values.
//! Skipped with a message when the data folder is absent (CI has it).

use prop3d_kitti::*;
use std::path::PathBuf;

fn root() -> Option<PathBuf> {
    let r = kitti_root();
    if r.is_none() {
        eprintln!("skipping: shared/data/kitti not found");
    }
    r
}

#[test]
fn object_frame_000000() {
    let Some(root) = root() else { return };
    let obj = ObjectLayout::new(root.join("object/training"));
    let c = read_object_calib(&obj.calib("000000")).expect("calib");
    assert!((c.fx() - 707.0493).abs() < 1e-9);
    assert!((c.baseline() - 0.5372).abs() < 1e-3, "{}", c.baseline());
    let labels = read_labels(&obj.label_2("000000")).expect("labels");
    assert_eq!(labels.len(), 1);
    assert_eq!(labels[0].kind, ObjectType::Pedestrian);
    // The label's alpha agrees with the one derived from rotation_y and location.
    assert!((labels[0].box3d.alpha() - labels[0].alpha).abs() < 0.01);
    let pts = read_velodyne(&obj.velodyne("000000")).expect("velodyne");
    assert_eq!(pts.len(), 1_846_144 / 16);
    let plane = read_plane(&obj.planes("000000")).expect("plane");
    assert!((plane[3] - 1.680367).abs() < 1e-9);
    assert_eq!(
        png_info(&obj.image_2("000000")).expect("png"),
        (1224, 370, 3)
    );
    let img = read_png(&obj.image_2("000000")).expect("png");
    assert_eq!(img.data.len(), 1224 * 370 * 3);
}

#[test]
fn label_counts() {
    let Some(root) = root() else { return };
    let obj = ObjectLayout::new(root.join("object/training"));
    let l1 = read_labels(&obj.label_2("000001")).expect("labels");
    assert_eq!(l1.len(), 7);
    let count = |k| l1.iter().filter(|o| o.kind == k).count();
    assert_eq!(count(ObjectType::DontCare), 4);
    assert_eq!(count(ObjectType::Car), 1);
    assert_eq!(count(ObjectType::Truck), 1);
    assert_eq!(count(ObjectType::Cyclist), 1);
    let all = read_labels_all(&root.join("object/labels_carpedcyc_all_training.txt")).expect("all");
    assert_eq!(all.len(), 7481);
    let n: usize = all.values().map(Vec::len).sum();
    assert_eq!(n, 34856);
    let cars: usize = all
        .values()
        .flatten()
        .filter(|o| o.kind == ObjectType::Car)
        .count();
    assert_eq!(cars, 28742);
    // The all-frames file agrees with label_2 on the Car/Pedestrian/Cyclist rows.
    let want: Vec<_> = l1
        .iter()
        .filter(|o| o.kind.class_index().is_some())
        .collect();
    let got = &all["000001"];
    assert_eq!(got.len(), want.len());
    assert_eq!(got[0], *want[0]);
    let train = read_id_list(&root.join("object/ImageSets_3DOP/train.txt")).expect("train");
    let val = read_id_list(&root.join("object/ImageSets_3DOP/val.txt")).expect("val");
    assert_eq!((train.len(), val.len()), (3712, 3769));
    let results =
        read_labels(&root.join("object/sample_results_third_party/000000.txt")).expect("res");
    assert!(results.iter().all(|o| o.score.is_some()));
}

#[test]
fn stereo_disparity_road_odometry() {
    let Some(root) = root() else { return };
    let obj = ObjectLayout::new(root.join("object/training"));
    let (l, r) = read_stereo_pair(&obj.image_2("007322"), &obj.image_3("007322")).expect("pair");
    assert_eq!((l.width, l.height), (r.width, r.height));
    let mut buf = vec![0u8; 2 * l.data.len()];
    decode_stereo_pair_into(&obj.image_2("007322"), &obj.image_3("007322"), &mut buf)
        .expect("into");
    assert_eq!(&buf[..l.data.len()], &l.data[..]);
    let d = read_disparity_png(&obj.disp_occ_0("007322")).expect("disp");
    assert_eq!((d.width, d.height), (l.width, l.height));
    let valid = d.data.iter().filter(|&&v| v > 0.0).count();
    assert!(valid > 10_000 && valid < d.data.len() / 2, "{valid}");
    assert!(d.data.iter().all(|&v| (0.0..256.0).contains(&v)));
    // A left image and a right image of another frame are not a pair.
    let e = read_stereo_pair(&obj.image_2("000000"), &obj.image_3("007322")).expect_err("mismatch");
    assert!(matches!(e, KittiError::PairMismatch { .. }));

    let s12 = read_odometry_calib(&root.join("stereo2012/calib/000070.txt")).expect("2012 calib");
    let g = s12.gray().expect("gray");
    assert!((g.baseline() - 386.1448 / 718.856).abs() < 1e-6);
    let d12 = read_disparity_png(&root.join("stereo2012/disp_occ/000070_10.png")).expect("disp");
    assert_eq!((d12.width, d12.height), (1241, 376));
    let odo = read_odometry_calib(&root.join("odometry/sequences/00/calib.txt")).expect("odo");
    assert!(odo.color().expect("color").baseline() > 0.5);
    let s15 = read_cam_to_cam_calib(
        &root.join("stereo2015/calib_cam_to_cam/000000.txt"),
        Some(&root.join("stereo2015/calib_velo_to_cam/000000.txt")),
    )
    .expect("2015 calib");
    assert!((s15.fx() - 721.5377).abs() < 1e-9);

    let m =
        read_road_mask(&root.join("road/training/gt_image_2/um_road_000000.png")).expect("road");
    let road = m.data.iter().filter(|&&v| v == ROAD_YES).count();
    let not = m.data.iter().filter(|&&v| v == ROAD_NO).count();
    assert!(road > 10_000 && not > 10_000, "{road} {not}");
    // The road is at the bottom of the image, not at the top.
    assert_eq!(m.get(m.width / 2, 0, 0), Some(ROAD_NO));
    let rc =
        read_object_calib(&root.join("road/training/calib/um_000000.txt")).expect("road calib");
    assert!(rc.fx() > 700.0);
}
