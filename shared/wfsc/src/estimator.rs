//! Estimators of the complex field of the sensed elements (fibxels or
//! pixels), fed one measurement at a time.
//!
//! The [`Estimator`] trait takes measurements one by one, so a recursive
//! (Kalman) estimator can update after every reading; batch estimators such
//! as pairwise probing simply wait until their set is complete.
//!
//! Pairwise probing (Give'on et al. 2011; the paper's eq. 6): for probe pair
//! k with modelled response r_k = G p_k, ΔI_k = I(+p_k) − I(−p_k) =
//! 4 Re{x conj(r_k)} = 4 (Re x Re r_k + Im x Im r_k). Stacking z_k = ΔI_k/4
//! gives z = H [Re x, Im x]ᵀ with H rows [Re r_k, Im r_k], solved per element
//! by x̂ = pinv(H) z. Intensities are in model power units (|x|²).

use efc_optics::C64;
use nalgebra::{DMatrix, DVector};

/// Sign of a probe.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Sign {
    /// +p_k.
    Plus,
    /// −p_k.
    Minus,
}

/// One step of a measurement sequence: unprobed, or probe `k` with a sign.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Step {
    /// DM without probe.
    Unprobed,
    /// Probe pair `k`, sign `sign`.
    Probe {
        /// Pair index.
        k: usize,
        /// Sign.
        sign: Sign,
    },
}

/// A measurement handed to an estimator.
#[derive(Clone, Debug, PartialEq)]
pub enum Measurement {
    /// Intensities of each element [model power units] taken at `step`.
    Intensity {
        /// Which step of the sequence.
        step: Step,
        /// One intensity per element.
        values: Vec<f64>,
    },
    /// The true fields (simulation only).
    TrueField(Vec<C64>),
}

/// Per-element quality of an estimate.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Quality {
    /// Condition number of H (∞ if rank-deficient); 1 for a perfect estimate.
    pub condition: f64,
    /// Relative residual |z − H x̂| / |z| (0 for exactly determined systems).
    pub residual: f64,
}

/// An estimate of the elements' fields.
#[derive(Clone, Debug, PartialEq)]
pub struct Estimate {
    /// Estimated fields x̂ [√power].
    pub field: Vec<C64>,
    /// Quality per element.
    pub quality: Vec<Quality>,
    /// The unprobed intensities measured with the estimate, if any.
    pub unprobed: Option<Vec<f64>>,
    /// Per element, the covariance of [Re x, Im x, b] (b the incoherent
    /// intensity) [power, power^1.5, power²], from estimators that keep one
    /// (the EKF, [`crate::ekf`]); None otherwise.
    pub covariance: Option<Vec<nalgebra::Matrix3<f64>>>,
    /// Per element, the estimated incoherent intensity [power], from
    /// estimators that model one (the EKF); None otherwise.
    pub incoherent: Option<Vec<f64>>,
}

/// Errors of estimators.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum EstimatorError {
    /// A measurement has the wrong number of elements.
    #[error("measurement has {got} values, expected {expected}")]
    Length {
        /// Expected.
        expected: usize,
        /// Given.
        got: usize,
    },
    /// A measurement value is not finite.
    #[error("measurement value {index} is not finite")]
    NonFinite {
        /// Index of the value.
        index: usize,
    },
    /// A measurement this estimator does not use.
    #[error("unexpected measurement for this estimator: {0}")]
    Unexpected(String),
    /// Not all required measurements have arrived.
    #[error("estimate not ready: missing {0:?}")]
    Incomplete(Vec<Step>),
}

/// An estimator of element fields, updated one measurement at a time.
pub trait Estimator {
    /// Start a new estimate with the modelled probe responses at the current
    /// linearisation point: `responses[k][j]` = (G p_k)_j for pair k, element j.
    fn begin(&mut self, responses: Vec<Vec<C64>>);
    /// The measurement steps this estimator wants, in order.
    fn schedule(&self) -> Vec<Step>;
    /// Take one measurement.
    fn update(&mut self, m: &Measurement) -> Result<(), EstimatorError>;
    /// The current estimate (an error until enough measurements arrived).
    fn estimate(&self) -> Result<Estimate, EstimatorError>;
}

/// Pairwise-probe estimator (batch over the probe pairs of one iteration).
#[derive(Clone, Debug)]
pub struct PairwiseEstimator {
    n: usize,
    pairs: usize,
    responses: Vec<Vec<C64>>,
    plus: Vec<Option<Vec<f64>>>,
    minus: Vec<Option<Vec<f64>>>,
    unprobed: Option<Vec<f64>>,
}

impl PairwiseEstimator {
    /// An estimator for `n` elements with `pairs` probe pairs.
    pub fn new(n: usize, pairs: usize) -> Self {
        PairwiseEstimator {
            n,
            pairs,
            responses: Vec::new(),
            plus: vec![None; pairs],
            minus: vec![None; pairs],
            unprobed: None,
        }
    }
}

fn check(values: &[f64], n: usize) -> Result<(), EstimatorError> {
    if values.len() != n {
        return Err(EstimatorError::Length {
            expected: n,
            got: values.len(),
        });
    }
    if let Some(index) = values.iter().position(|v| !v.is_finite()) {
        return Err(EstimatorError::NonFinite { index });
    }
    Ok(())
}

impl Estimator for PairwiseEstimator {
    fn begin(&mut self, responses: Vec<Vec<C64>>) {
        self.responses = responses;
        self.plus = vec![None; self.pairs];
        self.minus = vec![None; self.pairs];
        self.unprobed = None;
    }

    fn schedule(&self) -> Vec<Step> {
        let mut s = vec![Step::Unprobed];
        for k in 0..self.pairs {
            s.push(Step::Probe {
                k,
                sign: Sign::Plus,
            });
            s.push(Step::Probe {
                k,
                sign: Sign::Minus,
            });
        }
        s
    }

    fn update(&mut self, m: &Measurement) -> Result<(), EstimatorError> {
        match m {
            Measurement::Intensity { step, values } => {
                check(values, self.n)?;
                match *step {
                    Step::Unprobed => self.unprobed = Some(values.clone()),
                    Step::Probe { k, sign } if k < self.pairs => match sign {
                        Sign::Plus => self.plus[k] = Some(values.clone()),
                        Sign::Minus => self.minus[k] = Some(values.clone()),
                    },
                    Step::Probe { k, .. } => {
                        return Err(EstimatorError::Unexpected(format!(
                            "probe pair {k} of {}",
                            self.pairs
                        )));
                    }
                }
                Ok(())
            }
            Measurement::TrueField(_) => Err(EstimatorError::Unexpected("true field".into())),
        }
    }

    fn estimate(&self) -> Result<Estimate, EstimatorError> {
        let missing: Vec<Step> = (0..self.pairs)
            .flat_map(|k| {
                let mut v = Vec::new();
                if self.plus[k].is_none() {
                    v.push(Step::Probe {
                        k,
                        sign: Sign::Plus,
                    });
                }
                if self.minus[k].is_none() {
                    v.push(Step::Probe {
                        k,
                        sign: Sign::Minus,
                    });
                }
                v
            })
            .collect();
        if !missing.is_empty() || self.responses.len() != self.pairs {
            return Err(EstimatorError::Incomplete(missing));
        }
        let mut field = Vec::with_capacity(self.n);
        let mut quality = Vec::with_capacity(self.n);
        for j in 0..self.n {
            let h = DMatrix::from_fn(self.pairs, 2, |k, c| {
                let r = self.responses[k][j];
                if c == 0 { r.re } else { r.im }
            });
            let z = DVector::from_fn(self.pairs, |k, _| {
                let (p, m) = (&self.plus[k], &self.minus[k]);
                match (p, m) {
                    (Some(p), Some(m)) => (p[j] - m[j]) / 4.0,
                    _ => 0.0,
                }
            });
            let svd = h.clone().svd(true, true);
            let smax = svd.singular_values.max();
            let smin = svd.singular_values.min();
            let condition = if smin > 0.0 {
                smax / smin
            } else {
                f64::INFINITY
            };
            let x = svd
                .solve(&z, smax * 1e-12)
                .unwrap_or_else(|_| DVector::zeros(2));
            let resid = (&z - &h * &x).norm();
            let zn = z.norm();
            field.push(C64::new(x[0], x[1]));
            quality.push(Quality {
                condition,
                residual: if zn > 0.0 { resid / zn } else { 0.0 },
            });
        }
        Ok(Estimate {
            field,
            quality,
            unprobed: self.unprobed.clone(),
            covariance: None,
            incoherent: None,
        })
    }
}

/// The "perfect" estimator of simulations: it is handed the true field.
#[derive(Clone, Debug, Default)]
pub struct PerfectEstimator {
    truth: Option<Vec<C64>>,
}

impl Estimator for PerfectEstimator {
    fn begin(&mut self, _responses: Vec<Vec<C64>>) {
        self.truth = None;
    }

    fn schedule(&self) -> Vec<Step> {
        Vec::new()
    }

    fn update(&mut self, m: &Measurement) -> Result<(), EstimatorError> {
        match m {
            Measurement::TrueField(x) => {
                self.truth = Some(x.clone());
                Ok(())
            }
            Measurement::Intensity { .. } => Ok(()),
        }
    }

    fn estimate(&self) -> Result<Estimate, EstimatorError> {
        let x = self
            .truth
            .clone()
            .ok_or(EstimatorError::Incomplete(Vec::new()))?;
        let quality = vec![
            Quality {
                condition: 1.0,
                residual: 0.0
            };
            x.len()
        ];
        Ok(Estimate {
            unprobed: Some(x.iter().map(|v| v.norm_sqr()).collect()),
            field: x,
            quality,
            covariance: None,
            incoherent: None,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Noiseless intensities built from |x ± r_k|² recover x exactly.
    #[test]
    fn pairwise_recovers_field_from_exact_intensities() {
        let xs = [C64::new(1e-3, -2e-3), C64::new(-5e-4, 1e-4)];
        let resp = vec![
            vec![C64::new(2e-3, 1e-3), C64::new(1e-3, -3e-3)],
            vec![C64::new(-1e-3, 2e-3), C64::new(3e-3, 1e-3)],
            vec![C64::new(1.5e-3, -1.5e-3), C64::new(-2e-3, -2e-3)],
        ];
        let mut est = PairwiseEstimator::new(2, 3);
        est.begin(resp.clone());
        assert_eq!(est.schedule().len(), 7);
        assert!(matches!(est.estimate(), Err(EstimatorError::Incomplete(_))));
        for (k, r) in resp.iter().enumerate() {
            for (sign, s) in [(Sign::Plus, 1.0), (Sign::Minus, -1.0)] {
                let values = xs
                    .iter()
                    .zip(r)
                    .map(|(x, r)| (x + r * s).norm_sqr())
                    .collect();
                est.update(&Measurement::Intensity {
                    step: Step::Probe { k, sign },
                    values,
                })
                .unwrap();
            }
        }
        let e = est.estimate().unwrap();
        for ((f, x), q) in e.field.iter().zip(&xs).zip(&e.quality) {
            assert!((f - x).norm() < 1e-12 * x.norm().max(1e-3));
            assert!(q.residual < 1e-9 && q.condition.is_finite());
        }
    }

    #[test]
    fn bad_measurements_are_rejected() {
        let mut est = PairwiseEstimator::new(2, 2);
        est.begin(vec![vec![C64::new(1.0, 0.0); 2]; 2]);
        let step = Step::Probe {
            k: 0,
            sign: Sign::Plus,
        };
        assert_eq!(
            est.update(&Measurement::Intensity {
                step,
                values: vec![1.0]
            }),
            Err(EstimatorError::Length {
                expected: 2,
                got: 1
            })
        );
        assert_eq!(
            est.update(&Measurement::Intensity {
                step,
                values: vec![1.0, f64::NAN]
            }),
            Err(EstimatorError::NonFinite { index: 1 })
        );
        let step = Step::Probe {
            k: 5,
            sign: Sign::Plus,
        };
        assert!(
            est.update(&Measurement::Intensity {
                step,
                values: vec![1.0, 1.0]
            })
            .is_err()
        );
    }

    /// Collinear probe responses make H rank-deficient: reported as an infinite
    /// (or huge) condition number, not a silent wrong answer.
    #[test]
    fn degenerate_probes_report_bad_condition() {
        let mut est = PairwiseEstimator::new(1, 2);
        let r = C64::new(1e-3, 1e-3);
        est.begin(vec![vec![r], vec![r * 2.0]]);
        for k in 0..2 {
            for sign in [Sign::Plus, Sign::Minus] {
                est.update(&Measurement::Intensity {
                    step: Step::Probe { k, sign },
                    values: vec![1e-6],
                })
                .unwrap();
            }
        }
        let q = est.estimate().unwrap().quality[0];
        assert!(q.condition > 1e10, "condition {}", q.condition);
    }
}
