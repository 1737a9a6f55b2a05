//! Jacobians of fibxels and camera pixels with respect to actuator heights.
//!
//! Each *element* (a fibxel, or a camera pixel's field) is a linear
//! functional of the Lyot-plane field, y = ⟨b, V E⟩, so its pupil-plane
//! adjoint m = Vᴴ b is computed once per element and wavelength (one adjoint
//! vortex propagation) and does not depend on the DM. At any linearisation
//! point E (the pupil field with the current DM), the Jacobian row is then
//! ∂y/∂u = (4π i/λ) Dᴴ(conj(m) · E): one DM adjoint per row. Central finite
//! differences of the full nonlinear model are provided for checking.

use efc_optics::{Bench, C64, Field, LinearOperator};
use nalgebra::{DMatrix, DVector};

/// What a row of a Jacobian (or an entry of a field estimate) refers to.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Element {
    /// Fibxel of fiber `fiber`.
    Fibxel {
        /// Fiber index in `[[optics.fibers]]`.
        fiber: usize,
    },
    /// Camera pixel (row, col) of the camera grid.
    Pixel {
        /// Camera row (y).
        row: usize,
        /// Camera column (x).
        col: usize,
    },
}

/// The sensed elements at one wavelength channel of the model bench, with
/// their precomputed pupil-plane adjoints.
#[derive(Clone, Debug)]
pub struct Elements {
    /// Channel index in the bench.
    pub channel: usize,
    /// The elements.
    pub elements: Vec<Element>,
    /// Lyot-plane functionals b (y = ⟨b, V E⟩), one per element.
    pub lyot_modes: Vec<Field>,
    /// Pupil-plane adjoints Vᴴ b, one per element.
    pub pupil_modes: Vec<Field>,
}

impl Elements {
    /// All fibxels of channel `c`.
    pub fn fibxels(bench: &Bench, c: usize) -> Self {
        let ch = &bench.channels()[c];
        Elements {
            channel: c,
            elements: (0..ch.lyot_modes.len())
                .map(|fiber| Element::Fibxel { fiber })
                .collect(),
            lyot_modes: ch.lyot_modes.clone(),
            pupil_modes: ch.pupil_modes.clone(),
        }
    }

    /// Camera pixels `pixels` (row, col) of channel `c`: one adjoint vortex
    /// propagation per pixel.
    pub fn pixels(bench: &Bench, c: usize, pixels: &[(usize, usize)]) -> Self {
        Self::pixels_with(bench, c, pixels, true)
    }

    /// Camera pixels for reading values only (no Jacobian): the pupil-plane
    /// adjoints are not computed (`pupil_modes` is empty), so no vortex
    /// propagation is needed. This is what a truth bench needs.
    pub fn pixel_readout(bench: &Bench, c: usize, pixels: &[(usize, usize)]) -> Self {
        Self::pixels_with(bench, c, pixels, false)
    }

    fn pixels_with(bench: &Bench, c: usize, pixels: &[(usize, usize)], adjoints: bool) -> Self {
        let cam = &bench.channels()[c].camera;
        let grid = *cam.output();
        let mut lyot_modes = Vec::with_capacity(pixels.len());
        let mut pupil_modes = Vec::with_capacity(pixels.len());
        for &(r, col) in pixels {
            let mut delta = Field::zeros(grid);
            delta.data[(r, col)] = C64::new(1.0 / grid.area(), 0.0);
            let mut b = cam.adjoint(&delta);
            b.mul_real(bench.lyot_stop());
            if adjoints {
                pupil_modes.push(bench.vortex().adjoint(&b));
            }
            lyot_modes.push(b);
        }
        Elements {
            channel: c,
            elements: pixels
                .iter()
                .map(|&(row, col)| Element::Pixel { row, col })
                .collect(),
            lyot_modes,
            pupil_modes,
        }
    }

    /// Number of elements.
    pub fn len(&self) -> usize {
        self.elements.len()
    }

    /// True if there are no elements.
    pub fn is_empty(&self) -> bool {
        self.elements.is_empty()
    }

    /// Element values y = ⟨b, V E⟩ for an unstopped Lyot-plane field `vortex_out` = V E.
    pub fn values(&self, vortex_out: &Field) -> Vec<C64> {
        self.lyot_modes
            .iter()
            .map(|b| b.inner(vortex_out))
            .collect()
    }

    /// Jacobian rows (elements × `actuators`) [√power / m] at pupil field `e`
    /// (no rows for a [`Elements::pixel_readout`]).
    pub fn jacobian(&self, bench: &Bench, e: &Field, actuators: &[usize]) -> DMatrix<C64> {
        let lambda = bench.channels()[self.channel].wavelength_m;
        let k = C64::new(0.0, 4.0 * std::f64::consts::PI / lambda);
        let mut jac = DMatrix::zeros(self.pupil_modes.len(), actuators.len());
        for (r, m) in self.pupil_modes.iter().enumerate() {
            let prod = m.data.zip_map(&e.data, |m, e| m.conj() * e);
            let row = bench.dm().adjoint_complex(&prod);
            for (j, &a) in actuators.iter().enumerate() {
                jac[(r, j)] = row[a] * k;
            }
        }
        jac
    }

    /// Central finite-difference Jacobian of the full nonlinear model at
    /// actuator heights `u` [m], step `eps` [m] (two propagations per actuator).
    pub fn jacobian_fd(
        &self,
        bench: &Bench,
        u: &DVector<f64>,
        actuators: &[usize],
        eps: f64,
    ) -> DMatrix<C64> {
        let mut jac = DMatrix::zeros(self.len(), actuators.len());
        for (j, &a) in actuators.iter().enumerate() {
            let mut up = u.clone();
            up[a] += eps;
            let mut um = u.clone();
            um[a] -= eps;
            let yp = self.values(
                &bench
                    .vortex()
                    .forward(&bench.pupil_field(self.channel, &bench.dm().surface(&up))),
            );
            let ym = self.values(
                &bench
                    .vortex()
                    .forward(&bench.pupil_field(self.channel, &bench.dm().surface(&um))),
            );
            for r in 0..self.len() {
                jac[(r, j)] = (yp[r] - ym[r]) / (2.0 * eps);
            }
        }
        jac
    }
}

/// Camera pixels (row, col) whose centres lie within `radius` [λ0/D] of
/// `center` [λ0/D] on the bench's camera grid.
pub fn pixels_in_disc(bench: &Bench, center: [f64; 2], radius: f64) -> Vec<(usize, usize)> {
    let g = *bench.channels()[0].camera.output();
    let mut out = Vec::new();
    for r in 0..g.n {
        for c in 0..g.n {
            if (g.x(c) - center[0]).hypot(g.y(r) - center[1]) <= radius {
                out.push((r, c));
            }
        }
    }
    out
}
