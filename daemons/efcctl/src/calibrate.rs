//! `efcctl calibrate`: the model Jacobian of the fibxel at the flat DM,
//! written as a file the controller can load (`[control] jacobian_file`;
//! [`efc_runs::calibration`]); with `--measured`, the fibxel's Jacobian
//! measured on the instance's bench by pokes and pairwise probing, beside
//! the model's ([`efc_runs::measured`]), the loop idle.

use crate::InputError;
use crate::bus::BusOpts;
use efc_runs::measured::PokeParams;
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
    /// Measure the fibxel's Jacobian on the running instance's bench (each
    /// controlled actuator poked ± `--poke-nm`, the field at each poke by
    /// pairwise probing; the loop must be idle) instead of the model's.
    #[arg(long)]
    measured: bool,
    /// Instance name (with `--measured`; default: the config's).
    #[arg(long)]
    instance: Option<String>,
    /// iceoryx2 prefix (with `--measured`; default: the config's).
    #[arg(long)]
    prefix: Option<String>,
    /// The poke's height [nm] (with `--measured`): larger pokes measure
    /// with less noise (σ_G ∝ 1/δ) until the photodiode saturates.
    #[arg(long, default_value_t = 5.0, value_parser = crate::flags::finite("nm"))]
    poke_nm: f64,
    /// Estimates of the unpoked field, whose scatter gives the noise
    /// (with `--measured`).
    #[arg(long, default_value_t = 4)]
    repeats: usize,
}

/// Run `efcctl calibrate`.
pub fn run(a: &CalibrateArgs) -> anyhow::Result<()> {
    let cfg = efc_config::Config::load(&a.config).map_err(|e| InputError(e.to_string()))?;
    if a.measured {
        return measured(a, &cfg);
    }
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

/// `efcctl calibrate --measured`: measures, prints the comparison with the
/// model, writes the JSON and the `.npy` (fibers × controlled, √NI / m).
fn measured(a: &CalibrateArgs, cfg: &efc_config::Config) -> anyhow::Result<()> {
    let p = PokeParams {
        poke_m: a.poke_nm * 1e-9,
        repeats: a.repeats,
    };
    p.validate()?;
    let opts = BusOpts {
        config: Some(a.config.clone()),
        instance: a.instance.clone(),
        prefix: a.prefix.clone(),
        root: None,
    };
    let bus = opts.open(&format!("efcctl-calibrate-{}", std::process::id()))?;
    // The pokes would mix with a run's probes.
    efc_runs::control::require_idle(&bus)?;
    let (m, file) = efc_runs::measured_bus::measure(&bus, cfg, &p, |i, n| {
        if i % 20 == 0 || i == n {
            eprintln!("calibrate: {i} of {n} actuators");
        }
    })?;
    println!(
        "{} fibxel(s) ({} fiber(s) × {} wavelength(s)): {} actuators poked ±{} nm, \
         probes {:.2} nm, {} DM states",
        m.rows.len(),
        cfg.optics.fibers.len(),
        m.rows.len() / cfg.optics.fibers.len().max(1),
        m.actuators.len(),
        a.poke_nm,
        m.probe_m * 1e9,
        m.dm_states
    );
    println!(
        "measured against the model: |ΔG|/|G| = {:.4} (noise {:.4}); gains rms {:.4}, \
         phases rms {:.2}° (actuators ≥ 10 % of the brightest)",
        m.relative_difference,
        m.noise_relative,
        m.gain_rms,
        m.phase_rms_rad.to_degrees()
    );
    let verdict = if m.efc_residual < 1.0 {
        "EFC with the model converges on this bench"
    } else {
        "EFC with the model does NOT converge on this bench: control with the measured Jacobian"
    };
    println!(
        "one EFC step of the model from the unpoked field leaves {:.3} of it on the bench \
         ({:.3} on the model itself): {verdict}",
        m.efc_residual, m.efc_residual_model
    );
    let text = serde_json::to_string_pretty(&m)?;
    std::fs::write(&a.out, text)
        .map_err(|e| anyhow::anyhow!("writing {}: {e}", a.out.display()))?;
    let stem = a.out.with_extension("");
    let (gain, phase) = m.maps(cfg.optics.dm.n_act);
    for (map, name, unit) in [(&gain, "gain", "ratio - 1"), (&phase, "phase", "deg")] {
        let path = PathBuf::from(format!("{}-{name}.png", stem.display()));
        efc_runs::measured::map_png(&path, map, unit)?;
        println!("wrote {}", path.display());
    }
    let path = PathBuf::from(format!("{}-jacobian.json", stem.display()));
    efc_runs::calibration::write(&path, &file)?;
    println!(
        "wrote {}: the measured Jacobian as `[control] jacobian_file`",
        path.display()
    );
    let npy = a.out.with_extension("npy");
    let g = m.jacobian();
    // Row-major: fiber by fiber (nalgebra's iterator is column-major).
    let rows = (0..g.nrows()).flat_map(|r| (0..g.ncols()).map(move |c| (r, c)));
    let bytes =
        efc_runs::calibration::npy_matrix(g.nrows(), g.ncols(), rows.map(|(r, c)| g[(r, c)]))?;
    std::fs::write(&npy, bytes).map_err(|e| anyhow::anyhow!("writing {}: {e}", npy.display()))?;
    println!(
        "wrote {} and {} (NumPy complex128, {}×{}, √NI per m)",
        a.out.display(),
        npy.display(),
        g.nrows(),
        g.ncols()
    );
    Ok(())
}
