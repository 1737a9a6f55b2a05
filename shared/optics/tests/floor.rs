//! The fiber path at its floor against the full propagation: the fibxels of
//! a DM state from the pupil-plane modes ([`FiberFloor`]) equal those of
//! `Bench::propagate` on the shipped bench (aberrated, the broad band).

use crate::common;

use efc_optics::rng::SeededRng;
use efc_optics::{Bench, FiberFloor};
use nalgebra::DVector;

/// Several DM states (flat, nm-scale random, a 40 nm sine, a 200 nm
/// random draw) at every wavelength of the broad band, N = 64: every
/// fibxel within 1e-12 of the propagated one, relative.
#[test]
fn floor_equals_propagation_on_the_shipped_bench() {
    let bench = Bench::new(&common::hcst(64), &common::broad()).expect("bench");
    let floor = FiberFloor::new(&bench);
    assert!(floor.n_support() < 64 * 64 && floor.n_support() > 3000);
    let n_act = bench.dm().n_actuators();
    let mut rng = SeededRng::new(8);
    let states = [
        DVector::zeros(n_act),
        DVector::from_fn(n_act, |_, _| 2e-9 * rng.normal()),
        DVector::from_fn(n_act, |k, _| 40e-9 * (0.9 * (k % 12) as f64).sin()),
        DVector::from_fn(n_act, |_, _| 200e-9 * rng.normal()),
    ];
    let mut worst = 0.0f64;
    for u in &states {
        let s = bench.dm().surface(u);
        let fast = floor.values(&s, [0.0, 0.0]);
        assert_eq!(fast.len(), 5);
        for (c, x) in fast.iter().enumerate() {
            let slow = bench.propagate(c, &s).fibxels;
            assert_eq!(x.len(), slow.len());
            for (a, b) in x.iter().zip(&slow) {
                worst = worst.max((a - b).norm() / b.norm());
            }
        }
    }
    eprintln!("floor vs propagation: worst relative error {worst:.2e}");
    assert!(worst <= 1e-12, "worst relative error {worst:e}");
}
