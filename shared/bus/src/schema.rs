//! The message schema of the efc bus (schema version [`SCHEMA_VERSION`]).
//!
//! Every message is a `#[repr(C)]` struct without padding (checked at
//! compile time by `bytemuck::Pod`) that derives iceoryx2's `ZeroCopySend`
//! with an explicit type name `efc_v<version>_<Type>`, so Python, C++ and the
//! `iox2` tool can match it. Large arrays travel as dynamic slices after a
//! header: DM heights `[f64]` in metres, frames and photodiode blocks `[f32]`
//! in ADU, complex estimates as interleaved `[f64]` (re, im, re, im, …).
//!
//! Times are `CLOCK_MONOTONIC` nanoseconds ([`crate::clock::now_ns`]),
//! comparable between the processes of one machine. Every header carries
//! its own sequence number, the time the data was acquired or computed
//! (`t_acq_ns`) and the time it was written to the bus (`t_write_ns`), as
//! milk does, and the sequence numbers of what caused it (the DM state a
//! frame was taken under, the request a reading answers), so latency and
//! causality can be traced from any message.

use bytemuck::{Pod, Zeroable};
use iceoryx2::prelude::ZeroCopySend;

/// Version of this schema. It is part of every type name and a required
/// attribute of every service, so that processes of mismatched builds fail
/// to connect with [`crate::BusError::SchemaMismatch`]. v3: a
/// [`Heartbeat`] states the digest of the configuration its daemon runs with
/// ([`Heartbeat::config_sha256`]). v4: spectral channels — a reading of
/// several channels (wavelengths × fibers) on `photodiode/spectrum`
/// ([`SpectrumHeader`]), the plant's light per channel on `sim/state`
/// ([`SimStateHeader::n_wavelengths`]), a sample block's channel
/// ([`PhotodiodeBlockHeader::channel`]). v6: a request of one band
/// ([`MeasureRequest::band`], `[control.probes] per_band`), its other
/// channels answered [`READING_NOT_READ`]. v7: the driver protocol of
/// the DM and the tip-tilt mirror (`driver/dm/*`, `driver/ttm/*`:
/// [`DriverCommand`], [`DriverAck`]).
pub const SCHEMA_VERSION: u32 = 7;

/// Sequence number meaning "none" (no cause, not yet applied).
pub const NO_SEQ: u64 = u64::MAX;

crate::wire_enum! {
    /// The four DM channels summed by the DM writer.
    pub enum ChannelRole {
        /// The flat map (from a file), owned by the operator.
        Flat = 0,
        /// The control correction, owned by the controller.
        Control = 1,
        /// The probe, owned by the supervisor.
        Probe = 2,
        /// Free user offsets (`efcctl poke`).
        User = 3,
    }
}

impl ChannelRole {
    /// Topic name component (`dm/channel/<name>`).
    pub fn name(self) -> &'static str {
        match self {
            Self::Flat => "flat",
            Self::Control => "control",
            Self::Probe => "probe",
            Self::User => "user",
        }
    }
}

/// Header of `dm/channel/{flat,control,probe,user}`; payload `[f64]` actuator
/// heights [m], actuator k = row·n + col.
#[derive(Debug, Clone, Copy, PartialEq, Default, Pod, Zeroable, ZeroCopySend)]
#[repr(C)]
#[type_name("efc_v7_DmChannelHeader")]
pub struct DmChannelHeader {
    /// Sequence number of this channel's commands (per publisher, from 0).
    pub seq: u64,
    /// Control iteration the command belongs to.
    pub iteration: u64,
    /// Sequence number of the message that caused it, or [`NO_SEQ`]: for a
    /// control command the estimate it answers; for a probe the measurement
    /// request whose photodiode reading the DM writer waits for before
    /// applying it ([`NO_SEQ`]: at once).
    pub cause_seq: u64,
    /// When the command was computed [ns, monotonic].
    pub t_acq_ns: u64,
    /// When it was written to the bus [ns, monotonic].
    pub t_write_ns: u64,
    /// [`ChannelRole`] as `u32`.
    pub role: u32,
    /// Probe index k, or −1.
    pub probe_index: i32,
    /// Probe sign: +1, −1, or 0 for none; a probe's clear (`probe_index`
    /// −1) sent with [`CLEAR_WITH_CONTROL`] is held until a control command
    /// of its iteration (or later) too, and written with it as one state.
    pub probe_sign: i32,
    /// Number of heights in the payload (= actuators of the DM).
    pub n: u32,
}

/// [`DmChannelHeader::probe_sign`] of a probe's clear that the DM writer
/// holds until a control command of the clear's iteration (or a later one)
/// is taken, as well as until the reading `cause_seq` names, and writes
/// together with it: one DM state for the clear and the control update
/// (efc-hw's `hold`).
pub const CLEAR_WITH_CONTROL: i32 = 2;

/// Header of `dm/applied`; payload `[f64]` the total command written [m].
#[derive(Debug, Clone, Copy, PartialEq, Default, Pod, Zeroable, ZeroCopySend)]
#[repr(C)]
#[type_name("efc_v7_DmAppliedHeader")]
pub struct DmAppliedHeader {
    /// Sequence number of the applied state: increments by one on every
    /// write; a DM writer starts at its start time (CLOCK_MONOTONIC, µs), so
    /// the states of a restarted writer sort after its predecessor's.
    pub applied_seq: u64,
    /// `seq` of the last command of each channel included, in
    /// [`ChannelRole::ALL`] order, or [`NO_SEQ`].
    pub channel_seq: [u64; 4],
    /// Iteration of the newest channel command included.
    pub iteration: u64,
    /// When the triggering command was received [ns].
    pub t_acq_ns: u64,
    /// When the command was written to the device [ns].
    pub t_write_ns: u64,
    /// When the DM had settled (write time + settle time) [ns].
    pub t_settled_ns: u64,
    /// Actuators clipped (stroke or step limit) in this command.
    pub clipped: u32,
    /// Commands rejected since start (non-finite or wrong length).
    pub rejected: u32,
    /// Bit set: [`APPLIED_SETTLED`], [`APPLIED_SAFE`], [`APPLIED_TRIPPED`],
    /// [`APPLIED_RAMPING`].
    pub flags: u32,
    /// Number of heights in the payload.
    pub n: u32,
}

/// [`DmAppliedHeader::flags`]: the DM has settled (published after the settle time).
pub const APPLIED_SETTLED: u32 = 1;
/// [`DmAppliedHeader::flags`]: this is the safe state (loop commands are ignored).
pub const APPLIED_SAFE: u32 = 2;
/// [`DmAppliedHeader::flags`]: too many actuators saturated for too long; the loop is open
/// (the DM is put in its safe state, [`APPLIED_SAFE`], until an operator resets the trip).
pub const APPLIED_TRIPPED: u32 = 4;
/// [`DmAppliedHeader::flags`]: a step towards the commanded heights, limited by
/// `[dm] max_step_nm`; the DM writer goes on writing until it holds them (no
/// measurement is of such a state).
pub const APPLIED_RAMPING: u32 = 8;

/// `ttm/command`: tip-tilt mirror command.
#[derive(Debug, Clone, Copy, PartialEq, Default, Pod, Zeroable, ZeroCopySend)]
#[repr(C)]
#[type_name("efc_v7_TtmCommand")]
pub struct TtmCommand {
    /// Sequence number.
    pub seq: u64,
    /// When it was written to the bus [ns].
    pub t_write_ns: u64,
    /// Tip: image displacement along x [λ0/D].
    pub tip: f64,
    /// Tilt: image displacement along y [λ0/D].
    pub tilt: f64,
}

/// `ttm/applied`: what the tip-tilt mirror was set to.
#[derive(Debug, Clone, Copy, PartialEq, Default, Pod, Zeroable, ZeroCopySend)]
#[repr(C)]
#[type_name("efc_v7_TtmApplied")]
pub struct TtmApplied {
    /// Sequence number of the applied state.
    pub applied_seq: u64,
    /// `seq` of the command applied.
    pub command_seq: u64,
    /// When written to the device [ns].
    pub t_write_ns: u64,
    /// When settled [ns].
    pub t_settled_ns: u64,
    /// Tip applied [λ0/D].
    pub tip: f64,
    /// Tilt applied [λ0/D].
    pub tilt: f64,
    /// 1 if the command was clipped to the range.
    pub clipped: u32,
    /// 1 once settled.
    pub settled: u32,
}

crate::wire_enum! {
    /// What a measurement is for ([`MeasureRequest::role`]).
    pub enum MeasureRole {
        /// Unprobed measurement of the current DM state.
        Unprobed = 0,
        /// A probed measurement (probe index and sign in the request).
        Probe = 1,
        /// Measurement after a control update (the iteration's result).
        Result = 2,
        /// Calibration (P0, dark, flat).
        Calibration = 3,
    }
}

/// Device bit of [`MeasureRequest::devices`]: the fiber photodiode.
pub const DEVICE_PHOTODIODE: u32 = 1;
/// Device bit of [`MeasureRequest::devices`]: the camera.
pub const DEVICE_CAMERA: u32 = 2;

/// `measure/request`: the supervisor asks for a measurement of a DM state.
///
/// The state is named in one of two ways. Either `dm_applied_seq` is an
/// applied state already seen on `dm/applied`, or it is [`NO_SEQ`] and the
/// request is *armed*: it measures the first settled, non-safe DM state whose
/// channels include the commands `after_channel_seq` names, which the device
/// daemons learn from `dm/applied` themselves. An armed request is sent with
/// the command, so the measurement starts when the DM has settled, without
/// a round trip through the supervisor; its answers carry the state measured.
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable, ZeroCopySend)]
#[repr(C)]
#[type_name("efc_v7_MeasureRequest")]
pub struct MeasureRequest {
    /// Request sequence number (answers carry it).
    pub req_seq: u64,
    /// The DM applied state to measure: only data taken after it settled
    /// counts. [`NO_SEQ`]: the state `after_channel_seq` names (armed).
    pub dm_applied_seq: u64,
    /// Control iteration.
    pub iteration: u64,
    /// When written to the bus [ns].
    pub t_write_ns: u64,
    /// Camera exposure time [s].
    pub exposure_s: f64,
    /// [`MeasureRole`] as `u32`.
    pub role: u32,
    /// Probe index k, or −1.
    pub probe_index: i32,
    /// Probe sign +1/−1, 0 for none.
    pub probe_sign: i32,
    /// Photodiode samples to integrate.
    pub samples: u32,
    /// Devices asked: a bit set of [`DEVICE_PHOTODIODE`], [`DEVICE_CAMERA`].
    pub devices: u32,
    /// The loop mode the measurement feeds (as `ControlRequest::mode`): 0
    /// fiber (the photodiode reading feeds the fibxel estimate), 1 pixel (the
    /// camera frame's dark hole feeds the pixel estimate). The devices
    /// ignore it.
    pub mode: u32,
    /// Armed request (`dm_applied_seq` = [`NO_SEQ`]): per DM channel, in
    /// [`ChannelRole`] order, the oldest command seq the measured state must
    /// include ([`NO_SEQ`]: any).
    pub after_channel_seq: [u64; 4],
    /// The wavelength (band) to read, an index of `[bands] broad`'s
    /// wavelengths behind a spectrometer or a filter; −1: every channel.
    /// Behind a filter only that band's channels are read (the others are
    /// answered [`READING_NOT_READ`]); a spectrometer reads every channel
    /// anyway. A per-band probe plan (`[control.probes] per_band`) asks so.
    pub band: i32,
    /// Zero (keeps the struct free of padding).
    pub reserved: u32,
}

impl Default for MeasureRequest {
    /// Zeros, and no command named (`after_channel_seq` all [`NO_SEQ`]): a
    /// request of DM state `dm_applied_seq`, never an armed one by accident.
    fn default() -> Self {
        MeasureRequest {
            after_channel_seq: [NO_SEQ; 4],
            band: -1,
            ..bytemuck::Zeroable::zeroed()
        }
    }
}

impl MeasureRequest {
    /// Whether the state is named by `after_channel_seq` (see the type).
    pub fn is_armed(&self) -> bool {
        self.dm_applied_seq == NO_SEQ && self.after_channel_seq.iter().any(|&s| s != NO_SEQ)
    }

    /// Whether the applied DM state `a` is the one an armed request asks
    /// for: settled, not the safe state nor a step of a ramp, and including
    /// every command named.
    pub fn fires_on(&self, a: &DmAppliedHeader) -> bool {
        a.flags & APPLIED_SETTLED != 0
            && a.flags & (APPLIED_SAFE | APPLIED_RAMPING) == 0
            && self
                .after_channel_seq
                .iter()
                .zip(a.channel_seq.iter())
                .all(|(&want, &have)| want == NO_SEQ || (have != NO_SEQ && have >= want))
    }
}

/// Header of `photodiode/samples`; payload `[f64]` consecutive samples [ADU]
/// (f64: a noiseless simulated detector is not quantised, and the closed
/// loop over the bus must reproduce the in-process one to 1e-9).
#[derive(Debug, Clone, Copy, PartialEq, Default, Pod, Zeroable, ZeroCopySend)]
#[repr(C)]
#[type_name("efc_v7_PhotodiodeBlockHeader")]
pub struct PhotodiodeBlockHeader {
    /// Sequence number of the first sample of the block (each channel's
    /// samples are numbered from 0).
    pub first_seq: u64,
    /// Time of the first sample [ns].
    pub t0_ns: u64,
    /// Sample period [ns].
    pub dt_ns: u64,
    /// DM applied state during the block ([`NO_SEQ`] if it changed within it).
    pub dm_applied_seq: u64,
    /// When written to the bus [ns].
    pub t_write_ns: u64,
    /// Number of samples.
    pub n: u32,
    /// Fiber index.
    pub fiber: u32,
    /// Channel index of a reading of several channels (wavelength index ×
    /// fibers + fiber, as [`SpectrumHeader`]'s payload); 0 for a photodiode
    /// of one fiber.
    pub channel: u32,
    /// Channels the device reads (1 for a photodiode of one fiber).
    pub n_channels: u32,
}

/// `photodiode/reading`: an integrated photodiode measurement answering a request.
#[derive(Debug, Clone, Copy, PartialEq, Default, Pod, Zeroable, ZeroCopySend)]
#[repr(C)]
#[type_name("efc_v7_PhotodiodeReading")]
pub struct PhotodiodeReading {
    /// Sequence number of readings.
    pub seq: u64,
    /// The request answered.
    pub req_seq: u64,
    /// DM applied state the samples were taken under (settled).
    pub dm_applied_seq: u64,
    /// First and last sample time [ns].
    pub t0_ns: u64,
    /// Last sample time [ns].
    pub t1_ns: u64,
    /// When written to the bus [ns].
    pub t_write_ns: u64,
    /// Mean of the samples [ADU].
    pub mean: f64,
    /// Sample variance [ADU²].
    pub variance: f64,
    /// Number of samples integrated.
    pub n: u32,
    /// Fiber index.
    pub fiber: u32,
    /// Samples at the ADC's full scale.
    pub saturated: u32,
    /// Bit set: [`READING_INCOMPLETE`], [`READING_TIMEOUT`],
    /// [`READING_CHANNEL_SATURATED`], [`READING_NOT_READ`].
    pub flags: u32,
}

/// [`PhotodiodeReading::flags`]: the DM changed before all samples asked for were taken.
pub const READING_INCOMPLETE: u32 = 1;
/// [`PhotodiodeReading::flags`]: the requested DM state was not seen in time.
pub const READING_TIMEOUT: u32 = 2;
/// [`PhotodiodeReading::flags`] of a summary of several channels: some
/// channel (not all) had samples at full scale; its values are excluded
/// from the estimate ([`PhotodiodeReading::saturated`] counts the
/// saturated samples only when every channel has some).
pub const READING_CHANNEL_SATURATED: u32 = 4;
/// [`PhotodiodeReading::flags`] of one channel's reading: not read, as the
/// request asked for another band ([`MeasureRequest::band`]); its mean is
/// NaN and its samples none. A summary of several channels carries it when
/// some were not read (its mean is then the read channels' band NI).
pub const READING_NOT_READ: u32 = 8;

/// Header of `photodiode/spectrum`: a reading of every channel of a
/// detector that reads several at once — a spectrometer behind the fiber
/// (one channel per wavelength of the run's band) or photodiodes behind
/// several fibers — answering one request. It is published just before
/// the request's `photodiode/reading`, which summarises it (the band's SMF
/// NI of fiber 0 in that reading's ADU). Payload `[f64]`: per channel, in
/// channel order (wavelength-major, then fiber: channel = wavelength index
/// × `n_fibers` + fiber, the order of the estimates' elements),
/// [`SPECTRUM_FIELDS`] values: band start [m], band end [m], mean [ADU],
/// sample variance [ADU²], samples at the ADC's full scale.
#[derive(Debug, Clone, Copy, PartialEq, Default, Pod, Zeroable, ZeroCopySend)]
#[repr(C)]
#[type_name("efc_v7_SpectrumHeader")]
pub struct SpectrumHeader {
    /// The sequence number of the `photodiode/reading` it goes with.
    pub seq: u64,
    /// The request answered.
    pub req_seq: u64,
    /// DM applied state the samples were taken under (settled).
    pub dm_applied_seq: u64,
    /// First sample time [ns].
    pub t0_ns: u64,
    /// Last sample time [ns].
    pub t1_ns: u64,
    /// When written to the bus [ns].
    pub t_write_ns: u64,
    /// Number of channels (`n_wavelengths` × `n_fibers`).
    pub n_channels: u32,
    /// Fibers read.
    pub n_fibers: u32,
    /// Samples integrated per channel.
    pub n: u32,
    /// Bit set of the channels' flags ([`READING_INCOMPLETE`], [`READING_TIMEOUT`]).
    pub flags: u32,
}

/// Values per channel in `photodiode/spectrum`'s payload ([`SpectrumHeader`]).
pub const SPECTRUM_FIELDS: usize = 5;

/// Header of `camera/frame`; payload `[f32]` pixels [ADU], row-major, row 0 at
/// the bottom (y up), `width` fastest.
#[derive(Debug, Clone, Copy, PartialEq, Default, Pod, Zeroable, ZeroCopySend)]
#[repr(C)]
#[type_name("efc_v7_FrameHeader")]
pub struct FrameHeader {
    /// Frame sequence number.
    pub frame_seq: u64,
    /// The request answered, or [`NO_SEQ`] when free-running.
    pub req_seq: u64,
    /// DM applied state during the whole exposure.
    pub dm_applied_seq: u64,
    /// Exposure start [ns].
    pub t_acq_ns: u64,
    /// When written to the bus [ns].
    pub t_write_ns: u64,
    /// Exposure time [s].
    pub exposure_s: f64,
    /// Width [px].
    pub width: u32,
    /// Height [px].
    pub height: u32,
    /// Pixels at full well.
    pub saturated: u32,
    /// Reserved (0).
    pub reserved: u32,
}

crate::wire_enum! {
    /// What an estimate estimates ([`EstimateHeader::kind`]).
    pub enum EstimateKind {
        /// Fibxels: one overlap integral per fiber and wavelength.
        Fibxel = 0,
        /// Camera pixels of the dark hole, per wavelength.
        Pixel = 1,
        /// Fibxels of both circular polarizations (a model with `[control]
        /// opposite_polarization` > 0): `n` = 2 × the fibxels, every
        /// fibxel's x₊ (the vortex's charge +l) and then every fibxel's x₋
        /// (charge −l), each block ordered as [`EstimateKind::Fibxel`].
        FibxelTwoPolarizations = 2,
    }
}

/// Header of `estimate/field`; payload `[f64]`: `n` complex values
/// interleaved (re, im) in the model's √power units, ordered
/// wavelength-major (of both polarizations, [`EstimateKind::FibxelTwoPolarizations`]:
/// every x₊, then every x₋), then, if `has_covariance` (the EKF's estimates), `n`
/// triples (var Re x, var Im x, cov(Re x, Im x)) [model power units]: the
/// field block of each element's covariance, in the order of the values
/// (payload length 5 `n`).
#[derive(Debug, Clone, Copy, PartialEq, Default, Pod, Zeroable, ZeroCopySend)]
#[repr(C)]
#[type_name("efc_v7_EstimateHeader")]
pub struct EstimateHeader {
    /// Estimate sequence number.
    pub seq: u64,
    /// Control iteration.
    pub iteration: u64,
    /// When written to the bus [ns].
    pub t_write_ns: u64,
    /// First request whose measurement went in.
    pub first_req_seq: u64,
    /// Last request whose measurement went in.
    pub last_req_seq: u64,
    /// DM applied state (unprobed) the estimate refers to.
    pub dm_applied_seq: u64,
    /// Condition number of the probe matrix H (worst element).
    pub condition: f64,
    /// RMS residual of z − H x̂, relative to |z|.
    pub residual: f64,
    /// [`EstimateKind`] as `u32`.
    pub kind: u32,
    /// Number of complex values.
    pub n: u32,
    /// Number of wavelengths (spectral channels).
    pub n_wavelengths: u32,
    /// 1 if covariances follow the values.
    pub has_covariance: u32,
}

/// Header of `estimate/plan`: the probe plan the EKF estimator chose for
/// an iteration after its unprobed reading (`[estimator] kind = "ekf"`);
/// the supervisor runs it. Payload `[f64]`: `n` steps, each a triple
/// (probe pair k, sign ±1, amplitude [m]) in the order they are to be
/// measured; the step's DM probe is the model's unit probe shape k ×
/// sign × amplitude. `n` = 0: no probe, the estimate follows the unprobed
/// reading. The plan of a fresh filter comes in parts, a pair each, each
/// amplitude from the covariance after the pair before ([`PLAN_MORE`]).
#[derive(Debug, Clone, Copy, PartialEq, Default, Pod, Zeroable, ZeroCopySend)]
#[repr(C)]
#[type_name("efc_v7_EstimatePlanHeader")]
pub struct EstimatePlanHeader {
    /// Plan sequence number.
    pub seq: u64,
    /// Control iteration planned.
    pub iteration: u64,
    /// The measurement request whose reading the plan follows: the
    /// iteration's unprobed one, or the last step of the part before.
    pub req_seq: u64,
    /// DM applied state of that unprobed reading.
    pub dm_applied_seq: u64,
    /// When written to the bus [ns].
    pub t_write_ns: u64,
    /// Number of steps (triples in the payload).
    pub n: u32,
    /// Bit set: [`PLAN_MORE`], [`PLAN_RETRY`].
    pub flags: u32,
}

/// [`EstimatePlanHeader::flags`]: another plan follows once these steps
/// are read (it follows the reading of the last of them); without it, the
/// probe is cleared with the control update after the last step.
pub const PLAN_MORE: u32 = 1;
/// [`EstimatePlanHeader::flags`]: no estimate of this iteration will come
/// (the filter diverged and was reset): the supervisor starts the iteration
/// again (`n` = 0).
pub const PLAN_RETRY: u32 = 2;

/// `loop/status`: one line of the run's telemetry, published by the supervisor.
#[derive(Debug, Clone, Copy, PartialEq, Default, Pod, Zeroable, ZeroCopySend)]
#[repr(C)]
#[type_name("efc_v7_LoopStatus")]
pub struct LoopStatus {
    /// Status sequence number.
    pub seq: u64,
    /// Control iteration (completed).
    pub iteration: u64,
    /// When written to the bus [ns].
    pub t_write_ns: u64,
    /// SMF normalized intensity measured (band mean).
    pub ni_smf: f64,
    /// Camera normalized intensity: mean over the dark-hole pixels
    /// (`[control] dark_hole_radius_lam0_d` around the fibers) of the
    /// iteration's unprobed frame; NaN when no frame was taken.
    pub ni_camera: f64,
    /// DM surface RMS within the pupil [m].
    pub dm_rms_m: f64,
    /// DM surface peak-to-valley within the pupil [m].
    pub dm_pv_m: f64,
    /// Wall time since the run's previous report, the run's start for the
    /// first (one iteration's cycle) [s].
    pub t_iteration_s: f64,
    /// Reserved: the estimator's time is not known to the supervisor; 0 [s].
    pub t_estimate_s: f64,
    /// Reserved: the controller's time is not known to the supervisor; 0 [s].
    pub t_control_s: f64,
    /// Run state (efc-supervisor's state machine, as `u32`).
    pub state: u32,
    /// 0 fiber, 1 pixel.
    pub mode: u32,
    /// Bit set of faults seen.
    pub faults: u32,
    /// DM states measured in this run so far, the one of this report's NI
    /// included (the supervisor's measurement requests answered, a retried
    /// iteration's too; saturates at `u32::MAX`).
    pub dm_states: u32,
    /// The `control/params` in force for the next iteration (its `seq`).
    pub params_seq: u64,
    /// Their EFC gain.
    pub gain: f64,
    /// Their regularisation log10 β/β_max (NaN: the configuration's
    /// schedule).
    pub log10reg: f64,
}

/// Header of `loop/spectrum`: behind a detector of several channels, the
/// SMF NI of every channel of an iteration's result, published by the
/// supervisor with the iteration's [`LoopStatus`] (of the same `seq`).
/// Payload `[f64]`: per channel, in channel order (wavelength-major, then
/// fiber), [`LOOP_SPECTRUM_FIELDS`] values: the channel's centre
/// wavelength [m] (a photodiode's: its band's centre), its fiber, its SMF
/// NI.
#[derive(Debug, Clone, Copy, PartialEq, Default, Pod, Zeroable, ZeroCopySend)]
#[repr(C)]
#[type_name("efc_v7_LoopSpectrumHeader")]
pub struct LoopSpectrumHeader {
    /// The `seq` of the `loop/status` it goes with.
    pub seq: u64,
    /// Control iteration (completed).
    pub iteration: u64,
    /// When written to the bus [ns].
    pub t_write_ns: u64,
    /// Number of channels.
    pub n_channels: u32,
    /// Fibers read.
    pub n_fibers: u32,
}

/// Values per channel in `loop/spectrum`'s payload ([`LoopSpectrumHeader`]).
pub const LOOP_SPECTRUM_FIELDS: usize = 3;

/// Longest daemon name in a [`Heartbeat`] [bytes].
pub const NAME_LEN: usize = 32;

/// `health`: a daemon's heartbeat, published every period.
#[derive(Debug, Clone, Copy, PartialEq, Default, Pod, Zeroable, ZeroCopySend)]
#[repr(C)]
#[type_name("efc_v7_Heartbeat")]
pub struct Heartbeat {
    /// Heartbeat sequence number of this daemon (restarts from 0 with the daemon).
    pub seq: u64,
    /// When written to the bus [ns].
    pub t_write_ns: u64,
    /// The promised period [ns]; the deadline is a multiple of it.
    pub period_ns: u64,
    /// Daemon name, UTF-8, zero-padded.
    pub name: [u8; NAME_LEN],
    /// Daemon state (daemon-defined; 0 = running, 1 = degraded, 2 = faulted).
    pub state: u32,
    /// Process id.
    pub pid: u32,
    /// SHA-256 of the bytes of the configuration file the daemon loaded at
    /// its start (the launcher's copy, fixed at `efcctl up`), or all zero
    /// when the sender states none (a stand-in, `efcctl bus heartbeat`).
    pub config_sha256: [u8; 32],
}

impl Heartbeat {
    /// The name as text (up to the first zero byte; lossy for invalid UTF-8).
    pub fn name_str(&self) -> String {
        let end = self.name.iter().position(|&b| b == 0).unwrap_or(NAME_LEN);
        String::from_utf8_lossy(&self.name[..end]).into_owned()
    }
}

/// Encodes `name` into a fixed, zero-padded field (truncated to [`NAME_LEN`] bytes).
pub fn encode_name(name: &str) -> [u8; NAME_LEN] {
    let mut out = [0u8; NAME_LEN];
    let b = name.as_bytes();
    let n = b.len().min(NAME_LEN);
    out[..n].copy_from_slice(&b[..n]);
    out
}

crate::wire_enum! {
    /// Commands of the `control` service ([`ControlRequest::command`]).
    pub enum ControlCommand {
        /// Report the state only.
        Status = 0,
        /// Start a run with the request's parameters.
        Start = 1,
        /// Stop the run.
        Stop = 2,
        /// Pause after the current step.
        Pause = 3,
        /// Resume a paused run.
        Resume = 4,
        /// Change the loop's parameters from the next iteration on (the
        /// request's `gain`, `log10reg`, probe bounds and pause; NaN:
        /// unchanged), validated as the configuration is.
        Set = 5,
    }
}

crate::wire_enum! {
    /// Operator commands of the DM writer (`dm/request`, [`ControlRequest::command`]).
    pub enum DmCommand {
        /// Report the writer's state only (tripped or not).
        Status = 0,
        /// Close the loop again after a trip (refused while its cause persists).
        ResetTrip = 1,
    }
}

/// `control` request (efcctl → supervisor).
#[derive(Debug, Clone, Copy, PartialEq, Default, Pod, Zeroable, ZeroCopySend)]
#[repr(C)]
#[type_name("efc_v7_ControlRequest")]
pub struct ControlRequest {
    /// Request sequence number.
    pub seq: u64,
    /// Iterations to run (Start).
    pub iterations: u64,
    /// [`ControlCommand`] as `u32`.
    pub command: u32,
    /// 0 fiber, 1 pixel (Start).
    pub mode: u32,
    /// Set: the EFC gain (`[control] gain`); NaN: unchanged.
    pub gain: f64,
    /// Set: the EFC regularisation log10 β/β_max from the next iteration
    /// on (`[control] log10reg`, one value for every later iteration);
    /// NaN: unchanged.
    pub log10reg: f64,
    /// Set: the smallest probe amplitude [nm] (`[control.probes]
    /// min_amplitude_nm`); NaN: unchanged.
    pub probe_min_nm: f64,
    /// Set: the largest probe amplitude [nm] (`max_amplitude_nm`); NaN:
    /// unchanged.
    pub probe_max_nm: f64,
    /// Set: the pause before each iteration [s] (0: none); NaN: unchanged.
    pub pause_s: f64,
}

impl ControlRequest {
    /// A request of `command` with every parameter of Set unchanged (NaN).
    pub fn of(command: ControlCommand) -> Self {
        ControlRequest {
            command: command as u32,
            gain: f64::NAN,
            log10reg: f64::NAN,
            probe_min_nm: f64::NAN,
            probe_max_nm: f64::NAN,
            pause_s: f64::NAN,
            ..Default::default()
        }
    }
}

/// `control/params`: the loop's parameters in force from iteration
/// `from_iteration` on, published by the supervisor at start (the
/// configuration's) and after each accepted Set (the whole set, not the
/// change); the controller, the estimator and the supervisor apply them
/// from that iteration. History 1: a (re)started daemon gets the current.
#[derive(Debug, Clone, Copy, PartialEq, Default, Pod, Zeroable, ZeroCopySend)]
#[repr(C)]
#[type_name("efc_v7_LoopParams")]
pub struct LoopParams {
    /// Sequence number (0: the configuration's, at the supervisor's start).
    pub seq: u64,
    /// The Set request these come from (`ControlRequest::seq`; 0 at start).
    pub request_seq: u64,
    /// The first iteration they apply to.
    pub from_iteration: u64,
    /// When written to the bus [ns].
    pub t_write_ns: u64,
    /// EFC gain.
    pub gain: f64,
    /// EFC regularisation log10 β/β_max, for every iteration from
    /// `from_iteration` on; NaN: the configuration's schedule.
    pub log10reg: f64,
    /// Probe amplitude bounds [nm].
    pub probe_min_nm: f64,
    /// Probe amplitude bounds [nm].
    pub probe_max_nm: f64,
    /// Pause before each iteration [s].
    pub pause_s: f64,
}

/// `control` response (supervisor → efcctl).
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable, ZeroCopySend)]
#[repr(C)]
#[type_name("efc_v7_ControlResponse")]
pub struct ControlResponse {
    /// The request answered.
    pub request_seq: u64,
    /// Iteration reached.
    pub iteration: u64,
    /// Run state after the request.
    pub state: u32,
    /// 0 accepted, otherwise a refusal code.
    pub code: u32,
    /// Human-readable message, UTF-8, zero-padded.
    pub message: [u8; 112],
}

impl ControlResponse {
    /// `text` as the zero-padded [`ControlResponse::message`] field
    /// (truncated to 111 bytes, so a terminating zero always remains).
    pub fn encode_message(text: &str) -> [u8; 112] {
        let mut m = [0u8; 112];
        let b = text.as_bytes();
        let n = b.len().min(111);
        m[..n].copy_from_slice(&b[..n]);
        m
    }

    /// The message as text (up to its first zero byte).
    pub fn message_str(&self) -> String {
        let end = self
            .message
            .iter()
            .position(|&b| b == 0)
            .unwrap_or(self.message.len());
        String::from_utf8_lossy(&self.message[..end]).into_owned()
    }
}

impl Default for ControlResponse {
    fn default() -> Self {
        Zeroable::zeroed()
    }
}

/// Header of `sim/dm`: what the simulated DM was set to; payload `[f64]` heights [m].
#[derive(Debug, Clone, Copy, PartialEq, Default, Pod, Zeroable, ZeroCopySend)]
#[repr(C)]
#[type_name("efc_v7_SimDmHeader")]
pub struct SimDmHeader {
    /// The DM applied sequence this surface belongs to.
    pub applied_seq: u64,
    /// When written [ns].
    pub t_write_ns: u64,
    /// Number of heights.
    pub n: u32,
    /// Reserved (0).
    pub reserved: u32,
}

/// Header of `driver/dm/command`: the DM writer's command to the DM's
/// driver process ([`DRIVER_PROTOCOL`]; `docs/DRIVERS.md`); payload `[f64]`
/// heights [m], one per actuator, for [`DRIVER_WRITE`] (already validated
/// by the DM writer: finite, within the stroke and the step limit), none
/// otherwise.
#[derive(Debug, Clone, Copy, PartialEq, Default, Pod, Zeroable, ZeroCopySend)]
#[repr(C)]
#[type_name("efc_v7_DriverCommand")]
pub struct DriverCommand {
    /// Command sequence number, +1 each command (a restarted DM writer
    /// starts above its predecessor's: the clock at its start [ns]); the
    /// driver's acknowledgement carries it.
    pub seq: u64,
    /// The DM applied state the heights become (`dm/applied`); 0 for a
    /// safe or close command.
    pub applied_seq: u64,
    /// When written to the bus [ns].
    pub t_write_ns: u64,
    /// [`DRIVER_WRITE`], [`DRIVER_SAFE`] or [`DRIVER_CLOSE`].
    pub kind: u32,
    /// Number of heights in the payload.
    pub n: u32,
}

/// [`DriverCommand::kind`]: set the heights of the payload.
pub const DRIVER_WRITE: u32 = 1;
/// [`DriverCommand::kind`]: put the DM in its safe state by the vendor's
/// own call (the DM writer asks so on a fault, shutdown or crash).
pub const DRIVER_SAFE: u32 = 2;
/// [`DriverCommand::kind`]: the DM writer is closing the device (after its
/// safe state); the driver releases it and may exit.
pub const DRIVER_CLOSE: u32 = 3;
/// The driver protocol's version: a [`DriverAck`] of another is refused.
pub const DRIVER_PROTOCOL: u32 = 1;

/// `driver/dm/ack`: the driver's answer to one [`DriverCommand`], once the
/// device accepted it (not settled: the DM writer waits `[dm] settle_ms`).
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable, ZeroCopySend)]
#[repr(C)]
#[type_name("efc_v7_DriverAck")]
pub struct DriverAck {
    /// The command acknowledged ([`DriverCommand::seq`]).
    pub seq: u64,
    /// When written [ns].
    pub t_write_ns: u64,
    /// [`DRIVER_OK`], or the driver's error code (the device refused or
    /// failed the command): the DM writer treats it as a device fault.
    pub status: u32,
    /// [`DRIVER_PROTOCOL`].
    pub protocol: u32,
    /// The driver's reason when `status` is not [`DRIVER_OK`], UTF-8,
    /// zero-padded.
    pub message: [u8; 64],
}

/// [`DriverAck::status`]: done.
pub const DRIVER_OK: u32 = 0;

impl Default for DriverAck {
    fn default() -> Self {
        Zeroable::zeroed()
    }
}

impl DriverAck {
    /// The reason text of [`Self::message`] (up to the first zero byte).
    pub fn text(&self) -> String {
        let end = self.message.iter().position(|&b| b == 0).unwrap_or(64);
        String::from_utf8_lossy(&self.message[..end]).into_owned()
    }
}

/// `sim/ttm`: what the simulated tip-tilt mirror was set to.
#[derive(Debug, Clone, Copy, PartialEq, Default, Pod, Zeroable, ZeroCopySend)]
#[repr(C)]
#[type_name("efc_v7_SimTtm")]
pub struct SimTtm {
    /// The TTM applied sequence.
    pub applied_seq: u64,
    /// When written [ns].
    pub t_write_ns: u64,
    /// Tip [λ0/D].
    pub tip: f64,
    /// Tilt [λ0/D].
    pub tilt: f64,
}

/// `sim/expose`: a simulated camera asks the plant for the camera image of
/// DM state `dm_applied_seq` (the plant computes images only when asked:
/// it answers with a `sim/state` message of its current state carrying the
/// image).
#[derive(Debug, Clone, Copy, PartialEq, Default, Pod, Zeroable, ZeroCopySend)]
#[repr(C)]
#[type_name("efc_v7_SimExpose")]
pub struct SimExpose {
    /// The DM applied sequence whose image the camera waits for.
    pub dm_applied_seq: u64,
    /// When written [ns].
    pub t_write_ns: u64,
}

/// Header of `sim/state`: the light the simulated bench delivers for one DM
/// and TTM state, published by efc-plant after each change and, with the
/// camera image, when a camera asks on `sim/expose`. Payload `[f64]`:
/// `n_fibers` powers coupled into the fibers relative to P0 (band-weighted,
/// both polarizations), then `n_wavelengths × n_fibers` of them per
/// wavelength of the band (wavelength-major, each relative to that
/// wavelength's P0: its SMF NI), then `width × height` camera irradiances
/// relative to the non-coronagraphic PSF peak (row-major, row 0 at the
/// bottom).
#[derive(Debug, Clone, Copy, PartialEq, Default, Pod, Zeroable, ZeroCopySend)]
#[repr(C)]
#[type_name("efc_v7_SimStateHeader")]
pub struct SimStateHeader {
    /// DM applied sequence of this state ([`NO_SEQ`] before the first DM write).
    pub dm_applied_seq: u64,
    /// TTM applied sequence ([`NO_SEQ`] before the first TTM write).
    pub ttm_applied_seq: u64,
    /// When written [ns].
    pub t_write_ns: u64,
    /// Time the optics took [s].
    pub compute_s: f64,
    /// Number of fibers.
    pub n_fibers: u32,
    /// Camera width [px]; 0 in a state's first message, which carries the
    /// fiber powers alone (the image follows in another one when asked for).
    pub width: u32,
    /// Camera height [px] (0 with `width`).
    pub height: u32,
    /// The drift steps the plant had taken when it computed this light
    /// (`[plant.drift]`, modulo 2³²; 0 without drift): a drifted state is
    /// published again with the same state numbers and a new count.
    pub drift_steps: u32,
    /// Wavelengths of the plant's band (the per-wavelength powers' blocks).
    pub n_wavelengths: u32,
    /// Reserved (0).
    pub reserved: u32,
}

impl SimStateHeader {
    /// Where the per-wavelength fiber powers lie in the payload (after the
    /// band-weighted ones): `n_wavelengths × n_fibers` values.
    pub fn per_wavelength_range(&self) -> std::ops::Range<usize> {
        let nf = self.n_fibers as usize;
        nf..nf + nf * self.n_wavelengths as usize
    }

    /// Where the camera image begins in the payload.
    pub fn camera_offset(&self) -> usize {
        self.per_wavelength_range().end
    }
}
