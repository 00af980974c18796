//! Telemetry and drop reports of one process: the policy of what a stage publishes about itself, on top
//! of the bus's transport.

use core::mem::MaybeUninit;

use prop3d_bus::{Bus, BusError, LEDGER, Pub, PublishError, SubCounts, TELEMETRY, ledger};
use prop3d_frames::{
    FrameHeader, LedgerEntry, LedgerHeader, LedgerKind, LedgerMsg, MAX_LEDGER_ENTRIES, StageId,
    StageStats, StatsMsg, now_ns,
};
use prop3d_telemetry::{LatencyRecorder, Summary};

/// Busy times kept for the percentiles of the stop line (a ring: the latest this many frames).
pub const BUSY_WINDOW: usize = 4096;

/// Publishes a stage's [`StageStats`] on the telemetry topic about once a second, and at every call the
/// drop reports its process accumulated (see [`prop3d_bus::ledger`]) on the ledger topic. It is also the
/// stage's one busy-time recorder: the totals and maximum in the telemetry, the percentiles of the stop
/// line.
#[derive(Debug)]
pub struct StatsReporter {
    publisher: Pub<StatsMsg>,
    ledger: Pub<LedgerMsg>,
    stats: StageStats,
    busy: LatencyRecorder,
    last_ns: u64,
    period_ns: u64,
    /// The first message went out (and with it READY=1 to systemd).
    ready: bool,
}

impl StatsReporter {
    pub fn new(bus: &Bus, stage: StageId, instance: &str) -> Result<Self, BusError> {
        let publisher = bus.publisher(TELEMETRY, stage, 1)?;
        let ledger = bus.publisher(LEDGER, stage, MAX_LEDGER_ENTRIES as usize)?;
        if stage == StageId::Sink {
            // The sink's own drops are losses: never report them.
            ledger::discard();
        }
        let mut stats = StageStats {
            stage: stage as u32,
            pid: std::process::id(),
            started_ns: now_ns(),
            ..StageStats::default()
        };
        stats.set_instance_name(instance);
        Ok(Self {
            publisher,
            ledger,
            stats,
            busy: LatencyRecorder::new(BUSY_WINDOW),
            last_ns: 0,
            period_ns: 1_000_000_000,
            ready: false,
        })
    }

    /// Sends the drop reports that accumulated in this process (none for the sink).
    pub fn flush_ledger(&mut self) {
        let stage = self.stats.stage;
        if stage == StageId::Sink as u32 {
            ledger::discard();
            return;
        }
        loop {
            let n = ledger::pending().min(MAX_LEDGER_ENTRIES as usize);
            if n == 0 {
                return;
            }
            let now = now_ns();
            let header = LedgerHeader {
                frame: FrameHeader::new(now, now),
                stage,
                count: n as u32,
            };
            let result =
                self.ledger
                    .publish(n, header, now, |h, dst: &mut [MaybeUninit<LedgerEntry>]| {
                        let mut buf = [LedgerEntry::default(); 64];
                        let mut filled = 0;
                        while filled < n {
                            let k = ledger::take(&mut buf[..(n - filled).min(64)]);
                            if k == 0 {
                                break;
                            }
                            for (d, e) in dst[filled..filled + k].iter_mut().zip(&buf[..k]) {
                                d.write(LedgerEntry { stage, ..*e });
                            }
                            filled += k;
                        }
                        // Only this reporter takes from the log, so `filled == n`; stay sound regardless.
                        for d in &mut dst[filled..] {
                            d.write(LedgerEntry {
                                kind: LedgerKind::Skipped as u32,
                                stage,
                                ..LedgerEntry::default()
                            });
                        }
                        h.count = n as u32;
                        Ok::<(), core::convert::Infallible>(())
                    });
            if let Err(PublishError::Bus(e)) = result {
                tracing::warn!("ledger report not sent: {e}");
                return;
            }
        }
    }

    /// Sends one ledger message as given (the source's published runs and end of stream; the sink's
    /// answers).
    pub fn send_ledger(&mut self, entries: &[LedgerEntry], flags: u32) {
        let now = now_ns();
        let mut frame = FrameHeader::new(now, now);
        frame.flags = flags;
        let header = LedgerHeader {
            frame,
            stage: self.stats.stage,
            count: entries.len() as u32,
        };
        if let Err(e) = self.ledger.publish_copy(header, now, entries) {
            tracing::warn!("ledger report not sent: {e}");
        }
    }

    /// The counters, to update in place.
    pub fn stats_mut(&mut self) -> &mut StageStats {
        &mut self.stats
    }

    pub fn stats(&self) -> &StageStats {
        &self.stats
    }

    /// Records one processed frame's busy time (no allocation).
    pub fn record_busy(&mut self, ns: u64) {
        self.stats.busy_ns_total += ns;
        self.stats.busy_ns_max = self.stats.busy_ns_max.max(ns);
        self.busy.record(ns);
    }

    /// p50 / p99 / max of the latest [`BUSY_WINDOW`] busy times (allocates: for the stop line).
    pub fn busy_summary(&self) -> Summary {
        self.busy.summary()
    }

    /// Copies a subscriber's counters in (the sum over the stage's inputs).
    ///
    /// A processing stage takes the newest frame when it falls behind, so samples overwritten in its
    /// input buffer meanwhile are skipped by design and reported as skipped. Only the sink, which never
    /// skips, reports overwritten samples as lost.
    ///
    /// `rejected` becomes the subscribers' malformed-message count; [`Self::update`] adds the frames
    /// the stage dropped itself.
    pub fn absorb(&mut self, counts: &[SubCounts]) {
        let sink = self.stats.stage == StageId::Sink as u32;
        let s = &mut self.stats;
        s.frames_in = counts.iter().map(|c| c.accepted).sum();
        let overflowed: u64 = counts.iter().map(|c| c.lost).sum();
        s.skipped =
            counts.iter().map(|c| c.skipped).sum::<u64>() + if sink { 0 } else { overflowed };
        s.lost = if sink { overflowed } else { 0 };
        s.duplicates = counts.iter().map(|c| c.duplicates).sum();
        let rejected: u64 = counts.iter().map(|c| c.rejected).sum();
        s.rejected = rejected;
    }

    /// A processing stage's bookkeeping after each wake-up: its subscribers' counters, the frames it
    /// dropped itself (`rejected` = malformed messages seen by the subscribers + `stage_rejected`;
    /// `skipped` += `stage_skipped`, frames too old to start on), the messages it published; then
    /// publishes if a period has passed.
    pub fn update(
        &mut self,
        counts: &[SubCounts],
        stage_rejected: u64,
        stage_skipped: u64,
        frames_out: u64,
    ) {
        self.absorb(counts);
        self.stats.rejected += stage_rejected;
        self.stats.skipped += stage_skipped;
        self.stats.frames_out = frames_out;
        self.maybe_publish(false);
    }

    /// Sends pending drop reports, and the counters if a period has passed (or `force`).
    pub fn maybe_publish(&mut self, force: bool) {
        self.flush_ledger();
        let now = now_ns();
        if !force && now.saturating_sub(self.last_ns) < self.period_ns {
            return;
        }
        self.last_ns = now;
        self.stats.updated_ns = now;
        let header = prop3d_frames::StatsHeader {
            frame: FrameHeader::new(now, now),
        };
        match self.publisher.publish_copy(header, now, &[self.stats]) {
            Ok(_) if !self.ready => {
                // The first telemetry message is the stage's readiness for the supervisor; the same
                // moment is its readiness for systemd (Type=notify): every port exists.
                self.ready = true;
                crate::systemd::notify_ready();
            }
            Ok(_) => {}
            Err(e) => tracing::debug!("telemetry publish failed: {e}"),
        }
    }
}
