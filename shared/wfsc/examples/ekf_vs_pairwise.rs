//! SMF NI against the number of DM states measured: pairwise probing (the
//! unprobed state and 2 pairs, 5 states an iteration) against the EKF (the
//! unprobed state and every pair in its first iteration, then the unprobed
//! state and one pair, 3 states an iteration), in the in-process
//! loop with the configuration's `[plant]` (its photodiode noise, gain
//! errors, Lyot shift and fiber offset; its vortex leakage and other
//! polarization set to 0, so that the estimators are compared below the
//! ≈ 7e-7 floor those set for a one-polarization model), monochromatic
//! fiber EFC at λ0, the same seeds for both.
//!
//! Each row is a number of DM states S; a column is the SMF NI of the truth
//! at the last iteration whose estimates measured at most S states, as the
//! geometric mean over the seeds (and the worst seed's).
//!
//! Run: `cargo run --release -p efc-wfsc --example ekf_vs_pairwise [-- config/hcst-t.toml SEEDS STATES N]`
//! (defaults: 16 seeds, 300 states, N = the file's pupil_samples).

use efc_optics::{Band, BenchParams};
use efc_wfsc::sim::{ControlParams, EstimatorKind, Mode, PlantParams, SimSettings, Simulation};

/// (DM states measured, SMF NI) at each record of a run.
type Curve = Vec<(usize, f64)>;

/// The curve of one run, and the EKF's (resets, refused readings).
fn run_one(
    p: &BenchParams,
    control: &ControlParams,
    plant: &PlantParams,
    estimator: EstimatorKind,
    states: usize,
    seed: u64,
) -> Result<(Curve, (usize, usize)), String> {
    let mono = Band::mono(p.lambda0_nm);
    let s = SimSettings {
        mode: Mode::Fiber,
        estimator,
        // Enough iterations for `states` DM states (at least 2 an iteration).
        iterations: states / 2 + 1,
        control: control.clone(),
        plant: plant.clone(),
        seed,
        readout: efc_wfsc::sim::Readout::PerChannel,
    };
    let mut sim = Simulation::new(p, &mono, &mono, s).map_err(|e| e.to_string())?;
    let mut ni = Vec::new();
    sim.run(|r| ni.push(r.band.smf_ni[0]))
        .map_err(|e| e.to_string())?;
    let out = sim
        .dm_states()
        .iter()
        .zip(ni)
        .map(|(&s, n)| (s, n))
        .take_while(|(s, _)| *s <= states)
        .collect();
    Ok((out, sim.ekf_events()))
}

fn run() -> Result<(), String> {
    let args: Vec<String> = std::env::args().collect();
    let path = args
        .get(1)
        .cloned()
        .unwrap_or_else(|| "config/hcst-t.toml".into());
    let num = |i: usize, d: usize| -> Result<usize, String> {
        args.get(i).map_or(Ok(d), |a| {
            a.parse().map_err(|e| format!("argument {i} ({a}): {e}"))
        })
    };
    let seeds = num(2, 16)?;
    let states = num(3, 300)?;
    let text = std::fs::read_to_string(&path).map_err(|e| format!("{path}: {e}"))?;
    let t: toml::Table = toml::from_str(&text).map_err(|e| format!("{path}: {e}"))?;
    let get = |k: &str| t.get(k).cloned().ok_or(format!("{path}: no [{k}]"));
    let mut p: BenchParams = get("optics")?
        .try_into()
        .map_err(|e| format!("[optics]: {e}"))?;
    p.pupil_samples = num(4, p.pupil_samples)?;
    let control: ControlParams = get("control")?
        .try_into()
        .map_err(|e| format!("[control]: {e}"))?;
    let mut plant: PlantParams = get("plant")?
        .try_into()
        .map_err(|e| format!("[plant]: {e}"))?;
    plant.vortex_leakage = 0.0;
    plant.opposite_polarization = 0.0;
    let per_pw = 1 + 2 * control.probes.pairs;
    let mut pw = Vec::new();
    let mut ekf = Vec::new();
    let mut events = (0, 0);
    for seed in 1..=seeds as u64 {
        pw.push(run_one(&p, &control, &plant, EstimatorKind::Pairwise, states, seed)?.0);
        let (ni, ev) = run_one(&p, &control, &plant, EstimatorKind::Ekf, states, seed)?;
        events.0 += ev.0;
        events.1 += ev.1;
        ekf.push(ni);
    }
    // The NI after s states: the last record with at most s states measured.
    let at = |runs: &[Curve], s: usize| -> (f64, f64) {
        let v: Vec<f64> = runs
            .iter()
            .map(|r| {
                r.iter()
                    .rev()
                    .find(|(n, _)| *n <= s)
                    .map_or(f64::NAN, |x| x.1)
            })
            .collect();
        let g = (v.iter().map(|x| x.ln()).sum::<f64>() / v.len() as f64).exp();
        (g, v.iter().cloned().fold(0.0, f64::max))
    };
    println!(
        "{path}, N = {}, fiber mode at {} nm, {seeds} seeds; SMF NI (geometric mean over the seeds; worst seed)",
        p.pupil_samples, p.lambda0_nm
    );
    println!(
        "| DM states | pairwise ({per_pw} an iteration) | EKF ({per_pw}, then 3 an iteration) | pairwise / EKF |"
    );
    println!("|---|---|---|---|");
    let step = 15;
    for s in (0..=states).step_by(step) {
        let (a, aw) = at(&pw, s);
        let (b, bw) = at(&ekf, s);
        println!(
            "| {s} | {a:.2e} ({aw:.1e}) | {b:.2e} ({bw:.1e}) | {:.1} |",
            a / b
        );
    }
    // The DM states each needs to reach (geometric mean) depths.
    println!();
    println!("| SMF NI reached | pairwise: DM states | EKF: DM states |");
    println!("|---|---|---|");
    let first = |runs: &[Curve], depth: f64| -> String {
        (0..=states)
            .find(|&s| at(runs, s).0 <= depth)
            .map_or("not reached".into(), |s| s.to_string())
    };
    for depth in [1e-8, 1e-9, 3e-10, 1e-10, 3e-11, 1e-11, 3e-12, 1e-12] {
        println!(
            "| {depth:.0e} | {} | {} |",
            first(&pw, depth),
            first(&ekf, depth)
        );
    }
    println!(
        "\nEKF: {} element resets on divergence, {} readings refused (saturated) over the {seeds} runs",
        events.0, events.1
    );
    Ok(())
}

fn main() {
    if let Err(e) = run() {
        eprintln!("ekf_vs_pairwise: {e}");
        std::process::exit(2);
    }
}
