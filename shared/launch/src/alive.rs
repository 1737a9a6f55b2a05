//! Waiting for an instance's daemons on the bus: until each heartbeat is
//! alive ([`wait_alive`]), or for the configuration digest each states
//! ([`heard_digests`]).

use efc_bus::roster::Daemon;
use efc_bus::{Bus, BusError, BusParams, Liveness, Monitor, Sizing};
use std::collections::BTreeSet;
use std::time::{Duration, Instant};

/// A node of this process on the bus of `params` (named `<role>-<pid>`)
/// and its monitor watching `names` with `deadline`; the bus is returned
/// to outlive the monitor.
pub fn monitor(
    params: &BusParams,
    sizing: Sizing,
    role: &str,
    names: &[&str],
    deadline: Duration,
) -> Result<(Bus, Monitor), BusError> {
    let bus = Bus::open(params, &format!("{role}-{}", std::process::id()), sizing)?;
    let mut mon = Monitor::new(&bus)?;
    for n in names {
        mon.watch(n, deadline);
    }
    Ok((bus, mon))
}

/// Waits until every daemon of `names` has a heartbeat alive on `mon`'s
/// bus, calling `on_alive(name, pid)` as each comes alive. `check` runs
/// each round (its error ends the wait); `late` makes the error after
/// `timeout_s` [s] with the daemons still missing.
pub fn wait_alive<E: From<BusError>>(
    mon: &mut Monitor,
    names: &[&str],
    timeout_s: f64,
    mut on_alive: impl FnMut(&str, Option<u32>),
    mut check: impl FnMut() -> Result<(), E>,
    late: impl Fn(&[&str]) -> E,
) -> Result<(), E> {
    let end = Instant::now() + Duration::from_secs_f64(timeout_s);
    let mut alive = BTreeSet::new();
    loop {
        let report = mon.poll()?;
        for n in names {
            if let Some(d) = report.iter().find(|d| d.name == *n)
                && d.liveness == Liveness::Alive
                && alive.insert(*n)
            {
                on_alive(n, d.last.map(|h| h.pid));
            }
        }
        if alive.len() == names.len() {
            return Ok(());
        }
        check()?;
        let now = Instant::now();
        if now >= end {
            let missing: Vec<&str> = names
                .iter()
                .copied()
                .filter(|n| !alive.contains(n))
                .collect();
            return Err(late(&missing));
        }
        mon.wait((end - now).min(Duration::from_millis(100)))?;
    }
}

/// The configuration digest (SHA-256) each daemon of the roster heard on
/// `mon`'s bus states, listening until each of `expected` was heard or
/// `listen` passed.
pub fn heard_digests(
    mon: &mut Monitor,
    expected: &[&str],
    listen: Duration,
) -> Result<Vec<(String, [u8; 32])>, BusError> {
    let end = Instant::now() + listen;
    loop {
        let heard: Vec<(String, [u8; 32])> = mon
            .poll()?
            .into_iter()
            .filter(|d| Daemon::from_name(&d.name).is_some_and(Daemon::is_launched))
            .filter_map(|d| d.last.map(|h| (d.name, h.config_sha256)))
            .collect();
        let now = Instant::now();
        if now >= end
            || expected
                .iter()
                .all(|e| heard.iter().any(|(n, _)| n.as_str() == *e))
        {
            return Ok(heard);
        }
        mon.wait((end - now).min(Duration::from_millis(50)))?;
    }
}
