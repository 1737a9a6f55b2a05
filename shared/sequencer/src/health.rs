//! The run's health policy: which daemons a run needs, which of them hold
//! state of the run, and what a health report means for the run — pure
//! functions of the monitor's report.

use std::collections::BTreeMap;
use std::time::Duration;

use efc_bus::{DaemonHealth, Liveness};

use crate::observer;

/// The daemons a run depends on, by node name.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Needs {
    /// Needed in every mode.
    pub always: Vec<String>,
    /// Needed in pixel mode as well (the camera).
    pub pixel: Vec<String>,
    /// Of the needed, those that hold state of the run (the estimator: the
    /// command it linearises at; the controller: the command it corrects):
    /// their restart ends the run instead of restarting the iteration.
    pub stateful: Vec<String>,
}

impl Needs {
    /// Whether daemon `name` is needed by a run in pixel mode (`pixel`) or
    /// fiber mode.
    pub fn needs(&self, name: &str, pixel: bool) -> bool {
        self.always.iter().any(|n| n == name) || (pixel && self.pixel.iter().any(|n| n == name))
    }

    /// The needed daemons of a run, in order.
    pub fn of_run(&self, pixel: bool) -> impl Iterator<Item = &str> {
        let extra: &[String] = if pixel { &self.pixel } else { &[] };
        self.always.iter().chain(extra).map(String::as_str)
    }
}

/// What a report says of the needed daemons.
#[derive(Debug, Default, Clone, PartialEq, Eq)]
pub struct Verdict {
    /// Needed daemons not alive, each as "name (meaning)".
    pub sick: Vec<String>,
    /// Needed daemons that restarted since the last report (alive again,
    /// but they lost what they were doing).
    pub restarted: Vec<String>,
}

/// Reads `report` for a run (`pixel`: in pixel mode): the sick and the
/// restarted among the needed daemons; `restarts` holds the restart counts
/// of the last report and is updated.
pub fn verdict(
    report: &[DaemonHealth],
    needs: &Needs,
    pixel: bool,
    restarts: &mut BTreeMap<String, u32>,
) -> Verdict {
    let sick = needs
        .of_run(pixel)
        .filter_map(|n| {
            let l = report
                .iter()
                .find(|d| d.name == n)
                .map_or(Liveness::Unknown, |d| d.liveness);
            (l != Liveness::Alive).then(|| format!("{n} ({})", l.meaning()))
        })
        .collect();
    let mut restarted = Vec::new();
    for d in report.iter().filter(|d| needs.needs(&d.name, pixel)) {
        let before = restarts.insert(d.name.clone(), d.restarts);
        if before.is_some_and(|b| d.restarts > b) {
            restarted.push(d.name.clone());
        }
    }
    Verdict { sick, restarted }
}

/// What the run's observer's heartbeat says.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Observed {
    /// It is there (or not heard from yet, within the deadline).
    Present,
    /// It let go of the run on purpose: forget it.
    Detached,
    /// Its heartbeat is overdue: the loop waits for it ("efcctl run (…)").
    Overdue(String),
    /// The run ends, for this reason.
    Lost(String),
}

/// The observer `name`'s state in `report`, `since` the run started
/// (`elapsed` ago).
pub fn observed(report: &[DaemonHealth], name: &str, elapsed: Duration) -> Observed {
    let d = report.iter().find(|d| d.name == name);
    let pid = d
        .and_then(|d| d.last)
        .map_or("unknown".to_string(), |h| h.pid.to_string());
    match d.map(|d| (d.liveness, d.last.map(|h| h.state))) {
        Some((_, Some(observer::DETACHED))) => {
            tracing::info!("{name} (pid {pid}) let go of the run: the operator holds it");
            Observed::Detached
        }
        Some((Liveness::Dead, _)) => {
            tracing::warn!("the run's efcctl run (pid {pid}) is gone: the run ends");
            Observed::Lost(format!(
                "its efcctl run (pid {pid}) is gone: the loop stops (the DM keeps its last correction)"
            ))
        }
        Some((Liveness::Silent, _)) => {
            Observed::Overdue(format!("efcctl run (pid {pid}, heartbeat overdue)"))
        }
        Some((Liveness::Alive, _)) => Observed::Present,
        _ if elapsed > observer::DEADLINE => Observed::Lost(format!(
            "no heartbeat from its efcctl run ({name}) within {} s: the loop stops",
            observer::DEADLINE.as_secs()
        )),
        _ => Observed::Present,
    }
}
