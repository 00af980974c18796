use super::*;

fn calib() -> Calib {
    Calib::kitti_2011_09_26()
}

fn stereo(w: u32, h: u32) -> StereoHeader {
    StereoHeader {
        frame: FrameHeader::new(7, 100),
        width: w,
        height: h,
        format: PixelFormat::Rgb8 as u32,
        views: 2,
        calib: calib(),
    }
}

#[test]
fn stamps_append_and_derive() {
    let mut h = FrameHeader::new(3, 10);
    h.push_stamp(StageId::Source, 10, 12);
    let d = h.derive(StageId::Depth, 20, 30);
    assert_eq!(d.frame_id, 3);
    assert_eq!(d.stamps().len(), 2);
    assert_eq!(d.stamp(StageId::Depth).map(|s| s.published_ns), Some(30));
    assert!(d.validate("t").is_ok());
    // Overflowing the list keeps the newest stage in the last slot.
    let mut f = d;
    for i in 0..20 {
        f.push_stamp(StageId::Sink, i, i);
    }
    assert_eq!(f.n_stamps as usize, MAX_STAMPS);
    assert_eq!(f.stamps()[MAX_STAMPS - 1].received_ns, 19);
}

#[test]
fn malformed_frame_headers_are_rejected() {
    let mut h = FrameHeader::new(1, 1);
    h.n_stamps = 17;
    assert!(matches!(
        h.validate("x"),
        Err(WireError::OutOfRange {
            field: "frame.n_stamps",
            ..
        })
    ));
    let mut h = FrameHeader::new(1, 1);
    h.push_stamp(StageId::Source, 5, 5);
    h.stamps[0].stage = 99;
    assert!(h.validate("x").is_err());
    let mut h = FrameHeader::new(1, 1);
    h.push_stamp(StageId::Source, 9, 5);
    assert!(h.validate("x").is_err());
}

#[test]
fn stereo_validation_checks_sizes() {
    let h = stereo(4, 2);
    let payload = vec![1u8; 2 * 4 * 2 * 3];
    let v = StereoFrame::view(&h, &payload).expect("valid");
    assert_eq!(v.left.len(), 24);
    assert_eq!(v.right.len(), 24);
    // One byte short.
    assert!(matches!(
        StereoFrame::validate(&h, &payload[1..]),
        Err(WireError::LengthMismatch {
            expected: 48,
            actual: 47,
            ..
        })
    ));
    let mut bad = h;
    bad.format = 2;
    assert!(StereoFrame::validate(&bad, &payload).is_err());
    let mut bad = h;
    bad.width = 0;
    assert!(StereoFrame::validate(&bad, &payload).is_err());
    let mut bad = h;
    bad.width = u32::MAX;
    assert!(StereoFrame::validate(&bad, &payload).is_err());
    let mut bad = h;
    bad.calib.p3 = bad.calib.p2; // no baseline
    assert!(StereoFrame::validate(&bad, &payload).is_err());
    // Finite P2/P3 whose difference overflows: an infinite baseline (the KITTI calibration fuzz
    // harness's finding, fuzz/regressions/kitti_calib/infinite-baseline.txt, on the wire).
    let mut bad = h;
    bad.calib.p2[3] = 1e308;
    bad.calib.p3[3] = -1e308;
    assert!(matches!(
        StereoFrame::validate(&bad, &payload),
        Err(WireError::OutOfRange {
            field: "calib.p3",
            ..
        })
    ));
    let mut bad = h;
    bad.calib.r0_rect[4] = f64::NAN;
    assert!(matches!(
        StereoFrame::validate(&bad, &payload),
        Err(WireError::NotFinite {
            field: "calib.r0_rect",
            ..
        })
    ));
}

#[test]
fn calib_baseline_matches_kitti() {
    let c = calib();
    assert!((c.baseline_m() - 0.5327).abs() < 1e-3, "{}", c.baseline_m());
}

#[test]
fn lidar_and_depth_validation() {
    let h = LidarHeader {
        frame: FrameHeader::new(1, 1),
        n_points: 3,
        _reserved: 0,
        calib: calib(),
    };
    assert!(LidarScan::validate(&h, &[LidarPoint::default(); 3]).is_ok());
    assert!(LidarScan::validate(&h, &[LidarPoint::default(); 2]).is_err());
    let mut big = h;
    big.n_points = MAX_LIDAR_POINTS + 1;
    assert!(LidarScan::validate(&big, &[]).is_err());

    let d = DepthHeader {
        frame: FrameHeader::new(1, 1),
        source: DepthSource::Hybrid as u32,
        width: 3,
        height: 2,
        n_stereo_points: 1,
        n_lidar_points: 2,
        focal_px: 721.5,
        baseline_m: 0.54,
        calib: calib(),
        ..DepthHeader::default()
    };
    let payload = vec![0.5f32; 6 + 4 + 8];
    let v = DepthFrame::view(&d, &payload).expect("valid");
    assert_eq!(v.disparity.len(), 6);
    assert_eq!(v.stereo_points.len(), 4);
    assert_eq!(v.lidar_points.len(), 8);
    let mut bad = d;
    bad.source = DepthSource::Stereo as u32; // stereo frame with lidar points
    assert!(DepthFrame::validate(&bad, &payload).is_err());
    let mut bad = d;
    bad.height = 0;
    assert!(DepthFrame::validate(&bad, &payload).is_err());
    let mut bad = d;
    bad.source = 0;
    assert!(DepthFrame::validate(&bad, &payload).is_err());

    // Wire v2: the left image travels with the frame, packed four bytes to an element.
    let mut with_image = d;
    with_image.image_format = PixelFormat::Rgb8 as u32;
    with_image.image_width = 3;
    with_image.image_height = 2;
    let image: Vec<u8> = (0..18).collect();
    let mut payload_img = payload.clone();
    DepthFrame::append_image(&mut payload_img, &image);
    assert_eq!(payload_img.len(), 18 + 5, "18 bytes in 5 elements");
    let v = DepthFrame::view(&with_image, &payload_img).expect("valid");
    assert_eq!(v.image, &image[..]);
    assert_eq!(v.lidar_points.len(), 8);
    assert!(
        DepthFrame::validate(&with_image, &payload).is_err(),
        "image missing"
    );
    let mut bad = with_image;
    bad.image_width = 4; // not the disparity map's size
    assert!(DepthFrame::validate(&bad, &payload_img).is_err());
    let mut bad = with_image;
    bad.image_format = 7;
    assert!(DepthFrame::validate(&bad, &payload_img).is_err());
    let mut bad = d;
    bad.image_width = 3; // a size without a format
    assert!(DepthFrame::validate(&bad, &payload).is_err());
}

#[test]
fn frame_header_v2_flags_and_merged_stamps() {
    let mut h = FrameHeader::new(1, 1);
    assert!(!h.is_end_of_stream());
    h.flags = FrameHeader::END_OF_STREAM;
    assert!(h.is_end_of_stream() && h.validate("x").is_ok());
    h.flags = 2;
    assert!(matches!(
        h.validate("x"),
        Err(WireError::OutOfRange {
            field: "frame.flags",
            ..
        })
    ));
    // A join merges the other branch's stamps once.
    let mut depth = FrameHeader::new(5, 1);
    depth.push_stamp(StageId::Source, 1, 2);
    depth.push_stamp(StageId::Depth, 3, 4);
    let mut ground = depth;
    ground.push_stamp(StageId::Ground, 5, 6);
    depth.merge_stamps(&ground);
    depth.merge_stamps(&ground);
    let stages: Vec<u32> = depth.stamps().iter().map(|s| s.stage).collect();
    assert_eq!(stages, [1, 2, 3]);
    assert!(realtime_ns() > 1_500_000_000_000_000_000, "after 2017");
}

#[test]
fn box_sets_may_be_loaned_at_their_maximum() {
    let h = DetectionHeader {
        frame: FrameHeader::new(1, 1),
        count: 1,
        _reserved: 0,
    };
    let good = Detection {
        class: 0,
        score: 0.5,
        size: [1.5, 1.6, 3.9],
        location: [0.0, 1.6, 10.0],
        bbox2d: [1.0, 2.0, 3.0, 4.0],
        ..Detection::default()
    };
    // Loaned for 4, one used: valid, and readers see only the used part.
    let payload = [
        good,
        Detection::default(),
        Detection::default(),
        Detection::default(),
    ];
    assert!(
        DetectionSet::validate(&h, &payload).is_ok(),
        "unused tail is not checked"
    );
    assert_eq!(DetectionSet::used(&h, &payload).len(), 1);
    let mut over = h;
    over.count = 5;
    assert!(DetectionSet::validate(&over, &payload).is_err());
    // The sensor messages keep the exact length; depth frames are loaned at their maximum too.
    const { assert!(!StereoFrame::LOAN_AT_MAX && !LidarScan::LOAN_AT_MAX && DepthFrame::LOAN_AT_MAX) };
}

#[test]
fn ledger_messages_are_validated() {
    let h = LedgerHeader {
        frame: FrameHeader::new(1, 1),
        stage: StageId::Depth as u32,
        count: 1,
    };
    let e = LedgerEntry {
        first_seq: 3,
        end_seq: 5,
        kind: LedgerKind::Skipped as u32,
        stage: StageId::Depth as u32,
    };
    assert!(LedgerMsg::validate(&h, &[e]).is_ok());
    assert!(LedgerMsg::validate(&h, &[]).is_err());
    for bad in [
        LedgerEntry { kind: 9, ..e },
        LedgerEntry { stage: 0, ..e },
        LedgerEntry { end_seq: 2, ..e },
        LedgerEntry {
            end_seq: u64::MAX,
            ..e
        },
    ] {
        assert!(LedgerMsg::validate(&h, &[bad]).is_err(), "{bad:?}");
    }
    let mut bad = h;
    bad.stage = 42;
    assert!(LedgerMsg::validate(&bad, &[e]).is_err());
    let c = LedgerCounts {
        published: 10,
        received: 5,
        skipped: 2,
        lost: 1,
        rejected: 1,
        in_flight: 1,
    };
    assert!(c.balanced());
    assert!(!LedgerCounts { lost: 0, ..c }.balanced());
}

#[test]
fn plane_and_box_validation() {
    let h = GroundHeader::default();
    let good = GroundPlane {
        normal: [0.0, -1.0, 0.0],
        offset: 1.65,
        sigma: 0.05,
        inlier_fraction: 0.8,
        flags: GroundPlane::VALID,
        _reserved: 0,
    };
    assert!(GroundPlaneMsg::validate(&h, &[good]).is_ok());
    assert!(GroundPlaneMsg::validate(&h, &[good, good]).is_err());
    let mut bad = good;
    bad.normal = [0.0, -2.0, 0.0];
    assert!(GroundPlaneMsg::validate(&h, &[bad]).is_err());
    let mut bad = good;
    bad.flags = 8;
    assert!(GroundPlaneMsg::validate(&h, &[bad]).is_err());

    let ph = ProposalHeader {
        count: 1,
        calib: calib(),
        ..Default::default()
    };
    let p = Proposal {
        class: 0,
        size: [1.5, 1.6, 3.9],
        ..Default::default()
    };
    assert!(ProposalSet::validate(&ph, &[p]).is_ok());
    let mut bad = p;
    bad.class = 3;
    assert!(matches!(
        ProposalSet::validate(&ph, &[bad]),
        Err(WireError::BadElement { index: 0, .. })
    ));
    let mut bad = p;
    bad.size[1] = 0.0;
    assert!(ProposalSet::validate(&ph, &[bad]).is_err());
    let dh = DetectionHeader {
        count: 1,
        ..Default::default()
    };
    let d = Detection {
        class: 2,
        score: f32::NAN,
        size: [1.7, 0.6, 1.8],
        ..Default::default()
    };
    assert!(DetectionSet::validate(&dh, &[d]).is_err());
}

/// The reason a one-element set is refused, or None.
fn refused<M: Message>(h: &M::Header, e: M::Elem) -> Option<&'static str> {
    match M::validate(h, &[e]) {
        Ok(()) => None,
        Err(WireError::BadElement { reason, .. }) => Some(reason),
        Err(other) => panic!("not an element error: {other}"),
    }
}

#[test]
fn non_finite_points_inverted_or_outside_boxes_and_bad_scores_are_refused() {
    // LIDAR: one non-finite coordinate or reflectance refuses the sweep.
    let lh = LidarHeader {
        frame: FrameHeader::new(1, 1),
        n_points: 1,
        _reserved: 0,
        calib: calib(),
    };
    let pt = LidarPoint {
        x: 10.0,
        y: 1.0,
        z: -1.7,
        reflectance: 0.3,
    };
    assert_eq!(refused::<LidarScan>(&lh, pt), None);
    for v in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
        for k in 0..4 {
            let mut p = pt;
            match k {
                0 => p.x = v,
                1 => p.y = v,
                2 => p.z = v,
                _ => p.reflectance = v,
            }
            assert_eq!(
                refused::<LidarScan>(&lh, p),
                Some("non-finite point"),
                "{k} {v}"
            );
        }
    }
    // Proposals: boxes inside the image the header names, not inverted.
    let ph = ProposalHeader {
        count: 1,
        image_width: 1242,
        image_height: 375,
        calib: calib(),
        ..Default::default()
    };
    let p = Proposal {
        class: 0,
        size: [1.5, 1.6, 3.9],
        location: [1.0, 1.6, 20.0],
        bbox2d: [600.0, 170.0, 680.0, 220.0],
        ..Default::default()
    };
    assert_eq!(refused::<ProposalSet>(&ph, p), None);
    let edge = Proposal {
        bbox2d: [0.0, 0.0, 1241.0, 374.0],
        ..p
    };
    assert_eq!(
        refused::<ProposalSet>(&ph, edge),
        None,
        "clipped to the image"
    );
    for (b, why) in [
        (
            [680.0, 170.0, 600.0, 220.0],
            "inverted 2D box (x2 < x1 or y2 < y1)",
        ),
        (
            [600.0, 220.0, 680.0, 170.0],
            "inverted 2D box (x2 < x1 or y2 < y1)",
        ),
        ([-50.0, 170.0, 680.0, 220.0], "2D box outside the image"),
        ([600.0, 170.0, 1300.0, 220.0], "2D box outside the image"),
        ([600.0, 170.0, 680.0, 400.0], "2D box outside the image"),
        ([600.0, f32::NAN, 680.0, 220.0], "non-finite value"),
    ] {
        let bad = Proposal { bbox2d: b, ..p };
        assert_eq!(refused::<ProposalSet>(&ph, bad), Some(why), "{b:?}");
    }
    let bad = Proposal {
        energy: f32::INFINITY,
        ..p
    };
    assert_eq!(refused::<ProposalSet>(&ph, bad), Some("non-finite value"));
    // Detections: a score is a probability; the class one of the known ones.
    let dh = DetectionHeader {
        count: 1,
        ..Default::default()
    };
    let d = Detection {
        class: 0,
        score: 0.9,
        size: [1.5, 1.6, 3.9],
        location: [1.0, 1.6, 20.0],
        bbox2d: [600.0, 170.0, 680.0, 220.0],
        ..Default::default()
    };
    assert_eq!(refused::<DetectionSet>(&dh, d), None);
    for score in [0.0, 1.0] {
        assert_eq!(refused::<DetectionSet>(&dh, Detection { score, ..d }), None);
    }
    for score in [-0.01, 1.01, 7.0] {
        assert_eq!(
            refused::<DetectionSet>(&dh, Detection { score, ..d }),
            Some("score outside [0, 1]"),
            "{score}"
        );
    }
    for class in [3, 4, u32::MAX] {
        assert_eq!(
            refused::<DetectionSet>(&dh, Detection { class, ..d }),
            Some("unknown class"),
            "{class}"
        );
    }
    let inverted = Detection {
        bbox2d: [680.0, 170.0, 600.0, 220.0],
        ..d
    };
    assert_eq!(
        refused::<DetectionSet>(&dh, inverted),
        Some("inverted 2D box (x2 < x1 or y2 < y1)")
    );
    let far = Detection {
        bbox2d: [600.0, 170.0, 9000.0, 220.0],
        ..d
    };
    assert_eq!(
        refused::<DetectionSet>(&dh, far),
        Some("2D box outside the image")
    );
}

#[test]
fn type_names_carry_versions() {
    use iceoryx2::prelude::ZeroCopySend;
    // SAFETY: type_name only returns the static string set by the derive.
    let names = unsafe {
        [
            StereoHeader::type_name(),
            LidarHeader::type_name(),
            DepthHeader::type_name(),
            GroundPlane::type_name(),
            ProposalHeader::type_name(),
            DetectionHeader::type_name(),
        ]
    };
    for n in names {
        assert!(n.starts_with("prop3d.") && n.ends_with(".v2"), "{n}");
    }
}

#[test]
fn left_only_stereo_frames_carry_one_image() {
    let h = StereoHeader {
        views: 1,
        ..stereo(4, 2)
    };
    let one = vec![1u8; 4 * 2 * 3];
    let v = StereoFrame::view(&h, &one).expect("one view");
    assert_eq!((v.left.len(), v.right.len()), (24, 0));
    assert!(!h.has_right());
    // Two images under a one-view header, and an unknown view count, are rejected by name.
    let two = vec![1u8; 2 * 4 * 2 * 3];
    assert!(matches!(
        StereoFrame::validate(&h, &two),
        Err(WireError::LengthMismatch { .. })
    ));
    let bad = StereoHeader {
        views: 3,
        ..stereo(4, 2)
    };
    assert!(matches!(
        StereoFrame::validate(&bad, &two),
        Err(WireError::OutOfRange { field: "views", .. })
    ));
    // 0 (older publishers) reads as a pair.
    let old = StereoHeader {
        views: 0,
        ..stereo(4, 2)
    };
    assert!(StereoFrame::validate(&old, &two).is_ok());
}

#[test]
fn control_messages_validate_their_fields() {
    let h = ControlHeader {
        frame: FrameHeader::new(5, 5),
        command: ControlMsg::LOAD_MODEL,
        status: ControlMsg::OK,
        len: 4,
        _reserved: 0,
    };
    assert!(ControlMsg::validate(&h, b"a.on").is_ok());
    assert!(matches!(
        ControlMsg::validate(&h, &[0xff, 0xfe, 0x00, 0x01]),
        Err(WireError::BadElement {
            reason: "not UTF-8",
            ..
        })
    ));
    let bad = ControlHeader { command: 9, ..h };
    assert!(matches!(
        ControlMsg::validate(&bad, b"a.on"),
        Err(WireError::OutOfRange {
            field: "command",
            ..
        })
    ));
    let long = ControlHeader { len: 5000, ..h };
    assert!(ControlMsg::validate(&long, &[b'a'; 5000]).is_err());
}
