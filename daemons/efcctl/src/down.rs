//! `efcctl down`: stop an instance's launcher, and with it its daemons (or
//! the daemons a launcher that died left running).

use crate::bus::BusOpts;
use crate::launch::state_dir;
use crate::up_systemd::{self, DOWN_TIMEOUT};
use anyhow::Context;
use efc_launch::procs::{self, Stopped};
use efc_launch::state::{self, LAUNCHER_LOG, PID_FILE, STATE_FILE};
use std::fs;
use std::time::{Duration, Instant};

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

/// Stops daemon `name` (process `pid`) of a launcher that is gone, saying so.
fn stop_orphan(name: &str, pid: u32) {
    match procs::stop_foreign(name, pid) {
        Stopped::NotRunning => {}
        Stopped::Gone => println!("stopped {name} (pid {pid})"),
        Stopped::Survived => println!("{name} (pid {pid}) still runs after SIGKILL"),
    }
}

/// Run `efcctl down`: stop the instance's launcher, and with it its daemons
/// (with `--systemd`: stop efc.target).
pub fn down(a: &DownArgs) -> anyhow::Result<()> {
    if a.systemd {
        return up_systemd::down();
    }
    let (params, _) = a.opts.resolve()?;
    let dir = state_dir(&params);
    let Some(pid) = state::running_launcher(&dir) else {
        let left = state::orphans(&dir);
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
                stop_orphan(name, *pid);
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
    procs::terminate(pid).with_context(|| format!("signalling the launcher {pid}"))?;
    let end = Instant::now() + DOWN_TIMEOUT;
    while procs::pid_alive(pid) {
        if Instant::now() >= end {
            anyhow::bail!(
                "the launcher (pid {pid}) is still running {} s after SIGTERM; see {}",
                DOWN_TIMEOUT.as_secs(),
                dir.join(LAUNCHER_LOG).display()
            );
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let left = state::orphans(&dir);
    if !left.is_empty() {
        return Err(anyhow::anyhow!(
            "the launcher exited but left daemons running: {:?}; run `efcctl down` again",
            left
        ));
    }
    println!("stopped: no daemon of instance {} running", params.instance);
    Ok(())
}
