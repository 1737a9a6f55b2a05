//! The photodiode sampler's readings: each `measure/request` is answered
//! with the mean and variance of samples taken under the requested DM
//! state only — never a mix of two states.
//!
//! Requests are served in order. A sample counts for the head request when
//! its DM state is the one requested; samples of an older state (the DM has
//! not been applied or settled yet) are skipped; a sample of a newer state
//! ends the request early, flagged [`READING_INCOMPLETE`], with what it had.

use efc_bus::schema::{MeasureRequest, PhotodiodeReading, READING_INCOMPLETE, READING_TIMEOUT};
use std::collections::VecDeque;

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

/// Turns tagged samples into readings.
#[derive(Debug, Clone, Default)]
pub struct Integrator {
    pending: VecDeque<Pending>,
    seq: u64,
    default_samples: u32,
    timeout_ns: u64,
    fiber: u32,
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
        }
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

    /// Queues a request received at `now_ns`.
    pub fn request(&mut self, req: MeasureRequest, now_ns: u64) {
        let want = if req.samples == 0 {
            self.default_samples
        } else {
            req.samples
        };
        self.pending.push_back(Pending {
            req,
            want,
            n: 0,
            mean: 0.0,
            m2: 0.0,
            t0_ns: 0,
            t1_ns: 0,
            saturated: 0,
            deadline_ns: now_ns.saturating_add(self.timeout_ns),
        });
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
        let mut i = 0;
        while i < values.len() {
            let Some(head) = self.pending.front_mut() else {
                break;
            };
            let t = t0_ns + i as u64 * dt_ns;
            if state == efc_bus::schema::NO_SEQ || state < head.req.dm_applied_seq {
                // Not yet the requested state: skip this block's samples.
                break;
            }
            if state > head.req.dm_applied_seq {
                if let Some(p) = self.pending.pop_front() {
                    out.push(self.finish(p, READING_INCOMPLETE, t));
                }
                continue;
            }
            let x = values[i];
            if head.n == 0 {
                head.t0_ns = t;
            }
            head.n += 1;
            let d = x - head.mean;
            head.mean += d / head.n as f64;
            head.m2 += d * (x - head.mean);
            head.t1_ns = t;
            if values[i] >= saturated_at {
                head.saturated += 1;
            }
            i += 1;
            if head.n >= head.want
                && let Some(p) = self.pending.pop_front()
            {
                out.push(self.finish(p, 0, t));
            }
        }
        out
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
