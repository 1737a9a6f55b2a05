//! Closed-loop checks of the paper's algorithm on the HCST-T model.

mod common;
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
    let first = recs[0].band.smf_ni[0];
    assert!((3e-5..1e-3).contains(&first), "initial SMF NI {first:e}");
    // Estimate within 1 % of the truth at the first iteration (noiseless, truth = model).
    assert!(
        recs[0].estimate_error < 0.01,
        "estimate error {}",
        recs[0].estimate_error
    );
    let last = recs.last().unwrap().band.smf_ni[0];
    assert!(last <= 1e-10, "final SMF NI {last:e}");
}
