//! The loop's fibxel evaluations without a propagation: the model's
//! (`LoopModel::element_values`, used by `model_cost`) and the truth's
//! (`Simulation::truth_values`, with the plant's vortex leakage ε: the
//! Lyot field √(1−ε) V E + √ε E) in fiber mode equal the propagated
//! fibxels on the shipped bench and `[plant]`, broad band, N = 64.

use crate::common;
use common::*;
use efc_optics::LinearOperator;
use efc_optics::rng::SeededRng;
use efc_wfsc::engine::LoopModel;
use efc_wfsc::jacobian::Elements;
use efc_wfsc::sim::{EstimatorKind, Mode, Simulation};
use nalgebra::DVector;

#[test]
fn fiber_mode_values_equal_propagation() {
    let optics = optics(64);
    let band = band(600.0, 650.0, 5);
    let model = LoopModel::new(&optics, &band, &control(), Mode::Fiber).unwrap();
    let sim = Simulation::new(
        &optics,
        &band,
        &band,
        settings(Mode::Fiber, EstimatorKind::Perfect, 1, plant()),
    )
    .unwrap();
    let n_act = optics.dm.n_act.pow(2);
    let mut rng = SeededRng::new(12);
    let mut worst = 0.0f64;
    for amp in [0.0, 2e-9, 50e-9] {
        let u = DVector::from_fn(n_act, |_, _| amp * rng.normal());
        let bench = model.bench();
        let surface = bench.dm().surface(&u);
        let truth = sim.truth();
        let true_surface = sim.true_surface(&u);
        for c in 0..band.wavelengths_m.len() {
            let slow = Elements::fibxels(bench, c)
                .values(&bench.vortex().forward(&bench.pupil_field(c, &surface)));
            let e = truth.pupil_field(c, &true_surface);
            let mut lyot = truth.vortex().forward(&e);
            let eps = plant().vortex_leakage;
            assert!(eps > 0.0);
            let (a, b) = ((1.0 - eps).sqrt(), eps.sqrt());
            lyot.data.zip_apply(&e.data, |l, p| *l = *l * a + p * b);
            let truth_slow = Elements::fibxels(truth, c).values(&lyot);
            let pairs = [
                (model.element_values(c, &surface), slow),
                (sim.truth_values(c, &u), truth_slow),
            ];
            for (fast, slow) in pairs {
                assert_eq!(fast.len(), slow.len());
                for (a, b) in fast.iter().zip(&slow) {
                    worst = worst.max((a - b).norm() / b.norm());
                }
            }
        }
    }
    eprintln!("model and truth fibxels vs propagation: worst relative error {worst:.2e}");
    assert!(worst <= 1e-12, "{worst:e}");
}
