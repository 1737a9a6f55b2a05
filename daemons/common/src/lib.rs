//! What the efc daemons share beyond the library crates: the mapping of a
//! mode to its estimate kind on the wire ([`estimate_kind`],
//! [`mode_of_kind`]) and a configuration's kit parameters
//! ([`kit_params`], for efc-kit's `Kits`); and re-exports of the runtime
//! (efc-runtime), the run state (efc-sequencer) and the instance files
//! (efc-launch) under the paths the daemons use.

// The daemons, one module each (in daemons/<name>/src/daemon.rs): each
// binary's `main` calls its module's `main`, so the code they share
// (the bus's and the runtime's generic code) is compiled once, here.
#[path = "../../camera/src/daemon.rs"]
pub mod camera;
#[path = "../../controller/src/daemon.rs"]
pub mod controller;
#[path = "../../dm/src/daemon.rs"]
pub mod dm;
#[path = "../../estimator/src/daemon.rs"]
pub mod estimator;
#[path = "../../photodiode/src/daemon.rs"]
pub mod photodiode;
#[path = "../../plant/src/daemon.rs"]
pub mod plant;
#[path = "../../recorder/src/daemon.rs"]
pub mod recorder;
#[path = "../../supervisor/src/daemon.rs"]
pub mod supervisor;

pub use efc_launch::instance;
pub use efc_runtime::{cpu_latency, timer};

use efc_kit::KitParams;
pub use efc_runtime::cpus;
pub use efc_runtime::{
    ConfigInvalid, DaemonArgs, Node, Setup, exit, init_logging, runtime, shutdown_signal,
};
pub use efc_sequencer::observer;
pub use efc_sequencer::{RunEvent, RunState, mode_from_wire, mode_name, mode_to_wire};
pub use efc_wfsc::sim::Mode;

use efc_config::Config;

/// What an estimate of `mode` with `polarizations` circular polarizations
/// (1, or 2 in fiber mode) estimates (`EstimateHeader.kind`).
pub fn estimate_kind(mode: Mode, polarizations: usize) -> efc_bus::schema::EstimateKind {
    use efc_bus::schema::EstimateKind;
    match (mode, polarizations) {
        (Mode::Fiber, 2) => EstimateKind::FibxelTwoPolarizations,
        (Mode::Fiber, _) => EstimateKind::Fibxel,
        (Mode::Pixel, _) => EstimateKind::Pixel,
    }
}

/// The mode whose Jacobian an estimate of kind `kind` (wire value) needs,
/// and the number of circular polarizations it estimates.
pub fn mode_of_kind(kind: u32) -> Option<(Mode, usize)> {
    use efc_bus::schema::EstimateKind;
    match EstimateKind::from_u32(kind)? {
        EstimateKind::Fibxel => Some((Mode::Fiber, 1)),
        EstimateKind::FibxelTwoPolarizations => Some((Mode::Fiber, 2)),
        EstimateKind::Pixel => Some((Mode::Pixel, 1)),
    }
}

/// The kit parameters of a configuration: its optics, its bands (a
/// spectrometer's fiber model spans the broad one; the fiber detector's
/// channels are those of `[bands] light`), control settings and detector
/// calibrations. efc-photodiode reads the channels these describe, so the
/// estimator and the supervisor check its spectra against the same ones.
pub fn kit_params(config: &Config) -> Result<KitParams, ConfigInvalid> {
    let band = |kind| config.band(kind).map_err(|e| ConfigInvalid(e.to_string()));
    let bands = efc_kit::KitBands {
        mono: band(efc_config::BandKind::Mono)?,
        broad: band(efc_config::BandKind::Broad)?,
        light: band(config.bands.light)?,
    };
    Ok(KitParams::new(
        &config.optics,
        bands,
        &config.control,
        &config.plant,
        &config.photodiode,
        &config.camera,
    ))
}

/// The model kits of a configuration (efc-kit's `Kits` of [`kit_params`]).
/// A configuration the kits refuse ([`efc_kit::KitError::Config`], naming
/// its key) is a [`ConfigInvalid`]: the daemon exits with code 2 and is not
/// restarted, as for any other bad configuration value.
///
/// Pairwise probing with a two-polarization model (`[control]
/// opposite_polarization` > 0 and `[estimator] kind = "pairwise"`) is
/// refused so too ([`efc_wfsc::sim::check_estimator`]), and so is an EKF
/// hold the daemons cannot run ([`efc_kit::ekf::Hold::of`]: `[control.hold]
/// unprobed = false`).
pub fn kits(config: &Config) -> anyhow::Result<efc_kit::Kits> {
    efc_wfsc::sim::check_estimator(&config.control, config.estimator.kind)
        .map_err(|e| ConfigInvalid(e.to_string()))?;
    if config.estimator.kind == efc_wfsc::sim::EstimatorKind::Ekf {
        efc_kit::ekf::Hold::of(&config.control.hold).map_err(|e| ConfigInvalid(e.to_string()))?;
    }
    efc_kit::Kits::new(&kit_params(config)?).map_err(|e| match e {
        efc_kit::KitError::Config(m) => ConfigInvalid(m).into(),
        e => e.into(),
    })
}
