//! The true bench of a simulation (what efc-plant computes): the config's
//! `[plant]` errors (efc-wfsc's [`PlantParams`], with its rules and the
//! actuator gain draw the in-process loop shares) on top of the model, plus two limits of the paper's lab
//! (§7.4) that the model does not know: vortex leakage and the second
//! circular polarization, which sees the opposite charge.
//!
//! For a DM command and a tip-tilt position it gives the light the
//! detectors receive: the power coupled into each fiber relative to P0 and
//! the camera irradiance relative to the non-coronagraphic peak, both
//! weighted over the plant's band.
//!
//! Physics: the pupil field E (the truth's aberrations, the DM surface with
//! the actuator gain errors, the TTM tilt phase 2π(λ0/λ)(tip·x + tilt·y))
//! reaches the Lyot plane as √(1−ε)·V_l(E) + √ε·E, where ε is the leaked
//! intensity fraction (a retardance error passes part of the beam
//! unmodulated). A fraction η of the light is in the other circular
//! polarization, which sees V_−l (η = ½ for unpolarized light, small behind
//! circular polarizers); the detectors add the intensities:
//! I = (1−η)|x_+|² + η|x_−|².
//!
//! The fiber powers need no propagation: a fibxel with leakage is
//! ⟨b, √(1−ε) V_l E + √ε E⟩ = ⟨√(1−ε) V_lᴴ b + √ε b, E⟩ with b the fiber's
//! Lyot mode, so each fiber, wavelength and polarization has one pupil-plane
//! mode (built once, with V_l and with V_−l) and [`Plant::fiber_power`] is
//! their inner products with the pupil field ([`FiberFloor`]). The camera
//! image ([`Plant::camera`]) propagates; [`Plant::light`] gives both, and
//! [`Plant::fiber_power_propagated`] the fiber powers by propagation (the
//! reference the fast path is tested against).
//!
//! Drift (`[plant.drift]`, efc-wfsc's [`Drift`]): the same seeded walk as
//! the in-process loop's, stepped by [`Plant::step_drift`]; its OPD is
//! added to the DM surface ([`Plant::surface`]) and a moved fiber's modes
//! are rebuilt as above from its moved Lyot mode. (The daemon does not step
//! it yet: over the bus the plant stays at step 0, the static bench.)

use efc_optics::rng::SeededRng;
use efc_optics::{
    Band, Bench, BenchParams, C64, FiberFloor, Field, FloorError, LinearOperator, Vortex,
    opposite_vortex, polarized_modes, polarized_modes_of,
};
use efc_wfsc::drift::{Drift, displaced_lyot_modes};
use efc_wfsc::plant::PlantParams;
use nalgebra::{DMatrix, DVector};

/// Errors building the plant.
#[derive(Debug, thiserror::Error)]
pub enum PlantError {
    /// The truth bench could not be built.
    #[error("the plant's optics: {0}")]
    Optics(#[from] efc_optics::BenchError),
    /// The fiber modes do not fit the truth bench (a bug, not an input).
    #[error("the plant's fiber modes: {0}")]
    Modes(#[from] FloorError),
    /// A parameter is out of range (key and reason).
    #[error("plant.{key}: {reason}")]
    Param {
        /// The key under `[plant]`.
        key: String,
        /// Why.
        reason: String,
    },
}

/// The light of one bench state.
#[derive(Debug, Clone, PartialEq)]
pub struct Light {
    /// Power coupled into each fiber relative to P0 (= SMF NI, band-weighted).
    pub fiber_power: Vec<f64>,
    /// Camera irradiance relative to the non-coronagraphic peak, row-major, row 0 at the bottom.
    pub camera: Vec<f64>,
    /// Camera width and height [px].
    pub camera_size: usize,
}

/// The true bench.
pub struct Plant {
    truth: Bench,
    opposite: Option<(Vortex, f64)>,
    leakage: f64,
    gains: DVector<f64>,
    lambda0_m: f64,
    /// Per wavelength: the pupil-plane mode of every fiber in the first
    /// polarization, then (with η > 0) in the other one.
    floor: FiberFloor,
    /// The truth's drift (`[plant.drift]` with a non-zero step).
    drift: Option<Drift>,
}

impl Plant {
    /// The truth for the `model` optics, evaluated over `band`, with the
    /// `[plant]` errors; `seed` draws the actuator gain errors exactly as
    /// `efcctl simulate` does for the same seed.
    pub fn new(
        model: &BenchParams,
        band: &Band,
        plant: &PlantParams,
        seed: u64,
    ) -> Result<Self, PlantError> {
        plant.validate().map_err(|e| PlantError::Param {
            key: e.key,
            reason: e.reason,
        })?;
        let truth = plant.truth_bench(model, band)?;
        let eta = plant.opposite_polarization;
        let opposite = (eta > 0.0).then(|| (opposite_vortex(&truth), eta));
        // The pupil-plane modes of the module doc (shared with the
        // in-process loop's truth, efc-wfsc's `Simulation`).
        let modes = polarized_modes(
            &truth,
            opposite.as_ref().map(|o| &o.0),
            plant.vortex_leakage,
        );
        let floor = FiberFloor::from_modes(&truth, &modes)?;
        let gains = plant.actuator_gains(truth.dm().n_actuators(), &mut SeededRng::new(seed));
        let drift = match plant.drift.as_ref().filter(|d| d.is_active()) {
            Some(d) => Some(Drift::new(d, &truth).map_err(|e| PlantError::Param {
                key: format!("drift.{}", e.key),
                reason: e.reason,
            })?),
            None => None,
        };
        Ok(Plant {
            lambda0_m: model.lambda0_nm * 1e-9,
            truth,
            opposite,
            leakage: plant.vortex_leakage,
            gains,
            floor,
            drift,
        })
    }

    /// One step of the drift (none: nothing); a moved fiber's modes are
    /// rebuilt (both polarizations, with the leakage).
    pub fn step_drift(&mut self) -> Result<(), PlantError> {
        let Some(d) = self.drift.as_mut() else {
            return Ok(());
        };
        if d.step() {
            let moved = displaced_lyot_modes(&self.truth, d.fiber_offset_lam0_d());
            let opposite = self.opposite.as_ref().map(|o| &o.0);
            let modes = polarized_modes_of(&self.truth, opposite, self.leakage, Some(&moved));
            self.floor = FiberFloor::from_modes(&self.truth, &modes)?;
        }
        Ok(())
    }

    /// The bench time between two steps of the drift on the bus [s]
    /// (`[plant.drift] step_period_s`); None without drift.
    pub fn drift_period_s(&self) -> Option<f64> {
        self.drift.as_ref().map(|d| d.params().step_period_s)
    }

    /// The truth bench (its optics, without leakage and polarization).
    pub fn bench(&self) -> &Bench {
        &self.truth
    }

    /// Number of DM actuators.
    pub fn n_actuators(&self) -> usize {
        self.gains.len()
    }

    /// The truth's DM surface [m] for commanded heights `heights_m` [m]
    /// (with the actuator gain errors), plus the drift's OPD as a surface.
    pub fn surface(&self, heights_m: &[f64]) -> DMatrix<f64> {
        let u = DVector::from_column_slice(heights_m).component_mul(&self.gains);
        let s = self.truth.dm().surface(&u);
        match &self.drift {
            Some(d) => s + d.surface_m(),
            None => s,
        }
    }

    /// The light for DM heights `heights_m` [m] (all actuators) and TTM
    /// position `tip_tilt` [λ0/D]: [`Plant::fiber_power`] and [`Plant::camera`].
    pub fn light(&self, heights_m: &[f64], tip_tilt: [f64; 2]) -> Light {
        let surface = self.surface(heights_m);
        let (camera, camera_size) = self.camera_of(&surface, tip_tilt);
        Light {
            fiber_power: self.fiber_power_of(&surface, tip_tilt),
            camera,
            camera_size,
        }
    }

    /// The power coupled into each fiber relative to P0 (band-weighted, both
    /// polarizations, leakage) for DM heights `heights_m` [m] and TTM
    /// position `tip_tilt` [λ0/D], from the pupil-plane modes: no propagation.
    pub fn fiber_power(&self, heights_m: &[f64], tip_tilt: [f64; 2]) -> Vec<f64> {
        self.fiber_power_of(&self.surface(heights_m), tip_tilt)
    }

    /// [`Plant::fiber_power`] of the truth's DM surface `surface` [m] (from
    /// [`Plant::surface`]).
    pub fn fiber_power_of(&self, surface: &DMatrix<f64>, tip_tilt: [f64; 2]) -> Vec<f64> {
        self.fiber_powers_of(surface, tip_tilt).0
    }

    /// The fiber powers of [`Plant::fiber_power_of`] (band-weighted, per
    /// fiber) and per wavelength of the band: `n_wavelengths × n_fibers`
    /// SMF NI (each relative to its wavelength's P0, both polarizations),
    /// wavelength-major — what a spectrometer behind each fiber sees
    /// before its throughput.
    pub fn fiber_powers_of(
        &self,
        surface: &DMatrix<f64>,
        tip_tilt: [f64; 2],
    ) -> (Vec<f64>, Vec<f64>) {
        let n_fibers = self.truth.channels()[0].lyot_modes.len();
        let n_wl = self.truth.channels().len();
        let mut fiber_power = vec![0.0; n_fibers];
        let mut per_wavelength = vec![0.0; n_fibers * n_wl];
        let eta = self.opposite.as_ref().map_or(0.0, |o| o.1);
        for (c, (ch, x)) in self
            .truth
            .channels()
            .iter()
            .zip(self.floor.values(surface, tip_tilt))
            .enumerate()
        {
            for (k, x) in x.iter().enumerate() {
                let share = if k < n_fibers { 1.0 - eta } else { eta };
                let ni = share * x.norm_sqr() / ch.p0;
                fiber_power[k % n_fibers] += ch.weight * share * x.norm_sqr() / ch.p0;
                per_wavelength[c * n_fibers + k % n_fibers] += ni;
            }
        }
        (fiber_power, per_wavelength)
    }

    /// The band's wavelengths [m] and weights (Σ = 1), in the order of
    /// [`Plant::fiber_powers_of`]'s per-wavelength blocks.
    pub fn band(&self) -> (Vec<f64>, Vec<f64>) {
        self.truth
            .channels()
            .iter()
            .map(|ch| (ch.wavelength_m, ch.weight))
            .unzip()
    }

    /// [`Plant::fiber_power`] by propagating the pupil field through the
    /// vortices (the reference of the fast path; a vortex propagation per
    /// wavelength and polarization).
    pub fn fiber_power_propagated(&self, heights_m: &[f64], tip_tilt: [f64; 2]) -> Vec<f64> {
        let surface = self.surface(heights_m);
        let mut fiber_power = vec![0.0; self.truth.channels()[0].lyot_modes.len()];
        for (c, ch) in self.truth.channels().iter().enumerate() {
            for (lyot, share) in self.lyot_fields(c, &surface, tip_tilt) {
                for (f, x) in self.truth.fibxels(c, &lyot).iter().enumerate() {
                    fiber_power[f] += ch.weight * share * x.norm_sqr() / ch.p0;
                }
            }
        }
        fiber_power
    }

    /// The camera irradiance relative to the non-coronagraphic peak,
    /// row-major, row 0 at the bottom, and the camera's width [px], for DM
    /// heights `heights_m` [m] and TTM position `tip_tilt` [λ0/D].
    pub fn camera(&self, heights_m: &[f64], tip_tilt: [f64; 2]) -> (Vec<f64>, usize) {
        self.camera_of(&self.surface(heights_m), tip_tilt)
    }

    /// [`Plant::camera`] of the truth's DM surface `surface` [m] (from
    /// [`Plant::surface`]).
    pub fn camera_of(&self, surface: &DMatrix<f64>, tip_tilt: [f64; 2]) -> (Vec<f64>, usize) {
        let cam_n = self.truth.channels()[0].camera.output().n;
        let mut camera = DMatrix::<f64>::zeros(cam_n, cam_n);
        for (c, ch) in self.truth.channels().iter().enumerate() {
            for (mut lyot, share) in self.lyot_fields(c, surface, tip_tilt) {
                lyot.mul_real(self.truth.lyot_stop());
                let img = self.truth.camera_field(c, &lyot).intensity();
                camera += img * (ch.weight * share / ch.peak);
            }
        }
        // DMatrix is column-major with [row][col] = [y][x]: emit row-major.
        let camera = (0..cam_n)
            .flat_map(|i| (0..cam_n).map(move |j| (i, j)))
            .map(|(i, j)| camera[(i, j)])
            .collect();
        (camera, cam_n)
    }

    /// The unstopped Lyot-plane field of each polarization at channel `c`
    /// (with the leaked beam) and its share of the light.
    fn lyot_fields(
        &self,
        c: usize,
        surface: &DMatrix<f64>,
        tip_tilt: [f64; 2],
    ) -> Vec<(Field, f64)> {
        let ch = &self.truth.channels()[c];
        let mut e = self.truth.pupil_field(c, surface);
        if tip_tilt != [0.0, 0.0] {
            let k = 2.0 * std::f64::consts::PI * self.lambda0_m / ch.wavelength_m;
            let g = e.grid;
            for i in 0..g.n {
                for j in 0..g.n {
                    let phase = k * (tip_tilt[0] * g.x(j) + tip_tilt[1] * g.y(i));
                    e.data[(i, j)] *= C64::from_polar(1.0, phase);
                }
            }
        }
        let (a, b) = ((1.0 - self.leakage).sqrt(), self.leakage.sqrt());
        let eta = self.opposite.as_ref().map_or(0.0, |o| o.1);
        let mut polarizations: Vec<(Field, f64)> =
            vec![(self.truth.vortex().forward(&e), 1.0 - eta)];
        if let Some((v, eta)) = &self.opposite {
            polarizations.push((v.forward(&e), *eta));
        }
        if self.leakage > 0.0 {
            for (lyot, _) in &mut polarizations {
                lyot.data.zip_apply(&e.data, |l, p| *l = *l * a + p * b);
            }
        }
        polarizations
    }
}
