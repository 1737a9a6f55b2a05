//! `efcctl simulate`: the in-process closed loop of efc-wfsc on a bench
//! configuration, and the tip-tilt sensitivity study ([`efc_runs::sim_loop`]).

use crate::InputError;
use anyhow::{bail, ensure};
use efc_config::Config;
use efc_runs::sim_loop::{self, LoopRequest as LoopArgs, LoopRun, Prepared};
use efc_wfsc::sim::Mode;
use std::time::Instant;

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

/// Run `efcctl simulate`.
pub fn run(args: &SimulateArgs) -> anyhow::Result<()> {
    match (&args.study, &args.run) {
        (Some(Study::Tiptilt(a)), _) => tiptilt(a),
        (None, Some(a)) => closed_loop(a).map(drop),
        (None, None) => bail!(InputError(
            "simulate needs --config and --out (see efcctl simulate --help)".into()
        )),
    }
}

fn prepare(a: &LoopArgs) -> anyhow::Result<(Config, Prepared)> {
    let cfg = Config::load(&a.config).map_err(|e| InputError(e.to_string()))?;
    let p = sim_loop::prepare(&cfg, a)?;
    Ok((cfg, p))
}

fn closed_loop(a: &LoopArgs) -> anyhow::Result<LoopRun> {
    let t0 = Instant::now();
    let (cfg, p) = prepare(a)?;
    let secs = || t0.elapsed().as_secs_f64();
    let line = |sim: &_| a.setup_line(&cfg, &p, sim);
    let setup = |sim: &_| println!("{} (setup {:.2} s)", line(sim), secs());
    let each = |r: &_| println!("{}", efc_runs::sim_run::iteration_line(r));
    let mut run = sim_loop::closed_loop(&cfg, a, &p, setup, each)?;
    // What the readout cost: a spectrometer reads every channel of a DM
    // state at once, a per-channel photodiode one channel per DM state.
    let states = run.sim.dm_states();
    let total = states.last().copied().unwrap_or(0);
    println!(
        "{total} DM states measured ({} per iteration, {} readout)",
        total / a.iterations.max(1),
        p.settings.readout
    );
    if a.maintain > 0 {
        println!(
            "maintenance: {} iterations, hold {}, {} probe(s) per EKF iteration",
            a.maintain, a.hold, a.hold_probes
        );
        if run.sim.drift().is_some() && a.mode == Mode::Fiber {
            // The model's E|δx|² per step in NI (its fibxel's P0).
            let p0 = run
                .sim
                .model()
                .channels()
                .first()
                .map_or(f64::NAN, |c| c.p0);
            let q = run.sim.model_drift_var()? / p0;
            println!("the model's drift per step E|δx|² {q:.3e} NI");
        }
        let each = |r: &_, states: usize| {
            let line = efc_runs::sim_run::iteration_line(r);
            println!("maintain {line}  DM states {states}");
        };
        sim_loop::maintain(&mut run, a, each)?;
    }
    println!("wrote {} ({:.2} s)", a.out.display(), secs());
    Ok(run)
}

/// The tip-tilt study (paper §5.1, Fig. 5).
fn tiptilt(a: &LoopArgs) -> anyhow::Result<()> {
    let why = "the tip-tilt study runs after a fiber-EFC null: use --mode fiber";
    ensure!(a.mode == Mode::Fiber, InputError(why.into()));
    let null = closed_loop(a)?.sim.command;
    let (cfg, p) = prepare(a)?;
    sim_loop::tiptilt(&cfg, a, &p, &null)?;
    println!("wrote {}/tiptilt.csv and tiptilt.png", a.out.display());
    Ok(())
}
