//! The ledger: every source frame accounted for once, across restarts of any process.
//!
//! The source numbers every frame it attempts (`FrameHeader::source_seq`, consecutive, kept across source
//! restarts) and reports each number as published. Stages report what they drop, by source sequence
//! number (`prop3d_bus::ledger`). The sink marks what it delivers. Each number then ends in exactly one
//! state, and the identity
//!
//! `published = received + skipped + rejected + lost (+ in flight, 0 at the end)`
//!
//! holds by construction: a number is in flight until it is delivered or reported dropped; a number the
//! sink has been given a later frame than, and that no report explains within [`GRACE_NS`], is lost (a
//! crash, a kill, an overwritten buffer at the sink). Delivered outranks rejected, which outranks skipped:
//! a side branch may skip a frame that the main path still delivers.
//!
//! The state lives in a fixed window of [`WINDOW`] numbers beyond the last final one, written in place to
//! `<run dir>/ledger.state` after every change, so a killed and restarted sink carries on where it was.
//! Numbers that fall out of the window are final. Nothing here allocates after it is opened.

use std::fs::File;
use std::os::unix::fs::FileExt;
use std::path::Path;

use prop3d_frames::{LedgerCounts, LedgerEntry, LedgerKind};

/// Source frames tracked individually beyond the last final one.
pub const WINDOW: usize = 4096;
/// How long a frame the sink has been overtaken on may wait for its drop report before it counts as lost.
pub const GRACE_NS: u64 = 5_000_000_000;

const UNKNOWN: u8 = 0;
const DELIVERED: u8 = 1;
const SKIPPED: u8 = 2;
const REJECTED: u8 = 3;

const MAGIC: u64 = 0x7072_6f70_3364_4c32; // "prop3dL2"
const HEADER_WORDS: usize = 10;
const FILE_LEN: usize = HEADER_WORDS * 8 + WINDOW;

fn rank(state: u8) -> u8 {
    match state {
        DELIVERED => 3,
        REJECTED => 2,
        SKIPPED => 1,
        _ => 0,
    }
}

/// The sink's ledger.
#[derive(Debug)]
pub struct Ledger {
    /// Every number below `base` is final and counted in `done`.
    base: u64,
    /// One past the highest number known to exist.
    end: u64,
    /// One past the newest delivered number (0: none yet).
    delivered_end: u64,
    /// Final counts (published unused).
    done: LedgerCounts,
    /// States of `base..base + WINDOW`, indexed by number % WINDOW.
    states: Box<[u8]>,
    /// When the sink was first seen past each window number (0: not yet), for the grace period.
    overtaken_at: Box<[u64]>,
    /// Live tallies of the window by state (the unknown entry unused: in flight is what remains).
    tally: [u64; 4],
    /// Whether the source said its stream ended.
    ended: bool,
    file: Option<File>,
    image: Box<[u8]>,
}

impl Ledger {
    /// A fresh ledger kept in memory only.
    pub fn in_memory() -> Self {
        Self {
            base: 0,
            end: 0,
            delivered_end: 0,
            done: LedgerCounts::default(),
            states: vec![UNKNOWN; WINDOW].into_boxed_slice(),
            overtaken_at: vec![0; WINDOW].into_boxed_slice(),
            tally: [0; 4],
            ended: false,
            file: None,
            image: vec![0; FILE_LEN].into_boxed_slice(),
        }
    }

    /// The ledger in `path` if it holds a valid state (a restarted sink), else a fresh one; every change
    /// is written back to it.
    pub fn open(path: &Path) -> std::io::Result<Self> {
        let mut l = Self::in_memory();
        // Never through a symbolic link, and only a file of this user's (the run directory's rules).
        let file = prop3d_config::rundir::open_state(path)?;
        let mut buf = vec![0u8; FILE_LEN];
        if file.read_exact_at(&mut buf, 0).is_ok() {
            l.restore(&buf);
        }
        l.file = Some(file);
        Ok(l)
    }

    fn restore(&mut self, buf: &[u8]) {
        let word = |i: usize| {
            let mut b = [0u8; 8];
            b.copy_from_slice(&buf[i * 8..i * 8 + 8]);
            u64::from_le_bytes(b)
        };
        if word(0) != MAGIC {
            return;
        }
        let (base, end, delivered_end) = (word(1), word(2), word(3));
        if end < base || end - base > WINDOW as u64 || delivered_end > end {
            return;
        }
        self.base = base;
        self.end = end;
        self.delivered_end = delivered_end;
        self.done = LedgerCounts {
            published: 0,
            received: word(4),
            skipped: word(5),
            lost: word(6),
            rejected: word(7),
            in_flight: 0,
        };
        self.ended = word(8) != 0;
        let states = &buf[HEADER_WORDS * 8..];
        for s in base..end {
            let i = (s % WINDOW as u64) as usize;
            let st = states[i].min(REJECTED);
            self.states[i] = st;
            if st != UNKNOWN {
                self.tally[st as usize] += 1;
            }
        }
    }

    fn persist(&mut self) {
        let Some(file) = &self.file else {
            return;
        };
        let words = [
            MAGIC,
            self.base,
            self.end,
            self.delivered_end,
            self.done.received,
            self.done.skipped,
            self.done.lost,
            self.done.rejected,
            u64::from(self.ended),
            0,
        ];
        for (i, w) in words.iter().enumerate() {
            self.image[i * 8..i * 8 + 8].copy_from_slice(&w.to_le_bytes());
        }
        self.image[HEADER_WORDS * 8..].copy_from_slice(&self.states);
        // One pwrite of a fixed 4 KiB image: a kill cannot leave half of it behind.
        if let Err(e) = file.write_all_at(&self.image, 0) {
            tracing::warn!("cannot write the ledger state: {e}");
        }
    }

    /// Makes `seq` part of the window (finalising the oldest numbers if it lies beyond).
    fn reach(&mut self, seq: u64, now: u64) {
        if seq < self.end {
            return;
        }
        while seq >= self.base + WINDOW as u64 {
            if self.base < self.end {
                self.finalise_front(now, true);
            } else {
                // Numbers never heard of below a known one: the source numbers consecutively, so they
                // existed, and nothing reported them.
                let jump = seq + 1 - WINDOW as u64 - self.base;
                self.done.lost += jump;
                self.base += jump;
                self.end = self.base;
            }
        }
        self.end = seq + 1;
    }

    fn slot(seq: u64) -> usize {
        (seq % WINDOW as u64) as usize
    }

    fn set(&mut self, seq: u64, state: u8, now: u64) {
        if seq < self.base {
            return;
        }
        self.reach(seq, now);
        let i = Self::slot(seq);
        let old = self.states[i];
        if rank(state) > rank(old) {
            if old != UNKNOWN {
                self.tally[old as usize] -= 1;
            }
            self.tally[state as usize] += 1;
            self.states[i] = state;
        }
    }

    /// Finalises the oldest window number. `force`: even if it is still in flight (then it is lost).
    fn finalise_front(&mut self, now: u64, force: bool) -> bool {
        if self.base >= self.end {
            return false;
        }
        let i = Self::slot(self.base);
        let st = self.states[i];
        // A dropped frame may still be delivered on the main path (a side branch skipped it): only final
        // once the sink is past it.
        if matches!(st, SKIPPED | REJECTED) && !force && self.base >= self.delivered_end {
            return false;
        }
        if st == UNKNOWN && !force {
            if self.base >= self.delivered_end {
                return false;
            }
            let at = &mut self.overtaken_at[i];
            if *at == 0 {
                *at = now.max(1);
            }
            if now.saturating_sub(*at) < GRACE_NS {
                return false;
            }
        }
        match st {
            DELIVERED => self.done.received += 1,
            SKIPPED => self.done.skipped += 1,
            REJECTED => self.done.rejected += 1,
            _ => self.done.lost += 1,
        }
        // Frames that did not make it are instants on the ledger track of the trace.
        match st {
            DELIVERED => {}
            SKIPPED => prop3d_telemetry::trace::verdict("skipped", self.base),
            REJECTED => prop3d_telemetry::trace::verdict("rejected", self.base),
            _ => prop3d_telemetry::trace::verdict("lost", self.base),
        }
        if st != UNKNOWN {
            self.tally[st as usize] -= 1;
        }
        self.states[i] = UNKNOWN;
        self.overtaken_at[i] = 0;
        self.base += 1;
        true
    }

    /// Finalises what can be: delivered or reported numbers at the front, and overtaken numbers whose
    /// grace period passed.
    pub fn settle(&mut self, now: u64) {
        let mut moved = false;
        while self.finalise_front(now, false) {
            moved = true;
        }
        if moved {
            self.persist();
        }
    }

    /// The sink delivered the frame with this source sequence number.
    pub fn delivered(&mut self, seq: u64, now: u64) {
        if seq < self.base {
            // Already final (as lost: it came after its grace period, or a state from an earlier run).
            return;
        }
        self.set(seq, DELIVERED, now);
        self.delivered_end = self.delivered_end.max(seq + 1);
        self.settle(now);
        self.persist();
    }

    /// A ledger message from a stage.
    pub fn report(&mut self, entries: &[LedgerEntry], end_of_stream: bool, now: u64) {
        for e in entries {
            let state = match LedgerKind::from_u32(e.kind) {
                Some(LedgerKind::Published) => UNKNOWN,
                Some(LedgerKind::Skipped) => SKIPPED,
                Some(LedgerKind::Rejected) => REJECTED,
                _ => continue,
            };
            let first = e.first_seq.max(self.base);
            if e.end_seq <= first {
                continue;
            }
            // Reports reach only a little beyond what the sink knows (a drop may be reported before its
            // published run arrives, but a bad report must not flush the window).
            let last = (e.end_seq - 1).min(self.end + WINDOW as u64 / 4);
            if state == UNKNOWN {
                self.reach(last, now);
            } else {
                for s in first..=last {
                    self.set(s, state, now);
                }
            }
        }
        if end_of_stream {
            self.ended = true;
        }
        self.settle(now);
        self.persist();
    }

    /// Ends the run: everything still in flight is lost. The file keeps the state from before, so a sink
    /// that is stopped only to be swapped or restarted hands on what it knew, not its forced verdict.
    pub fn finish(&mut self, now: u64) {
        while self.base < self.end {
            self.finalise_front(now, true);
        }
    }

    /// Whether the source said its stream ended.
    pub fn ended(&self) -> bool {
        self.ended
    }

    /// One past the highest number accounted for without a gap: every lower number is delivered or
    /// reported (lockstep sources wait for it).
    pub fn accounted_end(&self) -> u64 {
        let mut s = self.base;
        while s < self.end && self.states[Self::slot(s)] != UNKNOWN {
            s += 1;
        }
        s
    }

    /// The counts now.
    pub fn counts(&self) -> LedgerCounts {
        LedgerCounts {
            published: self.end,
            received: self.done.received + self.tally[DELIVERED as usize],
            skipped: self.done.skipped + self.tally[SKIPPED as usize],
            lost: self.done.lost,
            rejected: self.done.rejected + self.tally[REJECTED as usize],
            in_flight: (self.end - self.base)
                - self.tally[DELIVERED as usize]
                - self.tally[SKIPPED as usize]
                - self.tally[REJECTED as usize],
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn entry(first: u64, end: u64, kind: LedgerKind) -> LedgerEntry {
        LedgerEntry {
            first_seq: first,
            end_seq: end,
            kind: kind as u32,
            stage: 2,
        }
    }

    #[test]
    fn every_number_ends_in_one_state_and_the_identity_holds() {
        let mut l = Ledger::in_memory();
        let t = 1_000;
        l.report(&[entry(0, 10, LedgerKind::Published)], false, t);
        assert_eq!(l.counts().in_flight, 10);
        l.report(&[entry(2, 4, LedgerKind::Skipped)], false, t);
        l.report(&[entry(3, 4, LedgerKind::Rejected)], false, t);
        for s in [0, 1, 4, 6] {
            l.delivered(s, t);
        }
        // A side branch skipped 6, the main path delivered it: delivered wins.
        l.report(&[entry(6, 7, LedgerKind::Skipped)], false, t);
        let c = l.counts();
        assert!(c.balanced(), "{c:?}");
        assert_eq!((c.received, c.skipped, c.rejected), (4, 1, 1));
        // 5 was overtaken and has no report: lost once the grace period passed, not before.
        assert_eq!(c.lost, 0);
        assert_eq!(l.accounted_end(), 5);
        l.settle(t + GRACE_NS / 2);
        assert_eq!(l.counts().lost, 0);
        l.settle(t + GRACE_NS / 2 + GRACE_NS + 1);
        let c = l.counts();
        assert_eq!(c.lost, 1, "{c:?}");
        assert_eq!(c.in_flight, 3);
        l.finish(t + 10 * GRACE_NS);
        let c = l.counts();
        assert_eq!(
            (
                c.published,
                c.received,
                c.skipped,
                c.rejected,
                c.lost,
                c.in_flight
            ),
            (10, 4, 1, 1, 4, 0)
        );
        assert!(c.balanced());
    }

    #[test]
    fn a_restarted_sink_continues_from_the_file() {
        let dir = tempfile::tempdir().expect("tmp");
        let path = dir.path().join("ledger.state");
        {
            let mut l = Ledger::open(&path).expect("ledger");
            l.report(&[entry(0, 5, LedgerKind::Published)], false, 1);
            l.delivered(0, 1);
            l.delivered(1, 1);
            l.report(&[entry(2, 3, LedgerKind::Skipped)], false, 1);
        }
        let mut l = Ledger::open(&path).expect("reopen");
        let c = l.counts();
        assert_eq!(
            (c.published, c.received, c.skipped, c.in_flight),
            (5, 2, 1, 2)
        );
        l.delivered(4, 10);
        l.finish(10);
        let c = l.counts();
        assert_eq!((c.received, c.lost), (3, 1));
        assert!(c.balanced());
        // The forced end is not written: a swapped-in sink still sees frame 3 in flight.
        let next = Ledger::open(&path).expect("reopen");
        assert_eq!((next.counts().lost, next.counts().in_flight), (0, 1));
        // A damaged file is ignored, not trusted.
        std::fs::write(&path, b"garbage").expect("write");
        let l = Ledger::open(&path).expect("reopen");
        assert_eq!(l.counts(), LedgerCounts::default());
    }

    #[test]
    fn numbers_past_the_window_finalise_the_oldest() {
        let mut l = Ledger::in_memory();
        l.delivered(0, 1);
        l.delivered(WINDOW as u64 + 10, 1);
        let c = l.counts();
        assert!(c.balanced(), "{c:?}");
        assert_eq!(c.received, 2);
        assert_eq!(c.lost, 10);
        // A report far beyond the window is clipped instead of flushing it.
        l.report(&[entry(0, u64::MAX / 2, LedgerKind::Skipped)], false, 1);
        assert!(l.counts().balanced());
    }
}
