//! Armed measurement requests: a device daemon (photodiode, camera) holds
//! a request that names DM commands rather than a DM state, and starts the
//! measurement itself when `dm/applied` shows a settled state that includes
//! them ([`MeasureRequest::fires_on`]). The supervisor sends such a request
//! with the command, so a probe step costs no round trip through it between
//! the DM settling and the measurement starting.

use efc_bus::schema::{APPLIED_SAFE, APPLIED_SETTLED, DmAppliedHeader, MeasureRequest};
use std::collections::VecDeque;

/// How long an armed request waits for its DM state at most [ns]: longer
/// than any DM write and settle plus the simulated bench's optics; the
/// supervisor gives up on its own timeout before this.
pub const ARM_TIMEOUT_NS: u64 = 60_000_000_000;

/// Armed requests at most; a supervisor has one in flight per device.
pub const MAX_ARMED: usize = 64;

/// The armed requests of one device, in order.
#[derive(Debug, Default)]
pub struct Trigger {
    armed: VecDeque<(MeasureRequest, u64)>,
    /// The newest settled, non-safe DM state seen.
    latest: Option<DmAppliedHeader>,
}

/// What [`Trigger::arm`] and [`Trigger::applied`] hand back.
#[derive(Debug, Default, PartialEq)]
pub struct Fired {
    /// Requests bound to their DM state (`dm_applied_seq` set), in order.
    pub bound: Vec<MeasureRequest>,
    /// Requests dropped unanswered (too many armed), still armed.
    pub dropped: Vec<MeasureRequest>,
}

impl Trigger {
    /// No request armed.
    pub fn new() -> Self {
        Self::default()
    }

    /// Whether a request waits for its DM state (then the daemon should
    /// wake on `dm/applied`).
    pub fn is_waiting(&self) -> bool {
        !self.armed.is_empty()
    }

    /// A request for this device received at `now_ns`: one that names its
    /// DM state is bound already and comes straight back; an armed one is
    /// [`Trigger::arm`]ed.
    pub fn request(&mut self, req: MeasureRequest, now_ns: u64) -> Fired {
        if req.is_armed() {
            self.arm(req, now_ns)
        } else {
            Fired {
                bound: vec![req],
                dropped: Vec::new(),
            }
        }
    }

    /// Arms `req` received at `now_ns`. If the newest settled state already
    /// includes its commands (a DM faster than the request's delivery), it
    /// is bound to that state at once.
    pub fn arm(&mut self, req: MeasureRequest, now_ns: u64) -> Fired {
        let mut out = Fired::default();
        if let Some(a) = &self.latest
            && self.armed.is_empty()
            && req.fires_on(a)
        {
            out.bound.push(bind(req, a));
            return out;
        }
        self.armed
            .push_back((req, now_ns.saturating_add(ARM_TIMEOUT_NS)));
        while self.armed.len() > MAX_ARMED {
            if let Some((r, _)) = self.armed.pop_front() {
                out.dropped.push(r);
            }
        }
        out
    }

    /// A `dm/applied` header: binds the armed requests it fires, in order
    /// (a request waits behind an earlier one that has not fired).
    pub fn applied(&mut self, a: &DmAppliedHeader) -> Vec<MeasureRequest> {
        if a.flags & APPLIED_SETTLED == 0 || a.flags & APPLIED_SAFE != 0 {
            // Not settled, or the safe state: nothing fires on it.
            return Vec::new();
        }
        self.latest = Some(*a);
        let mut bound = Vec::new();
        while let Some((r, _)) = self.armed.front() {
            if !r.fires_on(a) {
                break;
            }
            bound.push(bind(*r, a));
            self.armed.pop_front();
        }
        bound
    }

    /// Armed requests whose wait passed [`ARM_TIMEOUT_NS`] by `now_ns`.
    pub fn expire(&mut self, now_ns: u64) -> Vec<MeasureRequest> {
        let mut out = Vec::new();
        while self.armed.front().is_some_and(|(_, d)| now_ns > *d) {
            if let Some((r, _)) = self.armed.pop_front() {
                out.push(r);
            }
        }
        out
    }
}

fn bind(mut req: MeasureRequest, a: &DmAppliedHeader) -> MeasureRequest {
    req.dm_applied_seq = a.applied_seq;
    req
}

#[cfg(test)]
mod tests {
    use super::*;
    use efc_bus::schema::NO_SEQ;

    const PROBE: usize = 2;
    const CONTROL: usize = 1;

    fn armed(req_seq: u64, channel: usize, seq: u64) -> MeasureRequest {
        let mut after = [NO_SEQ; 4];
        after[channel] = seq;
        MeasureRequest {
            req_seq,
            dm_applied_seq: NO_SEQ,
            after_channel_seq: after,
            ..Default::default()
        }
    }

    fn state(applied_seq: u64, control: u64, probe: u64, flags: u32) -> DmAppliedHeader {
        DmAppliedHeader {
            applied_seq,
            channel_seq: [0, control, probe, NO_SEQ],
            flags,
            ..Default::default()
        }
    }

    #[test]
    fn a_request_fires_on_the_first_settled_state_with_its_command() {
        let mut t = Trigger::new();
        assert!(armed(1, PROBE, 5).is_armed());
        assert!(t.arm(armed(1, PROBE, 5), 0).bound.is_empty());
        assert!(t.is_waiting());
        // An older probe, a state not yet settled, the safe state holding
        // the command: none of them is it.
        assert!(t.applied(&state(10, 3, 4, APPLIED_SETTLED)).is_empty());
        assert!(t.applied(&state(11, 3, 5, 0)).is_empty());
        assert!(
            t.applied(&state(12, 3, 5, APPLIED_SETTLED | APPLIED_SAFE))
                .is_empty()
        );
        let b = t.applied(&state(13, 3, 5, APPLIED_SETTLED));
        assert_eq!(b.len(), 1);
        assert_eq!((b[0].req_seq, b[0].dm_applied_seq), (1, 13));
        assert!(!b[0].is_armed(), "bound: it names its state now");
        assert!(!t.is_waiting());
        // A later state fires nothing more.
        assert!(t.applied(&state(14, 3, 6, APPLIED_SETTLED)).is_empty());
    }

    #[test]
    fn every_named_channel_must_be_included() {
        // The unprobed measurement after a control update: the new control
        // command and the cleared probe, whichever the DM writer got first.
        let mut r = armed(2, CONTROL, 7);
        r.after_channel_seq[PROBE] = 9;
        let mut t = Trigger::new();
        t.arm(r, 0);
        assert!(t.applied(&state(20, 7, 8, APPLIED_SETTLED)).is_empty());
        assert!(t.applied(&state(21, 6, 9, APPLIED_SETTLED)).is_empty());
        assert_eq!(
            t.applied(&state(22, 7, 9, APPLIED_SETTLED))[0].dm_applied_seq,
            22
        );
        // A channel never set (NO_SEQ) includes no command.
        let mut t = Trigger::new();
        t.arm(armed(3, 3, 0), 0);
        assert!(t.applied(&state(23, 7, 9, APPLIED_SETTLED)).is_empty());
    }

    #[test]
    fn a_state_already_applied_binds_at_once_and_order_is_kept() {
        let mut t = Trigger::new();
        t.applied(&state(30, 1, 5, APPLIED_SETTLED));
        let f = t.arm(armed(4, PROBE, 5), 0);
        assert_eq!(f.bound[0].dm_applied_seq, 30);
        // Two armed: the second waits behind the first.
        t.arm(armed(5, PROBE, 6), 0);
        t.arm(armed(6, PROBE, 6), 0);
        let b = t.applied(&state(31, 1, 6, APPLIED_SETTLED));
        assert_eq!(b.iter().map(|r| r.req_seq).collect::<Vec<_>>(), [5, 6]);
    }

    #[test]
    fn a_request_naming_its_state_passes_straight_through() {
        let mut t = Trigger::new();
        t.arm(armed(1, PROBE, 5), 0);
        let r = MeasureRequest {
            req_seq: 2,
            dm_applied_seq: 12,
            ..Default::default()
        };
        assert_eq!(t.request(r, 0).bound, [r]);
        assert_eq!(t.request(armed(3, PROBE, 6), 0), Fired::default());
        assert!(t.is_waiting());
    }

    #[test]
    fn armed_requests_expire_and_are_bounded() {
        let mut t = Trigger::new();
        t.arm(armed(1, PROBE, 5), 100);
        assert!(t.expire(100 + ARM_TIMEOUT_NS).is_empty());
        assert_eq!(t.expire(101 + ARM_TIMEOUT_NS)[0].req_seq, 1);
        let mut dropped = Vec::new();
        for i in 0..(MAX_ARMED as u64 + 3) {
            dropped.extend(t.arm(armed(i, PROBE, 100), 0).dropped);
        }
        assert_eq!(
            dropped.iter().map(|r| r.req_seq).collect::<Vec<_>>(),
            [0, 1, 2]
        );
    }
}
