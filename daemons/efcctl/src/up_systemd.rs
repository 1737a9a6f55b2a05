//! `efcctl up`, `down` and `status` with `--systemd`: the daemons as the
//! units `efcctl install` wrote, through `systemctl` ([`efc_launch::target`]).

use crate::InputError;
use crate::bus::BusOpts;
use crate::launch::UpArgs;
use efc_launch::checks::{check_timeout, config_file};
use efc_launch::systemd::{Action, INSTALLED_CONFIG, TARGET, systemctl_args};
use efc_launch::target;
use efc_launch::up::Event;

/// `opts` with `--config` defaulting to the units' configuration, which
/// must exist.
pub fn systemd_opts(opts: &BusOpts) -> Result<BusOpts, efc_launch::LaunchError> {
    let what = "the units' configuration, which `efcctl install` writes";
    let config = config_file(opts.config.as_deref(), INSTALLED_CONFIG, what)?;
    Ok(BusOpts {
        config: Some(config),
        ..opts.clone()
    })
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
    let timeout = check_timeout(a.timeout_s)?;
    let (params, sizing) = systemd_opts(&a.opts)?.resolve()?;
    println!("systemctl {}", systemctl_args(Action::Start).join(" "));
    let names = target::start()?;
    let names: Vec<&str> = names.iter().map(String::as_str).collect();
    let say = |name: &str, pid| println!("{}", Event::Alive { name, pid });
    target::wait_alive(&params, sizing, &names, timeout, say)?;
    println!(
        "all {} daemons of instance {} alive under systemd; `efcctl status --systemd` shows them, \
         `efcctl down --systemd` stops them",
        names.len(),
        params.instance
    );
    Ok(())
}

/// `efcctl down --systemd`: `systemctl stop efc.target`, then wait until
/// no unit runs.
pub fn down() -> anyhow::Result<()> {
    println!("systemctl {}", systemctl_args(Action::Stop).join(" "));
    let failed = target::stop()?;
    println!("stopped: no unit of {TARGET} running");
    if !failed.is_empty() {
        println!(
            "  failed before or while stopping: {} (`systemctl status` says why; \
             `systemctl reset-failed` clears it)",
            failed.join(", ")
        );
    }
    Ok(())
}
