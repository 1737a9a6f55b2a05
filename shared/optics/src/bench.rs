//! The bench model: DM surface → pupil field → vortex → Lyot stop → fibxels
//! and camera fields, per wavelength.
//!
//! The train is a chain of the element operators of this crate
//! ([`crate::chain`]):
//!
//! E_pup = A (1 + a) e^{iβ λ0/λ} e^{i 4π s/λ}  →  V (vortex)  →  L (Lyot stop)
//! →  F_λ (MFT to the focal plane, λ0/D units)  →  ⟨Ψ, ·⟩ (fiber overlap).
//!
//! Fibxels are evaluated in the Lyot plane with the back-propagated mode
//! b = L F_λᴴ Ψ, the adjoint of the fiber read-out (Parseval:
//! ⟨Ψ, F_λ L E⟩ = ⟨b, E⟩), precomputed per fiber and wavelength, so one
//! fibxel costs one vortex propagation and an inner product. The pupil-plane
//! adjoint Cᴴ Ψ = Vᴴ b is the whole train's adjoint, also precomputed: the
//! Jacobian of a fibxel with respect to the actuators at any linearisation
//! point is then conj(Lᴴ_E Cᴴ Ψ) = (4π i/λ) Dᴴ(conj(Cᴴ Ψ) · E_pup), one DM
//! adjoint ([`crate::dm::LinearizedDm`]).

use crate::aberrations::{power_law_map, scale_to_rms};
use crate::chain::{ONE, fiber_readout, lyot_mode};
use crate::dm::Dm;
use crate::fiber::FiberMode;
use crate::grid::{C64, Field, Grid};
use crate::mft::Mft;
use crate::operator::LinearOperator;
use crate::params::{AberrationParams, Band, BenchParams, ParamError};
use crate::stops::{Stop, circle, lyot_stop};
use crate::vortex::Vortex;
use nalgebra::{DMatrix, DVector};

/// Errors building a bench.
#[derive(Debug, thiserror::Error)]
pub enum BenchError {
    /// A parameter is out of range.
    #[error("invalid parameter {0}")]
    Param(#[from] ParamError),
    /// A supplied aberration map does not match the pupil grid.
    #[error("{what} map is {rows}×{cols} but the pupil grid is {n}×{n} (optics.pupil_samples)")]
    MapShape {
        /// Which map.
        what: &'static str,
        /// Its rows.
        rows: usize,
        /// Its columns.
        cols: usize,
        /// Pupil samples across.
        n: usize,
    },
    /// A supplied map has a non-finite value.
    #[error("{what} map has a non-finite value at row {row}, column {col}")]
    NonFinite {
        /// Which map.
        what: &'static str,
        /// Row of the first bad value.
        row: usize,
        /// Column of the first bad value.
        col: usize,
    },
}

/// Static pupil-plane aberrations on the pupil grid.
#[derive(Clone, Debug, PartialEq)]
pub struct Aberrations {
    /// Phase [rad] at λ0 (scales as λ0/λ).
    pub phase_rad: DMatrix<f64>,
    /// Fractional amplitude a (field × (1 + a)); achromatic.
    pub amplitude: DMatrix<f64>,
}

impl Aberrations {
    /// No aberrations on an `n × n` pupil grid.
    pub fn none(n: usize) -> Self {
        Aberrations {
            phase_rad: DMatrix::zeros(n, n),
            amplitude: DMatrix::zeros(n, n),
        }
    }

    /// The maps described by `params.aberrations` on its pupil grid: the
    /// seeded PSD maps plus the measured ones (see [`Aberrations::of`]).
    pub fn generate(params: &BenchParams) -> Result<Self, BenchError> {
        Self::of(&params.aberrations, params.pupil_samples, params.lambda0_nm)
            .map_err(|e| BenchError::Param(e.prefixed("aberrations")))
    }

    /// The maps of `ab` on the pupil grid of `n` samples, λ0 = `lambda0_nm`
    /// [nm]: phase = Σ 4π s/λ0 over the seeded surfaces + the measured
    /// `phase_map` at λ0; amplitude a = the seeded `amplitude` map + the
    /// measured `amplitude_map` (each resampled as [`crate::measured`]
    /// says). A measured map that was not read is an error (its key
    /// relative to the aberrations' table).
    pub fn of(ab: &AberrationParams, n: usize, lambda0_nm: f64) -> Result<Self, ParamError> {
        let grid = Grid::pupil(n);
        let pupil = circle(&grid, 1.0, 0.0, 0.0);
        let lambda0 = lambda0_nm * 1e-9;
        let mut phase = DMatrix::zeros(n, n);
        for s in &ab.surfaces {
            let surf = power_law_map(&s.psd(), &grid, &pupil);
            phase += surf * (4.0 * std::f64::consts::PI / lambda0);
        }
        if let Some(m) = &ab.phase_map {
            phase += m.phase_rad("phase_map", n, lambda0_nm)?;
        }
        let mut amplitude = match &ab.amplitude {
            Some(a) => power_law_map(&a.psd(), &grid, &pupil),
            None => DMatrix::zeros(n, n),
        };
        if let Some(m) = &ab.amplitude_map {
            amplitude += m.amplitude("amplitude_map", n)?;
        }
        Ok(Aberrations {
            phase_rad: phase,
            amplitude,
        })
    }

    /// These maps plus `other`'s (phase and fractional amplitude summed),
    /// on the same grid.
    pub fn plus(mut self, other: &Aberrations) -> Self {
        self.phase_rad += &other.phase_rad;
        self.amplitude += &other.amplitude;
        self
    }

    /// Check shapes against a pupil grid of `n` samples and finiteness.
    pub fn check(&self, n: usize) -> Result<(), BenchError> {
        for (what, m) in [("phase", &self.phase_rad), ("amplitude", &self.amplitude)] {
            if m.nrows() != n || m.ncols() != n {
                return Err(BenchError::MapShape {
                    what,
                    rows: m.nrows(),
                    cols: m.ncols(),
                    n,
                });
            }
            if let Some(k) = m.iter().position(|v| !v.is_finite()) {
                // Column-major storage: k = col·n + row.
                return Err(BenchError::NonFinite {
                    what,
                    row: k % n,
                    col: k / n,
                });
            }
        }
        Ok(())
    }

    /// Remove piston and rescale the phase to `rms` [rad] over `pupil`.
    pub fn rescale_phase(&mut self, pupil: &DMatrix<f64>, rms: f64) {
        scale_to_rms(&mut self.phase_rad, pupil, rms);
    }
}

/// One wavelength of the model: everything that does not depend on the DM.
#[derive(Clone, Debug)]
pub struct Channel {
    /// Wavelength [m].
    pub wavelength_m: f64,
    /// Weight in the band (Σ = 1).
    pub weight: f64,
    /// s = λ0/λ.
    pub scale: f64,
    /// Aberrated pupil field with a flat DM.
    pub pupil_field: Field,
    /// Each fiber's mode Ψ_f sampled at this wavelength, per fiber.
    pub fiber_modes: Vec<FiberMode>,
    /// Back-propagated, stopped mode b_f = L F_λᴴ Ψ_f in the Lyot plane, per fiber.
    pub lyot_modes: Vec<Field>,
    /// Pupil-plane adjoint Cᴴ Ψ_f = Vᴴ b_f, per fiber (for Jacobians).
    pub pupil_modes: Vec<Field>,
    /// The same mode centred on the optical axis (for P0), in the Lyot plane.
    pub lyot_mode_on_axis: Field,
    /// P0: power coupled into the fiber centred on the non-coronagraphic PSF.
    pub p0: f64,
    /// Peak intensity of the non-coronagraphic PSF (on axis).
    pub peak: f64,
    /// Total non-coronagraphic power through the Lyot stop, ∫ L |E|² da:
    /// an edge sample of grey transmission L (its area fraction inside the
    /// stop) passes the fraction L of its power, as a continuous aperture
    /// does (not L², the power of the discrete field L·E).
    pub total_power: f64,
    /// Aperture-window MFT at each fiber (camera sampling).
    pub aperture_at_fiber: Vec<Mft>,
    /// Aperture-window MFT on axis (camera sampling).
    pub aperture_on_axis: Mft,
    /// Σ of the non-coronagraphic intensity over the on-axis aperture.
    pub aperture_ref_sum: f64,
    /// MFT Lyot plane → camera grid.
    pub camera: Mft,
}

/// The bench model (see the module doc).
#[derive(Clone, Debug)]
pub struct Bench {
    params: BenchParams,
    grid: Grid,
    pupil: DMatrix<f64>,
    stop: Stop,
    dm: Dm,
    vortex: Vortex,
    channels: Vec<Channel>,
    aperture_mask: DMatrix<f64>,
}

/// What the bench produces for one DM surface at one wavelength.
#[derive(Clone, Debug)]
pub struct ChannelOutput {
    /// Fibxels x_f = ∫ conj(Ψ_f) E da, per fiber [√(power)].
    pub fibxels: Vec<C64>,
    /// Lyot-plane field after the stop.
    pub lyot: Field,
}

/// Normalized intensities at one wavelength (paper §4, docs/ARCHITECTURE.md §9).
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct NormalizedIntensities {
    /// SMF NI per fiber: |x|² / P0.
    pub smf: Vec<f64>,
    /// Pixel-aperture NI per fiber: Σ I over the aperture at the fiber / the
    /// same sum centred on the non-coronagraphic PSF.
    pub pixel_aperture: Vec<f64>,
    /// Mean NI in the aperture disc at each fiber: mean I / non-coronagraphic peak.
    pub mean_disc: Vec<f64>,
}

/// Window samples for aperture MFTs of radius `r` at `ppl` pixels per λ0/D.
fn aperture_samples(r: f64, ppl: f64) -> usize {
    2 * ((r * ppl).ceil() as usize + 2)
}

impl Bench {
    /// Build the bench for `band` with aberrations drawn from the parameters.
    pub fn new(params: &BenchParams, band: &Band) -> Result<Self, BenchError> {
        params.validate()?;
        let ab = Aberrations::generate(params)?;
        Self::with_aberrations(params, band, &ab)
    }

    /// Build the bench for `band` with the given aberration maps.
    pub fn with_aberrations(
        params: &BenchParams,
        band: &Band,
        ab: &Aberrations,
    ) -> Result<Self, BenchError> {
        params.validate()?;
        let n = params.pupil_samples;
        ab.check(n)?;
        let grid = Grid::pupil(n);
        let pupil = circle(&grid, 1.0, 0.0, 0.0);
        let stop = Stop::new(grid, lyot_stop(&params.coronagraph.lyot, &grid));
        let dm = Dm::new(&params.dm, grid);
        let vortex = Vortex::new(&params.coronagraph.vortex, grid);
        let lambda0 = params.lambda0_nm * 1e-9;
        let ppl = params.camera.pixels_per_lam0_d;
        let r_ap = params.metrics.aperture_radius_lam0_d;
        let n_ap = aperture_samples(r_ap, ppl);
        let ap_grid0 = Grid::pixel_centered_at(n_ap, 1.0 / ppl, 0.0, 0.0);
        let aperture_mask = ap_grid0.map(|x, y| if x.hypot(y) <= r_ap { 1.0 } else { 0.0 });
        let cam_grid = Grid::pixel_centered_at(params.camera.n_pixels, 1.0 / ppl, 0.0, 0.0);
        let mut channels = Vec::with_capacity(band.wavelengths_m.len());
        for (&wl, &weight) in band.wavelengths_m.iter().zip(&band.weights) {
            let scale = lambda0 / wl;
            let pupil_field = Field {
                grid,
                data: DMatrix::from_fn(n, n, |i, j| {
                    C64::from_polar(
                        pupil[(i, j)] * (1.0 + ab.amplitude[(i, j)]),
                        ab.phase_rad[(i, j)] * scale,
                    )
                }),
            };
            // Per fiber, the train's adjoint of 1 in the Lyot and pupil planes.
            // Each fiber's mode at this wavelength (a Gaussian is the same
            // at every λ; a step-index mode is that of V(λ)).
            let mut fiber_modes = Vec::with_capacity(params.fibers.len());
            let mut lyot_modes = Vec::with_capacity(params.fibers.len());
            let mut pupil_modes = Vec::with_capacity(params.fibers.len());
            for (i, fiber) in params.fibers.iter().enumerate() {
                let mode = FiberMode::at_wavelength(fiber, params.lambda0_nm, wl)
                    .map_err(|e| e.prefixed(&format!("fibers[{i}]")))?;
                let (b, p) = (&vortex)
                    .then(fiber_readout(&stop, &mode, scale))
                    .adjoint_stages(&ONE);
                lyot_modes.push(b);
                pupil_modes.push(p);
                fiber_modes.push(mode);
            }
            // P0's mode: fiber 0's fundamental mode, on axis.
            let on_axis = FiberMode::at_wavelength(
                &params.fibers[0].reference_on_axis(),
                params.lambda0_nm,
                wl,
            )
            .map_err(|e| e.prefixed("fibers[0]"))?;
            let lyot_mode_on_axis = lyot_mode(&fiber_readout(&stop, &on_axis, scale));
            let noncoro = stop.forward(&pupil_field);
            let p0 = lyot_mode_on_axis.inner(&pupil_field).norm_sqr();
            // On-axis field: E_f(0) = s ∫ L E da.
            let peak = (noncoro.data.sum() * grid.area() * scale).norm_sqr();
            let total_power = stop
                .transmission()
                .iter()
                .zip(pupil_field.data.iter())
                .map(|(l, e)| l * e.norm_sqr())
                .sum::<f64>()
                * grid.area();
            let aperture_on_axis = Mft::new(grid, ap_grid0, scale);
            let aperture_ref_sum = aperture_on_axis
                .forward(&noncoro)
                .intensity()
                .component_mul(&aperture_mask)
                .sum();
            let aperture_at_fiber = params
                .fibers
                .iter()
                .map(|f| {
                    let [cx, cy] = f.position_lam0_d;
                    Mft::new(
                        grid,
                        Grid::pixel_centered_at(n_ap, 1.0 / ppl, cx, cy),
                        scale,
                    )
                })
                .collect();
            channels.push(Channel {
                wavelength_m: wl,
                weight,
                scale,
                pupil_field,
                fiber_modes,
                lyot_modes,
                pupil_modes,
                lyot_mode_on_axis,
                p0,
                peak,
                total_power,
                aperture_at_fiber,
                aperture_on_axis,
                aperture_ref_sum,
                camera: Mft::new(grid, cam_grid, scale),
            });
        }
        Ok(Bench {
            params: params.clone(),
            grid,
            pupil,
            stop,
            dm,
            vortex,
            channels,
            aperture_mask,
        })
    }

    /// The parameters the bench was built from.
    pub fn params(&self) -> &BenchParams {
        &self.params
    }

    /// The pupil / Lyot-plane grid.
    pub fn grid(&self) -> &Grid {
        &self.grid
    }

    /// Entrance-pupil transmission A.
    pub fn pupil(&self) -> &DMatrix<f64> {
        &self.pupil
    }

    /// Lyot-stop transmission L.
    pub fn lyot_stop(&self) -> &DMatrix<f64> {
        self.stop.transmission()
    }

    /// The Lyot stop L as an operator.
    pub fn stop(&self) -> &Stop {
        &self.stop
    }

    /// The DM operator.
    pub fn dm(&self) -> &Dm {
        &self.dm
    }

    /// The vortex operator (pupil → Lyot plane, before the stop).
    pub fn vortex(&self) -> &Vortex {
        &self.vortex
    }

    /// The wavelength channels.
    pub fn channels(&self) -> &[Channel] {
        &self.channels
    }

    /// The linearisation point at channel `c`: the pupil field with DM
    /// surface `surface` [m] applied.
    pub fn pupil_field(&self, c: usize, surface: &DMatrix<f64>) -> Field {
        let ch = &self.channels[c];
        let mut e = ch.pupil_field.clone();
        Dm::apply(&mut e, surface, ch.wavelength_m);
        e
    }

    /// Coronagraphic Lyot-plane field after the stop, L·V(E), for pupil field `e`.
    pub fn coronagraph(&self, e: &Field) -> Field {
        (&self.vortex).then(&self.stop).forward(e)
    }

    /// Non-coronagraphic Lyot-plane field (no mask, same stop), L·E.
    pub fn noncoronagraphic(&self, e: &Field) -> Field {
        self.stop.forward(e)
    }

    /// Fibxels at channel `c` of a Lyot-plane field taken *before* the stop:
    /// each fiber's read-out through its Lyot mode, ⟨Ψ, F_λ L E⟩ = ⟨b, E⟩.
    pub fn fibxels(&self, c: usize, unstopped_lyot: &Field) -> Vec<C64> {
        self.channels[c]
            .lyot_modes
            .iter()
            .map(|b| b.inner(unstopped_lyot))
            .collect()
    }

    /// Run the coronagraphic train for DM surface `surface` [m] at channel `c`.
    pub fn propagate(&self, c: usize, surface: &DMatrix<f64>) -> ChannelOutput {
        let e = self.pupil_field(c, surface);
        let unstopped = self.vortex.forward(&e);
        let fibxels = self.fibxels(c, &unstopped);
        let lyot = self.stop.forward_owned(unstopped);
        ChannelOutput { fibxels, lyot }
    }

    /// Camera field (λ0/D grid, axis at pixel n/2) of a stopped Lyot field.
    pub fn camera_field(&self, c: usize, lyot: &Field) -> Field {
        self.channels[c].camera.forward(lyot)
    }

    /// Normalized intensities at channel `c` of a stopped Lyot field and its fibxels.
    pub fn normalized_intensities(&self, c: usize, out: &ChannelOutput) -> NormalizedIntensities {
        let ch = &self.channels[c];
        let n_in = self.aperture_mask.sum();
        let mut pixel_aperture = Vec::new();
        let mut mean_disc = Vec::new();
        for mft in &ch.aperture_at_fiber {
            let sum = mft
                .forward(&out.lyot)
                .intensity()
                .component_mul(&self.aperture_mask)
                .sum();
            pixel_aperture.push(sum / ch.aperture_ref_sum);
            mean_disc.push(sum / n_in / ch.peak);
        }
        NormalizedIntensities {
            smf: out.fibxels.iter().map(|x| x.norm_sqr() / ch.p0).collect(),
            pixel_aperture,
            mean_disc,
        }
    }

    /// The mode of fiber `f` at channel `c` with the fiber moved by
    /// `offset` [λ0/D] (None for a channel or fiber that does not exist): a
    /// Gaussian sampled anew at the moved position, a step-index mode's
    /// samples on its window moved by `offset` (the same function, moved).
    pub fn displaced_mode(&self, c: usize, f: usize, offset: [f64; 2]) -> Option<FiberMode> {
        let fiber = self.params.fibers.get(f)?;
        let stored = self.channels.get(c)?.fiber_modes.get(f)?;
        let [x, y] = fiber.position_lam0_d;
        if fiber.step_index().is_none()
            && let Ok(m) = FiberMode::standard(&fiber.at(x + offset[0], y + offset[1]))
        {
            return Some(m);
        }
        Some(stored.shifted(offset))
    }

    /// Jacobian of the fibxels at channel `c` with respect to the actuator
    /// heights [1/m · √power], linearised at pupil field `e`: row f is
    /// ∂x_f/∂u = conj(Lᴴ_E Cᴴ Ψ_f) = (4π i/λ) Dᴴ(conj(Cᴴ Ψ_f) · E).
    pub fn fibxel_jacobian(&self, c: usize, e: &Field) -> DMatrix<C64> {
        let lin = self.linearized_dm(c, e);
        let rows: Vec<DVector<C64>> = self.channels[c]
            .pupil_modes
            .iter()
            .map(|m| lin.jacobian_row(m))
            .collect();
        DMatrix::from_fn(rows.len(), self.dm.n_actuators(), |f, a| rows[f][a])
    }
}
