//! `efcctl up`, `down` and `status` with `--systemd`: the daemons as the
//! units `efcctl install` wrote, through `systemctl` ([`efc_launch::systemd`]).

use crate::InputError;
use crate::bus::BusOpts;
use crate::launch::{UpArgs, say_alive, timeout_s};
use efc_launch::alive;
use efc_launch::systemd::{self, Action, TARGET, UnitState};
use std::path::PathBuf;
use std::time::{Duration, Instant};

/// How long `efcctl down` waits for the daemons to stop.
pub const DOWN_TIMEOUT: Duration = Duration::from_secs(30);

/// `opts` with `--config` defaulting to the units' configuration, which
/// must exist.
pub fn systemd_opts(opts: &BusOpts) -> Result<BusOpts, InputError> {
    let mut opts = opts.clone();
    let default = opts.config.is_none();
    let config = opts
        .config
        .get_or_insert_with(|| PathBuf::from(systemd::INSTALLED_CONFIG));
    if !config.is_file() {
        return Err(InputError(format!(
            "configuration {} not found{}",
            config.display(),
            if default {
                " (the units' configuration, which `efcctl install` writes); give --config FILE"
            } else {
                ""
            }
        )));
    }
    Ok(opts)
}

/// `efcctl up --systemd`: `systemctl start efc.target`, then the heartbeats.
pub fn up(a: &UpArgs) -> anyhow::Result<()> {
    if !a.only.is_empty() {
        return Err(InputError(
            "--only does not go with --systemd: efc.target starts the daemons it wants \
             (`systemctl start efc-<daemon>` starts one)"
                .into(),
        )
        .into());
    }
    let timeout = timeout_s(a)?;
    let opts = systemd_opts(&a.opts)?;
    let (params, sizing) = opts.resolve()?;
    println!(
        "systemctl {}",
        systemd::systemctl_args(Action::Start).join(" ")
    );
    // Blocks until every unit the target wants told systemd READY (its
    // services open, its first heartbeat sent) or failed. The bus is
    // opened after: the daemons (user efc) must create its services, not
    // efcctl (maybe root, whose files they could not open); heartbeats are
    // periodic, so none is missed.
    systemd::systemctl(Action::Start)?;
    let states = systemd::states()?;
    let failed: Vec<&UnitState> = states
        .iter()
        .skip(1)
        .filter(|u| u.load_state == "loaded" && !u.is_up())
        .collect();
    if let Some(first) = failed.first() {
        let list: Vec<String> = failed
            .iter()
            .map(|u| format!("{} ({}/{})", u.id, u.active_state, u.sub_state))
            .collect();
        anyhow::bail!(
            "started {TARGET} but not {}; `systemctl status {}` and `journalctl -u {}` say why",
            list.join(", "),
            first.id,
            first.id
        );
    }
    let names: Vec<&str> = states
        .iter()
        .skip(1)
        .filter(|u| u.is_up())
        .map(UnitState::daemon)
        .collect();
    if names.is_empty() {
        anyhow::bail!(
            "{TARGET} started no daemon: are the units installed (`efcctl install`, \
             `systemctl daemon-reload`)?"
        );
    }
    let (_bus, mut mon) =
        alive::monitor(&params, sizing, "efcctl-up", &names, Duration::from_secs(1))?;
    let late = |missing: &[&str]| {
        anyhow::anyhow!(
            "started by systemd but no heartbeat alive after {timeout} s: {}; \
             `journalctl -u {}` shows its log (`efcctl down --systemd` stops them)",
            missing.join(", "),
            missing
                .first()
                .map_or("efc-*".into(), |m| format!("{m}.service"))
        )
    };
    alive::wait_alive(&mut mon, &names, timeout, say_alive, || Ok(()), late)?;
    println!(
        "all {} daemons of instance {} alive under systemd; `efcctl status --systemd` shows them, \
         `efcctl down --systemd` stops them",
        names.len(),
        params.instance
    );
    Ok(())
}

/// `efcctl down --systemd`: `systemctl stop efc.target`, then wait until
/// no unit runs (systemctl returns once the target is stopped; its units
/// stop after it, the DM writer and the plant last).
pub fn down() -> anyhow::Result<()> {
    println!(
        "systemctl {}",
        systemd::systemctl_args(Action::Stop).join(" ")
    );
    systemd::systemctl(Action::Stop)?;
    let end = Instant::now() + DOWN_TIMEOUT;
    loop {
        let states = systemd::states()?;
        let running: Vec<&UnitState> = states
            .iter()
            .skip(1)
            .filter(|u| {
                matches!(
                    u.active_state.as_str(),
                    "active" | "activating" | "deactivating" | "reloading"
                )
            })
            .collect();
        if running.is_empty() {
            let failed: Vec<&str> = states
                .iter()
                .skip(1)
                .filter(|u| u.active_state == "failed")
                .map(|u| u.id.as_str())
                .collect();
            println!("stopped: no unit of {TARGET} running");
            if !failed.is_empty() {
                println!(
                    "  failed before or while stopping: {} (`systemctl status` says why; \
                     `systemctl reset-failed` clears it)",
                    failed.join(", ")
                );
            }
            return Ok(());
        }
        if Instant::now() >= end {
            let list: Vec<String> = running
                .iter()
                .map(|u| format!("{} ({})", u.id, u.active_state))
                .collect();
            anyhow::bail!(
                "still running {} s after `systemctl stop {TARGET}`: {}",
                DOWN_TIMEOUT.as_secs(),
                list.join(", ")
            );
        }
        std::thread::sleep(Duration::from_millis(200));
    }
}
