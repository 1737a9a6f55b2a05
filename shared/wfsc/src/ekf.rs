//! An extended Kalman filter (EKF) of the sensed elements' fields, after
//! Groff & Kasdin (JOSA A 30, 128, 2013) and Riggs, Kasdin & Groff (JATIS 2,
//! 011017, 2016), updated after every intensity reading.
//!
//! **State.** Each element j (a fibxel at one wavelength, or a pixel) has its
//! own filter — the filter is block-diagonal, elements being independent
//! given the probes — with the state s_j = [Re x_j, Im x_j, b_j]: the
//! coherent field x_j [√power] and an incoherent intensity b_j [power] (the
//! light the DM cannot modulate: vortex leakage, the other polarization).
//! Its covariance P_j is 3 × 3. Powers are in model power units (|x|²).
//!
//! **Sign of b.** b is estimated unconstrained: a noisy reading may leave
//! b̂ < 0, and clipping it inside the filter would bias the estimate and
//! break its consistency. What is reported as the incoherent intensity
//! ([`EkfEstimator::incoherent`]) is max(b̂, 0). With
//! [`EkfParams::incoherent`] off, b is fixed at 0 (its row and column of P
//! are 0): the filter is the 2-state filter of the field alone.
//!
//! **Prediction** after a DM command change Δu [m] through the Jacobian G
//! [√power/m] (rows = elements): x_j ← x_j + (G Δu)_j, P_j ← P_j + Q_j with
//! Q_j = Σ_k σ_k² [Re g_jk, Im g_jk]ᵀ[Re g_jk, Im g_jk] (the real 2 × 2 form
//! of σ_u² G_j G_jᴴ for independent real actuator errors δu_k of variance
//! σ_k² = σ_u² + (f Δu_k)², [`EkfParams::actuator_sigma_m`] and
//! [`EkfParams::actuator_gain_fraction`]) plus the drift σ_drift²/2 on each of
//! Re x and Im x ([`EkfParams::drift_var`]) and the incoherent drift on b.
//!
//! **Update** after every reading of one DM state, probed with modelled
//! response r_j = (G p)_j [√power] or unprobed (r = 0): y_j = |x_j + r_j|² +
//! b_j + n_j, n_j of variance R_j [power²] (the reading's own, as the
//! photodiode publishes it, plus (γ |r_j|²)² for the probe's modelled
//! intensity error γ = [`EkfParams::probe_intensity_error`]). Linearised at
//! the prediction, H_j = [2 Re(x_j + r_j), 2 Im(x_j + r_j), 1]
//! ([`measurement_jacobian`]); gain K = P Hᵀ / S with S = H P Hᵀ + R, and the
//! Joseph form P ← (I − K H) P (I − K H)ᵀ + K R Kᵀ, which keeps P symmetric
//! positive semi-definite in rounding. By default the second-order terms of
//! the quadratic measurement are kept ([`EkfParams::second_order`]): the
//! predicted reading adds tr P_x (E|x + r|² = |x̂ + r|² + tr P_x) and R adds
//! 2 tr(P_x²), so that a broad prior (x̂ = 0 with E|x|² = the measured
//! intensity) is not overconfident in its first readings. A pair of
//! readings ±p can also be taken as one linear measurement of their
//! difference ([`EkfEstimator::update_pair_difference`]): z = (I₊ − I₋)/4 =
//! Re(x conj r) with H = [Re r, Im r, 0], the measurement pairwise probing
//! solves.
//!
//! **For a daemon.** Everything is one reading at a time: [`EkfEstimator::predict`]
//! with the Jacobian and the applied command change, [`EkfEstimator::update_reading`]
//! with the probe's modelled response, the values and their variances (and the
//! reading's flags), [`EkfEstimator::current`] for the estimate with each
//! element's covariance; [`probe_amplitude`] for the next probe.
//!
//! **Safety.** A reading with a non-finite value or variance, a
//! non-positive variance, the wrong length, or flagged unusable
//! ([`ReadingFlags`]: saturated, incomplete) is refused whole with an
//! [`EkfError`] and changes nothing. Per element, an update whose
//! normalised innovation squared ν²/S exceeds [`EkfParams::nis_limit`]
//! (default [`NIS_LIMIT_1E6`], the χ²₁ quantile of a 1e-6 tail), or whose S
//! or updated P is non-finite or not positive definite, is not applied: the
//! element is reset to its prior ([`Prior`], set with
//! [`EkfEstimator::set_priors`]) and reported in the [`UpdateSummary`] (and
//! counted in [`EkfEstimator::resets`]) — never silently.

use crate::estimator::{Estimate, Estimator, EstimatorError, Measurement, Quality, Sign, Step};
use efc_optics::{C64, ParamError};
use nalgebra::{DMatrix, Matrix2, Matrix3, RowVector3, SMatrix, SVector, Vector3};
use serde::{Deserialize, Serialize};

/// The χ²₁ quantile with an upper tail of 1e-6 (z = 4.8916, z² = 23.928):
/// the default divergence limit on one reading's normalised innovation
/// squared [dimensionless].
pub const NIS_LIMIT_1E6: f64 = 23.928;

/// Settings of the EKF (all per element, per prediction step).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EkfParams {
    /// RMS error σ_u of each actuator's applied height in a step [m].
    pub actuator_sigma_m: f64,
    /// RMS gain error f of each actuator's height change [fraction]: a step
    /// Δu_k adds (f Δu_k)² [m²] to σ_u² (the DM's gain uncertainty).
    pub actuator_gain_fraction: f64,
    /// Variance of each element's field drift per step, σ_drift² =
    /// E|δx|² [power units], split evenly over Re x and Im x.
    pub drift_var: f64,
    /// Variance of the incoherent intensity's drift per step [power units²].
    pub incoherent_drift_var: f64,
    /// Relative RMS error γ of a probe's modelled intensity |r|²
    /// [fraction]: (γ |r|²)² [power²] is added to a probed reading's
    /// variance (a raw-intensity update does not cancel |r|² as a pair
    /// difference does), and (γ z/2)² to a pair difference z's.
    pub probe_intensity_error: f64,
    /// Estimate the incoherent intensity b (false: b fixed at 0).
    pub incoherent: bool,
    /// Add the second-order terms of the quadratic measurement (the
    /// Gaussian second-order filter): the predicted reading is
    /// |x̂ + r|² + b̂ + tr P_x and its variance gains 2 tr(P_x²), the exact
    /// mean and the missing variance of |x + r|² for a Gaussian x; false
    /// gives the plain first-order EKF. Matters while the field's
    /// uncertainty is comparable to |x̂ + r|² (the first readings).
    pub second_order: bool,
    /// Divergence limit on one reading's ν²/S [dimensionless].
    pub nis_limit: f64,
}

impl Default for EkfParams {
    /// 1 pm actuator noise, 5 % gain uncertainty (the `[plant]`'s
    /// actuator_gain_rms), no drift, a 5 % probe-intensity error (the
    /// shipped `[plant]`'s is 1.9 % rms, RESULTS.md), b estimated, the
    /// second-order terms, the 1e-6 NIS tail.
    fn default() -> Self {
        EkfParams {
            actuator_sigma_m: 1e-12,
            actuator_gain_fraction: 0.05,
            drift_var: 0.0,
            incoherent_drift_var: 0.0,
            probe_intensity_error: 0.05,
            incoherent: true,
            second_order: true,
            nis_limit: NIS_LIMIT_1E6,
        }
    }
}

impl EkfParams {
    /// Check the values (each error names its key).
    pub fn validate(&self) -> Result<(), ParamError> {
        let non_negative = |key: &str, v: f64| {
            if v.is_finite() && v >= 0.0 {
                Ok(())
            } else {
                Err(ParamError::new(
                    key,
                    format!("must be finite and ≥ 0, got {v}"),
                ))
            }
        };
        non_negative("actuator_sigma_m", self.actuator_sigma_m)?;
        non_negative("actuator_gain_fraction", self.actuator_gain_fraction)?;
        non_negative("drift_var", self.drift_var)?;
        non_negative("incoherent_drift_var", self.incoherent_drift_var)?;
        non_negative("probe_intensity_error", self.probe_intensity_error)?;
        if !(self.nis_limit.is_finite() && self.nis_limit > 0.0) {
            return Err(ParamError::new(
                "nis_limit",
                format!("must be a positive number, got {}", self.nis_limit),
            ));
        }
        Ok(())
    }
}

/// An element's prior: what the filter starts from and returns to on a reset.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Prior {
    /// Mean [Re x, Im x, b] [√power, √power, power].
    pub mean: Vector3<f64>,
    /// Covariance [power units on the field block, power² on b, power^1.5 across].
    pub cov: Matrix3<f64>,
}

impl Prior {
    /// Field of mean `x` with E|x − mean|² = `field_var` [power] (half on Re,
    /// half on Im), and b of mean `b` [power] and variance `b_var` [power²],
    /// uncorrelated.
    pub fn new(x: C64, field_var: f64, b: f64, b_var: f64) -> Self {
        Prior {
            mean: Vector3::new(x.re, x.im, b),
            cov: Matrix3::from_diagonal(&Vector3::new(field_var / 2.0, field_var / 2.0, b_var)),
        }
    }

    /// The prior of an element whose unprobed intensity `intensity` [power]
    /// was measured: a field of mean 0 and E|x|² = the intensity (at least
    /// `floor` [power]), b of mean 0 and standard deviation
    /// `b_fraction` × that intensity.
    pub fn from_intensity(intensity: f64, floor: f64, b_fraction: f64) -> Self {
        let i = if intensity.is_finite() {
            intensity.max(floor)
        } else {
            floor
        };
        Prior::new(C64::new(0.0, 0.0), i, 0.0, (b_fraction * i).powi(2))
    }
}

/// Why a reading is not to be used, as its producer flags it.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct ReadingFlags {
    /// The detector saturated during the reading.
    pub saturated: bool,
    /// The reading is incomplete (fewer samples than requested, a DM change
    /// inside it).
    pub incomplete: bool,
}

/// Errors of the EKF. A refused reading or prediction changes nothing.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum EkfError {
    /// An input has the wrong number of entries.
    #[error("{what} has {got} entries, expected {expected}")]
    Length {
        /// Which input (`values`, `variances`, `probe response`, `du`, …).
        what: &'static str,
        /// Expected.
        expected: usize,
        /// Given.
        got: usize,
    },
    /// An input entry is not finite.
    #[error("{what}[{index}] is not finite")]
    NonFinite {
        /// Which input.
        what: &'static str,
        /// Index of the entry.
        index: usize,
    },
    /// A reading's variance is not positive.
    #[error("variances[{index}] = {value} is not positive")]
    Variance {
        /// Index of the element.
        index: usize,
        /// The variance given [power²].
        value: f64,
    },
    /// The reading was flagged unusable by its producer.
    #[error("reading refused: flagged {0}")]
    Flagged(&'static str),
    /// A prior is not finite or its covariance not positive definite.
    #[error("prior of element {0} is not finite or its covariance not positive definite")]
    Prior(usize),
    /// A parameter is invalid.
    #[error("invalid EKF parameter {0}")]
    Param(#[from] ParamError),
}

/// What one reading's update did.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct UpdateSummary {
    /// Elements updated.
    pub updated: usize,
    /// Elements found diverging and reset to their prior (indices).
    pub reset: Vec<usize>,
    /// Largest normalised innovation squared ν²/S over the updated
    /// elements [dimensionless] (0 when none).
    pub max_nis: f64,
}

/// The measurement function y = |x + r|² + b [power] at state s =
/// [Re x, Im x, b] and probe response r [√power].
pub fn measurement(s: &Vector3<f64>, r: C64) -> f64 {
    (C64::new(s[0], s[1]) + r).norm_sqr() + s[2]
}

/// The Jacobian of [`measurement`] with respect to s:
/// [2 Re(x + r), 2 Im(x + r), 1] [√power, √power, 1].
pub fn measurement_jacobian(s: &Vector3<f64>, r: C64) -> RowVector3<f64> {
    let v = C64::new(s[0], s[1]) + r;
    RowVector3::new(2.0 * v.re, 2.0 * v.im, 1.0)
}

/// The probe amplitude [the unit of the response's denominator, m for a
/// response per metre] from the filter's covariances `cov` and the probe's
/// modelled response per unit amplitude `unit` [√power per unit]: the
/// amplitude a at which the probe's modelled intensity, summed over the
/// elements, equals Σ_j max(`ratio` · E|x_j − x̂_j|², σ_j) — the field's
/// uncertainty tr P_x,j [power] times `ratio`, but not below the reading's
/// noise σ_j = `noise_sd[j]` [power], so that the probe's intensity change
/// stands above the noise:
/// a² Σ_j |ρ_j|² = Σ_j max(ratio · tr P_x,j, σ_j).
/// Empty, zero or non-finite inputs give `f64::NAN` (the caller clamps).
pub fn probe_amplitude(cov: &[Matrix3<f64>], unit: &[C64], noise_sd: &[f64], ratio: f64) -> f64 {
    let target: f64 = cov
        .iter()
        .zip(noise_sd)
        .map(|(p, s)| (ratio * (p[(0, 0)] + p[(1, 1)])).max(*s))
        .sum();
    let unit_int: f64 = unit.iter().map(|r| r.norm_sqr()).sum();
    let a = (target / unit_int).sqrt();
    if a.is_finite() && a > 0.0 {
        a
    } else {
        f64::NAN
    }
}

/// The probe amplitude of fibxels read at once (several fibers, or a
/// spectrometer's wavelengths: one DM state serves them all): each
/// element's own [`probe_amplitude`] (its covariance, response, noise),
/// and the smallest of them, so that no element is probed beyond its
/// ratio — the rule of pairwise probing's fiber plan
/// (`LoopModel::probe_plan`). One element: [`probe_amplitude`] itself, to
/// the bit. NaN when no element's is defined (the caller clamps).
pub fn fiber_probe_amplitude(
    cov: &[Matrix3<f64>],
    unit: &[C64],
    noise_sd: &[f64],
    ratio: f64,
) -> f64 {
    (0..cov.len().min(unit.len()).min(noise_sd.len()))
        .map(|j| probe_amplitude(&cov[j..=j], &unit[j..=j], &noise_sd[j..=j], ratio))
        .filter(|a| !a.is_nan())
        .fold(f64::NAN, f64::min)
}

/// The variance [power²] of a reading `value` [power] that no detector
/// model describes (a noiseless plant): a nominal 1e-6 relative error plus
/// 1e-15 of the normalisation `norm` [power] (P0 of a fibxel, the PSF peak
/// of a pixel). The in-process loop and the estimator daemon use the same,
/// so that they agree to the bit.
pub fn nominal_variance(value: f64, norm: f64) -> f64 {
    (1e-6 * value.abs() + 1e-15 * norm).powi(2)
}

/// The priors of a loop's filter from its unprobed readings `i0` [power]:
/// [`Prior::from_intensity`] with a field of at least 1e-14 of `norm`
/// [power] (below any floor of the bench) and, when `params` estimate it,
/// b within 10 % of the intensity.
pub fn loop_priors(params: &EkfParams, i0: &[f64], norm: f64) -> Vec<Prior> {
    loop_priors_each(params, i0, &vec![norm; i0.len()])
}

/// [`loop_priors`] of elements in different power units: element j's
/// floor is 1e-14 of its own normalisation `norms[j]` [power] (a
/// spectrometer's channels, each in its wavelength's P0). With one
/// normalisation for all, [`loop_priors`] itself.
pub fn loop_priors_each(params: &EkfParams, i0: &[f64], norms: &[f64]) -> Vec<Prior> {
    let b_fraction = if params.incoherent { 0.1 } else { 0.0 };
    i0.iter()
        .zip(norms)
        .map(|(&i, &norm)| Prior::from_intensity(i, 1e-14 * norm, b_fraction))
        .collect()
}

/// The EKF over n elements (see the module doc).
#[derive(Clone, Debug)]
pub struct EkfEstimator {
    params: EkfParams,
    mean: Vec<Vector3<f64>>,
    cov: Vec<Matrix3<f64>>,
    prior: Vec<Prior>,
    resets: usize,
    // The `Estimator` adaptor: this iteration's probe responses, the next
    // pair, the variance of trait readings, the last unprobed reading.
    responses: Vec<Vec<C64>>,
    pair: usize,
    trait_variance: Option<Vec<f64>>,
    unprobed: Option<Vec<f64>>,
    trait_reset: Vec<usize>,
}

/// Whether `m`, or its field block when b is fixed, is finite and positive definite.
fn positive_definite(m: &Matrix3<f64>, incoherent: bool) -> bool {
    if !m.iter().all(|v| v.is_finite()) {
        return false;
    }
    if incoherent {
        m.cholesky().is_some()
    } else {
        Matrix2::new(m[(0, 0)], m[(0, 1)], m[(1, 0)], m[(1, 1)])
            .cholesky()
            .is_some()
    }
}

/// One scalar update in the Joseph form of a state `mean` with covariance
/// `p`: measurement row `h`, innovation `nu` [power], variance `r`
/// [power²]. `None` (the caller resets the element) when S = h P hᵀ + r is
/// not a positive finite number, the NIS ν²/S exceeds `nis_limit`, or the
/// updated mean is not finite or its covariance fails `valid`; else the
/// updated (mean, covariance, NIS). Shared by the one- and the
/// two-polarization filters ([`crate::ekf_pol`]).
pub(crate) fn joseph_update<const N: usize>(
    mean: &SVector<f64, N>,
    p: &SMatrix<f64, N, N>,
    h: &SMatrix<f64, 1, N>,
    nu: f64,
    r: f64,
    nis_limit: f64,
    valid: impl Fn(&SMatrix<f64, N, N>) -> bool,
) -> Option<(SVector<f64, N>, SMatrix<f64, N, N>, f64)> {
    let ph = p * h.transpose();
    let s = (h * ph)[0] + r;
    let nis = nu * nu / s;
    if !(s.is_finite() && s > 0.0 && nis.is_finite() && nis <= nis_limit) {
        return None;
    }
    let k = ph / s;
    let ikh = SMatrix::<f64, N, N>::identity() - k * h;
    let joseph = ikh * p * ikh.transpose() + k * k.transpose() * r;
    let joseph = (joseph + joseph.transpose()) * 0.5;
    let updated = mean + k * nu;
    if !(updated.iter().all(|v| v.is_finite()) && valid(&joseph)) {
        return None;
    }
    Some((updated, joseph, nis))
}

/// Check a prior (mean, covariance): with b (the last state) not estimated
/// (`incoherent` false) its mean, row and column are set to 0; then the mean
/// must be finite and the covariance symmetric (to 1e-12 of its largest
/// entry) and `valid` (positive definite).
pub(crate) fn check_prior<const N: usize>(
    mean: &mut SVector<f64, N>,
    cov: &mut SMatrix<f64, N, N>,
    incoherent: bool,
    valid: impl Fn(&SMatrix<f64, N, N>) -> bool,
) -> bool {
    if !incoherent {
        mean[N - 1] = 0.0;
        for i in 0..N {
            cov[(N - 1, i)] = 0.0;
            cov[(i, N - 1)] = 0.0;
        }
    }
    let sym = (*cov - cov.transpose()).amax() <= 1e-12 * cov.amax();
    mean.iter().all(|v| v.is_finite()) && sym && valid(cov)
}

pub(crate) fn check_len(what: &'static str, got: usize, expected: usize) -> Result<(), EkfError> {
    if got == expected {
        Ok(())
    } else {
        Err(EkfError::Length {
            what,
            expected,
            got,
        })
    }
}

pub(crate) fn check_finite(
    what: &'static str,
    v: impl Iterator<Item = f64>,
) -> Result<(), EkfError> {
    let mut v = v;
    match v.position(|x| !x.is_finite()) {
        Some(index) => Err(EkfError::NonFinite { what, index }),
        None => Ok(()),
    }
}

/// Whether a running filter with settings `old` may take `new`: valid, and
/// the same [`EkfParams::incoherent`] (the covariances' shape). Shared by
/// the one- and the two-polarization filters.
pub(crate) fn check_new_params(old: &EkfParams, new: &EkfParams) -> Result<(), EkfError> {
    new.validate()?;
    if new.incoherent != old.incoherent {
        return Err(ParamError::new(
            "incoherent",
            "cannot change while the filter runs (its covariances' shape)",
        )
        .into());
    }
    Ok(())
}

/// A drift's E|δx|² per element: finite and ≥ 0.
pub(crate) fn check_drift(q: &[f64]) -> Result<(), EkfError> {
    check_finite("drift", q.iter().copied())?;
    match q.iter().position(|v| *v < 0.0) {
        Some(index) => Err(EkfError::Param(ParamError::new(
            "drift",
            format!("E|δx|² of element {index} is {}: must be ≥ 0", q[index]),
        ))),
        None => Ok(()),
    }
}

pub(crate) fn check_flags(flags: ReadingFlags) -> Result<(), EkfError> {
    if flags.saturated {
        return Err(EkfError::Flagged("saturated"));
    }
    if flags.incomplete {
        return Err(EkfError::Flagged("incomplete"));
    }
    Ok(())
}

impl EkfEstimator {
    /// A filter with one prior per element, starting at the priors.
    pub fn new(params: EkfParams, priors: Vec<Prior>) -> Result<Self, EkfError> {
        params.validate()?;
        let mut f = EkfEstimator {
            params,
            mean: Vec::new(),
            cov: Vec::new(),
            prior: Vec::new(),
            resets: 0,
            responses: Vec::new(),
            pair: 0,
            trait_variance: None,
            unprobed: None,
            trait_reset: Vec::new(),
        };
        f.prior = f.checked_priors(priors, None)?;
        f.mean = f.prior.iter().map(|p| p.mean).collect();
        f.cov = f.prior.iter().map(|p| p.cov).collect();
        Ok(f)
    }

    fn checked_priors(&self, priors: Vec<Prior>, n: Option<usize>) -> Result<Vec<Prior>, EkfError> {
        if let Some(n) = n {
            check_len("priors", priors.len(), n)?;
        }
        priors
            .into_iter()
            .enumerate()
            .map(|(j, mut p)| {
                let inc = self.params.incoherent;
                if check_prior(&mut p.mean, &mut p.cov, inc, |m| positive_definite(m, inc)) {
                    Ok(p)
                } else {
                    Err(EkfError::Prior(j))
                }
            })
            .collect()
    }

    /// Number of elements.
    pub fn len(&self) -> usize {
        self.mean.len()
    }

    /// Whether the filter has no elements.
    pub fn is_empty(&self) -> bool {
        self.mean.is_empty()
    }

    /// The settings.
    pub fn params(&self) -> &EkfParams {
        &self.params
    }

    /// Replace the settings (the state, covariances and priors are kept):
    /// e.g. a maintenance phase's process noise. Refused (nothing changes)
    /// if `params` fail [`EkfParams::validate`] or change
    /// [`EkfParams::incoherent`] (the covariances' shape).
    pub fn set_params(&mut self, params: EkfParams) -> Result<(), EkfError> {
        check_new_params(&self.params, &params)?;
        self.params = params;
        Ok(())
    }

    /// Replace the priors that a reset returns to (the state is kept).
    pub fn set_priors(&mut self, priors: Vec<Prior>) -> Result<(), EkfError> {
        self.prior = self.checked_priors(priors, Some(self.len()))?;
        Ok(())
    }

    /// Replace the priors with those of a later unprobed reading
    /// (`priors`, [`loop_priors`]), b's widened to a standard deviation of
    /// the whole intensity the prior's field carries (P₀₀ + P₁₁ = the
    /// reading) when b is estimated. The control digs the light the DM
    /// modulates and leaves the light it does not (the vortex's leakage,
    /// the other polarization), so once the null is dug that light can be
    /// most of a reading: an element reset then must not believe b within
    /// a tenth of the dug intensity, or no reading of that light could pass
    /// the divergence test again and every retry would reset it anew. The
    /// first prior ([`EkfEstimator::new`], before any control) keeps
    /// [`loop_priors`]' tenth. The state is kept.
    pub fn refresh_priors(&mut self, mut priors: Vec<Prior>) -> Result<(), EkfError> {
        if self.params.incoherent {
            for p in &mut priors {
                let i = p.cov[(0, 0)] + p.cov[(1, 1)];
                p.cov[(2, 2)] = p.cov[(2, 2)].max(i * i);
            }
        }
        self.set_priors(priors)
    }

    /// Reset every element to its prior.
    pub fn reset_all(&mut self) {
        for j in 0..self.len() {
            self.reset(j);
        }
    }

    fn reset(&mut self, j: usize) {
        self.mean[j] = self.prior[j].mean;
        self.cov[j] = self.prior[j].cov;
        self.resets += 1;
    }

    /// Resets since the filter was made (divergences and [`Self::reset_all`]).
    pub fn resets(&self) -> usize {
        self.resets
    }

    /// The state [Re x, Im x, b] of element `j`.
    pub fn state(&self, j: usize) -> Vector3<f64> {
        self.mean[j]
    }

    /// The covariances P_j of every element.
    pub fn covariances(&self) -> &[Matrix3<f64>] {
        &self.cov
    }

    /// The estimated fields x̂ [√power].
    pub fn field(&self) -> Vec<C64> {
        self.mean.iter().map(|s| C64::new(s[0], s[1])).collect()
    }

    /// The estimated incoherent intensities max(b̂, 0) [power].
    pub fn incoherent(&self) -> Vec<f64> {
        self.mean.iter().map(|s| s[2].max(0.0)).collect()
    }

    /// Prediction after the DM command change `du` [m] through the
    /// Jacobian `g` [√power/m] (n × m, `du` of length m). Refused (nothing
    /// changes) on a wrong size or a non-finite entry.
    pub fn predict(&mut self, g: &DMatrix<C64>, du: &[f64]) -> Result<(), EkfError> {
        check_len("jacobian rows", g.nrows(), self.len())?;
        check_len("du", du.len(), g.ncols())?;
        check_finite("du", du.iter().copied())?;
        check_finite("jacobian", g.iter().flat_map(|v| [v.re, v.im]))?;
        let var: Vec<f64> = du
            .iter()
            .map(|d| {
                self.params.actuator_sigma_m.powi(2)
                    + (self.params.actuator_gain_fraction * d).powi(2)
            })
            .collect();
        let mut dx = Vec::with_capacity(self.len());
        let mut q = Vec::with_capacity(self.len());
        for j in 0..self.len() {
            let mut d = C64::new(0.0, 0.0);
            let mut qj = Matrix2::zeros();
            for (k, (&u, &v)) in du.iter().zip(&var).enumerate() {
                let gk = g[(j, k)];
                d += gk * u;
                qj[(0, 0)] += v * gk.re * gk.re;
                qj[(0, 1)] += v * gk.re * gk.im;
                qj[(1, 1)] += v * gk.im * gk.im;
            }
            qj[(1, 0)] = qj[(0, 1)];
            dx.push(d);
            q.push(qj);
        }
        self.predict_delta(&dx, &q)
    }

    /// Prediction with the field change `dx` [√power] and its 2 × 2 real
    /// process covariance `q` per element [power] (of [Re δx, Im δx]); the
    /// drift terms of the settings are added. Refused on a wrong length or
    /// a non-finite entry.
    pub fn predict_delta(&mut self, dx: &[C64], q: &[Matrix2<f64>]) -> Result<(), EkfError> {
        check_len("dx", dx.len(), self.len())?;
        check_len("q", q.len(), self.len())?;
        check_finite("dx", dx.iter().flat_map(|v| [v.re, v.im]))?;
        check_finite(
            "q",
            q.iter().flat_map(|m| m.iter().copied().collect::<Vec<_>>()),
        )?;
        let d = self.params.drift_var / 2.0;
        let db = if self.params.incoherent {
            self.params.incoherent_drift_var
        } else {
            0.0
        };
        for j in 0..self.len() {
            self.mean[j][0] += dx[j].re;
            self.mean[j][1] += dx[j].im;
            let mut p = self.cov[j];
            for a in 0..2 {
                for b in 0..2 {
                    p[(a, b)] += q[j][(a, b)];
                }
            }
            p[(0, 0)] += d;
            p[(1, 1)] += d;
            p[(2, 2)] += db;
            self.cov[j] = p;
        }
        Ok(())
    }

    /// A drift of each element's field since the last prediction: `q[j]`
    /// = E|δx|² [power], half on Re and half on Im ([`Self::predict_delta`]
    /// with no mean change). Refused on a wrong length or a value that is
    /// not finite and ≥ 0.
    pub fn add_drift(&mut self, q: &[f64]) -> Result<(), EkfError> {
        check_len("drift", q.len(), self.len())?;
        check_drift(q)?;
        for (p, &v) in self.cov.iter_mut().zip(q) {
            p[(0, 0)] += v / 2.0;
            p[(1, 1)] += v / 2.0;
        }
        Ok(())
    }

    fn check_reading(
        &self,
        probe: Option<&[C64]>,
        values: &[f64],
        variances: &[f64],
        flags: ReadingFlags,
    ) -> Result<(), EkfError> {
        check_flags(flags)?;
        check_len("values", values.len(), self.len())?;
        check_len("variances", variances.len(), self.len())?;
        check_finite("values", values.iter().copied())?;
        check_finite("variances", variances.iter().copied())?;
        if let Some(index) = variances.iter().position(|v| *v <= 0.0) {
            return Err(EkfError::Variance {
                index,
                value: variances[index],
            });
        }
        if let Some(r) = probe {
            check_len("probe response", r.len(), self.len())?;
            check_finite("probe response", r.iter().flat_map(|v| [v.re, v.im]))?;
        }
        Ok(())
    }

    /// One scalar update of element `j`: measurement row `h`, innovation
    /// `nu`, variance `r`. Returns the NIS, or None when the element was
    /// found diverging and reset.
    fn scalar_update(&mut self, j: usize, h: RowVector3<f64>, nu: f64, r: f64) -> Option<f64> {
        let inc = self.params.incoherent;
        let limit = self.params.nis_limit;
        match joseph_update(&self.mean[j], &self.cov[j], &h, nu, r, limit, |m| {
            positive_definite(m, inc)
        }) {
            Some((mean, cov, nis)) => {
                self.mean[j] = mean;
                self.cov[j] = cov;
                Some(nis)
            }
            None => {
                self.reset(j);
                None
            }
        }
    }

    /// Update after one intensity reading `values` [power] of one DM state,
    /// probed with modelled response `probe` (r_j [√power]; None =
    /// unprobed), each value with its variance `variances` [power²]. A bad
    /// or flagged reading is refused whole (nothing changes); diverging
    /// elements are reset and listed in the summary.
    pub fn update_reading(
        &mut self,
        probe: Option<&[C64]>,
        values: &[f64],
        variances: &[f64],
        flags: ReadingFlags,
    ) -> Result<UpdateSummary, EkfError> {
        self.update_reading_except(probe, values, variances, flags, &[])
    }

    /// [`Self::update_reading`] leaving out the elements `skip` marks
    /// (`skip[j]` true: element j's value is not used, its state and
    /// covariance are kept — a spectrometer channel that saturated while
    /// the others did not). An empty or short `skip` leaves out nothing
    /// beyond its length.
    pub fn update_reading_except(
        &mut self,
        probe: Option<&[C64]>,
        values: &[f64],
        variances: &[f64],
        flags: ReadingFlags,
        skip: &[bool],
    ) -> Result<UpdateSummary, EkfError> {
        self.check_reading(probe, values, variances, flags)?;
        let mut sum = UpdateSummary::default();
        for j in 0..self.len() {
            if skip.get(j).copied().unwrap_or(false) {
                continue;
            }
            let r = probe.map_or(C64::new(0.0, 0.0), |p| p[j]);
            let s = self.mean[j];
            let mut h = measurement_jacobian(&s, r);
            if !self.params.incoherent {
                h[2] = 0.0;
            }
            let mut nu = values[j] - measurement(&s, r);
            let mut var = variances[j] + (self.params.probe_intensity_error * r.norm_sqr()).powi(2);
            if self.params.second_order {
                let p = &self.cov[j];
                nu -= p[(0, 0)] + p[(1, 1)];
                var += 2.0 * (p[(0, 0)].powi(2) + 2.0 * p[(0, 1)] * p[(1, 0)] + p[(1, 1)].powi(2));
            }
            self.record(&mut sum, j, h, nu, var);
        }
        Ok(sum)
    }

    fn record(&mut self, sum: &mut UpdateSummary, j: usize, h: RowVector3<f64>, nu: f64, var: f64) {
        match self.scalar_update(j, h, nu, var) {
            Some(nis) => {
                sum.updated += 1;
                sum.max_nis = sum.max_nis.max(nis);
            }
            None => sum.reset.push(j),
        }
    }

    /// Update after a pair of readings of probe ±`probe` (r [√power]),
    /// `plus` = (I₊ [power], its variances R₊ [power²]) and `minus` = (I₋,
    /// R₋), taken as one
    /// linear measurement z = (I₊ − I₋)/4 = Re(x conj r) of variance
    /// (R₊ + R₋)/16 + (γ z / 2)² (a relative error γ of |r|² is one of γ/2
    /// on r and on z), H = [Re r, Im r, 0] (b and |r|² cancel). The checks and
    /// the divergence rule are those of [`Self::update_reading`]. With a
    /// diffuse prior, b fixed at 0, γ = 0 and one variance for every pair,
    /// the filter is recursive least squares and its estimate pairwise
    /// probing's (to 2e-14 with 2 pairs and P₀ = 1e12 |x|²; tests/ekf.rs).
    pub fn update_pair_difference(
        &mut self,
        probe: &[C64],
        plus: (&[f64], &[f64]),
        minus: (&[f64], &[f64]),
        flags: ReadingFlags,
    ) -> Result<UpdateSummary, EkfError> {
        self.update_pair_difference_except(probe, plus, minus, flags, &[])
    }

    /// [`Self::update_pair_difference`] leaving out the elements `skip`
    /// marks, as [`Self::update_reading_except`] does.
    pub fn update_pair_difference_except(
        &mut self,
        probe: &[C64],
        plus: (&[f64], &[f64]),
        minus: (&[f64], &[f64]),
        flags: ReadingFlags,
        skip: &[bool],
    ) -> Result<UpdateSummary, EkfError> {
        self.check_reading(Some(probe), plus.0, plus.1, flags)?;
        self.check_reading(Some(probe), minus.0, minus.1, flags)?;
        let mut sum = UpdateSummary::default();
        for (j, r) in probe.iter().enumerate() {
            if skip.get(j).copied().unwrap_or(false) {
                continue;
            }
            let h = RowVector3::new(r.re, r.im, 0.0);
            let z = (plus.0[j] - minus.0[j]) / 4.0;
            let nu = z - (h * self.mean[j])[0];
            let var = (plus.1[j] + minus.1[j]) / 16.0
                + (self.params.probe_intensity_error / 2.0 * z).powi(2);
            self.record(&mut sum, j, h, nu, var);
        }
        Ok(sum)
    }

    /// The estimate with each element's covariance and incoherent
    /// intensity; `quality.condition` is the condition number of the field
    /// block of P_j, `quality.residual` 0.
    pub fn current(&self) -> Estimate {
        let quality = self
            .cov
            .iter()
            .map(|p| {
                let e = Matrix2::new(p[(0, 0)], p[(0, 1)], p[(1, 0)], p[(1, 1)])
                    .symmetric_eigenvalues();
                let (lo, hi) = (e.min(), e.max());
                Quality {
                    condition: if lo > 0.0 { hi / lo } else { f64::INFINITY },
                    residual: 0.0,
                }
            })
            .collect();
        Estimate {
            field: self.field(),
            quality,
            unprobed: self.unprobed.clone(),
            covariance: Some(self.cov.clone()),
            incoherent: Some(self.incoherent()),
        }
    }

    /// The elements reset on divergence by the [`Estimator`] adaptor's
    /// updates since its last [`Estimator::begin`] (in order, repeated if
    /// reset twice); the direct API reports them in each [`UpdateSummary`].
    pub fn resets_since_begin(&self) -> &[usize] {
        &self.trait_reset
    }

    /// The variance [power²] of each element's reading used by the
    /// [`Estimator`] adaptor, whose measurements carry none.
    pub fn set_reading_variance(&mut self, variances: Vec<f64>) -> Result<(), EkfError> {
        check_len("variances", variances.len(), self.len())?;
        check_finite("variances", variances.iter().copied())?;
        if let Some(index) = variances.iter().position(|v| *v <= 0.0) {
            return Err(EkfError::Variance {
                index,
                value: variances[index],
            });
        }
        self.trait_variance = Some(variances);
        Ok(())
    }
}

fn to_estimator_error(e: EkfError) -> EstimatorError {
    match e {
        EkfError::Length { expected, got, .. } => EstimatorError::Length { expected, got },
        EkfError::NonFinite { index, .. } => EstimatorError::NonFinite { index },
        other => EstimatorError::Unexpected(other.to_string()),
    }
}

/// The EKF as an [`Estimator`]: [`Estimator::begin`] takes the iteration's
/// probe responses (its state carries over; predictions are the caller's,
/// [`EkfEstimator::predict`]), [`Estimator::schedule`] asks for the
/// unprobed state and one pair ±p_k, k cycling over the pairs from one
/// iteration to the next, and every intensity is a raw-intensity update
/// with the variance of [`EkfEstimator::set_reading_variance`]; elements
/// reset on divergence are listed by [`EkfEstimator::resets_since_begin`]
/// (and counted by [`EkfEstimator::resets`]). The estimate is always
/// available.
impl Estimator for EkfEstimator {
    fn begin(&mut self, responses: Vec<Vec<C64>>) {
        if !self.responses.is_empty() {
            self.pair = (self.pair + 1) % self.responses.len().max(1);
        }
        self.pair %= responses.len().max(1);
        self.responses = responses;
        self.unprobed = None;
        self.trait_reset.clear();
    }

    fn schedule(&self) -> Vec<Step> {
        let mut s = vec![Step::Unprobed];
        if !self.responses.is_empty() {
            for sign in [Sign::Plus, Sign::Minus] {
                s.push(Step::Probe { k: self.pair, sign });
            }
        }
        s
    }

    fn update(&mut self, m: &Measurement) -> Result<(), EstimatorError> {
        let Measurement::Intensity { step, values } = m else {
            return Err(EstimatorError::Unexpected("true field".into()));
        };
        let var = self
            .trait_variance
            .clone()
            .ok_or_else(|| EstimatorError::Unexpected("no reading variance set".into()))?;
        let probe: Option<Vec<C64>> = match *step {
            Step::Unprobed => None,
            Step::Probe { k, sign } => {
                let r = self.responses.get(k).ok_or_else(|| {
                    EstimatorError::Unexpected(format!(
                        "probe pair {k} of {}",
                        self.responses.len()
                    ))
                })?;
                let f = if sign == Sign::Plus { 1.0 } else { -1.0 };
                Some(r.iter().map(|v| v * f).collect())
            }
        };
        let sum = self
            .update_reading(probe.as_deref(), values, &var, ReadingFlags::default())
            .map_err(to_estimator_error)?;
        self.trait_reset.extend(sum.reset);
        if *step == Step::Unprobed {
            self.unprobed = Some(values.clone());
        }
        Ok(())
    }

    fn estimate(&self) -> Result<Estimate, EstimatorError> {
        Ok(self.current())
    }
}
