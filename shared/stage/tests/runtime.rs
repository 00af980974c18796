//! The stage runtime over real iceoryx2 services: a processor's output is written into the loan and
//! stamped, its drops reach the ledger topic, and the loop keeps serving after a bad frame.

use std::sync::atomic::{AtomicBool, AtomicU32, Ordering};
use std::time::{Duration, Instant};

use prop3d_bus::{Bus, DEPTH, GROUND, LEDGER, Received, Topic, ledger};
use prop3d_frames::*;
use prop3d_stage::{One, Out, Processor, StatsReporter};

/// The ledger's drop log is per process: the tests that read it run one at a time.
static LEDGER_TESTS: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn unique_prefix(tag: &str) -> String {
    static N: AtomicU32 = AtomicU32::new(0);
    format!(
        "test-stage-{}-{}-{}-{}/",
        tag,
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed),
        now_ns() % 1_000_000
    )
}

fn depth_of(id: u64) -> (DepthHeader, Vec<f32>) {
    let h = DepthHeader {
        frame: FrameHeader {
            source_seq: id,
            ..FrameHeader::new(id, id)
        },
        source: DepthSource::Lidar as u32,
        n_lidar_points: 1,
        calib: Calib::kitti_2011_09_26(),
        ..DepthHeader::default()
    };
    (h, vec![0.0, 0.0, 5.0 + id as f32, 0.5])
}

/// A stage that fits nothing: its "plane" is the first point's depth, and it refuses frames whose id is
/// a multiple of three.
struct Probe {
    processed: u64,
}

#[derive(Debug)]
struct Refused(u64);

impl core::fmt::Display for Refused {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(f, "frame {} refused", self.0)
    }
}

impl Processor for Probe {
    const STAGE: StageId = StageId::Ground;
    const NAME: &'static str = "probe";
    const TICK: Duration = Duration::from_millis(20);
    type Inputs = One<DepthFrame>;
    type Output = GroundPlaneMsg;
    type Error = Refused;

    fn output(&self) -> Topic<GroundPlaneMsg> {
        GROUND
    }
    fn inputs(&self) -> Topic<DepthFrame> {
        DEPTH
    }
    fn initial_len(&self) -> usize {
        1
    }
    fn prepare(&mut self, r: &Received<DepthFrame>) -> Result<usize, Refused> {
        let id = r.frame().frame_id;
        if id.is_multiple_of(3) {
            return Err(Refused(id));
        }
        Ok(1)
    }
    fn process(
        &mut self,
        r: &Received<DepthFrame>,
        out: Out<'_, GroundPlaneMsg>,
    ) -> Result<(), Refused> {
        self.processed += 1;
        // The runner set the frame header to the input's before calling.
        assert_eq!(out.header.frame.frame_id, r.frame().frame_id);
        out.payload[0] = GroundPlane {
            normal: [0.0, -1.0, 0.0],
            offset: r.payload()[2],
            sigma: 0.1,
            inlier_fraction: 1.0,
            flags: 1,
            _reserved: 0,
        };
        Ok(())
    }
}

#[test]
fn the_runner_writes_in_place_stamps_and_reports_what_it_drops() {
    let _one = LEDGER_TESTS.lock().unwrap_or_else(|e| e.into_inner());
    ledger::discard();
    let prefix = unique_prefix("runner");
    let bus = Bus::with_prefix("test-stage-main", &prefix).expect("bus");
    let planes = bus.subscriber(GROUND).expect("ground sub");
    let reports = bus.subscriber(LEDGER).expect("ledger sub");
    let mut depth = bus.publisher(DEPTH, StageId::Depth, 4).expect("depth pub");
    let stop = std::sync::Arc::new(AtomicBool::new(false));
    let runner = {
        let (stop, prefix) = (stop.clone(), prefix.clone());
        std::thread::spawn(move || {
            let bus = Bus::with_prefix("test-stage-probe", &prefix).expect("bus");
            prop3d_stage::run(&bus, Probe { processed: 0 }, "probe", || {
                stop.load(Ordering::SeqCst)
            })
        })
    };
    // The runner is ready once its output port exists; publish one frame at a time and wait for its
    // answer (a plane, or a rejection on the ledger).
    let end = Instant::now() + Duration::from_secs(20);
    let mut got = Vec::new();
    let mut rejected = Vec::new();
    let mut next = 1u64;
    while next <= 9 && Instant::now() < end {
        let (h, d) = depth_of(next);
        depth.publish_copy(h, now_ns(), &d).expect("publish");
        let t = Instant::now();
        let mut answered = false;
        while !answered && t.elapsed() < Duration::from_millis(500) {
            while let Some(p) = planes.receive().expect("rx") {
                let f = p.frame();
                assert_eq!(f.n_stamps, 2, "the depth stamp and the probe's");
                assert_eq!(f.stamps[1].stage, StageId::Ground as u32);
                assert!(f.stamps[1].published_ns >= f.stamps[1].received_ns);
                got.push((f.frame_id, f.seq, p.payload()[0].offset));
                answered = f.frame_id == next;
            }
            while let Some(r) = reports.receive().expect("rx") {
                for e in r.payload() {
                    assert_eq!(e.stage, StageId::Ground as u32);
                    assert_eq!(e.kind, LedgerKind::Rejected as u32);
                    rejected.extend(e.first_seq..e.end_seq);
                    answered |= rejected.contains(&next);
                }
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        if answered {
            next += 1;
        }
    }
    stop.store(true, Ordering::SeqCst);
    runner.join().expect("runner thread").expect("runner");
    // Every frame ends as published or rejected, the refusals did not stop the loop, and the outputs
    // carry the stage's own consecutive sequence numbers.
    let ids: Vec<u64> = got.iter().map(|g| g.0).collect();
    assert_eq!(ids, [1, 2, 4, 5, 7, 8], "{got:?}");
    assert_eq!(rejected, [3, 6, 9]);
    let seqs: Vec<u64> = got.iter().map(|g| g.1).collect();
    assert_eq!(seqs, [0, 1, 2, 3, 4, 5]);
    for (id, _, offset) in got {
        assert_eq!(
            offset,
            5.0 + id as f32,
            "the payload the processor wrote in place"
        );
    }
}

/// `[pipeline] max_age_ms`: a frame captured longer ago than the bound is not started on; it is counted
/// and reported as skipped, and a fresh one after it is processed.
#[test]
fn frames_older_than_max_age_are_skipped_not_processed() {
    let _one = LEDGER_TESTS.lock().unwrap_or_else(|e| e.into_inner());
    ledger::discard();
    let prefix = unique_prefix("age");
    let bus = Bus::with_prefix("test-stage-age", &prefix).expect("bus");
    let planes = bus.subscriber(GROUND).expect("ground sub");
    let reports = bus.subscriber(LEDGER).expect("ledger sub");
    let mut depth = bus.publisher(DEPTH, StageId::Depth, 4).expect("depth pub");
    let stop = std::sync::Arc::new(AtomicBool::new(false));
    let runner = {
        let (stop, prefix) = (stop.clone(), prefix.clone());
        std::thread::spawn(move || {
            let bus = Bus::with_prefix("test-stage-age-probe", &prefix).expect("bus");
            let options = prop3d_stage::RunOptions {
                instance: Some("probe"),
                max_age: Some(Duration::from_millis(200)),
            };
            prop3d_stage::run_with(&bus, Probe { processed: 0 }, &options, || {
                stop.load(Ordering::SeqCst)
            })
        })
    };
    let end = Instant::now() + Duration::from_secs(20);
    let (mut fresh, mut skipped) = (Vec::new(), Vec::new());
    // Frame 1 was captured 5 s ago; 2 just now (ids not multiples of 3: the probe takes both).
    while (fresh.is_empty() || skipped.is_empty()) && Instant::now() < end {
        for (id, age_ns) in [(1u64, 5_000_000_000u64), (2, 0)] {
            let (mut h, d) = depth_of(id);
            h.frame.sensor_ts_ns = now_ns().saturating_sub(age_ns);
            depth.publish_copy(h, now_ns(), &d).expect("publish");
            std::thread::sleep(Duration::from_millis(50));
        }
        std::thread::sleep(Duration::from_millis(200));
        while let Some(p) = planes.receive().expect("rx") {
            fresh.push(p.frame().frame_id);
        }
        while let Some(r) = reports.receive().expect("rx") {
            for e in r.payload() {
                assert_eq!(e.kind, LedgerKind::Skipped as u32, "{e:?}");
                skipped.extend(e.first_seq..e.end_seq);
            }
        }
    }
    stop.store(true, Ordering::SeqCst);
    runner.join().expect("runner thread").expect("runner");
    assert_eq!(
        fresh.first(),
        Some(&2),
        "the fresh frame is processed: {fresh:?}"
    );
    assert!(!fresh.contains(&1), "the stale one is not: {fresh:?}");
    assert_eq!(
        skipped.first(),
        Some(&1),
        "and is reported skipped: {skipped:?}"
    );
}

/// A stage's drops reach the sink's ledger topic, stamped with the stage, coalesced into runs.
#[test]
fn drops_are_reported_on_the_ledger_topic() {
    let _one = LEDGER_TESTS.lock().unwrap_or_else(|e| e.into_inner());
    let prefix = unique_prefix("ledger");
    let bus = Bus::with_prefix("test-ledger", &prefix).expect("bus");
    let reports = bus.subscriber(LEDGER).expect("s");
    let sd = bus.subscriber(DEPTH).expect("s");
    let mut pd = bus.publisher(DEPTH, StageId::Depth, 4).expect("p");
    let mut stats = StatsReporter::new(&bus, StageId::Proposals, "test").expect("reporter");
    let (h, d) = depth_of(9);
    pd.publish_copy(h, now_ns(), &d).expect("depth");
    assert!(sd.receive().expect("rx").is_some());
    ledger::discard();
    for id in 10..15u64 {
        let (h, d) = depth_of(id);
        pd.publish_copy(h, now_ns(), &d).expect("depth");
    }
    // The buffer holds the newest two (13, 14): 10..13 were overwritten (a gap) or skipped by
    // newest-wins; 14 is taken.
    let newest = sd.receive_newest().expect("rx").expect("newest");
    assert_eq!(newest.frame().source_seq, 14);
    let mut frame = *newest.frame();
    frame.source_seq = 20;
    sd.reject(&frame);
    stats.flush_ledger();
    let mut runs = Vec::new();
    while let Some(r) = reports.receive().expect("rx") {
        assert_eq!(r.header().stage, StageId::Proposals as u32);
        runs.extend(
            r.payload()
                .iter()
                .map(|e| (e.first_seq, e.end_seq, e.kind, e.stage)),
        );
    }
    let skipped: u64 = runs
        .iter()
        .filter(|r| r.2 == LedgerKind::Skipped as u32)
        .map(|r| r.1 - r.0)
        .sum();
    assert_eq!(skipped, 4, "{runs:?}");
    assert!(runs.contains(&(
        20,
        21,
        LedgerKind::Rejected as u32,
        StageId::Proposals as u32
    )));
}
