//! `efcctl dm reset` and `efcctl dm status`: the DM writer's trip (the loop
//! opened by too many actuators at their stroke limits), asked on
//! `dm/request` and answered on `dm/response`.

use crate::bus::BusOpts;
use crate::control::ask;
use crate::dmtools::with_default_config;
use anyhow::{bail, ensure};
use efc_bus::schema::DmCommand;
use efc_bus::topics::{DmRequest, DmResponse};
use std::time::Duration;

/// Arguments of `efcctl dm`.
#[derive(clap::Args, Debug)]
pub struct DmArgs {
    #[command(subcommand)]
    command: DmSub,
}

/// `efcctl dm` subcommands.
#[derive(clap::Subcommand, Debug)]
enum DmSub {
    /// Close the loop again after a trip (refused while the other channels
    /// alone would still put too many actuators at their stroke limits).
    Reset(BusOpts),
    /// Whether the loop is tripped open.
    Status(BusOpts),
}

/// Run `efcctl dm reset|status`: the DM writer's answer, or an error
/// (exit 1) if it refuses or does not answer within 5 s.
pub fn dm(a: &DmArgs) -> anyhow::Result<()> {
    let (command, what, o) = match &a.command {
        DmSub::Reset(o) => (DmCommand::ResetTrip, "trip reset", o),
        DmSub::Status(o) => (DmCommand::Status, "status", o),
    };
    let bus = with_default_config(o).open(&format!("efcctl-dm-{}", std::process::id()))?;
    let Some(r) = ask::<DmRequest, DmResponse>(&bus, command as u32, Duration::from_secs(5))?
    else {
        bail!("no answer from efc-dm within 5 s (is the instance up? `efcctl status`)");
    };
    let msg = r.message_str();
    ensure!(r.code == 0, "the DM writer refused the {what}: {msg}");
    println!("{msg}");
    Ok(())
}
