//! `efcctl align`: where a fiber is on the bench, from a DM sine scan
//! through the instance's DM writer and photodiode ([`efc_runs::align`]),
//! with the loop idle; prints the position and its offset from the model,
//! and writes the scan as JSON.

use crate::InputError;
use crate::bus::BusOpts;
use crate::dmtools::with_default_config;
use efc_runs::align_bus::{ScanParams, scan};
use std::path::PathBuf;

/// Arguments of `efcctl align`.
#[derive(clap::Args, Debug)]
pub struct AlignArgs {
    #[command(flatten)]
    opts: BusOpts,
    /// The fiber (index in `[[optics.fibers]]`).
    #[arg(long, default_value_t = 0)]
    fiber: usize,
    /// Spacing of the scan's grid [λ0/D].
    #[arg(long, default_value_t = 0.25, value_parser = crate::flags::finite("λ0/D"))]
    step: f64,
    /// Points along each side of the grid (odd, ≥ 3).
    #[arg(long, default_value_t = 5)]
    points: usize,
    /// Height of the sines [nm].
    #[arg(long, default_value_t = 2.0, value_parser = crate::flags::finite("nm"))]
    nm: f64,
    /// The scan as JSON (positions in λ0/D; couplings in SMF NI).
    #[arg(long)]
    out: Option<PathBuf>,
}

/// Run `efcctl align`.
pub fn align(a: &AlignArgs) -> anyhow::Result<()> {
    if a.points < 3 || a.points.is_multiple_of(2) || a.points > 15 {
        return Err(InputError(format!("--points {}: odd, 3 to 15", a.points)).into());
    }
    if !(a.step > 0.0 && a.step <= 1.0 && a.nm > 0.0 && a.nm <= 20.0) {
        return Err(InputError("--step must be in (0, 1] λ0/D and --nm in (0, 20]".into()).into());
    }
    let opts = with_default_config(&a.opts);
    let path = opts.config.clone().unwrap_or_default();
    let cfg = efc_config::Config::load(&path).map_err(|e| InputError(e.to_string()))?;
    let bus = opts.open(&format!("efcctl-align-{}", std::process::id()))?;
    // The scan's sines would mix with a run's probes.
    efc_runs::control::require_idle(&bus)?;
    let p = ScanParams {
        fiber: a.fiber,
        step: a.step,
        n: a.points,
        height_m: a.nm * 1e-9,
    };
    let r = scan(&bus, &cfg, &p)?;
    println!(
        "fiber {}: at ({:.4}, {:.4}) λ0/D on the bench, the model's ({:.4}, {:.4}): \
         offset ({:+.4}, {:+.4}) λ0/D ({} DM states)",
        r.fiber,
        r.bench_lam0_d[0],
        r.bench_lam0_d[1],
        r.model_lam0_d[0],
        r.model_lam0_d[1],
        r.offset_lam0_d[0],
        r.offset_lam0_d[1],
        2 * efc_runs::align::PHASES.len() * r.points.len() + 1
    );
    if let Some(out) = &a.out {
        let text = serde_json::to_string_pretty(&r)?;
        std::fs::write(out, text).map_err(|e| anyhow::anyhow!("writing {}: {e}", out.display()))?;
        println!("wrote {}", out.display());
    }
    Ok(())
}
