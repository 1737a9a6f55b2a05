//! The plant's fiber powers from the pupil-plane modes against the full
//! propagation: the shipped bench and `[plant]` (aberrations, gain errors,
//! the shifted stop and fiber, leakage, the other polarization), the broad
//! band, several DM states and tip-tilts, at N = 64.

use efc_hw::plant::Plant;
use efc_optics::rng::SeededRng;
use efc_optics::{BandParams, BenchParams};
use efc_wfsc::sim::PlantParams;

fn table() -> toml::Table {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../config/hcst-t.toml");
    toml::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

/// Worst relative difference of the fast and propagated fiber powers over
/// the DM states and tip-tilts, for `[plant]` with `eta` in the other
/// polarization.
fn worst_relative_error(eta: f64) -> f64 {
    let t = table();
    let mut optics: BenchParams = t["optics"].clone().try_into().unwrap();
    optics.pupil_samples = 64;
    let band = BandParams::resolve(&t["bands"]["broad"].clone().try_into().unwrap()).unwrap();
    assert_eq!(band.wavelengths_m.len(), 5);
    let mut plant_params: PlantParams = t["plant"].clone().try_into().unwrap();
    assert!(plant_params.vortex_leakage > 0.0 && plant_params.opposite_polarization > 0.0);
    plant_params.opposite_polarization = eta;
    let plant = Plant::new(&optics, &band, &plant_params, 3).unwrap();
    let n = plant.n_actuators();
    let mut rng = SeededRng::new(17);
    let states: Vec<Vec<f64>> = vec![
        vec![0.0; n],
        (0..n).map(|_| 2e-9 * rng.normal()).collect(),
        (0..n).map(|k| 30e-9 * (0.7 * k as f64).cos()).collect(),
        (0..n).map(|_| 150e-9 * rng.normal()).collect(),
    ];
    let mut worst = 0.0f64;
    for u in &states {
        for tt in [[0.0, 0.0], [0.4, -0.25]] {
            let fast = plant.fiber_power(u, tt);
            let slow = plant.fiber_power_propagated(u, tt);
            assert_eq!(fast.len(), slow.len());
            for (a, b) in fast.iter().zip(&slow) {
                worst = worst.max((a - b).abs() / b);
            }
            assert_eq!(plant.light(u, tt).fiber_power, fast);
        }
    }
    worst
}

#[test]
fn fiber_power_equals_propagation_shipped_plant() {
    let worst = worst_relative_error(
        table()["plant"]["opposite_polarization"]
            .as_float()
            .unwrap(),
    );
    eprintln!("plant fiber power, shipped [plant]: worst relative error {worst:.2e}");
    assert!(worst <= 1e-12, "{worst:e}");
}

#[test]
fn fiber_power_equals_propagation_unpolarized() {
    let worst = worst_relative_error(0.5);
    eprintln!("plant fiber power, unpolarized: worst relative error {worst:.2e}");
    assert!(worst <= 1e-12, "{worst:e}");
}

/// `light()` is `camera()` and `fiber_power()` together.
#[test]
fn light_is_camera_and_fiber_power() {
    let t = table();
    let mut optics: BenchParams = t["optics"].clone().try_into().unwrap();
    optics.pupil_samples = 32;
    let plant_params: PlantParams = t["plant"].clone().try_into().unwrap();
    let plant = Plant::new(&optics, &efc_optics::Band::mono(635.0), &plant_params, 1).unwrap();
    let u: Vec<f64> = (0..plant.n_actuators())
        .map(|k| 1e-9 * (k as f64).sin())
        .collect();
    let light = plant.light(&u, [0.1, 0.2]);
    let (camera, size) = plant.camera(&u, [0.1, 0.2]);
    assert_eq!((light.camera, light.camera_size), (camera, size));
    assert_eq!(light.fiber_power, plant.fiber_power(&u, [0.1, 0.2]));
}

/// The in-process loop's truth (efc-wfsc's `Simulation`) and efc-plant
/// compute the same light: for the shipped `[plant]` (leakage, 0.5 % in
/// the other polarization) and for unpolarized light, the detected fibxel
/// powers of several DM commands and the records' band SMF NI (broad band)
/// equal `Plant::fiber_power` to 1e-12 relative (the same seed draws the
/// same actuator gains).
#[test]
fn in_process_truth_equals_the_plant() {
    use efc_wfsc::sim::{EstimatorKind, Mode, SimSettings, Simulation};
    use nalgebra::DVector;
    let t = table();
    let mut optics: BenchParams = t["optics"].clone().try_into().unwrap();
    optics.pupil_samples = 64;
    let mono = efc_optics::Band::mono(635.0);
    let broad = BandParams::resolve(&t["bands"]["broad"].clone().try_into().unwrap()).unwrap();
    for eta in [t["plant"]["opposite_polarization"].as_float().unwrap(), 0.5] {
        let mut plant_params: PlantParams = t["plant"].clone().try_into().unwrap();
        plant_params.opposite_polarization = eta;
        let settings = SimSettings {
            mode: Mode::Fiber,
            estimator: EstimatorKind::Perfect,
            iterations: 0,
            control: t["control"].clone().try_into().unwrap(),
            plant: plant_params.clone(),
            seed: 3,
            readout: efc_wfsc::sim::Readout::PerChannel,
        };
        let sim = Simulation::new(&optics, &mono, &mono, settings.clone()).unwrap();
        let plant = Plant::new(&optics, &mono, &plant_params, 3).unwrap();
        let p0 = plant.bench().channels()[0].p0;
        let n = plant.n_actuators();
        let mut rng = SeededRng::new(5);
        let mut worst = 0.0f64;
        for u in [
            vec![0.0; n],
            (0..n).map(|_| 3e-9 * rng.normal()).collect::<Vec<f64>>(),
            (0..n).map(|k| 20e-9 * (0.3 * k as f64).sin()).collect(),
        ] {
            let want = plant.fiber_power(&u, [0.0, 0.0]);
            let got = sim.truth_powers(0, &DVector::from_vec(u));
            assert_eq!(got.len(), want.len());
            for (g, w) in got.iter().zip(&want) {
                worst = worst.max((g / p0 - w).abs() / w);
            }
        }
        // The records' SMF NI over the broad band, at the flat DM.
        let mut sim = Simulation::new(&optics, &broad, &mono, settings).unwrap();
        let rec = sim.run(|_| {}).unwrap();
        let plant = Plant::new(&optics, &broad, &plant_params, 3).unwrap();
        let want = plant.fiber_power(&vec![0.0; n], [0.0, 0.0]);
        for (g, w) in rec[0].band.smf_ni.iter().zip(&want) {
            worst = worst.max((g - w).abs() / w);
        }
        eprintln!("η = {eta}: in-process truth vs plant, worst relative difference {worst:.2e}");
        assert!(worst <= 1e-12, "η = {eta}: {worst:e}");
    }
}
