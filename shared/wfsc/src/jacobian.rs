//! Jacobians of fibxels and camera pixels with respect to actuator heights.
//!
//! Each *element* (a fibxel, or a camera pixel's field) is a scalar read-out
//! of the bench's train (`efc_optics::chain`), a linear functional of the
//! Lyot-plane field, y = ⟨b, V E⟩ with b = Rᴴ 1, so its pupil-plane adjoint
//! m = Vᴴ b (the train's adjoint) is computed once per element and
//! wavelength (one adjoint vortex propagation) and does not depend on the
//! DM. At any linearisation point E (the pupil field with the current DM),
//! the Jacobian row is then the linearised DM's conj(Lᴴ_E m) =
//! (4π i/λ) Dᴴ(conj(m) · E): one DM adjoint per row. Central finite
//! differences of the full nonlinear model are provided for checking.

use efc_optics::chain::{ONE, lyot_mode};
use efc_optics::{Bench, C64, Field, LinearOperator, Vortex};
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
        Self::fibxels_with(c, &ch.lyot_modes, ch.pupil_modes.clone())
    }

    fn fibxels_with(c: usize, lyot_modes: &[Field], pupil_modes: Vec<Field>) -> Self {
        Elements {
            channel: c,
            elements: (0..lyot_modes.len())
                .map(|fiber| Element::Fibxel { fiber })
                .collect(),
            lyot_modes: lyot_modes.to_vec(),
            pupil_modes,
        }
    }

    /// All fibxels of channel `c` as seen through `vortex` instead of the
    /// bench's own (the other circular polarization's charge −l,
    /// [`efc_optics::opposite_vortex`]): the same Lyot modes b, pupil-plane
    /// adjoints Vᴴ b of `vortex` (one adjoint propagation per fiber).
    pub fn fibxels_through(bench: &Bench, c: usize, vortex: &Vortex) -> Self {
        let ch = &bench.channels()[c];
        let pupil_modes = ch.lyot_modes.iter().map(|b| vortex.adjoint(b)).collect();
        Self::fibxels_with(c, &ch.lyot_modes, pupil_modes)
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
        let mut lyot_modes = Vec::with_capacity(pixels.len());
        let mut pupil_modes = Vec::with_capacity(pixels.len());
        if adjoints {
            // One adjoint propagation per pixel, independent: on the cores.
            let modes = efc_optics::par::map(pixels, |&(r, col)| {
                bench
                    .train(bench.pixel_readout(c, r, col))
                    .adjoint_stages(&ONE)
            });
            for (b, m) in modes {
                lyot_modes.push(b);
                pupil_modes.push(m);
            }
        } else {
            for &(r, col) in pixels {
                lyot_modes.push(lyot_mode(&bench.pixel_readout(c, r, col)));
            }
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
        let lin = bench.linearized_dm(self.channel, e);
        let mut jac = DMatrix::zeros(self.pupil_modes.len(), actuators.len());
        for (r, m) in self.pupil_modes.iter().enumerate() {
            let row = lin.jacobian_row(m);
            for (j, &a) in actuators.iter().enumerate() {
                jac[(r, j)] = row[a];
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
        self.jacobian_fd_through(bench, bench.vortex(), u, actuators, eps)
    }

    /// [`Self::jacobian_fd`] with the Lyot-plane field propagated through
    /// `vortex` (for elements made by [`Self::fibxels_through`]).
    pub fn jacobian_fd_through(
        &self,
        bench: &Bench,
        vortex: &Vortex,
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
                &vortex.forward(&bench.pupil_field(self.channel, &bench.dm().surface(&up))),
            );
            let ym = self.values(
                &vortex.forward(&bench.pupil_field(self.channel, &bench.dm().surface(&um))),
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
