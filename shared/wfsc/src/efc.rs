//! Electric field conjugation: the regularised least-squares DM update.
//!
//! With the complex Jacobian G (elements × actuators) stacked into real and
//! imaginary parts, G_r = [Re G; Im G], and the estimate x̂ stacked the same
//! way, the update minimising |x̂ + G u|² + β |u|² is
//!
//! u = −(G_rᵀ G_r + β I)⁻¹ G_rᵀ [Re x̂; Im x̂],  β = 10^log10reg · max diag(G_rᵀ G_r).
//!
//! The thin SVD G_r = U S Vᵀ is computed once per Jacobian; the control
//! matrix for a β is V diag(s/(s² + β)) Uᵀ, cached, so an iteration is one
//! matrix-vector product.

use efc_optics::C64;
use nalgebra::{DMatrix, DVector};
use std::collections::HashMap;

/// Errors of the solver.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum EfcError {
    /// The estimate does not match the Jacobian's rows.
    #[error("estimate has {got} elements, the Jacobian {expected}")]
    Length {
        /// Elements in the Jacobian.
        expected: usize,
        /// Elements given.
        got: usize,
    },
    /// The Jacobian or the estimate is not finite.
    #[error("non-finite value in the {0}")]
    NonFinite(&'static str),
    /// The SVD did not converge.
    #[error("SVD of the Jacobian failed")]
    Svd,
}

/// The EFC solver for one Jacobian (see the module doc).
#[derive(Clone, Debug)]
pub struct EfcSolver {
    u: DMatrix<f64>,
    s: DVector<f64>,
    v_t: DMatrix<f64>,
    max_diag: f64,
    rows: usize,
    cache: HashMap<i64, DMatrix<f64>>,
}

/// Stack a complex vector as [Re; Im].
pub fn stack(x: &[C64]) -> DVector<f64> {
    let n = x.len();
    DVector::from_fn(2 * n, |i, _| if i < n { x[i].re } else { x[i - n].im })
}

/// Stack a complex matrix as [Re; Im].
pub fn stack_matrix(g: &DMatrix<C64>) -> DMatrix<f64> {
    let (m, n) = g.shape();
    DMatrix::from_fn(2 * m, n, |i, j| {
        if i < m {
            g[(i, j)].re
        } else {
            g[(i - m, j)].im
        }
    })
}

impl EfcSolver {
    /// Factor the Jacobian `g` (complex, elements × controlled actuators).
    pub fn new(g: &DMatrix<C64>) -> Result<Self, EfcError> {
        if g.iter().any(|v| !v.re.is_finite() || !v.im.is_finite()) {
            return Err(EfcError::NonFinite("Jacobian"));
        }
        let gr = stack_matrix(g);
        let max_diag = gr
            .column_iter()
            .map(|c| c.norm_squared())
            .fold(0.0, f64::max);
        let svd = gr.svd(true, true);
        let (u, v_t) = match (svd.u, svd.v_t) {
            (Some(u), Some(v_t)) => (u, v_t),
            _ => return Err(EfcError::Svd),
        };
        Ok(EfcSolver {
            u,
            s: svd.singular_values,
            v_t,
            max_diag,
            rows: g.nrows(),
            cache: HashMap::new(),
        })
    }

    /// max diag(G_rᵀ G_r), the scale of β.
    pub fn max_diag(&self) -> f64 {
        self.max_diag
    }

    /// β for a given log10reg.
    pub fn beta(&self, log10reg: f64) -> f64 {
        10f64.powf(log10reg) * self.max_diag
    }

    /// The control matrix (GᵀG + βI)⁻¹Gᵀ for `log10reg` (cached).
    pub fn control_matrix(&mut self, log10reg: f64) -> &DMatrix<f64> {
        let key = (log10reg * 1e6).round() as i64;
        let beta = self.beta(log10reg);
        let (u, s, v_t) = (&self.u, &self.s, &self.v_t);
        self.cache.entry(key).or_insert_with(|| {
            let f = s.map(|s| s / (s * s + beta));
            // V diag(f) Uᵀ
            let mut vf = v_t.transpose();
            for (j, mut col) in vf.column_iter_mut().enumerate() {
                col *= f[j];
            }
            vf * u.transpose()
        })
    }

    /// The DM update u = −gain · (GᵀG + βI)⁻¹ Gᵀ [Re x̂; Im x̂] [m] for estimate `x`.
    pub fn step(&mut self, x: &[C64], log10reg: f64, gain: f64) -> Result<DVector<f64>, EfcError> {
        if x.len() != self.rows {
            return Err(EfcError::Length {
                expected: self.rows,
                got: x.len(),
            });
        }
        if x.iter().any(|v| !v.re.is_finite() || !v.im.is_finite()) {
            return Err(EfcError::NonFinite("estimate"));
        }
        let y = stack(x);
        Ok(self.control_matrix(log10reg) * y * (-gain))
    }
}

/// Result of clipping a command to stroke limits.
#[derive(Clone, Debug, PartialEq)]
pub struct Clipped {
    /// The command after clipping [m].
    pub command: DVector<f64>,
    /// How many actuators were clipped.
    pub n_clipped: usize,
}

/// Clip every actuator of `u` [m] to ±`limit` [m].
pub fn clip_to_stroke(u: &DVector<f64>, limit: f64) -> Clipped {
    let mut n_clipped = 0;
    let command = u.map(|v| {
        if v > limit {
            n_clipped += 1;
            limit
        } else if v < -limit {
            n_clipped += 1;
            -limit
        } else {
            v
        }
    });
    Clipped { command, n_clipped }
}

#[cfg(test)]
mod tests {
    use super::*;
    use efc_optics::rng::SeededRng;

    fn random_g(m: usize, n: usize, seed: u64) -> DMatrix<C64> {
        let mut rng = SeededRng::new(seed);
        DMatrix::from_fn(m, n, |_, _| C64::new(rng.normal(), rng.normal()))
    }

    /// The SVD-based step equals the normal-equation solution (Cholesky of
    /// GᵀG + βI) to 1e-10 relative, for over- and under-determined G. (With
    /// log10reg ≲ −5 the *reference* loses digits: Cholesky of GᵀG + βI has
    /// the squared condition number, ~1e6 relative error amplification.)
    #[test]
    fn step_matches_normal_equations() {
        for &(m, n) in &[(3usize, 40usize), (60, 25), (2, 80)] {
            let g = random_g(m, n, 1);
            let mut rng = SeededRng::new(2);
            let x: Vec<C64> = (0..m)
                .map(|_| C64::new(rng.normal(), rng.normal()))
                .collect();
            let mut solver = EfcSolver::new(&g).unwrap();
            for log10reg in [-4.0, -3.0, -1.0] {
                let u = solver.step(&x, log10reg, 1.0).unwrap();
                let gr = stack_matrix(&g);
                let beta = solver.beta(log10reg);
                let a = gr.transpose() * &gr + DMatrix::identity(n, n) * beta;
                let b = -(gr.transpose() * stack(&x));
                let exact = a.cholesky().unwrap().solve(&b);
                let rel = (&u - &exact).norm() / exact.norm();
                assert!(rel < 1e-10, "m={m} n={n} log10reg={log10reg}: {rel:e}");
            }
        }
    }

    /// With a tiny β and a square well-posed real system, EFC nulls the field
    /// of the linear model exactly.
    #[test]
    fn small_beta_nulls_the_linear_model() {
        let g = random_g(2, 30, 3);
        let x = vec![C64::new(0.3, -0.2), C64::new(-1.0, 0.5)];
        let mut solver = EfcSolver::new(&g).unwrap();
        let u = solver.step(&x, -12.0, 1.0).unwrap();
        let gu = &g * u.map(|v| C64::new(v, 0.0));
        for i in 0..2 {
            assert!((x[i] + gu[i]).norm() < 1e-9);
        }
    }

    #[test]
    fn clipping_respects_limits_and_counts() {
        let mut rng = SeededRng::new(4);
        let u = DVector::from_fn(200, |_, _| 5e-9 * rng.normal());
        let c = clip_to_stroke(&u, 4e-9);
        assert!(c.command.iter().all(|v| v.abs() <= 4e-9));
        let expected = u.iter().filter(|v| v.abs() > 4e-9).count();
        assert_eq!(c.n_clipped, expected);
        assert!(expected > 0);
    }

    #[test]
    fn bad_inputs_are_errors() {
        let g = random_g(2, 5, 1);
        let mut s = EfcSolver::new(&g).unwrap();
        assert_eq!(
            s.step(&[C64::new(1.0, 0.0)], -3.0, 1.0),
            Err(EfcError::Length {
                expected: 2,
                got: 1
            })
        );
        assert_eq!(
            s.step(&[C64::new(f64::NAN, 0.0), C64::new(0.0, 0.0)], -3.0, 1.0),
            Err(EfcError::NonFinite("estimate"))
        );
        let mut bad = g.clone();
        bad[(0, 0)] = C64::new(f64::INFINITY, 0.0);
        assert!(EfcSolver::new(&bad).is_err());
    }
}
