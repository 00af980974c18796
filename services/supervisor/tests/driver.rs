//! The driver API (`prop3d_source::driver`, docs/driver.md): this test process is the sensor driver, and
//! it feeds a real `prop3d run` pipeline that has no source stage (real stage processes, real iceoryx2
//! services, the bundled KITTI frames decoded straight into the loans). Every frame the driver numbers
//! ends in the sink's ledger as delivered, skipped or rejected.

mod common;

use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::time::Duration;

use common::{Guard, prefix, prop3d, status_json, wait_at_most, wait_for};
use prop3d_config::InputMode;
use prop3d_frames::PixelFormat;
use prop3d_source::driver::{Capture, Driver, DriverConfig, DriverError, Image};
use prop3d_source::{Layout, read_calib};

fn sample() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../deploy/sample/kitti/object-val/training")
}

const IDS: [&str; 4] = ["000035", "000360", "001058", "002577"];

/// A pipeline of depth and sink only, on bus prefix `p`, with its run directory under `run`.
fn start_pipeline(run: &Path, p: &str) -> Guard {
    let cfg = run.join("driver.toml");
    std::fs::write(
        &cfg,
        "[pipeline]\nmode = \"stereo\"\nstages = [\"depth\", \"sink\"]\n[sink]\ninput = \"depth\"\n",
    )
    .expect("config");
    let g = Guard(
        prop3d()
            .args(["run", "--config", cfg.to_str().expect("utf8")])
            .args(["--bus-prefix", p])
            .env("PROP3D_RUN_DIR", run)
            .env("RUST_LOG", "info")
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("spawn"),
    );
    wait_for("the pipeline to be ready", Duration::from_secs(60), || {
        status_json(run, p).is_some()
    });
    g
}

/// Stops the pipeline and returns its stdout and stderr.
fn stop(mut g: Guard) -> (String, String) {
    common::signal(g.0.id(), libc::SIGTERM);
    let st = wait_at_most(&mut g.0, Duration::from_secs(60), "the pipeline");
    let (mut out, mut err) = (String::new(), String::new());
    let _ = g.0.stdout.take().expect("stdout").read_to_string(&mut out);
    let _ = g.0.stderr.take().expect("stderr").read_to_string(&mut err);
    assert!(st.success(), "{st}\n{out}\n{err}");
    (out, err)
}

fn driver(run: &Path, p: &str, max_in_flight: u64) -> Driver {
    let bus = prop3d_bus::Bus::with_prefix("test-driver", p).expect("bus");
    let mut cfg = DriverConfig::new(InputMode::Stereo);
    cfg.max_in_flight = max_in_flight;
    cfg.sink_timeout_s = 60.0;
    cfg.run_dir = Some(run.join(p));
    Driver::open(&bus, cfg).expect("driver")
}

/// Writes sample frame `id` into the frame's loans, as a camera would.
fn send(frame: &mut prop3d_source::driver::Frame<'_>, id: &str) -> Result<(), DriverError> {
    let dir = sample();
    let calib = read_calib(Layout::Object, &dir.join(format!("calib/{id}.txt"))).expect("calib");
    let left = dir.join(format!("image_2/{id}.png"));
    let right = dir.join(format!("image_3/{id}.png"));
    let (w, h, _) = prop3d_kitti::png_info(&left).expect("png");
    let image = Image {
        width: w,
        height: h,
        format: PixelFormat::Rgb8,
    };
    frame.stereo(image, calib, |l, r| {
        prop3d_kitti::decode_png_into(&left, l)?;
        prop3d_kitti::decode_png_into(&right, r).map(|_| ())
    })
}

#[test]
fn a_driver_feeds_a_pipeline_and_every_frame_is_accounted() {
    let run = tempfile::tempdir().expect("tmp");
    let p = prefix("driver");
    let pipeline = start_pipeline(run.path(), &p);
    let mut d = driver(run.path(), &p, 0);
    // Three frames in lockstep: each is delivered before the next is taken.
    for id in &IDS[..3] {
        let capture = Capture::now().with_sample_id(id.parse().expect("id"));
        let mut f = d.begin_waiting(capture).expect("room");
        send(&mut f, id).expect("send");
        f.commit().expect("commit");
        assert!(d.wait_accounted());
    }
    // A sensor error: the driver gives the frame up.
    d.begin(Capture::now())
        .expect("room")
        .reject("exposure failed");
    // A fill that fails: nothing is sent, and the dropped frame is rejected.
    {
        let mut f = d.begin(Capture::now()).expect("room");
        let image = Image {
            width: 64,
            height: 32,
            format: PixelFormat::Gray8,
        };
        let e = f
            .stereo(image, prop3d_frames::Calib::kitti_2011_09_26(), |_, _| {
                Err("the camera's buffer was short")
            })
            .expect_err("a failing fill");
        assert!(e.to_string().contains("buffer was short"), "{e}");
    }
    // A commit without the images its mode needs is refused, and rejected.
    let f = d.begin(Capture::now()).expect("room");
    let e = f.commit().expect_err("no images");
    assert!(e.to_string().contains("without its images"), "{e}");
    // A frame over the wire's bound is refused before any loan.
    let mut f = d.begin(Capture::now()).expect("room");
    let huge = Image {
        width: 20_000,
        height: 20_000,
        format: PixelFormat::Rgb8,
    };
    let e = f
        .stereo(huge, prop3d_frames::Calib::kitti_2011_09_26(), |_, _| {
            Ok::<(), std::io::Error>(())
        })
        .expect_err("too large");
    assert!(e.to_string().contains("20000x20000"), "{e}");
    f.reject("too large");
    let s = *d.stats();
    assert_eq!((s.frames_out, s.rejected, s.skipped), (3, 4, 0));
    d.finish();
    wait_for("the sink's ledger", Duration::from_secs(30), || {
        status_json(run.path(), &p)
            .is_some_and(|s| s["ledger"]["received"] == 3 && s["ledger"]["rejected"] == 4)
    });
    let (out, err) = stop(pipeline);
    assert!(
        out.contains("frames: published 7, received 3, skipped 0, lost 0, rejected 4"),
        "{out}\n{err}"
    );
    assert!(err.contains("no source in this pipeline"), "{err}");
}

#[test]
fn a_driver_at_full_speed_skips_what_the_pipeline_has_no_room_for() {
    let run = tempfile::tempdir().expect("tmp");
    let p = prefix("driver-fast");
    let pipeline = start_pipeline(run.path(), &p);
    let mut d = driver(run.path(), &p, 1);
    let n = 12;
    for k in 0..n {
        let id = IDS[k % IDS.len()];
        // A camera: the frame is there whether or not the pipeline has room.
        if let Some(mut f) = d.begin(Capture::now().with_sample_id(id.parse().expect("id"))) {
            send(&mut f, id).expect("send");
            f.commit().expect("commit");
        }
    }
    let s = *d.stats();
    assert_eq!(s.frames_out + s.skipped, n as u64, "{s:?}");
    assert!(s.skipped >= 1, "SGM is slower than PNG decoding: {s:?}");
    d.finish();
    let (out, err) = stop(pipeline);
    let lines: Vec<String> = out.lines().map(str::to_owned).collect();
    let c = common::last_counts(&lines);
    // Every number the driver gave out is accounted for, and none lost.
    assert_eq!(c.published, n as u64, "{out}\n{err}");
    assert_eq!(c.lost, 0, "{out}\n{err}");
    assert_eq!(c.received + c.skipped + c.rejected, c.published, "{out}");
    assert!(c.skipped >= s.skipped, "{c:?} {s:?}");
}
