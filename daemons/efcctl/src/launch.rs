//! `efcctl up`: the daemons of an instance as supervised child processes of
//! a detached launcher ([`crate::launcher`], [`efc_launch::up`]), or with
//! `--systemd` as systemd units ([`crate::up_systemd`]).

use crate::bus::BusOpts;
use efc_launch::up::{self, Up};

pub use efc_launch::instance::state_dir;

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

/// Run `efcctl up`: start the launcher detached and wait for the heartbeats
/// (with `--systemd`: start efc.target).
pub fn up(a: &UpArgs) -> anyhow::Result<()> {
    if a.systemd {
        return crate::up_systemd::up(a);
    }
    let what = "the default, relative to the current directory";
    let config =
        efc_launch::checks::absolute_config(a.opts.config.as_deref(), DEFAULT_CONFIG, what)?;
    let opts = BusOpts {
        config: Some(config.clone()),
        ..a.opts.clone()
    };
    let (params, sizing) = opts.resolve()?;
    let up = Up::here(&params, sizing, &config, &a.only, a.timeout_s)?;
    let names = up::start(&up, |e| println!("{e}"))?;
    println!(
        "all {} daemons of instance {} alive; `efcctl status` shows them, `efcctl down` stops them",
        names.len(),
        params.instance
    );
    Ok(())
}
