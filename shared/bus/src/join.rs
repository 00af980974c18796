//! Pairing two topics by frame id.

use std::collections::VecDeque;

use prop3d_frames::{Message, now_ns};

use crate::{BusError, Received, Sub};

/// A joined pair of messages with the same frame id.
pub type Pair<A, B> = (Received<A>, Received<B>);

/// Pairs messages of two topics that carry the same frame id.
///
/// Frame ids increase on each topic, so a pending message is dropped (counted as skipped on its
/// subscriber) as soon as its partner can no longer come:
/// - the other topic has already delivered a newer frame id (the partner was skipped upstream);
/// - more than `cap` messages wait on its side (the oldest goes);
/// - a pair completes: every older pending message on either side goes (the newest frame wins);
/// - it waited `timeout_ns` and nothing at all arrived on the other topic meanwhile (the partner stage
///   is stalled or dead). A partner stage that is slow but alive is waited for: the timeout does not have
///   to exceed the slowest stage's latency.
///
/// The queues are allocated once, in [`Join2::new`].
#[derive(Debug)]
pub struct Join2<A: Message, B: Message> {
    a: VecDeque<Received<A>>,
    b: VecDeque<Received<B>>,
    cap: usize,
    timeout_ns: u64,
    /// Newest frame id and arrival time seen on each side.
    a_newest: Option<(u64, u64)>,
    b_newest: Option<(u64, u64)>,
}

impl<A: Message, B: Message> Join2<A, B> {
    pub fn new(cap: usize, timeout_ns: u64) -> Self {
        let cap = cap.max(1);
        Self {
            a: VecDeque::with_capacity(cap + 1),
            b: VecDeque::with_capacity(cap + 1),
            cap,
            timeout_ns,
            a_newest: None,
            b_newest: None,
        }
    }

    /// Pending counts (a, b).
    pub fn pending(&self) -> (usize, usize) {
        (self.a.len(), self.b.len())
    }

    /// Pulls everything available from both subscribers and returns the newest complete pair, if any.
    pub fn poll(&mut self, sa: &Sub<A>, sb: &Sub<B>) -> Result<Option<Pair<A, B>>, BusError> {
        while let Some(r) = sa.receive()? {
            self.a_newest = Some((r.frame().frame_id, r.received_ns));
            push_capped(&mut self.a, r, self.cap, sa);
        }
        while let Some(r) = sb.receive()? {
            self.b_newest = Some((r.frame().frame_id, r.received_ns));
            push_capped(&mut self.b, r, self.cap, sb);
        }

        // The newest frame id present on both sides.
        let mut best: Option<(usize, usize)> = None;
        for (ia, ra) in self.a.iter().enumerate().rev() {
            let id = ra.frame().frame_id;
            if let Some(ib) = self.b.iter().position(|rb| rb.frame().frame_id == id) {
                best = Some((ia, ib));
                break;
            }
        }
        if let Some((ia, ib)) = best {
            // Drop everything older than the pair.
            sa.count_skipped(ia as u64);
            sb.count_skipped(ib as u64);
            self.a.drain(..ia);
            self.b.drain(..ib);
            return match (self.a.pop_front(), self.b.pop_front()) {
                (Some(ra), Some(rb)) => Ok(Some((ra, rb))),
                _ => Ok(None),
            };
        }
        let now = now_ns();
        expire(&mut self.a, self.b_newest, now, self.timeout_ns, sa);
        expire(&mut self.b, self.a_newest, now, self.timeout_ns, sb);
        Ok(None)
    }
}

fn push_capped<M: Message>(
    q: &mut VecDeque<Received<M>>,
    r: Received<M>,
    cap: usize,
    sub: &Sub<M>,
) {
    if q.len() >= cap {
        q.pop_front();
        sub.count_skipped(1);
    }
    q.push_back(r);
}

/// Drops pending messages (oldest first) whose partner can no longer come. Runs only when no pair is
/// complete, so no pending message has its partner waiting on the other side.
fn expire<M: Message>(
    q: &mut VecDeque<Received<M>>,
    other_newest: Option<(u64, u64)>,
    now: u64,
    timeout_ns: u64,
    sub: &Sub<M>,
) {
    while let Some(front) = q.front() {
        let id = front.frame().frame_id;
        let overtaken = other_newest.is_some_and(|(other_id, _)| other_id > id);
        let stalled = now.saturating_sub(front.received_ns) > timeout_ns
            && other_newest.is_none_or(|(_, at)| at < front.received_ns);
        if overtaken || stalled {
            q.pop_front();
            sub.count_skipped(1);
        } else {
            break;
        }
    }
}
