//! The hidden `efcctl launcher` (started by `efcctl up`): fixes the
//! configuration, then starts, supervises and stops the daemons
//! ([`efc_launch::launcher`]).

use crate::InputError;
use crate::bus::BusOpts;

/// Arguments of the hidden `efcctl launcher` (started by `efcctl up`).
#[derive(clap::Args, Debug)]
pub struct LauncherArgs {
    #[command(flatten)]
    opts: BusOpts,
    /// Only these daemons (comma-separated), started in the usual order.
    #[arg(long, value_delimiter = ',')]
    only: Vec<String>,
}

/// Run the hidden `efcctl launcher`: start, supervise and stop the daemons.
pub fn launcher(a: &LauncherArgs) -> anyhow::Result<()> {
    let config = a
        .opts
        .config
        .clone()
        .ok_or_else(|| InputError("the launcher needs --config FILE".into()))?;
    let (params, _) = a.opts.resolve()?;
    let (_, bin) = efc_launch::select::efcctl_exe()?;
    Ok(efc_launch::launcher::run(&params, &config, &a.only, &bin)?)
}
