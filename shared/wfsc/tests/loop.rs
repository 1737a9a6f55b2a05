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

/// Pixel mode on `config/bench-34.toml` (a 34×34 DM, a charge-6 vortex,
/// two fibers at (5, 0) and (−3, 6) λ0/D; its `[plant]` with noise and
/// model errors; N = 128): the dark hole is every fiber's disc and the
/// probes light every one (`pixel_probes_at`), so both are dug. With
/// probes around the first fiber only, the second's pixels were never
/// probed, their estimate was noise, and the loop diverged (measured: mean
/// disc NI at fiber 0 9.3e-5 → 4.8e-4 in 10 iterations, DM rms 107 nm).
/// Measured now: 9.33e-5 → 5.38e-7 at fiber 0 (174×) and 5.96e-5 → 4.37e-7 at
/// fiber 1; the test asks ≥ 10× at each in 10 iterations.
#[test]
fn pixel_mode_digs_the_dark_hole_of_every_fiber() {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../config/bench-34.toml");
    let t: toml::Table = toml::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    let o: efc_optics::BenchParams = t["optics"].clone().try_into().unwrap();
    let mut s = settings(
        Mode::Pixel,
        EstimatorKind::Pairwise,
        10,
        t["plant"].clone().try_into().unwrap(),
    );
    s.control = t["control"].clone().try_into().unwrap();
    let mono = Band::mono(775.0);
    let mut sim = Simulation::new(&o, &mono, &mono, s).unwrap();
    let recs = sim.run(|_| {}).unwrap();
    let (first, last) = (&recs[0].band, &recs[10].band);
    assert_eq!(first.mean_disc_ni.len(), 2, "two fibers");
    for f in 0..2 {
        let (a, b) = (first.mean_disc_ni[f], last.mean_disc_ni[f]);
        eprintln!("fiber {f}: mean disc NI {a:e} → {b:e} ({:.0}×)", a / b);
        assert!(b * 10.0 <= a, "fiber {f}: mean disc NI {a:e} → {b:e}");
    }
}
