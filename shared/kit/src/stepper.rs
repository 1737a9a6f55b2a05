//! The reading of a detector behind a filter (`[photodiode] backend =
//! "sim-filter"`): for each measurement request the filter steps through
//! the channels, and each channel's integrator takes the request only once
//! the filter is in position at its band. Sans-IO: the photodiode daemon
//! feeds it requests, the filter's position and the channels' readings,
//! and carries out what it says.

use efc_bus::schema::MeasureRequest;
use std::collections::VecDeque;

/// What the daemon is to do next.
#[derive(Debug, Clone, PartialEq)]
pub enum Step {
    /// Move the filter to channel `k`.
    Select(usize),
    /// The filter is at channel `k`: give request `req` to its integrator.
    Bind(MeasureRequest, usize),
    /// The filter did not reach channel `k` in time: answer `req` for
    /// channels `k..` unmeasured (timed out), the request is done.
    GiveUp(MeasureRequest, usize),
}

/// Requests waiting for the filter, and the one it is stepping through.
#[derive(Debug)]
pub struct FilterSteps {
    n: usize,
    timeout_ns: u64,
    queue: VecDeque<MeasureRequest>,
    /// The request being read, the channel the filter goes to, since when
    /// [ns], and whether the channel's integrator has the request.
    at: Option<(MeasureRequest, usize, u64, bool)>,
}

impl FilterSteps {
    /// Steps through `n` channels, each move allowed `timeout_ns` [ns].
    pub fn new(n: usize, timeout_ns: u64) -> FilterSteps {
        FilterSteps {
            n: n.max(1),
            timeout_ns,
            queue: VecDeque::new(),
            at: None,
        }
    }

    /// Request `r` (its DM state known) joins the queue.
    pub fn request(&mut self, r: MeasureRequest) {
        self.queue.push_back(r);
    }

    /// Channel `k`'s reading of request `req_seq` is in: the filter moves on.
    pub fn done(&mut self, k: usize, req_seq: u64) {
        if let Some((r, at, _, true)) = self.at
            && at == k
            && r.req_seq == req_seq
        {
            self.at = (k + 1 < self.n).then_some((r, k + 1, u64::MAX, false));
        }
    }

    /// What to do at `now` [ns] with the filter at `position`.
    pub fn poll(&mut self, now: u64, position: Option<usize>) -> Vec<Step> {
        let mut out = Vec::new();
        if self.at.is_none()
            && let Some(r) = self.queue.pop_front()
        {
            self.at = Some((r, 0, u64::MAX, false));
        }
        let Some((r, k, since, bound)) = self.at.as_mut() else {
            return out;
        };
        if *since == u64::MAX {
            // A move not commanded yet.
            *since = now;
            out.push(Step::Select(*k));
        }
        if *bound {
            return out;
        }
        if position == Some(*k) {
            *bound = true;
            out.push(Step::Bind(*r, *k));
        } else if now.saturating_sub(*since) > self.timeout_ns {
            out.push(Step::GiveUp(*r, *k));
            self.at = None;
        }
        out
    }

    /// Requests waiting or being read.
    pub fn pending(&self) -> usize {
        self.queue.len() + usize::from(self.at.is_some())
    }

    /// When the filter's current move times out [ns], if one is under way.
    pub fn deadline(&self) -> Option<u64> {
        match self.at {
            Some((_, _, since, false)) if since != u64::MAX => {
                Some(since.saturating_add(self.timeout_ns))
            }
            _ => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn req(req_seq: u64) -> MeasureRequest {
        MeasureRequest {
            req_seq,
            ..Default::default()
        }
    }

    #[test]
    fn each_channel_takes_the_request_once_the_filter_is_there() {
        let mut f = FilterSteps::new(3, 100);
        f.request(req(1));
        f.request(req(2));
        assert_eq!(f.poll(0, None), [Step::Select(0)]);
        assert_eq!(f.poll(10, None), [], "moving");
        assert_eq!(f.poll(20, Some(0)), [Step::Bind(req(1), 0)]);
        assert_eq!(f.poll(30, Some(0)), [], "integrating");
        f.done(1, 1); // another channel's: nothing
        f.done(0, 2); // another request's: nothing
        assert_eq!(f.poll(35, Some(0)), []);
        f.done(0, 1);
        assert_eq!(f.poll(40, Some(0)), [Step::Select(1)]);
        assert_eq!(f.poll(50, Some(1)), [Step::Bind(req(1), 1)]);
        f.done(1, 1);
        assert_eq!(f.poll(60, Some(1)), [Step::Select(2)]);
        assert_eq!(f.poll(70, Some(2)), [Step::Bind(req(1), 2)]);
        f.done(2, 1);
        // Request 2 from channel 0 again.
        assert_eq!(f.poll(80, Some(2)), [Step::Select(0)]);
        assert_eq!(f.pending(), 1);
    }

    #[test]
    fn a_filter_that_does_not_arrive_gives_the_request_up_and_goes_on() {
        let mut f = FilterSteps::new(2, 100);
        f.request(req(1));
        f.request(req(2));
        assert_eq!(f.poll(0, Some(0)), [Step::Select(0), Step::Bind(req(1), 0)]);
        f.done(0, 1);
        assert_eq!(f.poll(10, Some(0)), [Step::Select(1)]);
        assert_eq!(f.deadline(), Some(110));
        assert_eq!(f.poll(100, Some(0)), [], "not late yet");
        assert_eq!(f.poll(111, Some(0)), [Step::GiveUp(req(1), 1)]);
        assert_eq!(
            f.poll(112, Some(0)),
            [Step::Select(0), Step::Bind(req(2), 0)]
        );
        assert_eq!(f.deadline(), None, "in position");
    }
}
