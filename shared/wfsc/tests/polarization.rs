//! The other circular polarization in the model: its Jacobian G₋ against
//! finite differences and against the mirror symmetry of the two charges,
//! EFC of the total intensity against the closed-form least squares, and
//! the two-polarization EKF (convergence, NEES consistency).

use crate::common;
use common::*;
use efc_optics::rng::SeededRng;
use efc_optics::{Band, Bench, C64, Field, LinearOperator, opposite_vortex};
use efc_wfsc::ekf::{EkfParams, NIS_LIMIT_1E6, ReadingFlags};
use efc_wfsc::ekf_pol::{PolEkf, PolPrior, pol_measurement, pol_measurement_jacobian};
use efc_wfsc::engine::{LoopModel, weighted_stack};
use efc_wfsc::jacobian::Elements;
use efc_wfsc::sim::{ControlParams, Mode};
use nalgebra::{DMatrix, DVector, Matrix5, Vector5};

/// G₋ (the fibxels' Jacobian through the vortex of charge −l, by the
/// adjoint method) against central finite differences of the full
/// nonlinear model through that vortex, at λ0 and across a band: within
/// 1e-5 of each row's largest entry (the existing G₊ test's tolerance).
#[test]
fn opposite_jacobian_matches_finite_differences() {
    for band in [Band::mono(635.0), band(600.0, 650.0, 3)] {
        let bench = Bench::new(&optics(64), &band).unwrap();
        let v = opposite_vortex(&bench);
        let mut rng = SeededRng::new(4);
        let u = DVector::from_fn(144, |_, _| 1e-9 * rng.normal());
        let surface = bench.dm().surface(&u);
        let acts: Vec<usize> = (0..144).step_by(7).collect();
        for c in 0..bench.channels().len() {
            let el = Elements::fibxels_through(&bench, c, &v);
            let an = el.jacobian(&bench, &bench.pupil_field(c, &surface), &acts);
            let fd = el.jacobian_fd_through(&bench, &v, &u, &acts, 1e-11);
            let err = max_rel_error(&an, &fd);
            assert!(err < 1e-5, "channel {c}: relative error {err:e}");
            // And G₋ is not G₊ (the test could not tell them apart otherwise).
            let plus = Elements::fibxels(&bench, c).jacobian(
                &bench,
                &bench.pupil_field(c, &surface),
                &acts,
            );
            assert!(max_rel_error(&an, &plus) > 1e-2);
        }
    }
}

/// The mirror y → −y turns the vortex's azimuth θ into −θ, so charge −l
/// seen through a fiber on the x axis (whose Lyot mode is even in y, the
/// Lyot stop centred) with pupil field E(x, y) equals charge +l with
/// E(x, −y): an independent check of the second polarization's fibxel
/// (its values and its Jacobian rows through the mirrored actuators), to
/// 1e-10 relative.
#[test]
fn charge_minus_l_is_the_mirror_of_charge_plus_l() {
    let mut p = optics(64);
    assert_eq!(p.fibers[0].position_lam0_d[1], 0.0);
    assert_eq!(p.coronagraph.lyot.offset, [0.0, 0.0]);
    p.fibers.truncate(1);
    let bench = Bench::new(&p, &Band::mono(635.0)).unwrap();
    let v = opposite_vortex(&bench);
    let b = &bench.channels()[0].lyot_modes[0];
    let n = bench.grid().n;
    let mirror = |e: &Field| {
        let mut m = e.clone();
        for i in 0..n {
            for j in 0..n {
                m.data[(i, j)] = e.data[(n - 1 - i, j)];
            }
        }
        m
    };
    let mut rng = SeededRng::new(9);
    let u = DVector::from_fn(144, |_, _| 3e-9 * rng.normal());
    let e = bench.pupil_field(0, &bench.dm().surface(&u));
    let minus = b.inner(&v.forward(&e));
    let plus_mirrored = b.inner(&bench.vortex().forward(&mirror(&e)));
    let rel = (minus - plus_mirrored).norm() / minus.norm();
    eprintln!("x₋(E) vs x₊(E mirrored): relative difference {rel:.2e}");
    assert!(rel < 1e-10, "{rel:e}");
    // The Lyot mode is even in y (what the symmetry needs).
    let bm = mirror(b);
    let odd = (0..n * n)
        .map(|k| (b.data.as_slice()[k] - bm.data.as_slice()[k]).norm())
        .fold(0.0, f64::max);
    let peak = b.data.iter().map(|v| v.norm()).fold(0.0, f64::max);
    assert!(odd < 1e-12 * peak, "{odd:e} vs {peak:e}");
}

/// The shipped control settings with the model's other polarization at
/// `eta` (4 probe pairs).
fn two_polarizations(eta: f64) -> ControlParams {
    let mut c = control();
    c.opposite_polarization = eta;
    c.probes.pairs = 4;
    c
}

/// EFC of the total intensity with both fields known exactly: one step
/// from the flat DM equals the closed-form Tikhonov least squares of the
/// stacked rows √(1−η) G₊, √η G₋ (solved independently by Cholesky of the
/// normal equations) to 1e-8, so the modelled linear total after the step is
/// the analytic minimum; the nonlinear model's total falls by ≥ 100×, and
/// a step that nulls x₊ alone leaves ≥ 30 × more of the total.
#[test]
fn efc_of_both_fields_is_the_least_squares_of_the_total() {
    let eta = 0.5;
    let control = two_polarizations(eta);
    let model = LoopModel::new(&optics(64), &Band::mono(635.0), &control, Mode::Fiber).unwrap();
    let flat = DVector::zeros(144);
    let surface = model.bench().dm().surface(&flat);
    let xp = model.element_values(0, &surface);
    let xm = model.opposite_values(0, &surface).unwrap();
    let mut lin = model.linearize(&flat).unwrap();
    let xhat: Vec<C64> = xp.iter().chain(&xm).copied().collect();
    let log10reg = control.log10reg[0];
    let up = model.control_step(&mut lin, &flat, &xhat, 0).unwrap();
    assert_eq!(up.clipped, 0);
    // The closed form.
    let a = weighted_stack(&lin.blocks, &lin.minus, eta, model.controlled().len());
    let w: Vec<C64> = xp
        .iter()
        .map(|v| v * (1.0 - eta).sqrt())
        .chain(xm.iter().map(|v| v * eta.sqrt()))
        .collect();
    let ar = efc_wfsc::efc::stack_matrix(&a);
    let wr = efc_wfsc::efc::stack(&w);
    let beta = 10f64.powf(log10reg)
        * ar.column_iter()
            .map(|c| c.norm_squared())
            .fold(0.0, f64::max);
    let k = model.controlled().len();
    let normal = ar.transpose() * &ar + DMatrix::identity(k, k) * beta;
    let exact = normal.cholesky().unwrap().solve(&(-(ar.transpose() * &wr)));
    let du: DVector<f64> =
        DVector::from_iterator(k, model.controlled().iter().map(|&i| up.command[i]));
    let rel = (&du - &exact).norm() / exact.norm();
    assert!(rel < 1e-8, "step vs closed form: {rel:e}");
    // The linear model's total after the step, both ways.
    let total = |plus: &[C64], minus: &[C64]| {
        plus.iter()
            .zip(minus)
            .map(|(p, m)| (1.0 - eta) * p.norm_sqr() + eta * m.norm_sqr())
            .sum::<f64>()
    };
    let duc = exact.map(|v| C64::new(v, 0.0));
    let after_p: Vec<C64> = (0..xp.len())
        .map(|j| xp[j] + (lin.blocks[0].row(j) * &duc)[0])
        .collect();
    let after_m: Vec<C64> = (0..xm.len())
        .map(|j| xm[j] + (lin.minus[0].row(j) * &duc)[0])
        .collect();
    let residual = (&ar * &exact + &wr).norm_squared();
    let linear_total = total(&after_p, &after_m);
    assert!((linear_total - residual).abs() <= 1e-10 * residual.max(1e-30));
    let norm = model.norm(0);
    let before = total(&xp, &xm) / norm / xp.len() as f64;
    let after = model.model_cost(&up.command);
    eprintln!(
        "total NI {before:.3e} → {after:.3e} (linear prediction {:.3e})",
        linear_total / norm / xp.len() as f64
    );
    assert!(after < before / 100.0, "{before:e} → {after:e}");
    // EFC of x₊ alone (the one-polarization model) leaves x₋ behind.
    let single = LoopModel::new(
        &optics(64),
        &Band::mono(635.0),
        &common::control(),
        Mode::Fiber,
    )
    .unwrap();
    let mut lin1 = single.linearize(&flat).unwrap();
    let up1 = single.control_step(&mut lin1, &flat, &xp, 0).unwrap();
    let after1 = model.model_cost(&up1.command);
    eprintln!("x₊ alone: total NI {after1:.3e}");
    assert!(after1 > 30.0 * after, "{after1:e} vs {after:e}");
}

fn c(re: f64, im: f64) -> C64 {
    C64::new(re, im)
}

/// H of the two-polarization measurement against central differences
/// (the measurement is quadratic: exact to rounding, 1e-8 of |H|).
#[test]
fn pol_measurement_jacobian_matches_finite_differences() {
    let s = Vector5::new(1e-3, -2e-3, 3e-3, 0.5e-3, 1e-7);
    let r = (c(2e-3, 1e-3), c(-1e-3, 4e-3));
    let eta = 0.3;
    let h = pol_measurement_jacobian(&s, r, eta);
    for k in 0..5 {
        let d = 1e-6;
        let (mut sp, mut sm) = (s, s);
        sp[k] += d;
        sm[k] -= d;
        let fd = (pol_measurement(&sp, r, eta) - pol_measurement(&sm, r, eta)) / (2.0 * d);
        assert!(
            (fd - h[k]).abs() <= 1e-8 * h.norm(),
            "{k}: {fd} vs {}",
            h[k]
        );
    }
}

/// Probe responses of four probes for one element: (r₊, r₋) pairs whose
/// ratios differ (as the polarization probes' do).
fn responses(a: f64) -> Vec<(C64, C64)> {
    vec![
        (c(a, 0.0), c(a * 0.54, a * 0.84)),
        (c(0.0, a), c(-a * 0.84, a * 0.54)),
        (c(a * 0.9, 0.1 * a), c(a * 0.5, -a * 0.8)),
        (c(-0.1 * a, a * 0.9), c(a * 0.8, a * 0.5)),
    ]
}

/// One round of readings: unprobed, then ± each probe (r₊, r₋).
fn round_of_readings(probes: &[(C64, C64)]) -> Vec<Option<(C64, C64)>> {
    let mut readings = vec![None];
    for &(p, m) in probes {
        readings.push(Some((p, m)));
        readings.push(Some((-p, -m)));
    }
    readings
}

/// A noiseless plant with η = 0.5: the filter, from a prior far from the
/// truth (both fields 0 with E|x±|² = 2 I), fed the unprobed reading and
/// ± each of four probes per round (each reading given a variance of
/// (1e-5 I)²), converges to both true fields — relative error < 1e-4 each
/// after 30 rounds — with no reset.
#[test]
fn converges_to_both_fields_on_a_noiseless_plant() {
    let eta = 0.5;
    let xp = c(1.0e-3, -0.4e-3);
    let xm = c(-0.6e-3, 0.9e-3);
    let b = 0.0;
    let truth = Vector5::new(xp.re, xp.im, xm.re, xm.im, b);
    let i = pol_measurement(&truth, (c(0.0, 0.0), c(0.0, 0.0)), eta);
    let params = EkfParams {
        actuator_sigma_m: 0.0,
        actuator_gain_fraction: 0.0,
        probe_intensity_error: 0.0,
        incoherent: false,
        ..EkfParams::default()
    };
    let prior = PolPrior::new(2.0 * i, 2.0 * i, 0.0);
    let mut f = PolEkf::new(params, eta, vec![prior]).unwrap();
    let var = (1e-5 * i).powi(2);
    let probes = responses(1.5e-3);
    for _ in 0..30 {
        for r in round_of_readings(&probes) {
            let rr = r.unwrap_or((c(0.0, 0.0), c(0.0, 0.0)));
            let y = pol_measurement(&truth, rr, eta);
            let (pv, mv) = (vec![rr.0], vec![rr.1]);
            let probe = r.map(|_| (pv.as_slice(), mv.as_slice()));
            let sum = f
                .update_reading(probe, &[y], &[var], ReadingFlags::default())
                .unwrap();
            assert!(sum.reset.is_empty(), "{sum:?}");
        }
    }
    let (ep, em) = f.fields();
    let (rp, rm) = (
        (ep[0] - xp).norm() / xp.norm(),
        (em[0] - xm).norm() / xm.norm(),
    );
    eprintln!("x₊ error {rp:.2e}, x₋ error {rm:.2e}");
    assert!(rp < 1e-4 && rm < 1e-4, "{rp:e} {rm:e}");
}

/// NEES over 300 seeded runs of the two-polarization filter (η = 0.5): the
/// truth drawn from the prior, each reading's noise from its stated
/// variance, a prediction through G₊ and G₋ with actuator errors drawn from
/// σ_u and the gain fraction between rounds. The sum of the final NEES (5
/// degrees of freedom each, 1500 in all) lies within the two-sided 99 % χ²
/// bounds (mean in [4.54, 5.48]; measured 5.08).
#[test]
fn pol_nees_is_consistent_over_300_runs() {
    let runs = 300;
    let eta = 0.5;
    let params = EkfParams {
        actuator_sigma_m: 1e-11,
        actuator_gain_fraction: 0.05,
        drift_var: 0.0,
        incoherent_drift_var: 0.0,
        probe_intensity_error: 0.0,
        incoherent: true,
        second_order: true,
        nis_limit: NIS_LIMIT_1E6,
    };
    let xp = c(1e-3, -0.5e-3);
    let xm = c(-0.4e-3, 0.8e-3);
    let i = xp.norm_sqr();
    let mean = Vector5::new(xp.re, xp.im, xm.re, xm.im, 0.2 * i);
    let fv = (0.05 * xp.norm()).powi(2) / 2.0;
    let cov = Matrix5::from_diagonal(&Vector5::new(fv, fv, fv, fv, (0.05 * i).powi(2)));
    let prior = PolPrior { mean, cov };
    let sigma = 0.01 * i;
    let g = DMatrix::from_fn(1, 6, |_, k| {
        c(1e5 * (k as f64 - 2.5), 5e4 * (1.0 + k as f64))
    });
    let gm = DMatrix::from_fn(1, 6, |_, k| {
        c(-4e4 * (1.0 + k as f64), 1e5 * (k as f64 - 3.0))
    });
    let probes = responses(3e-3);
    let mut total = 0.0;
    for seed in 0..runs {
        let mut rng = SeededRng::new(5000 + seed);
        let l = prior.cov.cholesky().unwrap().l();
        let z = Vector5::from_fn(|_, _| rng.normal());
        let mut truth = prior.mean + l * z;
        let mut f = PolEkf::new(params.clone(), eta, vec![prior]).unwrap();
        for round in 0..3 {
            if round > 0 {
                let du: Vec<f64> = (0..6).map(|k| 1e-9 * (k as f64 - 2.0)).collect();
                f.predict(&g, &gm, &du).unwrap();
                let (mut dp, mut dm) = (c(0.0, 0.0), c(0.0, 0.0));
                for (k, d) in du.iter().enumerate() {
                    let sd = (params.actuator_sigma_m.powi(2)
                        + (params.actuator_gain_fraction * d).powi(2))
                    .sqrt();
                    let applied = d + sd * rng.normal();
                    dp += g[(0, k)] * applied;
                    dm += gm[(0, k)] * applied;
                }
                truth[0] += dp.re;
                truth[1] += dp.im;
                truth[2] += dm.re;
                truth[3] += dm.im;
            }
            for r in round_of_readings(&probes) {
                let rr = r.unwrap_or((c(0.0, 0.0), c(0.0, 0.0)));
                let y = pol_measurement(&truth, rr, eta) + sigma * rng.normal();
                let (pv, mv) = (vec![rr.0], vec![rr.1]);
                let probe = r.map(|_| (pv.as_slice(), mv.as_slice()));
                let sum = f
                    .update_reading(probe, &[y], &[sigma * sigma], ReadingFlags::default())
                    .unwrap();
                assert!(sum.reset.is_empty(), "seed {seed}: {sum:?}");
            }
        }
        let e = truth - f.state(0);
        total += (e.transpose() * f.covariances()[0].try_inverse().unwrap() * e)[0];
    }
    let dof = 5.0 * runs as f64;
    let (lo, hi) = (chi2_quantile(dof, -2.5758), chi2_quantile(dof, 2.5758));
    eprintln!(
        "mean NEES {:.3} (bounds [{:.3}, {:.3}])",
        total / runs as f64,
        lo / runs as f64,
        hi / runs as f64
    );
    assert!(
        total > lo && total < hi,
        "NEES sum {total} outside [{lo}, {hi}]"
    );
}

/// Bad settings are refused naming the key: η outside [0, 0.5], η > 0
/// with 2 probe pairs, η > 0 in pixel mode.
#[test]
fn bad_polarization_settings_are_refused() {
    let mut c = control();
    c.opposite_polarization = 0.7;
    assert_eq!(c.validate(144).unwrap_err().key, "opposite_polarization");
    c.opposite_polarization = 0.5;
    assert_eq!(c.validate(144).unwrap_err().key, "probes.pairs");
    c.probes.pairs = 4;
    assert!(c.validate(144).is_ok());
    let err = LoopModel::new(&optics(32), &Band::mono(635.0), &c, Mode::Pixel)
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("control.opposite_polarization"), "{err}");
}

/// The in-process loop with unpolarized light (η = 0.5 in the truth, with
/// the shipped leakage and model errors, a noiseless photodiode, N = 64):
/// the EKF and EFC of both polarizations reduce the SMF NI ≥ 100× from the
/// initial within 8 iterations, while the one-polarization model, whose
/// floor is η|x₋|², gains < 10×.
#[test]
fn unpolarized_loop_nulls_both_fields() {
    use efc_wfsc::sim::{EstimatorKind, Simulation};
    let run = |model_eta: f64| {
        let mut pl = plant();
        pl.opposite_polarization = 0.5;
        pl.photodiode = None;
        let mut s = settings(Mode::Fiber, EstimatorKind::Ekf, 8, pl);
        if model_eta > 0.0 {
            s.control = two_polarizations(model_eta);
        }
        let mono = Band::mono(635.0);
        let mut sim = Simulation::new(&optics(64), &mono, &mono, s).unwrap();
        let recs = sim.run(|_| {}).unwrap();
        let first = recs[0].band.smf_ni[0];
        let last = recs.last().unwrap().band.smf_ni[0];
        (first, last)
    };
    let (i0, two) = run(0.5);
    let (_, one) = run(0.0);
    eprintln!("unpolarized: SMF NI {i0:.3e} → {two:.3e} (both), {one:.3e} (one polarization)");
    assert!(two < i0 / 100.0, "{i0:e} → {two:e}");
    assert!(one > i0 / 10.0, "{i0:e} → {one:e}");
}

/// A later unprobed reading refreshes the priors a reset returns to, but
/// x₋'s prior variance never shrinks with the dug intensity: an element
/// reset after the null is dug returns to x₋'s earlier (larger) prior and
/// x₊'s new one. The estimate lists every x̂₊, then every x̂₋, each with
/// the [Re, Im, b] block of its own field.
#[test]
fn refreshed_priors_keep_the_other_fields_and_the_estimate_lists_both() {
    let params = EkfParams::default();
    let early = vec![PolPrior::new(1e-4, 1e-4, 1e-12); 2];
    let mut f = PolEkf::new(params, 0.005, early).unwrap();
    f.refresh_priors(vec![PolPrior::new(1e-8, 1e-8, 1e-12); 2])
        .unwrap();
    f.reset_all();
    let p = &f.covariances()[0];
    assert_eq!(
        (p[(0, 0)], p[(1, 1)]),
        (0.5e-8, 0.5e-8),
        "x₊: the new prior"
    );
    assert_eq!(
        (p[(2, 2)], p[(3, 3)]),
        (0.5e-4, 0.5e-4),
        "x₋: the earlier one"
    );
    assert_eq!(f.resets(), 2);
    let e = f.current();
    assert_eq!(e.field.len(), 4);
    let cov = e.covariance.unwrap();
    assert_eq!(cov.len(), 4);
    assert_eq!((cov[1][(0, 0)], cov[3][(0, 0)]), (0.5e-8, 0.5e-4));
}
