//! The photodiode sampler's readings: each `measure/request` is answered
//! with the mean and variance of samples taken under the requested DM
//! state only — never a mix of two states.
//!
//! Requests are served in order. A sample counts for the head request when
//! its DM state is the one requested; samples of an older state (the DM has
//! not been applied or settled yet) are skipped; a sample of a newer state
//! ends the request early, flagged [`READING_INCOMPLETE`], with what it had.
//!
//! Samples that arrive while no request is pending are kept (a bounded
//! number, the newest) and offered to the next request: an armed request is
//! bound to its DM state only when `dm/applied` reaches the sampler, after
//! the state took effect, and the samples taken under that state meanwhile
//! belong to it.

use efc_bus::schema::{MeasureRequest, PhotodiodeReading, READING_INCOMPLETE, READING_TIMEOUT};
use std::collections::VecDeque;

/// Why a reading cannot be used as a measurement of the light.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum Unusable {
    /// Samples at the ADC's full scale: the mean is clipped, not the light.
    #[error("photodiode saturated: {saturated}/{n} samples at full scale")]
    Saturated {
        /// Samples at full scale.
        saturated: u32,
        /// Samples integrated.
        n: u32,
    },
}

/// The rule every consumer of a reading applies (the estimator, the
/// supervisor): a reading with a saturated sample measures the ADC's range,
/// not the light, and is no measurement.
pub fn check_reading(r: &PhotodiodeReading) -> Result<(), Unusable> {
    if r.saturated > 0 {
        return Err(Unusable::Saturated {
            saturated: r.saturated,
            n: r.n,
        });
    }
    Ok(())
}

#[derive(Debug, Clone)]
struct Pending {
    req: MeasureRequest,
    want: u32,
    n: u32,
    mean: f64,
    m2: f64,
    t0_ns: u64,
    t1_ns: u64,
    saturated: u32,
    deadline_ns: u64,
}

impl Pending {
    /// Request `req` wanting `want` samples by `deadline_ns`, none taken yet.
    fn new(req: MeasureRequest, want: u32, deadline_ns: u64) -> Self {
        Pending {
            req,
            want,
            n: 0,
            mean: 0.0,
            m2: 0.0,
            t0_ns: 0,
            t1_ns: 0,
            saturated: 0,
            deadline_ns,
        }
    }
}

/// A sample kept while no request was pending: (DM state, time [ns],
/// value [ADU], saturated).
type Kept = (u64, u64, f64, bool);

/// Turns tagged samples into readings.
#[derive(Debug, Clone, Default)]
pub struct Integrator {
    pending: VecDeque<Pending>,
    seq: u64,
    default_samples: u32,
    timeout_ns: u64,
    fiber: u32,
    kept: VecDeque<Kept>,
    keep: usize,
}

impl Integrator {
    /// Readings of fiber `fiber`, of `default_samples` samples when a request
    /// asks for 0, giving up on a request after `timeout_ns` [ns].
    pub fn new(fiber: u32, default_samples: u32, timeout_ns: u64) -> Self {
        Integrator {
            pending: VecDeque::new(),
            seq: 0,
            default_samples: default_samples.max(1),
            timeout_ns,
            fiber,
            kept: VecDeque::new(),
            keep: 4 * default_samples.max(1) as usize,
        }
    }

    /// Keeps at most `keep` samples taken while no request was pending
    /// (default: four readings' worth).
    pub fn keeping(mut self, keep: usize) -> Self {
        self.keep = keep;
        self
    }

    /// Requests not answered yet.
    pub fn pending(&self) -> usize {
        self.pending.len()
    }

    /// Samples the oldest pending request still needs (0 if none).
    pub fn head_missing(&self) -> u32 {
        self.pending
            .front()
            .map_or(0, |p| p.want.saturating_sub(p.n))
    }

    /// Queues a request received at `now_ns` (naming its DM state); returns
    /// the readings that samples kept from before it already complete.
    pub fn request(&mut self, req: MeasureRequest, now_ns: u64) -> Vec<PhotodiodeReading> {
        let want = if req.samples == 0 {
            self.default_samples
        } else {
            req.samples
        };
        self.pending.push_back(Pending::new(
            req,
            want,
            now_ns.saturating_add(self.timeout_ns),
        ));
        let mut out = Vec::new();
        for (state, t, x, sat) in std::mem::take(&mut self.kept) {
            self.feed(state, t, x, sat, &mut out);
        }
        out
    }

    fn finish(&mut self, p: Pending, flags: u32, now_ns: u64) -> PhotodiodeReading {
        let r = PhotodiodeReading {
            seq: self.seq,
            req_seq: p.req.req_seq,
            dm_applied_seq: p.req.dm_applied_seq,
            t0_ns: p.t0_ns,
            t1_ns: p.t1_ns,
            t_write_ns: now_ns,
            mean: p.mean,
            variance: if p.n > 1 {
                p.m2 / (p.n - 1) as f64
            } else {
                0.0
            },
            n: p.n,
            fiber: self.fiber,
            saturated: p.saturated,
            flags,
        };
        self.seq += 1;
        r
    }

    /// Takes samples `values` [ADU] starting at `t0_ns` every `dt_ns`, all
    /// under DM state `state` (`saturated_at` = value at or above which a
    /// sample is saturated). Returns the readings completed.
    pub fn samples(
        &mut self,
        state: u64,
        t0_ns: u64,
        dt_ns: u64,
        values: &[f64],
        saturated_at: f64,
    ) -> Vec<PhotodiodeReading> {
        let mut out = Vec::new();
        for (i, &x) in values.iter().enumerate() {
            let t = t0_ns + i as u64 * dt_ns;
            self.feed(state, t, x, x >= saturated_at, &mut out);
        }
        out
    }

    /// One sample: to the head request, skipped, or kept for the next one.
    fn feed(
        &mut self,
        state: u64,
        t: u64,
        x: f64,
        saturated: bool,
        out: &mut Vec<PhotodiodeReading>,
    ) {
        loop {
            let Some(head) = self.pending.front_mut() else {
                if self.keep > 0 {
                    if self.kept.len() == self.keep {
                        self.kept.pop_front();
                    }
                    self.kept.push_back((state, t, x, saturated));
                }
                return;
            };
            if state == efc_bus::schema::NO_SEQ || state < head.req.dm_applied_seq {
                // Not yet the requested state: skipped.
                return;
            }
            if state > head.req.dm_applied_seq {
                if let Some(p) = self.pending.pop_front() {
                    out.push(self.finish(p, READING_INCOMPLETE, t));
                }
                continue;
            }
            if head.n == 0 {
                head.t0_ns = t;
            }
            head.n += 1;
            let d = x - head.mean;
            head.mean += d / head.n as f64;
            head.m2 += d * (x - head.mean);
            head.t1_ns = t;
            if saturated {
                head.saturated += 1;
            }
            if head.n >= head.want
                && let Some(p) = self.pending.pop_front()
            {
                out.push(self.finish(p, 0, t));
            }
            return;
        }
    }

    /// The answer to a request that got no sample (an armed request that
    /// never fired), flagged `flags`, at `now_ns`.
    pub fn unanswered(
        &mut self,
        req: MeasureRequest,
        flags: u32,
        now_ns: u64,
    ) -> PhotodiodeReading {
        self.finish(Pending::new(req, 0, now_ns), flags, now_ns)
    }

    /// Ends requests whose deadline passed (flagged [`READING_TIMEOUT`]).
    pub fn expire(&mut self, now_ns: u64) -> Vec<PhotodiodeReading> {
        let mut out = Vec::new();
        while self.pending.front().is_some_and(|p| now_ns > p.deadline_ns) {
            if let Some(p) = self.pending.pop_front() {
                let flags = READING_TIMEOUT | if p.n > 0 { READING_INCOMPLETE } else { 0 };
                out.push(self.finish(p, flags, now_ns));
            }
        }
        out
    }
}
