//! Real processes over real iceoryx2 services. The test binary re-runs itself as the child process
//! (`child_entry`, selected by environment variables), so parent and child share the message generators.

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::{Duration, Instant};

use prop3d_bus::*;
use prop3d_frames::*;

const CHILD_ENV: &str = "PROP3D_TEST_CHILD";

fn unique_prefix(tag: &str) -> String {
    static N: AtomicU32 = AtomicU32::new(0);
    format!(
        "test-{}-{}-{}-{}/",
        tag,
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed),
        now_ns() % 1_000_000
    )
}

/// A child process that is killed when the test ends, pass or fail.
struct ChildGuard(Child);

impl Drop for ChildGuard {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

impl std::ops::Deref for ChildGuard {
    type Target = Child;
    fn deref(&self) -> &Child {
        &self.0
    }
}

impl std::ops::DerefMut for ChildGuard {
    fn deref_mut(&mut self) -> &mut Child {
        &mut self.0
    }
}

fn spawn_child(mode: &str, prefix: &str) -> ChildGuard {
    ChildGuard(
        Command::new(std::env::current_exe().expect("test exe"))
            .args([
                "--exact",
                "child_entry",
                "--nocapture",
                "--test-threads",
                "1",
            ])
            .env(CHILD_ENV, mode)
            .env(PREFIX_ENV, prefix)
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("spawn child"),
    )
}

/// The bytes of a slice of plain `repr(C)` records without padding.
fn bytes<T: Copy>(s: &[T]) -> &[u8] {
    // SAFETY: every wire type is `repr(C)` built from 4- and 8-byte fields in an order that leaves no
    // padding, so all bytes are initialised.
    unsafe { std::slice::from_raw_parts(s.as_ptr().cast::<u8>(), std::mem::size_of_val(s)) }
}

// ---- deterministic messages --------------------------------------------------------------------------

fn calib() -> Calib {
    Calib::kitti_2011_09_26()
}

fn frame(i: u64) -> FrameHeader {
    let mut f = FrameHeader::new(1000 + i, 5_000 + i);
    f.sample_id = i;
    f
}

fn byte(i: usize, seed: u64) -> u8 {
    (i as u64)
        .wrapping_mul(2654435761)
        .wrapping_add(seed)
        .rotate_left(7) as u8
}

fn float(i: usize, seed: u64) -> f32 {
    ((i as u64 * 7919 + seed) % 100_000) as f32 * 0.001 - 50.0
}

const W: u32 = 1242;
const H: u32 = 375;

fn stereo_msg(i: u64) -> (StereoHeader, Vec<u8>) {
    let h = StereoHeader {
        frame: frame(i),
        width: W,
        height: H,
        format: PixelFormat::Rgb8 as u32,
        views: 2,
        calib: calib(),
    };
    let n = 2 * (W * H * 3) as usize;
    (h, (0..n).map(|k| byte(k, i)).collect())
}

fn lidar_msg(i: u64) -> (LidarHeader, Vec<LidarPoint>) {
    // 6 MB of points (the size benches/ipc-latency measures too).
    let n = 6 * 1024 * 1024 / 16;
    let h = LidarHeader {
        frame: frame(i),
        n_points: n as u32,
        _reserved: 0,
        calib: calib(),
    };
    let pts = (0..n)
        .map(|k| LidarPoint {
            x: float(4 * k, i),
            y: float(4 * k + 1, i),
            z: float(4 * k + 2, i),
            reflectance: float(4 * k + 3, i),
        })
        .collect();
    (h, pts)
}

fn depth_msg(i: u64) -> (DepthHeader, Vec<f32>) {
    let (w, hh, ns, nl) = (W, H, 1000u32, 500u32);
    let h = DepthHeader {
        frame: frame(i),
        source: DepthSource::Hybrid as u32,
        width: w,
        height: hh,
        n_stereo_points: ns,
        n_lidar_points: nl,
        focal_px: 721.5377,
        baseline_m: 0.532,
        calib: calib(),
        ..DepthHeader::default()
    };
    let n = (w * hh + 4 * (ns + nl)) as usize;
    (h, (0..n).map(|k| float(k, i)).collect())
}

fn ground_msg(i: u64) -> (GroundHeader, Vec<GroundPlane>) {
    let n = [0.01f32, -0.9999, 0.005];
    let norm = n.iter().map(|v| v * v).sum::<f32>().sqrt();
    (
        GroundHeader { frame: frame(i) },
        vec![GroundPlane {
            normal: [n[0] / norm, n[1] / norm, n[2] / norm],
            offset: 1.65 + i as f32 * 0.01,
            sigma: 0.07,
            inlier_fraction: 0.83,
            flags: GroundPlane::VALID,
            _reserved: 0,
        }],
    )
}

fn proposal_msg(i: u64) -> (ProposalHeader, Vec<Proposal>) {
    let n = 2000;
    let h = ProposalHeader {
        frame: frame(i),
        count: n as u32,
        _reserved: 0,
        image_width: W,
        image_height: H,
        calib: calib(),
    };
    let p = (0..n)
        .map(|k| Proposal {
            class: (k % 3) as u32,
            template: (k % 3) as u32,
            location: [float(k, i), 1.6, 5.0 + (k % 60) as f32],
            size: [1.5, 1.6, 3.9 + (k % 5) as f32 * 0.1],
            yaw: (k % 2) as f32 * 1.5707964,
            energy: -(k as f32),
            bbox2d: [10.0, 20.0, 110.0, 220.0 + i as f32],
        })
        .collect();
    (h, p)
}

fn detection_msg(i: u64) -> (DetectionHeader, Vec<Detection>) {
    let n = 17;
    let h = DetectionHeader {
        frame: frame(i),
        count: n as u32,
        _reserved: 0,
    };
    let d = (0..n)
        .map(|k| Detection {
            class: (k % 3) as u32,
            score: 1.0 / (1.0 + k as f32),
            alpha: -1.2,
            location: [float(k, i), 1.7, 12.5],
            size: [1.52, 1.63, 3.88],
            rotation_y: 0.3,
            bbox2d: [1.0, 2.0, 3.0, 4.0],
        })
        .collect();
    (h, d)
}

fn publish_vec<M: Message>(p: &mut Pub<M>, h: M::Header, data: &[M::Elem]) {
    p.publish_copy(h, now_ns(), data).expect("publish");
}

/// Child: publishes every message type `rounds` times.
fn child_publish_all() {
    let bus = Bus::new("test-publisher").expect("bus");
    let mut ps = bus.publisher(STEREO, StageId::Source, 1).expect("p");
    let mut pl = bus.publisher(LIDAR, StageId::Source, 1).expect("p");
    let mut pd = bus.publisher(DEPTH, StageId::Depth, 1).expect("p");
    let mut pg = bus.publisher(GROUND, StageId::Ground, 1).expect("p");
    let mut pp = bus.publisher(PROPOSALS, StageId::Proposals, 1).expect("p");
    let mut pdet = bus.publisher(DETECTIONS, StageId::Scoring, 1).expect("p");
    for i in 0..3 {
        let (h, d) = stereo_msg(i);
        publish_vec(&mut ps, h, &d);
        let (h, d) = lidar_msg(i);
        publish_vec(&mut pl, h, &d);
        let (h, d) = depth_msg(i);
        publish_vec(&mut pd, h, &d);
        let (h, d) = ground_msg(i);
        publish_vec(&mut pg, h, &d);
        let (h, d) = proposal_msg(i);
        publish_vec(&mut pp, h, &d);
        let (h, d) = detection_msg(i);
        publish_vec(&mut pdet, h, &d);
        std::thread::sleep(Duration::from_millis(30));
    }
    println!("done");
    // Stay alive (a publisher's samples go with it) until the parent closes our stdin.
    let mut sink = String::new();
    let _ = std::io::stdin().read_line(&mut sink);
}

/// Child: subscribes to STEREO and prints each frame id.
fn child_subscribe() {
    let bus = Bus::new("test-subscriber").expect("bus");
    let sub = bus.subscriber(STEREO).expect("sub");
    println!("ready");
    let _ = wait_loop(&[sub.listener()], Duration::from_millis(50), |_| {
        while let Ok(Some(r)) = sub.receive() {
            println!("recv {}", r.frame().frame_id);
        }
        true
    });
}

#[test]
fn child_entry() {
    match std::env::var(CHILD_ENV).as_deref() {
        Ok("publish_all") => child_publish_all(),
        Ok("subscribe") => child_subscribe(),
        _ => {} // not a child: nothing to do
    }
}

fn same_frame(got: &FrameHeader, sent: &FrameHeader, stage: StageId) {
    assert_eq!(got.frame_id, sent.frame_id);
    assert_eq!(got.sample_id, sent.sample_id);
    assert_eq!(got.sensor_ts_ns, sent.sensor_ts_ns);
    assert_eq!(got.n_stamps, 1, "the publisher adds its stamp");
    assert_eq!(got.stamps()[0].stage, stage as u32);
}

fn check<M: Message>(r: &Received<M>, expect: (M::Header, Vec<M::Elem>), stage: StageId)
where
    M::Header: PartialEq,
{
    let (mut h, data) = expect;
    same_frame(M::frame(r.header()), M::frame(&h), stage);
    *M::frame_mut(&mut h) = *M::frame(r.header());
    assert!(*r.header() == h, "{} header differs", M::NAME);
    assert_eq!(r.payload().len(), data.len());
    assert!(
        bytes(r.payload()) == bytes(&data),
        "{} payload differs",
        M::NAME
    );
}

#[test]
fn every_frame_type_crosses_processes_bit_identical() {
    let prefix = unique_prefix("types");
    let bus = Bus::with_prefix("test-receiver", &prefix).expect("bus");
    let ss = bus.subscriber(STEREO).expect("s");
    let sl = bus.subscriber(LIDAR).expect("s");
    let sd = bus.subscriber(DEPTH).expect("s");
    let sg = bus.subscriber(GROUND).expect("s");
    let sp = bus.subscriber(PROPOSALS).expect("s");
    let sdet = bus.subscriber(DETECTIONS).expect("s");
    let mut child = spawn_child("publish_all", &prefix);
    let mut got = [0usize; 6];
    let deadline = Instant::now() + Duration::from_secs(60);
    let listeners = [
        ss.listener(),
        sl.listener(),
        sd.listener(),
        sg.listener(),
        sp.listener(),
        sdet.listener(),
    ];
    wait_loop(&listeners, Duration::from_millis(100), |_| {
        while let Some(r) = ss.receive().expect("rx") {
            let i = r.frame().sample_id;
            check(&r, stereo_msg(i), StageId::Source);
            got[0] += 1;
        }
        while let Some(r) = sl.receive().expect("rx") {
            let i = r.frame().sample_id;
            check(&r, lidar_msg(i), StageId::Source);
            got[1] += 1;
        }
        while let Some(r) = sd.receive().expect("rx") {
            let i = r.frame().sample_id;
            check(&r, depth_msg(i), StageId::Depth);
            got[2] += 1;
        }
        while let Some(r) = sg.receive().expect("rx") {
            let i = r.frame().sample_id;
            check(&r, ground_msg(i), StageId::Ground);
            got[3] += 1;
        }
        while let Some(r) = sp.receive().expect("rx") {
            let i = r.frame().sample_id;
            check(&r, proposal_msg(i), StageId::Proposals);
            got[4] += 1;
        }
        while let Some(r) = sdet.receive().expect("rx") {
            let i = r.frame().sample_id;
            check(&r, detection_msg(i), StageId::Scoring);
            got[5] += 1;
        }
        got.iter().any(|n| *n < 3) && Instant::now() < deadline
    })
    .expect("wait loop");
    drop(child.stdin.take()); // lets the child exit
    let status = child.wait().expect("child");
    assert!(status.success());
    // Each type arrived at least once; samples may be lost only to buffer overflow, which is counted.
    for (k, n) in got.iter().enumerate() {
        let lost = [
            ss.counts().lost,
            sl.counts().lost,
            sd.counts().lost,
            sg.counts().lost,
            sp.counts().lost,
            sdet.counts().lost,
        ][k];
        assert!(*n >= 1, "type {k}: nothing received");
        assert_eq!(*n as u64 + lost, 3, "type {k}: received {n}, lost {lost}");
    }
}

fn read_until(lines: &mut impl Iterator<Item = String>, want: impl Fn(&str) -> bool) -> bool {
    for l in lines {
        if want(&l) {
            return true;
        }
    }
    false
}

#[test]
fn a_killed_subscriber_does_not_disturb_the_publisher_and_a_new_one_receives() {
    let prefix = unique_prefix("kill");
    let bus = Bus::with_prefix("test-kill-publisher", &prefix).expect("bus");
    let mut publisher = bus.publisher(STEREO, StageId::Source, 1).expect("p");
    let (h0, data) = stereo_msg(0);

    let run = |publisher: &mut Pub<StereoFrame>, child: &mut ChildGuard, n: u64, base: u64| {
        let stdout = child.stdout.take().expect("stdout");
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            for l in BufReader::new(stdout).lines().map_while(Result::ok) {
                if tx.send(l).is_err() {
                    break;
                }
            }
        });
        let mut lines = std::iter::from_fn(|| rx.recv_timeout(Duration::from_secs(30)).ok());
        // libtest prints "test child_entry ... " without a newline before the child's first line.
        assert!(
            read_until(&mut lines, |l| l.ends_with("ready")),
            "child never got ready"
        );
        let mut received = 0;
        for i in 0..n {
            let mut h = h0;
            h.frame.frame_id = base + i;
            publisher
                .publish_copy(h, now_ns(), &data)
                .expect("publish never fails");
            std::thread::sleep(Duration::from_millis(20));
            while let Ok(l) = rx.try_recv() {
                if l.starts_with("recv ") {
                    received += 1;
                }
            }
        }
        received
    };

    let mut first = spawn_child("subscribe", &prefix);
    let got = run(&mut publisher, &mut first, 20, 0);
    assert!(got > 0, "the first subscriber received nothing");
    // kill -9 mid-stream
    first.kill().expect("kill -9");
    first.wait().expect("reap");
    // The publisher keeps publishing without error while the dead subscriber is still registered.
    for i in 0..10 {
        let mut h = h0;
        h.frame.frame_id = 100 + i;
        publisher
            .publish_copy(h, now_ns(), &data)
            .expect("publish after kill");
    }
    bus.cleanup_dead_nodes();
    let mut second = spawn_child("subscribe", &prefix);
    let got = run(&mut publisher, &mut second, 20, 200);
    assert!(got > 0, "the restarted subscriber received nothing");
    second.kill().expect("kill");
    second.wait().expect("reap");
}

#[test]
fn malformed_messages_are_rejected_and_counted() {
    let prefix = unique_prefix("bad");
    let bus = Bus::with_prefix("test-bad", &prefix).expect("bus");
    let sub = bus.subscriber(PROPOSALS).expect("s");
    let mut p = bus.publisher(PROPOSALS, StageId::Proposals, 16).expect("p");
    // The publisher validates what it builds: a header claiming more boxes than it carries is refused.
    let (mut h, d) = proposal_msg(0);
    h.count = 3000;
    assert!(matches!(
        p.publish_copy(h, now_ns(), &d),
        Err(BusError::Malformed { .. })
    ));
    // A buggy publisher that skips validation: the subscriber rejects the message with a reason and
    // counts it, and keeps receiving.
    let (mut bad, d) = proposal_msg(0);
    bad.count = 2001; // more boxes than the loan holds (fewer is the in-place rule: len >= count)
    p.publish_unvalidated(bad, &d).expect("send raw");
    let (mut bad, mut d) = proposal_msg(0);
    d[5].class = 9;
    bad.frame.frame_id += 1;
    p.publish_unvalidated(bad, &d).expect("send raw");
    assert!(sub.receive().expect("rx").is_none());
    assert_eq!(sub.counts().rejected, 2);
    // A good message passes.
    let (h, d) = proposal_msg(1);
    p.publish_copy(h, now_ns(), &d).expect("good");
    let r = sub.receive().expect("rx").expect("one message");
    assert_eq!(r.frame().sample_id, 1);
    // Duplicates (same frame id) are dropped and counted.
    p.publish_copy(h, now_ns(), &d).expect("dup");
    assert!(sub.receive().expect("rx").is_none());
    assert_eq!(sub.counts().duplicates, 1);
}

#[test]
fn telemetry_from_several_stages_is_not_mistaken_for_duplicates() {
    let prefix = unique_prefix("telemetry");
    let bus = Bus::with_prefix("test-telemetry", &prefix).expect("bus");
    let sub = bus.subscriber(TELEMETRY).expect("s");
    let mut ground = bus.publisher(TELEMETRY, StageId::Ground, 1).expect("p");
    let mut depth = bus.publisher(TELEMETRY, StageId::Depth, 1).expect("p");
    let stats = |stage: StageId| StageStats {
        stage: stage as u32,
        ..StageStats::default()
    };
    // Each stage stamps its own clock as the id; a message stamped earlier can arrive later.
    let header = |id: u64| StatsHeader {
        frame: FrameHeader::new(id, id),
    };
    ground
        .publish_copy(header(200), now_ns(), &[stats(StageId::Ground)])
        .expect("send");
    depth
        .publish_copy(header(100), now_ns(), &[stats(StageId::Depth)])
        .expect("send");
    let mut stages = Vec::new();
    while let Some(r) = sub.receive().expect("rx") {
        stages.push(r.payload()[0].stage);
    }
    assert_eq!(stages, vec![StageId::Ground as u32, StageId::Depth as u32]);
    assert_eq!(sub.counts().duplicates, 0);
}

/// The ledger's drop log is per process: the tests that read it run one at a time.
static LEDGER_TESTS: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn depth_of(id: u64) -> (DepthHeader, Vec<f32>) {
    let h = DepthHeader {
        frame: FrameHeader {
            source_seq: id,
            ..FrameHeader::new(id, id)
        },
        source: DepthSource::Lidar as u32,
        n_lidar_points: 1,
        calib: calib(),
        ..DepthHeader::default()
    };
    (h, vec![0.0, 0.0, 5.0, 0.5])
}

fn ground_of(id: u64) -> (GroundHeader, Vec<GroundPlane>) {
    let (mut h, d) = ground_msg(0);
    h.frame = FrameHeader {
        source_seq: id,
        ..FrameHeader::new(id, id)
    };
    (h, d)
}

/// Wire v1 stalled here: with one side's partner late, the join held as many samples as the subscriber
/// may borrow, the next receive failed with ExceedsMaxBorrows, and nothing drained again.
#[test]
fn a_join_never_holds_what_its_subscriber_may_borrow_and_keeps_pairing() {
    let _one = LEDGER_TESTS.lock().unwrap_or_else(|e| e.into_inner());
    let prefix = unique_prefix("join");
    let bus = Bus::with_prefix("test-join", &prefix).expect("bus");
    let sd = bus.subscriber(DEPTH).expect("s");
    let sg = bus.subscriber(GROUND).expect("s");
    let mut pd = bus.publisher(DEPTH, StageId::Depth, 4).expect("p");
    let mut pg = bus.publisher(GROUND, StageId::Ground, 1).expect("p");
    let mut join = Join2::<DepthFrame, GroundPlaneMsg>::new(16, 60_000_000_000);
    let mut paired = Vec::new();
    // Depth runs ahead; ground answers every third frame, late. Poll after every message, as a stage
    // woken by each would.
    for id in 1..=60u64 {
        let (h, d) = depth_of(id);
        pd.publish_copy(h, now_ns(), &d).expect("depth");
        let pair = join.poll(&sd, &sg).expect("poll never fails");
        assert!(pair.is_none());
        let (a, b) = join.pending();
        assert!(a <= qos::JOIN_MAX_PENDING && b <= qos::JOIN_MAX_PENDING);
        if id % 3 == 0 {
            let (h, d) = ground_of(id - 1);
            pg.publish_copy(h, now_ns(), &d).expect("ground");
            if let Some((rd, rg)) = join.poll(&sd, &sg).expect("poll never fails") {
                assert_eq!(rd.frame().frame_id, rg.frame().frame_id);
                paired.push(rd.frame().frame_id);
            }
        }
    }
    // Every ground plane found its depth frame (one behind the newest), to the end: no stall.
    assert_eq!(paired.len(), 20, "{paired:?}");
    assert_eq!(paired.last(), Some(&59));
    // What the join dropped is counted as skipped and reported to the ledger, by source frame.
    assert!(sd.counts().skipped >= 39, "{:?}", sd.counts());
    assert!(ledger::pending() > 0);
}

/// Two processes of a stage side by side (a swap): the old one may publish frame 3 after the new one
/// published 4. A stage drops the late frame as skipped and reports it; the sink delivers it; a frame
/// handed out already is a duplicate for both.
#[test]
fn late_frames_are_reported_by_stages_and_delivered_by_the_sink() {
    let _one = LEDGER_TESTS.lock().unwrap_or_else(|e| e.into_inner());
    let prefix = unique_prefix("late");
    let bus = Bus::with_prefix("test-late", &prefix).expect("bus");
    let stage = bus.subscriber(DEPTH).expect("s");
    let mut sink = bus.subscriber(DEPTH).expect("s");
    sink.accept_late_frames();
    let mut old = bus.publisher(DEPTH, StageId::Depth, 4).expect("p");
    let mut new = bus.publisher(DEPTH, StageId::Depth, 4).expect("p");
    let ids = |sub: &Sub<DepthFrame>| {
        let mut v = Vec::new();
        while let Some(r) = sub.receive().expect("rx") {
            v.push(r.frame().frame_id);
        }
        v
    };
    ledger::discard();
    for (p, id) in [(&mut old, 1), (&mut new, 2)] {
        let (h, d) = depth_of(id);
        p.publish_copy(h, now_ns(), &d).expect("publish");
    }
    assert_eq!(ids(&stage), [1, 2]);
    assert_eq!(ids(&sink), [1, 2]);
    // (A subscriber takes from its publishers' queues in its own order, not in the order of sending:
    // each side receives 4 before 3 is sent.)
    let (h, d) = depth_of(4);
    new.publish_copy(h, now_ns(), &d).expect("publish");
    assert_eq!(ids(&stage), [4]);
    assert_eq!(ids(&sink), [4]);
    let (h, d) = depth_of(3);
    old.publish_copy(h, now_ns(), &d).expect("publish");
    assert!(ids(&stage).is_empty(), "the stage drops the late frame");
    assert_eq!(ids(&sink), [3], "the sink delivers it");
    assert_eq!(stage.counts().skipped, 1);
    let mut log = [LedgerEntry::default(); 8];
    let n = ledger::take(&mut log);
    assert_eq!(
        log[..n]
            .iter()
            .map(|e| (e.first_seq, e.end_seq, e.kind))
            .collect::<Vec<_>>(),
        [(3, 4, LedgerKind::Skipped as u32)]
    );
    // The same frames again (the old process's copies): duplicates for both, reported by neither.
    for id in [3, 4] {
        let (h, d) = depth_of(id);
        old.publish_copy(h, now_ns(), &d).expect("publish");
    }
    assert!(ids(&stage).is_empty());
    assert!(ids(&sink).is_empty());
    assert_eq!(
        stage.counts().duplicates,
        1,
        "4 again (3 was reported once)"
    );
    assert_eq!(sink.counts().duplicates, 2);
    assert_eq!(
        ledger::take(&mut log),
        1,
        "3 again is late again for the stage"
    );
}
