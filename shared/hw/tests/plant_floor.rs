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
