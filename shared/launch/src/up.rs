//! `efcctl up` without systemd: the checks, the detached start of
//! `efcctl launcher` (in its own process group, its output appended to
//! `launcher.log`) and the wait until every daemon's heartbeat is alive. The
//! wait ends early when the launcher exits, or when a daemon exits with
//! code 2: its restart would fail the same way.

use crate::LaunchError;
use crate::alive;
use crate::checks::check_timeout;
use crate::instance::state_dir;
use crate::select;
use crate::state::{self, EXITED_2, LAUNCHER_LOG, orphan_error, orphans, running_launcher};
use efc_bus::{BusParams, Sizing};
use std::ffi::OsString;
use std::fs::{self, OpenOptions};
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

/// What `efcctl up` starts.
#[derive(Debug, Clone)]
pub struct Up<'a> {
    /// The instance's bus.
    pub params: &'a BusParams,
    /// The bus's sizing.
    pub sizing: Sizing,
    /// The configuration, an absolute path (the launcher runs elsewhere).
    pub config: &'a Path,
    /// `--only`: the daemons to run (all the launcher runs when empty).
    pub only: &'a [String],
    /// The efcctl program, run as `efcctl launcher`.
    pub efcctl: PathBuf,
    /// The directory of the daemons' executables (efcctl's).
    pub bin: PathBuf,
    /// How long to wait for the heartbeats [s].
    pub timeout_s: f64,
}

impl<'a> Up<'a> {
    /// `efcctl up` by the running efcctl, the daemons beside it
    /// ([`select::efcctl_exe`]); the arguments are the fields of their names.
    pub fn here(
        params: &'a BusParams,
        sizing: Sizing,
        config: &'a Path,
        only: &'a [String],
        timeout_s: f64,
    ) -> Result<Up<'a>, LaunchError> {
        let (efcctl, bin) = select::efcctl_exe()?;
        Ok(Up {
            params,
            sizing,
            config,
            only,
            efcctl,
            bin,
            timeout_s,
        })
    }
}

/// What [`start`] tells as it goes; displayed as `efcctl up` says it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Event<'a> {
    /// The launcher started.
    Started {
        /// The instance.
        instance: &'a str,
        /// Its process.
        pid: u32,
        /// Its state directory, with the logs.
        dir: &'a Path,
    },
    /// A daemon's heartbeat is alive.
    Alive {
        /// The daemon (`efc-dm`).
        name: &'a str,
        /// Its process, as its heartbeat states it.
        pid: Option<u32>,
    },
}

impl std::fmt::Display for Event<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Event::Started { instance, pid, dir } => write!(
                f,
                "launcher started (pid {pid}) for instance {instance}; logs in {}",
                dir.display()
            ),
            Event::Alive { name, pid } => {
                let pid = pid.map_or("?".into(), |p| p.to_string());
                write!(f, "{name:<16} alive (pid {pid})")
            }
        }
    }
}

/// Starts the launcher of `up` detached and waits until the heartbeat of
/// each of its daemons is alive, telling `on` as it goes; the daemons, in
/// start order. The launcher keeps running after an error of the wait.
pub fn start(up: &Up, mut on: impl FnMut(Event)) -> Result<Vec<&'static str>, LaunchError> {
    let names = select::selection(up.only)?;
    select::binaries(&up.bin, &names)?;
    let timeout = check_timeout(up.timeout_s)?;
    let p = up.params;
    let dir = state_dir(p);
    fs::create_dir_all(&dir).map_err(LaunchError::io(format!("creating {}", dir.display())))?;
    if let Some(pid) = running_launcher(&dir) {
        return Err(LaunchError::Input(format!(
            "a launcher of instance {} is already running (pid {pid}); `efcctl status` shows it, \
             `efcctl down` stops it",
            p.instance
        )));
    }
    let left = orphans(&dir);
    if !left.is_empty() {
        return Err(orphan_error(&p.instance, &left));
    }
    // Listen before the daemons start (heartbeats have no history).
    let (_bus, mut mon) =
        alive::monitor(p, up.sizing, "efcctl-up", &names, Duration::from_secs(1))?;
    let mut child = spawn(up, &names, &dir)?;
    let pid = child.id();
    on(Event::Started {
        instance: &p.instance,
        pid,
        dir: &dir,
    });
    let late = |missing: &[&str]| late(up.timeout_s, pid, &dir, missing);
    alive::wait_alive(
        &mut mon,
        &names,
        timeout,
        |name, pid| on(Event::Alive { name, pid }),
        || early_end(&mut child, &dir, &names),
        late,
    )?;
    Ok(names)
}

/// The arguments of `efcctl launcher` for `up` running daemons `names`.
pub fn launcher_args(up: &Up, names: &[&str]) -> Vec<OsString> {
    let p = up.params;
    let mut v: Vec<OsString> = vec!["launcher".into(), "--config".into(), up.config.into()];
    for (k, val) in [("--instance", &p.instance), ("--prefix", &p.prefix)] {
        v.extend([k.into(), val.into()]);
    }
    if let Some(r) = &p.root {
        v.extend(["--root".into(), r.into()]);
    }
    if !up.only.is_empty() {
        v.extend(["--only".into(), names.join(",").into()]);
    }
    v
}

/// Starts `efcctl launcher` for `up` in its own process group, its output
/// appended to `launcher.log` in `dir`.
fn spawn(up: &Up, names: &[&str], dir: &Path) -> Result<Child, LaunchError> {
    let log_path = dir.join(LAUNCHER_LOG);
    let opening = || LaunchError::io(format!("opening {}", log_path.display()));
    let log = OpenOptions::new()
        .create(true)
        .append(true)
        .open(&log_path)
        .map_err(opening())?;
    let out = log.try_clone().map_err(opening())?;
    let mut cmd = Command::new(&up.efcctl);
    cmd.args(launcher_args(up, names));
    if std::env::var_os("RUST_LOG").is_none() {
        cmd.env("RUST_LOG", "info");
    }
    // The launcher's and the daemons' logs are files: no colour codes.
    cmd.env("NO_COLOR", "1");
    cmd.stdin(Stdio::null())
        .stdout(out)
        .stderr(log)
        .process_group(0);
    cmd.spawn()
        .map_err(LaunchError::io("starting efcctl launcher"))
}

/// Why waiting for the heartbeats of `names` is of no use any more: the
/// launcher `child` exited (with code 2: the input's fault), or one of the
/// daemons exited with code 2 (in the launcher's state in `dir`).
fn early_end(child: &mut Child, dir: &Path, names: &[&str]) -> Result<(), LaunchError> {
    let pid = child.id();
    let status = child
        .try_wait()
        .map_err(LaunchError::io(format!("waiting for the launcher {pid}")))?;
    let Some(status) = status else {
        let exited = state::read_state(dir)
            .into_iter()
            .find(|r| r.state == EXITED_2 && names.contains(&r.name.as_str()));
        let Some(r) = exited else {
            return Ok(());
        };
        let log = state::log_path(dir, &r.name);
        return Err(LaunchError::Input(format!(
            "{} exited with code 2 (a bad configuration or input), so the launcher \
             does not restart it; {}:\n{}\n(the launcher, pid {pid}, keeps the \
             other daemons running: `efcctl down` stops it)",
            r.name,
            log.display(),
            state::tail(&log, 5)
        )));
    };
    let log_path = dir.join(LAUNCHER_LOG);
    let msg = format!(
        "the launcher exited ({status}) before every daemon was alive; {}:\n{}",
        log_path.display(),
        state::tail(&log_path, 10)
    );
    Err(if status.code() == Some(2) {
        LaunchError::Input(msg)
    } else {
        LaunchError::Failed(msg)
    })
}

/// The error of daemons `missing` not alive after `timeout_s` [s] (the
/// launcher `pid`, state in `dir`).
fn late(timeout_s: f64, pid: u32, dir: &Path, missing: &[&str]) -> LaunchError {
    let logs: Vec<String> = missing
        .iter()
        .map(|n| state::log_path(dir, n).display().to_string())
        .collect();
    LaunchError::Failed(format!(
        "not alive after {timeout_s} s: {}; see {} and {} (the launcher, pid {pid}, keeps \
         running: `efcctl down` stops it)",
        missing.join(", "),
        logs.join(", "),
        dir.join(LAUNCHER_LOG).display(),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::state::{Record, write_state};
    use crate::test_dir as temp;

    #[test]
    fn the_launcher_gets_the_bus_and_the_selection() {
        let params = BusParams {
            instance: "i1".into(),
            prefix: "p_".into(),
            root: Some("/r".into()),
        };
        let only = vec!["efc-dm".to_string()];
        let mut up = Up {
            params: &params,
            sizing: Sizing::default(),
            config: Path::new("/c.toml"),
            only: &only,
            efcctl: "/bin/efcctl".into(),
            bin: "/bin".into(),
            timeout_s: 1.0,
        };
        let args = |up: &Up| -> Vec<String> {
            let v = launcher_args(up, &["efc-plant", "efc-dm"]);
            v.iter().map(|a| a.to_string_lossy().into_owned()).collect()
        };
        let all = "launcher --config /c.toml --instance i1 --prefix p_ --root /r";
        assert_eq!(
            args(&up).join(" "),
            format!("{all} --only efc-plant,efc-dm")
        );
        up.only = &[];
        assert_eq!(args(&up).join(" "), all);
        let e = Event::Alive {
            name: "efc-dm",
            pid: None,
        };
        assert_eq!(e.to_string(), "efc-dm           alive (pid ?)");
    }

    #[test]
    fn the_wait_ends_when_the_launcher_or_a_daemon_exits_with_code_2() {
        let dir = temp("early");
        let mut sleeper = Command::new("sleep").arg("30").spawn().unwrap();
        assert!(early_end(&mut sleeper, &dir, &["efc-dm"]).is_ok());
        let r = Record {
            name: "efc-dm".into(),
            pid: None,
            restarts: 0,
            state: EXITED_2.into(),
        };
        write_state(&dir, &[r]).unwrap();
        assert!(early_end(&mut sleeper, &dir, &["efc-plant"]).is_ok());
        let e = early_end(&mut sleeper, &dir, &["efc-dm"]).unwrap_err();
        assert!(e.is_input() && e.to_string().starts_with("efc-dm exited with code 2"));
        sleeper.kill().unwrap();
        sleeper.wait().unwrap();
        let mut two = Command::new("sh").args(["-c", "exit 2"]).spawn().unwrap();
        two.wait().unwrap();
        assert!(early_end(&mut two, &dir, &[]).unwrap_err().is_input());
        let mut one = Command::new("sh").args(["-c", "exit 1"]).spawn().unwrap();
        one.wait().unwrap();
        let e = early_end(&mut one, &dir, &[]).unwrap_err();
        assert!(
            !e.is_input() && e.to_string().starts_with("the launcher exited"),
            "{e}"
        );
        let e = late(1.5, 7, &dir, &["efc-dm"]).to_string();
        assert!(e.starts_with("not alive after 1.5 s: efc-dm; see "), "{e}");
        fs::remove_dir_all(&dir).unwrap();
    }
}
