//! Pairing two topics by frame id.

use std::collections::VecDeque;

use prop3d_frames::{Message, now_ns};

use crate::{BusError, Received, Sub};

/// A joined pair of messages with the same frame id.
pub type Pair<A, B> = (Received<A>, Received<B>);

/// Pairs messages of two topics that carry the same frame id.
///
/// - Pending messages wait at most `timeout_ns` for their partner, then are dropped (counted as skipped
///   on their subscriber).
/// - At most `cap` messages wait per side; beyond that the oldest is dropped (counted as skipped).
/// - When a pair completes, every older pending message on either side is dropped (counted as skipped):
///   the newest frame wins.
///
/// The queues are allocated once, in [`Join2::new`].
#[derive(Debug)]
pub struct Join2<A: Message, B: Message> {
    a: VecDeque<Received<A>>,
    b: VecDeque<Received<B>>,
    cap: usize,
    timeout_ns: u64,
}

impl<A: Message, B: Message> Join2<A, B> {
    pub fn new(cap: usize, timeout_ns: u64) -> Self {
        let cap = cap.max(1);
        Self {
            a: VecDeque::with_capacity(cap + 1),
            b: VecDeque::with_capacity(cap + 1),
            cap,
            timeout_ns,
        }
    }

    /// Pending counts (a, b).
    pub fn pending(&self) -> (usize, usize) {
        (self.a.len(), self.b.len())
    }

    /// Pulls everything available from both subscribers and returns the newest complete pair, if any.
    pub fn poll(&mut self, sa: &Sub<A>, sb: &Sub<B>) -> Result<Option<Pair<A, B>>, BusError> {
        while let Some(r) = sa.receive()? {
            push_capped(&mut self.a, r, self.cap, sa);
        }
        while let Some(r) = sb.receive()? {
            push_capped(&mut self.b, r, self.cap, sb);
        }
        expire(&mut self.a, self.timeout_ns, sa);
        expire(&mut self.b, self.timeout_ns, sb);

        // The newest frame id present on both sides.
        let mut best: Option<(usize, usize)> = None;
        for (ia, ra) in self.a.iter().enumerate().rev() {
            let id = ra.frame().frame_id;
            if let Some(ib) = self.b.iter().position(|rb| rb.frame().frame_id == id) {
                best = Some((ia, ib));
                break;
            }
        }
        let Some((ia, ib)) = best else {
            return Ok(None);
        };
        // Drop everything older than the pair.
        sa.count_skipped(ia as u64);
        sb.count_skipped(ib as u64);
        self.a.drain(..ia);
        self.b.drain(..ib);
        match (self.a.pop_front(), self.b.pop_front()) {
            (Some(ra), Some(rb)) => Ok(Some((ra, rb))),
            _ => Ok(None),
        }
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

fn expire<M: Message>(q: &mut VecDeque<Received<M>>, timeout_ns: u64, sub: &Sub<M>) {
    let now = now_ns();
    while let Some(front) = q.front() {
        if now.saturating_sub(front.received_ns) > timeout_ns {
            q.pop_front();
            sub.count_skipped(1);
        } else {
            break;
        }
    }
}
