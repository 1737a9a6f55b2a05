//! # efc-optics: the optical model of a coronagraph testbed with a fiber
//!
//! This crate models the bench that efc controls: a deformable mirror (DM) in
//! the pupil, static aberrations, a charge-l vortex coronagraph with its Lyot
//! stop, and in the final focal plane one or more single-mode fibers (whose
//! overlap integrals with the star field, the *fibxels*, are what the
//! photodiodes behind them measure) and a camera. The same model serves as
//! the controller's Jacobian source and as the simulated bench.
//!
//! Conventions (docs/ARCHITECTURE.md §9): pupil coordinates in D, focal coordinates in
//! λ0/D, arrays `[row][col] = [y][x]`, actuator k = row·n + col, DM heights
//! and surfaces in metres with a reflective phase 4π s/λ, fiber mode with
//! ∫|Ψ|² = 1 and fibxel x = ∫ conj(Ψ) E da.
//!
//! Every element is a [`LinearOperator`] with `forward` and `adjoint` (with
//! respect to area-weighted inner products), verified by dot-product tests;
//! the bench is a chain of them ([`Then`], [`chain`]) whose adjoint, the
//! chain reversed, gives the back-propagated modes and the Jacobians.
//!
//! ```
//! use efc_optics::{Grid, Mft, LinearOperator, C64};
//! // The PSF of a uniform circular pupil: its peak is the pupil area π/4.
//! let pupil = Grid::pupil(64);
//! let e = pupil.field(|x, y| if x * x + y * y <= 0.25 { C64::new(1.0, 0.0) } else { C64::new(0.0, 0.0) });
//! let focal = Grid::pixel_centered_at(16, 0.25, 0.0, 0.0);
//! let psf = Mft::new(pupil, focal, 1.0).forward(&e);
//! let peak = psf.data[(8, 8)].norm();
//! assert!((peak - std::f64::consts::FRAC_PI_4).abs() < 0.01);
//! ```
#![deny(missing_docs)]

pub mod aberrations;
pub mod bench;
pub mod chain;
pub mod dm;
pub mod fft2;
pub mod fiber;
pub mod floor;
pub mod grid;
pub mod lp;
pub mod measured;
pub mod mft;
pub mod operator;
pub mod par;
pub mod params;
pub mod phasor;
pub mod pixel;
pub mod report;
pub mod rng;
pub mod stops;
pub mod vortex;
pub mod zernike;

pub use bench::{Aberrations, Bench, BenchError, Channel, ChannelOutput, NormalizedIntensities};
pub use chain::{CameraReadout, FiberReadout, PixelReadout, Train};
pub use dm::{Dm, DmParams, LinearizedDm, RealMap};
pub use fiber::{FiberMode, FiberParams};
pub use floor::{
    FiberFloor, FloorError, Projection, opposite_vortex, polarized_modes, polarized_modes_of,
};
pub use grid::{C64, Field, Grid};
pub use lp::{LpMode, ModeParams, Parity, StepIndexParams};
pub use mft::Mft;
pub use operator::{InnerProduct, LinearOperator, Then, dot_test};
pub use params::{Band, BandParams, BenchParams, ParamError};
pub use pixel::Pixel;
pub use report::{ModelReport, report};
pub use stops::Stop;
pub use vortex::{Vortex, VortexLevels, VortexParams};
