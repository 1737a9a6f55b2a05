//! The plant's drift (`[plant.drift]`) against the in-process truth: the
//! same seed and steps give the same drifted fiber power.

use efc_hw::plant::Plant;
use efc_optics::rng::SeededRng;
use efc_optics::{Band, BenchParams};
use efc_wfsc::drift::DriftParams;
use efc_wfsc::sim::{ControlParams, EstimatorKind, Mode, PlantParams, SimSettings, Simulation};
use nalgebra::DVector;

fn table() -> toml::Table {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../config/hcst-t.toml");
    toml::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

/// After 0 to 3 steps of a walk of Noll 2–11 (1 nm rms) and of the fiber
/// (0.02 λ0/D rms per axis), the plant's fiber power (the shipped `[plant]`,
/// with and without its two limits, vortex leakage and the other
/// polarization; N = 64, λ0) equals the in-process truth's for the same seed
/// to 1e-10 relative, at a random DM state.
#[test]
fn drifted_fiber_power_equals_the_in_process_truth() {
    for limits in [false, true] {
        drifted_equal(limits);
    }
}

fn drifted_equal(limits: bool) {
    let t = table();
    let mut optics: BenchParams = t["optics"].clone().try_into().unwrap();
    optics.pupil_samples = 64;
    let mut plant: PlantParams = t["plant"].clone().try_into().unwrap();
    if !limits {
        plant.vortex_leakage = 0.0;
        plant.opposite_polarization = 0.0;
    }
    assert_eq!(limits, plant.opposite_polarization > 0.0);
    plant.drift = Some(DriftParams {
        seed: 11,
        zernike_modes: (2..=11).collect(),
        zernike_step_nm: 1.0,
        fiber_step_lam0_d: 0.02,
        step_period_s: 0.1,
    });
    let mono = Band::mono(635.0);
    let seed = 4;
    let mut bench = Plant::new(&optics, &mono, &plant, seed).unwrap();
    let control: ControlParams = t["control"].clone().try_into().unwrap();
    let settings = SimSettings {
        mode: Mode::Fiber,
        estimator: EstimatorKind::Pairwise,
        iterations: 1,
        control,
        plant,
        seed,
        readout: efc_wfsc::sim::Readout::PerChannel,
    };
    let mut sim = Simulation::new(&optics, &mono, &mono, settings).unwrap();
    let n = bench.n_actuators();
    let mut rng = SeededRng::new(5);
    let u: Vec<f64> = (0..n).map(|_| 2e-9 * rng.normal()).collect();
    let p0 = sim.truth().channels()[0].p0;
    for step in 0..=3 {
        let got = bench.fiber_power(&u, [0.0, 0.0])[0];
        let want = sim.truth_powers(0, &DVector::from_vec(u.clone()))[0] / p0;
        let rel = (got - want).abs() / want;
        assert!(
            rel < 1e-10,
            "limits {limits}, step {step}: plant {got:e}, in process {want:e} ({rel:e})"
        );
        bench.step_drift().unwrap();
        sim.step_drift().unwrap();
    }
}
