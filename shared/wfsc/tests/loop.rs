//! Closed-loop checks of the paper's algorithm on the HCST-T model.

use crate::common;
use common::*;
use efc_optics::Band;
use efc_wfsc::sim::{EstimatorKind, Mode, PlantParams, Simulation};

#[test]
fn noiseless_fiber_efc_pairwise_reaches_1e10() {
    let mono = Band::mono(635.0);
    let s = settings(
        Mode::Fiber,
        EstimatorKind::Pairwise,
        10,
        PlantParams::default(),
    );
    let mut sim = Simulation::new(&optics(64), &mono, &mono, s).unwrap();
    let recs = sim
        .run(|r| {
            eprintln!(
                "it {:2} SMF NI {:.3e} est err {:.2e} amp {:.2e} cond {:.1}",
                r.iteration,
                r.band.smf_ni[0],
                r.estimate_error,
                r.probe_amplitude_m,
                r.worst_condition
            )
        })
        .unwrap();
    // Measured (N = 64, truth = model, noiseless; deterministic): initial
    // SMF NI 4.774e-4, estimate error 1.06e-3 at iteration 0, 1.340e-9
    // after one step, and the floor 5.574e-17 from iteration 3 on (the
    // model's numerical floor: FFT rounding). The bounds leave 3× to 20×
    // for rounding that differs between CPUs (rustfft's SIMD paths).
    let first = recs[0].band.smf_ni[0];
    assert!(
        (first / 4.774e-4 - 1.0).abs() < 1e-3,
        "initial SMF NI {first:e}, measured 4.774e-4"
    );
    // Estimate within 0.3 % of the truth at the first iteration.
    assert!(
        recs[0].estimate_error < 3e-3,
        "estimate error {}",
        recs[0].estimate_error
    );
    let second = recs[1].band.smf_ni[0];
    assert!(second <= 5e-9, "SMF NI after one step {second:e}");
    let last = recs.last().unwrap().band.smf_ni[0];
    assert!(last <= 1e-15, "final SMF NI {last:e}");
}
