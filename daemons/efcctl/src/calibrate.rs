//! `efcctl calibrate`: the model Jacobian of the fibxel at the flat DM,
//! written as a file the controller can load (`[control] jacobian_file`;
//! [`efc_runs::calibration`]).

use crate::InputError;
use std::path::PathBuf;

/// Arguments of `efcctl calibrate`.
#[derive(clap::Args, Debug)]
pub struct CalibrateArgs {
    /// Bench configuration.
    #[arg(long, default_value = "config/hcst-t.toml")]
    config: PathBuf,
    /// Output file (JSON); the same Jacobian goes beside it as NumPy's
    /// `.npy` (complex128, rows × controlled actuators).
    #[arg(long)]
    out: PathBuf,
}

/// Run `efcctl calibrate`.
pub fn run(a: &CalibrateArgs) -> anyhow::Result<()> {
    let cfg = efc_config::Config::load(&a.config).map_err(|e| InputError(e.to_string()))?;
    let file = efc_runs::calibration::jacobian(&cfg)?;
    efc_runs::calibration::write(&a.out, &file)?;
    let npy = a.out.with_extension("npy");
    efc_runs::calibration::write_npy(&npy, &file)?;
    let (out, name) = (a.out.display(), &cfg.bench.name);
    let (rows, cols) = (file.rows, file.controlled.len());
    println!("wrote {out}: {rows}×{cols} Jacobian of {name} ({cols} actuators controlled)");
    println!(
        "wrote {}: the same as NumPy complex128, {rows}×{cols}",
        npy.display()
    );
    Ok(())
}
