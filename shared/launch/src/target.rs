//! `efcctl up` and `down` with `--systemd`: starting and stopping
//! `efc.target` through `systemctl` ([`crate::systemd`]) and waiting for
//! its daemons, their heartbeats at the start, their end at the stop.

use crate::LaunchError;
use crate::alive;
use crate::down::DOWN_TIMEOUT;
use crate::systemd::{self, Action, TARGET, UnitState};
use efc_bus::{BusParams, Sizing};
use std::time::{Duration, Instant};

/// `systemctl start efc.target`; the daemons it started. It blocks until
/// every unit the target wants told systemd READY (its services open, its
/// first heartbeat sent) or failed.
pub fn start() -> Result<Vec<String>, LaunchError> {
    systemd::systemctl(Action::Start)?;
    started(&systemd::states()?)
}

/// The daemons up in `states` (the target first, then its units) after a
/// start; an error names the loaded units that are not, or says that no
/// unit is.
pub fn started(states: &[UnitState]) -> Result<Vec<String>, LaunchError> {
    let units = states.get(1..).unwrap_or_default();
    let failed: Vec<&UnitState> = units
        .iter()
        .filter(|u| u.load_state == "loaded" && !u.is_up())
        .collect();
    if let Some(first) = failed.first() {
        let list: Vec<String> = failed
            .iter()
            .map(|u| format!("{} ({}/{})", u.id, u.active_state, u.sub_state))
            .collect();
        return Err(LaunchError::Failed(format!(
            "started {TARGET} but not {}; `systemctl status {}` and `journalctl -u {}` say why",
            list.join(", "),
            first.id,
            first.id
        )));
    }
    let names: Vec<String> = units
        .iter()
        .filter(|u| u.is_up())
        .map(|u| u.daemon().to_string())
        .collect();
    if names.is_empty() {
        return Err(LaunchError::Failed(format!(
            "{TARGET} started no daemon: are the units installed (`efcctl install`, \
             `systemctl daemon-reload`)?"
        )));
    }
    Ok(names)
}

/// Waits up to `timeout_s` [s] until the heartbeat of each daemon of
/// `names` is alive on the bus of `params`, calling `on_alive(name, pid)`
/// as each is. The bus is opened after the start: the daemons (user efc)
/// must create its services, not efcctl (maybe root, whose files they
/// could not open); heartbeats are periodic, so none is missed.
pub fn wait_alive(
    params: &BusParams,
    sizing: Sizing,
    names: &[&str],
    timeout_s: f64,
    on_alive: impl FnMut(&str, Option<u32>),
) -> Result<(), LaunchError> {
    let (_bus, mut mon) =
        alive::monitor(params, sizing, "efcctl-up", names, Duration::from_secs(1))?;
    let late = |missing: &[&str]| {
        LaunchError::Failed(format!(
            "started by systemd but no heartbeat alive after {timeout_s} s: {}; \
             `journalctl -u {}` shows its log (`efcctl down --systemd` stops them)",
            missing.join(", "),
            missing
                .first()
                .map_or("efc-*".into(), |m| format!("{m}.service"))
        ))
    };
    alive::wait_alive(&mut mon, names, timeout_s, on_alive, || Ok(()), late)
}

/// `systemctl stop efc.target`, then a wait of up to [`DOWN_TIMEOUT`] until
/// no unit runs (systemctl returns once the target is stopped; its units
/// stop after it, the DM writer and the plant last). The units that failed.
pub fn stop() -> Result<Vec<String>, LaunchError> {
    systemd::systemctl(Action::Stop)?;
    let end = Instant::now() + DOWN_TIMEOUT;
    loop {
        let states = systemd::states()?;
        let running = running(&states);
        if running.is_empty() {
            return Ok(failed(&states));
        }
        if Instant::now() >= end {
            return Err(LaunchError::Failed(format!(
                "still running {} s after `systemctl stop {TARGET}`: {}",
                DOWN_TIMEOUT.as_secs(),
                running.join(", ")
            )));
        }
        std::thread::sleep(Duration::from_millis(200));
    }
}

/// The units of `states` (after the target) that run or are starting or
/// stopping, as `id (active state)`.
pub fn running(states: &[UnitState]) -> Vec<String> {
    states
        .iter()
        .skip(1)
        .filter(|u| {
            matches!(
                u.active_state.as_str(),
                "active" | "activating" | "deactivating" | "reloading"
            )
        })
        .map(|u| format!("{} ({})", u.id, u.active_state))
        .collect()
}

/// The units of `states` (after the target) that failed.
pub fn failed(states: &[UnitState]) -> Vec<String> {
    states
        .iter()
        .skip(1)
        .filter(|u| u.active_state == "failed")
        .map(|u| u.id.clone())
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn unit(id: &str, load: &str, active: &str) -> UnitState {
        UnitState {
            id: id.into(),
            load_state: load.into(),
            active_state: active.into(),
            sub_state: "x".into(),
            ..UnitState::default()
        }
    }

    #[test]
    fn a_start_names_the_units_that_did_not_come_up() {
        let target = unit(TARGET, "loaded", "active");
        let dm = unit("efc-dm.service", "loaded", "active");
        let gone = unit("efc-recorder.service", "not-found", "inactive");
        let states = [target.clone(), dm.clone(), gone.clone()];
        assert_eq!(started(&states).unwrap(), ["efc-dm"]);
        let bad = unit("efc-plant.service", "loaded", "failed");
        let e = started(&[target.clone(), bad, dm]).unwrap_err().to_string();
        assert!(
            e.starts_with("started efc.target but not efc-plant.service (failed/x)"),
            "{e}"
        );
        let e = started(&[target, gone]).unwrap_err().to_string();
        assert!(e.contains("started no daemon"), "{e}");
        assert!(started(&[]).is_err());
    }

    #[test]
    fn a_stop_waits_for_the_units_and_names_the_failed() {
        let states = [
            unit(TARGET, "loaded", "active"),
            unit("efc-dm.service", "loaded", "deactivating"),
            unit("efc-plant.service", "loaded", "failed"),
            unit("efc-camera.service", "loaded", "inactive"),
        ];
        assert_eq!(running(&states), ["efc-dm.service (deactivating)"]);
        assert_eq!(failed(&states), ["efc-plant.service"]);
        assert!(running(&states[2..]).is_empty());
    }
}
