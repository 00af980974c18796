//! Bags that are wrong: each gives a named error (file, topic, type, message index), never a panic or
//! an allocation the message asks for; a bad message costs its frame and the replay goes on.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use prop3d_rosbag::cdr::CdrWriter;
use prop3d_rosbag::msgs::{CameraInfo, Header, Stamp, encode_image};
use prop3d_rosbag::{
    BagError, BagWriter, Compression, ContentError, Encoding, MsgType, Replay, ReplayConfig,
    ReplayError,
};

const LEFT: &str = "/camera/left/image_rect";
const RIGHT: &str = "/camera/right/image_rect";

fn info(tx: f64) -> CameraInfo {
    CameraInfo {
        stamp: Stamp::from_ns(1),
        frame_id: "cam".into(),
        width: 8,
        height: 4,
        r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        p: [10.0, 0.0, 4.0, tx, 0.0, 10.0, 2.0, 0.0, 0.0, 0.0, 1.0, 0.0],
    }
}

fn header(i: u64) -> Header<'static> {
    Header {
        stamp: Stamp::from_ns(1_000_000_000 + i * 100_000_000),
        frame_id: "cam",
    }
}

/// A valid 8x4 mono8 stereo bag of `n` frames written by prop3d's writer, with `edit` called per frame
/// to write something else in place of frame `i`'s left image (returning true when it did).
fn stereo_bag(path: &Path, n: u64, mut edit: impl FnMut(&mut BagWriter, u64) -> bool) -> PathBuf {
    let mut w = BagWriter::create(path, Compression::Zstd).expect("create");
    let li = w
        .topic("/camera/left/camera_info", MsgType::CameraInfo)
        .expect("t");
    let ri = w
        .topic("/camera/right/camera_info", MsgType::CameraInfo)
        .expect("t");
    for i in 0..n {
        let h = header(i);
        let t = h.stamp.ns();
        w.camera_info(li, t, &info(0.0)).expect("info");
        w.camera_info(ri, t, &info(-5.0)).expect("info");
        if !edit(&mut w, i) {
            let l = w.topic(LEFT, MsgType::Image).expect("t");
            w.image(l, t, h, 8, 4, Encoding::Mono8, &[i as u8; 32])
                .expect("image");
        }
        let r = w.topic(RIGHT, MsgType::Image).expect("t");
        w.image(r, t, h, 8, 4, Encoding::Mono8, &[7; 32])
            .expect("image");
    }
    w.finish().expect("finish");
    path.to_path_buf()
}

/// Every frame's outcome: Ok(index) or the error's text; stops at a fatal error.
fn play(path: &Path) -> Vec<Result<u64, String>> {
    let mut out = Vec::new();
    let mut r = match Replay::open(path, ReplayConfig::default()) {
        Ok(r) => r,
        Err(e) => return vec![Err(e.to_string())],
    };
    loop {
        match r.next_frame() {
            Ok(Some(f)) => out.push(Ok(f.index)),
            Ok(None) => return out,
            Err(e) => {
                let fatal = e.is_fatal();
                out.push(Err(e.to_string()));
                if fatal {
                    return out;
                }
            }
        }
    }
}

/// A raw MCAP with one channel of `schema_name` (`encoding`, `text`) on `topic` carrying `messages`.
// A test fixture writer: each argument is one property of the bag under test.
#[allow(clippy::too_many_arguments)]
fn raw_bag(
    path: &Path,
    topic: &str,
    schema_name: &str,
    schema_encoding: &str,
    text: &str,
    message_encoding: &str,
    messages: &[Vec<u8>],
    summary: bool,
) {
    let f = std::fs::File::create(path).expect("create");
    let mut w = mcap::WriteOptions::new()
        .profile("ros2")
        .emit_summary_records(summary)
        .emit_summary_offsets(summary)
        .create(std::io::BufWriter::new(f))
        .expect("writer");
    let s = w
        .add_schema(schema_name, schema_encoding, text.as_bytes())
        .expect("schema");
    let c = w
        .add_channel(s, topic, message_encoding, &BTreeMap::new())
        .expect("channel");
    for (i, m) in messages.iter().enumerate() {
        let h = mcap::records::MessageHeader {
            channel_id: c,
            sequence: i as u32,
            log_time: i as u64,
            publish_time: i as u64,
        };
        w.write_to_known_channel(&h, m).expect("write");
    }
    w.finish().expect("finish");
}

fn image_msg(w: u32, h: u32, enc: &str, step: u32, data: &[u8]) -> Vec<u8> {
    let mut buf = Vec::new();
    let mut c = CdrWriter::new(&mut buf);
    c.i32(1).u32(0).string("cam");
    c.u32(h).u32(w).string(enc).u8(0).u32(step).bytes(data);
    buf
}

#[test]
fn prop3d_written_bags_replay() {
    let dir = tempfile::tempdir().expect("tmp");
    let p = stereo_bag(&dir.path().join("ok.mcap"), 3, |_, _| false);
    assert_eq!(play(&p), vec![Ok(0), Ok(1), Ok(2)]);
}

/// A prop3d recording's `/prop3d/calibration` wins over the camera infos, bit for bit, also for a
/// LIDAR -> camera matrix that is not a rotation (a quaternion transform could not carry it).
#[test]
fn the_exact_calibration_of_a_prop3d_recording_is_used_as_written() {
    let dir = tempfile::tempdir().expect("tmp");
    let exact = |i: u64| prop3d_rosbag::Calibration {
        stamp: header(i).stamp,
        p_left: [
            721.5377,
            0.0,
            609.5593,
            44.85728,
            0.0,
            721.5377,
            172.854,
            0.2163791,
            0.0,
            0.0,
            1.0,
            0.002745884,
        ],
        p_right: [
            721.5377,
            0.0,
            609.5593,
            -339.5242,
            0.0,
            721.5377,
            172.854,
            2.199936,
            0.0,
            0.0,
            1.0,
            0.002729905,
        ],
        r_rect: [
            0.9999239,
            0.00983776,
            -0.007445048,
            -0.009869795,
            0.9999421,
            -0.004278459,
            0.007402527,
            0.004351614,
            0.9999631,
        ],
        lidar_to_camera: [
            7.533745e-3,
            -0.9999714,
            -6.16602e-4,
            -4.069766e-3,
            1.480249e-2,
            7.280733e-4,
            -0.9998902,
            -7.631618e-2,
            0.9998621,
            7.523790e-3,
            1.480755e-2,
            -0.2717806 + i as f64,
        ],
    };
    let p = stereo_bag(&dir.path().join("exact.mcap"), 2, |w, i| {
        let t = w
            .topic("/prop3d/calibration", MsgType::Calibration)
            .expect("t");
        w.calibration(t, header(i).stamp.ns(), &exact(i), "cam0")
            .expect("calibration");
        false
    });
    let mut r = Replay::open(&p, ReplayConfig::default()).expect("open");
    for i in 0..2 {
        let f = r.next_frame().expect("frame").expect("a frame");
        let e = exact(i);
        assert_eq!(f.calib.stereo.p_left, e.p_left);
        assert_eq!(f.calib.stereo.p_right, e.p_right);
        assert_eq!(f.calib.stereo.r_left, e.r_rect);
        assert_eq!(f.calib.lidar_to_camera, e.lidar_to_camera, "frame {i}");
    }
}

#[test]
fn a_topic_of_the_wrong_type_is_named_at_open_or_at_its_first_message() {
    let dir = tempfile::tempdir().expect("tmp");
    let text = "std_msgs/Header header\nstring format\nuint8[] data\n";
    let msg = image_msg(8, 4, "mono8", 8, &[0; 32]);
    for summary in [true, false] {
        let p = dir.path().join(format!("wrong-{summary}.mcap"));
        raw_bag(
            &p,
            LEFT,
            "sensor_msgs/msg/CompressedImage",
            "ros2msg",
            text,
            "cdr",
            &[msg.clone(), msg.clone()],
            summary,
        );
        let out = play(&p);
        let e = out
            .last()
            .expect("an outcome")
            .clone()
            .expect_err("an error");
        assert!(
            e.contains(LEFT)
                && e.contains("message 0")
                && e.contains("sensor_msgs/msg/CompressedImage")
                && e.contains("expected sensor_msgs/msg/Image")
                && e.contains(&*p.to_string_lossy()),
            "{e}"
        );
    }
}

#[test]
fn a_schema_that_only_claims_the_type_and_a_non_cdr_encoding_are_named() {
    let dir = tempfile::tempdir().expect("tmp");
    let msg = image_msg(8, 4, "mono8", 8, &[0; 32]);
    let p = dir.path().join("liar.mcap");
    raw_bag(
        &p,
        LEFT,
        "sensor_msgs/msg/Image",
        "ros2msg",
        "std_msgs/Header header\nstring format\nuint8[] data\n",
        "cdr",
        std::slice::from_ref(&msg),
        false,
    );
    let e = play(&p).remove(0).expect_err("schema");
    assert!(e.contains("does not match") && e.contains("field 2"), "{e}");
    let p = dir.path().join("json.mcap");
    let def = MsgType::Image.definition();
    raw_bag(
        &p,
        LEFT,
        "sensor_msgs/msg/Image",
        "ros2msg",
        &def,
        "json",
        &[msg],
        false,
    );
    let e = play(&p).remove(0).expect_err("encoding");
    assert!(e.contains("encoded \"json\", expected cdr"), "{e}");
}

#[test]
fn ros2idl_schemas_are_accepted() {
    let dir = tempfile::tempdir().expect("tmp");
    let idl = "================================================================================\n\
        IDL: sensor_msgs/msg/Image\n\
        #include \"std_msgs/msg/Header.idl\"\n\n\
        module sensor_msgs {\n  module msg {\n    struct Image {\n      std_msgs::msg::Header header;\n\
        uint32 height;\n      uint32 width;\n      string encoding;\n      uint8 is_bigendian;\n\
        uint32 step;\n      sequence<uint8> data;\n    };\n  };\n};\n";
    let p = dir.path().join("idl.mcap");
    let msg = image_msg(8, 4, "mono8", 8, &[0; 32]);
    raw_bag(
        &p,
        LEFT,
        "sensor_msgs/msg/Image",
        "ros2idl",
        idl,
        "cdr",
        &[msg],
        true,
    );
    let mut r = prop3d_rosbag::BagReader::open(&p, 1 << 20).expect("open");
    let mut buf = Vec::new();
    let m = r.next_into(&mut buf).expect("read").expect("a message");
    r.topic_mut(m.topic)
        .check(MsgType::Image, &p, m.index)
        .expect("the IDL schema is an Image");
}

#[test]
fn a_bad_image_costs_its_frame_with_a_named_error_and_the_replay_goes_on() {
    let dir = tempfile::tempdir().expect("tmp");
    type Corrupt = fn(&mut Vec<u8>);
    let cases: [(&str, Corrupt); 3] = [
        ("yuv422", |b| {
            *b = image_msg(8, 4, "yuv422", 16, &[0; 64]);
        }),
        ("huge", |b| {
            // 100000 x 100000 rgb8 claimed, 32 bytes given: refused before anything is allocated.
            *b = image_msg(100_000, 100_000, "rgb8", 300_000, &[0; 32]);
        }),
        ("short", |b| {
            *b = image_msg(8, 4, "mono8", 8, &[0; 31]);
        }),
    ];
    for (name, make) in cases {
        let p = dir.path().join(format!("{name}.mcap"));
        stereo_bag(&p, 3, |w, i| {
            if i != 1 {
                return false;
            }
            let l = w.topic(LEFT, MsgType::Image).expect("t");
            let mut buf = Vec::new();
            make(&mut buf);
            w.write_raw(l, header(i).stamp.ns(), 0, &buf).expect("raw");
            true
        });
        let out = play(&p);
        assert_eq!(out.len(), 3, "{name}: {out:?}");
        assert_eq!(out[0], Ok(0));
        let e = out[1].clone().expect_err(name);
        assert!(e.contains(LEFT) && e.contains("message 1"), "{name}: {e}");
        let why = match name {
            "yuv422" => "image encoding \"yuv422\"",
            "huge" => "larger than the limit 2048x1024",
            _ => "31 data bytes, expected 32",
        };
        assert!(e.contains(why), "{name}: {e}");
        // The next frame plays (its right image waited; frame 1's right was dropped unmatched).
        assert_eq!(out[2], Ok(1), "{name}");
    }
}

#[test]
fn a_truncated_bag_gives_its_complete_frames_then_a_named_error() {
    let dir = tempfile::tempdir().expect("tmp");
    let src = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data/kitti_stereo_lidar/kitti_stereo_lidar.mcap");
    let bytes = std::fs::read(src).expect("fixture");
    let p = dir.path().join("cut.mcap");
    std::fs::write(&p, &bytes[..bytes.len() * 3 / 4]).expect("write");
    let out = play(&p);
    let e = out.last().expect("outcome").clone().expect_err("truncated");
    assert!(e.contains("cut.mcap") && e.contains("truncated"), "{e}");
    assert!(out.len() >= 2, "the complete frames come first: {out:?}");
    assert!(out[..out.len() - 1].iter().all(Result::is_ok), "{out:?}");
    // Not MCAP at all.
    let p = dir.path().join("not.mcap");
    std::fs::write(&p, b"not an mcap file").expect("write");
    let e = play(&p).remove(0).expect_err("bad magic");
    assert!(e.contains("not.mcap") && e.contains("not MCAP"), "{e}");
}

#[test]
fn bag_directories_of_other_storage_or_compression_are_refused_by_name() {
    let dir = tempfile::tempdir().expect("tmp");
    let bag = dir.path().join("sq");
    std::fs::create_dir(&bag).expect("mkdir");
    std::fs::write(
        bag.join("metadata.yaml"),
        "rosbag2_bagfile_information:\n  storage_identifier: sqlite3\n  relative_file_paths:\n    - sq_0.db3\n",
    )
    .expect("write");
    let e = Replay::open(&bag, ReplayConfig::default()).expect_err("sqlite");
    assert!(
        matches!(&e, ReplayError::Bag(BagError::Storage { storage, .. }) if storage == "sqlite3"),
        "{e}"
    );
    std::fs::write(
        bag.join("metadata.yaml"),
        "rosbag2_bagfile_information:\n  storage_identifier: mcap\n  compression_mode: FILE\n  relative_file_paths:\n    - sq_0.mcap.zstd\n",
    )
    .expect("write");
    let e = Replay::open(&bag, ReplayConfig::default()).expect_err("file compression");
    assert!(e.to_string().contains("FILE"), "{e}");
    let empty = dir.path().join("empty");
    std::fs::create_dir(&empty).expect("mkdir");
    assert!(matches!(
        Replay::open(&empty, ReplayConfig::default()),
        Err(ReplayError::Bag(BagError::Empty { .. }))
    ));
}

#[test]
fn a_bag_without_camera_info_or_transform_says_what_is_missing() {
    let dir = tempfile::tempdir().expect("tmp");
    let p = dir.path().join("noinfo.mcap");
    let mut w = BagWriter::create(&p, Compression::Lz4).expect("create");
    let l = w.topic(LEFT, MsgType::Image).expect("t");
    let r = w.topic(RIGHT, MsgType::Image).expect("t");
    for i in 0..2 {
        w.image(l, i, header(i), 8, 4, Encoding::Mono8, &[0; 32])
            .expect("l");
        w.image(r, i, header(i), 8, 4, Encoding::Mono8, &[0; 32])
            .expect("r");
    }
    w.finish().expect("finish");
    let e = play(&p).remove(0).expect_err("no camera info");
    assert!(
        e.contains("no CameraInfo on /camera/left/camera_info"),
        "{e}"
    );
    // A cloud in a frame no transform reaches.
    let p = dir.path().join("notf.mcap");
    let mut w = BagWriter::create(&p, Compression::None).expect("create");
    let li = w
        .topic("/camera/left/camera_info", MsgType::CameraInfo)
        .expect("t");
    let c = w.topic("/lidar/points", MsgType::PointCloud2).expect("t");
    w.camera_info(li, 0, &info(0.0)).expect("info");
    let h = Header {
        frame_id: "lidar",
        ..header(0)
    };
    w.point_cloud(c, 0, h, &[[1.0, 2.0, 3.0, 0.0]])
        .expect("cloud");
    w.finish().expect("finish");
    let cfg = ReplayConfig {
        left: false,
        right: false,
        lidar: true,
        ..ReplayConfig::default()
    };
    let mut rp = Replay::open(&p, cfg.clone()).expect("open");
    let e = rp.next_frame().expect_err("no transform");
    assert!(
        e.to_string()
            .contains("no transform from the LIDAR frame \"lidar\" to the camera frame \"cam\""),
        "{e}"
    );
    // A configured matrix stands in for the transform.
    let m = [1.0, 0.0, 0.0, 0.5, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0];
    let mut rp = Replay::open(
        &p,
        ReplayConfig {
            lidar_to_camera: Some(m),
            ..cfg
        },
    )
    .expect("open");
    let f = rp.next_frame().expect("frame").expect("one");
    assert_eq!(f.calib.lidar_to_camera, m);
}

#[test]
fn content_errors_carry_their_numbers() {
    // The typed error, for callers that match on it.
    let mut buf = Vec::new();
    encode_image(&mut buf, header(0), 8, 4, Encoding::Mono8, &[0; 32]);
    let lim = prop3d_rosbag::Limits {
        max_width: 4,
        ..Default::default()
    };
    assert!(matches!(
        prop3d_rosbag::Image::decode(&buf, &lim),
        Err(ContentError::TooLarge {
            width: 8,
            max_width: 4,
            ..
        })
    ));
}
