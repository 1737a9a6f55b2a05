//! `efcctl simulate`: the in-process closed loop of efc-wfsc on a bench
//! configuration, and the tip-tilt sensitivity study (their products are
//! [`efc_runs::sim_run`]'s).

use crate::InputError;
use anyhow::Context;
use efc_config::{BandKind, Config};
use efc_optics::Band;
use efc_wfsc::sim::{EstimatorKind, IterationRecord, Mode, PlantParams, SimSettings, Simulation};
use std::path::PathBuf;
use std::time::Instant;

/// Arguments shared by the closed loop and the studies.
#[derive(clap::Args, Debug, Clone)]
pub struct LoopArgs {
    /// Bench configuration file (TOML).
    #[arg(long)]
    config: PathBuf,
    /// Sense and null the fibxels (fiber) or camera pixels in a dark hole (pixel).
    #[arg(long, value_enum, default_value_t = Mode::Fiber)]
    mode: Mode,
    /// Field estimator.
    #[arg(long, value_enum, default_value_t = EstimatorKind::Pairwise)]
    estimator: EstimatorKind,
    /// Number of control iterations.
    #[arg(long, default_value_t = 10)]
    iterations: usize,
    /// Light the truth is evaluated in.
    #[arg(long, value_enum, default_value_t = BandKind::Mono)]
    band: BandKind,
    /// Wavelengths the Jacobian spans (and the estimator's spectral channels).
    #[arg(long, value_enum, default_value_t = BandKind::Mono)]
    control_band: BandKind,
    /// Seed of the noise and of the actuator gain errors.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Ignore [plant]: truth = model, noiseless.
    #[arg(long)]
    ideal_plant: bool,
    /// Output directory (created).
    #[arg(long)]
    out: PathBuf,
}

/// Arguments of `efcctl simulate`.
#[derive(clap::Args, Debug)]
#[command(args_conflicts_with_subcommands = true)]
pub struct SimulateArgs {
    #[command(subcommand)]
    study: Option<Study>,
    #[command(flatten)]
    run: Option<LoopArgs>,
}

#[derive(clap::Subcommand, Debug)]
enum Study {
    /// The paper's Fig. 5: after a fiber-EFC null, displace the fiber in 8
    /// directions by 0 to 1 % λ0/D and record the SMF NI at λ0 and the band edges.
    Tiptilt(LoopArgs),
}

struct Prepared {
    cfg: Config,
    text: String,
    eval: Band,
    control: Band,
    settings: SimSettings,
}

fn prepare(a: &LoopArgs) -> anyhow::Result<Prepared> {
    let cfg = Config::load(&a.config).map_err(|e| InputError(e.to_string()))?;
    let text = std::fs::read_to_string(&a.config)?;
    let band = |k| {
        cfg.band(k)
            .map_err(|e| InputError(format!("{}: {e}", a.config.display())))
    };
    let eval = band(a.band)?;
    let control = band(a.control_band)?;
    let settings = SimSettings {
        mode: a.mode,
        estimator: a.estimator,
        iterations: a.iterations,
        control: cfg.control.clone(),
        plant: if a.ideal_plant {
            PlantParams::default()
        } else {
            cfg.plant.clone()
        },
        seed: a.seed,
    };
    if !a.ideal_plant && (cfg.plant.vortex_leakage > 0.0 || cfg.plant.opposite_polarization > 0.0) {
        eprintln!(
            "note: efcctl simulate does not model [plant] vortex_leakage and opposite_polarization \
             (the daemons' efc-plant does); they are ignored here"
        );
    }
    Ok(Prepared {
        cfg,
        text,
        eval,
        control,
        settings,
    })
}

/// Run `efcctl simulate`.
pub fn run(args: &SimulateArgs) -> anyhow::Result<()> {
    match (&args.study, &args.run) {
        (Some(Study::Tiptilt(a)), _) => tiptilt(a),
        (None, Some(a)) => closed_loop(a).map(|_| ()),
        (None, None) => Err(InputError(
            "simulate needs --config and --out (see efcctl simulate --help)".into(),
        )
        .into()),
    }
}

fn build(a: &LoopArgs, p: &Prepared) -> anyhow::Result<Simulation> {
    Simulation::new(&p.cfg.optics, &p.eval, &p.control, p.settings.clone())
        .map_err(|e| InputError(format!("{}: {e}", a.config.display())).into())
}

fn line(r: &IterationRecord) -> String {
    format!(
        "it {:3}  SMF NI {:.3e}  pix-ap NI {:.3e}  mean NI {:.3e}  DM rms {:6.2} nm  est err {:.2e}  log10reg {:5.1}  clipped {}",
        r.iteration,
        r.band.smf_ni[0],
        r.band.pixel_aperture_ni[0],
        r.band.mean_disc_ni[0],
        r.dm.rms_m * 1e9,
        r.estimate_error,
        r.log10reg,
        r.clipped
    )
}

fn closed_loop(a: &LoopArgs) -> anyhow::Result<(Simulation, Vec<IterationRecord>)> {
    let t0 = Instant::now();
    let p = prepare(a)?;
    std::fs::create_dir_all(&a.out)
        .with_context(|| format!("cannot create {}", a.out.display()))?;
    std::fs::write(a.out.join("config.toml"), &p.text)?;
    std::fs::write(
        a.out.join("run.txt"),
        format!(
            "mode {}\nestimator {}\niterations {}\nband {}\ncontrol_band {}\nseed {}\nideal_plant {}\n",
            a.mode, a.estimator, a.iterations, a.band, a.control_band, a.seed, a.ideal_plant
        ),
    )?;
    let mut sim = build(a, &p)?;
    println!(
        "{} {} EFC, {} estimator, truth in {} light ({} λ), control over {} λ, {} actuators controlled (setup {:.2} s)",
        p.cfg.bench.name,
        a.mode,
        a.estimator,
        a.band,
        p.eval.wavelengths_m.len(),
        p.control.wavelengths_m.len(),
        sim.controlled().len(),
        t0.elapsed().as_secs_f64()
    );
    let before = efc_runs::sim_run::camera_ni(sim.truth(), &sim.true_surface(&sim.command));
    let recs = sim
        .run(|r| println!("{}", line(r)))
        .map_err(|e| anyhow::anyhow!("simulation failed: {e}"))?;
    let after = efc_runs::sim_run::camera_ni(sim.truth(), &sim.true_surface(&sim.command));
    let title = format!("{} {} EFC, {} light", p.cfg.bench.name, a.mode, a.band);
    let surface = sim.true_surface(&sim.command);
    efc_runs::sim_run::write_products(
        &a.out,
        &title,
        &recs,
        sim.truth(),
        &surface,
        &before,
        &after,
    )?;
    println!(
        "wrote {} ({:.2} s)",
        a.out.display(),
        t0.elapsed().as_secs_f64()
    );
    Ok((sim, recs))
}

/// The tip-tilt study (paper §5.1, Fig. 5).
fn tiptilt(a: &LoopArgs) -> anyhow::Result<()> {
    if a.mode != Mode::Fiber {
        return Err(InputError(
            "the tip-tilt study runs after a fiber-EFC null: use --mode fiber".into(),
        )
        .into());
    }
    let (sim, _) = closed_loop(a)?;
    let p = prepare(a)?;
    // λ0 and the band edges.
    let band = p
        .cfg
        .band(BandKind::Broad)
        .map_err(|e| InputError(e.to_string()))?;
    let lam0 = p.cfg.optics.lambda0_nm * 1e-9;
    let wls = [
        band.wavelengths_m[0],
        lam0,
        band.wavelengths_m[band.wavelengths_m.len() - 1],
    ];
    let study_band = Band {
        wavelengths_m: wls.to_vec(),
        weights: vec![1.0 / 3.0; 3],
    };
    let mut study = Simulation::new(&p.cfg.optics, &study_band, &p.control, p.settings.clone())
        .map_err(|e| InputError(e.to_string()))?;
    study.command = sim.command.clone();
    let (csv, series) = efc_runs::sim_run::tiptilt(&study, &wls);
    std::fs::write(a.out.join("tiptilt.csv"), csv)?;
    efc_runs::sim_run::tiptilt_plot(&a.out, &series, lam0)?;
    println!("wrote {}/tiptilt.csv and tiptilt.png", a.out.display());
    Ok(())
}
