//! The drifting bench (efc_wfsc::drift, `[plant.drift]`): the drifted
//! truth against an independent build and propagation of the drifted
//! bench, the walk's reproducibility and statistics, the model's drift
//! variance against Monte Carlo, and the table's rules.

use crate::common;
use common::*;
use efc_optics::rng::SeededRng;
use efc_optics::zernike::zernike_map;
use efc_optics::{Aberrations, Band, Bench, C64, FiberFloor};
use efc_wfsc::drift::{Drift, DriftParams, displaced_floor, drift_field_variance};
use efc_wfsc::sim::{EstimatorKind, Mode, Simulation};
use nalgebra::{DMatrix, DVector};

fn drift(seed: u64, zernike_step_nm: f64, fiber_step_lam0_d: f64) -> DriftParams {
    DriftParams {
        seed,
        zernike_modes: (2..=11).collect(),
        zernike_step_nm,
        fiber_step_lam0_d,
        step_period_s: 0.1,
    }
}

/// The shipped `[plant]` without vortex leakage and the other polarization:
/// the drift is checked against a one-polarization propagation, and the
/// maintenance loop's model knows one polarization (with both limits the
/// plant's drift is checked in efc-hw's `plant_drift`).
fn without_limits() -> efc_wfsc::plant::PlantParams {
    let mut p = plant();
    p.vortex_leakage = 0.0;
    p.opposite_polarization = 0.0;
    p
}

/// After 3 steps of a walk of Noll 2–11 (1 nm rms each) and of the fiber
/// (0.02 λ0/D rms per axis), the in-process truth's fibxel (the drift
/// surface added to the DM's, the moved fiber's recomputed modes, no
/// propagation) equals a full propagation of a bench built afresh with the
/// drifted fiber position and the drift's phase 2π·OPD/λ0 in its
/// aberrations, to 1e-10 relative.
#[test]
fn drifted_truth_fibxel_equals_a_propagation_of_the_drifted_bench() {
    let mono = Band::mono(635.0);
    let optics = optics(64);
    let mut plant = without_limits();
    plant.drift = Some(drift(5, 1.0, 0.02));
    let s = settings(Mode::Fiber, EstimatorKind::Pairwise, 1, plant.clone());
    let mut sim = Simulation::new(&optics, &mono, &mono, s).unwrap();
    for _ in 0..3 {
        sim.step_drift().unwrap();
    }
    let n_act = sim.model().dm().n_actuators();
    let mut rng = SeededRng::new(9);
    let u = DVector::from_fn(n_act, |_, _| 1e-9 * rng.normal());
    let got = sim.truth_values(0, &u)[0];

    let d = sim.drift().unwrap();
    assert_eq!(d.steps(), 3);
    let offset = d.fiber_offset_lam0_d();
    assert!(offset[0].abs() + offset[1].abs() > 1e-3, "the fiber moved");
    let mut p = plant.truth_params(&optics);
    for f in &mut p.fibers {
        f.position_lam0_d[0] += offset[0];
        f.position_lam0_d[1] += offset[1];
    }
    let n = p.pupil_samples;
    let mut ab = Aberrations::generate(&p).unwrap();
    let grid = efc_optics::Grid::pupil(n);
    let mut opd = DMatrix::zeros(n, n);
    for (j, a) in (2..=11).zip(d.coefficients_nm()) {
        opd += zernike_map(j, &grid, 1.0) * (a * 1e-9);
    }
    ab.phase_rad += opd * (2.0 * std::f64::consts::PI / (p.lambda0_nm * 1e-9));
    let bench = Bench::with_aberrations(&p, &mono, &ab).unwrap();
    let gains = plant.actuator_gains(n_act, &mut SeededRng::new(1));
    let surface = bench.dm().surface(&u.component_mul(&gains));
    let want = bench.propagate(0, &surface).fibxels[0];
    let rel = (got - want).norm() / want.norm();
    assert!(
        rel < 1e-10,
        "drifted fibxel {got} vs propagation {want}: {rel:e}"
    );
}

/// A floor of the fibers moved by 0 equals the bench's own (the same
/// adjoint chain) to 1e-12 relative.
#[test]
fn undisplaced_floor_is_the_benchs() {
    let mono = Band::mono(635.0);
    let bench = Bench::new(&optics(64), &mono).unwrap();
    let s = DMatrix::zeros(64, 64);
    let a = FiberFloor::new(&bench).values(&s, [0.0, 0.0])[0][0];
    let b = displaced_floor(&bench, [0.0, 0.0])
        .unwrap()
        .values(&s, [0.0, 0.0])[0][0];
    assert!((a - b).norm() <= 1e-12 * a.norm(), "{a} vs {b}");
}

/// The same seed gives the same walk bit for bit, another seed another;
/// over 4000 steps the increments have the configured rms (1.5 nm, 0.01
/// λ0/D) within 5 % (the standard error of an rms estimate of 4000
/// Gaussian draws is 1.1 %).
#[test]
fn the_walk_is_seeded_with_the_configured_steps() {
    let bench = Bench::new(&optics(32), &Band::mono(635.0)).unwrap();
    let p = drift(3, 1.5, 0.01);
    let (mut a, mut b) = (
        Drift::new(&p, &bench).unwrap(),
        Drift::new(&p, &bench).unwrap(),
    );
    let mut c = Drift::new(&drift(4, 1.5, 0.01), &bench).unwrap();
    let (mut sz, mut sf, mut prev_z, mut prev_f) = (0.0, 0.0, vec![0.0; 10], [0.0; 2]);
    let steps = 4000;
    for _ in 0..steps {
        a.step();
        b.step();
        c.step();
        assert_eq!(a.coefficients_nm(), b.coefficients_nm());
        assert_eq!(a.fiber_offset_lam0_d(), b.fiber_offset_lam0_d());
        for (z, p) in a.coefficients_nm().iter().zip(&mut prev_z) {
            sz += (z - *p) * (z - *p);
            *p = *z;
        }
        for (f, p) in a.fiber_offset_lam0_d().iter().zip(&mut prev_f) {
            sf += (f - *p) * (f - *p);
            *p = *f;
        }
    }
    assert_ne!(a.coefficients_nm(), c.coefficients_nm());
    let rz = (sz / (10 * steps) as f64).sqrt();
    let rf = (sf / (2 * steps) as f64).sqrt();
    assert!((rz / 1.5 - 1.0).abs() < 0.05, "Zernike step rms {rz}");
    assert!((rf / 0.01 - 1.0).abs() < 0.05, "fiber step rms {rf}");
}

/// The model's expected field change per step E|δx|² (central
/// differences) equals the mean |x₁ − x₀|² of one step of 600 walks of
/// different seeds within 20 % (the standard error of a mean of 600
/// draws of a |complex Gaussian|² is ≈ 4–6 %), Zernike and fiber drift
/// each.
#[test]
fn model_drift_variance_matches_monte_carlo() {
    let mono = Band::mono(635.0);
    let bench = Bench::new(&optics(32), &mono).unwrap();
    let floor = FiberFloor::new(&bench);
    let s0 = DMatrix::zeros(32, 32);
    let x0 = floor.values(&s0, [0.0, 0.0])[0][0];
    for (zs, fs) in [(0.5, 0.0), (0.0, 0.01)] {
        let want = drift_field_variance(&drift(0, zs, fs), &bench, &floor, &s0).unwrap()[0];
        let runs = 600;
        let mut sum = 0.0;
        for seed in 0..runs {
            let mut d = Drift::new(&drift(seed, zs, fs), &bench).unwrap();
            d.step();
            let x1: C64 = if fs > 0.0 {
                let moved = displaced_floor(&bench, d.fiber_offset_lam0_d()).unwrap();
                moved.values(&s0, [0.0, 0.0])[0][0]
            } else {
                floor.values(d.surface_m(), [0.0, 0.0])[0][0]
            };
            sum += (x1 - x0).norm_sqr();
        }
        let mc = sum / runs as f64;
        assert!(
            (mc / want - 1.0).abs() < 0.2,
            "zernike {zs} nm, fiber {fs}: model {want:e}, Monte Carlo {mc:e}"
        );
    }
}

/// Bad values are refused naming their key under `[plant]`.
#[test]
fn bad_drift_values_name_their_key() {
    let mut plant = plant();
    let cases = [
        (drift(0, -1.0, 0.0), "drift.zernike_step_nm"),
        (drift(0, f64::NAN, 0.0), "drift.zernike_step_nm"),
        (drift(0, 0.1, 0.5), "drift.fiber_step_lam0_d"),
        (
            DriftParams {
                step_period_s: 0.0,
                ..drift(0, 0.1, 0.0)
            },
            "drift.step_period_s",
        ),
        (
            DriftParams {
                zernike_modes: vec![4, 1],
                ..drift(0, 0.1, 0.0)
            },
            "drift.zernike_modes[1]",
        ),
        (
            DriftParams {
                zernike_modes: vec![4, 5, 4],
                ..drift(0, 0.1, 0.0)
            },
            "drift.zernike_modes[2]",
        ),
    ];
    for (d, key) in cases {
        plant.drift = Some(d);
        let e = plant.validate().unwrap_err();
        assert_eq!(e.key, key);
    }
    plant.drift = Some(drift(0, 0.1, 0.001));
    plant.validate().unwrap();
}

/// A dig of 10 iterations with `s` (N = 64, λ0) on its bench, then 40
/// maintenance iterations held by `hold` with `probes`: the geometric-mean
/// SMF NI of the last 30, the DM states of each iteration, the records.
fn held(
    s: efc_wfsc::sim::SimSettings,
    hold: efc_wfsc::sim::maintain::HoldKind,
    probes: usize,
) -> Result<(f64, Vec<usize>, Vec<efc_wfsc::sim::IterationRecord>), efc_wfsc::sim::SimError> {
    let mono = Band::mono(635.0);
    let mut sim = Simulation::new(&optics(64), &mono, &mono, s)?;
    sim.run(|_| {})?;
    let m = efc_wfsc::sim::maintain::MaintainSettings {
        iterations: 40,
        hold,
        probes,
        drift_var: None,
    };
    let mut used = Vec::new();
    let recs = sim.maintain(&m, |_, n| used.push(n))?;
    let ni: Vec<f64> = recs[11..].iter().map(|r| r.band.smf_ni[0]).collect();
    let gm = (ni.iter().map(|v| v.ln()).sum::<f64>() / ni.len() as f64).exp();
    Ok((gm, used, recs))
}

/// Maintenance on a drifting bench (N = 64, the shipped `[plant]`, a
/// pairwise dig of 10 iterations, then 40 iterations under a drift of
/// 0.02 nm per mode and 4e-4 λ0/D per step): each hold measures the DM
/// states it should (open 0, EKF 1 + probes, pairwise 1 + 2 × pairs, a
/// fresh EKF every pair once first), and the EKF's held SMF NI
/// (geometric mean over the last 30 iterations) is at least 3× below the
/// uncorrected null's under the same drift (measured: open 4.95e-9, EKF
/// 5.26e-10, 9.4×; deterministic for the seeds, the margin for rounding
/// that differs between CPUs).
#[test]
fn maintenance_holds_the_null_with_fewer_states() {
    use efc_wfsc::sim::maintain::HoldKind;
    let mut plant = without_limits();
    plant.drift = Some(drift(2, 0.02, 4e-4));
    let hold = |hold: HoldKind, probes: usize| {
        let s = settings(Mode::Fiber, EstimatorKind::Pairwise, 10, plant.clone());
        let (gm, used, _) = held(s, hold, probes).unwrap();
        (gm, used)
    };
    let (open, used) = hold(HoldKind::Open, 1);
    assert!(used.iter().all(|&n| n == 0));
    let (ekf, used) = hold(HoldKind::Ekf, 1);
    assert_eq!(used[0], 5, "a fresh filter takes every pair");
    assert!(used[1..40].iter().all(|&n| n == 2), "{used:?}");
    let (_, used) = hold(HoldKind::Ekf, 2);
    assert!(used[1..40].iter().all(|&n| n == 3), "{used:?}");
    let (_, used) = hold(HoldKind::Pairwise, 1);
    assert!(used[..40].iter().all(|&n| n == 5), "{used:?}");
    eprintln!("open {open:e}, EKF hold {ekf:e}");
    assert!(ekf * 3.0 < open, "EKF hold {ekf:e} vs open {open:e}");
}

/// The dithering hold (0 probes) on the drifting bench of
/// [`maintenance_holds_the_null_with_fewer_states`]: after a fresh
/// filter's every pair, one DM state an iteration (the unprobed one, whose
/// command carries a dither of the probe shapes in turn). A dither is
/// informative only above the reading's noise (the amplitude rule's
/// target is max(ratio · tr P, σ)), and its light is science light: with
/// the shipped photodiode (σ = 1.7e-8 of P0 in the dark) the held SMF NI
/// is the dither's, at least 0.3 σ (geometric mean of the last 30
/// iterations), and worse than no correction at all (measured: open
/// 3.4e-9, dithering 1.55e-8; deterministic for the seeds).
#[test]
fn a_dithering_hold_takes_one_state_an_iteration_and_its_light_is_the_noise() {
    use efc_wfsc::sim::maintain::HoldKind;
    let mut plant = without_limits();
    plant.drift = Some(drift(2, 0.02, 4e-4));
    let sigma = plant.photodiode.as_ref().unwrap().variance(0.0).sqrt();
    let s = settings(Mode::Fiber, EstimatorKind::Pairwise, 10, plant.clone());
    let (open, _, _) = held(s.clone(), HoldKind::Open, 1).unwrap();
    let (dither, used, recs) = held(s, HoldKind::Ekf, 0).unwrap();
    assert_eq!(used[0], 5, "a fresh filter takes every pair");
    assert!(used[1..40].iter().all(|&n| n == 1), "{used:?}");
    // No probe was measured: the record's probe amplitude is 0.
    assert!(recs[1..40].iter().all(|r| r.probe_amplitude_m == 0.0));
    eprintln!("open {open:e}, dithering hold {dither:e}, reading noise {sigma:e}");
    assert!(
        dither > 0.3 * sigma,
        "dithering hold {dither:e}, σ {sigma:e}"
    );
    assert!(dither > open, "dithering hold {dither:e} vs open {open:e}");
}

/// The pair-difference hold (`[control.hold]`) on the drifting bench of
/// [`maintenance_holds_the_null_with_fewer_states`] after an EKF dig of 10
/// iterations (the filter carries over, so no iteration starts afresh):
/// without the unprobed state it measures exactly 2 × pairs DM states an
/// iteration (with it, one more), every probe at least the hold's
/// `min_amplitude_nm`, the filter of σ_u = 0; its held SMF NI (geometric
/// mean of the last 30 iterations) is at least 3× below the open null's
/// under the same drift (measured: open 1.35e-9; 2 pairs 2.31e-10, 1 pair
/// 2.98e-10, 1 pair and the unprobed state 3.38e-10); a `--hold-probes`
/// that is not 2 × pairs (at most both pairs) is refused naming its key.
#[test]
fn pair_difference_hold_takes_its_pairs_only() {
    use efc_wfsc::sim::maintain::{HoldKind, HoldParams};
    let mut plant = without_limits();
    plant.drift = Some(drift(2, 0.02, 4e-4));
    let hold = |hold: HoldKind, probes: usize, unprobed: bool| {
        let mut s = settings(Mode::Fiber, EstimatorKind::Ekf, 10, plant.clone());
        s.control.hold = HoldParams {
            pair_differences: true,
            unprobed,
            min_amplitude_nm: Some(1.0),
            actuator_sigma_m: Some(0.0),
            ..HoldParams::default()
        };
        let (gm, used, recs) = held(s, hold, probes)?;
        let lowest = recs[..40]
            .iter()
            .map(|r| r.probe_amplitude_m)
            .fold(f64::INFINITY, f64::min);
        Ok::<_, efc_wfsc::sim::SimError>((gm, used, lowest))
    };
    let (open, _, _) = hold(HoldKind::Open, 2, false).unwrap();
    for (probes, unprobed) in [(4, false), (2, false), (2, true)] {
        let (gm, used, lowest) = hold(HoldKind::Ekf, probes, unprobed).unwrap();
        let per = probes + usize::from(unprobed);
        assert!(used[..40].iter().all(|&n| n == per), "{used:?}");
        assert!(lowest >= 1e-9, "probe amplitude {lowest:e} m");
        eprintln!("{probes} probes, unprobed {unprobed}: held {gm:e}, open {open:e}");
        assert!(gm * 3.0 < open, "held {gm:e} vs open {open:e}");
    }
    for probes in [1, 3, 6] {
        match hold(HoldKind::Ekf, probes, false) {
            Err(efc_wfsc::sim::SimError::Param(e)) => assert_eq!(e.key, "maintain.probes"),
            Err(e) => panic!("{e}"),
            Ok(_) => panic!("--hold-probes {probes} accepted"),
        }
    }
}
