//! `efcctl pause`, `resume` and `stop`: one control request to the
//! supervisor, and its answer ([`efc_runs::control`]; [`ask`] is also of
//! the DM writer's requests).

use crate::bus::BusOpts;
use crate::dmtools::with_default_config;
use efc_bus::schema::ControlCommand;
use efc_runs::control::control;

pub use efc_runs::control::ask;

/// Arguments of `efcctl pause`, `resume`, `stop`.
#[derive(clap::Args, Debug, Clone)]
pub struct ControlArgs {
    #[command(flatten)]
    pub opts: BusOpts,
}

/// `efcctl pause|resume|stop`.
pub fn control_cmd(a: &ControlArgs, command: ControlCommand) -> anyhow::Result<()> {
    let opts = with_default_config(&a.opts);
    let bus = opts.open(&format!("efcctl-control-{}", std::process::id()))?;
    println!("{}", control(&bus, command)?);
    Ok(())
}
