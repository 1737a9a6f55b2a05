//! The EKF estimator of the bus loop, fed one reading at a time as the
//! estimator daemon receives them (`[estimator] kind = "ekf"`, fiber mode):
//! the same sequence as efc-wfsc's in-process loop (`Simulation` with
//! `EstimatorKind::Ekf`), so that, noiseless, the two agree to the bit.
//!
//! Per iteration:
//!
//! 1. **Unprobed reading.** The priors (what a reset returns to) are
//!    refreshed from it ([`loop_priors`]; the first one makes the filter),
//!    and it is an update. The iteration's plan follows: a *fresh* filter
//!    (the first, or one with an element reset since the last plan, by
//!    this unprobed reading too) takes every pair once, each as its pair difference, a pair per part of
//!    the plan ([`Plan::more`]), each pair's amplitude from the covariance
//!    after the pair before; then one pair an iteration, `it mod pairs`,
//!    every reading an update. Each amplitude is [`probe_amplitude`] (ratio
//!    `probes.intensity_ratio`, the unprobed reading's standard deviation as
//!    the noise), clamped to the probe bounds.
//! 2. **Probe readings**, in the plan's order; after a part's last one, the
//!    next part; after the plan's last one, the estimate ([`Next::Estimate`]).
//! 3. **The control command** of the iteration: a prediction with Δu = new −
//!    old command on the controlled actuators, through the iteration's
//!    Jacobian ([`EkfLoop::control`]).
//!
//! **Both polarizations** (`[control] opposite_polarization` η > 0,
//! [`EkfLoop::with_polarizations`]): the filter is efc-wfsc's 5-state
//! `PolEkf` ([x₊, x₋, b] per element), every iteration takes every pair as
//! a pair difference (a part of the plan each: the other field's signal in
//! one pair is ≈ √(electrons at P0) · η|x₋|, too weak for one pair an
//! iteration), the prediction goes through G₊ and G₋, and the estimate is
//! every x̂₊ then every x̂₋ — the in-process loop's sequence for the same
//! model.
//!
//! **Bad input.** A reading flagged saturated, incomplete or timed out is
//! refused by the filter (nothing changes) and the iteration's estimate is
//! abandoned ([`Next::Refused`]; the supervisor retries or ends the run). A
//! retried iteration starts again from the filter as it was before the
//! attempt's unprobed reading. Elements found diverging are reset to their
//! prior and logged. An element reset by the unprobed reading makes the
//! iteration fresh (every pair from the prior: an estimate of this
//! iteration's probes alone, as in process); an iteration whose probe
//! readings reset every element publishes no estimate ([`Next::Diverged`]:
//! no DM command comes of it; the estimator asks the supervisor to start
//! the iteration again, `PLAN_RETRY`, and the retry starts fresh from the
//! reset filter). A run's first iteration after a later one (a new run)
//! starts a new filter, as a new in-process run does.

use crate::filter::Filter;
pub use crate::filter::{Reading, Responses};
use efc_wfsc::ekf::{EkfError, EkfParams, ReadingFlags, UpdateSummary};
use efc_wfsc::estimator::Estimate;
use efc_wfsc::probes::ProbeParams;
use efc_wfsc::sim::maintain::HoldParams;
use std::collections::BTreeSet;

/// One step of a plan: probe pair `k`, sign ±1, amplitude [m].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PlanStep {
    /// Probe pair.
    pub k: usize,
    /// +1 or −1.
    pub sign: i32,
    /// Amplitude [m] (the probe is the unit shape k × sign × amplitude).
    pub amplitude_m: f64,
}

/// The daemons' hold (`[control.hold]`, efc-wfsc's [`HoldParams`]) as the
/// loop filter takes it: from `from_iteration` of a run on, `pairs` pair
/// differences an iteration (pairs k = (i·n + j) mod pairs, i counted from
/// `from_iteration`: the in-process hold's turn) at least `min_amplitude_m`
/// each, and the filter's σ_u; through the whole run, the assumed drift.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Hold {
    /// The run's iteration the hold's plan and σ_u start from.
    pub from_iteration: u64,
    /// Pair differences an iteration once the filter has its field (None:
    /// the dig's plan, one raw pair an iteration).
    pub pairs: Option<usize>,
    /// The smallest amplitude of the hold's probes [m] (0: the probes'
    /// bounds alone).
    pub min_amplitude_m: f64,
    /// The filter's random actuator error σ_u in the hold [m] (None: the
    /// dig's).
    pub actuator_sigma_m: Option<f64>,
    /// The field drift assumed, E|δx|² per second of bench time [NI/s].
    pub drift_ni_per_s: f64,
}

impl Hold {
    /// The hold of `[control.hold]` `p`. The daemons read the unprobed
    /// state every iteration (it is the iteration's measured SMF NI,
    /// reported on `loop/status` and in `iterations.csv`), so `unprobed =
    /// false` is refused, naming the key.
    pub fn of(p: &HoldParams) -> Result<Hold, efc_optics::ParamError> {
        if !p.unprobed {
            return Err(efc_optics::ParamError::new(
                "control.hold.unprobed",
                "the daemons read the unprobed state every iteration (the iteration's \
                 measured SMF NI); `unprobed = false` is for `efcctl simulate --maintain` only",
            ));
        }
        Ok(Hold {
            from_iteration: p.from_iteration,
            pairs: p.pair_differences.then_some(p.pairs.unwrap_or(1)),
            min_amplitude_m: p.min_amplitude_nm.map_or(0.0, |a| a * 1e-9),
            actuator_sigma_m: p.actuator_sigma_m,
            drift_ni_per_s: p.drift_ni_per_s.unwrap_or(0.0),
        })
    }
}

/// (A part of) an iteration's plan.
#[derive(Clone, Debug, PartialEq)]
pub struct Plan {
    /// The steps, in order.
    pub steps: Vec<PlanStep>,
    /// Another part follows once these steps are read.
    pub more: bool,
}

/// What a reading leads to.
#[derive(Clone, Debug)]
pub enum Next {
    /// Publish this plan (the unprobed reading's, or the next part's).
    Plan(Plan),
    /// Publish this estimate (the iteration's readings are in).
    Estimate(Box<Estimate>),
    /// Wait for the next reading of the plan.
    Wait,
    /// The reading is not this iteration's (another attempt's, a step not
    /// in the plan): ignored.
    Ignored(String),
    /// No estimate of this iteration: why (logged by the caller).
    Refused(String),
    /// No estimate of this iteration: every element diverged and was reset
    /// (why; the caller asks for the iteration again, which starts fresh
    /// from the reset filter).
    Diverged(String),
}

/// The iteration being estimated.
#[derive(Clone, Debug)]
struct Iteration {
    it: u64,
    /// The pairs of the iteration, in order; whether as pair differences.
    pairs: Vec<usize>,
    pair_difference: bool,
    /// The smallest probe amplitude of this iteration [m] (the hold's).
    lowest: f64,
    /// The part in flight (an index into `pairs`), its steps and how many
    /// of them were read.
    part: usize,
    steps: Vec<PlanStep>,
    read: usize,
    /// The + reading of a pair difference: values, variances, the
    /// elements left out.
    plus: Option<(Vec<f64>, Vec<f64>, Vec<bool>)>,
    /// The model's responses at the iteration's command (Jacobians, unit
    /// probe responses), the unprobed reading's standard deviations
    /// [power], elements reset by this iteration's probe readings.
    resp: Responses,
    noise_sd: Vec<f64>,
    reset: BTreeSet<usize>,
}

/// The estimator's EKF across iterations (see the module doc).
pub struct EkfLoop {
    params: EkfParams,
    probes: ProbeParams,
    /// The fraction η of the other polarization in the model (0: one).
    eta: f64,
    filter: Option<Filter>,
    fresh: bool,
    current: Option<Iteration>,
    /// The responses of the iteration last estimated: the control
    /// command's prediction goes through its Jacobians.
    jacobian: Option<Responses>,
    /// (iteration, filter, fresh) before that iteration's first unprobed
    /// reading: a retried attempt starts from it again.
    before: Option<(u64, Option<Filter>, bool)>,
    /// The iteration of the last unprobed reading: an earlier one is a new
    /// run's, which starts a new filter (as a new in-process run does).
    last_it: Option<u64>,
    resets: usize,
    hold: Hold,
    /// The elements' normalisations [power] of the last unprobed reading.
    norms: Vec<f64>,
    /// When the filter's last control command was written [ns] (None: a
    /// filter that has had none).
    last_control_ns: Option<u64>,
}

impl EkfLoop {
    /// A loop filter of one polarization with `params`, probing within
    /// `probes`' bounds.
    pub fn new(params: EkfParams, probes: ProbeParams) -> Self {
        EkfLoop::with_polarizations(params, probes, 0.0)
    }

    /// A loop filter of a model with the fraction `eta` of the other
    /// circular polarization (`[control] opposite_polarization`; 0: one
    /// polarization, the filter of [`EkfLoop::new`]). With both, every
    /// iteration takes every probe pair as a pair difference (the
    /// in-process loop's rule), and the responses given to
    /// [`EkfLoop::unprobed`] must have G₋.
    pub fn with_polarizations(params: EkfParams, probes: ProbeParams, eta: f64) -> Self {
        EkfLoop {
            params,
            probes,
            eta,
            filter: None,
            fresh: true,
            current: None,
            jacobian: None,
            before: None,
            last_it: None,
            resets: 0,
            hold: Hold::default(),
            norms: Vec::new(),
            last_control_ns: None,
        }
    }

    /// The filter with the daemons' hold `hold` (default: none, the dig's
    /// plan throughout and no drift).
    pub fn with_hold(mut self, hold: Hold) -> Self {
        self.hold = hold;
        self
    }

    /// Probes within `probes`' bounds from the next plan on (`efcctl set`).
    pub fn set_probes(&mut self, probes: ProbeParams) {
        self.probes = probes;
    }

    /// Elements reset on divergence so far.
    pub fn resets(&self) -> usize {
        self.resets
    }

    /// The unprobed reading `r` (values [power], variances [power²],
    /// flags, elements left out) of iteration `it`, whose model responses
    /// (Jacobian, unit probe responses per pair) are `resp`; `norms` is
    /// each element's normalisation [power] (the P0 of its wavelength;
    /// behind several channels the stacked Jacobian's rows). Returns the
    /// iteration's plan.
    pub fn unprobed(
        &mut self,
        it: u64,
        resp: Responses,
        norms: &[f64],
        r: Reading<'_>,
    ) -> Result<Next, EkfError> {
        let (values, var, flags) = (r.values, r.var, r.flags);
        if self.last_it.is_some_and(|l| it < l) {
            tracing::info!(it, "a new run: a new filter");
            (self.filter, self.fresh, self.before) = (None, true, None);
        }
        self.last_it = Some(it);
        match &self.before {
            // A retried attempt: the filter as it was before the first.
            Some((b, f, fresh)) if *b == it => {
                self.filter = f.clone();
                self.fresh = *fresh;
            }
            _ => self.before = Some((it, self.filter.clone(), self.fresh)),
        }
        self.current = None;
        if let Some(why) = refusal(flags) {
            return Ok(Next::Refused(format!("unprobed reading {why}")));
        }
        if self.eta > 0.0 && resp.minus.is_none() {
            return Err(EkfError::Param(efc_optics::ParamError::new(
                "control.opposite_polarization",
                "a two-polarization filter was given the responses of one polarization",
            )));
        }
        match self.filter.as_mut() {
            Some(f) => f.set_priors(&self.params, values, norms)?,
            None => {
                self.filter = Some(Filter::new(&self.params, self.eta, values, norms)?);
                self.fresh = true;
                self.last_control_ns = None;
            }
        }
        let f = self.filter.as_mut().expect("made above");
        let holding = it >= self.hold.from_iteration;
        if let (true, Some(sigma)) = (holding, self.hold.actuator_sigma_m) {
            f.set_actuator_sigma(&self.params, sigma)?;
        }
        self.norms = norms.to_vec();
        let sum = f.update_reading(&resp, None, &r)?;
        let every_pair = f.every_pair();
        let mut cur = Iteration {
            it,
            pairs: Vec::new(),
            pair_difference: false,
            lowest: 0.0,
            part: 0,
            steps: Vec::new(),
            read: 0,
            plus: None,
            resp,
            noise_sd: var.iter().map(|v| v.sqrt()).collect(),
            reset: BTreeSet::new(),
        };
        // An element reset by the unprobed reading makes this iteration
        // fresh (as in process), not the next: it takes every pair from its
        // prior, so its estimate is of this iteration's readings alone (as
        // pairwise's), not of the state that diverged, and such a reset
        // does not withhold the estimate (only resets by the probes do).
        let fresh = self.note(&mut cur, &sum) || self.fresh || every_pair;
        cur.reset.clear();
        let pairs = cur.resp.unit.len();
        match (fresh, holding, self.hold.pairs) {
            (true, _, _) => {
                cur.pairs = (0..pairs).collect();
                cur.pair_difference = true;
            }
            (false, true, Some(n)) => {
                let i = (it - self.hold.from_iteration) as usize;
                cur.pairs = (0..n).map(|j| (i * n + j) % pairs.max(1)).collect();
                cur.pair_difference = true;
                cur.lowest = self.hold.min_amplitude_m;
            }
            _ => {
                cur.pairs = vec![it as usize % pairs.max(1)];
                cur.pair_difference = false;
            }
        }
        self.fresh = false;
        self.jacobian = Some(cur.resp.clone());
        self.current = Some(cur);
        Ok(self.next_part())
    }

    /// A probe reading `r` of iteration `it`, probe pair `k` with sign
    /// `sign` (values [power], variances [power²], flags, elements left
    /// out).
    pub fn probe(
        &mut self,
        it: u64,
        k: usize,
        sign: i32,
        r: Reading<'_>,
    ) -> Result<Next, EkfError> {
        let flags = r.flags;
        let Some(mut cur) = self.current.take() else {
            return Ok(Next::Ignored("no iteration being estimated".into()));
        };
        let expected = cur.steps.get(cur.read).copied();
        if cur.it != it || expected.is_none_or(|s| s.k != k || s.sign != sign) {
            let why = format!("probe {k} {sign:+} of iteration {it} is not the plan's next step");
            self.current = Some(cur);
            return Ok(Next::Ignored(why));
        }
        if let Some(why) = refusal(flags) {
            return Ok(Next::Refused(format!("probe reading {why}")));
        }
        let step = expected.expect("checked above");
        let f = self.filter.as_mut().expect("an iteration has a filter");
        cur.read += 1;
        let sum = if cur.pair_difference {
            if sign > 0 {
                cur.plus = Some((r.values.to_vec(), r.var.to_vec(), r.skip.to_vec()));
                self.current = Some(cur);
                return Ok(Next::Wait);
            }
            let Some((pv, pvar, pskip)) = cur.plus.take() else {
                return Ok(Next::Refused(format!("probe {k} − without its +")));
            };
            let a = (k, step.amplitude_m);
            let plus = Reading::new(&pv, &pvar, r.flags).except(&pskip);
            f.update_pair_difference(&cur.resp, a, &plus, &r)?
        } else {
            let a = (k, step.amplitude_m * f64::from(sign));
            f.update_reading(&cur.resp, Some(a), &r)?
        };
        if self.note(&mut cur, &sum) {
            self.fresh = true;
        }
        if cur.read < cur.steps.len() {
            self.current = Some(cur);
            return Ok(Next::Wait);
        }
        cur.part += 1;
        let done = cur.part >= cur.pairs.len() || !cur.pair_difference;
        self.current = Some(cur);
        if done {
            Ok(self.finish())
        } else {
            Ok(self.next_part())
        }
    }

    /// The control command of the iteration last estimated, written at
    /// `t_ns` [ns, monotonic], changed the DM by `du` [m] on the
    /// controlled actuators: the prediction through that iteration's
    /// Jacobian, and the hold's assumed drift over the bench time dt since
    /// the filter's last control command (E|δx_j|² = rate × dt × element
    /// j's normalisation; none at a filter's first, so a new run's filter
    /// does not take the time between runs). Nothing to predict before a
    /// first estimate.
    pub fn control(&mut self, du: &[f64], t_ns: u64) -> Result<(), EkfError> {
        let (Some(f), Some(resp)) = (self.filter.as_mut(), self.jacobian.as_ref()) else {
            return Ok(());
        };
        let dt_s = self
            .last_control_ns
            .map_or(0.0, |t| t_ns.saturating_sub(t) as f64 * 1e-9);
        self.last_control_ns = Some(t_ns);
        f.predict(resp, du)?;
        let rate = self.hold.drift_ni_per_s;
        if rate > 0.0 && dt_s > 0.0 && self.norms.len() == f.len() {
            let q: Vec<f64> = self.norms.iter().map(|n| rate * dt_s * n).collect();
            f.add_drift(&q)?;
        }
        Ok(())
    }

    /// The DM no longer holds what the filter followed (a command the DM
    /// writer did not apply): every element back to its prior, and the
    /// next iteration fresh.
    pub fn lost_track(&mut self) {
        if let Some(f) = self.filter.as_mut() {
            f.reset_all();
            self.resets += f.len();
        }
        self.fresh = true;
        self.current = None;
    }

    /// Records and logs an update's resets; whether there were any (the
    /// filter is then fresh: it takes every pair again).
    fn note(&mut self, cur: &mut Iteration, sum: &UpdateSummary) -> bool {
        if sum.reset.is_empty() {
            return false;
        }
        self.resets += sum.reset.len();
        cur.reset.extend(sum.reset.iter().copied());
        tracing::warn!(
            it = cur.it,
            elements = ?sum.reset,
            resets = self.resets,
            "EKF elements diverged: reset to their prior, the filter starts fresh"
        );
        true
    }

    /// The plan of the current iteration's next part: one pair (a fresh
    /// filter's part) or the iteration's pair, at the amplitude of the
    /// covariance now; no pair left: the estimate.
    fn next_part(&mut self) -> Next {
        let Some(cur) = self.current.as_mut() else {
            return Next::Wait;
        };
        let Some(&k) = cur.pairs.get(cur.part) else {
            return self.finish();
        };
        let f = self.filter.as_ref().expect("an iteration has a filter");
        let a = f.amplitude(&cur.resp, k, &cur.noise_sd, self.probes.intensity_ratio);
        let a = self.probes.clamp_amplitude_m(a).max(cur.lowest);
        cur.steps = [1, -1]
            .map(|sign| PlanStep {
                k,
                sign,
                amplitude_m: a,
            })
            .to_vec();
        cur.read = 0;
        let more = cur.pair_difference && cur.part + 1 < cur.pairs.len();
        Next::Plan(Plan {
            steps: cur.steps.clone(),
            more,
        })
    }

    /// The iteration's estimate, unless every element was reset in it.
    fn finish(&mut self) -> Next {
        let Some(cur) = self.current.take() else {
            return Next::Wait;
        };
        let f = self.filter.as_ref().expect("an iteration has a filter");
        if f.len() > 0 && cur.reset.len() == f.len() {
            // A retry goes on from the reset filter, fresh.
            self.before = None;
            return Next::Diverged(format!(
                "every element ({}) was reset in iteration {}: no estimate worth a control step",
                f.len(),
                cur.it
            ));
        }
        Next::Estimate(Box::new(f.current()))
    }
}

/// Why a reading flagged so is not used, if it is not.
fn refusal(flags: ReadingFlags) -> Option<&'static str> {
    if flags.saturated {
        Some("flagged saturated")
    } else if flags.incomplete {
        Some("flagged incomplete")
    } else {
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use efc_optics::C64;
    use efc_wfsc::ekf::nominal_variance;
    use nalgebra::DMatrix;

    const X: C64 = C64::new(3e-5, -2e-5);

    fn probes() -> ProbeParams {
        ProbeParams {
            pairs: 2,
            intensity_ratio: 1.0,
            min_amplitude_nm: 0.1,
            max_amplitude_nm: 10.0,
            pixel_region_lam0_d: 4.0,
            per_band: false,
        }
    }

    /// Two pairs: one along Re x, one along Im x [√power per m].
    fn unit() -> Vec<Vec<C64>> {
        vec![vec![C64::new(1e4, 0.0)], vec![C64::new(0.0, 1e4)]]
    }

    /// The noiseless reading of field `x` probed with `r`, and its variance.
    fn read(x: C64, r: C64) -> (Vec<f64>, Vec<f64>) {
        let y = (x + r).norm_sqr();
        (vec![y], vec![nominal_variance(y, 1.0)])
    }

    fn g() -> DMatrix<C64> {
        DMatrix::from_element(1, 3, C64::new(1e3, 5e2))
    }

    /// One polarization's responses: `g()` and `unit()`.
    fn resp() -> Responses {
        Responses {
            g: g(),
            unit: unit(),
            minus: None,
        }
    }

    fn ok() -> ReadingFlags {
        ReadingFlags::default()
    }

    /// Feeds every step of `plan` (field `x`); returns what the last gave.
    fn run_plan(f: &mut EkfLoop, it: u64, x: C64, plan: &Plan) -> Next {
        let mut last = Next::Wait;
        for s in &plan.steps {
            let r = unit()[s.k][0] * (s.amplitude_m * f64::from(s.sign));
            let (v, var) = read(x, r);
            last = f
                .probe(it, s.k, s.sign, Reading::new(&v, &var, ok()))
                .unwrap();
        }
        last
    }

    fn plan(n: Next) -> Plan {
        match n {
            Next::Plan(p) => p,
            other => panic!("expected a plan, got {other:?}"),
        }
    }

    #[test]
    fn a_fresh_filter_takes_each_pair_in_a_part_then_one_pair_an_iteration() {
        let mut f = EkfLoop::new(EkfParams::default(), probes());
        let (v, var) = read(X, C64::new(0.0, 0.0));
        let p0 = plan(
            f.unprobed(0, resp(), &[1.0], Reading::new(&v, &var, ok()))
                .unwrap(),
        );
        assert!(p0.more);
        assert_eq!(p0.steps.len(), 2);
        assert_eq!(
            (p0.steps[0].k, p0.steps[0].sign, p0.steps[1].sign),
            (0, 1, -1)
        );
        let a = p0.steps[0].amplitude_m;
        assert!((1e-10..=1e-8).contains(&a), "{a}");
        let p1 = plan(run_plan(&mut f, 0, X, &p0));
        assert!(!p1.more);
        assert_eq!(p1.steps[0].k, 1);
        let Next::Estimate(e) = run_plan(&mut f, 0, X, &p1) else {
            panic!("no estimate after the plan")
        };
        assert!((e.field[0] - X).norm() < 1e-3 * X.norm(), "{:?}", e.field);
        assert!(e.covariance.is_some());
        // The control step moves the field by G Δu; the next iteration
        // takes pair 1 mod 2 = 1, alone.
        let du = [1e-10, 0.0, -1e-10];
        f.control(&du, 0).unwrap();
        let x1 = X + (g() * nalgebra::DVector::from_column_slice(&du).map(|d| C64::new(d, 0.0)))[0];
        let (v, var) = read(x1, C64::new(0.0, 0.0));
        let p = plan(
            f.unprobed(1, resp(), &[1.0], Reading::new(&v, &var, ok()))
                .unwrap(),
        );
        assert!(!p.more);
        assert_eq!(
            p.steps.iter().map(|s| (s.k, s.sign)).collect::<Vec<_>>(),
            [(1, 1), (1, -1)]
        );
        let Next::Estimate(e) = run_plan(&mut f, 1, x1, &p) else {
            panic!("no estimate")
        };
        assert!((e.field[0] - x1).norm() < 1e-3 * x1.norm());
        assert_eq!(f.resets(), 0);
    }

    /// Both polarizations of one element: four pairs whose G₋ responses
    /// differ from their G₊ ones (as the polarization probes' do).
    fn pol_resp() -> Responses {
        let c = |re, im| C64::new(re, im);
        let unit = vec![
            vec![c(1e4, 0.0)],
            vec![c(0.0, 1e4)],
            vec![c(1e4, 0.0)],
            vec![c(0.0, 1e4)],
        ];
        let minus = vec![
            vec![c(1e4, 0.0)],
            vec![c(0.0, 1e4)],
            vec![c(-1e4, 0.0)],
            vec![c(0.0, -1e4)],
        ];
        Responses {
            g: g(),
            unit,
            minus: Some((DMatrix::from_element(1, 3, C64::new(-4e2, 9e2)), minus)),
        }
    }

    /// A noiseless two-polarization reading of (x₊, x₋) probed with (r₊, r₋).
    fn pol_read(x: (C64, C64), r: (C64, C64), eta: f64) -> (Vec<f64>, Vec<f64>) {
        let y = (1.0 - eta) * (x.0 + r.0).norm_sqr() + eta * (x.1 + r.1).norm_sqr();
        (vec![y], vec![nominal_variance(y, 1.0)])
    }

    /// With both polarizations every iteration takes every pair, a part
    /// each (`more` on all but the last), and the estimate — x̂₊ then x̂₋ —
    /// converges to the truth of a noiseless element: after 6 iterations
    /// both within 2 % of |x| (x₋ is seen through the weight η = 0.2 only).
    #[test]
    fn a_two_polarization_filter_takes_every_pair_and_finds_both_fields() {
        let eta = 0.2;
        let x = (C64::new(3e-5, -2e-5), C64::new(-1e-5, 4e-5));
        let mut f = EkfLoop::with_polarizations(EkfParams::default(), probes(), eta);
        let r = pol_resp();
        let mut last = None;
        for it in 0..6 {
            let (v, var) = pol_read(x, (C64::default(), C64::default()), eta);
            let mut next = f
                .unprobed(it, r.clone(), &[1.0], Reading::new(&v, &var, ok()))
                .unwrap();
            let mut parts = Vec::new();
            while let Next::Plan(p) = next {
                parts.push((p.steps[0].k, p.more));
                next = Next::Wait;
                for s in &p.steps {
                    let a = s.amplitude_m * f64::from(s.sign);
                    let (_, um) = r.minus.as_ref().unwrap();
                    let (v, var) = pol_read(x, (r.unit[s.k][0] * a, um[s.k][0] * a), eta);
                    next = f
                        .probe(it, s.k, s.sign, Reading::new(&v, &var, ok()))
                        .unwrap();
                }
            }
            assert_eq!(
                parts,
                [(0, true), (1, true), (2, true), (3, false)],
                "iteration {it}"
            );
            let Next::Estimate(e) = next else {
                panic!("iteration {it}: no estimate, {next:?}")
            };
            last = Some(e);
        }
        let e = last.unwrap();
        assert_eq!(e.field.len(), 2, "x₊ then x₋");
        assert_eq!(e.covariance.as_ref().map(Vec::len), Some(2));
        assert!(
            (e.field[0] - x.0).norm() < 0.02 * x.0.norm(),
            "{:?}",
            e.field
        );
        assert!(
            (e.field[1] - x.1).norm() < 0.02 * x.1.norm(),
            "{:?}",
            e.field
        );
        // Without G₋ the two-polarization filter refuses the reading.
        let one = resp();
        let (v, var) = pol_read(x, (C64::default(), C64::default()), eta);
        assert!(
            f.unprobed(6, one, &[1.0], Reading::new(&v, &var, ok()))
                .is_err()
        );
    }

    #[test]
    fn a_new_run_starts_a_new_filter() {
        let mut a = EkfLoop::new(EkfParams::default(), probes());
        let (v, var) = read(X, C64::new(0.0, 0.0));
        let first = plan(
            a.unprobed(0, resp(), &[1.0], Reading::new(&v, &var, ok()))
                .unwrap(),
        );
        let second = plan(run_plan(&mut a, 0, X, &first));
        run_plan(&mut a, 0, X, &second);
        assert!(
            !plan(
                a.unprobed(1, resp(), &[1.0], Reading::new(&v, &var, ok()))
                    .unwrap()
            )
            .more
        );
        // Iteration 0 again: every pair, as from a new filter.
        assert_eq!(
            plan(
                a.unprobed(0, resp(), &[1.0], Reading::new(&v, &var, ok()))
                    .unwrap()
            ),
            first
        );
    }

    #[test]
    fn a_retried_attempt_starts_from_the_filter_before_it() {
        let mut f = EkfLoop::new(EkfParams::default(), probes());
        let (v, var) = read(X, C64::new(0.0, 0.0));
        let first = plan(
            f.unprobed(0, resp(), &[1.0], Reading::new(&v, &var, ok()))
                .unwrap(),
        );
        // The attempt's + reading, then the retry's unprobed reading.
        let s = first.steps[0];
        let (pv, pvar) = read(X, unit()[0][0] * s.amplitude_m);
        assert!(matches!(
            f.probe(0, 0, 1, Reading::new(&pv, &pvar, ok())).unwrap(),
            Next::Wait
        ));
        let again = plan(
            f.unprobed(0, resp(), &[1.0], Reading::new(&v, &var, ok()))
                .unwrap(),
        );
        assert_eq!(again, first);
    }

    #[test]
    fn flagged_and_stray_readings_are_not_used() {
        let mut f = EkfLoop::new(EkfParams::default(), probes());
        let (v, var) = read(X, C64::new(0.0, 0.0));
        let saturated = ReadingFlags {
            saturated: true,
            incomplete: false,
        };
        let n = f
            .unprobed(0, resp(), &[1.0], Reading::new(&v, &var, saturated))
            .unwrap();
        assert!(
            matches!(n, Next::Refused(ref w) if w.contains("saturated")),
            "{n:?}"
        );
        let p = plan(
            f.unprobed(0, resp(), &[1.0], Reading::new(&v, &var, ok()))
                .unwrap(),
        );
        // A probe not next in the plan, or of another iteration: ignored.
        assert!(matches!(
            f.probe(0, 1, 1, Reading::new(&v, &var, ok())).unwrap(),
            Next::Ignored(_)
        ));
        assert!(matches!(
            f.probe(3, 0, 1, Reading::new(&v, &var, ok())).unwrap(),
            Next::Ignored(_)
        ));
        let incomplete = ReadingFlags {
            saturated: false,
            incomplete: true,
        };
        let s = p.steps[0];
        let n = f
            .probe(0, s.k, s.sign, Reading::new(&v, &var, incomplete))
            .unwrap();
        assert!(
            matches!(n, Next::Refused(ref w) if w.contains("incomplete")),
            "{n:?}"
        );
        // The iteration is abandoned: its next step is no step of it.
        assert!(matches!(
            f.probe(0, 0, -1, Reading::new(&v, &var, ok())).unwrap(),
            Next::Ignored(_)
        ));
    }

    /// Light the DM does not modulate (b = 1e-10 [power]) stays when the
    /// null is dug: at the start it is 7 % of the reading; once the control
    /// step has dug the field to 1.3e-11 it is 88 % of it. A filter that
    /// loses track there (every element reset) must find its footing again:
    /// each following iteration gives an estimate near the field. With the
    /// first prior's b (within a tenth of the dug reading) the unprobed
    /// reading after a reset diverged (NIS ≈ 77 against 24), and so did
    /// every retry's (the bus EKF behind the spectrometer, RELIABILITY.md).
    #[test]
    fn a_filter_reset_after_the_dig_accepts_the_light_control_leaves() {
        let b = 1e-10;
        let read_b = |x: C64, r: C64| {
            let y = (x + r).norm_sqr() + b;
            (vec![y], vec![nominal_variance(y, 1.0)])
        };
        let feed = |f: &mut EkfLoop, it: u64, x: C64| -> Next {
            let (v, var) = read_b(x, C64::new(0.0, 0.0));
            let mut next = f
                .unprobed(it, resp(), &[1.0], Reading::new(&v, &var, ok()))
                .unwrap();
            while let Next::Plan(p) = next {
                next = Next::Wait;
                for s in &p.steps {
                    let r = unit()[s.k][0] * (s.amplitude_m * f64::from(s.sign));
                    let (v, var) = read_b(x, r);
                    next = f
                        .probe(it, s.k, s.sign, Reading::new(&v, &var, ok()))
                        .unwrap();
                }
            }
            next
        };
        // A control step of [s, 0, 0] moves the field by G₀₀ s onto `dug`.
        let s = -3e-8;
        let dug = C64::new(3e-6, 2e-6);
        let x0 = dug - g()[(0, 0)] * s;
        let mut f = EkfLoop::new(EkfParams::default(), probes());
        assert!(matches!(feed(&mut f, 0, x0), Next::Estimate(_)));
        f.control(&[s, 0.0, 0.0], 0).unwrap();
        assert!(matches!(feed(&mut f, 1, dug), Next::Estimate(_)));
        f.lost_track();
        for it in 2..6 {
            match feed(&mut f, it, dug) {
                Next::Estimate(e) => assert!(
                    (e.field[0] - dug).norm() < 0.05 * dug.norm(),
                    "iteration {it}: {:?} against {dug}",
                    e.field
                ),
                other => panic!("iteration {it}: no estimate, {other:?}"),
            }
        }
    }

    /// The daemons' hold from iteration 2: before it the dig's plan (one
    /// raw pair an iteration after the fresh filter's every pair); from it
    /// on `pairs` = 2 pair differences an iteration in the in-process turn
    /// k = (i·n + j) mod pairs, each at least the hold's smallest
    /// amplitude; the assumed drift widens the covariance by rate × dt ×
    /// the element's normalisation at each control step.
    #[test]
    fn the_hold_takes_its_pair_differences_from_its_iteration_and_assumes_its_drift() {
        let hold = Hold {
            from_iteration: 2,
            pairs: Some(2),
            min_amplitude_m: 3e-9,
            actuator_sigma_m: Some(0.0),
            drift_ni_per_s: 1e-9,
        };
        let mut f = EkfLoop::new(EkfParams::default(), probes()).with_hold(hold);
        let norm = 2.0;
        let mut parts_of = Vec::new();
        for it in 0..4 {
            let (v, var) = read(X, C64::new(0.0, 0.0));
            let mut next = f
                .unprobed(it, resp(), &[norm], Reading::new(&v, &var, ok()))
                .unwrap();
            let mut parts = Vec::new();
            while let Next::Plan(p) = next {
                parts.push((p.steps[0].k, p.more, p.steps[0].amplitude_m));
                next = run_plan(&mut f, it, X, &p);
            }
            let Next::Estimate(e) = next else {
                panic!("iteration {it}: {next:?}")
            };
            parts_of.push(parts);
            let before = e.covariance.as_ref().unwrap()[0];
            // Control steps 0.5 s apart (the first a long time after a
            // clock's zero): tr P_x grows by rate × dt × norm = 1e-9 from
            // the second on, by nothing at the filter's first (and by the
            // dig's σ_u through G: 4e-18).
            f.control(&[0.0; 3], 3_600_000_000_000 + it * 500_000_000)
                .unwrap();
            let after = f.filter.as_ref().unwrap().current().covariance.unwrap()[0];
            let grown = after[(0, 0)] + after[(1, 1)] - before[(0, 0)] - before[(1, 1)];
            let want = if it == 0 { 0.0 } else { 1e-9 * 0.5 * norm };
            assert!(
                (grown - want).abs() < 1e-8 * 1e-9,
                "iteration {it}: tr P grew by {grown:e}"
            );
        }
        let ks = |i: usize| parts_of[i].iter().map(|p| (p.0, p.1)).collect::<Vec<_>>();
        assert_eq!(ks(0), [(0, true), (1, false)], "fresh: every pair");
        assert_eq!(ks(1), [(1, false)], "the dig: one raw pair, it mod pairs");
        assert_eq!(ks(2), [(0, true), (1, false)], "hold i = 0: pairs 0, 1");
        assert_eq!(
            ks(3),
            [(0, true), (1, false)],
            "hold i = 1: pairs 2, 3 mod 2"
        );
        for (it, parts) in parts_of.iter().enumerate().skip(2) {
            assert!(
                parts.iter().all(|p| p.2 >= 3e-9),
                "iteration {it}: {parts:?}"
            );
        }
        assert!(parts_of[1][0].2 < 3e-9, "the dig's amplitude is its own");
        // A new run an hour later: a new filter, whose first control step
        // does not take the hour between the runs.
        let (v, var) = read(X, C64::new(0.0, 0.0));
        let mut next = f
            .unprobed(0, resp(), &[norm], Reading::new(&v, &var, ok()))
            .unwrap();
        while let Next::Plan(p) = next {
            next = run_plan(&mut f, 0, X, &p);
        }
        let Next::Estimate(e) = next else {
            panic!("the new run: {next:?}")
        };
        let before = e.covariance.as_ref().unwrap()[0];
        f.control(&[0.0; 3], 7_200_000_000_000).unwrap();
        let after = f.filter.as_ref().unwrap().current().covariance.unwrap()[0];
        let grown = after[(0, 0)] + after[(1, 1)] - before[(0, 0)] - before[(1, 1)];
        assert!(
            grown.abs() < 1e-8 * 1e-9,
            "the new filter grew by {grown:e}"
        );
    }

    /// An unprobed reading that resets every element makes the iteration
    /// fresh: every pair from the prior, as pair differences, so the
    /// estimate is of this iteration's probes alone and is published (as
    /// in process). Before, the bus withheld it and asked for the
    /// iteration again (a retry of 5 DM states in each noisy N = 64 run).
    #[test]
    fn a_reset_by_the_unprobed_reading_still_gives_the_fresh_estimate() {
        let mut f = EkfLoop::new(EkfParams::default(), probes());
        let (v, var) = read(X, C64::new(0.0, 0.0));
        let p = plan(
            f.unprobed(0, resp(), &[1.0], Reading::new(&v, &var, ok()))
                .unwrap(),
        );
        let p1 = plan(run_plan(&mut f, 0, X, &p));
        assert!(matches!(run_plan(&mut f, 0, X, &p1), Next::Estimate(_)));
        // A wild unprobed reading (1000 times the light).
        let wild = [1e3 * v[0]];
        let p = plan(
            f.unprobed(1, resp(), &[1.0], Reading::new(&wild, &var, ok()))
                .unwrap(),
        );
        assert_eq!(f.resets(), 1, "the unprobed reading reset the element");
        assert!(p.more, "fresh: every pair, a part each");
        let p1 = plan(run_plan(&mut f, 1, X, &p));
        match run_plan(&mut f, 1, X, &p1) {
            Next::Estimate(e) => assert!(
                (e.field[0] - X).norm() < 1e-3 * X.norm(),
                "{:?} against {X}",
                e.field
            ),
            other => panic!("no estimate: {other:?}"),
        }
    }

    #[test]
    fn an_iteration_that_resets_every_element_gives_no_estimate() {
        let mut f = EkfLoop::new(EkfParams::default(), probes());
        let (v, var) = read(X, C64::new(0.0, 0.0));
        let p = plan(
            f.unprobed(0, resp(), &[1.0], Reading::new(&v, &var, ok()))
                .unwrap(),
        );
        // + readings 1e6 times the light: every pair difference diverges.
        let wild = [1e6 * v[0]];
        f.probe(0, 0, 1, Reading::new(&wild, &var, ok())).unwrap();
        let n = f.probe(0, 0, -1, Reading::new(&v, &var, ok())).unwrap();
        let n = match n {
            Next::Plan(p1) => {
                let s = p1.steps[0];
                f.probe(0, s.k, 1, Reading::new(&wild, &var, ok())).unwrap();
                f.probe(0, s.k, -1, Reading::new(&v, &var, ok())).unwrap()
            }
            other => other,
        };
        assert!(
            matches!(n, Next::Diverged(ref w) if w.contains("reset")),
            "{n:?} after {p:?}"
        );
        assert!(f.resets() >= 1);
        // The retry starts fresh (every pair again) from the reset filter.
        let again = plan(
            f.unprobed(0, resp(), &[1.0], Reading::new(&v, &var, ok()))
                .unwrap(),
        );
        assert!(again.more);
    }
}
