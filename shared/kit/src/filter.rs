//! The filter the bus loop's EKF ([`crate::ekf::EkfLoop`]) keeps: of one
//! circular polarization (efc-wfsc's [`EkfEstimator`], 3 states per element)
//! or of both ([`PolEkf`], 5 states: x₊, x₋ and b), as the model has them
//! (`[control] opposite_polarization` η). Each operation is the one the
//! in-process loop (`Simulation`) calls for the same model, so that the two
//! loops agree to the bit.

use efc_optics::C64;
use efc_wfsc::ekf::{
    EkfError, EkfEstimator, EkfParams, ReadingFlags, UpdateSummary, loop_priors, probe_amplitude,
};
use efc_wfsc::ekf_pol::{PolEkf, pol_loop_priors, pol_probe_amplitude};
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
    /// [power] of a model normalised to `norm` [power].
    pub(crate) fn new(
        params: &EkfParams,
        eta: f64,
        i0: &[f64],
        norm: f64,
    ) -> Result<Filter, EkfError> {
        if eta > 0.0 {
            let priors = pol_loop_priors(params, i0, norm);
            Ok(Filter::Two(PolEkf::new(params.clone(), eta, priors)?))
        } else {
            let priors = loop_priors(params, i0, norm);
            Ok(Filter::One(EkfEstimator::new(params.clone(), priors)?))
        }
    }

    /// Refreshes the priors (what a reset returns to) from the unprobed
    /// readings `i0` [power] (both polarizations: x₋'s never shrink,
    /// [`PolEkf::refresh_priors`]); the state is kept.
    pub(crate) fn set_priors(
        &mut self,
        params: &EkfParams,
        i0: &[f64],
        norm: f64,
    ) -> Result<(), EkfError> {
        match self {
            Filter::One(f) => f.set_priors(loop_priors(params, i0, norm)),
            Filter::Two(f) => f.refresh_priors(pol_loop_priors(params, i0, norm)),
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

    /// Every element back to its prior.
    pub(crate) fn reset_all(&mut self) {
        match self {
            Filter::One(f) => f.reset_all(),
            Filter::Two(f) => f.reset_all(),
        }
    }

    /// The amplitude [m] of probe pair `k` from the covariance now (not
    /// clamped; NaN when undefined), `noise_sd` the readings' standard
    /// deviations [power], `ratio` the probe-to-error intensity ratio.
    pub(crate) fn amplitude(
        &self,
        resp: &Responses,
        k: usize,
        noise_sd: &[f64],
        ratio: f64,
    ) -> f64 {
        match (self, &resp.minus) {
            (Filter::Two(f), Some((_, um))) => pol_probe_amplitude(
                f.covariances(),
                (&resp.unit[k], &um[k]),
                noise_sd,
                ratio,
                f.eta(),
            ),
            (Filter::One(f), _) => probe_amplitude(f.covariances(), &resp.unit[k], noise_sd, ratio),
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

    /// An update after one reading `values` [power] (variances `var`
    /// [power²]) of the DM probed with pair `k` at signed amplitude `a` [m]
    /// (None: unprobed).
    pub(crate) fn update_reading(
        &mut self,
        resp: &Responses,
        probe: Option<(usize, f64)>,
        values: &[f64],
        var: &[f64],
        flags: ReadingFlags,
    ) -> Result<UpdateSummary, EkfError> {
        let r = probe.map(|(k, a)| Filter::probe(resp, k, a));
        match (self, r) {
            (Filter::One(f), r) => {
                f.update_reading(r.as_ref().map(|r| &r.0[..]), values, var, flags)
            }
            (Filter::Two(f), None) => f.update_reading(None, values, var, flags),
            (Filter::Two(f), Some((p, Some(m)))) => {
                f.update_reading(Some((&p, &m)), values, var, flags)
            }
            (Filter::Two(_), Some((_, None))) => Err(missing_minus()),
        }
    }

    /// An update after the pair of readings of pair `k` at amplitude `a`
    /// [m]: `plus` and `minus` = (values [power], variances [power²]).
    pub(crate) fn update_pair_difference(
        &mut self,
        resp: &Responses,
        (k, a): (usize, f64),
        plus: (&[f64], &[f64]),
        minus: (&[f64], &[f64]),
        flags: ReadingFlags,
    ) -> Result<UpdateSummary, EkfError> {
        match (self, Filter::probe(resp, k, a)) {
            (Filter::One(f), (p, _)) => f.update_pair_difference(&p, plus, minus, flags),
            (Filter::Two(f), (p, Some(m))) => {
                f.update_pair_difference((&p, &m), plus, minus, flags)
            }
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

/// A two-polarization filter given responses of one polarization.
fn missing_minus() -> EkfError {
    EkfError::Param(efc_optics::ParamError::new(
        "control.opposite_polarization",
        "the two-polarization filter needs the model's G₋ (a model of one polarization gave none)",
    ))
}
