//! The fiber: its mode Ψ and the overlap integral.
//!
//! By default the mode is a Gaussian Ψ(r) = √(2/(π w²)) exp(−r²/w²) centred
//! on the fiber, normalised so that ∫|Ψ|² da = 1, the same in λ0/D at every
//! wavelength. Its size is given as the FWHM of the *amplitude* |Ψ|
//! (w = FWHM / (2√ln 2)); note that codes differ (intensity FWHM = FWHM/√2,
//! mode-field diameter 2w). A fiber with a `mode` table instead has the LP_lm
//! mode of a step-index fiber ([`crate::lp`]), whose size in λ0/D changes
//! with wavelength as V = 2π a NA/λ does. The fibxel is the overlap
//! x = ∫ conj(Ψ) E da and the coupled power is |x|².

use crate::grid::{C64, Field, Grid};
use crate::lp::{LpMode, ModeParams, StepIndexParams};
use crate::operator::LinearOperator;
use crate::params::ParamError;
use serde::{Deserialize, Serialize};

/// One fiber in the focal plane (an entry of `[[optics.fibers]]`): its
/// position and either a Gaussian mode (`mode_fwhm_lam0_d`) or a `mode`
/// table (exactly one of the two).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FiberParams {
    /// Position of the fiber core (x, y) [λ0/D].
    pub position_lam0_d: [f64; 2],
    /// FWHM of the Gaussian mode's amplitude |Ψ| [λ0/D] (the default mode kind).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mode_fwhm_lam0_d: Option<f64>,
    /// Another mode kind (a step-index fiber's LP_lm mode), instead of the Gaussian.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mode: Option<ModeParams>,
}

impl FiberParams {
    /// A fiber with a Gaussian mode of amplitude FWHM `fwhm` [λ0/D] at
    /// `position` [λ0/D].
    pub fn gaussian(position: [f64; 2], fwhm: f64) -> Self {
        FiberParams {
            position_lam0_d: position,
            mode_fwhm_lam0_d: Some(fwhm),
            mode: None,
        }
    }

    /// The Gaussian's 1/e amplitude radius w [λ0/D] (None for a fiber with a
    /// `mode` table).
    pub fn waist(&self) -> Option<f64> {
        match (&self.mode, self.mode_fwhm_lam0_d) {
            (None, Some(f)) => Some(f / (2.0 * std::f64::consts::LN_2.sqrt())),
            _ => None,
        }
    }

    /// The step-index fiber of the `mode` table, if there is one.
    pub fn step_index(&self) -> Option<&StepIndexParams> {
        match &self.mode {
            Some(ModeParams::StepIndex(s)) => Some(s),
            None => None,
        }
    }

    /// The same fiber moved to `(x, y)` [λ0/D].
    pub fn at(&self, x: f64, y: f64) -> FiberParams {
        FiberParams {
            position_lam0_d: [x, y],
            ..self.clone()
        }
    }

    /// The fiber whose mode normalises the SMF NI (P0): the same fiber with
    /// its fundamental mode (LP01 of a step-index fiber; a Gaussian is its
    /// own), on the optical axis.
    pub fn reference_on_axis(&self) -> FiberParams {
        let mut f = self.at(0.0, 0.0);
        if let Some(s) = self.step_index() {
            f.mode = Some(ModeParams::StepIndex(s.fundamental()));
        }
        f
    }
}

/// Samples across the window of a Gaussian fiber mode in the bench model.
pub const MODE_SAMPLES: usize = 64;

/// Half-width of that window [waists w]: ±6 w, where Ψ has fallen to e⁻³⁶.
pub const MODE_HALF_WIDTH_WAISTS: f64 = 6.0;

/// Samples per core radius a of a step-index mode's window.
pub const LP_SAMPLES_PER_CORE_RADIUS: f64 = 32.0;

/// Most samples across a step-index mode's window (a mode near its cutoff
/// has a long tail: beyond this, the spacing grows instead).
pub const LP_MAX_SAMPLES: usize = 1024;

/// The fiber mode sampled on a focal window around the fiber, and the overlap
/// integral as a linear functional (focal field → fibxel [√power]).
#[derive(Clone, Debug)]
pub struct FiberMode {
    /// The mode Ψ on the window.
    pub mode: Field,
}

/// `fiber` has no Gaussian mode (it has a `mode` table or no FWHM).
fn not_gaussian() -> ParamError {
    ParamError::new(
        "mode_fwhm_lam0_d",
        "this fiber has no Gaussian mode (a `mode` table or no FWHM): sample it per wavelength",
    )
}

impl FiberMode {
    /// Sample the Gaussian mode of `fiber` on a window grid centred on it,
    /// spanning ±`half_width_waists`·w with `n` samples (an error for a
    /// fiber without a Gaussian mode).
    pub fn new(fiber: &FiberParams, n: usize, half_width_waists: f64) -> Result<Self, ParamError> {
        let w = fiber.waist().ok_or_else(not_gaussian)?;
        let [cx, cy] = fiber.position_lam0_d;
        let dx = 2.0 * half_width_waists * w / n as f64;
        let grid = Grid::centered_at(n, dx, cx, cy);
        Ok(FiberMode {
            mode: grid.field(|x, y| C64::new(gaussian_of(w, fiber, x, y), 0.0)),
        })
    }

    /// The Gaussian mode as the bench model samples it: [`MODE_SAMPLES`]
    /// samples across ±[`MODE_HALF_WIDTH_WAISTS`] waists.
    pub fn standard(fiber: &FiberParams) -> Result<Self, ParamError> {
        Self::new(fiber, MODE_SAMPLES, MODE_HALF_WIDTH_WAISTS)
    }

    /// The mode of `fiber` at wavelength `wavelength_m` [m] (λ0 =
    /// `lambda0_nm` [nm]) as the bench samples it: the Gaussian's
    /// [`FiberMode::standard`] window (the same at every wavelength), or the
    /// LP mode at V(λ) on a window of ± its [`LpMode::tail_radius`] (|Ψ|²
    /// down to 1e-12 of its peak) with [`LP_SAMPLES_PER_CORE_RADIUS`]
    /// samples per core radius (at most [`LP_MAX_SAMPLES`] across). An LP
    /// mode not guided at λ is an error (key `mode`).
    pub fn at_wavelength(
        fiber: &FiberParams,
        lambda0_nm: f64,
        wavelength_m: f64,
    ) -> Result<Self, ParamError> {
        let Some(s) = fiber.step_index() else {
            return Self::standard(fiber);
        };
        s.check_guided(wavelength_m)?;
        let lp = LpMode::of(s, lambda0_nm, wavelength_m)
            .map_err(|e| ParamError::new("mode", e.to_string()))?;
        Ok(Self::lp(&lp, fiber.position_lam0_d))
    }

    /// Sample `lp` centred on `position` [λ0/D] on its standard window (see
    /// [`FiberMode::at_wavelength`]).
    pub fn lp(lp: &LpMode, position: [f64; 2]) -> Self {
        let half = lp.tail_radius();
        let dx0 = lp.core_radius / LP_SAMPLES_PER_CORE_RADIUS;
        let n = (2 * (half / dx0).ceil() as usize).clamp(16, LP_MAX_SAMPLES);
        let grid = Grid::centered_at(n, 2.0 * half / n as f64, position[0], position[1]);
        Self::lp_on(lp, position, grid)
    }

    /// Sample `lp` centred on `position` [λ0/D] on `grid`.
    pub fn lp_on(lp: &LpMode, position: [f64; 2], grid: Grid) -> Self {
        let [cx, cy] = position;
        FiberMode {
            mode: grid.field(|x, y| C64::new(lp.field(x - cx, y - cy), 0.0)),
        }
    }

    /// The same samples on the window moved by `offset` [λ0/D]: the mode of
    /// the fiber moved by `offset`.
    pub fn shifted(&self, offset: [f64; 2]) -> Self {
        let mut mode = self.mode.clone();
        mode.grid.x0 += offset[0];
        mode.grid.y0 += offset[1];
        FiberMode { mode }
    }

    /// The focal window the mode is sampled on.
    pub fn grid(&self) -> &Grid {
        &self.mode.grid
    }
}

/// Ψ(x, y) of a Gaussian `fiber` at focal coordinates (x, y) [λ0/D]; ∫|Ψ|² = 1
/// (0 for a fiber without a Gaussian mode).
pub fn gaussian(fiber: &FiberParams, x: f64, y: f64) -> f64 {
    match fiber.waist() {
        Some(w) => gaussian_of(w, fiber, x, y),
        None => 0.0,
    }
}

fn gaussian_of(w: f64, fiber: &FiberParams, x: f64, y: f64) -> f64 {
    let [cx, cy] = fiber.position_lam0_d;
    let r2 = (x - cx).powi(2) + (y - cy).powi(2);
    (2.0 / (std::f64::consts::PI * w * w)).sqrt() * (-r2 / (w * w)).exp()
}

impl LinearOperator for FiberMode {
    type Domain = Field;
    type Range = C64;

    /// The fibxel x = ∫ conj(Ψ) E da [√power].
    fn forward(&self, e: &Field) -> C64 {
        self.mode.inner(e)
    }

    /// a ↦ a·Ψ.
    fn adjoint(&self, a: &C64) -> Field {
        Field {
            grid: self.mode.grid,
            data: self.mode.data.map(|v| v * *a),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::operator::dot_test;
    use crate::rng::SeededRng;

    #[test]
    fn overlap_dot_product_test() {
        let fiber = FiberParams::gaussian([3.0, -1.0], 1.4);
        let mode = FiberMode::standard(&fiber).expect("Gaussian");
        let e = SeededRng::new(2).complex_field(*mode.grid());
        assert!(dot_test(&mode, &e, &C64::new(0.3, -1.7)) < 1e-13);
        // ∫|Ψ|² da = 1 on the standard window.
        assert!((mode.mode.power() - 1.0).abs() < 1e-9);
    }
}
