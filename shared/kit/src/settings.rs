//! Following the loop's parameters (`control/params`, `efcctl set`) in a
//! daemon that applies them: each message says from which iteration on,
//! and the daemon asks, at each iteration it works on, which one is due.

use efc_bus::schema::LoopParams;
use efc_wfsc::settings::LoopSettings;

/// The `control/params` received and not yet due, and the last applied.
#[derive(Debug, Default)]
pub struct ParamsFollower {
    pending: Vec<LoopParams>,
    applied: Option<u64>,
}

impl ParamsFollower {
    /// Nothing received yet.
    pub fn new() -> Self {
        Self::default()
    }

    /// Takes in message `p` (in any order; an older or repeated `seq` than
    /// the last applied is dropped). A `seq` of 0 is a (re)started
    /// supervisor's configuration: the numbering starts again from it.
    pub fn take(&mut self, p: LoopParams) {
        if p.seq == 0 {
            self.pending.clear();
            self.applied = None;
        }
        if self.applied.is_none_or(|a| p.seq > a) {
            self.pending.push(p);
        }
    }

    /// The settings to apply at iteration `it`: the newest received with
    /// `from_iteration` ≤ `it` not applied yet (None: keep what is in
    /// force), and its `seq`. Those older than it are dropped with it.
    pub fn due(&mut self, it: u64) -> Option<(u64, LoopSettings)> {
        let newest = (self.pending.iter())
            .filter(|p| p.from_iteration <= it)
            .max_by_key(|p| p.seq)
            .copied()?;
        self.pending.retain(|p| p.seq > newest.seq);
        self.applied = Some(newest.seq);
        Some((newest.seq, settings_of(&newest)))
    }
}

/// The loop settings message `p` states.
pub fn settings_of(p: &LoopParams) -> LoopSettings {
    LoopSettings {
        gain: p.gain,
        log10reg: (!p.log10reg.is_nan()).then_some(p.log10reg),
        probe_min_nm: p.probe_min_nm,
        probe_max_nm: p.probe_max_nm,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params(seq: u64, from: u64, gain: f64) -> LoopParams {
        LoopParams {
            seq,
            from_iteration: from,
            gain,
            log10reg: f64::NAN,
            probe_min_nm: 0.1,
            probe_max_nm: 10.0,
            ..Default::default()
        }
    }

    /// A message applies from its iteration on, once; the newest due wins
    /// and the older are dropped; a stale one (older than the last
    /// applied) is ignored.
    #[test]
    fn the_newest_due_applies_once() {
        let mut f = ParamsFollower::new();
        f.take(params(0, 0, 1.0));
        f.take(params(1, 5, 0.5));
        let (seq, s) = f.due(0).unwrap();
        assert_eq!((seq, s.gain, s.log10reg), (0, 1.0, None));
        assert!(f.due(3).is_none(), "seq 1 is from iteration 5");
        assert_eq!(f.due(5).map(|d| d.0), Some(1));
        assert!(f.due(6).is_none(), "applied once");
        f.take(params(3, 7, 0.3));
        f.take(params(2, 7, 0.4));
        assert_eq!(f.due(7).map(|d| (d.0, d.1.gain)), Some((3, 0.3)));
        f.take(params(2, 7, 0.4));
        assert!(f.due(9).is_none(), "older than the last applied");
        // A restarted supervisor numbers from 0 again.
        f.take(params(0, 0, 1.0));
        f.take(params(1, 2, 0.7));
        assert_eq!(f.due(1).map(|d| (d.0, d.1.gain)), Some((0, 1.0)));
        assert_eq!(f.due(2).map(|d| (d.0, d.1.gain)), Some((1, 0.7)));
    }
}
