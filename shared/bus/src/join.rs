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
/// - `cap` messages wait on its side and another one comes (the oldest goes, *before* the new one is
///   received: a join never holds as many samples as its subscriber may borrow, so receiving never fails
///   and the join cannot stall, whatever the input rate; `cap` is at most
///   [`crate::qos::JOIN_MAX_PENDING`]);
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
        let cap = cap.clamp(1, crate::qos::JOIN_MAX_PENDING);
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
    ///
    /// The caller must drop the pair it got before it polls again (the pair counts against the borrow
    /// limit too: `cap + 1` samples per side at most).
    pub fn poll(&mut self, sa: &Sub<A>, sb: &Sub<B>) -> Result<Option<Pair<A, B>>, BusError> {
        pull(&mut self.a, &mut self.a_newest, self.cap, sa)?;
        pull(&mut self.b, &mut self.b_newest, self.cap, sb)?;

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
            for r in self.a.drain(..ia) {
                sa.skip(r);
            }
            for r in self.b.drain(..ib) {
                sb.skip(r);
            }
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

/// Receives everything available on one side, releasing the oldest pending sample before each receive
/// once `cap` wait.
fn pull<M: Message>(
    q: &mut VecDeque<Received<M>>,
    newest: &mut Option<(u64, u64)>,
    cap: usize,
    sub: &Sub<M>,
) -> Result<(), BusError> {
    loop {
        if q.len() >= cap
            && let Some(old) = q.pop_front()
        {
            sub.skip(old);
        }
        let Some(r) = sub.receive()? else {
            return Ok(());
        };
        *newest = Some((r.frame().frame_id, r.received_ns));
        q.push_back(r);
    }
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
            if let Some(old) = q.pop_front() {
                sub.skip(old);
            }
        } else {
            break;
        }
    }
}
