//! The single-mode fiber: its fundamental mode Ψ and the overlap integral.
//!
//! The mode is a Gaussian Ψ(r) = √(2/(π w²)) exp(−r²/w²) centred on the
//! fiber, normalised so that ∫|Ψ|² da = 1. Its size is given as the FWHM of
//! the *amplitude* |Ψ| (w = FWHM / (2√ln 2)); note that codes differ (intensity
//! FWHM = FWHM/√2, mode-field diameter 2w). The fibxel is the overlap
//! x = ∫ conj(Ψ) E da and the coupled power is |x|².

use crate::grid::{C64, Field, Grid};
use crate::operator::LinearOperator;
use serde::{Deserialize, Serialize};

/// One fiber in the focal plane (an entry of `[[optics.fibers]]`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FiberParams {
    /// Position of the fiber core (x, y) [λ0/D].
    pub position_lam0_d: [f64; 2],
    /// FWHM of the mode's amplitude |Ψ| [λ0/D].
    pub mode_fwhm_lam0_d: f64,
}

impl FiberParams {
    /// The 1/e amplitude radius w [λ0/D].
    pub fn waist(&self) -> f64 {
        self.mode_fwhm_lam0_d / (2.0 * std::f64::consts::LN_2.sqrt())
    }

    /// The same fiber moved to `(x, y)` [λ0/D].
    pub fn at(&self, x: f64, y: f64) -> FiberParams {
        FiberParams {
            position_lam0_d: [x, y],
            ..self.clone()
        }
    }
}

/// Samples across the window of a fiber mode in the bench model.
pub const MODE_SAMPLES: usize = 64;

/// Half-width of that window [waists w]: ±6 w, where Ψ has fallen to e⁻³⁶.
pub const MODE_HALF_WIDTH_WAISTS: f64 = 6.0;

/// The fiber mode sampled on a focal window around the fiber, and the overlap
/// integral as a linear functional (focal field → fibxel [√power]).
#[derive(Clone, Debug)]
pub struct FiberMode {
    /// The mode Ψ on the window.
    pub mode: Field,
}

impl FiberMode {
    /// Sample the mode of `fiber` on a window grid centred on it, spanning
    /// ±`half_width_waists`·w with `n` samples.
    pub fn new(fiber: &FiberParams, n: usize, half_width_waists: f64) -> Self {
        let w = fiber.waist();
        let [cx, cy] = fiber.position_lam0_d;
        let dx = 2.0 * half_width_waists * w / n as f64;
        let grid = Grid::centered_at(n, dx, cx, cy);
        FiberMode {
            mode: grid.field(|x, y| C64::new(gaussian(fiber, x, y), 0.0)),
        }
    }

    /// The mode as the bench model samples it: [`MODE_SAMPLES`] samples
    /// across ±[`MODE_HALF_WIDTH_WAISTS`] waists.
    pub fn standard(fiber: &FiberParams) -> Self {
        Self::new(fiber, MODE_SAMPLES, MODE_HALF_WIDTH_WAISTS)
    }

    /// The focal window the mode is sampled on.
    pub fn grid(&self) -> &Grid {
        &self.mode.grid
    }
}

/// Ψ(x, y) of `fiber` at focal coordinates (x, y) [λ0/D]; ∫|Ψ|² = 1.
pub fn gaussian(fiber: &FiberParams, x: f64, y: f64) -> f64 {
    let w = fiber.waist();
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
        let fiber = FiberParams {
            position_lam0_d: [3.0, -1.0],
            mode_fwhm_lam0_d: 1.4,
        };
        let mode = FiberMode::standard(&fiber);
        let e = SeededRng::new(2).complex_field(*mode.grid());
        assert!(dot_test(&mode, &e, &C64::new(0.3, -1.7)) < 1e-13);
        // ∫|Ψ|² da = 1 on the standard window.
        assert!((mode.mode.power() - 1.0).abs() < 1e-9);
    }
}
