//! The model side of the loop that the supervisor, the estimator and the
//! controller share: the loop kits ([`LoopKit`], [`Kits`]: efc-wfsc's
//! `LoopModel` with the detectors' calibrations), the camera's dark hole
//! ([`DarkHole`]: which pixels, and the reduction of a frame to normalized
//! intensities), the look-ahead linearisation ([`ahead::Ahead`]) and the
//! estimator's EKF across iterations ([`ekf::EkfLoop`]).
//!
//! Built from parameter structs ([`KitParams`]), not from the whole
//! configuration; efc-config's `Config` gives them (`efc_daemon::kit_params`).

pub mod ahead;
pub mod channels;
pub mod darkhole;
pub mod ekf;
mod filter;
mod kit;
pub mod settings;
pub mod stepper;

pub use channels::Channels;
pub use darkhole::{DarkHole, DarkHoleFrame, FrameError};
pub use kit::{KitBands, KitParams, Kits, LoopKit};

/// Why a kit cannot be built or used.
#[derive(Debug, thiserror::Error)]
pub enum KitError {
    /// The parameters cannot make a kit (names the configuration key).
    #[error("{0}")]
    Config(String),
    /// The model cannot be built, or is used outside its mode.
    #[error("{0}")]
    Model(String),
}
