//! `efcctl pause`, `resume`, `stop` and `set`: one control request to the
//! supervisor, and its answer ([`efc_runs::control`]; [`ask`] is also of
//! the DM writer's requests).

use crate::bus::BusOpts;
use crate::dmtools::with_default_config;
use efc_bus::schema::ControlCommand;
use efc_runs::control::{SetParams, control, set};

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

/// Arguments of `efcctl set`: the parameters to change (at least one).
#[derive(clap::Args, Debug, Clone)]
pub struct SetArgs {
    #[command(flatten)]
    pub opts: BusOpts,
    /// EFC gain (`[control] gain`, in (0, 1.5]).
    #[arg(long)]
    pub gain: Option<f64>,
    /// log10 β/β_max for every later iteration (`[control] log10reg`).
    #[arg(long, allow_negative_numbers = true)]
    pub log10reg: Option<f64>,
    /// Smallest probe amplitude [nm] (`[control.probes] min_amplitude_nm`).
    #[arg(long)]
    pub probe_min_nm: Option<f64>,
    /// Largest probe amplitude [nm] (`[control.probes] max_amplitude_nm`).
    #[arg(long)]
    pub probe_max_nm: Option<f64>,
    /// Pause before each iteration [s] (0: none).
    #[arg(long)]
    pub pause_s: Option<f64>,
}

/// `efcctl set`: the supervisor's answer (the parameters in force and the
/// iteration they apply from), or its refusal as an error (exit 1).
pub fn set_cmd(a: &SetArgs) -> anyhow::Result<()> {
    let p = SetParams {
        gain: a.gain,
        log10reg: a.log10reg,
        probe_min_nm: a.probe_min_nm,
        probe_max_nm: a.probe_max_nm,
        pause_s: a.pause_s,
    };
    if p == SetParams::default() {
        return Err(crate::InputError(
            "set: give at least one of --gain, --log10reg, --probe-min-nm, --probe-max-nm,              --pause-s"
                .into(),
        )
        .into());
    }
    let opts = with_default_config(&a.opts);
    let bus = opts.open(&format!("efcctl-set-{}", std::process::id()))?;
    println!("{}", set(&bus, &p)?);
    Ok(())
}
