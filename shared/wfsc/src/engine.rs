//! The model side of the EFC loop, shared by the in-process simulation and
//! the daemons (supervisor, estimator, controller), so that both run the
//! same arithmetic: the controlled actuators and sensed elements, the
//! Jacobian at the current DM, the probe plan of an iteration (shapes and
//! scheduled amplitude), and the EFC update.
//!
//! **Two polarizations.** With `[control] opposite_polarization` η > 0 the
//! model has the other circular polarization too, which sees the vortex of
//! charge −l: each fibxel has a second field x₋ with its Jacobian G₋ (the
//! same fibers and wavelengths, [`Elements::fibxels_through`]), and the
//! detected intensity is I = (1−η)|x₊|² + η|x₋|². EFC nulls the total I:
//! the least-squares rows are √(1−η) G₊ and √η G₋ with the targets
//! −√(1−η) x̂₊ and −√η x̂₋, so that |√(1−η)(x̂₊ + G₊u)|² + |√η(x̂₋ + G₋u)|²
//! is the modelled I after the step.

use crate::efc::{EfcError, EfcSolver, clip_to_stroke};
use crate::jacobian::{Elements, pixels_in_disc};
use crate::probes::{
    actuator_positions, fiber_probes, fiber_probes_at, pixel_probes_at, polarization_probes,
    scheduled_amplitude,
};
use crate::sim::{ControlParams, Mode, SimError};
use efc_optics::{
    Band, Bench, BenchParams, C64, FiberFloor, LinearOperator, ParamError, opposite_vortex,
};
use nalgebra::{DMatrix, DVector};

/// The model bench with what the loop controls and senses.
pub struct LoopModel {
    model: Bench,
    control: ControlParams,
    mode: Mode,
    controlled: Vec<usize>,
    elements: Vec<Elements>,
    shapes: Vec<DVector<f64>>,
    /// In fiber mode, the fibxels of a DM state without a propagation.
    floor: Option<FiberFloor>,
    /// The other circular polarization, when the model has it.
    opposite: Option<Opposite>,
}

/// The model's other circular polarization (see the module doc).
struct Opposite {
    /// Its fraction η of the light.
    eta: f64,
    /// The fibxels through the vortex of charge −l, per control channel.
    elements: Vec<Elements>,
    /// Their values of a DM state without a propagation.
    floor: FiberFloor,
}

/// The Jacobian blocks (one per control wavelength) and the EFC solver of
/// their stack, at one linearisation point.
pub struct Linearization {
    /// Jacobian of the sensed elements per control channel [√power / m].
    pub blocks: Vec<DMatrix<C64>>,
    /// With two polarizations, the Jacobian G₋ of the other one per
    /// control channel [√power / m] (empty with one); the solver's rows
    /// are then √(1−η) G₊ of every channel, then √η G₋ of every channel.
    pub minus: Vec<DMatrix<C64>>,
    /// The fraction η of the other polarization weighting the solver's
    /// rows (0: one polarization).
    eta: f64,
    /// The stacked-Jacobian solver (SVD cached per β), made on first use
    /// ([`Self::solver`]).
    solver: Option<EfcSolver>,
}

impl Linearization {
    /// The stacked-Jacobian solver of the weighted G (`weighted_stack` of
    /// the blocks), made on first use: its SVD is most of a linearisation's
    /// cost at many actuators, and only the EFC step needs it (the
    /// supervisor's probe plans and the estimator's responses take the
    /// blocks alone). A non-finite Jacobian is refused here.
    pub fn solver(&mut self) -> Result<&mut EfcSolver, EfcError> {
        if self.solver.is_none() {
            let cols = self.blocks.first().map_or(0, |b| b.ncols());
            let g = weighted_stack(&self.blocks, &self.minus, self.eta, cols);
            self.solver = Some(EfcSolver::new(&g)?);
        }
        Ok(self.solver.as_mut().expect("made above"))
    }
}

/// The probes of one channel's estimate.
#[derive(Debug, Clone, PartialEq)]
pub struct ProbePlan {
    /// Probe amplitude [m].
    pub amplitude_m: f64,
    /// Unit probe shapes (all actuators); probe k with sign f is `shape_k · (a·f)`.
    pub shapes: Vec<DVector<f64>>,
    /// Model responses of the elements to each probe: a · G s_k [√power].
    pub responses: Vec<Vec<C64>>,
}

impl ProbePlan {
    /// The DM probe command of probe `k` with sign `sign` (±1) [m].
    pub fn probe(&self, k: usize, sign: f64) -> DVector<f64> {
        &self.shapes[k] * (self.amplitude_m * sign)
    }
}

/// What one EFC update did.
#[derive(Debug, Clone, PartialEq)]
pub struct ControlUpdate {
    /// The new DM command (all actuators) [m].
    pub command: DVector<f64>,
    /// log10 of the regularisation used.
    pub log10reg: f64,
    /// β used.
    pub beta: f64,
    /// Actuators clipped to the stroke limit.
    pub clipped: usize,
}

impl LoopModel {
    /// The model bench of `model_params` over `control_band`, controlling in `mode`.
    pub fn new(
        model_params: &BenchParams,
        control_band: &Band,
        control: &ControlParams,
        mode: Mode,
    ) -> Result<Self, SimError> {
        control
            .validate(model_params.dm.n_act.pow(2))
            .map_err(|e| e.prefixed("control"))?;
        let model = Bench::new(model_params, control_band)?;
        let n_act = model.dm().n_actuators();
        let illum = model.dm().illuminated(model.pupil());
        let controlled: Vec<usize> = (0..n_act)
            .filter(|&k| {
                (control.control_all_actuators || illum[k])
                    && !control.frozen_actuators.contains(&k)
            })
            .collect();
        let dark_hole: Vec<(usize, usize)> = model_params
            .fibers
            .iter()
            .flat_map(|f| {
                pixels_in_disc(&model, f.position_lam0_d, control.dark_hole_radius_lam0_d)
            })
            .collect();
        let elements = (0..model.channels().len())
            .map(|c| match mode {
                Mode::Fiber => Elements::fibxels(&model, c),
                Mode::Pixel => Elements::pixels(&model, c, &dark_hole),
            })
            .collect();
        let p = &control.probes;
        let pos = actuator_positions(model_params.dm.n_act, model_params.dm.act_across_pupil);
        let fiber = model_params.fibers[0].position_lam0_d;
        let eta = control.opposite_polarization;
        if eta > 0.0 && mode == Mode::Pixel {
            return Err(ParamError::new(
                "control.opposite_polarization",
                "the other polarization is modelled in fiber mode only (pixel mode would \
                 need an adjoint propagation per pixel through the other vortex); set it to 0",
            )
            .into());
        }
        let at: Vec<[f64; 2]> = (model_params.fibers.iter())
            .map(|f| f.position_lam0_d)
            .collect();
        let shapes = match mode {
            Mode::Fiber if eta > 0.0 => polarization_probes(&pos, &controlled, fiber, p.pairs),
            Mode::Fiber if model_params.fibers.len() > 1 => {
                fiber_probes_at(&pos, &controlled, &at, p.pairs)
            }
            Mode::Fiber => fiber_probes(&pos, &controlled, fiber, p.pairs),
            // Every fiber's dark hole is probed.
            Mode::Pixel => pixel_probes_at(&pos, &controlled, &at, p.pixel_region_lam0_d, p.pairs),
        };
        let floor = (mode == Mode::Fiber).then(|| FiberFloor::new(&model));
        let opposite = if eta > 0.0 {
            let v = opposite_vortex(&model);
            let elements: Vec<Elements> = (0..model.channels().len())
                .map(|c| Elements::fibxels_through(&model, c, &v))
                .collect();
            let modes: Vec<_> = elements.iter().map(|e| e.pupil_modes.clone()).collect();
            let floor = FiberFloor::from_modes(&model, &modes)?;
            Some(Opposite {
                eta,
                elements,
                floor,
            })
        } else {
            None
        };
        Ok(LoopModel {
            model,
            control: control.clone(),
            mode,
            controlled,
            elements,
            shapes,
            floor,
            opposite,
        })
    }

    /// The model's fraction η of the light in the other circular
    /// polarization (0 with one polarization).
    pub fn eta(&self) -> f64 {
        self.opposite.as_ref().map_or(0.0, |o| o.eta)
    }

    /// The number of circular polarizations the model has: 2 with η > 0,
    /// else 1.
    pub fn polarizations(&self) -> usize {
        if self.opposite.is_some() { 2 } else { 1 }
    }

    /// The other polarization's sensed elements per control channel (their
    /// pupil-plane adjoints through the vortex of charge −l); empty with
    /// one polarization.
    pub fn opposite_elements(&self) -> &[Elements] {
        self.opposite
            .as_ref()
            .map_or(&[], |o| o.elements.as_slice())
    }

    /// The model bench.
    pub fn bench(&self) -> &Bench {
        &self.model
    }

    /// The control settings.
    pub fn control(&self) -> &ControlParams {
        &self.control
    }

    /// Replaces the gain, the regularisation and the probe amplitude
    /// bounds with those of `c`, a valid `[control]` (made valid by
    /// [`ControlParams::with_settings`]); the probe shapes, the elements
    /// and the controlled actuators stay.
    pub fn apply_control(&mut self, c: &ControlParams) {
        self.set_control_params(c.clone());
    }

    /// See [`Self::apply_control`].
    pub(crate) fn set_control_params(&mut self, c: ControlParams) {
        self.control.gain = c.gain;
        self.control.log10reg = c.log10reg;
        self.control.probes.min_amplitude_nm = c.probes.min_amplitude_nm;
        self.control.probes.max_amplitude_nm = c.probes.max_amplitude_nm;
    }

    /// Controlled actuator indices.
    pub fn controlled(&self) -> &[usize] {
        &self.controlled
    }

    /// Sensed elements per control channel.
    pub fn elements(&self) -> &[Elements] {
        &self.elements
    }

    /// Probe pairs per estimate.
    pub fn pairs(&self) -> usize {
        self.shapes.len()
    }

    /// Normalisation of an element's intensity at channel `c` on the model
    /// (P0 for fibxels, the non-coronagraphic peak for pixels).
    pub fn norm(&self, c: usize) -> f64 {
        let ch = &self.model.channels()[c];
        match self.mode {
            Mode::Fiber => ch.p0,
            Mode::Pixel => ch.peak,
        }
    }

    /// The Jacobian and solver at DM command `command` [m].
    pub fn linearize(&self, command: &DVector<f64>) -> Result<Linearization, SimError> {
        let surface = self.model.dm().surface(command);
        let jacobians = |elements: &[Elements]| -> Vec<DMatrix<C64>> {
            elements
                .iter()
                .map(|el| {
                    el.jacobian(
                        &self.model,
                        &self.model.pupil_field(el.channel, &surface),
                        &self.controlled,
                    )
                })
                .collect()
        };
        Ok(Linearization {
            blocks: jacobians(&self.elements),
            minus: jacobians(self.opposite_elements()),
            eta: self.eta(),
            solver: None,
        })
    }

    /// A linearisation from a stacked Jacobian `g` given by a file (one
    /// block per control channel, in channel order).
    pub fn linearization_from(&self, g: &DMatrix<C64>) -> Result<Linearization, SimError> {
        if self.opposite.is_some() {
            return Err(ParamError::new(
                "control.jacobian_file",
                "a Jacobian file holds one polarization; control.opposite_polarization > 0 \
                 needs both (remove the file to linearise the model)",
            )
            .into());
        }
        let per = g.nrows() / self.model.channels().len().max(1);
        let blocks = (0..self.model.channels().len())
            .map(|c| g.rows(c * per, per).into_owned())
            .collect();
        Ok(Linearization {
            solver: Some(EfcSolver::new(g)?),
            blocks,
            minus: Vec::new(),
            eta: 0.0,
        })
    }

    /// The stacked Jacobian of a linearisation [√power / m]: every control
    /// channel's block, channel 0's rows first — also the Jacobian of a
    /// measurement that reads every channel of one DM state at once (a
    /// spectrometer's), its elements ordered as the estimates'
    /// (wavelength-major).
    pub fn stacked(lin: &Linearization) -> DMatrix<C64> {
        let rows: usize = lin.blocks.iter().map(|b| b.nrows()).sum();
        let cols = lin.blocks.first().map_or(0, |b| b.ncols());
        let mut g = DMatrix::zeros(rows, cols);
        let mut r0 = 0;
        for b in &lin.blocks {
            g.view_mut((r0, 0), b.shape()).copy_from(b);
            r0 += b.nrows();
        }
        g
    }

    /// The probe plan of a channel with Jacobian block `g`, given the
    /// unprobed intensities `i0` [model power units]: the amplitude is
    /// scheduled from the mean measured intensity (pixel mode) or, in fiber
    /// mode, is the smallest of the elements' own schedules.
    pub fn probe_plan(&self, g: &DMatrix<C64>, i0: &[f64]) -> ProbePlan {
        let p = &self.control.probes;
        let unit = self.unit_responses(g);
        let n = g.nrows();
        let a = if self.mode == Mode::Fiber && n > 1 {
            // Several fibxels read at once (wavelengths of a spectrometer,
            // several fibers) share the amplitude: each element's own
            // schedule, the smallest of them, so that no element is probed
            // beyond its ratio (a dim or weakly probed one would otherwise
            // drive the others into their detector's full scale). One
            // element: the same as the mean below.
            (0..n)
                .map(|j| {
                    let u = unit.iter().map(|r| r[j].norm_sqr()).sum::<f64>() / p.pairs as f64;
                    scheduled_amplitude(i0[j], u, p)
                })
                .fold(f64::INFINITY, f64::min)
        } else {
            let mean_i0 = i0.iter().sum::<f64>() / n as f64;
            let unit_int =
                unit.iter().flatten().map(|r| r.norm_sqr()).sum::<f64>() / (n * p.pairs) as f64;
            scheduled_amplitude(mean_i0, unit_int, p)
        };
        ProbePlan {
            amplitude_m: a,
            shapes: self.shapes.clone(),
            responses: unit
                .iter()
                .map(|r| r.iter().map(|v| v * a).collect())
                .collect(),
        }
    }

    /// The probe plans of a per-band plan (`[control.probes] per_band`) at
    /// linearisation `lin`, in the order they are run: the last control
    /// channel (band) first. Each is (band c, the rows of its elements in
    /// the stacked order of [`Self::stacked`], its plan
    /// [`Self::probe_plan`]`(lin.blocks[c], i0[rows])`), its amplitude
    /// scheduled from its own unprobed values; `i0` [model power units]
    /// has a value per stacked row (the unprobed spectrum).
    pub fn per_band_plans(
        &self,
        lin: &Linearization,
        i0: &[f64],
    ) -> Vec<(usize, std::ops::Range<usize>, ProbePlan)> {
        let mut start = 0;
        let mut plans: Vec<_> = (lin.blocks.iter().enumerate())
            .map(|(c, b)| {
                let rows = start..(start + b.nrows()).min(i0.len());
                start += b.nrows();
                let plan = self.probe_plan(b, &i0[rows.clone()]);
                (c, rows, plan)
            })
            .collect();
        plans.reverse();
        plans
    }

    /// The modelled responses G s_k of the elements to each unit-peak probe
    /// shape s_k (1 m peak) through the Jacobian block `g` [√power/m]:
    /// `[k][j]`, pair k, element j.
    pub fn unit_responses(&self, g: &DMatrix<C64>) -> Vec<Vec<C64>> {
        self.shapes
            .iter()
            .map(|s| {
                let sc = DVector::from_fn(self.controlled.len(), |j, _| {
                    C64::new(s[self.controlled[j]], 0.0)
                });
                (g * sc).iter().copied().collect()
            })
            .collect()
    }

    /// The unit-peak probe shapes over all actuators.
    pub fn shapes(&self) -> &[DVector<f64>] {
        &self.shapes
    }

    fn scatter(&self, du: &DVector<f64>, n: usize) -> DVector<f64> {
        let mut full = DVector::zeros(n);
        for (j, &k) in self.controlled.iter().enumerate() {
            full[k] = du[j];
        }
        full
    }

    /// The sensed elements' values [√power] at channel `c` of the model for
    /// DM surface `surface` [m]: in fiber mode from the pupil-plane modes
    /// (no propagation), in pixel mode by a vortex propagation.
    pub fn element_values(&self, c: usize, surface: &DMatrix<f64>) -> Vec<C64> {
        if let Some(x) = self
            .floor
            .as_ref()
            .and_then(|f| f.channel_values(c, surface, [0.0, 0.0]))
        {
            return x;
        }
        let e = self.model.pupil_field(c, surface);
        self.elements[c].values(&self.model.vortex().forward(&e))
    }

    /// The other polarization's fibxel values x₋ [√power] at channel `c`
    /// of the model for DM surface `surface` [m] (no propagation); `None`
    /// with one polarization.
    pub fn opposite_values(&self, c: usize, surface: &DMatrix<f64>) -> Option<Vec<C64>> {
        self.opposite
            .as_ref()
            .and_then(|o| o.floor.channel_values(c, surface, [0.0, 0.0]))
    }

    /// Model-predicted mean normalized intensity of the sensed elements after
    /// applying `u` (nonlinear model, control wavelengths; with two
    /// polarizations the total (1−η)|x₊|² + η|x₋|²).
    pub fn model_cost(&self, u: &DVector<f64>) -> f64 {
        let surface = self.model.dm().surface(u);
        let mut total = 0.0;
        let mut count = 0.0;
        let eta = self.eta();
        for el in &self.elements {
            let norm = self.norm(el.channel);
            let plus = self.element_values(el.channel, &surface);
            match self.opposite_values(el.channel, &surface) {
                Some(minus) => {
                    for (p, m) in plus.iter().zip(&minus) {
                        total += ((1.0 - eta) * p.norm_sqr() + eta * m.norm_sqr()) / norm;
                        count += 1.0;
                    }
                }
                None => {
                    for y in plus {
                        total += y.norm_sqr() / norm;
                        count += 1.0;
                    }
                }
            }
        }
        total / count
    }

    /// The solver's target for estimate `xhat`: `xhat` itself with one
    /// polarization; with two, `xhat` = [x̂₊ of every channel, x̂₋ of every
    /// channel] becomes [√(1−η) x̂₊, √η x̂₋] (the module doc).
    fn weighted_estimate(&self, xhat: &[C64]) -> Vec<C64> {
        let Some(o) = &self.opposite else {
            return xhat.to_vec();
        };
        let half = xhat.len() / 2;
        let (a, b) = ((1.0 - o.eta).sqrt(), o.eta.sqrt());
        xhat.iter()
            .enumerate()
            .map(|(i, x)| if i < half { x * a } else { x * b })
            .collect()
    }

    /// The EFC update of iteration `it` from estimate `xhat` (all channels
    /// stacked; with two polarizations every channel's x̂₊, then every
    /// channel's x̂₋): the β schedule or a search on the model, the loop gain, the
    /// stroke clip.
    pub fn control_step(
        &self,
        lin: &mut Linearization,
        command: &DVector<f64>,
        xhat: &[C64],
        it: usize,
    ) -> Result<ControlUpdate, SimError> {
        let weighted = self.weighted_estimate(xhat);
        let xhat = weighted.as_slice();
        let sched = &self.control.log10reg;
        let mut log10reg = sched[it.min(sched.len() - 1)];
        let gain = self.control.gain;
        let n = command.len();
        if let Some(cands) = self.control.log10reg_search.clone() {
            let mut best = (f64::INFINITY, log10reg);
            for l in cands {
                let du = self.scatter(&lin.solver()?.step(xhat, l, gain)?, n);
                let cost = self.model_cost(&(command + du));
                if cost < best.0 {
                    best = (cost, l);
                }
            }
            log10reg = best.1;
        }
        let du = self.scatter(&lin.solver()?.step(xhat, log10reg, gain)?, n);
        let clipped = clip_to_stroke(&(command + du), self.control.stroke_limit_nm * 1e-9);
        Ok(ControlUpdate {
            command: clipped.command,
            log10reg,
            beta: lin.solver()?.beta(log10reg),
            clipped: clipped.n_clipped,
        })
    }
}

/// The solver's matrix: the blocks `plus` stacked (one polarization, `minus`
/// empty), or √(1−η) `plus` stacked over √η `minus` stacked (two), with
/// `cols` columns [√power / m].
pub fn weighted_stack(
    plus: &[DMatrix<C64>],
    minus: &[DMatrix<C64>],
    eta: f64,
    cols: usize,
) -> DMatrix<C64> {
    let rows: usize = plus.iter().chain(minus).map(|b| b.nrows()).sum();
    let mut g = DMatrix::zeros(rows, cols);
    let mut r0 = 0;
    if minus.is_empty() {
        for b in plus {
            g.view_mut((r0, 0), b.shape()).copy_from(b);
            r0 += b.nrows();
        }
        return g;
    }
    let (a, w) = ((1.0 - eta).sqrt(), eta.sqrt());
    for (blocks, f) in [(plus, a), (minus, w)] {
        for b in blocks {
            g.view_mut((r0, 0), b.shape())
                .copy_from(&(b * C64::new(f, 0.0)));
            r0 += b.nrows();
        }
    }
    g
}
