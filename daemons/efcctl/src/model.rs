//! `efcctl model`: evaluate the optical model of a bench configuration
//! ([`efc_runs::model_run`]).

use crate::InputError;
use efc_config::Config;
use efc_runs::model_run::{BandChoice, ModelRequest, evaluate};
use std::path::PathBuf;
use std::time::Instant;

/// Arguments of `efcctl model`.
#[derive(clap::Args, Debug)]
pub struct ModelArgs {
    /// Bench configuration file (TOML).
    #[arg(long)]
    config: PathBuf,
    /// Pupil phase map [rad at λ0] replacing the configured aberrations: a
    /// FITS image of pupil_samples × pupil_samples, cell-centred samples
    /// spanning exactly D, first row at y = −D/2, first column at x = −D/2.
    #[arg(long)]
    aberrations: Option<PathBuf>,
    /// Pupil fractional amplitude map (field × (1 + a)), same grid as the
    /// phase map; only with --aberrations.
    #[arg(long, requires = "aberrations")]
    amplitude: Option<PathBuf>,
    /// Which band(s) to evaluate.
    #[arg(long, value_enum, default_value_t = BandChoice::Both)]
    band: BandChoice,
    /// Print one JSON object instead of tables.
    #[arg(long)]
    json: bool,
    /// Write PSFs (coronagraphic and not) and the aberration maps as FITS and PNG here.
    #[arg(long)]
    save_dir: Option<PathBuf>,
}

/// Run `efcctl model`.
pub fn run(args: &ModelArgs) -> anyhow::Result<()> {
    let t0 = Instant::now();
    let cfg = Config::load(&args.config).map_err(|e| InputError(e.to_string()))?;
    let req = ModelRequest {
        config: &args.config,
        phase: args.aberrations.as_deref(),
        amplitude: args.amplitude.as_deref(),
        bands: args.band.kinds(),
        save_dir: args.save_dir.as_deref(),
    };
    let mut out = evaluate(&cfg, &req)?;
    out.total_seconds = t0.elapsed().as_secs_f64();
    print!("{}", out.text(args.json)?);
    Ok(())
}
