//! The device factory: each device section's `backend` key names the
//! driver a daemon drives, and these functions build it behind its trait
//! object (`Box<dyn DeformableMirror>`, …). `"sim"` is the simulated bench
//! ([`crate::sim`]: the devices talk to efc-plant over `bench`, the
//! instance's bus); a hardware backend is a new arm of each `match` and a
//! new name in the section's list ([`DM_BACKENDS`], …), which efc-config
//! checks, so a name that reaches here is known.

use crate::detectors::CameraModel;
use crate::devices::*;
use crate::sim::{SimCamera, SimDeformableMirror, SimPhotodiode, SimTipTilt};
use efc_bus::Bus;
use std::time::Duration;

/// How long the simulated DM and tip-tilt mirror wait for efc-plant to
/// answer a write [s] (it may start after the DM writer).
pub const SIM_ACK_TIMEOUT: Duration = Duration::from_secs(30);

/// The error for a backend `name` of `device` that is not one of `known`.
fn unknown(device: &'static str, name: &str, known: &[&str]) -> HwError {
    HwError::Invalid {
        device,
        reason: format!(
            "`{name}` is no {device} backend of efc (one of {})",
            known.join(", ")
        ),
    }
}

/// The DM of `[dm] backend`, with `actuators` (n²) actuators.
pub fn open_dm(
    p: &DmWriterParams,
    actuators: usize,
    bench: &Bus,
) -> Result<Box<dyn DeformableMirror>, HwError> {
    match p.backend.as_str() {
        SIM_BACKEND => Ok(Box::new(open_sim_dm(p, actuators, bench)?)),
        crate::driver::DRIVER_BACKEND => {
            Ok(Box::new(crate::driver::DriverDm::new(p, actuators, bench)?))
        }
        other => Err(unknown("dm", other, DM_BACKENDS)),
    }
}

/// The simulated DM of `[dm]` (settle `[dm] settle_ms`), with `actuators`
/// (n²) actuators, talking to efc-plant on `bench`.
pub fn open_sim_dm(
    p: &DmWriterParams,
    actuators: usize,
    bench: &Bus,
) -> Result<SimDeformableMirror, HwError> {
    let settle = Duration::from_secs_f64(p.settle_ms * 1e-3);
    SimDeformableMirror::new(bench, actuators, settle, SIM_ACK_TIMEOUT)
}

/// The tip-tilt mirror of `[dm] ttm_backend`, of range `[dm]
/// ttm_range_lam0_d` [λ0/D].
pub fn open_ttm(p: &DmWriterParams, bench: &Bus) -> Result<Box<dyn TipTiltMirror>, HwError> {
    match p.ttm_backend.as_str() {
        SIM_BACKEND => Ok(Box::new(SimTipTilt::new(
            bench,
            p.ttm_range_lam0_d,
            SIM_ACK_TIMEOUT,
        )?)),
        crate::driver::DRIVER_BACKEND => Ok(Box::new(crate::driver::DriverTtm::new(p, bench)?)),
        other => Err(unknown("ttm", other, TTM_BACKENDS)),
    }
}

/// The camera of `[camera] backend`, `size`² pixels; the simulated one
/// makes its frames with `model`, its noise seeded by `seed`.
pub fn open_camera(
    p: &CameraParams,
    size: usize,
    model: CameraModel,
    seed: u64,
    bench: &Bus,
) -> Result<Box<dyn Camera>, HwError> {
    match p.backend.as_str() {
        SIM_BACKEND => Ok(Box::new(SimCamera::new(bench, size, model, seed)?)),
        other => Err(unknown("camera", other, CAMERA_BACKENDS)),
    }
}

/// The photodiode of `[photodiode] backend` reading `channels` (one per
/// fiber for a photodiode, one per wavelength and fiber for a
/// spectrometer: [`crate::devices::PdChannel`]), clocked as `[photodiode]
/// sampling`; the simulated one makes its samples with each channel's
/// model, channel k's noise seeded by `seed` + k, and sees a DM state's
/// light once the DM has settled (`dm_settle` after the plant's light
/// changed).
pub fn open_photodiode(
    p: &PhotodiodeParams,
    channels: Vec<PdChannel>,
    seed: u64,
    dm_settle: Duration,
    bench: &Bus,
) -> Result<Box<dyn Photodiode>, HwError> {
    match p.backend.as_str() {
        SIM_BACKEND | SIM_SPECTROMETER_BACKEND => Ok(Box::new(
            SimPhotodiode::of_channels(bench, channels, p.rate_hz, seed)?
                .with_sampling(p.sampling)
                .with_settle(dm_settle),
        )),
        SIM_FILTER_BACKEND => Ok(Box::new(
            SimPhotodiode::of_channels(bench, channels, p.rate_hz, seed)?
                .with_sampling(p.sampling)
                .with_settle(dm_settle)
                .with_filter(Duration::from_secs_f64(p.filter_move_ms * 1e-3)),
        )),
        other => Err(unknown("photodiode", other, PHOTODIODE_BACKENDS)),
    }
}
