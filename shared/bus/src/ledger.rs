//! Drop reports for the sink's ledger.
//!
//! Every frame the source assigns a sequence number to ends in exactly one of: delivered (the sink has it),
//! skipped (dropped by policy), rejected (bad input) or lost (a crash, a kill, a gap nobody explains). The
//! sink keeps that ledger (`prop3d-sink`); the stages feed it. Whenever a subscriber, a join or a stage
//! drops a frame it records the frame's [`FrameHeader::source_seq`] here, and the process's
//! `prop3d_stage::StatsReporter` sends what accumulated on the ledger topic at its next call (every wake-up of
//! the stage), stamped with the stage's id.
//!
//! The log is per process and fixed in size (no allocation on the frame path). Adjacent sequence numbers of
//! one kind coalesce into one run, so a stage that skips most frames at `--rate max` still fills only a few
//! entries per wake-up. Should the log ever fill, the oldest runs go: those frames then read as lost at the
//! sink, which keeps the identity and errs on the side of reporting a problem.

use std::sync::Mutex;

use prop3d_frames::{FrameHeader, LedgerEntry, LedgerKind};

/// Runs the log holds between flushes.
pub const LOG_CAPACITY: usize = 256;

const EMPTY: LedgerEntry = LedgerEntry {
    first_seq: 0,
    end_seq: 0,
    kind: 0,
    stage: 0,
};

#[derive(Debug)]
struct DropLog {
    runs: [LedgerEntry; LOG_CAPACITY],
    len: usize,
    /// Runs pushed out because the log was full.
    overflowed: u64,
}

static LOG: Mutex<DropLog> = Mutex::new(DropLog {
    runs: [EMPTY; LOG_CAPACITY],
    len: 0,
    overflowed: 0,
});

impl DropLog {
    fn push(&mut self, first_seq: u64, end_seq: u64, kind: LedgerKind) {
        if end_seq <= first_seq {
            return;
        }
        let kind = kind as u32;
        if let Some(last) = self.runs[..self.len].last_mut()
            && last.kind == kind
            && first_seq <= last.end_seq
            && end_seq >= last.first_seq
        {
            last.first_seq = last.first_seq.min(first_seq);
            last.end_seq = last.end_seq.max(end_seq);
            return;
        }
        if self.len == LOG_CAPACITY {
            self.runs.copy_within(1.., 0);
            self.len -= 1;
            self.overflowed += 1;
        }
        self.runs[self.len] = LedgerEntry {
            first_seq,
            end_seq,
            kind,
            stage: 0,
        };
        self.len += 1;
    }
}

fn with_log<T>(f: impl FnOnce(&mut DropLog) -> T) -> T {
    // A panic elsewhere while the lock was held leaves plain data behind: keep using it.
    let mut guard = LOG
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    f(&mut guard)
}

/// Records that this process dropped `frame` by policy (newest-wins, a join, the freshness bound).
pub fn report_skipped(frame: &FrameHeader) {
    prop3d_telemetry::trace::dropped("skipped", frame.frame_id, frame.source_seq);
    report_run(frame.source_seq, frame.source_seq + 1, LedgerKind::Skipped);
}

/// Records that this process dropped `frame` as bad input.
pub fn report_rejected(frame: &FrameHeader) {
    prop3d_telemetry::trace::dropped("rejected", frame.frame_id, frame.source_seq);
    report_run(frame.source_seq, frame.source_seq + 1, LedgerKind::Rejected);
}

/// Records a run of source frames `first_seq..end_seq`.
pub fn report_run(first_seq: u64, end_seq: u64, kind: LedgerKind) {
    with_log(|log| log.push(first_seq, end_seq, kind));
}

/// Moves up to `out.len()` runs into `out`, oldest first, and returns how many.
pub fn take(out: &mut [LedgerEntry]) -> usize {
    with_log(|log| {
        let n = log.len.min(out.len());
        out[..n].copy_from_slice(&log.runs[..n]);
        log.runs.copy_within(n..log.len, 0);
        log.len -= n;
        n
    })
}

/// Runs waiting to be sent.
pub fn pending() -> usize {
    with_log(|log| log.len)
}

/// Runs lost to a full log since the process started.
pub fn overflowed() -> u64 {
    with_log(|log| log.overflowed)
}

/// Forgets every pending run (the sink: its own drops are losses, never reports).
pub fn discard() {
    with_log(|log| log.len = 0);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn adjacent_runs_of_one_kind_coalesce_and_take_empties_the_log() {
        discard();
        let mut f = FrameHeader::new(1, 1);
        for s in 10..20 {
            f.source_seq = s;
            report_skipped(&f);
        }
        f.source_seq = 20;
        report_rejected(&f);
        report_run(21, 25, LedgerKind::Skipped);
        let mut out = [EMPTY; 8];
        let n = take(&mut out);
        assert_eq!(n, 3);
        assert_eq!((out[0].first_seq, out[0].end_seq), (10, 20));
        assert_eq!(out[0].kind, LedgerKind::Skipped as u32);
        assert_eq!((out[1].first_seq, out[1].end_seq), (20, 21));
        assert_eq!(out[1].kind, LedgerKind::Rejected as u32);
        assert_eq!((out[2].first_seq, out[2].end_seq), (21, 25));
        assert_eq!(take(&mut out), 0);
        // A full log drops its oldest run, and counts it.
        let before = overflowed();
        for s in 0..(LOG_CAPACITY as u64 + 3) {
            report_run(2 * s, 2 * s + 1, LedgerKind::Skipped);
        }
        assert_eq!(overflowed() - before, 3);
        let mut all = [EMPTY; LOG_CAPACITY];
        assert_eq!(take(&mut all), LOG_CAPACITY);
        assert_eq!(all[0].first_seq, 6);
    }
}
