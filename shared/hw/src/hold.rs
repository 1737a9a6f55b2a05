//! A probe held by the DM writer until a photodiode reading is published.
//!
//! In a fiber-mode probe sequence the next DM state is known in advance:
//! it must take effect as soon as the photodiode has integrated the current
//! one. The supervisor sends that next probe with `cause_seq` naming the
//! measurement request of the current state; the DM writer validates it on
//! arrival, holds it, and applies it when the photodiode's reading of that
//! request appears on the bus. A probe step then costs one event hop
//! (photodiode → DM writer) between the end of one integration and the next
//! DM write, not two through the supervisor — what a DM driver sequenced by
//! the sensor's end-of-exposure trigger does on a hardware bench.
//!
//! Rules, in the DM writer's favour of doing nothing unexpected:
//! - up to [`MAX_HELD`] probes are held, each released by its own reading;
//!   past that the oldest is dropped;
//! - a probe sent for immediate application (`cause_seq` = `NO_SEQ`)
//!   supersedes the held ones older than it (a retry's probe clear);
//! - a reading seen before its held probe arrived releases the probe at
//!   once, if it was seen within [`READING_MEMORY_NS`];
//! - the hold is dropped when a watched daemon is lost (the DM goes to its
//!   safe state) and after [`HOLD_TIMEOUT_NS`].
//!
//! **The clear with the control update.** The probe's clear after an
//! iteration's last probe is followed by the controller's update, and no
//! measurement is made between them. Sent *with control*
//! ([`HeldProbe::with_control`]; on the wire `probe_sign` =
//! `efc_bus::schema::CLEAR_WITH_CONTROL`), the clear is released only when
//! its reading is in *and* a control command of its iteration or a later
//! one has been taken ([`Hold::control`]): the DM writer writes the two as
//! one DM state — one write, one settle and one plant computation fewer
//! per iteration, and the control update no longer waits behind the
//! clear's write. A clear that waited out [`HOLD_TIMEOUT_NS`] with its
//! reading in is applied alone (it is what the supervisor asked for), not
//! dropped.

use efc_bus::schema::NO_SEQ;
use std::collections::VecDeque;

/// How long a probe may be held at most [ns]: longer than any photodiode
/// integration the supervisor asks for; its own timeout is shorter.
pub const HOLD_TIMEOUT_NS: u64 = 60_000_000_000;

/// How long a reading is remembered for a held probe that arrives after
/// it [ns]. A restarted supervisor numbers its requests from 1 again: the
/// DM writer forgets the readings when it loses the supervisor
/// ([`Hold::clear`]), and a reading older than this never counts.
pub const READING_MEMORY_NS: u64 = 1_000_000_000;

/// Readings remembered at most.
const MEMORY: usize = 16;

/// Probes held at most (a supervisor has one or two in flight).
pub const MAX_HELD: usize = 8;

/// A probe command waiting for a reading.
#[derive(Debug, Clone, PartialEq)]
pub struct HeldProbe {
    /// The measurement request whose reading releases it.
    pub after_req: u64,
    /// The probe channel's sequence number of the command.
    pub seq: u64,
    /// The control iteration it belongs to.
    pub iteration: u64,
    /// Actuator heights [m] (validated on arrival).
    pub heights_m: Vec<f64>,
    /// When it arrived [ns, monotonic].
    pub since_ns: u64,
    /// Released only together with a control command of `iteration` or
    /// later, as well as by its reading (the probe's clear before the
    /// control update; `after_req` may then be `NO_SEQ`: no reading).
    pub with_control: bool,
}

/// A held probe and what it has been waiting for.
#[derive(Debug)]
struct Waiting {
    probe: HeldProbe,
    /// Its reading is in.
    read: bool,
    /// A control command of its iteration (or later) was taken.
    controlled: bool,
}

impl Waiting {
    fn ready(&self) -> bool {
        self.read && (self.controlled || !self.probe.with_control)
    }
}

/// The DM writer's held probe and the readings it has seen.
#[derive(Debug, Default)]
pub struct Hold {
    held: VecDeque<Waiting>,
    /// Recent readings: (req_seq, when seen [ns]).
    seen: VecDeque<(u64, u64)>,
    /// The control iteration of the newest control command taken (kept
    /// however long ago: a supervisor paused between its last reading and
    /// its clear may come back minutes later).
    last_control: Option<u64>,
}

impl Hold {
    /// Nothing held.
    pub fn new() -> Self {
        Self::default()
    }

    /// Whether a probe waits (then the DM writer should wake on readings).
    pub fn is_holding(&self) -> bool {
        !self.held.is_empty()
    }

    /// The probes waiting, oldest first.
    pub fn held(&self) -> impl Iterator<Item = &HeldProbe> {
        self.held.iter().map(|w| &w.probe)
    }

    /// A probe to hold, received at its `since_ns`. Returns `(released,
    /// dropped)`: `released` is the probe itself when what it waits for is
    /// already in (its reading seen, or `NO_SEQ`; and, with control, never
    /// on arrival: the control update comes after it); `dropped` is the
    /// oldest held probe, given up to stay within [`MAX_HELD`].
    pub fn offer(&mut self, probe: HeldProbe) -> (Option<HeldProbe>, Option<HeldProbe>) {
        self.forget(probe.since_ns);
        let read =
            probe.after_req == NO_SEQ || self.seen.iter().any(|&(r, _)| r == probe.after_req);
        // Its control update may have come first (a supervisor held up
        // between the last reading and the clear).
        let controlled = self.last_control == Some(probe.iteration);
        let w = Waiting {
            probe,
            read,
            controlled,
        };
        if w.ready() {
            return (Some(w.probe), None);
        }
        self.held.push_back(w);
        let dropped = (self.held.len() > MAX_HELD)
            .then(|| self.held.pop_front().map(|w| w.probe))
            .flatten();
        (None, dropped)
    }

    /// A reading of request `req_seq` was published at `t_ns` (seen by
    /// `now_ns`): the probe it releases, if one is held for it (a clear
    /// with control stays held until its control command).
    pub fn reading(&mut self, req_seq: u64, t_ns: u64, now_ns: u64) -> Option<HeldProbe> {
        self.forget(now_ns);
        if now_ns.saturating_sub(t_ns) <= READING_MEMORY_NS {
            self.seen.push_back((req_seq, t_ns));
            while self.seen.len() > MEMORY {
                self.seen.pop_front();
            }
        }
        let i = self
            .held
            .iter()
            .position(|w| !w.read && w.probe.after_req == req_seq)?;
        self.held[i].read = true;
        if self.held[i].ready() {
            self.held.remove(i).map(|w| w.probe)
        } else {
            None
        }
    }

    /// A control command of control iteration `iteration` was taken: the
    /// clears held with control for that iteration or an earlier one are
    /// controlled, and those whose reading is in are released (oldest
    /// first). The newest control's iteration is
    /// remembered: a clear of that iteration that arrives after it is
    /// controlled on arrival, however late.
    pub fn control(&mut self, iteration: u64) -> Vec<HeldProbe> {
        self.last_control = Some(iteration);
        for w in &mut self.held {
            if w.probe.with_control && w.probe.iteration <= iteration {
                w.controlled = true;
            }
        }
        let (go, keep): (Vec<_>, Vec<_>) = self.held.drain(..).partition(Waiting::ready);
        self.held = keep.into();
        go.into_iter().map(|w| w.probe).collect()
    }

    /// A probe command with sequence number `seq` is applied at once: the
    /// held probes older than it are superseded and returned.
    pub fn supersede(&mut self, seq: u64) -> Vec<HeldProbe> {
        let (old, keep): (Vec<_>, Vec<_>) = self.held.drain(..).partition(|w| w.probe.seq < seq);
        self.held = keep.into();
        old.into_iter().map(|w| w.probe).collect()
    }

    /// Drops the held probes and the readings seen (a watched daemon was
    /// lost: what it asked for no longer stands).
    pub fn clear(&mut self) -> Vec<HeldProbe> {
        self.seen.clear();
        self.last_control = None;
        self.held.drain(..).map(|w| w.probe).collect()
    }

    /// The held probes that have waited longer than [`HOLD_TIMEOUT_NS`]:
    /// `(dropped, apply)` — a clear with control whose reading is in is
    /// to be applied alone, every other one is dropped.
    pub fn expire(&mut self, now_ns: u64) -> (Vec<HeldProbe>, Vec<HeldProbe>) {
        let (old, keep): (Vec<_>, Vec<_>) = self
            .held
            .drain(..)
            .partition(|w| now_ns.saturating_sub(w.probe.since_ns) > HOLD_TIMEOUT_NS);
        self.held = keep.into();
        let (apply, dropped): (Vec<_>, Vec<_>) = old
            .into_iter()
            .partition(|w| w.probe.with_control && w.read);
        (
            dropped.into_iter().map(|w| w.probe).collect(),
            apply.into_iter().map(|w| w.probe).collect(),
        )
    }

    fn forget(&mut self, now_ns: u64) {
        self.seen
            .retain(|&(_, t)| now_ns.saturating_sub(t) <= READING_MEMORY_NS);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn probe(after_req: u64, seq: u64, since_ns: u64) -> HeldProbe {
        HeldProbe {
            after_req,
            seq,
            iteration: 3,
            heights_m: vec![seq as f64 * 1e-9; 4],
            since_ns,
            with_control: false,
        }
    }

    fn clear(after_req: u64, seq: u64, since_ns: u64) -> HeldProbe {
        HeldProbe {
            heights_m: vec![0.0; 4],
            with_control: true,
            ..probe(after_req, seq, since_ns)
        }
    }

    #[test]
    fn a_held_probe_waits_for_the_reading_of_its_request_only() {
        let mut h = Hold::new();
        assert_eq!(h.offer(probe(7, 2, 0)), (None, None));
        assert!(h.is_holding());
        assert_eq!(h.reading(6, 10, 10), None, "another request's reading");
        assert!(h.is_holding());
        assert_eq!(h.reading(7, 20, 20), Some(probe(7, 2, 0)));
        assert!(!h.is_holding());
        assert_eq!(h.reading(7, 30, 30), None, "released once");
    }

    #[test]
    fn each_held_probe_is_released_by_its_own_reading() {
        // The supervisor may send the probe after next before the DM
        // writer has taken the reading that releases the next one.
        let mut h = Hold::new();
        h.offer(probe(7, 2, 0));
        h.offer(probe(8, 3, 0));
        assert_eq!(h.reading(8, 5, 5), Some(probe(8, 3, 0)));
        assert_eq!(h.reading(7, 6, 6), Some(probe(7, 2, 0)));
        assert!(!h.is_holding());
        for i in 0..MAX_HELD as u64 + 1 {
            let (now, dropped) = h.offer(probe(100 + i, 10 + i, 0));
            assert_eq!(now, None);
            assert_eq!(dropped, (i == MAX_HELD as u64).then(|| probe(100, 10, 0)));
        }
        assert_eq!(h.held().count(), MAX_HELD);
    }

    #[test]
    fn a_reading_seen_first_releases_its_probe_on_arrival_within_the_memory() {
        let mut h = Hold::new();
        assert_eq!(h.reading(7, 1_000, 1_500), None);
        let (now, dropped) = h.offer(probe(7, 2, 2_000));
        assert_eq!(now, Some(probe(7, 2, 2_000)));
        assert_eq!(dropped, None);
        assert!(!h.is_holding());
        // Older than the memory: a restarted supervisor's request 8 is not
        // the reading of the previous one's request 8.
        h.reading(8, 0, 0);
        let late = READING_MEMORY_NS + 1;
        assert_eq!(h.offer(probe(8, 3, late)).0, None);
        // A reading published long before it is seen is not remembered.
        h.reading(9, 0, late);
        assert_eq!(h.offer(probe(9, 4, late)).0, None);
        assert_eq!(h.held().count(), 2);
    }

    #[test]
    fn an_immediate_probe_supersedes_older_held_ones_only() {
        let mut h = Hold::new();
        h.offer(probe(7, 2, 0));
        h.offer(probe(8, 3, 0));
        assert_eq!(h.supersede(2), vec![], "an older immediate command");
        assert_eq!(h.supersede(3), vec![probe(7, 2, 0)]);
        assert!(h.is_holding());
        assert_eq!(h.supersede(4), vec![probe(8, 3, 0)]);
        assert!(!h.is_holding());
    }

    #[test]
    fn loss_and_timeout_drop_the_hold() {
        let mut h = Hold::new();
        h.reading(5, 0, 0);
        h.offer(probe(7, 2, 0));
        assert_eq!(h.clear(), vec![probe(7, 2, 0)]);
        // The readings seen before the loss no longer release anything.
        assert_eq!(h.offer(probe(5, 3, 1)).0, None);
        assert_eq!(h.expire(HOLD_TIMEOUT_NS), (vec![], vec![]));
        assert_eq!(
            h.expire(HOLD_TIMEOUT_NS + 2),
            (vec![probe(5, 3, 1)], vec![])
        );
        assert!(!h.is_holding());
    }

    #[test]
    fn a_clear_with_control_waits_for_its_reading_and_the_control_update() {
        let mut h = Hold::new();
        assert_eq!(h.offer(clear(7, 4, 0)), (None, None));
        // A control of an earlier iteration (a late answer) does not count.
        assert_eq!(h.control(2), vec![]);
        assert_eq!(h.reading(7, 10, 10), None, "the reading alone");
        assert!(h.is_holding());
        assert_eq!(h.control(3), vec![clear(7, 4, 0)]);
        assert!(!h.is_holding());
        // The control first, then the reading (no order is assumed).
        h.offer(clear(8, 5, 20));
        assert_eq!(h.control(4), vec![]);
        assert_eq!(h.reading(8, 30, 30), Some(clear(8, 5, 20)));
        // One that waits for no reading: the control alone releases it.
        let mut h = Hold::new();
        assert_eq!(h.offer(clear(NO_SEQ, 6, 40)), (None, None));
        assert_eq!(h.control(3), vec![clear(NO_SEQ, 6, 40)]);
    }

    #[test]
    fn a_clear_after_its_control_update_goes_with_its_reading() {
        // The supervisor held up between the last reading and the clear:
        // the control update came first (the DM applied it with the probe
        // on); the clear is not held for another one.
        let mut h = Hold::new();
        assert_eq!(h.control(3), vec![]);
        assert_eq!(h.offer(clear(7, 4, 20)), (None, None));
        assert_eq!(h.reading(7, 30, 30), Some(clear(7, 4, 20)));
        // Its reading in too: released on arrival.
        h.reading(8, 40, 40);
        assert_eq!(h.offer(clear(8, 5, 50)).0, Some(clear(8, 5, 50)));
        // However long the supervisor was paused in between (tests/claims.rs
        // pauses 1.5 s; with a memory of 1 s the clear waited for a control
        // that had come, and the run stalled).
        let mut h = Hold::new();
        h.control(3);
        let late = 100 * READING_MEMORY_NS;
        assert_eq!(
            h.offer(clear(NO_SEQ, 6, late)).0,
            Some(clear(NO_SEQ, 6, late))
        );
        // A control of another iteration does not count (a new run numbers
        // its iterations from 0 again).
        let mut h = Hold::new();
        h.control(2);
        assert_eq!(h.offer(clear(NO_SEQ, 6, 10)), (None, None));
    }

    #[test]
    fn a_clear_with_control_is_superseded_or_applied_alone_when_it_times_out() {
        let mut h = Hold::new();
        h.offer(clear(7, 4, 0));
        assert_eq!(h.supersede(5), vec![clear(7, 4, 0)], "a retry's clear");
        // Its reading in, no control within the timeout: applied alone;
        // without its reading: dropped, as any held probe.
        h.offer(clear(8, 6, 0));
        h.offer(clear(9, 7, 0));
        h.reading(8, 1, 1);
        let t = HOLD_TIMEOUT_NS + 1;
        assert_eq!(h.expire(t), (vec![clear(9, 7, 0)], vec![clear(8, 6, 0)]));
        assert!(!h.is_holding());
    }
}
