//! The extended Kalman filter (`efc_wfsc::ekf`): its measurement Jacobian,
//! convergence, statistical consistency, the pairwise limit, its process
//! noise, the probe amplitude rule, and its refusals and resets.

use crate::common;
use common::*;
use efc_optics::rng::SeededRng;
use efc_optics::{Band, C64};
use efc_wfsc::ekf::{
    EkfError, EkfEstimator, EkfParams, NIS_LIMIT_1E6, Prior, ReadingFlags, fiber_probe_amplitude,
    loop_priors, loop_priors_each, measurement, measurement_jacobian, probe_amplitude,
};
use efc_wfsc::estimator::{Estimator, Measurement, PairwiseEstimator, Sign, Step};
use efc_wfsc::sim::{EstimatorKind, Mode, PlantParams, Simulation};
use nalgebra::{DMatrix, Matrix3, Vector3};

/// Settings without process noise or probe-intensity error.
fn quiet(incoherent: bool) -> EkfParams {
    EkfParams {
        actuator_sigma_m: 0.0,
        actuator_gain_fraction: 0.0,
        probe_intensity_error: 0.0,
        incoherent,
        ..EkfParams::default()
    }
}

fn c(re: f64, im: f64) -> C64 {
    C64::new(re, im)
}

/// H = ∂y/∂s against central differences. y is quadratic in s, so central
/// differences are exact up to rounding: agreement to 1e-8 of |H|.
#[test]
fn measurement_jacobian_matches_finite_differences() {
    let mut rng = SeededRng::new(11);
    for _ in 0..50 {
        let s = Vector3::new(
            rng.normal() * 1e-3,
            rng.normal() * 1e-3,
            rng.uniform() * 1e-6,
        );
        let r = c(rng.normal() * 2e-3, rng.normal() * 2e-3);
        let h = measurement_jacobian(&s, r);
        let step = 1e-7;
        for i in 0..3 {
            let mut sp = s;
            let mut sm = s;
            sp[i] += step;
            sm[i] -= step;
            let fd = (measurement(&sp, r) - measurement(&sm, r)) / (2.0 * step);
            assert!(
                (fd - h[i]).abs() <= 1e-8 * h.norm(),
                "component {i}: H {} vs finite difference {fd}",
                h[i]
            );
        }
    }
}

/// Readings of a noiseless plant: unprobed, ±r₁, ±r₂ in turn, each given a
/// variance of (1e-4 |x|²)². A prior 20 % off in the field and 100 % in b
/// converges: relative field error < 1e-6 and b within 1e-6 of |x|² after
/// 20 rounds (100 readings; measured 3.0e-7 and 2.3e-7 for the field,
/// 2.6e-7 and 3.2e-7 for b: recursive least squares with exact data, the
/// prior's weight falling as 1/readings), with no reset.
#[test]
fn converges_to_the_truth_on_a_noiseless_plant() {
    let x = [c(1.2e-3, -0.7e-3), c(-0.4e-3, 0.9e-3)];
    let b = [0.1 * x[0].norm_sqr(), 0.05 * x[1].norm_sqr()];
    let probes = [
        vec![c(2e-3, 0.5e-3), c(-1e-3, 1.5e-3)],
        vec![c(-0.5e-3, 2e-3), c(1.5e-3, 1e-3)],
    ];
    let priors = x
        .iter()
        .map(|v| {
            Prior::new(
                v * 0.8,
                (0.3 * v.norm()).powi(2),
                0.0,
                (0.2 * v.norm_sqr()).powi(2),
            )
        })
        .collect();
    let mut f = EkfEstimator::new(quiet(true), priors).unwrap();
    // The reading's variance: 1e-4 of the field's intensity, squared.
    let var: Vec<f64> = x.iter().map(|v| (1e-4 * v.norm_sqr()).powi(2)).collect();
    let reading = |r: Option<&Vec<C64>>| -> Vec<f64> {
        (0..2)
            .map(|j| (x[j] + r.map_or(c(0.0, 0.0), |r| r[j])).norm_sqr() + b[j])
            .collect()
    };
    for _ in 0..20 {
        f.update_reading(None, &reading(None), &var, ReadingFlags::default())
            .unwrap();
        for p in &probes {
            for sign in [1.0, -1.0] {
                let r: Vec<C64> = p.iter().map(|v| v * sign).collect();
                let sum = f
                    .update_reading(Some(&r), &reading(Some(&r)), &var, ReadingFlags::default())
                    .unwrap();
                assert!(sum.reset.is_empty(), "{sum:?}");
            }
        }
    }
    for j in 0..2 {
        let s = f.state(j);
        let err = (c(s[0], s[1]) - x[j]).norm() / x[j].norm();
        let berr = (s[2] - b[j]).abs() / x[j].norm_sqr();
        eprintln!("element {j}: field error {err:.2e}, b error {berr:.2e} of |x|²");
        assert!(err < 1e-6 && berr < 1e-6, "element {j}: {err:e}, {berr:e}");
    }
    assert_eq!(f.resets(), 0);
}

/// NEES over 300 seeded runs: the truth drawn from the prior, each reading's
/// noise from its stated variance R, a prediction with actuator errors drawn
/// from σ_u and the gain fraction between rounds of readings. The sum of the
/// final NEES (3 degrees of freedom each, 900 in all) lies within the
/// two-sided 99 % χ² bounds (mean NEES in [2.65, 3.38]; measured 2.99 with
/// the second-order terms, 3.17 with the first-order EKF).
#[test]
fn nees_is_consistent_over_300_runs() {
    let runs = 300;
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
    let xbar = c(1e-3, -0.5e-3);
    let i = xbar.norm_sqr();
    let prior = Prior::new(
        xbar,
        (0.05 * xbar.norm()).powi(2),
        0.2 * i,
        (0.05 * i).powi(2),
    );
    let sigma = 0.01 * i;
    // One element, 6 actuators: G [√power/m].
    let g = DMatrix::from_fn(1, 6, |_, k| {
        c(1e5 * (k as f64 - 2.5), 5e4 * (1.0 + k as f64))
    });
    let probes = [c(3e-3, 0.0), c(0.0, 3e-3)];
    let mut total = 0.0;
    for seed in 0..runs {
        let mut rng = SeededRng::new(1000 + seed);
        let l = prior.cov.cholesky().unwrap().l();
        let mut truth = prior.mean + l * Vector3::new(rng.normal(), rng.normal(), rng.normal());
        let mut f = EkfEstimator::new(params.clone(), vec![prior]).unwrap();
        for round in 0..3 {
            if round > 0 {
                let du: Vec<f64> = (0..6).map(|k| 1e-9 * (k as f64 - 2.0)).collect();
                f.predict(&g, &du).unwrap();
                let mut dx = c(0.0, 0.0);
                for (k, d) in du.iter().enumerate() {
                    let sd = (params.actuator_sigma_m.powi(2)
                        + (params.actuator_gain_fraction * d).powi(2))
                    .sqrt();
                    dx += g[(0, k)] * (d + sd * rng.normal());
                }
                truth[0] += dx.re;
                truth[1] += dx.im;
            }
            for r in [
                None,
                Some(probes[0]),
                Some(-probes[0]),
                Some(probes[1]),
                Some(-probes[1]),
            ] {
                let rr = r.unwrap_or(c(0.0, 0.0));
                let y = measurement(&truth, rr) + sigma * rng.normal();
                let probe = r.map(|v| vec![v]);
                let sum = f
                    .update_reading(
                        probe.as_deref(),
                        &[y],
                        &[sigma * sigma],
                        ReadingFlags::default(),
                    )
                    .unwrap();
                assert!(sum.reset.is_empty(), "seed {seed}: {sum:?}");
            }
        }
        let e = truth - f.state(0);
        total += (e.transpose() * f.covariances()[0].try_inverse().unwrap() * e)[0];
    }
    let dof = 3.0 * runs as f64;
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

/// Noisy pair differences z_k = (I₊ − I₋)/4 of `pairs` probes [power] for
/// fields `x` and responses `resp` (noise σ on each intensity).
fn pair_readings(x: &[C64], resp: &[Vec<C64>], sigma: f64, seed: u64) -> Vec<(Vec<f64>, Vec<f64>)> {
    let mut rng = SeededRng::new(seed);
    resp.iter()
        .map(|r| {
            let mut read = |s: f64| -> Vec<f64> {
                (0..x.len())
                    .map(|j| (x[j] + r[j] * s).norm_sqr() + sigma * rng.normal())
                    .collect()
            };
            (read(1.0), read(-1.0))
        })
        .collect()
}

/// The EKF fed pair differences with prior variance `kappa` × |x_j|² (on
/// Re and Im, mean 0), b fixed at 0, no probe-intensity error.
fn ekf_of_pairs(
    x: &[C64],
    resp: &[Vec<C64>],
    reads: &[(Vec<f64>, Vec<f64>)],
    sigma: f64,
    kappa: f64,
) -> Vec<C64> {
    let priors = x
        .iter()
        .map(|v| Prior::new(c(0.0, 0.0), kappa * v.norm_sqr(), 0.0, 0.0))
        .collect();
    let mut f = EkfEstimator::new(quiet(false), priors).unwrap();
    let var = vec![sigma * sigma; x.len()];
    for (r, (plus, minus)) in resp.iter().zip(reads) {
        let sum = f
            .update_pair_difference(r, (plus, &var), (minus, &var), ReadingFlags::default())
            .unwrap();
        assert!(sum.reset.is_empty());
    }
    f.field()
}

/// The regularised least-squares solution of the pair differences, in
/// closed form (normal equations): x̂ = (HᵀH/R + P₀⁻¹)⁻¹ Hᵀz/R with
/// R = σ²/8, P₀ = `kappa` |x|²/2 · I (`kappa` = ∞: plain least squares).
fn regularised_ls(x: C64, resp: &[C64], z: &[f64], sigma: f64, kappa: f64) -> C64 {
    let r = sigma * sigma / 8.0;
    let mut a = nalgebra::Matrix2::from_diagonal_element(2.0 / (kappa * x.norm_sqr()));
    let mut rhs = nalgebra::Vector2::zeros();
    for (rk, zk) in resp.iter().zip(z) {
        let h = nalgebra::Vector2::new(rk.re, rk.im);
        a += h * h.transpose() / r;
        rhs += h * (zk / r);
    }
    let s = a.lu().solve(&rhs).unwrap();
    c(s[0], s[1])
}

/// The pairwise limit (the brief's "EKF = least squares = pairwise"). The
/// limit: a diffuse prior (x̂₀ = 0, P₀ → ∞ on Re and Im), no incoherent term
/// (b fixed at 0), no probe-intensity error, one variance R for every pair
/// difference, and the EKF fed the pair differences z_k = (I₊ − I₋)/4 =
/// Re(x conj r_k), a linear measurement: the filter is then recursive least
/// squares, whose estimate is pairwise probing's least-squares solve up to
/// the prior's weight R/(P₀|r|²). Noisy intensities (σ = 5e-7, SNR ≈ 10).
///
/// * 2 pairs (the configuration's; the system is square): the EKF with
///   P₀ = 1e12 |x|² equals pairwise to 1e-9 of |x| (measured ≤ 2e-14).
/// * 3 pairs (overdetermined): the third pair's weight depends on P after
///   two updates, whose small eigenvalues a covariance-form filter holds
///   only to ~ε·P₀|r|²/R in double precision (at P₀ = 1e9 |x|² the EKF is
///   within 6e-9 of pairwise). Shown exactly in two steps instead: the EKF
///   equals the closed-form regularised least squares of the same prior to
///   1e-9 at P₀ = 1e4 |x|² and 1e6 |x|² (measured ≤ 5e-13 and ≤ 3e-11),
///   and that closed form at P₀ = 1e12 |x|² equals pairwise to 1e-9
///   (measured ≤ 2e-14).
#[test]
fn pair_differences_with_a_diffuse_prior_equal_pairwise() {
    let x = [c(1e-3, -2e-3), c(-5e-4, 1e-4), c(3e-4, 7e-4)];
    let resp = [
        vec![c(2e-3, 1e-3), c(1e-3, -3e-3), c(-2e-3, 1e-3)],
        vec![c(-1e-3, 2e-3), c(3e-3, 1e-3), c(1e-3, 2.5e-3)],
        vec![c(1.5e-3, -1.5e-3), c(-2e-3, -2e-3), c(2e-3, 0.5e-3)],
    ];
    let n = x.len();
    let sigma = 5e-7;
    for pairs in [2, 3] {
        let resp = &resp[..pairs];
        let reads = pair_readings(&x, resp, sigma, pairs as u64);
        let mut pw = PairwiseEstimator::new(n, pairs);
        pw.begin(resp.to_vec());
        for (k, (plus, minus)) in reads.iter().enumerate() {
            for (sign, v) in [(Sign::Plus, plus), (Sign::Minus, minus)] {
                pw.update(&Measurement::Intensity {
                    step: Step::Probe { k, sign },
                    values: v.clone(),
                })
                .unwrap();
            }
        }
        let pairwise = pw.estimate().unwrap().field;
        let rel = |a: C64, b: C64, j: usize| (a - b).norm() / x[j].norm();
        if pairs == 2 {
            let ekf = ekf_of_pairs(&x, resp, &reads, sigma, 1e12);
            for j in 0..n {
                let d = rel(ekf[j], pairwise[j], j);
                eprintln!("2 pairs, element {j}: |EKF − pairwise| / |x| = {d:.1e}");
                assert!(d < 1e-9, "element {j}: {d:e}");
            }
            continue;
        }
        for j in 0..n {
            let rj: Vec<C64> = resp.iter().map(|r| r[j]).collect();
            let z: Vec<f64> = reads.iter().map(|(p, m)| (p[j] - m[j]) / 4.0).collect();
            for kappa in [1e4, 1e6] {
                let ekf = ekf_of_pairs(&x, resp, &reads, sigma, kappa)[j];
                let d = rel(ekf, regularised_ls(x[j], &rj, &z, sigma, kappa), j);
                eprintln!(
                    "3 pairs, element {j}, P₀ = {kappa:.0e} |x|²: |EKF − LS| / |x| = {d:.1e}"
                );
                assert!(d < 1e-9, "element {j}, P₀ {kappa:e}: {d:e}");
            }
            let d = rel(regularised_ls(x[j], &rj, &z, sigma, 1e12), pairwise[j], j);
            eprintln!("3 pairs, element {j}: |LS(P₀ = 1e12 |x|²) − pairwise| / |x| = {d:.1e}");
            assert!(d < 1e-9, "element {j}: {d:e}");
        }
    }
}

/// The prediction's process noise is the real 2 × 2 form of σ² G Gᴴ:
/// tr Q = Σ σ_k² |g_k|² (= σ_u² (G Gᴴ)_jj for equal σ_k) and its pseudo-
/// covariance Q_rr − Q_ii + 2i Q_ri = Σ σ_k² g_k², computed here
/// independently; the mean moves by G Δu exactly. To 1e-12 relative.
#[test]
fn prediction_moves_by_g_du_with_the_covariance_of_the_actuator_errors() {
    let params = EkfParams {
        actuator_sigma_m: 2e-11,
        actuator_gain_fraction: 0.1,
        drift_var: 3e-12,
        ..quiet(true)
    };
    let prior = Prior::new(c(1e-3, 2e-4), 1e-8, 1e-7, 1e-16);
    let mut f = EkfEstimator::new(params.clone(), vec![prior; 2]).unwrap();
    let g = DMatrix::from_fn(2, 4, |j, k| {
        c(
            1e5 * (1.0 + j as f64 + k as f64),
            -3e4 * k as f64 + 2e4 * j as f64,
        )
    });
    let du = [1e-9, -2e-9, 0.5e-9, 0.0];
    f.predict(&g, &du).unwrap();
    for j in 0..2 {
        let (mut tr, mut pseudo, mut dx) = (0.0, c(0.0, 0.0), c(0.0, 0.0));
        for (k, d) in du.iter().enumerate() {
            let var = params.actuator_sigma_m.powi(2) + (params.actuator_gain_fraction * d).powi(2);
            tr += var * g[(j, k)].norm_sqr();
            pseudo += g[(j, k)] * g[(j, k)] * var;
            dx += g[(j, k)] * *d;
        }
        let q = f.covariances()[j] - prior.cov;
        let close = |a: f64, b: f64, scale: f64| (a - b).abs() <= 1e-12 * scale;
        assert!(close(q[(0, 0)] + q[(1, 1)], tr + params.drift_var, tr));
        assert!(close(q[(0, 0)] - q[(1, 1)], pseudo.re, tr));
        assert!(close(2.0 * q[(0, 1)], pseudo.im, tr));
        assert!(close(q[(0, 1)], q[(1, 0)], tr));
        assert_eq!(q[(2, 2)], 0.0);
        let s = f.state(j);
        assert!(close(s[0], prior.mean[0] + dx.re, dx.norm()));
        assert!(close(s[1], prior.mean[1] + dx.im, dx.norm()));
    }
}

/// `set_params` keeps the state and covariances and changes the process
/// noise of the next prediction: after σ_u 2e-11 → 0 and drift_var 0 →
/// 3e-12, tr Q of a step equals Σ (f Δu_k)² |g_k|² + drift_var computed
/// by hand, to 1e-12 relative. Invalid settings, or a change of
/// `incoherent` (the covariances' shape), are refused and change nothing.
#[test]
fn set_params_changes_the_next_prediction_only() {
    let first = EkfParams {
        actuator_sigma_m: 2e-11,
        actuator_gain_fraction: 0.1,
        ..quiet(true)
    };
    let prior = Prior::new(c(1e-3, 2e-4), 1e-8, 1e-7, 1e-16);
    let mut f = EkfEstimator::new(first.clone(), vec![prior]).unwrap();
    let g = DMatrix::from_fn(1, 3, |_, k| c(1e5 * (1.0 + k as f64), -3e4 * k as f64));
    let du = [1e-9, -2e-9, 0.5e-9];
    f.predict(&g, &du).unwrap();
    let (mean, cov) = (f.state(0), f.covariances()[0]);
    let second = EkfParams {
        actuator_sigma_m: 0.0,
        drift_var: 3e-12,
        ..first.clone()
    };
    let bad = EkfParams {
        drift_var: -1.0,
        ..second.clone()
    };
    match f.set_params(bad) {
        Err(EkfError::Param(e)) => assert_eq!(e.key, "drift_var"),
        other => panic!("{other:?}"),
    }
    let other_shape = EkfParams {
        incoherent: false,
        ..second.clone()
    };
    match f.set_params(other_shape) {
        Err(EkfError::Param(e)) => assert_eq!(e.key, "incoherent"),
        other => panic!("{other:?}"),
    }
    assert_eq!(f.params(), &first, "a refused set_params changes nothing");
    f.set_params(second.clone()).unwrap();
    assert_eq!((f.state(0), f.covariances()[0]), (mean, cov));
    f.predict(&g, &du).unwrap();
    let tr: f64 = du
        .iter()
        .enumerate()
        .map(|(k, d)| (second.actuator_gain_fraction * d).powi(2) * g[(0, k)].norm_sqr())
        .sum();
    let q = f.covariances()[0] - cov;
    let want = tr + second.drift_var;
    assert!(((q[(0, 0)] + q[(1, 1)]) - want).abs() <= 1e-12 * want);
}

/// The amplitude rule: a² Σ_j |ρ_j|² = Σ_j max(ratio · tr P_x,j, σ_j),
/// checked against its two regimes computed by hand, to 1e-12.
#[test]
fn probe_amplitude_follows_the_covariance_or_the_noise() {
    let cov = vec![
        Matrix3::from_diagonal(&Vector3::new(1e-8, 3e-8, 1e-20)),
        Matrix3::from_diagonal(&Vector3::new(2e-8, 2e-8, 1e-20)),
    ];
    let unit = [c(3e6, 4e6), c(0.0, 1e6)]; // Σ|ρ|² = 2.6e13 per m²
    let a = probe_amplitude(&cov, &unit, &[1e-12, 1e-12], 2.0);
    let want = ((2.0 * 4e-8 + 2.0 * 4e-8) / 2.6e13f64).sqrt();
    assert!((a / want - 1.0).abs() < 1e-12, "{a:e} vs {want:e}");
    let a = probe_amplitude(&cov, &unit, &[1e-6, 1e-12], 2.0);
    let want = ((1e-6 + 2.0 * 4e-8) / 2.6e13f64).sqrt();
    assert!((a / want - 1.0).abs() < 1e-12, "{a:e} vs {want:e}");
    assert!(probe_amplitude(&cov, &[c(0.0, 0.0); 2], &[1e-6; 2], 1.0).is_nan());
}

/// Fibxels read at once share a probe: the fiber rule is each element's
/// own amplitude (computed by hand, to 1e-12) and the smallest of them;
/// with one element it is `probe_amplitude` to the bit; an element whose
/// own is undefined (no response) does not count.
#[test]
fn fiber_probe_amplitude_is_the_smallest_of_the_elements_own() {
    let cov = vec![
        Matrix3::from_diagonal(&Vector3::new(1e-8, 3e-8, 1e-20)),
        Matrix3::from_diagonal(&Vector3::new(2e-8, 2e-8, 1e-20)),
    ];
    let unit = [c(3e6, 4e6), c(0.0, 1e6)];
    let noise = [1e-12, 1e-12];
    let own0 = (2.0 * 4e-8 / 2.5e13f64).sqrt();
    let own1 = (2.0 * 4e-8 / 1e12f64).sqrt();
    let a = fiber_probe_amplitude(&cov, &unit, &noise, 2.0);
    assert!((a / own0.min(own1) - 1.0).abs() < 1e-12, "{a:e}");
    for j in 0..2 {
        let one = fiber_probe_amplitude(&cov[j..=j], &unit[j..=j], &noise[j..=j], 2.0);
        let own = probe_amplitude(&cov[j..=j], &unit[j..=j], &noise[j..=j], 2.0);
        assert_eq!(one.to_bits(), own.to_bits(), "element {j}");
    }
    let a = fiber_probe_amplitude(&cov, &[c(0.0, 0.0), unit[1]], &noise, 2.0);
    assert!((a / own1 - 1.0).abs() < 1e-12, "{a:e}");
    assert!(fiber_probe_amplitude(&cov, &[c(0.0, 0.0); 2], &noise, 2.0).is_nan());
}

/// Priors of elements in their own power units: element j's floor is
/// 1e-14 of its own normalisation; with one normalisation for all they are
/// `loop_priors`'.
#[test]
fn priors_each_take_their_own_normalisation() {
    let p = EkfParams::default();
    let i0 = [1e-30, 1e-30, 4e-9];
    let each = loop_priors_each(&p, &i0, &[1.0, 100.0, 1.0]);
    assert_eq!(each, loop_priors_each(&p, &i0, &[1.0, 100.0, 1.0]));
    let tr = |q: &Prior| q.cov[(0, 0)] + q.cov[(1, 1)];
    assert!((tr(&each[0]) / 1e-14 - 1.0).abs() < 1e-12);
    assert!((tr(&each[1]) / 1e-12 - 1.0).abs() < 1e-12);
    assert!((tr(&each[2]) / 4e-9 - 1.0).abs() < 1e-12);
    assert_eq!(
        loop_priors_each(&p, &i0, &[2.0; 3]),
        loop_priors(&p, &i0, 2.0)
    );
}

/// A reading with an element left out (its channel saturated) updates the
/// others exactly as the whole reading does and leaves that element's
/// state and covariance as they were; so does a pair difference.
#[test]
fn an_element_left_out_keeps_its_state() {
    let (mut whole, mut part) = (filter(), filter());
    let before = (part.state(1), part.covariances()[1]);
    // Readings near the prior's prediction |x + r|² + b (x = 1e-3, b =
    // 1e-8), so that no element is found diverging.
    let v = [1.32e-6, 1.1e-6, 1.2e-6];
    let var = [1e-14; 3];
    let r = [c(1e-4, 0.0), c(0.0, 1e-4), c(5e-5, 5e-5)];
    let ok = ReadingFlags::default();
    let skip = [false, true, false];
    whole.update_reading(Some(&r), &v, &var, ok).unwrap();
    part.update_reading_except(Some(&r), &v, &var, ok, &skip)
        .unwrap();
    let minus = [0.8e-6, 1.0e-6, 0.9e-6];
    whole
        .update_pair_difference(&r, (&v, &var), (&minus, &var), ok)
        .unwrap();
    part.update_pair_difference_except(&r, (&v, &var), (&minus, &var), ok, &skip)
        .unwrap();
    for j in [0, 2] {
        assert_eq!(whole.state(j), part.state(j), "element {j}");
        assert_eq!(whole.covariances()[j], part.covariances()[j]);
    }
    assert_eq!((part.state(1), part.covariances()[1]), before);
    assert_ne!(whole.state(1), before.0, "the whole reading moves it");
}

fn filter() -> EkfEstimator {
    let priors = vec![Prior::new(c(1e-3, 0.0), 1e-8, 1e-8, 1e-18); 3];
    EkfEstimator::new(EkfParams::default(), priors).unwrap()
}

/// A bad reading is refused whole with an error that says what is wrong,
/// and changes nothing.
#[test]
fn bad_readings_are_refused_and_change_nothing() {
    let mut f = filter();
    let before = (f.field(), f.covariances().to_vec());
    let ok = vec![1e-6; 3];
    let var = vec![1e-16; 3];
    let r = vec![c(1e-3, 0.0); 3];
    let flags = ReadingFlags::default();
    let saturated = ReadingFlags {
        saturated: true,
        ..flags
    };
    let incomplete = ReadingFlags {
        incomplete: true,
        ..flags
    };
    let cases: Vec<(Result<(), EkfError>, EkfError)> = vec![
        (
            f.update_reading(None, &[1e-6, f64::NAN, 1e-6], &var, flags)
                .map(drop),
            EkfError::NonFinite {
                what: "values",
                index: 1,
            },
        ),
        (
            f.update_reading(None, &[1e-6; 2], &var, flags).map(drop),
            EkfError::Length {
                what: "values",
                expected: 3,
                got: 2,
            },
        ),
        (
            f.update_reading(None, &ok, &[1e-16, 0.0, 1e-16], flags)
                .map(drop),
            EkfError::Variance {
                index: 1,
                value: 0.0,
            },
        ),
        (
            f.update_reading(None, &ok, &[1e-16, 1e-16, f64::INFINITY], flags)
                .map(drop),
            EkfError::NonFinite {
                what: "variances",
                index: 2,
            },
        ),
        (
            f.update_reading(Some(&r[..2]), &ok, &var, flags).map(drop),
            EkfError::Length {
                what: "probe response",
                expected: 3,
                got: 2,
            },
        ),
        (
            f.update_reading(None, &ok, &var, saturated).map(drop),
            EkfError::Flagged("saturated"),
        ),
        (
            f.update_reading(Some(&r), &ok, &var, incomplete).map(drop),
            EkfError::Flagged("incomplete"),
        ),
        (
            f.update_pair_difference(&r, (&ok, &var), (&[1e-6, 1e-6, f64::NAN], &var), flags)
                .map(drop),
            EkfError::NonFinite {
                what: "values",
                index: 2,
            },
        ),
        (
            f.predict(&DMatrix::from_element(3, 2, c(1.0, 0.0)), &[1e-9, f64::NAN]),
            EkfError::NonFinite {
                what: "du",
                index: 1,
            },
        ),
        (
            f.predict(&DMatrix::from_element(2, 2, c(1.0, 0.0)), &[1e-9, 0.0]),
            EkfError::Length {
                what: "jacobian rows",
                expected: 3,
                got: 2,
            },
        ),
    ];
    for (res, want) in cases {
        eprintln!("{want}");
        assert_eq!(res, Err(want));
    }
    assert_eq!((f.field(), f.covariances().to_vec()), before);
    assert_eq!(f.resets(), 0);
    // A prior that is not positive definite is refused, naming the element.
    let mut bad = Prior::new(c(0.0, 0.0), 1e-8, 0.0, 1e-18);
    bad.cov[(0, 1)] = 1e-7;
    bad.cov[(1, 0)] = 1e-7;
    assert_eq!(
        f.set_priors(vec![bad, bad, bad]).unwrap_err(),
        EkfError::Prior(0)
    );
    let bad_params = EkfParams {
        nis_limit: -1.0,
        ..EkfParams::default()
    };
    let err = EkfEstimator::new(bad_params, vec![]).unwrap_err();
    assert!(err.to_string().contains("nis_limit"), "{err}");
}

/// An innovation far outside its bound (NIS ≫ the χ²₁ 1e-6 quantile), or an
/// update that overflows P, resets that element to its prior and reports
/// it; the other elements update normally.
#[test]
fn diverging_elements_are_reset_and_reported() {
    let mut f = filter();
    let prior = f.state(0);
    let r = vec![c(1e-3, 0.0); 3];
    // Element 1 reads 1000× the predicted intensity; σ = 1e-8.
    let pred = measurement(&prior, r[0]) + 2e-8; // + tr P_x
    let values = vec![pred, 1000.0 * pred, pred];
    let sum = f
        .update_reading(Some(&r), &values, &[1e-16; 3], ReadingFlags::default())
        .unwrap();
    assert_eq!(sum.reset, vec![1]);
    assert_eq!(sum.updated, 2);
    assert!(sum.max_nis < NIS_LIMIT_1E6);
    assert_eq!(f.state(1), prior);
    assert_eq!(f.resets(), 1);
    assert_ne!(f.covariances()[0], f.covariances()[1]);
    // A probe response of 1e200: S overflows, element 2 is reset.
    let r = vec![c(1e-3, 0.0), c(1e-3, 0.0), c(1e200, 0.0)];
    let sum = f
        .update_reading(Some(&r), &[pred; 3], &[1e-16; 3], ReadingFlags::default())
        .unwrap();
    assert_eq!(sum.reset, vec![2]);
    assert_eq!(f.resets(), 2);
}

/// The `Estimator` adaptor runs the same arithmetic as the direct API (bit
/// for bit), asks for the unprobed state and one pair in turn, carries the
/// covariance in its estimate, refuses readings without a variance, and
/// lists the elements it reset since `begin`.
#[test]
fn estimator_trait_matches_the_direct_api() {
    let resp = vec![vec![c(2e-3, 1e-3); 3], vec![c(-1e-3, 2e-3); 3]];
    let mut direct = filter();
    let mut via = filter();
    assert!(
        via.update(&Measurement::Intensity {
            step: Step::Unprobed,
            values: vec![1e-6; 3]
        })
        .is_err()
    );
    via.set_reading_variance(vec![1e-14; 3]).unwrap();
    let x = c(1.1e-3, -0.2e-3);
    for it in 0..4 {
        via.begin(resp.clone());
        let k = it % 2;
        assert_eq!(
            via.schedule(),
            vec![
                Step::Unprobed,
                Step::Probe {
                    k,
                    sign: Sign::Plus
                },
                Step::Probe {
                    k,
                    sign: Sign::Minus
                }
            ]
        );
        for step in via.schedule() {
            let r = match step {
                Step::Unprobed => None,
                Step::Probe { k, sign } => {
                    let f = if sign == Sign::Plus { 1.0 } else { -1.0 };
                    Some(resp[k].iter().map(|v| v * f).collect::<Vec<_>>())
                }
            };
            let values: Vec<f64> = (0..3)
                .map(|j| (x + r.as_ref().map_or(c(0.0, 0.0), |r| r[j])).norm_sqr())
                .collect();
            direct
                .update_reading(r.as_deref(), &values, &[1e-14; 3], ReadingFlags::default())
                .unwrap();
            via.update(&Measurement::Intensity { step, values })
                .unwrap();
        }
    }
    assert!(via.resets_since_begin().is_empty());
    let e = via.estimate().unwrap();
    assert_eq!(e.field, direct.field());
    assert_eq!(e.covariance.as_deref(), Some(direct.covariances()));
    assert!(e.unprobed.is_some() && e.incoherent.is_some());
    assert!(
        (e.field[0] - x).norm() < 5e-2 * x.norm(),
        "{:?}",
        e.field[0]
    );
    // A reading far off (1.0 against ~1e-6) resets every element, listed since `begin`.
    via.begin(resp.clone());
    let mut wild = via.clone();
    wild.update(&Measurement::Intensity {
        step: Step::Unprobed,
        values: vec![1.0; 3],
    })
    .unwrap();
    assert_eq!(wild.resets_since_begin(), &[0, 1, 2]);
    assert_eq!(wild.resets(), 3);
}

/// The in-process loop with the EKF on a noiseless plant (truth = model):
/// from SMF NI 4.77e-4 to ≤ 1e-15 in 10 iterations (measured at N = 64:
/// 1.05e-9 after one step, 3.5e-13 after four, and from the sixth on
/// 7.4e-17, the model's numerical floor that pairwise probing reaches too,
/// 5.6e-17), with no reset.
#[test]
fn noiseless_fiber_efc_with_the_ekf_goes_deep() {
    let mono = Band::mono(635.0);
    let s = settings(Mode::Fiber, EstimatorKind::Ekf, 10, PlantParams::default());
    let mut sim = Simulation::new(&optics(64), &mono, &mono, s).unwrap();
    // Truth = model: no probe-intensity error; the gain fraction's Q
    // covers the first step's departure from the linear prediction.
    sim.set_ekf_params(EkfParams {
        probe_intensity_error: 0.0,
        ..EkfParams::default()
    })
    .unwrap();
    let recs = sim
        .run(|r| {
            eprintln!(
                "it {:2} SMF NI {:.3e} est err {:.2e} amp {:.2e}",
                r.iteration, r.band.smf_ni[0], r.estimate_error, r.probe_amplitude_m
            )
        })
        .unwrap();
    let last = recs.last().unwrap().band.smf_ni[0];
    assert!(last <= 1e-15, "final SMF NI {last:e}");
    assert_eq!(sim.ekf_events(), (0, 0));
    // 5 DM states in the first iteration (every pair), 3 after.
    assert_eq!(&sim.dm_states()[..4], &[0, 5, 8, 11]);
}

/// Pixel mode: one filter per dark-hole pixel, fed the camera's pixels.
/// Noiseless plant, 4 iterations, N = 64: the first estimate (every pair, as
/// pair differences) within 5 % of the truth (measured 2.7 %) and the mean
/// NI in the disc at the fiber 100× lower after the loop (measured 1.1e3×,
/// 3.0e-4 → 2.7e-7). With the noiseless plant's nominal variance (1e-6 of
/// a reading) the pixels whose linear prediction misses after a large step
/// are found diverging and reset (51 element resets over the 70 pixels
/// and 4 iterations here):
/// counted, not hidden.
#[test]
fn pixel_mode_ekf_estimates_and_digs() {
    let mono = Band::mono(635.0);
    let s = settings(Mode::Pixel, EstimatorKind::Ekf, 4, PlantParams::default());
    let mut sim = Simulation::new(&optics(64), &mono, &mono, s).unwrap();
    let recs = sim
        .run(|r| {
            eprintln!(
                "it {} mean NI {:.3e} pix-ap NI {:.3e} est err {:.2e}",
                r.iteration, r.band.mean_disc_ni[0], r.band.pixel_aperture_ni[0], r.estimate_error
            )
        })
        .unwrap();
    let (resets, refused) = sim.ekf_events();
    eprintln!("{resets} resets, {refused} refused");
    assert_eq!(refused, 0);
    let gain = recs[0].band.mean_disc_ni[0] / recs.last().unwrap().band.mean_disc_ni[0];
    assert!(recs[0].estimate_error < 5e-2, "{}", recs[0].estimate_error);
    assert!(gain > 100.0, "gain {gain}");
}

/// Several control wavelengths: one filter per channel, each predicted with
/// its own Jacobian block. Fiber mode over a 10 % band (5 channels),
/// noiseless plant, 6 iterations, N = 64: the band's SMF NI falls from
/// 4.85e-4 by more than 1e4 (measured 1.2e5×, to 4.0e-9) and ends within 3×
/// of the perfect estimator's (2.1e-9). Two fibxel filters (of the 5) are
/// reset on the way (a linear prediction that misses after the large first steps,
/// against the noiseless plant's tiny variance), reported, at most 5
/// allowed.
#[test]
fn broadband_fiber_ekf_keeps_a_filter_per_channel() {
    let eval = band(603.25, 666.75, 5);
    let run = |kind| {
        let s = settings(Mode::Fiber, kind, 6, PlantParams::default());
        let mut sim = Simulation::new(&optics(64), &eval, &eval, s).unwrap();
        sim.set_ekf_params(EkfParams {
            probe_intensity_error: 0.0,
            ..EkfParams::default()
        })
        .unwrap();
        let recs = sim.run(|_| {}).unwrap();
        let ni: Vec<f64> = recs.iter().map(|r| r.band.smf_ni[0]).collect();
        eprintln!(
            "{kind}: band SMF NI {ni:?}, EKF events {:?}",
            sim.ekf_events()
        );
        (ni[0] / ni[ni.len() - 1], sim.ekf_events())
    };
    let (gain, events) = run(EstimatorKind::Ekf);
    let (perfect, _) = run(EstimatorKind::Perfect);
    assert!(events.0 <= 5 && events.1 == 0, "EKF events {events:?}");
    assert!(gain > 1e4, "EKF gain {gain:e}");
    assert!(
        gain > perfect / 3.0,
        "EKF gain {gain:e}, perfect {perfect:e}"
    );
}
