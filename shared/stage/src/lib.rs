//! prop3d-stage: the stage runtime. A stage is a [`Processor`]; one generic runner, [`run`] (and
//! [`run_node`], which reads the config and makes the bus first), owns everything around it:
//!
//! - ports: the subscriptions and joins its [`Inputs`] name, and the publisher of its output topic;
//! - the WaitSet loop: newest-wins on every input, joins that never stall (`prop3d_bus::Join2`);
//! - outputs loaned at their maximum and written in place by [`Processor::process`];
//! - drop accounting: every frame it cannot publish is reported to the sink's ledger, counted, and logged
//!   at most once per [`WARN_EVERY`] with the stage's name;
//! - telemetry and busy-time percentiles ([`StatsReporter`], the one recorder);
//! - signals and shutdown (SIGTERM / SIGINT end the loop after the frame in hand);
//! - readiness: the first telemetry message, once every port exists, which is also `READY=1` to systemd
//!   for a `Type=notify` unit ([`systemd`]).
//!
//! In the spirit of copper-rs's tasks and dora's node API: `new` allocates everything, `process` takes
//! the input views and writes into the loaned sample, and an optional [`Processor::tick`] handles control
//! (a model swap) between frames.
//!
//! Depends on: prop3d-bus, prop3d-frames, prop3d-config, prop3d-telemetry, sd-notify.

use core::cell::RefCell;
use core::fmt::Display;
use std::path::Path;
use std::time::Duration;

use anyhow::Context;
use prop3d_bus::{
    Bus, BusError, Join2, LoopExit, PublishError, Received, Sub, SubCounts, Topic, Wake, wait_loop,
};
use prop3d_config::{ConfigFile, PipelineSection, StageArgs};
use prop3d_frames::{FrameHeader, Message, StageId, now_ns};

mod report;
pub mod systemd;
pub use prop3d_bus::WARN_EVERY;
pub use report::{BUSY_WINDOW, StatsReporter};

/// What a stage is built from when it runs as a daemon.
#[derive(Debug, Clone, Copy)]
pub struct Setup<'a> {
    /// The process's bus (for side ports, such as the scoring stage's control topic).
    pub bus: &'a Bus,
    /// The pipeline's config file.
    pub file: &'a ConfigFile,
    /// Its `[pipeline]` section.
    pub pipeline: &'a PipelineSection,
    /// The file the stage was started with, for a reload on SIGHUP (None without `--config`).
    pub config_path: Option<&'a Path>,
}

/// The output of one frame, in the loaned shared memory.
#[derive(Debug)]
pub struct Out<'a, M: Message> {
    /// The output's header, its frame header already set to the input's (stamps merged); the runner adds
    /// the sequence number and this stage's stamp after `process`.
    pub header: &'a mut M::Header,
    /// The payload, as long as [`Processor::prepare`] asked: the stage writes what it produces from the
    /// start; for [`Message::LOAN_AT_MAX`] types the header says how much of it is used.
    pub payload: &'a mut [M::Elem],
}

/// A stage's per-frame work. Everything it needs per frame is allocated when it is built; `prepare` and
/// `process` neither allocate nor panic (a size change reallocates once, outside the steady stream).
pub trait Processor {
    /// The stage's id in stamps, telemetry and ledger reports.
    const STAGE: StageId;
    /// Its name in logs.
    const NAME: &'static str;
    /// How often the loop wakes without data (for [`Processor::tick`], join timeouts and telemetry).
    const TICK: Duration = Duration::from_millis(200);

    type Inputs: Inputs;
    type Output: Message;
    type Error: Display;

    /// The output topic.
    fn output(&self) -> Topic<Self::Output>;

    /// Which topics the stage reads and how they are paired.
    fn inputs(&self) -> <Self::Inputs as Inputs>::Spec;

    /// The output length the publisher is sized for at start (its shared memory grows if a frame needs
    /// more).
    fn initial_len(&self) -> usize;

    /// Checks one input and adapts to it (its frame size) before anything is loaned; returns the payload
    /// length to loan. An error drops the frame as rejected.
    fn prepare(&mut self, input: &<Self::Inputs as Inputs>::Item) -> Result<usize, Self::Error>;

    /// Writes the output of `input` into `out`. An error drops the frame as rejected; nothing is sent.
    fn process(
        &mut self,
        input: &<Self::Inputs as Inputs>::Item,
        out: Out<'_, Self::Output>,
    ) -> Result<(), Self::Error>;

    /// Called at every wake-up of the loop, before its frames: control requests, model swaps.
    fn tick(&mut self) {}

    /// Counters of ports the stage owns itself (side inputs), added to its telemetry.
    fn side_counts(&self) -> SubCounts {
        SubCounts::default()
    }

    /// One line for the log when the stage is ready (mode, model, instruction set...).
    fn describe(&self) -> String {
        String::new()
    }

    /// Extra words for the stop line (fallbacks, swaps...).
    fn summary(&self) -> String {
        String::new()
    }
}

/// A stage that can be built from the pipeline's config file: what [`run_node`] needs.
pub trait FromConfig: Processor + Sized {
    fn from_config(setup: &Setup<'_>) -> anyhow::Result<Self>;
}

/// The input ports of a stage: subscriptions, and how their messages become one item of work.
pub trait Inputs: Sized {
    /// Which topics, and how they are combined.
    type Spec;
    /// One unit of work (one frame's messages), held in shared memory until it is dropped.
    type Item;

    fn open(bus: &Bus, spec: Self::Spec) -> Result<Self, BusError>;
    /// The listeners the loop blocks on.
    fn listeners(&self) -> Vec<&prop3d_bus::Listener>;
    /// The next item, the newest when several are ready (the older ones are reported skipped).
    fn poll(&self) -> Result<Option<Self::Item>, BusError>;
    /// The frame header the output carries: the first input's, with the other's stamps merged.
    fn frame(item: &Self::Item) -> FrameHeader;
    /// When this process took the item's first input (the stamp's `received_ns`).
    fn received_ns(item: &Self::Item) -> u64;
    /// Counters of each port (at most two).
    fn counts(&self) -> [SubCounts; 2];
}

/// One topic, newest-wins.
#[derive(Debug)]
pub struct One<A: Message> {
    sub: Sub<A>,
}

impl<A: Message> Inputs for One<A> {
    type Spec = Topic<A>;
    type Item = Received<A>;

    fn open(bus: &Bus, spec: Topic<A>) -> Result<Self, BusError> {
        Ok(Self {
            sub: bus.subscriber(spec)?,
        })
    }
    fn listeners(&self) -> Vec<&prop3d_bus::Listener> {
        vec![self.sub.listener()]
    }
    fn poll(&self) -> Result<Option<Received<A>>, BusError> {
        self.sub.receive_newest()
    }
    fn frame(item: &Received<A>) -> FrameHeader {
        *item.frame()
    }
    fn received_ns(item: &Received<A>) -> u64 {
        item.received_ns
    }
    fn counts(&self) -> [SubCounts; 2] {
        [self.sub.counts(), SubCounts::default()]
    }
}

/// How long a joined frame waits for its partner, and the topics.
#[derive(Debug, Clone, Copy)]
pub struct JoinSpec<A: Message, B: Message> {
    pub a: Topic<A>,
    pub b: Topic<B>,
    pub timeout: Duration,
}

/// Two topics paired by frame id (`prop3d_bus::Join2`: bounded, never stalls, newest wins).
#[derive(Debug)]
pub struct Join<A: Message, B: Message> {
    a: Sub<A>,
    b: Sub<B>,
    join: RefCell<Join2<A, B>>,
}

impl<A: Message, B: Message> Inputs for Join<A, B> {
    type Spec = JoinSpec<A, B>;
    type Item = (Received<A>, Received<B>);

    fn open(bus: &Bus, spec: JoinSpec<A, B>) -> Result<Self, BusError> {
        Ok(Self {
            a: bus.subscriber(spec.a)?,
            b: bus.subscriber(spec.b)?,
            join: RefCell::new(Join2::new(
                prop3d_bus::qos::JOIN_MAX_PENDING,
                spec.timeout.as_nanos() as u64,
            )),
        })
    }
    fn listeners(&self) -> Vec<&prop3d_bus::Listener> {
        vec![self.a.listener(), self.b.listener()]
    }
    fn poll(&self) -> Result<Option<Self::Item>, BusError> {
        self.join.borrow_mut().poll(&self.a, &self.b)
    }
    fn frame((a, b): &Self::Item) -> FrameHeader {
        let mut f = *a.frame();
        f.merge_stamps(b.frame());
        f
    }
    fn received_ns((a, _): &Self::Item) -> u64 {
        a.received_ns
    }
    fn counts(&self) -> [SubCounts; 2] {
        [self.a.counts(), self.b.counts()]
    }
}

/// Which of two topics a stage reads, chosen at start: either alone (newest-wins) or both joined.
#[derive(Debug, Clone, Copy)]
pub enum EitherSpec<A: Message, B: Message> {
    First(Topic<A>),
    Second(Topic<B>),
    Both(JoinSpec<A, B>),
}

/// One frame of an [`Either`] input: one or both messages.
#[derive(Debug)]
pub struct EitherItem<A: Message, B: Message> {
    pub a: Option<Received<A>>,
    pub b: Option<Received<B>>,
}

/// The inputs of a stage whose topics depend on its mode (depth: stereo, LIDAR, or both). Built once
/// at start, so the variants' different sizes cost nothing.
#[derive(Debug)]
#[allow(clippy::large_enum_variant)]
pub enum Either<A: Message, B: Message> {
    First(One<A>),
    Second(One<B>),
    Both(Join<A, B>),
}

impl<A: Message, B: Message> Inputs for Either<A, B> {
    type Spec = EitherSpec<A, B>;
    type Item = EitherItem<A, B>;

    fn open(bus: &Bus, spec: EitherSpec<A, B>) -> Result<Self, BusError> {
        Ok(match spec {
            EitherSpec::First(t) => Self::First(One::open(bus, t)?),
            EitherSpec::Second(t) => Self::Second(One::open(bus, t)?),
            EitherSpec::Both(j) => Self::Both(Join::open(bus, j)?),
        })
    }
    fn listeners(&self) -> Vec<&prop3d_bus::Listener> {
        match self {
            Self::First(o) => o.listeners(),
            Self::Second(o) => o.listeners(),
            Self::Both(j) => j.listeners(),
        }
    }
    fn poll(&self) -> Result<Option<Self::Item>, BusError> {
        Ok(match self {
            Self::First(o) => o.poll()?.map(|a| EitherItem {
                a: Some(a),
                b: None,
            }),
            Self::Second(o) => o.poll()?.map(|b| EitherItem {
                a: None,
                b: Some(b),
            }),
            Self::Both(j) => j.poll()?.map(|(a, b)| EitherItem {
                a: Some(a),
                b: Some(b),
            }),
        })
    }
    fn frame(item: &Self::Item) -> FrameHeader {
        match (&item.a, &item.b) {
            (Some(a), Some(b)) => {
                let mut f = *a.frame();
                f.merge_stamps(b.frame());
                f
            }
            (Some(a), None) => *a.frame(),
            (None, Some(b)) => *b.frame(),
            (None, None) => FrameHeader::default(),
        }
    }
    fn received_ns(item: &Self::Item) -> u64 {
        item.a
            .as_ref()
            .map(|a| a.received_ns)
            .or(item.b.as_ref().map(|b| b.received_ns))
            .unwrap_or(0)
    }
    fn counts(&self) -> [SubCounts; 2] {
        match self {
            Self::First(o) => o.counts(),
            Self::Second(o) => [SubCounts::default(), o.counts()[0]],
            Self::Both(j) => j.counts(),
        }
    }
}

/// `prop3d stage <name>` / `prop3d-<name>`: reads the config file and the `[pipeline]` section, makes
/// the bus with the stage's prefix, builds the stage and runs it until SIGTERM / SIGINT.
pub fn run_node<P: FromConfig>(args: &StageArgs) -> anyhow::Result<()> {
    let file = args.config_file()?;
    let pipeline: PipelineSection = file.section("pipeline")?;
    let bus = Bus::with_prefix(&format!("prop3d-{}", P::NAME), &args.prefix())?;
    let setup = Setup {
        bus: &bus,
        file: &file,
        pipeline: &pipeline,
        config_path: args.config.as_deref(),
    };
    let stage = P::from_config(&setup)?;
    let options = RunOptions {
        instance: args.instance.as_deref(),
        max_age: pipeline.max_age_ms.map(Duration::from_millis),
    };
    run_with(&bus, stage, &options, || false)
}

/// How a stage runs, beyond its own config.
#[derive(Debug, Clone, Copy, Default)]
pub struct RunOptions<'a> {
    /// The instance name in telemetry and logs (the stage's name when None).
    pub instance: Option<&'a str>,
    /// `[pipeline] max_age_ms`: a frame older than this (from its capture) when the stage would start on
    /// it is dropped as skipped.
    pub max_age: Option<Duration>,
}

/// The one stage loop, on an existing bus. `stop()` is polled after every wake-up (tests use it).
pub fn run<P: Processor>(
    bus: &Bus,
    stage: P,
    instance: &str,
    stop: impl Fn() -> bool,
) -> anyhow::Result<()> {
    let options = RunOptions {
        instance: Some(instance),
        max_age: None,
    };
    run_with(bus, stage, &options, stop)
}

/// [`run`] with [`RunOptions`].
pub fn run_with<P: Processor>(
    bus: &Bus,
    mut stage: P,
    options: &RunOptions<'_>,
    stop: impl Fn() -> bool,
) -> anyhow::Result<()> {
    let instance = options.instance.unwrap_or(P::NAME);
    let max_age_ns = options.max_age.map(|d| d.as_nanos() as u64);
    prop3d_bus::install_signal_handlers();
    let inputs = P::Inputs::open(bus, stage.inputs())
        .with_context(|| format!("{}: opening the inputs", P::NAME))?;
    let mut publisher = bus
        .publisher(stage.output(), P::STAGE, stage.initial_len())
        .with_context(|| format!("{}: opening the output", P::NAME))?;
    let mut stats = StatsReporter::new(bus, P::STAGE, instance)?;
    let (mut rejected, mut stale) = (0u64, 0u64);
    let listeners = inputs.listeners();
    let describe = stage.describe();
    tracing::info!(stage = P::NAME, instance, "{} ready {describe}", P::NAME);
    // Every port exists: the first telemetry message is the stage's readiness (docs/wire.md).
    stats.maybe_publish(true);
    // A tick without data polls too: a join's timed-out frames are released and reported.
    let exit = wait_loop(&listeners, P::TICK, |_wake: Wake| {
        stage.tick();
        loop {
            let item = match inputs.poll() {
                Ok(Some(item)) => item,
                Ok(None) => break,
                Err(e) => {
                    tracing::error!(stage = P::NAME, "receive: {e}");
                    break;
                }
            };
            // What the receive dropped goes to the ledger before this frame's work.
            stats.flush_ledger();
            let t0 = now_ns();
            let frame = P::Inputs::frame(&item);
            'frame: {
                if let Some(max) = max_age_ns
                    && t0.saturating_sub(frame.sensor_ts_ns) > max
                {
                    // Too old to be worth the work: newest-wins by age, so a backlog cannot build
                    // latency.
                    stale += 1;
                    prop3d_bus::ledger::report_skipped(&frame);
                    if stale % WARN_EVERY == 1 {
                        tracing::info!(
                            stage = P::NAME,
                            stale,
                            frame = frame.frame_id,
                            age_ms = t0.saturating_sub(frame.sensor_ts_ns) / 1_000_000,
                            "skipped: older than [pipeline] max_age_ms"
                        );
                    }
                    break 'frame;
                }
                let len = match stage.prepare(&item) {
                    Ok(len) => len,
                    Err(e) => {
                        drop_frame::<P>(&frame, &e, &mut rejected);
                        break 'frame;
                    }
                };
                let mut header = <P::Output as Message>::Header::default();
                *<P::Output as Message>::frame_mut(&mut header) = frame;
                let received = P::Inputs::received_ns(&item);
                let sent = publisher.publish_in_place(len, header, received, |header, payload| {
                    stage.process(&item, Out { header, payload })
                });
                match sent {
                    Ok(_) => stats.record_busy(now_ns().saturating_sub(t0)),
                    Err(PublishError::Fill(e)) => drop_frame::<P>(&frame, &e, &mut rejected),
                    Err(PublishError::Bus(e)) => {
                        tracing::error!(
                            stage = P::NAME,
                            frame = frame.frame_id,
                            "publish failed: {e}"
                        );
                        drop_frame::<P>(&frame, &e, &mut rejected);
                    }
                }
            }
            drop(item);
            // After every frame, not only when the queue is empty: a stage slower than its input always
            // finds a newer frame, and must still report and stop in time.
            let [a, b] = inputs.counts();
            stats.update(
                &[a, b, stage.side_counts()],
                rejected,
                stale,
                publisher.sent(),
            );
            if prop3d_bus::shutdown_requested() {
                // wait_loop sees the signal before it waits again.
                return true;
            }
            if stop() {
                return false;
            }
        }
        let [a, b] = inputs.counts();
        stats.update(
            &[a, b, stage.side_counts()],
            rejected,
            stale,
            publisher.sent(),
        );
        !stop()
    })?;
    systemd::notify_stopping();
    stats.maybe_publish(true);
    let busy = stats.busy_summary();
    let summary = stage.summary();
    tracing::info!(
        stage = P::NAME,
        exit = ?exit,
        signal = exit == LoopExit::Signal,
        frames = publisher.sent(),
        rejected,
        stale,
        busy_p50_ms = format!("{:.1}", busy.p50_ms),
        busy_p99_ms = format!("{:.1}", busy.p99_ms),
        busy_max_ms = format!("{:.1}", busy.max_ms),
        "{} stopped {summary}",
        P::NAME
    );
    Ok(())
}

/// Drops one frame as rejected: counted, reported to the ledger, logged at most once per [`WARN_EVERY`].
fn drop_frame<P: Processor>(frame: &FrameHeader, why: &dyn Display, rejected: &mut u64) {
    *rejected += 1;
    prop3d_bus::ledger::report_rejected(frame);
    if *rejected % WARN_EVERY == 1 {
        tracing::warn!(
            stage = P::NAME,
            rejected = *rejected,
            frame = frame.frame_id,
            "dropped: {why}"
        );
    }
}
