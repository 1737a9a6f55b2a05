//! `efcctl up`, `down`, `status` and the hidden `launcher`: the daemons of
//! an instance as supervised child processes, when systemd is not used.
//!
//! `up` starts `efcctl launcher` detached (in its own process group) and
//! waits until every daemon's heartbeat is alive on the bus. The launcher
//! starts the daemons in dependency order ([`DAEMONS`]), each in its own
//! process group (so a terminal's Ctrl-C reaches only the launcher, which
//! stops them in order), restarts one that exits (at most [`MAX_RESTARTS`]
//! times within [`RESTART_WINDOW`]), and on SIGTERM/SIGINT stops them in
//! reverse order (SIGTERM, then SIGKILL after [`STOP_GRACE`]), removes the
//! instance's iceoryx2 files and exits 0.
//!
//! Its state lives in [`state_dir`] (`/tmp/efc-<instance>-<prefix>/`):
//! `launcher.pid`, `daemons.state` (pid, restarts and state of each daemon,
//! for `status` and for `down` after a launcher crash), `launcher.log`,
//! one `<daemon>.log` per daemon (stdout and stderr, appended), and
//! `config.toml`, the launcher's copy of the configuration made at `up`,
//! which every daemon it starts or restarts runs with (their heartbeats
//! state its digest). A daemon that exits with code 2 (a bad configuration
//! or input) is not restarted, as systemd's `RestartPreventExitStatus=2`.
//!
//! With `--systemd`, `up`, `down` and `status` leave the processes to
//! systemd instead (the units of `efcctl install`; the `systemctl` calls are
//! in [`crate::systemd`]): `up` starts `efc.target` and waits for the same
//! heartbeats, `down` stops it, `status` shows each unit next to the bus.

use crate::InputError;
use crate::bus::BusOpts;
use crate::systemd;
use anyhow::Context;
use efc_bus::topics::Status;
use efc_bus::{Bus, BusParams, Liveness, Monitor, Sizing};
use rustix::process::{Pid, Signal, kill_process};
use std::collections::{BTreeMap, BTreeSet, VecDeque};
use std::ffi::OsString;
use std::fs::{self, OpenOptions};
use std::io::Write;
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

/// The daemons in start order; they are stopped in the reverse order (the
/// loop daemons first, then the DM writer, whose safe state needs the
/// plant, then the plant).
pub const DAEMONS: [&str; 7] = [
    "efc-plant",
    "efc-dm",
    "efc-photodiode",
    "efc-camera",
    "efc-estimator",
    "efc-controller",
    "efc-supervisor",
];

/// Restarts of one daemon allowed within [`RESTART_WINDOW`]; the launcher
/// gives up on a daemon that exits once more.
pub const MAX_RESTARTS: usize = 3;

/// The window over which restarts are counted.
pub const RESTART_WINDOW: Duration = Duration::from_secs(60);

/// How long a daemon may take to exit after SIGTERM before it is killed.
pub const STOP_GRACE: Duration = Duration::from_secs(5);

/// How long `efcctl down` waits for the launcher to exit.
pub const DOWN_TIMEOUT: Duration = Duration::from_secs(30);

/// The configuration `efcctl up` uses without `--config`.
pub const DEFAULT_CONFIG: &str = "config/hcst-t.toml";

const PID_FILE: &str = "launcher.pid";
const STATE_FILE: &str = "daemons.state";
const LAUNCHER_LOG: &str = "launcher.log";
/// The state of a daemon in `daemons.state` that exited with code 2.
const EXITED_2: &str = "exited-2";

/// Arguments of the hidden `efcctl launcher` (started by `efcctl up`).
#[derive(clap::Args, Debug)]
pub struct LauncherArgs {
    #[command(flatten)]
    opts: BusOpts,
    /// Only these daemons (comma-separated), started in the usual order.
    #[arg(long, value_delimiter = ',')]
    only: Vec<String>,
}

/// Arguments of `efcctl up`.
#[derive(clap::Args, Debug)]
pub struct UpArgs {
    /// Bus options; `--config` defaults to `config/hcst-t.toml` in the
    /// current directory and is passed to every daemon.
    #[command(flatten)]
    opts: BusOpts,
    /// Only these daemons (comma-separated), started in the usual order:
    /// efc-plant, efc-dm, efc-photodiode, efc-camera, efc-estimator,
    /// efc-controller, efc-supervisor (default: all).
    #[arg(long, value_delimiter = ',')]
    only: Vec<String>,
    /// Give up waiting for the heartbeats after this long [s] (exit 1; the
    /// launcher keeps running).
    #[arg(long, default_value_t = 60.0,
          allow_negative_numbers = true, value_parser = crate::flags::f64_in(0.0..=crate::flags::MAX_WAIT_S, "s"))]
    timeout_s: f64,
    /// Start the installed systemd units (`systemctl start efc.target`)
    /// instead of the launcher; `--config` defaults to /etc/efc/efc.toml.
    #[arg(long)]
    systemd: bool,
}

/// Arguments of `efcctl down`.
#[derive(clap::Args, Debug)]
pub struct DownArgs {
    #[command(flatten)]
    opts: BusOpts,
    /// Stop the systemd units (`systemctl stop efc.target`) instead of the
    /// launcher.
    #[arg(long)]
    systemd: bool,
}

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

/// The launcher's state directory of an instance: `/tmp/efc-<instance>-<prefix>/`
/// (a `-` of the prefix written `%2D`, so that no two instances share one:
/// [`efc_daemon::instance::state_dir`]).
pub fn state_dir(p: &BusParams) -> PathBuf {
    efc_daemon::instance::state_dir(p)
}

/// The daemons `--only` selects, in start order (all without `--only`).
fn selection(only: &[String]) -> Result<Vec<&'static str>, InputError> {
    if let Some(bad) = only.iter().find(|n| !DAEMONS.contains(&n.as_str())) {
        return Err(InputError(format!(
            "unknown daemon {bad:?} in --only; the daemons are {}",
            DAEMONS.join(", ")
        )));
    }
    let names: Vec<_> = DAEMONS
        .into_iter()
        .filter(|d| only.is_empty() || only.iter().any(|n| n == d))
        .collect();
    if names.is_empty() {
        return Err(InputError("--only selects no daemon".into()));
    }
    Ok(names)
}

/// The daemons' executables, next to this one; an [`InputError`] names the
/// missing ones.
fn binaries(names: &[&str]) -> anyhow::Result<Vec<PathBuf>> {
    let exe = std::env::current_exe().context("locating the efcctl executable")?;
    let dir = exe
        .parent()
        .context("the efcctl executable has no directory")?;
    let paths: Vec<PathBuf> = names.iter().map(|n| dir.join(n)).collect();
    let missing: Vec<&str> = names
        .iter()
        .zip(&paths)
        .filter(|(_, p)| !p.is_file())
        .map(|(n, _)| *n)
        .collect();
    if !missing.is_empty() {
        return Err(InputError(format!(
            "not built next to efcctl (in {}): {}; build them or choose the daemons with --only",
            dir.display(),
            missing.join(", ")
        ))
        .into());
    }
    Ok(paths)
}

// ---------------------------------------------------------------- processes

/// Whether process `pid` exists (a zombie counts as gone).
pub fn pid_alive(pid: u32) -> bool {
    fs::read_to_string(format!("/proc/{pid}/stat")).is_ok_and(|s| {
        s.rsplit_once(')')
            .and_then(|(_, rest)| rest.trim_start().chars().next())
            .is_some_and(|state| state != 'Z' && state != 'X')
    })
}

/// The command line of process `pid` (empty if it is gone).
fn cmdline(pid: u32) -> Vec<String> {
    fs::read(format!("/proc/{pid}/cmdline"))
        .map(|b| {
            b.split(|&c| c == 0)
                .filter(|a| !a.is_empty())
                .map(|a| String::from_utf8_lossy(a).into_owned())
                .collect()
        })
        .unwrap_or_default()
}

/// The file name of a command line's program.
fn program(args: &[String]) -> Option<String> {
    let first = args.first()?;
    Some(Path::new(first).file_name()?.to_string_lossy().into_owned())
}

/// Whether `pid` is a live `efcctl launcher` (not a reused pid).
fn is_launcher(pid: u32) -> bool {
    let args = cmdline(pid);
    pid_alive(pid)
        && program(&args).is_some_and(|p| p.starts_with("efcctl"))
        && args.iter().skip(1).any(|a| a == "launcher")
}

/// Whether `pid` is a live process of daemon `name`.
fn is_daemon(pid: u32, name: &str) -> bool {
    pid_alive(pid) && program(&cmdline(pid)).is_some_and(|p| p == name)
}

/// Sends `sig` to process `pid`.
fn send_signal(pid: u32, sig: Signal) -> std::io::Result<()> {
    let p = i32::try_from(pid)
        .ok()
        .and_then(Pid::from_raw)
        .ok_or_else(|| std::io::Error::other(format!("invalid pid {pid}")))?;
    kill_process(p, sig).map_err(std::io::Error::from)
}

/// The pid of the instance's running launcher, from its pid file.
pub fn running_launcher(dir: &Path) -> Option<u32> {
    let pid: u32 = fs::read_to_string(dir.join(PID_FILE))
        .ok()?
        .trim()
        .parse()
        .ok()?;
    is_launcher(pid).then_some(pid)
}

/// What `status` and `run` say when the launcher of an instance is gone
/// while its daemons run.
fn launcher_gone(params: &BusParams, dir: &Path) -> String {
    let pid = fs::read_to_string(dir.join(PID_FILE))
        .ok()
        .and_then(|s| s.trim().parse::<u32>().ok())
        .map_or(String::new(), |p| format!(" (pid {p})"));
    format!(
        "launcher: GONE{pid}, instance {}: it was killed or crashed, so a daemon that exits is \
         no longer restarted; `efcctl down` stops the daemons in order, `efcctl up` then starts \
         a supervised instance",
        params.instance
    )
}

/// Watches the launcher of an instance during `efcctl run`: says once, on
/// stderr, when it is gone (a crash of a daemon is then not restarted). The
/// watch ends when dropped.
pub struct LauncherWatch {
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

/// How often [`LauncherWatch`] looks at the launcher's process.
pub const LAUNCHER_WATCH_PERIOD: Duration = Duration::from_millis(250);

impl LauncherWatch {
    /// Starts watching the launcher of `params`' instance. With no
    /// launcher and no daemon of one (systemd, or daemons started by
    /// hand) there is nothing to watch; with daemons but no launcher it
    /// says so at once.
    pub fn start(params: &BusParams) -> LauncherWatch {
        use std::sync::atomic::{AtomicBool, Ordering};
        let stop = std::sync::Arc::new(AtomicBool::new(false));
        let dir = state_dir(params);
        let thread = match running_launcher(&dir) {
            Some(pid) => {
                let (stop, params) = (stop.clone(), params.clone());
                std::thread::Builder::new()
                    .name("launcher-watch".into())
                    .spawn(move || {
                        while !stop.load(Ordering::Relaxed) {
                            if !is_launcher(pid) {
                                let msg = launcher_gone(&params, &dir);
                                tracing::warn!("{msg}");
                                eprintln!("efcctl: warning: {msg}; the run goes on");
                                return;
                            }
                            std::thread::sleep(LAUNCHER_WATCH_PERIOD);
                        }
                    })
                    .ok()
            }
            None => {
                if !orphans(&dir).is_empty() {
                    eprintln!(
                        "efcctl: warning: {}; the run goes on",
                        launcher_gone(params, &dir)
                    );
                }
                None
            }
        };
        LauncherWatch { stop, thread }
    }
}

impl Drop for LauncherWatch {
    fn drop(&mut self) {
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

// ------------------------------------------------------------------- state

/// One daemon's line of `daemons.state`.
#[derive(Debug, Clone, PartialEq)]
struct Record {
    name: String,
    pid: Option<u32>,
    restarts: u32,
    state: String,
}

fn read_state(dir: &Path) -> Vec<Record> {
    let Ok(text) = fs::read_to_string(dir.join(STATE_FILE)) else {
        return Vec::new();
    };
    text.lines()
        .filter_map(|l| {
            let mut f = l.split_whitespace();
            Some(Record {
                name: f.next()?.to_string(),
                pid: f.next()?.parse().ok(),
                restarts: f.next()?.parse().ok()?,
                state: f.next()?.to_string(),
            })
        })
        .collect()
}

fn write_state(dir: &Path, records: &[Record]) -> std::io::Result<()> {
    let tmp = dir.join(format!("{STATE_FILE}.tmp"));
    let mut text = String::new();
    for r in records {
        let pid = r.pid.map_or("-".to_string(), |p| p.to_string());
        text.push_str(&format!("{} {pid} {} {}\n", r.name, r.restarts, r.state));
    }
    fs::write(&tmp, text)?;
    fs::rename(&tmp, dir.join(STATE_FILE))
}

/// Daemons of a previous launcher still running (pids from `daemons.state`),
/// in stop order. Only meaningful when no launcher is running.
fn orphans(dir: &Path) -> Vec<(String, u32)> {
    let mut v: Vec<(String, u32)> = read_state(dir)
        .into_iter()
        .filter_map(|r| {
            r.pid
                .filter(|&p| is_daemon(p, &r.name))
                .map(|p| (r.name, p))
        })
        .collect();
    v.sort_by_key(|(n, _)| std::cmp::Reverse(DAEMONS.iter().position(|d| d == n)));
    v
}

/// The launcher's pid file, removed when dropped.
struct PidFile(PathBuf);

impl PidFile {
    /// Creates `launcher.pid` atomically (complete or absent), replacing a
    /// stale one; an [`InputError`] if a launcher is running.
    fn acquire(dir: &Path) -> anyhow::Result<PidFile> {
        let path = dir.join(PID_FILE);
        let me = std::process::id();
        let tmp = dir.join(format!("{PID_FILE}.{me}"));
        fs::write(&tmp, format!("{me}\n")).with_context(|| format!("writing {}", tmp.display()))?;
        let result = (|| {
            for _ in 0..3 {
                match fs::hard_link(&tmp, &path) {
                    Ok(()) => return Ok(PidFile(path.clone())),
                    Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {
                        if let Some(pid) = running_launcher(dir) {
                            return Err(InputError(format!(
                                "a launcher of this instance is already running (pid {pid}, pid file {})",
                                path.display()
                            ))
                            .into());
                        }
                        tracing::info!("removing the stale pid file {}", path.display());
                        let _ = fs::remove_file(&path);
                    }
                    Err(e) => {
                        return Err(
                            anyhow::Error::new(e).context(format!("creating {}", path.display()))
                        );
                    }
                }
            }
            anyhow::bail!("cannot create {}", path.display())
        })();
        let _ = fs::remove_file(&tmp);
        result
    }
}

impl Drop for PidFile {
    fn drop(&mut self) {
        let ours =
            fs::read_to_string(&self.0).is_ok_and(|s| s.trim() == std::process::id().to_string());
        if ours {
            let _ = fs::remove_file(&self.0);
        }
    }
}

// ------------------------------------------------------------- bus files

/// The files of `p`'s prefix ([`BusParams::files`]), split into those in
/// `/dev/shm` and those under the iceoryx2 root directory.
pub fn prefix_files(p: &BusParams) -> (Vec<PathBuf>, Vec<PathBuf>) {
    p.files()
        .into_iter()
        .partition(|f| f.starts_with("/dev/shm"))
}

// ---------------------------------------------------------------- launcher

/// One supervised daemon.
struct Supervised {
    name: &'static str,
    exe: PathBuf,
    child: Option<Child>,
    /// Times of the restarts within the window.
    recent: VecDeque<Instant>,
    restarts: u32,
    gave_up: bool,
    /// Exited with code 2: not restarted.
    bad_input: bool,
}

/// The launcher's children. Dropping it stops them (also on an error).
struct Launcher {
    dir: PathBuf,
    args: Vec<OsString>,
    daemons: Vec<Supervised>,
}

impl Launcher {
    /// Starts daemon `i`; a daemon that cannot be started is given up.
    fn spawn(&mut self, i: usize) {
        let Launcher { dir, args, daemons } = self;
        let d = &mut daemons[i];
        let log_path = dir.join(format!("{}.log", d.name));
        let result = (|| -> std::io::Result<Child> {
            let mut log = OpenOptions::new()
                .create(true)
                .append(true)
                .open(&log_path)?;
            writeln!(
                log,
                "=== efcctl launcher (pid {}): starting {} (restart {}) ===",
                std::process::id(),
                d.name,
                d.restarts
            )?;
            let err = log.try_clone()?;
            Command::new(&d.exe)
                .args(args.iter())
                // Not systemd's to hear: a launcher run from a unit must not
                // have its children notify (or feed) the unit.
                .env_remove(efc_bus::notify::NOTIFY_SOCKET)
                .env_remove(efc_bus::notify::WATCHDOG_USEC)
                .env_remove(efc_bus::notify::WATCHDOG_PID)
                .stdin(Stdio::null())
                .stdout(log)
                .stderr(err)
                .process_group(0)
                .spawn()
        })();
        match result {
            Ok(c) => {
                tracing::info!(daemon = d.name, pid = c.id(), "started");
                d.child = Some(c);
            }
            Err(e) => {
                tracing::error!(
                    daemon = d.name,
                    "cannot start {}: {e}; giving up on it",
                    d.exe.display()
                );
                d.gave_up = true;
            }
        }
        self.save();
    }

    /// Restarts the daemons that exited, within the limits.
    fn check(&mut self) {
        for i in 0..self.daemons.len() {
            let d = &mut self.daemons[i];
            let Some(child) = d.child.as_mut() else {
                continue;
            };
            let pid = child.id();
            let status = match child.try_wait() {
                Ok(Some(s)) => s,
                Ok(None) => continue,
                Err(e) => {
                    tracing::warn!(daemon = d.name, pid, "cannot wait for it: {e}");
                    continue;
                }
            };
            d.child = None;
            let now = Instant::now();
            d.recent.retain(|t| now.duration_since(*t) < RESTART_WINDOW);
            let log = self.dir.join(format!("{}.log", d.name));
            if status.code() == Some(2) {
                // A bad configuration or input: a restart would fail the
                // same way (systemd's RestartPreventExitStatus=2).
                tracing::error!(
                    daemon = d.name,
                    pid,
                    "exited with code 2 (bad configuration or input); not restarting it (see {})",
                    log.display()
                );
                d.gave_up = true;
                d.bad_input = true;
                self.save();
            } else if d.recent.len() >= MAX_RESTARTS {
                tracing::error!(
                    daemon = d.name,
                    pid,
                    "exited unexpectedly ({status}) after {MAX_RESTARTS} restarts within {} s; \
                     giving up on it (see {})",
                    RESTART_WINDOW.as_secs(),
                    log.display()
                );
                d.gave_up = true;
                self.save();
            } else {
                d.recent.push_back(now);
                d.restarts += 1;
                tracing::warn!(
                    daemon = d.name,
                    pid,
                    "exited unexpectedly ({status}); restarting it ({} of at most {MAX_RESTARTS} \
                     within {} s; see {})",
                    d.recent.len(),
                    RESTART_WINDOW.as_secs(),
                    log.display()
                );
                self.spawn(i);
            }
        }
    }

    /// Stops the running daemons in reverse start order: SIGTERM, then
    /// SIGKILL after [`STOP_GRACE`].
    fn stop_all(&mut self) {
        for i in (0..self.daemons.len()).rev() {
            let d = &mut self.daemons[i];
            let Some(mut child) = d.child.take() else {
                continue;
            };
            let (name, pid) = (d.name, child.id());
            let status = stop_child(name, &mut child);
            match status {
                Some(s) if s.success() => tracing::info!(daemon = name, pid, "stopped"),
                Some(s) => tracing::warn!(daemon = name, pid, "stopped ({s})"),
                None => tracing::warn!(daemon = name, pid, "stopped (status unknown)"),
            }
            self.save();
        }
    }

    /// Writes `daemons.state`.
    fn save(&self) {
        let records: Vec<Record> = self
            .daemons
            .iter()
            .map(|d| Record {
                name: d.name.to_string(),
                pid: d.child.as_ref().map(Child::id),
                restarts: d.restarts,
                state: if d.child.is_some() {
                    "running"
                } else if d.bad_input {
                    EXITED_2
                } else if d.gave_up {
                    "gave-up"
                } else {
                    "stopped"
                }
                .into(),
            })
            .collect();
        if let Err(e) = write_state(&self.dir, &records) {
            tracing::warn!("cannot write {}: {e}", self.dir.join(STATE_FILE).display());
        }
    }
}

impl Drop for Launcher {
    fn drop(&mut self) {
        self.stop_all();
    }
}

/// SIGTERM, up to [`STOP_GRACE`] for the child to exit, then SIGKILL.
fn stop_child(name: &str, child: &mut Child) -> Option<ExitStatus> {
    let pid = child.id();
    if let Ok(Some(s)) = child.try_wait() {
        return Some(s);
    }
    tracing::info!(daemon = name, pid, "stopping (SIGTERM)");
    if let Err(e) = send_signal(pid, Signal::TERM) {
        tracing::warn!(daemon = name, pid, "cannot send SIGTERM: {e}");
    }
    let end = Instant::now() + STOP_GRACE;
    loop {
        match child.try_wait() {
            Ok(Some(s)) => return Some(s),
            Ok(None) if Instant::now() < end => std::thread::sleep(Duration::from_millis(20)),
            Ok(None) => {
                tracing::warn!(
                    daemon = name,
                    pid,
                    "still running {} s after SIGTERM; killing it",
                    STOP_GRACE.as_secs()
                );
                let _ = child.kill();
                return child.wait().ok();
            }
            Err(e) => {
                tracing::warn!(daemon = name, pid, "cannot wait for it: {e}");
                let _ = child.kill();
                return child.wait().ok();
            }
        }
    }
}

/// Run the hidden `efcctl launcher`: start, supervise and stop the daemons.
pub fn launcher(a: &LauncherArgs) -> anyhow::Result<()> {
    let config = a
        .opts
        .config
        .clone()
        .ok_or_else(|| InputError("the launcher needs --config FILE".into()))?;
    let (params, _) = a.opts.resolve()?;
    let names = selection(&a.only)?;
    let exes = binaries(&names)?;
    let dir = state_dir(&params);
    fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let pid_file = PidFile::acquire(&dir)?;
    let left = orphans(&dir);
    if !left.is_empty() {
        return Err(orphan_error(&params, &left).into());
    }
    // The configuration is fixed now: every start and restart uses this copy
    // (relative paths in it stay relative to the original's directory).
    let fixed = efc_daemon::instance::fix_config(&dir, &config).map_err(|e| match e {
        efc_daemon::instance::FixError::Read { .. } => {
            anyhow::Error::new(InputError(e.to_string()))
        }
        other => anyhow::Error::new(other),
    })?;
    tracing::info!(
        "configuration fixed: {} is the copy of {} (sha256 {})",
        fixed.path.display(),
        config.display(),
        fixed.digest.hex()
    );
    let config_dir = config
        .parent()
        .map_or_else(|| PathBuf::from("."), Path::to_path_buf);

    let mut args: Vec<OsString> = vec![
        "--config".into(),
        fixed.path.clone().into(),
        "--config-dir".into(),
        config_dir.into(),
        "--instance".into(),
        params.instance.clone().into(),
        "--prefix".into(),
        params.prefix.clone().into(),
    ];
    if let Some(r) = &params.root {
        args.extend(["--root".into(), r.clone().into()]);
    }
    let mut l = Launcher {
        dir: dir.clone(),
        args,
        daemons: names
            .iter()
            .zip(exes)
            .map(|(&name, exe)| Supervised {
                name,
                exe,
                child: None,
                recent: VecDeque::new(),
                restarts: 0,
                gave_up: false,
                bad_input: false,
            })
            .collect(),
    };
    tracing::info!(
        instance = %params.instance,
        prefix = %params.prefix,
        "launcher (pid {}) starting {}",
        std::process::id(),
        names.join(", ")
    );
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    let why = rt.block_on(async {
        use tokio::signal::unix::{SignalKind, signal};
        // Handlers first: a signal during the start-up stops cleanly.
        let mut term = signal(SignalKind::terminate())?;
        let mut int = signal(SignalKind::interrupt())?;
        let mut hup = signal(SignalKind::hangup())?;
        for i in 0..l.daemons.len() {
            l.spawn(i);
        }
        let mut tick = tokio::time::interval(Duration::from_millis(100));
        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        loop {
            tokio::select! {
                _ = term.recv() => break anyhow::Ok("SIGTERM"),
                _ = int.recv() => break anyhow::Ok("SIGINT"),
                _ = hup.recv() => tracing::info!("SIGHUP ignored"),
                _ = tick.tick() => l.check(),
            }
        }
    })?;
    // tokio keeps its handlers installed: another SIGTERM/SIGINT while
    // stopping does not interrupt the ordered stop.
    tracing::info!("{why}: stopping the daemons");
    l.stop_all();
    drop(l);
    let n = params.remove_files();
    tracing::info!("removed {n} iceoryx2 files of prefix {:?}", params.prefix);
    let _ = fs::remove_file(dir.join(STATE_FILE));
    drop(pid_file);
    tracing::info!("launcher stopped");
    Ok(())
}

fn orphan_error(params: &BusParams, left: &[(String, u32)]) -> InputError {
    let list: Vec<String> = left.iter().map(|(n, p)| format!("{n} (pid {p})")).collect();
    InputError(format!(
        "daemons of a previous launcher of instance {} are still running: {}; \
         `efcctl down` stops them",
        params.instance,
        list.join(", ")
    ))
}

// -------------------------------------------------------------------- up

/// The last `n` lines of a file, for error messages.
fn tail(path: &Path, n: usize) -> String {
    let text = fs::read_to_string(path).unwrap_or_default();
    let lines: Vec<&str> = text.lines().collect();
    lines[lines.len().saturating_sub(n)..].join("\n")
}

/// Waits until every daemon of `names` has a heartbeat alive on `mon`'s
/// bus, printing each as it comes alive. `check` runs each round (its error
/// ends the wait); `late` makes the error after `timeout_s` with the
/// daemons still missing.
/// `efcctl up`'s node on the instance and its monitor watching `names`
/// (deadline 1 s); the bus is returned to outlive the monitor.
fn up_monitor(
    params: &BusParams,
    sizing: Sizing,
    names: &[&str],
) -> anyhow::Result<(Bus, Monitor)> {
    let bus = Bus::open(params, &format!("efcctl-up-{}", std::process::id()), sizing)?;
    let mut mon = Monitor::new(&bus)?;
    for n in names {
        mon.watch(n, Duration::from_secs(1));
    }
    Ok((bus, mon))
}

fn wait_alive(
    mon: &mut Monitor,
    names: &[&str],
    timeout_s: f64,
    mut check: impl FnMut() -> anyhow::Result<()>,
    late: impl Fn(&[&str]) -> anyhow::Error,
) -> anyhow::Result<()> {
    let end = Instant::now() + Duration::from_secs_f64(timeout_s);
    let mut alive = BTreeSet::new();
    loop {
        let report = mon.poll()?;
        for n in names {
            if let Some(d) = report.iter().find(|d| d.name == *n)
                && d.liveness == Liveness::Alive
                && alive.insert(*n)
            {
                let pid = d.last.map_or("?".into(), |h| h.pid.to_string());
                println!("{n:<16} alive (pid {pid})");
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

/// The timeout of `up`, checked.
fn timeout_s(a: &UpArgs) -> Result<f64, InputError> {
    if a.timeout_s.is_finite() && a.timeout_s >= 0.0 {
        Ok(a.timeout_s)
    } else {
        Err(InputError(format!(
            "--timeout-s {} is not a duration",
            a.timeout_s
        )))
    }
}

/// `opts` with `--config` defaulting to the units' configuration, which
/// must exist.
fn systemd_opts(opts: &BusOpts) -> Result<BusOpts, InputError> {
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
fn up_systemd(a: &UpArgs) -> anyhow::Result<()> {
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
        systemd::systemctl_args(systemd::Action::Start).join(" ")
    );
    // Blocks until every unit the target wants told systemd READY (its
    // services open, its first heartbeat sent) or failed. The bus is
    // opened after: the daemons (user efc) must create its services, not
    // efcctl (maybe root, whose files they could not open); heartbeats are
    // periodic, so none is missed.
    systemd::systemctl(systemd::Action::Start)?;
    let states = systemd::states()?;
    let failed: Vec<&systemd::UnitState> = states
        .iter()
        .skip(1)
        .filter(|u| u.load_state == "loaded" && !u.is_up())
        .collect();
    if !failed.is_empty() {
        let list: Vec<String> = failed
            .iter()
            .map(|u| format!("{} ({}/{})", u.id, u.active_state, u.sub_state))
            .collect();
        anyhow::bail!(
            "started {} but not {}; `systemctl status {}` and `journalctl -u {}` say why",
            systemd::TARGET,
            list.join(", "),
            failed[0].id,
            failed[0].id
        );
    }
    let names: Vec<&str> = states
        .iter()
        .skip(1)
        .filter(|u| u.is_up())
        .map(|u| u.daemon())
        .collect();
    if names.is_empty() {
        anyhow::bail!(
            "{} started no daemon: are the units installed (`efcctl install`, \
             `systemctl daemon-reload`)?",
            systemd::TARGET
        );
    }
    let (_bus, mut mon) = up_monitor(&params, sizing, &names)?;
    wait_alive(
        &mut mon,
        &names,
        timeout,
        || Ok(()),
        |missing| {
            anyhow::anyhow!(
                "started by systemd but no heartbeat alive after {timeout} s: {}; \
                 `journalctl -u {}` shows its log (`efcctl down --systemd` stops them)",
                missing.join(", "),
                missing
                    .first()
                    .map_or("efc-*".into(), |m| format!("{m}.service"))
            )
        },
    )?;
    println!(
        "all {} daemons of instance {} alive under systemd; `efcctl status --systemd` shows them, \
         `efcctl down --systemd` stops them",
        names.len(),
        params.instance
    );
    Ok(())
}

/// Run `efcctl up`: start the launcher detached and wait for the heartbeats
/// (with `--systemd`: start efc.target).
pub fn up(a: &UpArgs) -> anyhow::Result<()> {
    if a.systemd {
        return up_systemd(a);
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
    let names = selection(&a.only)?;
    binaries(&names)?;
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
        return Err(orphan_error(&params, &left).into());
    }

    // Listen before the daemons start (heartbeats have no history).
    let (_bus, mut mon) = up_monitor(&params, sizing, &names)?;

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
    wait_alive(
        &mut mon,
        &names,
        timeout,
        || match child.try_wait()? {
            None => match read_state(&dir)
                .into_iter()
                .find(|r| r.state == EXITED_2 && names.contains(&r.name.as_str()))
            {
                // Its restart would fail the same way: no use waiting.
                Some(r) => {
                    let log = dir.join(format!("{}.log", r.name));
                    Err(InputError(format!(
                        "{} exited with code 2 (a bad configuration or input), so the launcher \
                         does not restart it; {}:\n{}\n(the launcher, pid {child_id}, keeps the \
                         other daemons running: `efcctl down` stops it)",
                        r.name,
                        log.display(),
                        tail(&log, 5)
                    ))
                    .into())
                }
                None => Ok(()),
            },
            Some(status) => {
                let msg = format!(
                    "the launcher exited ({status}) before every daemon was alive; {}:\n{}",
                    log_path.display(),
                    tail(&log_path, 10)
                );
                Err(if status.code() == Some(2) {
                    InputError(msg).into()
                } else {
                    anyhow::anyhow!(msg)
                })
            }
        },
        |missing| {
            let logs: Vec<String> = missing
                .iter()
                .map(|n| dir.join(format!("{n}.log")).display().to_string())
                .collect();
            anyhow::anyhow!(
                "not alive after {} s: {}; see {} and {} (the launcher, pid {child_id}, keeps \
                 running: `efcctl down` stops it)",
                a.timeout_s,
                missing.join(", "),
                logs.join(", "),
                log_path.display(),
            )
        },
    )?;
    println!(
        "all {} daemons of instance {} alive; `efcctl status` shows them, `efcctl down` stops them",
        names.len(),
        params.instance
    );
    Ok(())
}

// ------------------------------------------------------------------ down

/// `efcctl down --systemd`: `systemctl stop efc.target`, then wait until
/// no unit runs (systemctl returns once the target is stopped; its units
/// stop after it, the DM writer and the plant last).
fn down_systemd() -> anyhow::Result<()> {
    println!(
        "systemctl {}",
        systemd::systemctl_args(systemd::Action::Stop).join(" ")
    );
    systemd::systemctl(systemd::Action::Stop)?;
    let end = Instant::now() + DOWN_TIMEOUT;
    loop {
        let states = systemd::states()?;
        let running: Vec<&systemd::UnitState> = states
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
            println!("stopped: no unit of {} running", systemd::TARGET);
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
                "still running {} s after `systemctl stop {}`: {}",
                DOWN_TIMEOUT.as_secs(),
                systemd::TARGET,
                list.join(", ")
            );
        }
        std::thread::sleep(Duration::from_millis(200));
    }
}

/// Run `efcctl down`: stop the instance's launcher, and with it its daemons
/// (with `--systemd`: stop efc.target).
pub fn down(a: &DownArgs) -> anyhow::Result<()> {
    if a.systemd {
        return down_systemd();
    }
    let (params, _) = a.opts.resolve()?;
    let dir = state_dir(&params);
    let Some(pid) = running_launcher(&dir) else {
        let left = orphans(&dir);
        if left.is_empty() {
            println!("launcher of instance {} not running", params.instance);
        } else {
            // The launcher died without stopping its daemons (SIGKILL?):
            // stop them in its order.
            println!(
                "launcher of instance {} not running, but {} of its daemons are: stopping them",
                params.instance,
                left.len()
            );
            for (name, pid) in &left {
                stop_foreign(name, *pid);
            }
        }
        // Whatever is left of this instance (a launcher or daemons killed
        // with SIGKILL leave their files): only its own files, and only
        // those of no live process.
        let n = params.remove_files();
        if n > 0 {
            println!(
                "removed {n} iceoryx2 files left by instance {} (prefix {:?})",
                params.instance, params.prefix
            );
        }
        let _ = fs::remove_file(dir.join(STATE_FILE));
        if dir.join(PID_FILE).exists() {
            let _ = fs::remove_file(dir.join(PID_FILE));
        }
        return Ok(());
    };
    println!(
        "stopping the launcher of instance {} (pid {pid})",
        params.instance
    );
    send_signal(pid, Signal::TERM).with_context(|| format!("signalling the launcher {pid}"))?;
    let end = Instant::now() + DOWN_TIMEOUT;
    while pid_alive(pid) {
        if Instant::now() >= end {
            anyhow::bail!(
                "the launcher (pid {pid}) is still running {} s after SIGTERM; see {}",
                DOWN_TIMEOUT.as_secs(),
                dir.join(LAUNCHER_LOG).display()
            );
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let left = orphans(&dir);
    if !left.is_empty() {
        return Err(anyhow::anyhow!(
            "the launcher exited but left daemons running: {:?}; run `efcctl down` again",
            left
        ));
    }
    println!("stopped: no daemon of instance {} running", params.instance);
    Ok(())
}

/// Stops a daemon that is not our child: SIGTERM, [`STOP_GRACE`], SIGKILL.
/// Once signalled it is waited for by its pid alone: an exiting process's
/// command line reads empty before the process is gone, so its name would
/// say "stopped" too early.
fn stop_foreign(name: &str, pid: u32) {
    if !is_daemon(pid, name) {
        return;
    }
    let _ = send_signal(pid, Signal::TERM);
    let end = Instant::now() + STOP_GRACE;
    while pid_alive(pid) && Instant::now() < end {
        std::thread::sleep(Duration::from_millis(20));
    }
    if pid_alive(pid) {
        let _ = send_signal(pid, Signal::KILL);
        let end = Instant::now() + Duration::from_secs(5);
        while pid_alive(pid) && Instant::now() < end {
            std::thread::sleep(Duration::from_millis(20));
        }
    }
    if pid_alive(pid) {
        println!("{name} (pid {pid}) still runs after SIGKILL");
    } else {
        println!("stopped {name} (pid {pid})");
    }
}

// ---------------------------------------------------------------- status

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
    let launcher = running_launcher(&dir);
    match launcher {
        Some(pid) => println!(
            "launcher: running (pid {pid}), instance {}, logs in {}",
            params.instance,
            dir.display()
        ),
        None => {
            let left = orphans(&dir);
            if left.is_empty() {
                println!("launcher: not running (instance {})", params.instance);
            } else {
                let list: Vec<String> =
                    left.iter().map(|(n, p)| format!("{n} (pid {p})")).collect();
                println!("{}", launcher_gone(&params, &dir));
                println!("  its daemons still run: {}", list.join(", "));
            }
        }
    }
    if let Some((fixed, origin)) = efc_daemon::instance::fixed_config(&dir)
        && (launcher.is_some() || !orphans(&dir).is_empty())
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
            read_state(&dir)
                .into_iter()
                .map(|r| (r.name.clone(), r))
                .collect()
        } else {
            BTreeMap::new()
        }
    };
    bus_view(&params, sizing, a.listen_ms, &records, launcher.is_some())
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
        println!(
            "{:<24} {:<8} {:>10} {:>8} {:>8}  {:<16}",
            "daemon", "state", "age [ms]", "pid", "restarts", "config sha256"
        );
        let mut heard = BTreeSet::new();
        for d in &report {
            heard.insert(d.name.clone());
            let state = d.liveness.label();
            let restarts = records.get(&d.name).map_or(d.restarts, |r| r.restarts);
            println!(
                "{:<24} {:<8} {:>10} {:>8} {:>8}  {:<16}",
                d.name,
                state,
                d.age
                    .map_or("-".into(), |a| format!("{:.1}", a.as_secs_f64() * 1e3)),
                d.last.map_or("-".into(), |h| h.pid.to_string()),
                restarts,
                d.last.map_or("-".into(), |h| {
                    efc_daemon::instance::ConfigDigest(h.config_sha256).to_string()
                })
            );
        }
        for r in records.values().filter(|r| !heard.contains(&r.name)) {
            println!(
                "{:<24} {:<8} {:>10} {:>8} {:>8}  {:<16}   (launcher: {})",
                r.name,
                "unheard",
                "-",
                r.pid.map_or("-".into(), |p| p.to_string()),
                r.restarts,
                "-",
                r.state
            );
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

// ------------------------------------------------------------------- run

/// How long `efcctl run` listens for the daemons' heartbeats (and the
/// configuration digests they state) before it starts, at most.
pub const CONFIG_LISTEN: Duration = Duration::from_secs(3);

/// The configuration digest each daemon of [`DAEMONS`] heard on the bus of
/// `params` states, listening until every expected daemon was heard or
/// [`CONFIG_LISTEN`] passed. Expected: the daemons the launcher runs, or
/// all of them.
fn daemon_digests(
    params: &BusParams,
    sizing: Sizing,
) -> anyhow::Result<Vec<(String, efc_daemon::instance::ConfigDigest)>> {
    let dir = state_dir(params);
    let records = read_state(&dir);
    let expected: Vec<&str> = DAEMONS
        .into_iter()
        .filter(|d| records.is_empty() || records.iter().any(|r| r.name == *d))
        .collect();
    let bus = Bus::open(
        params,
        &format!("efcctl-config-{}", std::process::id()),
        sizing,
    )?;
    let mut mon = Monitor::new(&bus)?;
    for d in &expected {
        mon.watch(d, Duration::from_secs(2));
    }
    let end = Instant::now() + CONFIG_LISTEN;
    loop {
        let heard: Vec<(String, efc_daemon::instance::ConfigDigest)> = mon
            .poll()?
            .into_iter()
            .filter(|d| DAEMONS.contains(&d.name.as_str()))
            .filter_map(|d| {
                d.last
                    .map(|h| (d.name, efc_daemon::instance::ConfigDigest(h.config_sha256)))
            })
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

/// `efcctl run`'s record of the configuration: checks that every daemon
/// heard runs `config` (the digests of their heartbeats equal the file's,
/// and the launcher's copy fixed at `up` is the same file), then writes
/// the bytes checked to `out/config.toml` and their SHA-256 to
/// `out/config.sha256` (`sha256sum -c` format). A mismatch is an
/// [`InputError`] naming each daemon's digest and the launcher's copy.
pub fn record_config(opts: &BusOpts, config: &Path, out: &Path) -> anyhow::Result<()> {
    let (params, sizing) = opts.resolve()?;
    let bytes = fs::read(config)
        .map_err(|e| InputError(format!("--config {}: cannot read: {e}", config.display())))?;
    let digest = efc_daemon::instance::ConfigDigest::of(&bytes);
    let dir = state_dir(&params);
    let supervised = running_launcher(&dir).is_some() || !orphans(&dir).is_empty();
    let launcher = supervised
        .then(|| efc_daemon::instance::fixed_config(&dir))
        .flatten()
        .map(|(f, _)| f);
    let heard = daemon_digests(&params, sizing)?;
    efc_daemon::instance::check_config(config, digest, launcher.as_ref(), &heard)
        .map_err(|e| InputError(e.0))?;
    let path = out.join("config.toml");
    fs::write(&path, &bytes).with_context(|| format!("writing {}", path.display()))?;
    let sum = out.join("config.sha256");
    fs::write(&sum, format!("{}  config.toml\n", digest.hex()))
        .with_context(|| format!("writing {}", sum.display()))?;
    println!(
        "configuration {} (sha256 {digest}): the one {} daemons heard run with",
        config.display(),
        heard.len()
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_keeps_the_start_order_and_refuses_unknown_names() {
        let s = |v: &[&str]| v.iter().map(|x| x.to_string()).collect::<Vec<_>>();
        assert_eq!(selection(&[]).unwrap(), DAEMONS.to_vec());
        assert_eq!(
            selection(&s(&["efc-camera", "efc-plant", "efc-dm"])).unwrap(),
            vec!["efc-plant", "efc-dm", "efc-camera"]
        );
        assert!(selection(&s(&["efc-nope"])).is_err());
    }

    #[test]
    fn the_state_file_round_trips() {
        let dir = std::env::temp_dir().join(format!("efc-launch-unit-{}", std::process::id()));
        fs::create_dir_all(&dir).unwrap();
        let r = vec![
            Record {
                name: "efc-plant".into(),
                pid: Some(12),
                restarts: 1,
                state: "running".into(),
            },
            Record {
                name: "efc-dm".into(),
                pid: None,
                restarts: 3,
                state: "gave-up".into(),
            },
        ];
        write_state(&dir, &r).unwrap();
        assert_eq!(read_state(&dir), r);
        fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn this_process_is_alive_and_not_a_launcher() {
        assert!(pid_alive(std::process::id()));
        assert!(!is_launcher(std::process::id()));
        assert!(!pid_alive(u32::MAX));
    }
}
