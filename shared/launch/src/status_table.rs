//! The daemons' table of `efcctl status`: a row per daemon heard on the
//! bus, then one per daemon only in the launcher's records ([`rows`]).

use crate::instance::ConfigDigest;
use crate::state::Record;
use efc_bus::DaemonHealth;
use std::collections::{BTreeMap, BTreeSet};

/// One daemon of `efcctl status`: heard on the bus, or only in the
/// launcher's records.
#[derive(Debug, Clone, PartialEq)]
pub struct Row {
    /// The daemon (`efc-dm`).
    pub name: String,
    /// Its liveness's label, or `unheard`.
    pub state: &'static str,
    /// The age of its last heartbeat [ms].
    pub age_ms: Option<f64>,
    /// Its process.
    pub pid: Option<u32>,
    /// Its restarts (the launcher's count, or the heartbeats').
    pub restarts: u32,
    /// The configuration digest its heartbeat states.
    pub digest: Option<ConfigDigest>,
    /// The launcher's state of an unheard daemon.
    pub launcher_state: Option<String>,
}

/// The rows of the daemons of `report`, then of those only in `records`.
pub fn rows(report: &[DaemonHealth], records: &BTreeMap<String, Record>) -> Vec<Row> {
    let heard: BTreeSet<&str> = report.iter().map(|d| d.name.as_str()).collect();
    let mut v: Vec<Row> = report
        .iter()
        .map(|d| Row {
            name: d.name.clone(),
            state: d.liveness.label(),
            age_ms: d.age.map(|a| a.as_secs_f64() * 1e3),
            pid: d.last.map(|h| h.pid),
            restarts: records.get(&d.name).map_or(d.restarts, |r| r.restarts),
            digest: d.last.map(|h| ConfigDigest(h.config_sha256)),
            launcher_state: None,
        })
        .collect();
    v.extend(
        records
            .values()
            .filter(|r| !heard.contains(r.name.as_str()))
            .map(|r| Row {
                name: r.name.clone(),
                state: "unheard",
                age_ms: None,
                pid: r.pid,
                restarts: r.restarts,
                digest: None,
                launcher_state: Some(r.state.clone()),
            }),
    );
    v
}

/// The table of the daemons of `efcctl status` (a header, a line a row).
pub fn table(rows: &[Row]) -> String {
    let dash = |s: Option<String>| s.unwrap_or_else(|| "-".into());
    let line = |c: [&str; 6]| {
        format!(
            "{:<24} {:<8} {:>10} {:>8} {:>8}  {:<16}",
            c[0], c[1], c[2], c[3], c[4], c[5]
        )
    };
    let mut s = line([
        "daemon",
        "state",
        "age [ms]",
        "pid",
        "restarts",
        "config sha256",
    ]);
    s.push('\n');
    for r in rows {
        let age = dash(r.age_ms.map(|a| format!("{a:.1}")));
        let pid = dash(r.pid.map(|p| p.to_string()));
        let digest = dash(r.digest.map(|d| d.to_string()));
        s.push_str(&line([
            &r.name,
            r.state,
            &age,
            &pid,
            &r.restarts.to_string(),
            &digest,
        ]));
        if let Some(l) = &r.launcher_state {
            s.push_str(&format!("   (launcher: {l})"));
        }
        s.push('\n');
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    #[test]
    fn unheard_daemons_come_from_the_records_and_records_count_restarts() {
        let rec = |name: &str, restarts| Record {
            name: name.into(),
            pid: Some(9),
            restarts,
            state: "running".into(),
        };
        let records: BTreeMap<String, Record> = [rec("efc-dm", 2), rec("efc-plant", 1)]
            .into_iter()
            .map(|r| (r.name.clone(), r))
            .collect();
        let heard = DaemonHealth {
            name: "efc-dm".into(),
            liveness: efc_bus::Liveness::Unknown,
            age: Some(Duration::from_micros(1500)),
            deadline: Duration::from_secs(1),
            last: None,
            restarts: 0,
        };
        let r = rows(&[heard], &records);
        assert_eq!(r.len(), 2);
        assert_eq!((r[0].restarts, r[0].age_ms), (2, Some(1.5)));
        assert_eq!(r[1].state, "unheard");
        let t = table(&r);
        let lines: Vec<&str> = t.lines().collect();
        assert!(
            lines[0].starts_with("daemon                   state"),
            "{t}"
        );
        assert!(lines[1].contains("       1.5        -        2  -"), "{t}");
        assert!(lines[2].ends_with("   (launcher: running)"), "{t}");
    }
}
