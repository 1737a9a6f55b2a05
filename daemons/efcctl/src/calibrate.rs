//! `efcctl calibrate`: the model Jacobian of the fibxel at the flat DM,
//! written as a file the controller can load (`[control] jacobian_file`).

use crate::InputError;
use anyhow::Context;
use efc_wfsc::engine::LoopModel;
use efc_wfsc::jacobian_file::JacobianFile;
use nalgebra::DVector;
use std::path::PathBuf;

/// Arguments of `efcctl calibrate`.
#[derive(clap::Args, Debug)]
pub struct CalibrateArgs {
    /// Bench configuration.
    #[arg(long, default_value = "config/hcst-t.toml")]
    config: PathBuf,
    /// Output file (JSON).
    #[arg(long)]
    out: PathBuf,
}

/// Run `efcctl calibrate`.
pub fn run(a: &CalibrateArgs) -> anyhow::Result<()> {
    let cfg = efc_config::Config::load(&a.config).map_err(|e| InputError(e.to_string()))?;
    let band = cfg
        .band(efc_config::BandKind::Mono)
        .map_err(|e| InputError(e.to_string()))?;
    let model = LoopModel::new(&cfg.optics, &band, &cfg.control, efc_wfsc::sim::Mode::Fiber)
        .map_err(|e| InputError(e.to_string()))?;
    let lin = model.linearize(&DVector::zeros(model.bench().dm().n_actuators()))?;
    let g = LoopModel::stacked(&lin);
    let file = JacobianFile::new(
        &model,
        &g,
        &cfg.bench.name,
        &serde_json::to_string(&cfg.optics)?,
    );
    std::fs::write(&a.out, serde_json::to_string(&file)?)
        .with_context(|| format!("writing {}", a.out.display()))?;
    println!(
        "wrote {}: {}×{} Jacobian of {} ({} actuators controlled)",
        a.out.display(),
        g.nrows(),
        g.ncols(),
        cfg.bench.name,
        model.controlled().len()
    );
    Ok(())
}
