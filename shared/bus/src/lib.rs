//! prop3d-bus: typed topics over iceoryx2 shared memory.
//!
//! - [`Topic`] constants name every service once (`prop3d/v1/<stage>/<output>`).
//! - [`Bus`] owns the iceoryx2 node of a process. Service names get an optional prefix (from
//!   [`Bus::with_prefix`] or the `PROP3D_BUS_PREFIX` environment variable), so tests and several pipelines
//!   on one machine never collide.
//! - [`Pub`] loans a slice of shared memory, lets the caller fill it in place, stamps the header, sends it
//!   and wakes subscribers through a companion event service.
//! - [`Sub`] receives, validates (a malformed message is dropped and counted, never trusted), drops
//!   duplicate frame ids, counts samples lost to buffer overflow (gaps in the publisher's `seq`) and keeps
//!   only the newest frame when it falls behind (older ones are counted as skipped).
//! - [`Join2`] pairs two topics by frame id with a timeout and a cap on pending frames.
//! - [`wait_loop`] blocks on a WaitSet (no busy polling) until data arrives, a tick passes, or SIGTERM /
//!   SIGINT asks the process to stop.
//!
//! All QoS settings are constants here: every process opens a service with the same settings, which
//! iceoryx2 requires.
//!
//! Depends on: prop3d-frames, iceoryx2, thiserror, tracing, libc.

use core::cell::Cell;
use core::fmt::Debug;
use core::marker::PhantomData;
use core::mem::MaybeUninit;
use core::time::Duration;

use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;
use iceoryx2::waitset::WaitSetRunResult;
use prop3d_frames::{
    ControlMsg, DepthFrame, DetectionSet, FrameHeader, GroundPlaneMsg, LedgerKind, LedgerMsg,
    LidarScan, Message, ProposalSet, StageId, StatsMsg, StereoFrame, now_ns,
};

mod join;
pub mod ledger;
pub use join::{Join2, Pair};

/// The iceoryx2 service flavour prop3d uses: inter-process.
pub type Svc = ipc::Service;

/// The listener of a topic's event service, which a wait loop blocks on.
pub type Listener = iceoryx2::port::listener::Listener<Svc>;

/// A named, typed topic.
#[derive(Debug)]
pub struct Topic<M: Message> {
    pub name: &'static str,
    _m: PhantomData<fn() -> M>,
}

impl<M: Message> Clone for Topic<M> {
    fn clone(&self) -> Self {
        *self
    }
}
impl<M: Message> Copy for Topic<M> {}

impl<M: Message> Topic<M> {
    pub const fn new(name: &'static str) -> Self {
        Self {
            name,
            _m: PhantomData,
        }
    }
}

/// Rectified stereo pairs from the source.
pub const STEREO: Topic<StereoFrame> = Topic::new("prop3d/v1/source/stereo");
/// LIDAR sweeps from the source.
pub const LIDAR: Topic<LidarScan> = Topic::new("prop3d/v1/source/lidar");
/// Disparity and point clouds from the depth stage.
pub const DEPTH: Topic<DepthFrame> = Topic::new("prop3d/v1/depth/frame");
/// The road plane from the ground stage.
pub const GROUND: Topic<GroundPlaneMsg> = Topic::new("prop3d/v1/ground/plane");
/// 3D box proposals from the proposal stage.
pub const PROPOSALS: Topic<ProposalSet> = Topic::new("prop3d/v1/proposals/boxes");
/// Scored detections from the scoring stage.
pub const DETECTIONS: Topic<DetectionSet> = Topic::new("prop3d/v1/scoring/detections");
/// Requests to the scoring stage (`prop3d swap scoring --model`).
pub const SCORING_CONTROL: Topic<ControlMsg> = Topic::new("prop3d/v1/scoring/control");
/// The scoring stage's answers to [`SCORING_CONTROL`] requests.
pub const SCORING_CONTROL_REPLY: Topic<ControlMsg> = Topic::new("prop3d/v1/scoring/control-reply");
/// Per-stage counters, about once a second from every stage.
pub const TELEMETRY: Topic<StatsMsg> = Topic::new("prop3d/v1/telemetry/stats");
/// Drop reports of every stage and the source's published runs, for the sink's ledger; the sink's
/// `Accounted` answers, for lockstep sources.
pub const LEDGER: Topic<LedgerMsg> = Topic::new("prop3d/v1/ledger/reports");

/// Environment variable holding the service-name prefix.
pub const PREFIX_ENV: &str = "PROP3D_BUS_PREFIX";

/// QoS shared by every process (iceoryx2 requires matching settings on open).
pub mod qos {
    /// Samples a subscriber queues; with safe overflow the oldest is overwritten (and counted as lost).
    pub const SUBSCRIBER_BUFFER: usize = 2;
    /// Samples a subscriber may hold at once (pending joins plus the one being processed).
    pub const SUBSCRIBER_BORROWED: usize = 4;
    /// Publishers per topic: two let a runtime swap run old and new stage side by side; telemetry has one
    /// per stage.
    pub const MAX_PUBLISHERS: usize = 4;
    pub const MAX_TELEMETRY_PUBLISHERS: usize = 16;
    /// Subscribers per topic.
    pub const MAX_SUBSCRIBERS: usize = 8;
    /// Nodes per service.
    pub const MAX_NODES: usize = 24;
    /// Loans a publisher holds at once.
    pub const PUBLISHER_LOANS: usize = 2;
    /// The ledger topic queues more (reports are small and must not be overwritten while the sink writes
    /// a frame) and keeps a history, so that a restarted sink gets the reports sent while it was down.
    pub const LEDGER_BUFFER: usize = 64;
    pub const LEDGER_HISTORY: usize = 32;
    /// Samples a [`crate::Join2`] holds per side: one fewer than a subscriber may borrow, so that the
    /// receive that makes room never fails (the stall of wire v1).
    pub const JOIN_MAX_PENDING: usize = SUBSCRIBER_BORROWED - 1;
}

/// Errors of the bus. Each names the topic.
#[derive(Debug, thiserror::Error)]
pub enum BusError {
    #[error("creating the iceoryx2 node `{node}`: {reason}")]
    Node { node: String, reason: String },
    #[error("topic `{topic}`: invalid service name: {reason}")]
    Name { topic: String, reason: String },
    #[error(
        "topic `{topic}`: cannot open or create the service ({reason}); a process built with another wire \
         version shows up here as incompatible types"
    )]
    Service { topic: String, reason: String },
    #[error("topic `{topic}`: cannot create the {port}: {reason}")]
    Port {
        topic: String,
        port: &'static str,
        reason: String,
    },
    #[error("topic `{topic}`: cannot loan {len} elements: {reason}")]
    Loan {
        topic: String,
        len: usize,
        reason: String,
    },
    #[error("topic `{topic}`: send failed: {reason}")]
    Send { topic: String, reason: String },
    #[error("topic `{topic}`: receive failed: {reason}")]
    Receive { topic: String, reason: String },
    #[error("topic `{topic}`: the message we built is malformed: {source}")]
    Malformed {
        topic: String,
        source: prop3d_frames::WireError,
    },
    #[error("wait set: {reason}")]
    Wait { reason: String },
}

/// The two services behind a topic (data and wake-up events) and the full service name.
type Ports<M> = (
    PubSubFactory<Svc, [<M as Message>::Elem], <M as Message>::Header>,
    iceoryx2::service::port_factory::event::PortFactory<Svc>,
    String,
);

/// Where iceoryx2 keeps its management files (service and node descriptions, event sockets): the
/// folder named by this variable, else [`SERVICE_IPC_DIR`] when it exists (an installed pipeline run by
/// systemd), else iceoryx2's default, `/tmp/iceoryx2`. Every process of a pipeline must use the same.
pub const IPC_DIR_ENV: &str = "PROP3D_IPC_DIR";

/// The systemd units' iceoryx2 folder, inside their `RuntimeDirectory=prop3d` (0750, the prop3d group):
/// not in `/tmp`, which `PrivateTmp=` gives every unit a copy of (they would not find each other), and
/// where no other local user can create or replace a file.
pub const SERVICE_IPC_DIR: &str = "/run/prop3d/iceoryx2";

/// The shared-memory name prefix (in `/dev/shm`) of a bus outside the default folder: iceoryx2 names its
/// segments by the prefix and the service, not by the folder, so two folders with the same prefix would
/// fight over the same `/dev/shm` names.
pub const IPC_SHM_PREFIX: &str = "iox2p3d_";

/// The iceoryx2 folder this process uses (see [`IPC_DIR_ENV`]); `None`: iceoryx2's default.
pub fn ipc_dir() -> Option<std::path::PathBuf> {
    if let Some(d) = std::env::var_os(IPC_DIR_ENV).filter(|d| !d.is_empty()) {
        return Some(d.into());
    }
    let service = std::path::Path::new(SERVICE_IPC_DIR);
    // Only a folder this user may use: another user's pipeline is not this one's business.
    let usable = std::ffi::CString::new(SERVICE_IPC_DIR).is_ok_and(|c| {
        // SAFETY: access only reads the NUL-terminated path.
        unsafe { libc::access(c.as_ptr(), libc::R_OK | libc::W_OK | libc::X_OK) == 0 }
    });
    (service.is_dir() && usable).then(|| service.to_path_buf())
}

/// The iceoryx2 config of every node: iceoryx2's defaults, with the root folder of [`ipc_dir`] (created
/// 0750 when missing) and, there, its own shared-memory prefix ([`IPC_SHM_PREFIX`]).
fn ipc_config() -> Result<iceoryx2::config::Config, String> {
    let mut config = iceoryx2::config::Config::global_config().clone();
    let Some(dir) = ipc_dir() else {
        return Ok(config);
    };
    use std::os::unix::fs::DirBuilderExt;
    match std::fs::DirBuilder::new().mode(0o750).create(&dir) {
        Ok(()) => {}
        Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {}
        Err(e) => return Err(format!("{IPC_DIR_ENV}: creating {}: {e}", dir.display())),
    }
    // iceoryx2 takes the root as a folder path with a trailing separator.
    let text = format!("{}/", dir.display().to_string().trim_end_matches('/'));
    let root = iceoryx2::prelude::Path::new(text.as_bytes())
        .map_err(|e| format!("{IPC_DIR_ENV}: {text:?} is not a usable path: {e:?}"))?;
    config.global.set_root_path(&root);
    config.global.prefix = FileName::new(IPC_SHM_PREFIX.as_bytes())
        .map_err(|e| format!("the shared-memory prefix {IPC_SHM_PREFIX:?}: {e:?}"))?;
    Ok(config)
}

/// One process's connection to the bus.
#[derive(Debug)]
pub struct Bus {
    node: Node<Svc>,
    prefix: String,
}

impl Bus {
    /// Creates the node, with the prefix from `PROP3D_BUS_PREFIX` (empty when unset).
    pub fn new(node_name: &str) -> Result<Self, BusError> {
        let prefix = std::env::var(PREFIX_ENV).unwrap_or_default();
        Self::with_prefix(node_name, &prefix)
    }

    /// Creates the node with an explicit service-name prefix.
    pub fn with_prefix(node_name: &str, prefix: &str) -> Result<Self, BusError> {
        let err = |reason: String| BusError::Node {
            node: node_name.to_string(),
            reason,
        };
        let name = NodeName::new(node_name).map_err(|e| err(format!("{e:?}")))?;
        let config = ipc_config().map_err(err)?;
        let node = NodeBuilder::new()
            .name(&name)
            .config(&config)
            // prop3d handles SIGTERM/SIGINT itself (see `install_signal_handlers`): iceoryx2's handler
            // consumes the signal on the first query, which loses it when two places ask.
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<Svc>()
            .map_err(|e| err(format!("{e:?}")))?;
        install_signal_handlers();
        Ok(Self {
            node,
            prefix: prefix.to_string(),
        })
    }

    /// The full service name of a topic.
    pub fn service_name<M: Message>(&self, topic: Topic<M>) -> String {
        format!("{}{}", self.prefix, topic.name)
    }

    /// The prefix this bus applies.
    pub fn prefix(&self) -> &str {
        &self.prefix
    }

    /// The iceoryx2 node, for tools that need it directly.
    pub fn node(&self) -> &Node<Svc> {
        &self.node
    }

    fn open<M: Message>(&self, topic: Topic<M>) -> Result<Ports<M>, BusError> {
        let full = self.service_name(topic);
        let name = ServiceName::new(&full).map_err(|e| BusError::Name {
            topic: full.clone(),
            reason: format!("{e:?}"),
        })?;
        let many = topic.name == TELEMETRY.name || topic.name == LEDGER.name;
        let max_publishers = if many {
            qos::MAX_TELEMETRY_PUBLISHERS
        } else {
            qos::MAX_PUBLISHERS
        };
        let (history, buffer) = if topic.name == LEDGER.name {
            (qos::LEDGER_HISTORY, qos::LEDGER_BUFFER)
        } else {
            (0, qos::SUBSCRIBER_BUFFER)
        };
        let service = self
            .node
            .service_builder(&name)
            .publish_subscribe::<[M::Elem]>()
            .user_header::<M::Header>()
            .enable_safe_overflow(true)
            .history_size(history)
            .subscriber_max_buffer_size(buffer)
            .subscriber_max_borrowed_samples(qos::SUBSCRIBER_BORROWED)
            .max_publishers(max_publishers)
            .max_subscribers(qos::MAX_SUBSCRIBERS)
            .max_nodes(qos::MAX_NODES)
            .open_or_create()
            .map_err(|e| BusError::Service {
                topic: full.clone(),
                reason: format!("{e:?}"),
            })?;
        let event_name =
            ServiceName::new(&format!("{full}/event")).map_err(|e| BusError::Name {
                topic: full.clone(),
                reason: format!("{e:?}"),
            })?;
        let event = self
            .node
            .service_builder(&event_name)
            .event()
            .max_notifiers(qos::MAX_TELEMETRY_PUBLISHERS)
            .max_listeners(qos::MAX_SUBSCRIBERS)
            .max_nodes(qos::MAX_NODES)
            .open_or_create()
            .map_err(|e| BusError::Service {
                topic: format!("{full}/event"),
                reason: format!("{e:?}"),
            })?;
        Ok((service, event, full))
    }

    /// A publisher on `topic` for stage `stage`, pre-sized for `initial_max_len` elements (the shared
    /// memory grows by powers of two if a larger message comes).
    pub fn publisher<M: Message>(
        &self,
        topic: Topic<M>,
        stage: StageId,
        initial_max_len: usize,
    ) -> Result<Pub<M>, BusError> {
        let (service, event, full) = self.open(topic)?;
        let port_err = |port: &'static str, reason: String| BusError::Port {
            topic: full.clone(),
            port,
            reason,
        };
        let publisher = service
            .publisher_builder()
            .initial_max_slice_len(initial_max_len.max(1))
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .max_loaned_samples(qos::PUBLISHER_LOANS)
            .create()
            .map_err(|e| port_err("publisher", format!("{e:?}")))?;
        let notifier = event
            .notifier_builder()
            .create()
            .map_err(|e| port_err("notifier", format!("{e:?}")))?;
        Ok(Pub {
            publisher,
            notifier,
            topic: full,
            stage,
            seq: 0,
            traced: is_frame_topic(topic.name).then_some(topic.name),
        })
    }

    /// A subscriber on `topic`.
    pub fn subscriber<M: Message>(&self, topic: Topic<M>) -> Result<Sub<M>, BusError> {
        let (service, event, full) = self.open(topic)?;
        let port_err = |port: &'static str, reason: String| BusError::Port {
            topic: full.clone(),
            port,
            reason,
        };
        let subscriber = service
            .subscriber_builder()
            .create()
            .map_err(|e| port_err("subscriber", format!("{e:?}")))?;
        let listener = event
            .listener_builder()
            .create()
            .map_err(|e| port_err("listener", format!("{e:?}")))?;
        Ok(Sub {
            subscriber,
            listener,
            topic: full,
            counts: Counts::default(),
            last_seq: Cell::new([SeqSlot::EMPTY; SEQ_SLOTS]),
            last_frame: Cell::new(None),
            seen: Cell::new(0),
            accept_late: false,
            // Telemetry and the ledger have one publisher per stage, each with its own ids: no frame-id
            // ordering.
            dedupe: topic.name != TELEMETRY.name && topic.name != LEDGER.name,
        })
    }

    /// The topic's service if it exists, opened but never created (tools that inspect a running
    /// pipeline must not leave services behind): its publishers and subscribers now. An error when it
    /// exists with other types (a process of another wire version made it).
    pub fn probe<M: Message>(&self, topic: Topic<M>) -> Result<Option<TopicInfo>, BusError> {
        let full = self.service_name(topic);
        let name = ServiceName::new(&full).map_err(|e| BusError::Name {
            topic: full.clone(),
            reason: format!("{e:?}"),
        })?;
        let exists = Svc::does_exist(
            &name,
            self.node.config(),
            MessagingPattern::PublishSubscribe,
        )
        .map_err(|e| BusError::Service {
            topic: full.clone(),
            reason: format!("{e:?}"),
        })?;
        if !exists {
            return Ok(None);
        }
        let service = self
            .node
            .service_builder(&name)
            .publish_subscribe::<[M::Elem]>()
            .user_header::<M::Header>()
            .open()
            .map_err(|e| BusError::Service {
                topic: full.clone(),
                reason: format!("{e:?}"),
            })?;
        let (d, s) = (service.dynamic_config(), service.static_config());
        Ok(Some(TopicInfo {
            publishers: d.number_of_publishers(),
            subscribers: d.number_of_subscribers(),
            history: s.history_size(),
            buffer: s.subscriber_max_buffer_size(),
        }))
    }

    /// Removes the shared-memory resources of processes that died without cleaning up (kill -9).
    /// Returns how many dead nodes were cleaned up.
    pub fn cleanup_dead_nodes(&self) -> usize {
        let state = self.node.try_cleanup_dead_nodes();
        state.cleanups as usize
    }
}

/// A topic of a running pipeline, as [`Bus::probe`] finds it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TopicInfo {
    pub publishers: usize,
    pub subscribers: usize,
    /// Messages a new subscriber gets from before it subscribed.
    pub history: usize,
    /// Messages a subscriber's buffer holds (newest wins beyond).
    pub buffer: usize,
}

/// Why [`Pub::publish`] did not send.
#[derive(Debug, thiserror::Error)]
pub enum PublishError<E> {
    #[error(transparent)]
    Bus(#[from] BusError),
    /// The fill callback failed; nothing was sent.
    #[error("filling the message failed: {0}")]
    Fill(E),
}

/// A typed publisher.
#[derive(Debug)]
pub struct Pub<M: Message> {
    publisher: Publisher<Svc, [M::Elem], M::Header>,
    notifier: Notifier<Svc>,
    topic: String,
    stage: StageId,
    seq: u64,
    /// The topic's name when its messages are frames (not telemetry, the ledger or control): each one
    /// published is a slice in the trace (`prop3d run --trace`).
    traced: Option<&'static str>,
}

/// Whether messages on `name` are frames of the pipeline (what a trace shows as a stage's slice).
fn is_frame_topic(name: &str) -> bool {
    ![
        TELEMETRY.name,
        LEDGER.name,
        SCORING_CONTROL.name,
        SCORING_CONTROL_REPLY.name,
    ]
    .contains(&name)
}

impl<M: Message> Pub<M> {
    /// Loans `len` elements of shared memory, sets the header to `header`, lets `fill` write the payload
    /// in place (it must initialise every element and may adjust the header), stamps the header with this
    /// stage's `received_ns` and the publish time, validates and sends. Returns the number of subscribers
    /// reached.
    ///
    /// No copy of the payload is made: `fill` writes into the memory subscribers read.
    pub fn publish<E>(
        &mut self,
        len: usize,
        header: M::Header,
        received_ns: u64,
        fill: impl FnOnce(&mut M::Header, &mut [MaybeUninit<M::Elem>]) -> Result<(), E>,
    ) -> Result<usize, PublishError<E>> {
        let mut sample = self
            .publisher
            .loan_slice_uninit(len)
            .map_err(|e| BusError::Loan {
                topic: self.topic.clone(),
                len,
                reason: format!("{e:?}"),
            })?;
        let mut header = header;
        fill(&mut header, sample.payload_mut()).map_err(PublishError::Fill)?;
        *sample.user_header_mut() = header;
        // SAFETY: the `fill` contract is to initialise every element of the loaned slice; all element
        // types are plain `Copy` data for which any bit pattern the caller wrote is a valid value.
        let mut sample = unsafe { sample.assume_init() };
        let frame = M::frame_mut(sample.user_header_mut());
        frame.seq = self.seq;
        let published_ns = now_ns();
        frame.push_stamp(self.stage, received_ns, published_ns);
        let (frame_id, source_seq) = (frame.frame_id, frame.source_seq);
        M::validate(sample.user_header(), sample.payload()).map_err(|source| {
            BusError::Malformed {
                topic: self.topic.clone(),
                source,
            }
        })?;
        let reached = sample.send().map_err(|e| BusError::Send {
            topic: self.topic.clone(),
            reason: format!("{e:?}"),
        })?;
        self.seq += 1;
        if let Some(name) = self.traced {
            prop3d_telemetry::trace::frame(
                self.stage as u32,
                name,
                frame_id,
                source_seq,
                received_ns,
                published_ns,
            );
        }
        // A failed wake-up only delays the subscriber to its next tick; the sample is already delivered.
        if let Err(e) = self.notifier.notify() {
            tracing::debug!(topic = %self.topic, "notify failed: {e:?}");
        }
        Ok(reached)
    }

    /// As [`Pub::publish`], with the loaned memory viewed as initialised elements, so that a stage can
    /// hand it to code that takes `&mut [Elem]` (SGM's disparity output, the point projections, NMS's
    /// result) and write its output in place. `fill` need not write every element; what it leaves holds
    /// whatever an earlier sample left there (readers use only what the header describes).
    pub fn publish_in_place<E>(
        &mut self,
        len: usize,
        header: M::Header,
        received_ns: u64,
        fill: impl FnOnce(&mut M::Header, &mut [M::Elem]) -> Result<(), E>,
    ) -> Result<usize, PublishError<E>> {
        self.publish(len, header, received_ns, |h, dst| {
            // SAFETY: the loan is shared memory that iceoryx2 created zero-filled (a POSIX shared-memory
            // file, extended with ftruncate) and that only prop3d writers, which write `M::Elem` values,
            // have written since: every byte is initialised. `M::Elem: Pod`, so any bytes are a valid
            // value, and `MaybeUninit<T>` has the layout of `T`.
            let init: &mut [M::Elem] =
                unsafe { core::slice::from_raw_parts_mut(dst.as_mut_ptr().cast(), dst.len()) };
            fill(h, init)
        })
    }

    /// Publishes a copy of `payload` (for small messages: planes, telemetry).
    pub fn publish_copy(
        &mut self,
        header: M::Header,
        received_ns: u64,
        payload: &[M::Elem],
    ) -> Result<usize, BusError> {
        self.publish(payload.len(), header, received_ns, |_, dst| {
            for (d, s) in dst.iter_mut().zip(payload) {
                d.write(*s);
            }
            Ok::<(), core::convert::Infallible>(())
        })
        .map_err(|e| match e {
            PublishError::Bus(b) => b,
            PublishError::Fill(never) => match never {},
        })
    }

    /// Sends `header` and `payload` exactly as given, without stamping or validating: a deliberately
    /// buggy publisher, for tests of subscriber-side validation. Never use it in a stage.
    #[doc(hidden)]
    pub fn publish_unvalidated(
        &mut self,
        header: M::Header,
        payload: &[M::Elem],
    ) -> Result<(), BusError> {
        let sample = self
            .publisher
            .loan_slice_uninit(payload.len())
            .map_err(|e| BusError::Loan {
                topic: self.topic.clone(),
                len: payload.len(),
                reason: format!("{e:?}"),
            })?;
        let mut sample = sample.write_from_slice(payload);
        *sample.user_header_mut() = header;
        sample.send().map_err(|e| BusError::Send {
            topic: self.topic.clone(),
            reason: format!("{e:?}"),
        })?;
        let _ = self.notifier.notify();
        Ok(())
    }

    /// Messages sent so far.
    pub fn sent(&self) -> u64 {
        self.seq
    }

    /// The full service name.
    pub fn topic(&self) -> &str {
        &self.topic
    }
}

/// Counters of one subscriber.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SubCounts {
    /// Valid, new messages handed to the caller.
    pub accepted: u64,
    /// Received but superseded by a newer frame before processing.
    pub skipped: u64,
    /// Never received: overwritten in the buffer (seq gaps).
    pub lost: u64,
    /// Malformed messages dropped.
    pub rejected: u64,
    /// Frame ids already seen, dropped.
    pub duplicates: u64,
}

#[derive(Debug, Default)]
struct Counts {
    accepted: Cell<u64>,
    skipped: Cell<u64>,
    lost: Cell<u64>,
    rejected: Cell<u64>,
    duplicates: Cell<u64>,
}

fn bump(c: &Cell<u64>, by: u64) {
    c.set(c.get() + by);
}

const SEQ_SLOTS: usize = 4;

/// Rate limit for warnings about dropped messages: at most one per this many.
pub const WARN_EVERY: u64 = 100;

/// The last sample seen from one publisher.
#[derive(Debug, Clone, Copy)]
struct SeqSlot {
    /// Hash of the publisher id.
    publisher: u64,
    /// Its topic sequence number (`u64::MAX`: empty).
    seq: u64,
    source_seq: u64,
}

impl SeqSlot {
    const EMPTY: Self = Self {
        publisher: 0,
        seq: u64::MAX,
        source_seq: 0,
    };
}

/// A typed subscriber. Its methods take `&self` so a [`wait_loop`] can hold its listener meanwhile.
#[derive(Debug)]
pub struct Sub<M: Message> {
    subscriber: Subscriber<Svc, [M::Elem], M::Header>,
    listener: Listener,
    topic: String,
    counts: Counts,
    /// The last sample per recent publisher, to count gaps.
    last_seq: Cell<[SeqSlot; SEQ_SLOTS]>,
    /// Newest frame id handed out.
    last_frame: Cell<Option<u64>>,
    /// Which of the 64 frame ids up to `last_frame` were handed out (bit `i`: `last_frame - i`).
    seen: Cell<u64>,
    /// Hand out a frame older than the newest if it was not handed out yet (the sink), instead of
    /// dropping it as late.
    accept_late: bool,
    /// Drop frame ids not newer than the last one handed out.
    dedupe: bool,
}

/// A received, validated message, read in place from shared memory.
pub struct Received<M: Message> {
    sample: Sample<Svc, [M::Elem], M::Header>,
    /// When this process took it (CLOCK_MONOTONIC ns).
    pub received_ns: u64,
}

impl<M: Message> Debug for Received<M> {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("Received")
            .field("header", self.header())
            .field("len", &self.payload().len())
            .finish()
    }
}

impl<M: Message> Received<M> {
    pub fn header(&self) -> &M::Header {
        self.sample.user_header()
    }
    pub fn frame(&self) -> &FrameHeader {
        M::frame(self.sample.user_header())
    }
    /// The payload the header describes (for [`Message::LOAN_AT_MAX`] types the loan may be longer).
    pub fn payload(&self) -> &[M::Elem] {
        M::used(self.sample.user_header(), self.sample.payload())
    }
}

fn publisher_key(id: u128) -> u64 {
    (id as u64) ^ ((id >> 64) as u64)
}

impl<M: Message> Sub<M> {
    /// The listener the wait loop blocks on.
    pub fn listener(&self) -> &Listener {
        &self.listener
    }

    /// The full service name.
    pub fn topic(&self) -> &str {
        &self.topic
    }

    /// Counters so far.
    pub fn counts(&self) -> SubCounts {
        SubCounts {
            accepted: self.counts.accepted.get(),
            skipped: self.counts.skipped.get(),
            lost: self.counts.lost.get(),
            rejected: self.counts.rejected.get(),
            duplicates: self.counts.duplicates.get(),
        }
    }

    /// Drops an accepted message by policy: counted as skipped here and reported to the sink's ledger.
    pub fn skip(&self, r: Received<M>) {
        bump(&self.counts.skipped, 1);
        ledger::report_skipped(r.frame());
    }

    /// Drops an accepted message as bad input (the stage could not process it): reported to the ledger.
    /// The caller counts it in its own `rejected`.
    pub fn reject(&self, frame: &FrameHeader) {
        ledger::report_rejected(frame);
    }

    fn track_seq(&self, publisher: u64, frame: &FrameHeader) {
        let mut slots = self.last_seq.get();
        let slot = slots
            .iter()
            .position(|s| s.publisher == publisher && s.seq != u64::MAX);
        match slot {
            Some(i) => {
                let last = slots[i];
                if frame.seq > last.seq + 1 {
                    bump(&self.counts.lost, frame.seq - last.seq - 1);
                    // Overwritten in our buffer while we were busy: newest-wins by design in a stage
                    // (the sink's reporter discards this, since there it is a loss). Every source frame
                    // between the two we saw from this publisher went that way, or was dropped upstream
                    // (reported there; a rejection outranks a skip at the sink).
                    if self.dedupe && frame.source_seq > last.source_seq + 1 {
                        ledger::report_run(
                            last.source_seq + 1,
                            frame.source_seq,
                            LedgerKind::Skipped,
                        );
                    }
                }
                slots[i].seq = frame.seq;
                slots[i].source_seq = frame.source_seq;
            }
            None => {
                // A publisher we have not seen (start, restart or swap): its first sample starts the
                // count. Evict the oldest slot.
                slots.rotate_right(1);
                slots[0] = SeqSlot {
                    publisher,
                    seq: frame.seq,
                    source_seq: frame.source_seq,
                };
            }
        }
        self.last_seq.set(slots);
    }

    /// Whether a frame is new to this subscriber (and notes it). An id already handed out is a duplicate
    /// (the same frame from two processes of a stage side by side during a swap). An older id not handed
    /// out yet is late: a stage works newest-first, so it drops it as skipped (the ledger hears of it; if
    /// the other process delivered the frame, delivered outranks skipped there); the sink takes it.
    fn admit(&self, frame: &FrameHeader) -> bool {
        let id = frame.frame_id;
        match self.last_frame.get() {
            Some(last) if id <= last => {
                let back = last - id;
                let seen = back < 64 && self.seen.get() & (1 << back) != 0;
                if seen {
                    bump(&self.counts.duplicates, 1);
                    tracing::debug!(topic = %self.topic, frame = id, "dropped a duplicate");
                    return false;
                }
                if !self.accept_late {
                    bump(&self.counts.skipped, 1);
                    ledger::report_skipped(frame);
                    tracing::debug!(topic = %self.topic, frame = id, "dropped a late frame");
                    return false;
                }
                if back < 64 {
                    self.seen.set(self.seen.get() | (1 << back));
                }
                true
            }
            last => {
                let shift = last.map_or(64, |last| id - last);
                let kept = if shift >= 64 {
                    0
                } else {
                    self.seen.get() << shift
                };
                self.seen.set(kept | 1);
                self.last_frame.set(Some(id));
                true
            }
        }
    }

    /// Receives the next valid, new message, or `None` when the queue is empty. Malformed messages are
    /// dropped (logged, counted); duplicate or older frame ids are dropped (counted).
    pub fn receive(&self) -> Result<Option<Received<M>>, BusError> {
        loop {
            let sample = self.subscriber.receive().map_err(|e| BusError::Receive {
                topic: self.topic.clone(),
                reason: format!("{e:?}"),
            })?;
            let Some(sample) = sample else {
                return Ok(None);
            };
            let received_ns = now_ns();
            if let Err(e) = M::validate(sample.user_header(), sample.payload()) {
                bump(&self.counts.rejected, 1);
                let frame = M::frame(sample.user_header());
                // Attribute it to its source frame when at least the frame header is sound.
                if self.dedupe && frame.validate(M::NAME).is_ok() {
                    ledger::report_rejected(frame);
                }
                let n = self.counts.rejected.get();
                if n % WARN_EVERY == 1 {
                    tracing::warn!(topic = %self.topic, rejected = n, "dropped a malformed message: {e}");
                }
                continue;
            }
            let frame = *M::frame(sample.user_header());
            self.track_seq(
                publisher_key(sample.header().publisher_id().value()),
                &frame,
            );
            if self.dedupe && !self.admit(&frame) {
                continue;
            }
            bump(&self.counts.accepted, 1);
            return Ok(Some(Received {
                sample,
                received_ns,
            }));
        }
    }

    /// Hands out frames that arrive after a newer one if they were not handed out yet (the sink, which
    /// delivers whatever reaches it), instead of dropping them as late.
    pub fn accept_late_frames(&mut self) {
        self.accept_late = true;
    }

    /// Drains the queue and returns only the newest message; the older ones count as skipped.
    pub fn receive_newest(&self) -> Result<Option<Received<M>>, BusError> {
        let mut newest = None;
        while let Some(r) = self.receive()? {
            if let Some(old) = newest.replace(r) {
                self.skip(old);
            }
        }
        Ok(newest)
    }

    /// Drains pending wake-up events of the listener (call after a wait).
    pub fn drain_events(&self) {
        let _ = self.listener.try_wait(|_| {});
    }
}

/// Why [`wait_loop`] returned.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LoopExit {
    /// SIGTERM or SIGINT.
    Signal,
    /// The callback asked to stop.
    Stopped,
}

/// What woke the loop.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Wake {
    /// At least one listener fired.
    Data,
    /// The tick passed with no data.
    Tick,
}

/// Blocks on a WaitSet over `listeners` and calls `on_wake` after each wake-up (data or a `tick` timeout),
/// until `on_wake` returns `false` or a termination signal arrives. Listener events are drained before
/// `on_wake` runs, so the callback should receive everything available.
pub fn wait_loop(
    listeners: &[&Listener],
    tick: Duration,
    mut on_wake: impl FnMut(Wake) -> bool,
) -> Result<LoopExit, BusError> {
    install_signal_handlers();
    let waitset = WaitSetBuilder::new()
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<Svc>()
        .map_err(|e| BusError::Wait {
            reason: format!("{e:?}"),
        })?;
    let mut guards = Vec::with_capacity(listeners.len());
    for l in listeners {
        guards.push(
            waitset
                .attach_notification(*l)
                .map_err(|e| BusError::Wait {
                    reason: format!("{e:?}"),
                })?,
        );
    }
    loop {
        if shutdown_requested() {
            return Ok(LoopExit::Signal);
        }
        let mut fired = false;
        let result = if listeners.is_empty() {
            sleep_unless_shutdown(tick);
            WaitSetRunResult::AllEventsHandled
        } else {
            waitset
                .wait_and_process_once_with_timeout(
                    |_id| {
                        fired = true;
                        CallbackProgression::Continue
                    },
                    tick,
                )
                .map_err(|e| BusError::Wait {
                    reason: format!("{e:?}"),
                })?
        };
        // An interrupted wait (EINTR) is only a signal if it was SIGTERM/SIGINT.
        let _ = result;
        if shutdown_requested() {
            return Ok(LoopExit::Signal);
        }
        for l in listeners {
            let _ = l.try_wait(|_| {});
        }
        if !on_wake(if fired { Wake::Data } else { Wake::Tick }) {
            return Ok(LoopExit::Stopped);
        }
    }
}

static SHUTDOWN: core::sync::atomic::AtomicBool = core::sync::atomic::AtomicBool::new(false);
static RELOAD: core::sync::atomic::AtomicBool = core::sync::atomic::AtomicBool::new(false);
static HANDLERS: std::sync::Once = std::sync::Once::new();

extern "C" fn on_hangup(_signal: libc::c_int) {
    RELOAD.store(true, core::sync::atomic::Ordering::SeqCst);
}

extern "C" fn on_terminate(_signal: libc::c_int) {
    // Only an atomic store: async-signal-safe.
    SHUTDOWN.store(true, core::sync::atomic::Ordering::SeqCst);
}

/// Installs the SIGTERM/SIGINT handlers that set the shutdown flag, and the SIGHUP handler that asks
/// for a configuration reload (idempotent). Blocking waits are interrupted (no `SA_RESTART`), so a stage
/// reacts within one tick at worst. A stage that does not reload ignores SIGHUP instead of dying of it.
pub fn install_signal_handlers() {
    HANDLERS.call_once(|| {
        // SAFETY: as below; the SIGHUP handler only stores to an atomic.
        unsafe {
            let mut action: libc::sigaction = core::mem::zeroed();
            action.sa_sigaction = on_hangup as *const () as usize;
            libc::sigemptyset(&mut action.sa_mask);
            action.sa_flags = 0;
            libc::sigaction(libc::SIGHUP, &action, core::ptr::null_mut());
        }
        for sig in [libc::SIGTERM, libc::SIGINT] {
            // SAFETY: a zeroed sigaction with a valid handler and an empty mask is a valid argument;
            // the handler only stores to an atomic.
            unsafe {
                let mut action: libc::sigaction = core::mem::zeroed();
                action.sa_sigaction = on_terminate as *const () as usize;
                libc::sigemptyset(&mut action.sa_mask);
                action.sa_flags = 0;
                libc::sigaction(sig, &action, core::ptr::null_mut());
            }
        }
    });
}

/// Whether SIGTERM or SIGINT has been received (or [`request_shutdown`] called). Does not consume it.
pub fn shutdown_requested() -> bool {
    SHUTDOWN.load(core::sync::atomic::Ordering::SeqCst)
}

/// Whether SIGHUP arrived since the last call (consumes it): the stage should re-read its config.
pub fn take_reload_request() -> bool {
    RELOAD.swap(false, core::sync::atomic::Ordering::SeqCst)
}

/// Asks every loop of this process to stop, as SIGTERM would.
pub fn request_shutdown() {
    SHUTDOWN.store(true, core::sync::atomic::Ordering::SeqCst);
}

/// Sleeps for `d`, waking early (within 20 ms) on shutdown. Returns `false` when shutdown was requested.
pub fn sleep_unless_shutdown(d: Duration) -> bool {
    let end = std::time::Instant::now() + d;
    loop {
        if shutdown_requested() {
            return false;
        }
        let now = std::time::Instant::now();
        if now >= end {
            return true;
        }
        std::thread::sleep((end - now).min(Duration::from_millis(20)));
    }
}
