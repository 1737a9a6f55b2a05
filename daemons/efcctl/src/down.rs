//! `efcctl down`: stop an instance's launcher, and with it its daemons (or
//! the daemons a launcher that died left running), [`efc_launch::down`].

use crate::bus::BusOpts;
use crate::launch::state_dir;
use efc_launch::procs;
use efc_launch::{down, state};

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

/// Writes `line` to stdout, ignoring a closed stdout: `down` stops what it
/// must whoever reads its report (`efcctl down | head -1`, a caller whose
/// pipe closed), where `println!` would end the command before it did.
fn say(line: &str) {
    use std::io::Write as _;
    let _ = writeln!(std::io::stdout(), "{line}");
}

/// Run `efcctl down`: stop the instance's launcher, and with it its daemons
/// (with `--systemd`: stop efc.target).
pub fn down(a: &DownArgs) -> anyhow::Result<()> {
    if a.systemd {
        return crate::up_systemd::down();
    }
    let (params, _) = a.opts.resolve()?;
    let (dir, i) = (state_dir(&params), &params.instance);
    if let Some(pid) = state::running_launcher(&dir) {
        say(&format!(
            "stopping the launcher of instance {i} (pid {pid})"
        ));
        down::stop_launcher(pid, &dir)?;
        say(&format!("stopped: no daemon of instance {i} running"));
        return Ok(());
    }
    let left = state::orphans(&dir);
    if left.is_empty() {
        say(&format!("launcher of instance {i} not running"));
    } else {
        // The launcher died without stopping its daemons (SIGKILL?): stop
        // them in its order.
        let n = left.len();
        say(&format!(
            "launcher of instance {i} not running, but {n} of its daemons are: stopping them"
        ));
        for (name, pid) in &left {
            if let Some(said) = procs::stop_foreign(name, *pid).said(name, *pid) {
                say(&said);
            }
        }
    }
    let n = down::clean_up(&params, &dir);
    if n > 0 {
        say(&format!(
            "removed {n} iceoryx2 files left by instance {i} (prefix {:?})",
            params.prefix
        ));
    }
    Ok(())
}
