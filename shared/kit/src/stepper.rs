//! The reading of a detector behind a filter (`[photodiode] backend =
//! "sim-filter"`): for each measurement request the filter steps through
//! the channels it asks for (every channel, or one band's:
//! [`MeasureRequest::band`]), and each channel's integrator takes the
//! request only once the filter is in position at its band. Sans-IO: the
//! photodiode daemon feeds it requests, the filter's position and the
//! channels' readings, and carries out what it says.

use efc_bus::schema::MeasureRequest;
use std::collections::VecDeque;

/// What the daemon is to do next.
#[derive(Debug, Clone, PartialEq)]
pub enum Step {
    /// Move the filter to channel `k`.
    Select(usize),
    /// The filter is at channel `k`: give request `req` to its integrator.
    Bind(MeasureRequest, usize),
    /// Channel `k` is not read for request `req` (it asked for another
    /// band): answer it not read (`READING_NOT_READ`).
    Skip(MeasureRequest, usize),
    /// The filter did not reach channel `k` in time: answer `req` for
    /// channels `k..end` unmeasured (timed out), the request is done.
    GiveUp(MeasureRequest, usize, usize),
}

/// Requests waiting for the filter, and the one it is stepping through.
#[derive(Debug)]
pub struct FilterSteps {
    n: usize,
    n_fibers: usize,
    timeout_ns: u64,
    queue: VecDeque<MeasureRequest>,
    /// The request being read, the channel the filter goes to, the end of
    /// the channels it reads, since when [ns], and whether the channel's
    /// integrator has the request.
    at: Option<(MeasureRequest, usize, usize, u64, bool)>,
}

impl FilterSteps {
    /// Steps through `n` channels, `n_fibers` of them a band (channel =
    /// band × `n_fibers` + fiber), each move allowed `timeout_ns` [ns].
    pub fn new(n: usize, n_fibers: usize, timeout_ns: u64) -> FilterSteps {
        FilterSteps {
            n: n.max(1),
            n_fibers: n_fibers.max(1),
            timeout_ns,
            queue: VecDeque::new(),
            at: None,
        }
    }

    /// Request `r` (its DM state known) joins the queue.
    pub fn request(&mut self, r: MeasureRequest) {
        self.queue.push_back(r);
    }

    /// The channels request `r` reads: every one (band −1), or its band's;
    /// a band the detector does not have reads none of them.
    fn channels_of(&self, r: &MeasureRequest) -> std::ops::Range<usize> {
        match usize::try_from(r.band) {
            Err(_) => 0..self.n,
            Ok(b) => {
                let start = b.saturating_mul(self.n_fibers).min(self.n);
                start..start.saturating_add(self.n_fibers).min(self.n)
            }
        }
    }

    /// Channel `k`'s reading of request `req_seq` is in: the filter moves on.
    pub fn done(&mut self, k: usize, req_seq: u64) {
        if let Some((r, at, end, _, true)) = self.at
            && at == k
            && r.req_seq == req_seq
        {
            self.at = (k + 1 < end).then_some((r, k + 1, end, u64::MAX, false));
        }
    }

    /// What to do at `now` [ns] with the filter at `position`.
    pub fn poll(&mut self, now: u64, position: Option<usize>) -> Vec<Step> {
        let mut out = Vec::new();
        while self.at.is_none()
            && let Some(r) = self.queue.pop_front()
        {
            let read = self.channels_of(&r);
            out.extend(
                (0..self.n)
                    .filter(|j| !read.contains(j))
                    .map(|j| Step::Skip(r, j)),
            );
            if !read.is_empty() {
                self.at = Some((r, read.start, read.end, u64::MAX, false));
            }
        }
        let Some((r, k, end, since, bound)) = self.at.as_mut() else {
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
            out.push(Step::GiveUp(*r, *k, *end));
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
            Some((_, _, _, since, false)) if since != u64::MAX => {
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
        let mut f = FilterSteps::new(3, 1, 100);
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
        let mut f = FilterSteps::new(2, 1, 100);
        f.request(req(1));
        f.request(req(2));
        assert_eq!(f.poll(0, Some(0)), [Step::Select(0), Step::Bind(req(1), 0)]);
        f.done(0, 1);
        assert_eq!(f.poll(10, Some(0)), [Step::Select(1)]);
        assert_eq!(f.deadline(), Some(110));
        assert_eq!(f.poll(100, Some(0)), [], "not late yet");
        assert_eq!(f.poll(111, Some(0)), [Step::GiveUp(req(1), 1, 2)]);
        assert_eq!(
            f.poll(112, Some(0)),
            [Step::Select(0), Step::Bind(req(2), 0)]
        );
        assert_eq!(f.deadline(), None, "in position");
    }

    /// A request of one band (2 fibers a band: channels 2 and 3 of 6)
    /// moves the filter to that band's channels only and answers the
    /// others not read at once; a band the detector lacks reads nothing.
    #[test]
    fn a_request_of_one_band_reads_only_its_channels() {
        let mut f = FilterSteps::new(6, 2, 100);
        let one = MeasureRequest { band: 1, ..req(1) };
        f.request(one);
        let first = f.poll(0, Some(2));
        assert_eq!(
            first,
            [
                Step::Skip(one, 0),
                Step::Skip(one, 1),
                Step::Skip(one, 4),
                Step::Skip(one, 5),
                Step::Select(2),
                Step::Bind(one, 2)
            ]
        );
        f.done(2, 1);
        assert_eq!(f.poll(10, Some(2)), [Step::Select(3)]);
        assert_eq!(f.poll(20, Some(3)), [Step::Bind(one, 3)]);
        f.done(3, 1);
        assert_eq!(f.poll(30, Some(3)), [], "the band is read: done");
        assert_eq!(f.pending(), 0);
        let none = MeasureRequest { band: 3, ..req(2) };
        f.request(none);
        assert_eq!(f.poll(40, Some(3)).len(), 6, "every channel skipped");
        assert_eq!(f.pending(), 0);
        // Timed out within the band: only its channels from there.
        f.request(one);
        assert_eq!(f.poll(50, Some(0)).last(), Some(&Step::Select(2)));
        assert_eq!(f.poll(151, Some(0)), [Step::GiveUp(one, 2, 4)]);
    }
}
