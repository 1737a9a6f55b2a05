//! The device traits of a bench, with units in the signatures, and the
//! devices' configuration sections.
//!
//! They are what a vendor driver implements: a Boston Micromachines DM
//! through its SDK (`DeformableMirror::write` maps heights [m] to the
//! driver's normalised 0–1 commands with the device's calibration), a
//! Thorlabs or FLI camera (`Camera::expose` arms the sensor, waits, reads
//! out in ADU), a photodiode read by a DAQ card (`Photodiode::read_block`
//! returns the samples its buffer holds, time-stamped). The simulated
//! backends of [`crate::sim`] implement them against efc-plant over the bus.

use crate::dm_guard::SafeState;
use serde::{Deserialize, Serialize};
use std::time::Duration;

/// Errors of a device.
#[derive(Debug, thiserror::Error)]
pub enum HwError {
    /// The device (or the simulated bench behind it) did not answer in time.
    #[error("{device}: no answer within {timeout:?}")]
    Timeout {
        /// Which device.
        device: &'static str,
        /// How long we waited.
        timeout: Duration,
    },
    /// The command does not fit the device.
    #[error("{device}: {reason}")]
    Invalid {
        /// Which device.
        device: &'static str,
        /// Why.
        reason: String,
    },
    /// An exposure spanned a change of the DM state and was discarded.
    #[error("camera: the DM changed during the exposure (state {before} → {after})")]
    StateChanged {
        /// DM applied sequence at the start.
        before: u64,
        /// At the end.
        after: u64,
    },
    /// The device's thread has ended (its driver panicked, or it was shut
    /// down): a driver fault.
    #[error("{device}: the device thread has ended (driver fault)")]
    ThreadGone {
        /// Which device.
        device: &'static str,
    },
    /// The device's command queue is full: the caller is ahead of the
    /// device by more than the queue holds.
    #[error("{device}: {capacity} commands already wait for the device")]
    Busy {
        /// Which device.
        device: &'static str,
        /// The queue's length [commands].
        capacity: usize,
    },
    /// The bus to the simulated bench failed.
    #[error(transparent)]
    Bus(#[from] efc_bus::BusError),
    /// The operator's request does not fit the device (a usage error, exit
    /// code 2 of the tools).
    #[error("{0}")]
    Input(String),
}

impl HwError {
    /// Whether the operator's input is at fault.
    pub fn is_input(&self) -> bool {
        matches!(self, HwError::Input(_))
    }
}

/// What a DM can do.
#[derive(Debug, Clone, PartialEq)]
pub struct DmCapabilities {
    /// Actuators (n², actuator k = row·n + col).
    pub actuators: usize,
    /// Time after a write until the surface has settled.
    pub settle: Duration,
}

/// The physical limits of a deformable mirror, as its vendor states them,
/// in efc's height convention: a height [m] is the actuator's surface
/// displacement from the device's zero command, which a driver maps to the
/// bias the DM is operated around (mid-stroke for a MEMS DM, whose
/// electrostatic actuators only pull), so heights of both signs reach.
/// `[dm]`'s limits may only narrow these: the DM writer refuses to start
/// otherwise ([`DmPhysicalLimits::admit`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DmPhysicalLimits {
    /// The device's name, for messages.
    pub device: &'static str,
    /// Lowest height any actuator reaches [m].
    pub stroke_min_m: f64,
    /// Highest height any actuator reaches [m].
    pub stroke_max_m: f64,
    /// Largest change of one actuator in one write that the device takes
    /// [m] (a MEMS DM moves its whole stroke in one write).
    pub max_step_m: f64,
}

impl DmPhysicalLimits {
    /// A Boston Micromachines Multi-3.5 (HCST-T's DM, 12×12 actuators):
    /// 3.5 µm of stroke (the "3.5" of the name, BMC's Multi-DM data
    /// sheet). Assumed, as the bench runs it: biased at mid-stroke, so
    /// efc's zero height is the middle of the stroke and heights span
    /// −1.75 µm … +1.75 µm; one write may move an actuator across the whole
    /// stroke (3.5 µm), its response being tens of µs. The simulated DM
    /// declares these.
    pub const BMC_MULTI_3_5: DmPhysicalLimits = DmPhysicalLimits {
        device: "BMC Multi-3.5 (3.5 µm stroke, ±1.75 µm about mid-stroke)",
        stroke_min_m: -1.75e-6,
        stroke_max_m: 1.75e-6,
        max_step_m: 3.5e-6,
    };

    /// Checks that `[dm]`'s stroke and step limits `p` lie within the
    /// device's; the error names the `[dm]` key (relative to `[dm]`) and
    /// the device's limit.
    pub fn admit(&self, p: &DmWriterParams) -> Result<(), efc_optics::ParamError> {
        let nm = |m: f64| m * 1e9;
        let beyond = |key: &str, got: f64, limit: f64, what: &str| {
            Err(efc_optics::ParamError::new(
                key,
                format!(
                    "{got} nm is beyond the device's {what} of {limit} nm ({}): \
                     the configuration may only narrow the DM's physical limits",
                    self.device
                ),
            ))
        };
        if p.stroke_min_nm.is_nan() || p.stroke_min_nm < nm(self.stroke_min_m) {
            return beyond(
                "stroke_min_nm",
                p.stroke_min_nm,
                nm(self.stroke_min_m),
                "lowest height",
            );
        }
        if p.stroke_max_nm.is_nan() || p.stroke_max_nm > nm(self.stroke_max_m) {
            return beyond(
                "stroke_max_nm",
                p.stroke_max_nm,
                nm(self.stroke_max_m),
                "highest height",
            );
        }
        if p.max_step_nm.is_nan() || p.max_step_nm > nm(self.max_step_m) {
            return beyond(
                "max_step_nm",
                p.max_step_nm,
                nm(self.max_step_m),
                "largest step per write",
            );
        }
        Ok(())
    }

    /// The first height of `heights_m` [m] outside the stroke, with its
    /// index; `None` when all are finite and within it.
    pub fn outside(&self, heights_m: &[f64]) -> Option<(usize, f64)> {
        heights_m
            .iter()
            .copied()
            .enumerate()
            .find(|&(_, h)| !(self.stroke_min_m..=self.stroke_max_m).contains(&h))
    }
}

/// A deformable mirror. Only the DM writer (efc-dm) owns one.
pub trait DeformableMirror {
    /// Capabilities.
    fn capabilities(&self) -> DmCapabilities;
    /// The device's physical limits (its vendor's): what `[dm]`'s limits
    /// may narrow, never widen.
    fn physical_limits(&self) -> DmPhysicalLimits;
    /// Sets the actuator heights [m] (already validated by the DM guard);
    /// `applied_seq` identifies the state (a real device ignores it, the
    /// simulated one tags the light with it). Returns when the device has
    /// accepted the command (not settled).
    fn write(&mut self, heights_m: &[f64], applied_seq: u64) -> Result<(), HwError>;
    /// Closes the device (after the safe state has been written).
    fn close(&mut self) -> Result<(), HwError>;
}

/// A tip-tilt mirror.
pub trait TipTiltMirror {
    /// Range of each axis [λ0/D] (symmetric).
    fn range_lam0_d(&self) -> f64;
    /// Moves to (tip, tilt) [λ0/D].
    fn write(&mut self, tip: f64, tilt: f64, applied_seq: u64) -> Result<(), HwError>;
}

/// A camera frame in ADU.
#[derive(Debug, Clone, PartialEq)]
pub struct RawFrame {
    /// Pixels [ADU], row-major, row 0 at the bottom.
    pub pixels_adu: Vec<f32>,
    /// Width = height [px].
    pub size: usize,
    /// Pixels at full well.
    pub saturated: u32,
    /// Exposure start [ns, monotonic].
    pub t_start_ns: u64,
    /// DM applied sequence during the whole exposure, when the device knows
    /// it (simulation); real cameras leave it to the grabber's timestamps.
    pub dm_state: Option<u64>,
}

/// A science camera.
pub trait Camera {
    /// Width = height [px].
    fn size(&self) -> usize;
    /// Exposes for `exposure_s` [s] and reads out.
    fn expose(&mut self, exposure_s: f64) -> Result<RawFrame, HwError>;
}

/// Consecutive photodiode samples.
#[derive(Debug, Clone, PartialEq)]
pub struct SampleBlock {
    /// Time of the first sample [ns, monotonic].
    pub t0_ns: u64,
    /// Sample period [ns].
    pub dt_ns: u64,
    /// Samples [ADU].
    pub samples_adu: Vec<f64>,
    /// DM applied sequence during the block, when the device knows it
    /// (simulation: blocks never span a state change); `None` for real
    /// hardware, whose samples the sampler attributes by time.
    pub dm_state: Option<u64>,
    /// The channel the samples are of (0 for a photodiode of one fiber;
    /// see [`Photodiode::channels`]).
    pub channel: usize,
}

/// What one channel of a photodiode device senses: the light of fiber
/// `fiber`, band-integrated (`wavelength` None: a photodiode) or at one
/// wavelength of the band (a spectrometer's channel), with the detector
/// `model`.
#[derive(Debug, Clone, PartialEq)]
pub struct PdChannel {
    /// The fiber (index in `[[optics.fibers]]`).
    pub fiber: usize,
    /// The wavelength's index in the plant's band, or None: all of it.
    pub wavelength: Option<usize>,
    /// The channel's detector (its share of the photons, noise, ADC).
    pub model: crate::detectors::PhotodiodeModel,
}

/// The photodiode behind a fiber, read by an ADC; or a detector of several
/// channels read at once (photodiodes behind several fibers, or a
/// spectrometer's channels), whose blocks say their channel.
pub trait Photodiode {
    /// Sample rate [Hz].
    fn rate_hz(&self) -> f64;
    /// Channels read (each block says its own, `0..channels`).
    fn channels(&self) -> usize {
        1
    }
    /// A detector whose channels are read one at a time (a filter in
    /// front of it): moves to channel `k` (returns at once; see
    /// [`Self::in_position`]). Others: nothing to do.
    fn select(&mut self, _k: usize) -> Result<(), HwError> {
        Ok(())
    }
    /// The channel a one-at-a-time detector is in position at (its samples
    /// are that channel's; none while moving); None for a detector that
    /// reads every channel at once.
    fn in_position(&self) -> Option<usize> {
        None
    }
    /// The samples taken since the last call (at most `max` of them; blocks
    /// end at DM state changes when the device knows them).
    fn read_block(&mut self, max: usize) -> Result<Vec<SampleBlock>, HwError>;
}

/// `[dm]`: the DM writer.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DmWriterParams {
    /// The DM's driver, one of [`DM_BACKENDS`] (`"sim"`: the simulated
    /// DM, whose surface efc-plant turns into light).
    #[serde(default = "default_backend")]
    pub backend: String,
    /// The tip-tilt mirror's driver, one of [`TTM_BACKENDS`] (the DM
    /// writer drives it beside the DM).
    #[serde(default = "default_backend")]
    pub ttm_backend: String,
    /// Settle time after a write [ms].
    #[serde(default = "default_settle")]
    pub settle_ms: f64,
    /// Lower stroke limit of every actuator [nm].
    #[serde(default = "default_min")]
    pub stroke_min_nm: f64,
    /// Upper stroke limit of every actuator [nm].
    #[serde(default = "default_max")]
    pub stroke_max_nm: f64,
    /// Largest change of an actuator between two writes [nm].
    #[serde(default = "default_step")]
    pub max_step_nm: f64,
    /// Fraction of actuators at their stroke limit that counts as saturated.
    #[serde(default = "default_trip_fraction")]
    pub trip_fraction: f64,
    /// Consecutive saturated commands that open the loop.
    #[serde(default = "default_trip_updates")]
    pub trip_updates: u32,
    /// The state the DM is put in on shutdown, fault or loss of a watched daemon.
    #[serde(default = "default_safe")]
    pub safe_state: SafeState,
    /// Daemons whose loss puts the DM in its safe state.
    #[serde(default = "default_watch")]
    pub watch: Vec<String>,
    /// Heartbeat deadline of a watched daemon [ms].
    #[serde(default = "default_deadline")]
    pub deadline_ms: f64,
    /// This daemon's heartbeat period [ms].
    #[serde(default = "default_period")]
    pub heartbeat_ms: f64,
    /// The flat map: a FITS image of n×n actuator heights [m] (FITS axis 1 =
    /// actuator column), relative to the config file's directory; none = 0.
    #[serde(default)]
    pub flat_file: Option<std::path::PathBuf>,
    /// Range of each tip-tilt axis [λ0/D].
    #[serde(default = "default_ttm_range")]
    pub ttm_range_lam0_d: f64,
    /// With `backend` or `ttm_backend` = `"driver"`: how long the driver
    /// process may take to acknowledge a command [ms] before it is a
    /// device fault.
    #[serde(default = "default_driver_timeout")]
    pub driver_timeout_ms: f64,
}

fn default_driver_timeout() -> f64 {
    1000.0
}

fn default_ttm_range() -> f64 {
    2.0
}

fn default_backend() -> String {
    SIM_BACKEND.to_string()
}

fn default_settle() -> f64 {
    2.0
}
fn default_min() -> f64 {
    -500.0
}
fn default_max() -> f64 {
    500.0
}
fn default_step() -> f64 {
    100.0
}
fn default_trip_fraction() -> f64 {
    0.5
}
fn default_trip_updates() -> u32 {
    5
}
fn default_safe() -> SafeState {
    SafeState::Flat
}
fn default_watch() -> Vec<String> {
    // The supervisor sequences probes; the controller owns the correction:
    // the loss of either leaves commands on the DM that nobody follows up.
    vec!["efc-supervisor".into(), "efc-controller".into()]
}
fn default_deadline() -> f64 {
    300.0
}
fn default_period() -> f64 {
    50.0
}

impl Default for DmWriterParams {
    fn default() -> Self {
        DmWriterParams {
            backend: default_backend(),
            ttm_backend: default_backend(),
            settle_ms: default_settle(),
            stroke_min_nm: default_min(),
            stroke_max_nm: default_max(),
            max_step_nm: default_step(),
            trip_fraction: default_trip_fraction(),
            trip_updates: default_trip_updates(),
            safe_state: default_safe(),
            watch: default_watch(),
            deadline_ms: default_deadline(),
            heartbeat_ms: default_period(),
            flat_file: None,
            ttm_range_lam0_d: default_ttm_range(),
            driver_timeout_ms: default_driver_timeout(),
        }
    }
}

/// `[photodiode]`: the sampler.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PhotodiodeParams {
    /// The photodiode's driver (its ADC), one of [`PHOTODIODE_BACKENDS`]
    /// (`"sim"`: samples of efc-plant's fiber power).
    #[serde(default = "default_backend")]
    pub backend: String,
    /// Sample rate [Hz].
    #[serde(default = "default_rate")]
    pub rate_hz: f64,
    /// Samples per published block.
    #[serde(default = "default_block")]
    pub block: usize,
    /// Samples a reading integrates when the request does not say, and the
    /// number over which `[plant.photodiode]`'s per-reading flux is spread.
    #[serde(default = "default_spr")]
    pub samples_per_reading: usize,
    /// Longest a request may wait for its DM state [ms].
    #[serde(default = "default_timeout")]
    pub request_timeout_ms: f64,
    /// How the ADC's sample clock runs.
    #[serde(default)]
    pub sampling: Sampling,
    /// How long before a pending reading's last sample is due the sampler
    /// wakes [µs]: it waits the rest on the clock, so the reading goes out
    /// within about a microsecond of its integration's end rather than a
    /// timer wake-up's latency later (20–60 µs on a VM). Costs at most this
    /// much CPU per reading, none while no reading is pending; 0 sleeps to
    /// the due time.
    #[serde(default = "default_wake_ahead")]
    pub wake_ahead_us: f64,
    /// Behind a filter (`backend = "sim-filter"`): how long the filter
    /// may take to reach a band before the reading is given up (flagged
    /// timed out: the supervisor starts the iteration again) [ms].
    #[serde(default = "default_filter_timeout")]
    pub filter_timeout_ms: f64,
    /// The simulated filter's move from one band to another [ms] (a real
    /// filter says when it is in position).
    #[serde(default = "default_filter_move")]
    pub filter_move_ms: f64,
}

fn default_filter_timeout() -> f64 {
    500.0
}
fn default_filter_move() -> f64 {
    20.0
}

/// How a photodiode's ADC clocks its samples.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Sampling {
    /// A free-running clock: a new DM state's first whole sample starts on
    /// the next tick, on average half a sample period after the state
    /// took effect.
    #[default]
    FreeRunning,
    /// A retriggerable clock, started by the DM driver's settled signal
    /// (a DAQ start trigger): the first sample of a new state starts when
    /// the state takes effect, and the sample it interrupts is discarded.
    DmTriggered,
}

fn default_rate() -> f64 {
    10_000.0
}
fn default_block() -> usize {
    100
}
fn default_spr() -> usize {
    100
}
fn default_timeout() -> f64 {
    2000.0
}
fn default_wake_ahead() -> f64 {
    50.0
}

impl Default for PhotodiodeParams {
    fn default() -> Self {
        PhotodiodeParams {
            backend: default_backend(),
            rate_hz: default_rate(),
            block: default_block(),
            samples_per_reading: default_spr(),
            request_timeout_ms: default_timeout(),
            sampling: Sampling::default(),
            wake_ahead_us: default_wake_ahead(),
            filter_timeout_ms: default_filter_timeout(),
            filter_move_ms: default_filter_move(),
        }
    }
}

/// `[camera]`: the grabber.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraParams {
    /// The camera's driver, one of [`CAMERA_BACKENDS`] (`"sim"`: frames
    /// of efc-plant's image).
    #[serde(default = "default_backend")]
    pub backend: String,
    /// Default exposure [s]; `[plant.camera]`'s flux is per this exposure.
    #[serde(default = "default_exposure")]
    pub exposure_s: f64,
    /// Exposures retried when the DM changed during one.
    #[serde(default = "default_retries")]
    pub retries: u32,
}

fn default_exposure() -> f64 {
    0.01
}
fn default_retries() -> u32 {
    3
}

impl Default for CameraParams {
    fn default() -> Self {
        CameraParams {
            backend: default_backend(),
            exposure_s: default_exposure(),
            retries: default_retries(),
        }
    }
}

/// The simulated backend of every device: it talks to efc-plant over the
/// bus ([`crate::sim`]).
pub const SIM_BACKEND: &str = "sim";
/// The DM drivers `[dm] backend` may name: the simulated DM, or the DM of
/// a driver process on the bus ([`crate::driver`]).
pub const DM_BACKENDS: &[&str] = &[SIM_BACKEND, crate::driver::DRIVER_BACKEND];
/// The tip-tilt mirror drivers `[dm] ttm_backend` may name: the simulated
/// one, or a driver process's ([`crate::driver`]).
pub const TTM_BACKENDS: &[&str] = &[SIM_BACKEND, crate::driver::DRIVER_BACKEND];
/// The camera drivers `[camera] backend` may name.
pub const CAMERA_BACKENDS: &[&str] = &[SIM_BACKEND];
/// The simulated spectrometer behind the fiber (`[photodiode] backend`):
/// one detector channel per wavelength of `[bands.broad]` and per fiber,
/// all read at once, each with its share of the photons
/// (`[plant.photodiode]` scaled by the channel's band weight).
pub const SIM_SPECTROMETER_BACKEND: &str = "sim-spectrometer";
/// The simulated photodiode behind a filter wheel (or tunable filter) in
/// front of the bench (`[photodiode] backend`): for each reading the
/// filter steps through the wavelengths of `[bands.broad]` and the
/// photodiode reads each band in turn (the same channels as the
/// spectrometer's, one after another, `filter_move_ms` per move).
pub const SIM_FILTER_BACKEND: &str = "sim-filter";
/// The photodiode drivers `[photodiode] backend` may name.
pub const PHOTODIODE_BACKENDS: &[&str] =
    &[SIM_BACKEND, SIM_SPECTROMETER_BACKEND, SIM_FILTER_BACKEND];

/// Whether `[photodiode] backend` resolves wavelengths (a spectrometer, or
/// a photodiode behind a filter): a reading carries one power per
/// wavelength of `[bands.broad]` (and per fiber).
pub fn is_spectrometer(backend: &str) -> bool {
    backend == SIM_SPECTROMETER_BACKEND || backend == SIM_FILTER_BACKEND
}

/// Whether `[photodiode] backend` reads its wavelengths one after another
/// (a filter stepped for each reading) rather than at once.
pub fn is_sequential(backend: &str) -> bool {
    backend == SIM_FILTER_BACKEND
}

/// Checks that `name`, the value of `key`, is one of the `known` backends
/// of a `device`; the error lists them.
fn check_backend(
    key: &str,
    name: &str,
    device: &str,
    known: &[&str],
) -> Result<(), efc_optics::ParamError> {
    check(
        known.contains(&name),
        key,
        &format!(
            "`{name}` is no {device} backend of efc (one of {})",
            known.join(", ")
        ),
    )
}

fn check(ok: bool, key: &str, reason: &str) -> Result<(), efc_optics::ParamError> {
    if ok {
        Ok(())
    } else {
        Err(efc_optics::ParamError::new(key, reason))
    }
}

/// The longest `[dm] settle_ms` accepted [ms].
pub const MAX_SETTLE_MS: f64 = 1000.0;
/// The largest `[dm]` stroke limit or step accepted by validation [nm]
/// (100 µm, beyond any deformable mirror's stroke; the DM writer holds
/// them to its device's [`DmPhysicalLimits`]).
pub const MAX_PLAUSIBLE_STROKE_NM: f64 = 100_000.0;
/// The longest `[dm] deadline_ms` accepted [ms].
pub const MAX_DEADLINE_MS: f64 = 60_000.0;
/// The shortest `[dm] heartbeat_ms` accepted [ms]: the DM writer polls the
/// health of the daemons it watches at this period (or a quarter of its
/// deadline, if shorter).
pub const MIN_HEARTBEAT_MS: f64 = 5.0;

impl DmWriterParams {
    /// Checks the values (the key in the error is relative to `[dm]`).
    pub fn validate(&self) -> Result<(), efc_optics::ParamError> {
        check_backend("backend", &self.backend, "DM", DM_BACKENDS)?;
        check_backend(
            "ttm_backend",
            &self.ttm_backend,
            "tip-tilt mirror",
            TTM_BACKENDS,
        )?;
        let pos = |v: f64| v.is_finite() && v > 0.0;
        check(
            self.settle_ms.is_finite() && (0.0..=MAX_SETTLE_MS).contains(&self.settle_ms),
            "settle_ms",
            "must be in [0, 1000] ms",
        )?;
        let plausible = |v: f64| v.is_finite() && v.abs() <= MAX_PLAUSIBLE_STROKE_NM;
        let beyond = "must be within ±100000 nm (100 µm, beyond any deformable mirror's stroke; \
                      the DM writer further refuses limits beyond its device's)";
        check(
            self.stroke_min_nm.is_finite(),
            "stroke_min_nm",
            "must be finite",
        )?;
        check(plausible(self.stroke_min_nm), "stroke_min_nm", beyond)?;
        check(plausible(self.stroke_max_nm), "stroke_max_nm", beyond)?;
        check(
            self.stroke_max_nm.is_finite() && self.stroke_max_nm > self.stroke_min_nm,
            "stroke_max_nm",
            "must be finite and above stroke_min_nm",
        )?;
        check(pos(self.max_step_nm), "max_step_nm", "must be > 0")?;
        check(plausible(self.max_step_nm), "max_step_nm", beyond)?;
        check(
            self.trip_fraction > 0.0 && self.trip_fraction <= 1.0,
            "trip_fraction",
            "must be in (0, 1]",
        )?;
        check(self.trip_updates > 0, "trip_updates", "must be ≥ 1")?;
        check(
            pos(self.driver_timeout_ms) && self.driver_timeout_ms <= MAX_DEADLINE_MS,
            "driver_timeout_ms",
            "must be in (0, 60000] ms",
        )?;
        check(
            pos(self.deadline_ms) && self.deadline_ms <= MAX_DEADLINE_MS,
            "deadline_ms",
            "must be in (0, 60000] ms",
        )?;
        check(
            pos(self.heartbeat_ms) && self.heartbeat_ms < self.deadline_ms,
            "heartbeat_ms",
            "must be > 0 and below deadline_ms",
        )?;
        check(
            pos(self.ttm_range_lam0_d) && self.ttm_range_lam0_d <= 100.0,
            "ttm_range_lam0_d",
            "must be in (0, 100] λ0/D",
        )?;
        Ok(())
    }
}

impl PhotodiodeParams {
    /// Checks the values (keys relative to `[photodiode]`).
    pub fn validate(&self) -> Result<(), efc_optics::ParamError> {
        check_backend("backend", &self.backend, "photodiode", PHOTODIODE_BACKENDS)?;
        check(
            self.rate_hz.is_finite() && (1.0..=1e6).contains(&self.rate_hz),
            "rate_hz",
            "must be in [1, 1e6] Hz",
        )?;
        check(
            (1..=100_000).contains(&self.block),
            "block",
            "must be in [1, 100000]",
        )?;
        check(
            self.samples_per_reading >= 1,
            "samples_per_reading",
            "must be ≥ 1",
        )?;
        check(
            self.request_timeout_ms.is_finite() && self.request_timeout_ms > 0.0,
            "request_timeout_ms",
            "must be > 0",
        )?;
        check(
            self.wake_ahead_us.is_finite() && (0.0..=1000.0).contains(&self.wake_ahead_us),
            "wake_ahead_us",
            "must be in [0, 1000] µs",
        )?;
        check(
            self.filter_timeout_ms.is_finite() && self.filter_timeout_ms > 0.0,
            "filter_timeout_ms",
            "must be > 0",
        )?;
        check(
            self.filter_move_ms.is_finite() && (0.0..=60_000.0).contains(&self.filter_move_ms),
            "filter_move_ms",
            "must be in [0, 60000] ms",
        )?;
        // A reading must be able to complete before its request times out.
        // (A count beyond the bus's u32 is efc-config's error, with its key.)
        let reading_ms = self.samples_per_reading as f64 / self.rate_hz * 1e3;
        check(
            self.samples_per_reading > u32::MAX as usize || reading_ms < self.request_timeout_ms,
            "request_timeout_ms",
            "must exceed a reading's duration (samples_per_reading / rate_hz)",
        )?;
        Ok(())
    }
}

impl CameraParams {
    /// Checks the values (keys relative to `[camera]`).
    pub fn validate(&self) -> Result<(), efc_optics::ParamError> {
        check_backend("backend", &self.backend, "camera", CAMERA_BACKENDS)?;
        check(
            self.exposure_s.is_finite() && self.exposure_s > 0.0 && self.exposure_s <= 60.0,
            "exposure_s",
            "must be in (0, 60] s",
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A reading of 100 samples at 10 kHz lasts 10 ms: a timeout of 10 ms
    /// or less could never be met and is refused under its key.
    #[test]
    fn the_photodiode_timeout_must_exceed_a_reading() {
        let ok = PhotodiodeParams::default();
        assert!(ok.validate().is_ok());
        let short = PhotodiodeParams {
            request_timeout_ms: 10.0,
            ..PhotodiodeParams::default()
        };
        let e = short.validate().unwrap_err();
        assert_eq!(e.key, "request_timeout_ms");
        let just = PhotodiodeParams {
            request_timeout_ms: 10.5,
            ..PhotodiodeParams::default()
        };
        assert!(just.validate().is_ok());
    }

    /// `[dm]`'s limits may narrow the BMC Multi-3.5's, never widen them;
    /// the error names the key and the device's limit.
    #[test]
    fn dm_limits_only_narrow_the_devices() {
        let dev = DmPhysicalLimits::BMC_MULTI_3_5;
        assert!(dev.admit(&DmWriterParams::default()).is_ok());
        let edge = DmWriterParams {
            stroke_min_nm: -1750.0,
            stroke_max_nm: 1750.0,
            max_step_nm: 3500.0,
            ..DmWriterParams::default()
        };
        assert!(dev.admit(&edge).is_ok());
        for (p, key, limit) in [
            (
                DmWriterParams {
                    stroke_max_nm: 1750.5,
                    ..edge.clone()
                },
                "stroke_max_nm",
                "1750 nm",
            ),
            (
                DmWriterParams {
                    stroke_min_nm: -1e9,
                    ..edge.clone()
                },
                "stroke_min_nm",
                "-1750 nm",
            ),
            (
                DmWriterParams {
                    max_step_nm: 3501.0,
                    ..edge.clone()
                },
                "max_step_nm",
                "3500 nm",
            ),
            (
                DmWriterParams {
                    max_step_nm: f64::NAN,
                    ..edge.clone()
                },
                "max_step_nm",
                "3500 nm",
            ),
        ] {
            let e = dev.admit(&p).unwrap_err();
            assert_eq!(e.key, key);
            assert!(
                e.reason.contains(limit) && e.reason.contains("BMC"),
                "{}",
                e.reason
            );
        }
        assert_eq!(dev.outside(&[0.0, 1.75e-6, -1.75e-6]), None);
        assert_eq!(dev.outside(&[0.0, 1.76e-6]), Some((1, 1.76e-6)));
        assert!(dev.outside(&[f64::NAN]).is_some());
    }

    /// The sampler's early wake-up is bounded: a negative, NaN or
    /// millisecond-long spin is refused under its key.
    #[test]
    fn the_photodiode_wake_ahead_is_bounded() {
        for bad in [-1.0, f64::NAN, 1000.5] {
            let p = PhotodiodeParams {
                wake_ahead_us: bad,
                ..PhotodiodeParams::default()
            };
            assert_eq!(p.validate().unwrap_err().key, "wake_ahead_us", "{bad}");
        }
        for ok in [0.0, 50.0, 1000.0] {
            let p = PhotodiodeParams {
                wake_ahead_us: ok,
                ..PhotodiodeParams::default()
            };
            assert!(p.validate().is_ok(), "{ok}");
        }
    }
}
