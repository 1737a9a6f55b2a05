//! The DM writer's watch over the daemons that command the DM (`[dm]
//! watch`): when one of them is lost, the commands it left on the DM are
//! followed up by nobody, so the DM goes to its safe state and holds every
//! command until all of them are alive again.
//!
//! Rules (time injected as `now_ns`, CLOCK_MONOTONIC [ns]; the health
//! comes from efc-bus's monitor, which applies the deadline to each
//! heartbeat):
//!
//! 1. a watched daemon seen alive once and now silent, dead or unknown is
//!    a loss (a transient silence too: the commander may be hung);
//! 2. a watched daemon never heard alive by one deadline after the watch
//!    started (the DM writer's start-up) is a loss as well: a commander
//!    that never comes up, or a deadline too short to ever see it alive,
//!    is not "not yet armed";
//! 3. a loss is reported once, when it begins; it clears when every
//!    watched daemon is alive.

use efc_bus::{DaemonHealth, Liveness};
use std::collections::BTreeMap;
use std::time::Duration;

/// The watch over the daemons `[dm] watch` names.
#[derive(Debug, Clone)]
pub struct Watch {
    names: Vec<String>,
    deadline_ns: u64,
    start_ns: u64,
    /// Per watched daemon: ever seen alive.
    seen: BTreeMap<String, bool>,
    lost: bool,
}

impl Watch {
    /// A watch over `names` with the heartbeat `deadline` the monitor
    /// applies, started at `start_ns` [ns].
    pub fn new(names: &[String], deadline: Duration, start_ns: u64) -> Self {
        Watch {
            names: names.to_vec(),
            deadline_ns: u64::try_from(deadline.as_nanos()).unwrap_or(u64::MAX),
            start_ns,
            seen: names.iter().map(|n| (n.clone(), false)).collect(),
            lost: false,
        }
    }

    /// Whether a watched daemon is lost (commands are held).
    pub fn is_lost(&self) -> bool {
        self.lost
    }

    /// Takes the monitor's `report` at `now_ns`; returns why, when a loss
    /// begins (rules 1 and 2). Clears the loss once every watched daemon
    /// is alive (rule 3).
    pub fn update(&mut self, report: &[DaemonHealth], now_ns: u64) -> Option<String> {
        let liveness = |name: &str| {
            report
                .iter()
                .find(|d| d.name == name)
                .map_or(Liveness::Unknown, |d| d.liveness)
        };
        let waited = now_ns.saturating_sub(self.start_ns) > self.deadline_ns;
        let mut newly = None;
        for name in &self.names {
            let l = liveness(name);
            let ever = self.seen.entry(name.clone()).or_insert(false);
            *ever |= l == Liveness::Alive;
            let why = if *ever && l != Liveness::Alive {
                Some(format!("{name} is {l:?} ({})", l.meaning()))
            } else if !*ever && waited {
                Some(format!(
                    "{name} never heard within {:?} (the watch deadline) of the DM writer's start",
                    Duration::from_nanos(self.deadline_ns)
                ))
            } else {
                None
            };
            if let Some(why) = why
                && !self.lost
            {
                self.lost = true;
                newly = Some(why);
            }
        }
        if self.lost && newly.is_none() && self.names.iter().all(|n| liveness(n) == Liveness::Alive)
        {
            tracing::info!("watched daemons alive again: accepting commands");
            self.lost = false;
        }
        newly
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    fn health(name: &str, liveness: Liveness) -> DaemonHealth {
        DaemonHealth {
            name: name.into(),
            liveness,
            age: None,
            deadline: Duration::from_millis(300),
            last: None,
            restarts: 0,
        }
    }

    fn watch() -> Watch {
        Watch::new(
            &["efc-supervisor".to_string(), "efc-controller".to_string()],
            Duration::from_millis(300),
            1000 * MS,
        )
    }

    /// Rule 2: a commander never heard is a loss one deadline after the
    /// start, not before, and the loss clears when both are alive.
    #[test]
    fn a_daemon_never_heard_is_lost_one_deadline_after_start() {
        let mut w = watch();
        let report = [health("efc-supervisor", Liveness::Alive)];
        assert_eq!(w.update(&report, 1000 * MS), None);
        assert_eq!(
            w.update(&report, 1300 * MS),
            None,
            "not before the deadline"
        );
        let why = w.update(&report, 1301 * MS).expect("a loss");
        assert!(why.contains("efc-controller never heard"), "{why}");
        assert!(w.is_lost());
        assert_eq!(w.update(&report, 1400 * MS), None, "reported once");
        assert!(w.is_lost());
        let both = [
            health("efc-supervisor", Liveness::Alive),
            health("efc-controller", Liveness::Alive),
        ];
        assert_eq!(w.update(&both, 1500 * MS), None);
        assert!(!w.is_lost());
    }

    /// Rule 1: seen alive, then silent (a stopped process) or dead.
    #[test]
    fn a_daemon_seen_alive_then_silent_or_dead_is_lost() {
        for bad in [Liveness::Silent, Liveness::Dead, Liveness::Unknown] {
            let mut w = watch();
            let both = [
                health("efc-supervisor", Liveness::Alive),
                health("efc-controller", Liveness::Alive),
            ];
            assert_eq!(w.update(&both, 1010 * MS), None);
            let one = [
                health("efc-supervisor", bad),
                health("efc-controller", Liveness::Alive),
            ];
            let why = w.update(&one, 1020 * MS).expect("a loss");
            assert!(why.starts_with("efc-supervisor is"), "{why}");
            assert!(w.is_lost());
        }
    }

    /// Nothing watched: never lost.
    #[test]
    fn an_empty_watch_never_loses() {
        let mut w = Watch::new(&[], Duration::from_millis(300), 0);
        assert_eq!(w.update(&[], 10_000 * MS), None);
        assert!(!w.is_lost());
    }
}
