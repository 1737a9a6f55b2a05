//! `efcctl status`: the launcher (or the systemd units), the daemons heard
//! on the bus, the loop's latest status and the iceoryx2 files of the prefix.

use crate::bus::BusOpts;
use crate::launch::state_dir;
use crate::up_systemd::systemd_opts;
use anyhow::Context;
use efc_bus::topics::Status;
use efc_bus::{Bus, BusParams, Monitor};
use efc_launch::state::{self, Record};
use efc_launch::systemd;
use std::collections::{BTreeMap, BTreeSet};
use std::path::PathBuf;
use std::time::{Duration, Instant};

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
}

/// Run `efcctl status`: the launcher (with `--systemd`: each unit), the
/// daemons heard on the bus, the loop's latest status and the iceoryx2
/// files of the prefix.
pub fn status(a: &StatusArgs) -> anyhow::Result<()> {
    if a.systemd {
        let (params, sizing) = systemd_opts(&a.opts)?.resolve()?;
        let states = systemd::states()?;
        let (target, units) = states
            .split_first()
            .context("systemctl show printed nothing")?;
        println!(
            "systemd: {} {} ({}), instance {}",
            target.id, target.active_state, target.sub_state, params.instance
        );
        print!("{}", systemd::table(units));
        let any_up = units.iter().any(systemd::UnitState::is_up);
        return bus_view(&params, sizing, a.listen_ms, &BTreeMap::new, any_up);
    }
    let (params, sizing) = a.opts.resolve()?;
    let dir = state_dir(&params);
    let launcher = state::running_launcher(&dir);
    match launcher {
        Some(pid) => println!(
            "launcher: running (pid {pid}), instance {}, logs in {}",
            params.instance,
            dir.display()
        ),
        None => {
            let left = state::orphans(&dir);
            if left.is_empty() {
                println!("launcher: not running (instance {})", params.instance);
            } else {
                let list: Vec<String> =
                    left.iter().map(|(n, p)| format!("{n} (pid {p})")).collect();
                println!("{}", state::launcher_gone(&params.instance, &dir));
                println!("  its daemons still run: {}", list.join(", "));
            }
        }
    }
    if let Some((fixed, origin)) = efc_daemon::instance::fixed_config(&dir)
        && (launcher.is_some() || !state::orphans(&dir).is_empty())
    {
        println!(
            "config: {} (sha256 {}{}), fixed at `efcctl up`",
            fixed.path.display(),
            fixed.digest,
            origin.map_or(String::new(), |o| format!(", a copy of {}", o.display()))
        );
    }
    let records = || -> BTreeMap<String, Record> {
        if launcher.is_some() {
            state::read_state(&dir)
                .into_iter()
                .map(|r| (r.name.clone(), r))
                .collect()
        } else {
            BTreeMap::new()
        }
    };
    bus_view(&params, sizing, a.listen_ms, &records, launcher.is_some())
}

/// The files of `p`'s prefix ([`BusParams::files`]), split into those in
/// `/dev/shm` and those under the iceoryx2 root directory.
fn prefix_files(p: &BusParams) -> (Vec<PathBuf>, Vec<PathBuf>) {
    p.files()
        .into_iter()
        .partition(|f| f.starts_with("/dev/shm"))
}

/// The bus part of `efcctl status`: the daemons heard (with the launcher's
/// `records` of them, read after listening so that they are at least as new
/// as the heartbeats), the loop's latest status, the iceoryx2 files. The
/// bus is opened only when `running` or the prefix has files.
fn bus_view(
    params: &BusParams,
    sizing: efc_bus::Sizing,
    listen_ms: u64,
    records: &dyn Fn() -> BTreeMap<String, Record>,
    running: bool,
) -> anyhow::Result<()> {
    // Counted before this process opens its own node.
    let (shm, tree) = prefix_files(params);
    let n_files = shm.len() + tree.len();
    if n_files == 0 && !running {
        // Nothing can be on this bus; opening it would only leave files.
        println!("daemons: none (no iceoryx2 file of the prefix)");
    } else {
        let bus = Bus::open(
            params,
            &format!("efcctl-status-{}", std::process::id()),
            sizing,
        )?;
        let mut mon = Monitor::new(&bus)?;
        let loop_status = bus.msg_subscriber::<Status>()?;
        let end = Instant::now() + Duration::from_millis(listen_ms);
        let mut report = mon.poll()?;
        while Instant::now() < end {
            mon.wait(end.saturating_duration_since(Instant::now()))?;
            report = mon.poll()?;
        }
        let records = records();
        let row = |cells: [&str; 6]| {
            format!(
                "{:<24} {:<8} {:>10} {:>8} {:>8}  {:<16}",
                cells[0], cells[1], cells[2], cells[3], cells[4], cells[5]
            )
        };
        println!(
            "{}",
            row([
                "daemon",
                "state",
                "age [ms]",
                "pid",
                "restarts",
                "config sha256"
            ])
        );
        let mut heard = BTreeSet::new();
        for d in &report {
            heard.insert(d.name.clone());
            let restarts = records.get(&d.name).map_or(d.restarts, |r| r.restarts);
            let age = d
                .age
                .map_or("-".into(), |a| format!("{:.1}", a.as_secs_f64() * 1e3));
            let pid = d.last.map_or("-".into(), |h| h.pid.to_string());
            let digest = d.last.map_or("-".into(), |h| {
                efc_daemon::instance::ConfigDigest(h.config_sha256).to_string()
            });
            let restarts = restarts.to_string();
            println!(
                "{}",
                row([&d.name, d.liveness.label(), &age, &pid, &restarts, &digest])
            );
        }
        for r in records.values().filter(|r| !heard.contains(&r.name)) {
            let pid = r.pid.map_or("-".into(), |p| p.to_string());
            let restarts = r.restarts.to_string();
            let line = row([&r.name, "unheard", "-", &pid, &restarts, "-"]);
            println!("{line}   (launcher: {})", r.state);
        }
        let mut latest = None;
        while let Some(s) = loop_status.receive()? {
            latest = Some(s);
        }
        match latest {
            Some(s) => println!("loop: iteration {}, SMF NI {:.3e}", s.iteration, s.ni_smf),
            None => println!("loop: no status message"),
        }
    }
    println!(
        "iceoryx2 files of prefix {:?}: {} in /dev/shm, {} under {}{}",
        params.prefix,
        shm.len(),
        tree.len(),
        params.root_dir().display(),
        if n_files == 0 { " (nothing left)" } else { "" }
    );
    Ok(())
}
