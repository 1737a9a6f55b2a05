//! A drifting bench (the `[plant.drift]` table): a seeded random walk of
//! the truth's low-order aberrations and of its fiber's position that the
//! model does not know, one step per iteration of the loop's maintenance
//! phase ([`crate::sim::maintain`]: the dig is made on the bench at step 0,
//! then the bench drifts while the null is held).
//!
//! **The walk.** Step k draws, from one [`SeededRng`] of `seed`, for each
//! drifting Zernike mode j (Noll index, [`efc_optics::zernike`], over the
//! entrance pupil of diameter D) a coefficient change σ_z·N(0, 1) [nm of
//! wavefront, i.e. optical path: the phase 2π·OPD/λ], then the fiber's
//! position change σ_f·N(0, 1) in x and then in y [λ0/D]. The same seed
//! gives the same walk, bit for bit. The state after k steps is
//! ([`Drift::coefficients_nm`], [`Drift::fiber_offset_lam0_d`]).
//!
//! **Where it enters the truth.** A wavefront OPD d adds the phase 2π d/λ to
//! the pupil field, which is the phase 4π s/λ of a DM surface s = d/2: the
//! drift's [`Drift::surface_m`] is added to the truth's DM surface (the
//! pupil field's only DM-dependent term), exactly, at every wavelength. A
//! moved fiber has a new mode, so its pupil-plane modes are recomputed
//! ([`displaced_floor`], the bench's own adjoint chain with the mode at the
//! moved position): no linearisation. The model never sees either.
//!
//! **What the model may know** ([`drift_field_variance`]): the rms steps of
//! the table (a lab knows its drift rate roughly) and the model's own
//! sensitivity of each fibxel to the drifting modes and to the fiber's
//! position give the expected field change per step E|δx|², the EKF's drift
//! process noise.

use efc_optics::chain::lyot_mode;
use efc_optics::rng::SeededRng;
use efc_optics::zernike::{noll_to_nm, zernike_map};
use efc_optics::{Bench, C64, FiberFloor, Field, FloorError, LinearOperator, ParamError};
use nalgebra::DMatrix;
use serde::{Deserialize, Serialize};

/// The default drifting modes: Noll 2–11 (tip, tilt, defocus, astigmatism,
/// coma, trefoil, spherical).
fn default_modes() -> Vec<usize> {
    (2..=11).collect()
}

/// The `[plant.drift]` table: the rms steps of the random walk, per
/// maintenance iteration (absent, or both steps 0: no drift).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DriftParams {
    /// Seed of the walk (the same seed gives the same drift).
    pub seed: u64,
    /// Noll indices of the drifting Zernike modes (default 2–11; piston
    /// is not an aberration and is refused).
    #[serde(default = "default_modes")]
    pub zernike_modes: Vec<usize>,
    /// RMS step of each mode's coefficient per maintenance iteration [nm of wavefront
    /// OPD; a coefficient a gives a map of RMS a over the pupil].
    #[serde(default)]
    pub zernike_step_nm: f64,
    /// RMS step of the fiber's position per axis per maintenance iteration [λ0/D].
    #[serde(default)]
    pub fiber_step_lam0_d: f64,
    /// Bench time between two steps of the walk on the bus [s]: efc-plant
    /// steps it on its own clock while the daemons run (in process a step
    /// is one maintenance iteration, whatever this says). Default 0.1 s,
    /// about one iteration of the bus loop with 9 DM states of 10 ms.
    #[serde(default = "default_step_period_s")]
    pub step_period_s: f64,
}

/// The default bench time between two steps of the walk on the bus [s].
fn default_step_period_s() -> f64 {
    0.1
}

impl DriftParams {
    /// Check the values (each error names its key under `[plant.drift]`).
    pub fn validate(&self) -> Result<(), ParamError> {
        if !(self.zernike_step_nm.is_finite() && (0.0..=10.0).contains(&self.zernike_step_nm)) {
            return Err(ParamError::new(
                "zernike_step_nm",
                format!("must be in [0, 10] nm, got {}", self.zernike_step_nm),
            ));
        }
        if !(self.step_period_s.is_finite() && (1e-3..=3600.0).contains(&self.step_period_s)) {
            return Err(ParamError::new(
                "step_period_s",
                format!("must be in [0.001, 3600] s, got {}", self.step_period_s),
            ));
        }
        if !(self.fiber_step_lam0_d.is_finite() && (0.0..=0.1).contains(&self.fiber_step_lam0_d)) {
            return Err(ParamError::new(
                "fiber_step_lam0_d",
                format!("must be in [0, 0.1] λ0/D, got {}", self.fiber_step_lam0_d),
            ));
        }
        for (i, &j) in self.zernike_modes.iter().enumerate() {
            if !(2..=66).contains(&j) {
                return Err(ParamError::new(
                    format!("zernike_modes[{i}]"),
                    format!("a Noll index in 2..=66 (1 is piston), got {j}"),
                ));
            }
            if self.zernike_modes[..i].contains(&j) {
                return Err(ParamError::new(
                    format!("zernike_modes[{i}]"),
                    format!("mode {j} is listed twice"),
                ));
            }
        }
        Ok(())
    }

    /// Whether anything drifts (a non-zero step).
    pub fn is_active(&self) -> bool {
        (self.zernike_step_nm > 0.0 && !self.zernike_modes.is_empty())
            || self.fiber_step_lam0_d > 0.0
    }
}

/// The walk's state (see the module doc).
#[derive(Clone, Debug)]
pub struct Drift {
    params: DriftParams,
    rng: SeededRng,
    /// Unit-RMS map of each drifting mode on the pupil grid.
    maps: Vec<DMatrix<f64>>,
    /// Coefficient of each mode [nm of OPD].
    coefficients_nm: Vec<f64>,
    /// The fiber's offset from its undrifted position [λ0/D].
    fiber_offset_lam0_d: [f64; 2],
    /// The DM-surface equivalent of the OPD, Σ a_j Z_j / 2 [m].
    surface_m: DMatrix<f64>,
    steps: usize,
}

impl Drift {
    /// The undrifted state (step 0) of `params` on the pupil grid of
    /// `bench` (checked: [`DriftParams::validate`]).
    pub fn new(params: &DriftParams, bench: &Bench) -> Result<Self, ParamError> {
        params.validate()?;
        let grid = *bench.grid();
        let maps = params
            .zernike_modes
            .iter()
            .map(|&j| zernike_map(j, &grid, 1.0))
            .collect();
        Ok(Drift {
            params: params.clone(),
            rng: SeededRng::new(params.seed),
            maps,
            coefficients_nm: vec![0.0; params.zernike_modes.len()],
            fiber_offset_lam0_d: [0.0, 0.0],
            surface_m: DMatrix::zeros(grid.n, grid.n),
            steps: 0,
        })
    }

    /// The table the walk was made from.
    pub fn params(&self) -> &DriftParams {
        &self.params
    }

    /// One step of the walk; returns whether the fiber moved.
    pub fn step(&mut self) -> bool {
        let sz = self.params.zernike_step_nm;
        for a in &mut self.coefficients_nm {
            *a += sz * self.rng.normal();
        }
        let sf = self.params.fiber_step_lam0_d;
        for v in &mut self.fiber_offset_lam0_d {
            *v += sf * self.rng.normal();
        }
        self.steps += 1;
        let mut s = DMatrix::zeros(self.surface_m.nrows(), self.surface_m.ncols());
        for (a, z) in self.coefficients_nm.iter().zip(&self.maps) {
            s += z * (a * 1e-9 / 2.0);
        }
        self.surface_m = s;
        sf > 0.0
    }

    /// Steps taken.
    pub fn steps(&self) -> usize {
        self.steps
    }

    /// Coefficient of each mode of [`DriftParams::zernike_modes`] [nm of OPD].
    pub fn coefficients_nm(&self) -> &[f64] {
        &self.coefficients_nm
    }

    /// The fiber's offset from its undrifted position (x, y) [λ0/D].
    pub fn fiber_offset_lam0_d(&self) -> [f64; 2] {
        self.fiber_offset_lam0_d
    }

    /// The drift's OPD as a DM surface [m] (half the wavefront OPD), to add
    /// to the truth's DM surface.
    pub fn surface_m(&self) -> &DMatrix<f64> {
        &self.surface_m
    }
}

/// The Lyot modes b = Rᴴ 1 of `bench`'s fibers moved by `offset` [λ0/D]
/// (each fiber's read-out with its mode at the moved position), per
/// channel.
pub fn displaced_lyot_modes(bench: &Bench, offset: [f64; 2]) -> Vec<Vec<Field>> {
    (0..bench.channels().len())
        .map(|c| {
            (0..bench.params().fibers.len())
                .filter_map(|f| bench.displaced_mode(c, f, offset))
                .map(|mode| lyot_mode(&bench.fiber_readout(c, &mode)))
                .collect()
        })
        .collect()
}

/// The pupil-plane modes of `bench`'s fibers moved by `offset` [λ0/D],
/// per channel: Vᴴ b of [`displaced_lyot_modes`] (the chain
/// [`Bench::with_aberrations`] builds its modes with).
pub fn displaced_modes(bench: &Bench, offset: [f64; 2]) -> Vec<Vec<Field>> {
    displaced_lyot_modes(bench, offset)
        .into_iter()
        .map(|list| list.iter().map(|b| bench.vortex().adjoint(b)).collect())
        .collect()
}

/// The fibxels of `bench` with its fibers moved by `offset` [λ0/D] (a
/// [`FiberFloor`] of [`displaced_modes`]).
pub fn displaced_floor(bench: &Bench, offset: [f64; 2]) -> Result<FiberFloor, FloorError> {
    FiberFloor::from_modes(bench, &displaced_modes(bench, offset))
}

/// The expected field change per drift step, E|δx|² [√power² = power],
/// of each channel's fibxels on the model `bench` (its fibxels `floor`) at
/// DM surface `surface` [m], maximised over a channel's fibers: the
/// sensitivities ∂x/∂a_j to each drifting mode's coefficient and ∂x/∂p to
/// the fiber's position, by central differences (steps 0.01 nm and
/// 1e-3 λ0/D; relative error O(step²) ≈ 1e-8), weighed with the table's
/// step variances. Empty if the surface is not on the bench's grid.
pub fn drift_field_variance(
    params: &DriftParams,
    bench: &Bench,
    floor: &FiberFloor,
    surface: &DMatrix<f64>,
) -> Result<Vec<f64>, FloorError> {
    let grid = *bench.grid();
    let n_ch = bench.channels().len();
    let mut var: Vec<Vec<f64>> = vec![Vec::new(); n_ch];
    let add = |var: &mut Vec<Vec<f64>>, plus: Vec<Vec<C64>>, minus: Vec<Vec<C64>>, h: f64, s2| {
        for (c, (p, m)) in plus.iter().zip(&minus).enumerate() {
            let v = &mut var[c];
            v.resize(p.len(), 0.0);
            for (k, (a, b)) in p.iter().zip(m).enumerate() {
                v[k] += s2 * ((a - b) / (2.0 * h)).norm_sqr();
            }
        }
    };
    if params.zernike_step_nm > 0.0 {
        let h = 0.01; // nm
        for &j in &params.zernike_modes {
            if noll_to_nm(j).is_none() {
                continue;
            }
            let dz = zernike_map(j, &grid, 1.0) * (h * 1e-9 / 2.0);
            let plus = floor.values(&(surface + &dz), [0.0, 0.0]);
            let minus = floor.values(&(surface - &dz), [0.0, 0.0]);
            add(&mut var, plus, minus, h, params.zernike_step_nm.powi(2));
        }
    }
    if params.fiber_step_lam0_d > 0.0 {
        let h = 1e-3; // λ0/D
        for axis in 0..2 {
            let mut d = [0.0, 0.0];
            d[axis] = h;
            let plus = displaced_floor(bench, d)?.values(surface, [0.0, 0.0]);
            d[axis] = -h;
            let minus = displaced_floor(bench, d)?.values(surface, [0.0, 0.0]);
            add(&mut var, plus, minus, h, params.fiber_step_lam0_d.powi(2));
        }
    }
    Ok(var
        .into_iter()
        .map(|v| v.into_iter().fold(0.0, f64::max))
        .collect())
}
