//! Processes by pid, read from `/proc`: whether one is alive, what it runs,
//! signals, stopping a daemon that is not a child, and the CPU time used.

use rustix::process::{Pid, Signal, kill_process};
use std::fs;
use std::path::Path;
use std::time::{Duration, Instant};

/// How long a daemon may take to exit after SIGTERM before it is killed.
pub const STOP_GRACE: Duration = Duration::from_secs(5);

/// Whether process `pid` exists (a zombie counts as gone).
pub fn pid_alive(pid: u32) -> bool {
    fs::read_to_string(format!("/proc/{pid}/stat")).is_ok_and(|s| {
        s.rsplit_once(')')
            .and_then(|(_, rest)| rest.trim_start().chars().next())
            .is_some_and(|state| state != 'Z' && state != 'X')
    })
}

/// The command line of process `pid` (empty if it is gone).
pub fn cmdline(pid: u32) -> Vec<String> {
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
pub fn program(args: &[String]) -> Option<String> {
    let first = args.first()?;
    Some(Path::new(first).file_name()?.to_string_lossy().into_owned())
}

/// Whether `pid` is a live `efcctl launcher` (not a reused pid).
pub fn is_launcher(pid: u32) -> bool {
    let args = cmdline(pid);
    pid_alive(pid)
        && program(&args).is_some_and(|p| p.starts_with("efcctl"))
        && args.iter().skip(1).any(|a| a == "launcher")
}

/// Whether `pid` is a live process of daemon `name`.
pub fn is_daemon(pid: u32, name: &str) -> bool {
    pid_alive(pid) && program(&cmdline(pid)).is_some_and(|p| p == name)
}

/// Sends `sig` to process `pid`.
pub fn send_signal(pid: u32, sig: Signal) -> std::io::Result<()> {
    let p = i32::try_from(pid)
        .ok()
        .and_then(Pid::from_raw)
        .ok_or_else(|| std::io::Error::other(format!("invalid pid {pid}")))?;
    kill_process(p, sig).map_err(std::io::Error::from)
}

/// Sends SIGTERM to process `pid`.
pub fn terminate(pid: u32) -> std::io::Result<()> {
    send_signal(pid, Signal::TERM)
}

/// How [`stop_foreign`] ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stopped {
    /// It was not (or no longer) that daemon: nothing was sent.
    NotRunning,
    /// It exited.
    Gone,
    /// It still runs after SIGKILL.
    Survived,
}

impl Stopped {
    /// What `efcctl down` says of daemon `name` (process `pid`) stopped so
    /// (nothing when it was not running).
    pub fn said(self, name: &str, pid: u32) -> Option<String> {
        match self {
            Stopped::NotRunning => None,
            Stopped::Gone => Some(format!("stopped {name} (pid {pid})")),
            Stopped::Survived => Some(format!("{name} (pid {pid}) still runs after SIGKILL")),
        }
    }
}

/// Stops daemon `name`, process `pid`, which is not our child: SIGTERM,
/// [`STOP_GRACE`], SIGKILL. Once signalled it is waited for by its pid
/// alone: an exiting process's command line reads empty before the process
/// is gone, so its name would say "stopped" too early.
pub fn stop_foreign(name: &str, pid: u32) -> Stopped {
    if !is_daemon(pid, name) {
        return Stopped::NotRunning;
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
        Stopped::Survived
    } else {
        Stopped::Gone
    }
}

/// CPU time (user + system) process `pid` used [s], from `/proc` (at
/// 100 clock ticks per second).
pub fn cpu_seconds(pid: u32) -> Option<f64> {
    let s = fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    let rest = s.rsplit(')').next()?;
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks: f64 = f.get(11)?.parse::<f64>().ok()? + f.get(12)?.parse::<f64>().ok()?;
    Some(ticks / 100.0)
}

/// The efc daemons (a program named `efc-…`) whose command line carries the
/// argument `arg` (an instance's prefix): (pid, program name).
pub fn daemons_with_arg(arg: &str) -> Vec<(u32, String)> {
    let mut out = Vec::new();
    let Ok(rd) = fs::read_dir("/proc") else {
        return out;
    };
    for e in rd.flatten() {
        let Ok(pid) = e.file_name().to_string_lossy().parse::<u32>() else {
            continue;
        };
        let Ok(cmd) = fs::read(format!("/proc/{pid}/cmdline")) else {
            continue;
        };
        let args: Vec<String> = cmd
            .split(|&b| b == 0)
            .map(|a| String::from_utf8_lossy(a).into_owned())
            .collect();
        if args.iter().any(|a| a == arg) && args.first().is_some_and(|a| a.contains("efc-")) {
            let name = args[0].rsplit('/').next().unwrap_or("").to_string();
            out.push((pid, name));
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn this_process_is_alive_and_not_a_launcher() {
        assert!(pid_alive(std::process::id()));
        assert!(!is_launcher(std::process::id()));
        assert!(!pid_alive(u32::MAX));
        assert!(!cmdline(std::process::id()).is_empty());
        assert!(cpu_seconds(std::process::id()).is_some());
        assert_eq!(
            stop_foreign("efc-nope", std::process::id()),
            Stopped::NotRunning
        );
        assert_eq!(Stopped::NotRunning.said("efc-dm", 3), None);
        assert_eq!(
            Stopped::Gone.said("efc-dm", 3).as_deref(),
            Some("stopped efc-dm (pid 3)")
        );
    }

    #[test]
    fn a_program_is_its_file_name() {
        let args = vec!["/usr/local/bin/efc-dm".to_string(), "--config".into()];
        assert_eq!(program(&args).as_deref(), Some("efc-dm"));
        assert_eq!(program(&[]), None);
    }
}
