//! Zernike polynomials in Noll's indexing (Noll, JOSA 66, 207, 1976), for
//! low-order aberrations over the circular pupil.
//!
//! Mode j ≥ 1 has radial order n and azimuthal frequency m ([`noll_to_nm`]):
//! j = 1 piston, 2 and 3 tip and tilt (x, y), 4 defocus, 5 and 6
//! astigmatism, 7 and 8 coma, 9 and 10 trefoil, 11 spherical, …. With
//! ρ ∈ [0, 1] and θ the polar angle from the x axis,
//!
//! Z_j = √(n+1) R_n⁰(ρ) (m = 0),
//! Z_j = √(2(n+1)) R_n^m(ρ) cos(mθ) (m ≠ 0, j even),
//! Z_j = √(2(n+1)) R_n^m(ρ) sin(mθ) (m ≠ 0, j odd),
//!
//! R_n^m(ρ) = Σ_{s=0}^{(n−m)/2} (−1)^s (n−s)! / (s! ((n+m)/2−s)! ((n−m)/2−s)!) ρ^{n−2s},
//!
//! orthonormal over the unit disc: (1/π) ∫ Z_i Z_j dA = δ_ij, so a map
//! a·Z_j has RMS |a| over the disc (j > 1).

use crate::grid::Grid;
use nalgebra::DMatrix;

/// Radial order n and azimuthal frequency m ≥ 0 of Noll index `j` (≥ 1);
/// `None` for j = 0.
pub fn noll_to_nm(j: usize) -> Option<(usize, usize)> {
    if j == 0 {
        return None;
    }
    // Radial order: the largest n with n(n+1)/2 < j.
    let mut n = 0;
    while (n + 1) * (n + 2) / 2 < j {
        n += 1;
    }
    // Within order n the modes go by increasing m; each m > 0 takes two
    // indices (cos on the even one, sin on the odd one).
    let first = n * (n + 1) / 2 + 1;
    let k = j - first; // 0..=n
    let m = if n % 2 == 0 {
        // m = 0, 2, 2, 4, 4, …
        2 * k.div_ceil(2)
    } else {
        // m = 1, 1, 3, 3, …
        2 * (k / 2) + 1
    };
    Some((n, m))
}

/// The radial polynomial R_n^m(ρ) (n − m even and ≥ 0; else 0).
pub fn radial(n: usize, m: usize, rho: f64) -> f64 {
    if m > n || !(n - m).is_multiple_of(2) {
        return 0.0;
    }
    let fact = |k: usize| (1..=k).map(|v| v as f64).product::<f64>();
    (0..=(n - m) / 2)
        .map(|s| {
            let sign = if s % 2 == 0 { 1.0 } else { -1.0 };
            let c = fact(n - s) / (fact(s) * fact((n + m) / 2 - s) * fact((n - m) / 2 - s));
            sign * c * rho.powi((n - 2 * s) as i32)
        })
        .sum()
}

/// Z_j at polar coordinates (ρ, θ) of the unit disc (normalised as the
/// module doc says; 0 for j = 0).
pub fn zernike(j: usize, rho: f64, theta: f64) -> f64 {
    let Some((n, m)) = noll_to_nm(j) else {
        return 0.0;
    };
    let r = radial(n, m, rho);
    if m == 0 {
        ((n + 1) as f64).sqrt() * r
    } else {
        let norm = (2.0 * (n + 1) as f64).sqrt();
        let ang = if j.is_multiple_of(2) {
            (m as f64 * theta).cos()
        } else {
            (m as f64 * theta).sin()
        };
        norm * r * ang
    }
}

/// Z_j sampled on `grid` (a pupil grid in D) over a disc of `diameter`
/// [D] centred on the origin (ρ = 2r/diameter), 0 outside it; a map of
/// unit RMS over the disc in the continuum (j > 1).
pub fn zernike_map(j: usize, grid: &Grid, diameter: f64) -> DMatrix<f64> {
    let radius = diameter / 2.0;
    DMatrix::from_fn(grid.n, grid.n, |i, k| {
        let (x, y) = (grid.x(k), grid.y(i));
        let rho = x.hypot(y) / radius;
        if rho <= 1.0 {
            zernike(j, rho, y.atan2(x))
        } else {
            0.0
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn noll_indices_of_the_first_orders() {
        let want = [
            (1, (0, 0)),
            (2, (1, 1)),
            (3, (1, 1)),
            (4, (2, 0)),
            (5, (2, 2)),
            (6, (2, 2)),
            (7, (3, 1)),
            (8, (3, 1)),
            (9, (3, 3)),
            (10, (3, 3)),
            (11, (4, 0)),
            (12, (4, 2)),
            (13, (4, 2)),
            (14, (4, 4)),
            (15, (4, 4)),
            (16, (5, 1)),
            (21, (5, 5)),
            (22, (6, 0)),
        ];
        for (j, nm) in want {
            assert_eq!(noll_to_nm(j), Some(nm), "j = {j}");
        }
        assert_eq!(noll_to_nm(0), None);
    }
}
