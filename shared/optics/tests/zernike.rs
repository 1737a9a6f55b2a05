//! Zernike polynomials (efc_optics::zernike) against their analytic
//! properties: orthonormality over the unit disc and the closed forms of
//! the first modes.

use efc_optics::Grid;
use efc_optics::zernike::{zernike, zernike_map};

/// Gauss–Legendre nodes and weights on [0, 1] (Newton on P_n).
fn gauss_legendre(n: usize) -> Vec<(f64, f64)> {
    (0..n)
        .map(|i| {
            let mut x = (std::f64::consts::PI * (i as f64 + 0.75) / (n as f64 + 0.5)).cos();
            let mut dp = 1.0;
            for _ in 0..100 {
                let (mut p0, mut p1) = (1.0, x);
                for k in 2..=n {
                    let p2 = ((2 * k - 1) as f64 * x * p1 - (k - 1) as f64 * p0) / k as f64;
                    p0 = p1;
                    p1 = p2;
                }
                dp = n as f64 * (x * p1 - p0) / (x * x - 1.0);
                let step = p1 / dp;
                x -= step;
                if step.abs() < 1e-16 {
                    break;
                }
            }
            let w = 2.0 / ((1.0 - x * x) * dp * dp);
            ((x + 1.0) / 2.0, w / 2.0)
        })
        .collect()
}

/// (1/π) ∫ Z_i Z_j dA over the unit disc equals δ_ij to 1e-12 for
/// j ≤ 36 (exact quadrature: Gauss–Legendre of 40 nodes in ρ is exact
/// for the polynomial ρ·R_i·R_j of degree ≤ 21, 64 uniform angles for
/// the trigonometric products of frequency ≤ 14).
#[test]
fn modes_are_orthonormal_over_the_unit_disc() {
    let radial = gauss_legendre(40);
    let n_theta = 64;
    let mut worst = 0.0f64;
    for i in 1..=36 {
        for j in i..=36 {
            let mut s = 0.0;
            for &(rho, w) in &radial {
                for t in 0..n_theta {
                    let theta = 2.0 * std::f64::consts::PI * t as f64 / n_theta as f64;
                    s += w * rho * zernike(i, rho, theta) * zernike(j, rho, theta);
                }
            }
            let inner = s * 2.0 * std::f64::consts::PI / n_theta as f64 / std::f64::consts::PI;
            let want = if i == j { 1.0 } else { 0.0 };
            worst = worst.max((inner - want).abs());
        }
    }
    assert!(worst < 1e-12, "worst deviation from δ_ij: {worst:e}");
}

/// A closed form of a mode: Z(ρ, θ).
type Form = fn(f64, f64) -> f64;

/// The first eleven modes equal Noll's closed forms to 1e-13.
#[test]
fn first_modes_are_nolls_closed_forms() {
    let forms: [(usize, Form); 11] = [
        (1, |_, _| 1.0),
        (2, |r, t| 2.0 * r * t.cos()),
        (3, |r, t| 2.0 * r * t.sin()),
        (4, |r, _| 3f64.sqrt() * (2.0 * r * r - 1.0)),
        (5, |r, t| 6f64.sqrt() * r * r * (2.0 * t).sin()),
        (6, |r, t| 6f64.sqrt() * r * r * (2.0 * t).cos()),
        (7, |r, t| {
            8f64.sqrt() * (3.0 * r.powi(3) - 2.0 * r) * t.sin()
        }),
        (8, |r, t| {
            8f64.sqrt() * (3.0 * r.powi(3) - 2.0 * r) * t.cos()
        }),
        (9, |r, t| 8f64.sqrt() * r.powi(3) * (3.0 * t).sin()),
        (10, |r, t| 8f64.sqrt() * r.powi(3) * (3.0 * t).cos()),
        (11, |r, _| {
            5f64.sqrt() * (6.0 * r.powi(4) - 6.0 * r * r + 1.0)
        }),
    ];
    for (j, f) in forms {
        for k in 0..50 {
            let rho = k as f64 / 49.0;
            let theta = 0.37 + 0.23 * k as f64;
            let (got, want) = (zernike(j, rho, theta), f(rho, theta));
            assert!(
                (got - want).abs() < 1e-13,
                "Z{j}({rho}, {theta}) = {got}, want {want}"
            );
        }
    }
}

/// A sampled map on a 256-sample pupil grid has the continuum's unit RMS
/// over the disc and zero mean (j > 1) to the sampling's 1 %.
#[test]
fn sampled_maps_have_unit_rms_over_the_pupil() {
    let grid = Grid::pupil(256);
    for j in 2..=11 {
        let m = zernike_map(j, &grid, 1.0);
        let inside: Vec<f64> = (0..grid.n)
            .flat_map(|i| (0..grid.n).map(move |k| (i, k)))
            .filter(|&(i, k)| grid.x(k).hypot(grid.y(i)) <= 0.5)
            .map(|(i, k)| m[(i, k)])
            .collect();
        let n = inside.len() as f64;
        let mean = inside.iter().sum::<f64>() / n;
        let rms = (inside.iter().map(|v| v * v).sum::<f64>() / n).sqrt();
        assert!(mean.abs() < 0.01, "Z{j} mean {mean}");
        assert!((rms - 1.0).abs() < 0.01, "Z{j} rms {rms}");
    }
}
