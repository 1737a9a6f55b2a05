//! Holding the null on a drifting bench (dark-hole maintenance, after
//! Pogorelyuk & Kasdin 2019 and Redmond et al. 2021): after the dig
//! ([`Simulation::run`], on the static bench), [`Simulation::maintain`]
//! goes on correcting while the truth drifts ([`crate::drift`], one step
//! after each maintenance correction), with fewer DM states per iteration
//! than pairwise probing takes.
//!
//! **Holds** ([`HoldKind`]): `open` corrects nothing and measures nothing
//! (what the drift does to an uncorrected null); `pairwise` probes afresh
//! every iteration (the unprobed state and 2 × pairs probes: the
//! reference); `ekf` keeps the EKF ([`crate::ekf`]) and takes, besides the
//! unprobed state, one probe an iteration ([`MaintainSettings::probes`] =
//! 1: the probe shapes and both signs in turn, pair k = i mod pairs, the
//! plus sign in the first round of the pairs and the minus sign in the
//! next) or one pair (2: the [`EstimatorKind::Ekf`] plan of the dig). A
//! fresh filter (after a pairwise dig, or a reset) first takes every pair
//! once. With 0 probes the EKF hold *dithers*: no probe at all, the
//! unprobed state only (1 DM state an iteration), and the control command
//! itself carries a probe, a dither d = ±a s_k (the probe shapes and signs
//! in turn, a from the covariance as a probe's) added to the EFC step, so
//! that the next unprobed reading, of the field x + G d the filter
//! predicted, measures x along G d (the control update made informative;
//! Pogorelyuk & Kasdin 2019). The dither's light is in the science NI: the
//! record's NI is of the command with its dither. With `[control.hold] pair_differences` ([`HoldParams`]) the EKF
//! hold takes probes/2 pairs an iteration instead (k = the pairs in turn),
//! each as one pair difference, and the unprobed state only if
//! `unprobed`.
//!
//! **What the held NI is made of** (RESULTS.md, "Holding the null on a
//! drifting bench"): the control step cancels the filter's posterior
//! estimate, so the NI read after the next drift step is
//! |x − x̂|² + |δx|², of mean tr P + Q (P the posterior covariance, Q the
//! drift's E|δx|²). At NI ~ 1e-11 the unprobed reading carries almost no
//! information about x (its Jacobian 2x is tiny), and a probed reading of
//! |r|² ≫ the read noise is shot-noise limited: a pair difference gives
//! one quadrature of x with variance ≈ 1/(8 N₀) [NI] for N₀ electrons at
//! P0, whatever the amplitude, while a raw reading also carries the
//! modelled probe intensity's error γ|r|², which grows with the amplitude.
//! So the hold's information per DM state is highest with pair differences
//! of probes well above the read noise and without the unprobed state, and
//! P settles where the drift Q balances it (the Kalman steady state).
//!
//! **What the filter assumes about the drift**: a random walk of each
//! element's field with E|δx|² per step ([`MaintainSettings::drift_var`];
//! by default the model's: [`Simulation::model_drift_var`], the rms steps
//! of `[plant.drift]` through the model's sensitivities, a lab's rough
//! knowledge of its drift rate), added to the filter's process noise at
//! each prediction.
//!
//! [`EstimatorKind::Ekf`]: super::EstimatorKind::Ekf

use super::{EkfSource, IterationRecord, Mode, SimError, Simulation, TruthLimits};
use crate::drift::{Drift, displaced_floor, displaced_lyot_modes, drift_field_variance};
use crate::ekf::{loop_priors, probe_amplitude};
use crate::engine::Linearization;
use crate::metrics::estimate_error;
use efc_optics::{Bench, C64, FiberFloor, ParamError, polarized_modes_of};
use nalgebra::{DMatrix, DVector, Matrix2};
use serde::{Deserialize, Serialize};

/// The EKF hold's readings (the `[control.hold]` table; every key
/// optional, the defaults the dig's plan: see the module doc).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HoldParams {
    /// Take the hold's probes as pairs, each as one pair difference
    /// (`--hold-probes` = 2, 4 or 6 DM states: 1–3 pairs an iteration, at
    /// most `probes.pairs`) instead of raw readings (default false).
    #[serde(default)]
    pub pair_differences: bool,
    /// With `pair_differences`: also take the unprobed state each
    /// iteration (default true; with false the priors a reset returns to
    /// are those of the last unprobed reading, and a reset filter starts
    /// afresh with the unprobed state and every pair).
    #[serde(default = "yes")]
    pub unprobed: bool,
    /// With `pair_differences`: the smallest probe amplitude in the hold
    /// [nm] (peak actuator height; at most `probes.max_amplitude_nm`);
    /// default `probes.min_amplitude_nm`.
    #[serde(default)]
    pub min_amplitude_nm: Option<f64>,
    /// The EKF hold's random actuator error σ_u per step [m] (its
    /// [`crate::ekf::EkfParams::actuator_sigma_m`], set when the hold
    /// starts; the in-process truth has none); default the dig's (1e-12).
    #[serde(default)]
    pub actuator_sigma_m: Option<f64>,
    /// The daemons' EKF (`[estimator] kind = "ekf"`, which has no
    /// separate maintenance phase): the iteration of a run from which it
    /// takes the hold's plan and σ_u (default 0: the whole run; the
    /// iterations before it are the dig, as `efcctl simulate --iterations`).
    #[serde(default)]
    pub from_iteration: u64,
    /// The daemons' EKF with `pair_differences`: pair differences an
    /// iteration once its filter has the field (1 to `probes.pairs`,
    /// default 1; `efcctl simulate --maintain` takes `--hold-probes`).
    #[serde(default)]
    pub pairs: Option<usize>,
    /// The daemons' EKF: the field drift it assumes, E|δx|² per second of
    /// bench time [NI/s], added to its covariance with each control step
    /// for the time since the one before (default 0: a static bench).
    /// `efcctl simulate` prints the model's expectation per step of
    /// `[plant.drift]` ("drift_var"), which over `[plant.drift]
    /// step_period_s` gives this rate.
    #[serde(default)]
    pub drift_ni_per_s: Option<f64>,
}

fn yes() -> bool {
    true
}

impl Default for HoldParams {
    /// The dig's plan: raw readings, the unprobed state, the probes'
    /// bounds, the dig's σ_u.
    fn default() -> Self {
        HoldParams {
            pair_differences: false,
            unprobed: true,
            min_amplitude_nm: None,
            actuator_sigma_m: None,
            from_iteration: 0,
            pairs: None,
            drift_ni_per_s: None,
        }
    }
}

impl HoldParams {
    /// Check the values against the probes' `max_amplitude_nm` [nm] and
    /// `pairs` (each error names its key under `[control.hold]`).
    pub fn validate(&self, max_amplitude_nm: f64, pairs: usize) -> Result<(), ParamError> {
        let needs = "applies to pair differences only: set pair_differences = true";
        if !self.pair_differences {
            if !self.unprobed {
                return Err(ParamError::new("unprobed", needs));
            }
            if self.min_amplitude_nm.is_some() {
                return Err(ParamError::new("min_amplitude_nm", needs));
            }
            if self.pairs.is_some() {
                return Err(ParamError::new("pairs", needs));
            }
        }
        if let Some(n) = self.pairs
            && !(1..=pairs).contains(&n)
        {
            return Err(ParamError::new(
                "pairs",
                format!("must be in 1..=probes.pairs = {pairs}, got {n}"),
            ));
        }
        if let Some(v) = self.drift_ni_per_s
            && !(v.is_finite() && v >= 0.0)
        {
            return Err(ParamError::new(
                "drift_ni_per_s",
                format!("must be finite and ≥ 0, got {v}"),
            ));
        }
        if let Some(a) = self.min_amplitude_nm
            && !(a.is_finite() && a > 0.0 && a <= max_amplitude_nm)
        {
            return Err(ParamError::new(
                "min_amplitude_nm",
                format!("must be in (0, probes.max_amplitude_nm = {max_amplitude_nm}] nm, got {a}"),
            ));
        }
        if let Some(v) = self.actuator_sigma_m
            && !(v.is_finite() && (0.0..=1e-9).contains(&v))
        {
            return Err(ParamError::new(
                "actuator_sigma_m",
                format!("must be in [0, 1e-9] m, got {v}"),
            ));
        }
        Ok(())
    }
}

/// How the loop holds the null (see the module doc).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
pub enum HoldKind {
    /// No control and no readings: the drift acting on the dug null.
    Open,
    /// Pairwise probing afresh every iteration (1 + 2 × pairs DM states).
    Pairwise,
    /// The EKF with one probe (or one pair) an iteration.
    #[default]
    Ekf,
}

impl std::fmt::Display for HoldKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            HoldKind::Open => "open",
            HoldKind::Pairwise => "pairwise",
            HoldKind::Ekf => "ekf",
        })
    }
}

/// The maintenance phase's settings.
#[derive(Clone, Debug, PartialEq)]
pub struct MaintainSettings {
    /// Maintenance iterations (corrections) after the dig.
    pub iterations: usize,
    /// How the null is held.
    pub hold: HoldKind,
    /// Probed DM states per EKF iteration besides the unprobed one: 0 (none:
    /// a dither on the control command instead), 1 (one probe, shapes and
    /// signs in turn) or 2 (a ± pair); with `[control.hold]
    /// pair_differences` 2, 4 or 6 (1–3 pairs, at most `probes.pairs`).
    pub probes: usize,
    /// The drift the EKF assumes, E|δx|² per step [model power units];
    /// `None`: [`Simulation::model_drift_var`].
    pub drift_var: Option<f64>,
}

impl MaintainSettings {
    /// Check the values (each error names its key).
    pub fn validate(&self) -> Result<(), ParamError> {
        if self.probes > 6 {
            return Err(ParamError::new(
                "probes",
                format!("must be 0 to 6, got {}", self.probes),
            ));
        }
        if let Some(v) = self.drift_var
            && !(v.is_finite() && v >= 0.0)
        {
            return Err(ParamError::new(
                "drift_var",
                format!("must be finite and ≥ 0, got {v}"),
            ));
        }
        Ok(())
    }
}

impl Simulation {
    /// The truth's drift (`None`: a static bench).
    pub fn drift(&self) -> Option<&Drift> {
        self.drift.as_ref()
    }

    /// One step of the truth's drift ([`Self::maintain`] takes one after
    /// each correction); a moved fiber gets its new modes.
    pub fn step_drift(&mut self) -> Result<(), SimError> {
        let Some(d) = self.drift.as_mut() else {
            return Ok(());
        };
        if d.step() {
            let offset = d.fiber_offset_lam0_d();
            self.eval_floor = displaced_floor(&self.truth_eval, offset)?;
            // With the lab's limits the truth's fibxels are those of both
            // polarizations with the leakage (as efc-plant's).
            let limited = |bench: &Bench, l: &TruthLimits| {
                let moved = displaced_lyot_modes(bench, offset);
                let modes = polarized_modes_of(bench, l.opposite.as_ref(), l.leakage, Some(&moved));
                FiberFloor::from_modes(bench, &modes)
            };
            if self.limits.any() {
                self.eval_limits_floor = Some(limited(&self.truth_eval, &self.limits)?);
            }
            if self.truth_floor.is_some() {
                self.truth_floor = Some(if self.limits.any() {
                    limited(&self.truth_ctrl, &self.limits)?
                } else {
                    displaced_floor(&self.truth_ctrl, offset)?
                });
            }
        }
        Ok(())
    }

    /// The field drift per step E|δx|² [model power units] that the model
    /// expects of `[plant.drift]` at the current command: the largest over
    /// the control channels' fibxels of [`drift_field_variance`] on the
    /// model bench (0 on a static bench).
    pub fn model_drift_var(&self) -> Result<f64, SimError> {
        let Some(d) = &self.drift else {
            return Ok(0.0);
        };
        let model = self.engine.bench();
        let floor = FiberFloor::new(model);
        let surface = model.dm().surface(&self.command);
        let v = drift_field_variance(d.params(), model, &floor, &surface)?;
        Ok(v.into_iter().fold(0.0, f64::max))
    }

    /// Hold the null for `m.iterations` corrections after [`Self::run`]
    /// (see the module doc); `on_iteration` sees each record as it is made,
    /// with the DM states measured in its iteration (0 for the last).
    /// Records are numbered on from the dig's last (which is recorded
    /// again, now with its estimate); the last is the state after the final
    /// correction. [`Self::dm_states`] goes on counting.
    pub fn maintain(
        &mut self,
        m: &MaintainSettings,
        mut on_iteration: impl FnMut(&IterationRecord, usize),
    ) -> Result<Vec<IterationRecord>, SimError> {
        m.validate().map_err(|e| e.prefixed("maintain"))?;
        if self.reads_spectra() && m.hold != HoldKind::Open {
            return Err(ParamError::new(
                "photodiode.backend",
                "the maintenance hold reads one channel at a time; behind a spectrometer it \
                 is not implemented yet: use a per-channel photodiode backend (`sim`)",
            )
            .into());
        }
        let hold = self.settings.control.hold.clone();
        let pairs = self.settings.control.probes.pairs;
        let fits = if hold.pair_differences {
            m.probes >= 2 && m.probes.is_multiple_of(2) && m.probes / 2 <= pairs
        } else {
            m.probes <= 2
        };
        if m.hold == HoldKind::Ekf && !fits {
            let why = if hold.pair_differences {
                format!("with [control.hold] pair_differences: 2 × pairs, at most 2 × {pairs}")
            } else {
                "0 (a dither), 1 or 2 (raw readings)".to_string()
            };
            return Err(ParamError::new(
                "maintain.probes",
                format!("must be {why}, got {}", m.probes),
            )
            .into());
        }
        if let (HoldKind::Ekf, Some(sigma)) = (m.hold, hold.actuator_sigma_m) {
            // The hold's filter (and one made in the hold, after a pairwise
            // dig) with the hold's actuator noise.
            self.ekf_params.actuator_sigma_m = sigma;
            for f in &mut self.ekf {
                let mut p = f.params().clone();
                p.actuator_sigma_m = sigma;
                f.set_params(p)?;
            }
        }
        let drift_var = match (m.hold, m.drift_var) {
            (HoldKind::Ekf, Some(v)) => v,
            (HoldKind::Ekf, None) if self.settings.mode == Mode::Pixel && self.drift.is_some() => {
                return Err(ParamError::new(
                    "maintain.drift_var",
                    "the model's drift variance is of fibxels: give it in pixel mode",
                )
                .into());
            }
            (HoldKind::Ekf, None) => self.model_drift_var()?,
            _ => 0.0,
        };
        let first = self.settings.iterations;
        let mut lin: Option<Linearization> = None;
        let mut records = Vec::new();
        for i in 0..=m.iterations {
            let it = first + i;
            let mut rec = self.start_record(it);
            if i == m.iterations {
                on_iteration(&rec, 0);
                records.push(rec);
                break;
            }
            if m.hold == HoldKind::Open {
                self.step_drift()?;
                on_iteration(&rec, 0);
                records.push(rec);
                continue;
            }
            if lin.is_none() || i % self.settings.control.relinearize_every == 0 {
                lin = Some(self.engine.linearize(&self.command)?);
            }
            let Some(mut l) = lin.take() else {
                unreachable!("linearised just above")
            };
            let mut xhat = Vec::new();
            let mut truth = Vec::new();
            let mut worst = 1.0f64;
            for (c, g) in l.blocks.iter().enumerate() {
                let t = self.truth_values(c, &self.command.clone());
                let (x, a, w) = match (m.hold, m.probes) {
                    (HoldKind::Pairwise, _) => self.pairwise(c, g)?,
                    (_, n) if hold.pair_differences => self.ekf_hold_pairs(c, g, i, n / 2)?,
                    (_, 2) => self.ekf_estimate(c, g, it)?,
                    (_, n) => self.ekf_single_probe(c, g, i, n == 1)?,
                };
                rec.probe_amplitude_m = rec.probe_amplitude_m.max(a);
                worst = worst.max(w);
                xhat.extend(x);
                truth.extend(t);
            }
            rec.worst_condition = worst;
            rec.estimate_error = estimate_error(&xhat, &truth);
            rec.estimate.clone_from(&xhat);
            rec.true_field = truth;
            let up = self.engine.control_step(&mut l, &self.command, &xhat, it)?;
            rec.log10reg = up.log10reg;
            rec.beta = up.beta;
            rec.clipped = up.clipped;
            let mut command = up.command;
            if m.hold == HoldKind::Ekf && m.probes == 0 {
                command += self.dither(&l.blocks[0], i);
            }
            if m.hold == HoldKind::Ekf {
                let du: Vec<f64> = self
                    .engine
                    .controlled()
                    .iter()
                    .map(|&k| command[k] - self.command[k])
                    .collect();
                for (f, g) in self.ekf.iter_mut().zip(&l.blocks) {
                    f.predict(g, &du)?;
                    // The drift beyond what the filter's settings add.
                    let extra = (drift_var - f.params().drift_var).max(0.0) / 2.0;
                    let n = f.len();
                    let q = vec![Matrix2::identity() * extra; n];
                    f.predict_delta(&vec![C64::new(0.0, 0.0); n], &q)?;
                }
            }
            self.command = command;
            self.step_drift()?;
            lin = Some(l);
            let used = self.states - self.states_at.last().copied().unwrap_or(self.states);
            on_iteration(&rec, used);
            records.push(rec);
        }
        Ok(records)
    }

    /// The EKF estimate at channel `c` (Jacobian block `g`) in maintenance
    /// iteration `i` with `n` pair differences (`[control.hold]
    /// pair_differences`): the unprobed reading if `unprobed`, then the
    /// pairs k = i·n + j mod pairs (j < n), each at [`probe_amplitude`]'s
    /// amplitude (clamped to the probe bounds, at least the hold's
    /// `min_amplitude_nm`; the reading noise it stands above is the
    /// unprobed reading's, or a dark reading's without one) as one pair
    /// difference; a fresh or reset filter takes [`Self::ekf_estimate`]'s
    /// every pair instead. Returns (field, largest amplitude [m], worst
    /// condition).
    fn ekf_hold_pairs(
        &mut self,
        c: usize,
        g: &DMatrix<C64>,
        i: usize,
        n: usize,
    ) -> Result<(Vec<C64>, f64, f64), SimError> {
        if self.ekf.len() <= c || self.ekf_fresh[c] {
            return self.ekf_estimate(c, g, i);
        }
        let hold = self.settings.control.hold.clone();
        let norm = self.engine.norm(c);
        let u0 = self.command.clone();
        let reference = if hold.unprobed {
            let i0 = self.measure(c, &u0);
            self.ekf[c].refresh_priors(loop_priors(&self.ekf_params, &i0, norm))?;
            self.ekf_feed(c, EkfSource::Channel(c), None, &i0)?;
            i0
        } else {
            vec![0.0; g.nrows()]
        };
        let unit = self.engine.unit_responses(g);
        let (var, _) = self.reading_variance(c, &reference);
        let noise_sd: Vec<f64> = var.iter().map(|v| v.sqrt()).collect();
        let p = self.settings.control.probes.clone();
        let lowest = hold.min_amplitude_nm.map_or(0.0, |a| a * 1e-9);
        let mut amplitude = 0.0f64;
        for j in 0..n {
            let k = (i * n + j) % unit.len();
            let a = p
                .clamp_amplitude_m(probe_amplitude(
                    self.ekf[c].covariances(),
                    &unit[k],
                    &noise_sd,
                    p.intensity_ratio,
                ))
                .max(lowest);
            amplitude = amplitude.max(a);
            let shape = self.engine.shapes()[k].clone();
            let r: Vec<C64> = unit[k].iter().map(|v| v * a).collect();
            let plus = self.measure(c, &(&u0 + &shape * a));
            let minus = self.measure(c, &(&u0 - &shape * a));
            self.ekf_feed_pair(c, EkfSource::Channel(c), &r, &plus, &minus)?;
        }
        let (field, worst) = self.ekf_current(c);
        Ok((field, amplitude, worst))
    }

    /// The dither [m, all actuators] that maintenance iteration `i` of a
    /// dithering hold adds to its control command: probe shape k = i mod
    /// pairs, the plus sign in even rounds of the pairs and the minus sign
    /// in odd ones, at [`probe_amplitude`]'s amplitude of channel 0's
    /// covariance now (Jacobian block `g`; the reading noise a dark
    /// reading's), at most the largest probe but not raised to the
    /// smallest (its light is the science's); zero without a filter.
    fn dither(&self, g: &DMatrix<C64>, i: usize) -> DVector<f64> {
        let n = self.command.len();
        let Some(f) = self.ekf.first() else {
            return DVector::zeros(n);
        };
        let unit = self.engine.unit_responses(g);
        let (k, sign) = probe_in_turn(i, unit.len());
        let (var, _) = self.reading_variance(0, &vec![0.0; g.nrows()]);
        let noise_sd: Vec<f64> = var.iter().map(|v| v.sqrt()).collect();
        let p = &self.settings.control.probes;
        let a = probe_amplitude(f.covariances(), &unit[k], &noise_sd, p.intensity_ratio);
        // Not the probes' lower bound: the dither's light is science light.
        let a = if a.is_finite() {
            a.min(p.max_amplitude_nm * 1e-9)
        } else {
            0.0
        };
        &self.engine.shapes()[k] * (a * sign)
    }

    /// The EKF estimate at channel `c` (Jacobian block `g`) in maintenance
    /// iteration `i` with one probe: the unprobed reading, then probe
    /// k = i mod pairs with sign + in even rounds of the pairs and − in odd
    /// ones, at [`probe_amplitude`]'s amplitude (clamped to the probe
    /// bounds); without `probe` (a dithering hold) the unprobed reading
    /// alone, an update through the filter's prediction, which includes
    /// the command's dither ([`Self::dither`]). A fresh or reset filter
    /// takes [`Self::ekf_estimate`]'s every pair instead. Returns (field,
    /// amplitude [m] (0 without a probe), worst condition).
    fn ekf_single_probe(
        &mut self,
        c: usize,
        g: &DMatrix<C64>,
        i: usize,
        probe: bool,
    ) -> Result<(Vec<C64>, f64, f64), SimError> {
        if self.ekf.len() <= c || self.ekf_fresh[c] {
            return self.ekf_estimate(c, g, i);
        }
        let norm = self.engine.norm(c);
        let u0 = self.command.clone();
        let i0 = self.measure(c, &u0);
        self.ekf[c].refresh_priors(loop_priors(&self.ekf_params, &i0, norm))?;
        self.ekf_feed(c, EkfSource::Channel(c), None, &i0)?;
        if !probe {
            let (field, worst) = self.ekf_current(c);
            return Ok((field, 0.0, worst));
        }
        let unit = self.engine.unit_responses(g);
        let (k, sign) = probe_in_turn(i, unit.len());
        let (var, _) = self.reading_variance(c, &i0);
        let noise_sd: Vec<f64> = var.iter().map(|v| v.sqrt()).collect();
        let p = &self.settings.control.probes;
        let a = p.clamp_amplitude_m(probe_amplitude(
            self.ekf[c].covariances(),
            &unit[k],
            &noise_sd,
            p.intensity_ratio,
        ));
        let r: Vec<C64> = unit[k].iter().map(|v| v * (a * sign)).collect();
        let shape = self.engine.shapes()[k].clone();
        let values = self.measure(c, &(&u0 + &shape * (a * sign)));
        self.ekf_feed(c, EkfSource::Channel(c), Some(&r), &values)?;
        let (field, worst) = self.ekf_current(c);
        Ok((field, a, worst))
    }
}

/// The probe of maintenance iteration `i` among `pairs` pairs taken one
/// probe at a time: pair k = i mod pairs, sign +1 in even rounds of the
/// pairs and −1 in odd ones.
fn probe_in_turn(i: usize, pairs: usize) -> (usize, f64) {
    let sign = if (i / pairs).is_multiple_of(2) {
        1.0
    } else {
        -1.0
    };
    (i % pairs, sign)
}
