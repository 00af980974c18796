//! What a frame producer (the replaying source, or a user's driver through [`crate::driver`]) knows of
//! the sink's accounting, read from the ledger topic: the admission bound and the waits for the sink.

use std::time::Duration;

use prop3d_bus::{Bus, Sub};
use prop3d_frames::{LedgerKind, LedgerMsg, StageId, now_ns};

/// How long the admission bound waits for the sink to account for a frame before it lets one more frame
/// in anyway (a sink that restarted, or a frame lost in a crash that the sink has not settled yet).
const ADMISSION_STALL_NS: u64 = 2_000_000_000;

/// The sink's `Accounted` reports, as far as they have arrived.
#[derive(Debug)]
pub(crate) struct Gate {
    /// `None`: nothing needs the sink's answers (no bound, no lockstep, no sink).
    sub: Option<Sub<LedgerMsg>>,
    /// `[source] max_in_flight`; 0: no bound.
    max_in_flight: u64,
    /// Every source frame below this is accounted for by the sink (as far as it has said).
    accounted_end: u64,
    /// When `accounted_end` last moved (or the bound last let a frame in on a stall), CLOCK_MONOTONIC ns.
    moved_ns: u64,
}

impl Gate {
    /// Subscribes to the ledger when `listen`; `first_seq` is the first frame this producer numbers
    /// (every frame below it was settled by an earlier process).
    pub(crate) fn new(
        bus: &Bus,
        listen: bool,
        max_in_flight: u64,
        first_seq: u64,
    ) -> anyhow::Result<Self> {
        let sub = if listen {
            Some(bus.subscriber(prop3d_bus::LEDGER)?)
        } else {
            None
        };
        Ok(Self {
            sub,
            max_in_flight,
            accounted_end: first_seq,
            moved_ns: now_ns(),
        })
    }

    /// The admission bound: whether frame `seq` may enter (fewer than `max_in_flight` earlier frames in
    /// flight). Reads the sink's reports that arrived meanwhile; never blocks.
    pub(crate) fn admit(&mut self, seq: u64) -> bool {
        let w = self.max_in_flight;
        if w == 0 || self.sub.is_none() {
            return true;
        }
        self.read_accounted();
        if seq < self.accounted_end.saturating_add(w) {
            return true;
        }
        let now = now_ns();
        if now.saturating_sub(self.moved_ns) > ADMISSION_STALL_NS {
            // No word from the sink for a while: let one more frame in rather than starve.
            tracing::debug!(
                seq,
                accounted = self.accounted_end,
                "admission: the sink is silent; admitting"
            );
            self.moved_ns = now;
            return true;
        }
        false
    }

    /// Rate max: nothing arrives on its own, so a frame that finds the pipeline full waits for room
    /// (blocked on the ledger's event) instead of being skipped. Returns `false` on shutdown.
    pub(crate) fn wait_for_room(&mut self, seq: u64) -> bool {
        while !self.admit(seq) {
            if prop3d_bus::shutdown_requested() {
                return false;
            }
            self.block_on_ledger();
        }
        true
    }

    /// Waits until the sink has accounted for every source frame below `end`, up to `timeout_s` (then
    /// warns, naming `what`, and goes on). Returns `false` on shutdown. Returns at once when not
    /// listening.
    pub(crate) fn wait_accounted(&mut self, end: u64, timeout_s: f64, what: &str) -> bool {
        if self.sub.is_none() {
            return true;
        }
        let deadline = now_ns() + (timeout_s * 1e9) as u64;
        loop {
            self.read_accounted();
            if self.accounted_end >= end {
                return true;
            }
            if prop3d_bus::shutdown_requested() {
                return false;
            }
            if now_ns() >= deadline {
                tracing::warn!(
                    accounted = self.accounted_end,
                    end,
                    "the sink did not account for {what} in time; going on"
                );
                return true;
            }
            self.block_on_ledger();
        }
    }

    /// Every source frame below this is accounted for by the sink, as far as it has said.
    pub(crate) fn accounted_end(&mut self) -> u64 {
        self.read_accounted();
        self.accounted_end
    }

    /// Takes the sink's `Accounted` reports that arrived meanwhile into `accounted_end`; never blocks.
    fn read_accounted(&mut self) {
        let Some(sub) = &self.sub else {
            return;
        };
        while let Ok(Some(r)) = sub.receive() {
            if r.header().stage != StageId::Sink as u32 {
                continue;
            }
            for e in r.payload() {
                if e.kind == LedgerKind::Accounted as u32 && e.end_seq > self.accounted_end {
                    self.accounted_end = e.end_seq;
                    self.moved_ns = now_ns();
                }
            }
        }
    }

    /// Blocks on the ledger's event (no busy polling), woken by every report, for at most 100 ms.
    fn block_on_ledger(&self) {
        if let Some(sub) = &self.sub {
            let _ = sub
                .listener()
                .timed_wait(|_| {}, Duration::from_millis(100));
        }
    }
}
