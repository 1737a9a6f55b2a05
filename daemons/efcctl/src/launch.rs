//! `efcctl up`: the daemons of an instance as supervised child processes
//! of a launcher ([`crate::launcher`]), when systemd is not used.
//!
//! `up` starts `efcctl launcher` detached (in its own process group) and
//! waits until every daemon's heartbeat is alive on the bus. The launcher
//! starts the daemons in the roster's order, restarts one that exits, and
//! on SIGTERM/SIGINT stops them in reverse order, removes the instance's
//! iceoryx2 files and exits 0. Its state lives in [`state_dir`]
//! (`/tmp/efc-<instance>-<prefix>/`, [`efc_launch::state`]) with
//! `config.toml`, the launcher's copy of the configuration made at `up`,
//! which every daemon it starts or restarts runs with.
//!
//! With `--systemd`, `up`, `down` and `status` leave the processes to
//! systemd instead ([`crate::up_systemd`]).

use crate::InputError;
use crate::bus::BusOpts;
use anyhow::Context;
use efc_bus::BusParams;
use efc_launch::state::{self, EXITED_2, LAUNCHER_LOG, orphan_error, orphans, running_launcher};
use efc_launch::{alive, select};
use std::fs::{self, OpenOptions};
use std::os::unix::process::CommandExt;
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::Duration;

/// The configuration `efcctl up` uses without `--config`.
pub const DEFAULT_CONFIG: &str = "config/hcst-t.toml";

/// Arguments of `efcctl up`.
#[derive(clap::Args, Debug)]
pub struct UpArgs {
    /// Bus options; `--config` defaults to `config/hcst-t.toml` in the
    /// current directory and is passed to every daemon.
    #[command(flatten)]
    pub opts: BusOpts,
    /// Only these daemons (comma-separated), started in the usual order:
    /// efc-plant, efc-dm, efc-photodiode, efc-camera, efc-estimator,
    /// efc-controller, efc-supervisor (default: all).
    #[arg(long, value_delimiter = ',')]
    pub only: Vec<String>,
    /// Give up waiting for the heartbeats after this long [s] (exit 1; the
    /// launcher keeps running).
    #[arg(long, default_value_t = 60.0,
          allow_negative_numbers = true, value_parser = crate::flags::f64_in(0.0..=crate::flags::MAX_WAIT_S, "s"))]
    pub timeout_s: f64,
    /// Start the installed systemd units (`systemctl start efc.target`)
    /// instead of the launcher; `--config` defaults to /etc/efc/efc.toml.
    #[arg(long)]
    pub systemd: bool,
}

/// The launcher's state directory of an instance: `/tmp/efc-<instance>-<prefix>/`
/// ([`efc_daemon::instance::state_dir`]).
pub fn state_dir(p: &BusParams) -> PathBuf {
    efc_daemon::instance::state_dir(p)
}

/// The directory of the running efcctl, where the daemons are built.
pub fn exe_dir() -> anyhow::Result<PathBuf> {
    let exe = std::env::current_exe().context("locating the efcctl executable")?;
    Ok(exe
        .parent()
        .context("the efcctl executable has no directory")?
        .to_path_buf())
}

/// The timeout of `up`, checked.
pub fn timeout_s(a: &UpArgs) -> Result<f64, InputError> {
    if a.timeout_s.is_finite() && a.timeout_s >= 0.0 {
        Ok(a.timeout_s)
    } else {
        Err(InputError(format!(
            "--timeout-s {} is not a duration",
            a.timeout_s
        )))
    }
}

/// Prints that daemon `name` (process `pid`) is alive.
pub fn say_alive(name: &str, pid: Option<u32>) {
    let pid = pid.map_or("?".into(), |p| p.to_string());
    println!("{name:<16} alive (pid {pid})");
}

/// Run `efcctl up`: start the launcher detached and wait for the heartbeats
/// (with `--systemd`: start efc.target).
pub fn up(a: &UpArgs) -> anyhow::Result<()> {
    if a.systemd {
        return crate::up_systemd::up(a);
    }
    let mut opts = a.opts.clone();
    let config = opts
        .config
        .clone()
        .unwrap_or_else(|| PathBuf::from(DEFAULT_CONFIG));
    if !config.is_file() {
        return Err(InputError(format!(
            "configuration {} not found{}",
            config.display(),
            if opts.config.is_none() {
                " (the default, relative to the current directory); give --config FILE"
            } else {
                ""
            }
        ))
        .into());
    }
    let config =
        fs::canonicalize(&config).with_context(|| format!("resolving {}", config.display()))?;
    opts.config = Some(config.clone());
    let (params, sizing) = opts.resolve()?;
    let names = select::selection(&a.only)?;
    select::binaries(&exe_dir()?, &names)?;
    let timeout = timeout_s(a)?;
    let dir = state_dir(&params);
    fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    if let Some(pid) = running_launcher(&dir) {
        return Err(InputError(format!(
            "a launcher of instance {} is already running (pid {pid}); `efcctl status` shows it, \
             `efcctl down` stops it",
            params.instance
        ))
        .into());
    }
    let left = orphans(&dir);
    if !left.is_empty() {
        return Err(orphan_error(&params.instance, &left).into());
    }
    // Listen before the daemons start (heartbeats have no history).
    let (_bus, mut mon) =
        alive::monitor(&params, sizing, "efcctl-up", &names, Duration::from_secs(1))?;
    let log_path = dir.join(LAUNCHER_LOG);
    let log = OpenOptions::new()
        .create(true)
        .append(true)
        .open(&log_path)
        .with_context(|| format!("opening {}", log_path.display()))?;
    let mut cmd = Command::new(std::env::current_exe()?);
    cmd.arg("launcher").arg("--config").arg(&config).args([
        "--instance",
        &params.instance,
        "--prefix",
        &params.prefix,
    ]);
    if let Some(r) = &params.root {
        cmd.arg("--root").arg(r);
    }
    if !a.only.is_empty() {
        cmd.arg("--only").arg(names.join(","));
    }
    if std::env::var_os("RUST_LOG").is_none() {
        cmd.env("RUST_LOG", "info");
    }
    // The launcher's and the daemons' logs are files: no colour codes.
    cmd.env("NO_COLOR", "1");
    cmd.stdin(Stdio::null())
        .stdout(log.try_clone()?)
        .stderr(log)
        .process_group(0);
    let mut child = cmd.spawn().context("starting efcctl launcher")?;
    println!(
        "launcher started (pid {}) for instance {}; logs in {}",
        child.id(),
        params.instance,
        dir.display()
    );
    let child_id = child.id();
    let check = || -> anyhow::Result<()> {
        let Some(status) = child.try_wait()? else {
            let exited = state::read_state(&dir)
                .into_iter()
                .find(|r| r.state == EXITED_2 && names.contains(&r.name.as_str()));
            // Its restart would fail the same way: no use waiting.
            return match exited {
                Some(r) => {
                    let log = state::log_path(&dir, &r.name);
                    Err(InputError(format!(
                        "{} exited with code 2 (a bad configuration or input), so the launcher \
                         does not restart it; {}:\n{}\n(the launcher, pid {child_id}, keeps the \
                         other daemons running: `efcctl down` stops it)",
                        r.name,
                        log.display(),
                        state::tail(&log, 5)
                    ))
                    .into())
                }
                None => Ok(()),
            };
        };
        let msg = format!(
            "the launcher exited ({status}) before every daemon was alive; {}:\n{}",
            log_path.display(),
            state::tail(&log_path, 10)
        );
        Err(if status.code() == Some(2) {
            InputError(msg).into()
        } else {
            anyhow::anyhow!(msg)
        })
    };
    let late = |missing: &[&str]| {
        let logs: Vec<String> = missing
            .iter()
            .map(|n| state::log_path(&dir, n).display().to_string())
            .collect();
        anyhow::anyhow!(
            "not alive after {} s: {}; see {} and {} (the launcher, pid {child_id}, keeps \
             running: `efcctl down` stops it)",
            a.timeout_s,
            missing.join(", "),
            logs.join(", "),
            log_path.display(),
        )
    };
    alive::wait_alive(&mut mon, &names, timeout, say_alive, check, late)?;
    println!(
        "all {} daemons of instance {} alive; `efcctl status` shows them, `efcctl down` stops them",
        names.len(),
        params.instance
    );
    Ok(())
}
