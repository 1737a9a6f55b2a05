//! The filter the bus loop's EKF ([`crate::ekf::EkfLoop`]) keeps: of one
//! circular polarization (efc-wfsc's [`EkfEstimator`], 3 states per element)
//! or of both ([`PolEkf`], 5 states: x₊, x₋ and b), as the model has them
//! (`[control] opposite_polarization` η). Each operation is the one the
//! in-process loop (`Simulation`) calls for the same model, so that the two
//! loops agree to the bit.

use efc_optics::C64;
use efc_wfsc::ekf::{
    EkfError, EkfEstimator, EkfParams, ReadingFlags, UpdateSummary, fiber_probe_amplitude,
    loop_priors_each,
};
use efc_wfsc::ekf_pol::{PolEkf, fiber_pol_probe_amplitude, pol_loop_priors_each};
use efc_wfsc::estimator::Estimate;
use nalgebra::DMatrix;

/// The model's linear responses at an iteration's DM command: what the
/// filter predicts and probes through.
#[derive(Clone, Debug)]
pub struct Responses {
    /// The Jacobian block G₊ [√power/m] (elements × controlled actuators).
    pub g: DMatrix<C64>,
    /// Each probe pair's response per unit amplitude through G₊ [√power per m].
    pub unit: Vec<Vec<C64>>,
    /// With two polarizations: G₋ (the vortex's opposite charge) and its
    /// unit responses, in the same units.
    pub minus: Option<(DMatrix<C64>, Vec<Vec<C64>>)>,
}

/// A filter of one polarization or of both.
#[derive(Clone, Debug)]
pub(crate) enum Filter {
    /// One polarization.
    One(EkfEstimator),
    /// Both (η > 0).
    Two(PolEkf),
}

impl Filter {
    /// A filter of fraction `eta` of the other polarization (0: one
    /// polarization) whose priors come from the unprobed readings `i0`
    /// [power], element j's in a model power normalised to `norms[j]`
    /// [power] (P0 of its wavelength).
    pub(crate) fn new(
        params: &EkfParams,
        eta: f64,
        i0: &[f64],
        norms: &[f64],
    ) -> Result<Filter, EkfError> {
        if eta > 0.0 {
            let priors = pol_loop_priors_each(params, i0, norms);
            Ok(Filter::Two(PolEkf::new(params.clone(), eta, priors)?))
        } else {
            let priors = loop_priors_each(params, i0, norms);
            Ok(Filter::One(EkfEstimator::new(params.clone(), priors)?))
        }
    }

    /// Refreshes the priors (what a reset returns to) from the unprobed
    /// readings `i0` [power], normalisations `norms` as for [`Self::new`]:
    /// b's widened to the whole reading ([`EkfEstimator::refresh_priors`]),
    /// and with both polarizations x₋'s never shrinking
    /// ([`PolEkf::refresh_priors`]); the state is kept.
    pub(crate) fn set_priors(
        &mut self,
        params: &EkfParams,
        i0: &[f64],
        norms: &[f64],
    ) -> Result<(), EkfError> {
        match self {
            Filter::One(f) => f.refresh_priors(loop_priors_each(params, i0, norms)),
            Filter::Two(f) => f.refresh_priors(pol_loop_priors_each(params, i0, norms)),
        }
    }

    /// Whether the filter takes every probe pair, as pair differences, in
    /// every iteration (both polarizations: the other field's signal in
    /// one pair is too weak to estimate it from one pair an iteration).
    pub(crate) fn every_pair(&self) -> bool {
        matches!(self, Filter::Two(_))
    }

    /// Number of elements.
    pub(crate) fn len(&self) -> usize {
        match self {
            Filter::One(f) => f.len(),
            Filter::Two(f) => f.len(),
        }
    }

    /// The filter's random actuator error σ_u [m] from now on (`params`
    /// otherwise).
    pub(crate) fn set_actuator_sigma(
        &mut self,
        params: &EkfParams,
        sigma: f64,
    ) -> Result<(), EkfError> {
        let p = EkfParams {
            actuator_sigma_m: sigma,
            ..params.clone()
        };
        match self {
            Filter::One(f) => f.set_params(p),
            Filter::Two(f) => f.set_params(p),
        }
    }

    /// The drift E|δx_j|² = `q[j]` [power] of each element's field(s).
    pub(crate) fn add_drift(&mut self, q: &[f64]) -> Result<(), EkfError> {
        match self {
            Filter::One(f) => f.add_drift(q),
            Filter::Two(f) => f.add_drift(q),
        }
    }

    /// Every element back to its prior.
    pub(crate) fn reset_all(&mut self) {
        match self {
            Filter::One(f) => f.reset_all(),
            Filter::Two(f) => f.reset_all(),
        }
    }

    /// The amplitude [m] of probe pair `k` from the covariance now (not
    /// clamped; NaN when undefined), `noise_sd` the readings' standard
    /// deviations [power], `ratio` the probe-to-error intensity ratio: the
    /// smallest of the elements' own (fibxels read at once share the DM
    /// state; [`fiber_probe_amplitude`], with both polarizations
    /// [`fiber_pol_probe_amplitude`]).
    pub(crate) fn amplitude(
        &self,
        resp: &Responses,
        k: usize,
        noise_sd: &[f64],
        ratio: f64,
    ) -> f64 {
        match (self, &resp.minus) {
            (Filter::Two(f), Some((_, um))) => fiber_pol_probe_amplitude(
                f.covariances(),
                (&resp.unit[k], &um[k]),
                noise_sd,
                ratio,
                f.eta(),
            ),
            (Filter::One(f), _) => {
                fiber_probe_amplitude(f.covariances(), &resp.unit[k], noise_sd, ratio)
            }
            (Filter::Two(_), None) => f64::NAN,
        }
    }

    /// The probe responses [√power] of pair `k` at signed amplitude `a` [m]:
    /// (through G₊, through G₋ when the filter has both).
    fn probe(resp: &Responses, k: usize, a: f64) -> (Vec<C64>, Option<Vec<C64>>) {
        let scale = |u: &[C64]| u.iter().map(|v| v * a).collect::<Vec<_>>();
        (
            scale(&resp.unit[k]),
            resp.minus.as_ref().map(|(_, um)| scale(&um[k])),
        )
    }

    /// An update after one reading `r` of the DM probed with pair `k` at
    /// signed amplitude `a` [m] (None: unprobed). The elements `r.skip`
    /// marks are left out (one polarization); both polarizations refuse
    /// such a reading whole, as saturated.
    pub(crate) fn update_reading(
        &mut self,
        resp: &Responses,
        probe: Option<(usize, f64)>,
        r: &Reading<'_>,
    ) -> Result<UpdateSummary, EkfError> {
        let p = probe.map(|(k, a)| Filter::probe(resp, k, a));
        let flags = r.flags_for(self);
        match (self, p) {
            (Filter::One(f), p) => f.update_reading_except(
                p.as_ref().map(|p| &p.0[..]),
                r.values,
                r.var,
                flags,
                r.skip,
            ),
            (Filter::Two(f), None) => f.update_reading(None, r.values, r.var, flags),
            (Filter::Two(f), Some((p, Some(m)))) => {
                f.update_reading(Some((&p, &m)), r.values, r.var, flags)
            }
            (Filter::Two(_), Some((_, None))) => Err(missing_minus()),
        }
    }

    /// An update after the pair of readings `plus`, `minus` of pair `k` at
    /// amplitude `a` [m], taken as one pair difference; skipped elements
    /// and flags as for [`Self::update_reading`] (either reading's).
    pub(crate) fn update_pair_difference(
        &mut self,
        resp: &Responses,
        (k, a): (usize, f64),
        plus: &Reading<'_>,
        minus: &Reading<'_>,
    ) -> Result<UpdateSummary, EkfError> {
        let (fp, fm) = (plus.flags_for(self), minus.flags_for(self));
        let flags = ReadingFlags {
            saturated: fp.saturated || fm.saturated,
            incomplete: fp.incomplete || fm.incomplete,
        };
        let skip: Vec<bool> = (0..plus.values.len())
            .map(|j| plus.skipped(j) || minus.skipped(j))
            .collect();
        let (pv, mv) = ((plus.values, plus.var), (minus.values, minus.var));
        match (self, Filter::probe(resp, k, a)) {
            (Filter::One(f), (p, _)) => f.update_pair_difference_except(&p, pv, mv, flags, &skip),
            (Filter::Two(f), (p, Some(m))) => f.update_pair_difference((&p, &m), pv, mv, flags),
            (Filter::Two(_), (_, None)) => Err(missing_minus()),
        }
    }

    /// The prediction after the command change `du` [m] through `resp`'s
    /// Jacobians.
    pub(crate) fn predict(&mut self, resp: &Responses, du: &[f64]) -> Result<(), EkfError> {
        match (self, &resp.minus) {
            (Filter::One(f), _) => f.predict(&resp.g, du),
            (Filter::Two(f), Some((gm, _))) => f.predict(&resp.g, gm, du),
            (Filter::Two(_), None) => Err(missing_minus()),
        }
    }

    /// The estimate: one polarization, each element's x̂ and covariance;
    /// both, every x̂₊ then every x̂₋ ([`PolEkf::current`]).
    pub(crate) fn current(&self) -> Estimate {
        match self {
            Filter::One(f) => f.current(),
            Filter::Two(f) => f.current(),
        }
    }
}

/// One reading of the fiber detector, as the filter takes it.
#[derive(Clone, Copy, Debug)]
pub struct Reading<'a> {
    /// The values [model power units], one per element.
    pub values: &'a [f64],
    /// Their variances [model power²].
    pub var: &'a [f64],
    /// The reading's flags (saturated: every channel; incomplete).
    pub flags: ReadingFlags,
    /// The elements whose channel saturated (not every one): left out of
    /// the update. Empty: none.
    pub skip: &'a [bool],
}

impl<'a> Reading<'a> {
    /// A reading of `values` with variances `var` and `flags`, no element
    /// left out.
    pub fn new(values: &'a [f64], var: &'a [f64], flags: ReadingFlags) -> Self {
        Reading {
            values,
            var,
            flags,
            skip: &[],
        }
    }

    /// The same reading leaving out the elements `skip` marks.
    pub fn except(self, skip: &'a [bool]) -> Self {
        Reading { skip, ..self }
    }

    /// Whether element `j` is left out.
    fn skipped(&self, j: usize) -> bool {
        self.skip.get(j).copied().unwrap_or(false)
    }

    /// The flags `filter` applies: both polarizations cannot leave an
    /// element out, so a reading with one left out is saturated to them.
    fn flags_for(&self, filter: &Filter) -> ReadingFlags {
        let partial = self.skip.iter().any(|&s| s);
        ReadingFlags {
            saturated: self.flags.saturated || (partial && matches!(filter, Filter::Two(_))),
            ..self.flags
        }
    }
}

/// A two-polarization filter given responses of one polarization.
fn missing_minus() -> EkfError {
    EkfError::Param(efc_optics::ParamError::new(
        "control.opposite_polarization",
        "the two-polarization filter needs the model's G₋ (a model of one polarization gave none)",
    ))
}
