//! The extended Kalman filter of [`crate::ekf`] for two circular
//! polarizations: each element j has the state s_j = [Re x₊, Im x₊, Re x₋,
//! Im x₋, b] — the field x₊ of the main polarization (the vortex's charge
//! +l), the field x₋ of the other one (charge −l, the fraction η of the
//! light), and the incoherent intensity b — with its 5 × 5 covariance P_j.
//!
//! **Measurement** of a DM state probed with modelled responses r₊ = G₊p,
//! r₋ = G₋p [√power]: y = (1−η)|x₊ + r₊|² + η|x₋ + r₋|² + b + n, so H =
//! [2(1−η) Re v₊, 2(1−η) Im v₊, 2η Re v₋, 2η Im v₋, 1] with v± = x± + r±. The
//! second-order terms are those of a quadratic form sᵀAs with A =
//! diag(1−η, 1−η, η, η, 0): the predicted reading adds tr(A P) and its
//! variance 2 tr((A P)²). A pair difference z = (I₊ − I₋)/4 = (1−η) Re(x₊
//! conj r₊) + η Re(x₋ conj r₋) is linear: H = [(1−η) r₊, η r₋, 0] (real and
//! imaginary parts). The two fields are told apart by their different
//! responses to the probes ([`crate::probes::polarization_probes`]).
//!
//! **Prediction** after a command change Δu through G₊ and G₋: x± ← x± +
//! G± Δu, P ← P + Σ_k σ_k² g_k g_kᵀ with g_k = [Re G₊_jk, Im G₊_jk, Re
//! G₋_jk, Im G₋_jk, 0] (one actuator error moves both fields: their noise is
//! correlated), plus the drift σ_drift²/2 on each field component and the
//! incoherent drift on b — [`crate::ekf`]'s rules with the same
//! [`EkfParams`].
//!
//! **Safety** is [`crate::ekf`]'s: a bad or flagged reading is refused
//! whole; a diverging element (NIS above [`EkfParams::nis_limit`], a
//! non-positive S, a non-positive-definite P) is reset to its prior and
//! listed. The one-polarization filter [`crate::ekf::EkfEstimator`] is not
//! changed by this module: with η = 0 the loops use it, bit for bit.

use crate::ekf::{
    EkfError, EkfParams, ReadingFlags, UpdateSummary, check_drift, check_finite, check_flags,
    check_len, check_new_params, check_prior, joseph_update,
};
use crate::estimator::{Estimate, Quality};
use efc_optics::C64;
use nalgebra::{DMatrix, Matrix3, Matrix4, Matrix5, RowVector5, Vector5};

/// An element's prior in the two-polarization filter.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PolPrior {
    /// Mean [Re x₊, Im x₊, Re x₋, Im x₋, b] [√power ×4, power].
    pub mean: Vector5<f64>,
    /// Covariance [power on the field blocks, power² on b].
    pub cov: Matrix5<f64>,
}

impl PolPrior {
    /// Fields of mean 0 with E|x₊|² = `var_plus`, E|x₋|² = `var_minus`
    /// [power] (half on Re, half on Im), b of mean 0 and variance `b_var`
    /// [power²], uncorrelated.
    pub fn new(var_plus: f64, var_minus: f64, b_var: f64) -> Self {
        PolPrior {
            mean: Vector5::zeros(),
            cov: Matrix5::from_diagonal(&Vector5::new(
                var_plus / 2.0,
                var_plus / 2.0,
                var_minus / 2.0,
                var_minus / 2.0,
                b_var,
            )),
        }
    }

    /// The prior of an element whose unprobed intensity `intensity` I
    /// [power] was measured: both fields of mean 0 and E|x₊|² = E|x₋|² = I
    /// (at least `floor` [power]) — the two polarizations see the same
    /// aberrations, so before any control their fields are alike in size,
    /// and (1−η) E|x₊|² + η E|x₋|² = I is the measured intensity for any η;
    /// b of mean 0 and standard deviation `b_fraction` × I.
    pub fn from_intensity(intensity: f64, floor: f64, b_fraction: f64) -> Self {
        let i = if intensity.is_finite() {
            intensity.max(floor)
        } else {
            floor
        };
        PolPrior::new(i, i, (b_fraction * i).powi(2))
    }
}

/// The priors of a two-polarization loop filter from the unprobed readings
/// `i0` [power] (as [`crate::ekf::loop_priors`]: a field floor of 1e-14 of
/// `norm` [power], b within 10 % of the intensity when estimated).
pub fn pol_loop_priors(params: &EkfParams, i0: &[f64], norm: f64) -> Vec<PolPrior> {
    pol_loop_priors_each(params, i0, &vec![norm; i0.len()])
}

/// [`pol_loop_priors`] of elements in their own power units: element j's
/// field floor is 1e-14 of `norms[j]` [power] (a spectrometer's channels).
pub fn pol_loop_priors_each(params: &EkfParams, i0: &[f64], norms: &[f64]) -> Vec<PolPrior> {
    let b_fraction = if params.incoherent { 0.1 } else { 0.0 };
    i0.iter()
        .zip(norms)
        .map(|(&i, &norm)| PolPrior::from_intensity(i, 1e-14 * norm, b_fraction))
        .collect()
}

/// The measurement y = (1−η)|x₊ + r₊|² + η|x₋ + r₋|² + b [power].
pub fn pol_measurement(s: &Vector5<f64>, r: (C64, C64), eta: f64) -> f64 {
    (1.0 - eta) * (C64::new(s[0], s[1]) + r.0).norm_sqr()
        + eta * (C64::new(s[2], s[3]) + r.1).norm_sqr()
        + s[4]
}

/// The Jacobian of [`pol_measurement`] with respect to s.
pub fn pol_measurement_jacobian(s: &Vector5<f64>, r: (C64, C64), eta: f64) -> RowVector5<f64> {
    let p = C64::new(s[0], s[1]) + r.0;
    let m = C64::new(s[2], s[3]) + r.1;
    let (a, b) = (2.0 * (1.0 - eta), 2.0 * eta);
    RowVector5::new(a * p.re, a * p.im, b * m.re, b * m.im, 1.0)
}

/// The probe amplitude of [`crate::ekf::probe_amplitude`] for two
/// polarizations: a² Σ_j ((1−η)|ρ₊_j|² + η|ρ₋_j|²) = Σ_j max(ratio ·
/// tr(A P_j), σ_j), with ρ± the responses per unit amplitude `unit`
/// [√power per unit], `noise_sd` σ_j [power]; `f64::NAN` when undefined.
pub fn pol_probe_amplitude(
    cov: &[Matrix5<f64>],
    unit: (&[C64], &[C64]),
    noise_sd: &[f64],
    ratio: f64,
    eta: f64,
) -> f64 {
    let target: f64 = cov
        .iter()
        .zip(noise_sd)
        .map(|(p, s)| (ratio * weighted_trace(p, eta)).max(*s))
        .sum();
    let unit_int: f64 = unit
        .0
        .iter()
        .zip(unit.1)
        .map(|(p, m)| (1.0 - eta) * p.norm_sqr() + eta * m.norm_sqr())
        .sum();
    let a = (target / unit_int).sqrt();
    if a.is_finite() && a > 0.0 {
        a
    } else {
        f64::NAN
    }
}

/// [`pol_probe_amplitude`] of fibxels read at once (several fibers, a
/// spectrometer's wavelengths): each element's own, the smallest of them
/// (`crate::ekf::fiber_probe_amplitude`'s rule); one element:
/// [`pol_probe_amplitude`] itself, to the bit; NaN when none is defined.
pub fn fiber_pol_probe_amplitude(
    cov: &[Matrix5<f64>],
    unit: (&[C64], &[C64]),
    noise_sd: &[f64],
    ratio: f64,
    eta: f64,
) -> f64 {
    let n = cov
        .len()
        .min(unit.0.len())
        .min(unit.1.len())
        .min(noise_sd.len());
    (0..n)
        .map(|j| {
            let u = (&unit.0[j..=j], &unit.1[j..=j]);
            pol_probe_amplitude(&cov[j..=j], u, &noise_sd[j..=j], ratio, eta)
        })
        .filter(|a| !a.is_nan())
        .fold(f64::NAN, f64::min)
}

/// tr(A P) = (1−η)(P₀₀ + P₁₁) + η(P₂₂ + P₃₃): the expected intensity of the
/// field errors [power].
fn weighted_trace(p: &Matrix5<f64>, eta: f64) -> f64 {
    (1.0 - eta) * (p[(0, 0)] + p[(1, 1)]) + eta * (p[(2, 2)] + p[(3, 3)])
}

/// The two-polarization EKF over n elements (see the module doc).
#[derive(Clone, Debug)]
pub struct PolEkf {
    params: EkfParams,
    eta: f64,
    mean: Vec<Vector5<f64>>,
    cov: Vec<Matrix5<f64>>,
    prior: Vec<PolPrior>,
    resets: usize,
}

fn positive_definite(m: &Matrix5<f64>, incoherent: bool) -> bool {
    if !m.iter().all(|v| v.is_finite()) {
        return false;
    }
    if incoherent {
        m.cholesky().is_some()
    } else {
        m.fixed_view::<4, 4>(0, 0).into_owned().cholesky().is_some()
    }
}

impl PolEkf {
    /// A filter with settings `params` at fraction `eta` (0 < η ≤ 0.5) of
    /// the other polarization, one element per prior, each starting at its
    /// prior.
    pub fn new(params: EkfParams, eta: f64, priors: Vec<PolPrior>) -> Result<Self, EkfError> {
        params.validate()?;
        if !(eta.is_finite() && eta > 0.0 && eta < 1.0) {
            return Err(EkfError::Param(efc_optics::ParamError::new(
                "opposite_polarization",
                format!("the two-polarization filter needs 0 < η < 1, got {eta}"),
            )));
        }
        let mut f = PolEkf {
            params,
            eta,
            mean: Vec::new(),
            cov: Vec::new(),
            prior: Vec::new(),
            resets: 0,
        };
        f.prior = f.checked_priors(priors, None)?;
        f.mean = f.prior.iter().map(|p| p.mean).collect();
        f.cov = f.prior.iter().map(|p| p.cov).collect();
        Ok(f)
    }

    fn checked_priors(
        &self,
        priors: Vec<PolPrior>,
        n: Option<usize>,
    ) -> Result<Vec<PolPrior>, EkfError> {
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

    /// The fraction η of the other polarization.
    pub fn eta(&self) -> f64 {
        self.eta
    }

    /// Replace the priors that a reset returns to (the state is kept).
    pub fn set_priors(&mut self, priors: Vec<PolPrior>) -> Result<(), EkfError> {
        self.prior = self.checked_priors(priors, Some(self.len()))?;
        Ok(())
    }

    /// Replace the priors with those of a later unprobed reading
    /// (`priors`, [`pol_loop_priors`]), keeping for each element's x₋ the
    /// larger of its old and new prior variance: the dug intensity bounds
    /// x₊ but not x₋, which the control nulls only through the small
    /// weight η, so an element reset after the null is dug must not
    /// believe x₋ as small as the intensity (its probes could then never
    /// teach it the other field again). When b is estimated its standard
    /// deviation is widened to the whole intensity, as
    /// [`crate::ekf::EkfEstimator::refresh_priors`] does and for the same
    /// reason. The state is kept.
    pub fn refresh_priors(&mut self, priors: Vec<PolPrior>) -> Result<(), EkfError> {
        check_len("priors", priors.len(), self.len())?;
        let eta = self.eta;
        let incoherent = self.params.incoherent;
        let kept = (priors.into_iter().zip(&self.prior))
            .map(|(mut new, old)| {
                if incoherent {
                    let i = weighted_trace(&new.cov, eta);
                    new.cov[(4, 4)] = new.cov[(4, 4)].max(i * i);
                }
                for i in [2, 3] {
                    new.cov[(i, i)] = new.cov[(i, i)].max(old.cov[(i, i)]);
                }
                new
            })
            .collect();
        self.set_priors(kept)
    }

    fn reset(&mut self, j: usize) {
        self.mean[j] = self.prior[j].mean;
        self.cov[j] = self.prior[j].cov;
        self.resets += 1;
    }

    /// Replace the settings (the state, covariances and priors are kept),
    /// as [`crate::ekf::EkfEstimator::set_params`]: refused (nothing
    /// changes) if `params` fail validation or change `incoherent`.
    pub fn set_params(&mut self, params: EkfParams) -> Result<(), EkfError> {
        check_new_params(&self.params, &params)?;
        self.params = params;
        Ok(())
    }

    /// A drift of each element's fields since the last prediction:
    /// `q[j]` = E|δx|² [power], half on Re and half on Im of x₊ and of x₋
    /// alike (the two polarizations see the same aberrations). Refused on a
    /// wrong length or a value that is not finite and ≥ 0.
    pub fn add_drift(&mut self, q: &[f64]) -> Result<(), EkfError> {
        check_len("drift", q.len(), self.len())?;
        check_drift(q)?;
        for (p, &v) in self.cov.iter_mut().zip(q) {
            for i in 0..4 {
                p[(i, i)] += v / 2.0;
            }
        }
        Ok(())
    }

    /// Reset every element to its prior.
    pub fn reset_all(&mut self) {
        for j in 0..self.len() {
            self.reset(j);
        }
    }

    /// Resets since the filter was made (divergences and [`Self::reset_all`]).
    pub fn resets(&self) -> usize {
        self.resets
    }

    /// The state of element `j`.
    pub fn state(&self, j: usize) -> Vector5<f64> {
        self.mean[j]
    }

    /// The covariances P_j of every element.
    pub fn covariances(&self) -> &[Matrix5<f64>] {
        &self.cov
    }

    /// The estimated fields (x̂₊, x̂₋) [√power].
    pub fn fields(&self) -> (Vec<C64>, Vec<C64>) {
        self.mean
            .iter()
            .map(|s| (C64::new(s[0], s[1]), C64::new(s[2], s[3])))
            .unzip()
    }

    /// The estimated incoherent intensities max(b̂, 0) [power].
    pub fn incoherent(&self) -> Vec<f64> {
        self.mean.iter().map(|s| s[4].max(0.0)).collect()
    }

    /// The worst condition number over the elements of the 4 × 4 field
    /// block of P [dimensionless].
    pub fn worst_condition(&self) -> f64 {
        self.conditions().into_iter().fold(1.0, f64::max)
    }

    /// Each element's condition number of the 4 × 4 field block of P.
    fn conditions(&self) -> Vec<f64> {
        (self.cov.iter())
            .map(|p| {
                let e = p
                    .fixed_view::<4, 4>(0, 0)
                    .into_owned()
                    .symmetric_eigenvalues();
                let (lo, hi) = (e.min(), e.max());
                if lo > 0.0 { hi / lo } else { f64::INFINITY }
            })
            .collect()
    }

    /// The estimate of both fields: `field` = every element's x̂₊, then
    /// every element's x̂₋ [√power] (the order the controller's stacked
    /// model takes); `covariance` per value, the block of [Re x, Im x, b]
    /// of its field [power, power^1.5, power²] (the cross-covariance of x₊
    /// and x₋ is not in it); `quality.condition` per value, the worst
    /// condition number of the element's 4 × 4 field block.
    pub fn current(&self) -> Estimate {
        let (plus, minus) = self.fields();
        let block = |p: &Matrix5<f64>, o: usize| {
            let ix = [o, o + 1, 4];
            Matrix3::from_fn(|a, b| p[(ix[a], ix[b])])
        };
        let condition = self.conditions();
        let quality = (condition.iter().chain(&condition))
            .map(|&condition| Quality {
                condition,
                residual: 0.0,
            })
            .collect();
        let covariance = (self.cov.iter().map(|p| block(p, 0)))
            .chain(self.cov.iter().map(|p| block(p, 2)))
            .collect();
        let b = self.incoherent();
        Estimate {
            field: plus.into_iter().chain(minus).collect(),
            quality,
            unprobed: None,
            covariance: Some(covariance),
            incoherent: Some(b.iter().chain(&b).copied().collect()),
        }
    }

    /// Prediction after the command change `du` [m] through the Jacobians
    /// `g_plus` and `g_minus` [√power/m] (n × m each). Refused (nothing
    /// changes) on a wrong size or a non-finite entry.
    pub fn predict(
        &mut self,
        g_plus: &DMatrix<C64>,
        g_minus: &DMatrix<C64>,
        du: &[f64],
    ) -> Result<(), EkfError> {
        for g in [g_plus, g_minus] {
            check_len("jacobian rows", g.nrows(), self.len())?;
            check_len("du", du.len(), g.ncols())?;
            check_finite("jacobian", g.iter().flat_map(|v| [v.re, v.im]))?;
        }
        check_finite("du", du.iter().copied())?;
        let var: Vec<f64> = du
            .iter()
            .map(|d| {
                self.params.actuator_sigma_m.powi(2)
                    + (self.params.actuator_gain_fraction * d).powi(2)
            })
            .collect();
        let d = self.params.drift_var / 2.0;
        let db = if self.params.incoherent {
            self.params.incoherent_drift_var
        } else {
            0.0
        };
        for j in 0..self.len() {
            let (mut dp, mut dm) = (C64::new(0.0, 0.0), C64::new(0.0, 0.0));
            let mut q = Matrix4::<f64>::zeros();
            for (k, (&u, &v)) in du.iter().zip(&var).enumerate() {
                let (a, b) = (g_plus[(j, k)], g_minus[(j, k)]);
                dp += a * u;
                dm += b * u;
                let g = [a.re, a.im, b.re, b.im];
                for r in 0..4 {
                    for c in 0..4 {
                        q[(r, c)] += v * g[r] * g[c];
                    }
                }
            }
            let m = &mut self.mean[j];
            m[0] += dp.re;
            m[1] += dp.im;
            m[2] += dm.re;
            m[3] += dm.im;
            let p = &mut self.cov[j];
            for r in 0..4 {
                for c in 0..4 {
                    p[(r, c)] += q[(r, c)];
                }
                p[(r, r)] += d;
            }
            p[(4, 4)] += db;
        }
        Ok(())
    }

    fn check_reading(
        &self,
        probe: Option<(&[C64], &[C64])>,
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
        if let Some((p, m)) = probe {
            for r in [p, m] {
                check_len("probe response", r.len(), self.len())?;
                check_finite("probe response", r.iter().flat_map(|v| [v.re, v.im]))?;
            }
        }
        Ok(())
    }

    /// One scalar update of element `j` (the Joseph form, as
    /// [`crate::ekf`]); None when the element diverged and was reset.
    fn scalar_update(&mut self, j: usize, h: RowVector5<f64>, nu: f64, r: f64) -> Option<f64> {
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

    fn record(&mut self, sum: &mut UpdateSummary, j: usize, h: RowVector5<f64>, nu: f64, r: f64) {
        match self.scalar_update(j, h, nu, r) {
            Some(nis) => {
                sum.updated += 1;
                sum.max_nis = sum.max_nis.max(nis);
            }
            None => sum.reset.push(j),
        }
    }

    /// Update after one reading `values` [power] of one DM state probed with
    /// modelled responses `probe` = (r₊, r₋) [√power] (None = unprobed),
    /// with variances `variances` [power²]: [`crate::ekf::EkfEstimator::update_reading`]'s
    /// rules with the two-polarization measurement.
    pub fn update_reading(
        &mut self,
        probe: Option<(&[C64], &[C64])>,
        values: &[f64],
        variances: &[f64],
        flags: ReadingFlags,
    ) -> Result<UpdateSummary, EkfError> {
        self.check_reading(probe, values, variances, flags)?;
        let eta = self.eta;
        let zero = C64::new(0.0, 0.0);
        let mut sum = UpdateSummary::default();
        for j in 0..self.len() {
            let r = probe.map_or((zero, zero), |(p, m)| (p[j], m[j]));
            let s = self.mean[j];
            let mut h = pol_measurement_jacobian(&s, r, eta);
            if !self.params.incoherent {
                h[4] = 0.0;
            }
            let probe_int = (1.0 - eta) * r.0.norm_sqr() + eta * r.1.norm_sqr();
            let mut nu = values[j] - pol_measurement(&s, r, eta);
            let mut var = variances[j] + (self.params.probe_intensity_error * probe_int).powi(2);
            if self.params.second_order {
                let p = &self.cov[j];
                nu -= weighted_trace(p, eta);
                let w = [1.0 - eta, 1.0 - eta, eta, eta];
                let mut tr = 0.0;
                for a in 0..4 {
                    for b in 0..4 {
                        tr += w[a] * p[(a, b)] * w[b] * p[(b, a)];
                    }
                }
                var += 2.0 * tr;
            }
            self.record(&mut sum, j, h, nu, var);
        }
        Ok(sum)
    }

    /// Update after a pair of readings of probe ±p with modelled responses
    /// `probe` = (r₊, r₋) [√power], `plus` = (I₊, R₊) and `minus` = (I₋, R₋)
    /// [power, power²], as one linear measurement z = (I₊ − I₋)/4 = (1−η)
    /// Re(x₊ conj r₊) + η Re(x₋ conj r₋) of variance (R₊ + R₋)/16 + (γ z/2)².
    pub fn update_pair_difference(
        &mut self,
        probe: (&[C64], &[C64]),
        plus: (&[f64], &[f64]),
        minus: (&[f64], &[f64]),
        flags: ReadingFlags,
    ) -> Result<UpdateSummary, EkfError> {
        self.check_reading(Some(probe), plus.0, plus.1, flags)?;
        self.check_reading(Some(probe), minus.0, minus.1, flags)?;
        let eta = self.eta;
        let mut sum = UpdateSummary::default();
        for j in 0..self.len() {
            let (rp, rm) = (probe.0[j] * (1.0 - eta), probe.1[j] * eta);
            let h = RowVector5::new(rp.re, rp.im, rm.re, rm.im, 0.0);
            let z = (plus.0[j] - minus.0[j]) / 4.0;
            let nu = z - (h * self.mean[j])[0];
            let var = (plus.1[j] + minus.1[j]) / 16.0
                + (self.params.probe_intensity_error / 2.0 * z).powi(2);
            self.record(&mut sum, j, h, nu, var);
        }
        Ok(sum)
    }
}
