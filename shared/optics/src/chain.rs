//! The bench's optical train as a chain of operators.
//!
//! At each wavelength the train is one list of elements, from the actuator
//! heights u [m] through the pupil field E, the vortex V and the Lyot stop L
//! to a detector:
//!
//! ```text
//! u ─D, e^{i4πs/λ}─▶ E ─V─▶ ─L─▶ ┬─F_cam─▶ camera field ─Pixel─▶ y
//!                                └─F_λ───▶ fiber window ─⟨Ψ,·⟩─▶ x
//! ```
//!
//! The DM's phase is the only nonlinear element ([`crate::Bench::pupil_field`]);
//! linearised at a pupil field E it is [`LinearizedDm`]. What follows the
//! vortex is a *read-out* R (Lyot plane before the stop → detector):
//! [`CameraReadout`] F_cam∘L, [`PixelReadout`] (one pixel of it) and
//! [`FiberReadout`] ⟨Ψ, F_λ L ·⟩. A [`Train`] is V then a read-out, and a
//! Jacobian train is [`LinearizedDm`] then a train.
//!
//! Every composite is a [`Then`], whose adjoint is the chain reversed, so the
//! model's back-propagated modes are adjoints of these chains: a scalar
//! read-out R (a fibxel, a pixel) is the functional ⟨b, ·⟩ with
//! b = Rᴴ 1 (the *Lyot mode*, [`crate::Channel::lyot_modes`]), its pupil mode is
//! m = Vᴴ b (both from [`Then::adjoint_stages`]), and its Jacobian row at E is
//! conj(Lᴴ_E m) ([`LinearizedDm::jacobian_row`]), the whole train's adjoint
//! of 1, conjugated. The forward model evaluates a read-out through its
//! Lyot mode (⟨b, V E⟩: one inner product instead of an MFT).

use crate::bench::Bench;
use crate::dm::LinearizedDm;
use crate::fiber::FiberMode;
use crate::grid::{C64, Field};
use crate::mft::Mft;
use crate::operator::{LinearOperator, Then};
use crate::pixel::Pixel;
use crate::stops::Stop;
use crate::vortex::Vortex;

/// The unit value of a scalar read-out: b = Rᴴ [`ONE`] is its Lyot mode.
pub const ONE: C64 = C64::new(1.0, 0.0);

/// Lyot plane (before the stop) → camera field: F_cam ∘ L.
pub type CameraReadout<'a> = Then<&'a Stop, &'a Mft>;

/// Lyot plane (before the stop) → the field of one camera pixel.
pub type PixelReadout<'a> = Then<CameraReadout<'a>, Pixel>;

/// Lyot plane (before the stop) → fibxel: ⟨Ψ, F_λ L ·⟩, with F_λ the MFT
/// onto the mode's window at the channel's wavelength.
pub type FiberReadout<'a> = Then<Then<&'a Stop, Mft>, &'a FiberMode>;

/// Pupil field → detector: the vortex V, then a read-out `R`.
pub type Train<'a, R> = Then<&'a Vortex, R>;

/// The fibxel read-out of `mode` behind `stop` at wavelength scale
/// `scale` = λ0/λ (builds the MFT onto the mode's window).
pub fn fiber_readout<'a>(stop: &'a Stop, mode: &'a FiberMode, scale: f64) -> FiberReadout<'a> {
    stop.then(Mft::new(*stop.grid(), *mode.grid(), scale))
        .then(mode)
}

/// The Lyot mode b = Rᴴ 1 of a scalar read-out `R`: R E = ⟨b, E⟩.
pub fn lyot_mode<R>(readout: &R) -> Field
where
    R: LinearOperator<Domain = Field, Range = C64>,
{
    readout.adjoint(&ONE)
}

impl Bench {
    /// The camera read-out of channel `c`: unstopped Lyot field → camera field.
    pub fn camera_readout(&self, c: usize) -> CameraReadout<'_> {
        self.stop().then(&self.channels()[c].camera)
    }

    /// The read-out of camera pixel (`row`, `col`) at channel `c`.
    pub fn pixel_readout(&self, c: usize, row: usize, col: usize) -> PixelReadout<'_> {
        let grid = *self.channels()[c].camera.output();
        self.camera_readout(c).then(Pixel { grid, row, col })
    }

    /// The fibxel read-out of fiber `mode` at channel `c`.
    pub fn fiber_readout<'a>(&'a self, c: usize, mode: &'a FiberMode) -> FiberReadout<'a> {
        fiber_readout(self.stop(), mode, self.channels()[c].scale)
    }

    /// The train pupil field → detector: the vortex, then `readout`.
    pub fn train<R>(&self, readout: R) -> Train<'_, R>
    where
        R: LinearOperator<Domain = Field>,
    {
        self.vortex().then(readout)
    }

    /// The DM linearised at pupil field `e` of channel `c` (the first element
    /// of a Jacobian train).
    pub fn linearized_dm<'a>(&'a self, c: usize, e: &'a Field) -> LinearizedDm<'a> {
        LinearizedDm::new(self.dm(), e, self.channels()[c].wavelength_m)
    }
}
