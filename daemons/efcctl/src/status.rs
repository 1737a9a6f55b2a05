//! `efcctl status`: the launcher (or the systemd units), the daemons heard
//! on the bus, the loop's latest status and the iceoryx2 files of the
//! prefix, as [`efc_launch::status`] gathers them.

use crate::bus::BusOpts;
use crate::launch::state_dir;
use crate::up_systemd::systemd_opts;
use anyhow::Context;
use efc_launch::status::{self, Launcher};
use efc_launch::{status_json, systemd};
use std::time::Duration;

/// Arguments of `efcctl status`.
#[derive(clap::Args, Debug)]
pub struct StatusArgs {
    #[command(flatten)]
    opts: BusOpts,
    /// How long to listen to the heartbeats [ms].
    #[arg(long, default_value_t = 500,
          allow_negative_numbers = true, value_parser = crate::flags::ms_in(0..=crate::flags::MAX_WAIT_MS))]
    listen_ms: u64,
    /// Show the systemd units (`systemctl show`: active state, main pid,
    /// restarts) instead of the launcher; `--config` defaults to
    /// /etc/efc/efc.toml.
    #[arg(long)]
    systemd: bool,
    /// Print one JSON object instead of the text (`launcher` or `systemd`,
    /// `bus`; every key present, `null` where unknown).
    #[arg(long)]
    json: bool,
}

/// Run `efcctl status`: the launcher (with `--systemd`: each unit), then the
/// daemons heard on the bus, the loop's latest status and the files.
pub fn status(a: &StatusArgs) -> anyhow::Result<()> {
    let listen = Duration::from_millis(a.listen_ms);
    if a.systemd {
        let (params, sizing) = systemd_opts(&a.opts)?.resolve()?;
        let states = systemd::states()?;
        let (target, units) = states
            .split_first()
            .context("systemctl show printed nothing")?;
        let any_up = units.iter().any(systemd::UnitState::is_up);
        if a.json {
            let bus = status::bus_view(&params, sizing, listen, None, any_up)?;
            let j = serde_json::json!({
                "instance": params.instance,
                "systemd": {
                    "target": status_json::units_json(std::slice::from_ref(target))[0],
                    "units": status_json::units_json(units),
                },
                "bus": status_json::bus_json(&bus),
            });
            println!("{j}");
            return Ok(());
        }
        println!(
            "systemd: {} {} ({}), instance {}",
            target.id, target.active_state, target.sub_state, params.instance
        );
        print!("{}", systemd::table(units));
        print!(
            "{}",
            status::bus_view(&params, sizing, listen, None, any_up)?
        );
        return Ok(());
    }
    let (params, sizing) = a.opts.resolve()?;
    let v = status::launcher_view(&params.instance, &state_dir(&params));
    let running = matches!(v.launcher, Launcher::Running(_));
    let records = running.then_some(v.dir.as_path());
    if a.json {
        let bus = status::bus_view(&params, sizing, listen, records, running)?;
        let mut j = status_json::launcher_json(&v);
        j["bus"] = status_json::bus_json(&bus);
        println!("{j}");
        return Ok(());
    }
    print!("{v}");
    print!(
        "{}",
        status::bus_view(&params, sizing, listen, records, running)?
    );
    Ok(())
}
