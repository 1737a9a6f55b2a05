//! The topics of the bus: their names, message types and sizing.
//!
//! Every topic is an iceoryx2 publish-subscribe service
//! `efc/<instance>/<topic>` plus an event service of the same name that the
//! publisher notifies after each send, so consumers sleep until data arrives.
//!
//! ## Sizing, per topic
//! iceoryx2 defaults (2 publishers, 8 subscribers, a buffer of 2 samples
//! that silently overwrites the oldest) would lose data; each topic sets its
//! own. Every topic keeps iceoryx2's *safe overflow* (a full subscriber
//! buffer drops its oldest sample) because a producer — above all the DM
//! writer — must never block on a stalled consumer. Nothing is lost
//! silently: every message carries a sequence number and [`crate::Subscriber`]
//! counts gaps. The buffers are deep enough that a consumer that falls
//! behind by a whole iteration (≤ 16 steps) loses nothing:
//!
//! | topic | pubs | subs | buffer | history | why |
//! |---|---|---|---|---|---|
//! | `dm/channel/*` | 2 | 8 | 16 | 1 | owner + efcctl/replay; the DM writer, supervisor, estimator, efc-recorder, `efcctl run`'s recording, monitor; history 1 so a restarted DM writer gets each channel's current value |
//! | `dm/applied` | 2 | 10 | 32 | 1 | every daemon waits on it; history 1 gives a late joiner the current DM state |
//! | `ttm/command`, `ttm/applied` | 2 | 8 | 16 | 1 | as the DM |
//! | `measure/request` | 2 | 8 | 32 | 0 | ≤ 2·3+2 requests per iteration |
//! | `photodiode/samples` | 2 | 4 | 256 | 0 | blocks at ≤ 100 Hz: 2.5 s of slack for the recorder |
//! | `photodiode/reading` | 2 | 8 | 64 | 0 | one per request |
//! | `photodiode/spectrum` | 2 | 8 | 64 | 0 | one per request of a detector of several channels (a spectrometer, several fibers) |
//! | `camera/frame` | 2 | 6 | 8 | 0 | frames are large (pool = subs·buffer frames); one per request |
//! | `estimate/field` | 2 | 6 | 16 | 1 | one per iteration |
//! | `loop/status` | 2 | 8 | 64 | 1 | one per iteration; history 1 for `efcctl status` |
//! | `loop/spectrum` | 2 | 8 | 64 | 1 | with an iteration's `loop/status`, behind several channels |
//! | `health` | 16 | 8 | 256 | 0 | one publisher per daemon at ≤ 20 Hz |
//! | `sim/dm`, `sim/ttm` | 2 | 4 | 16 | 1 | DM writer → plant (simulation only) |
//! | `control/request`, `control/response` | 4 / 2 | 4 / 8 | 16 | 0 | efcctl ↔ supervisor (pub-sub pairs matched by sequence number) |
//! | `control/params` | 2 | 8 | 16 | 1 | supervisor → controller, estimator, recorders: one per accepted `set`; history 1 gives a (re)started daemon the parameters in force |
//! | `sim/state` | 2 | 8 | 16 | 1 | plant → simulated detectors and the DM's settle; history 1 gives a late detector the current light |
//! | `driver/dm/command`, `driver/dm/ack` | 2 | 4 | 16 | 0 | DM writer ↔ the DM's driver process (`[dm] backend = "driver"`; `docs/DRIVERS.md`) |
//! | `driver/ttm/command`, `driver/ttm/ack` | 2 | 4 | 16 | 0 | DM writer ↔ the tip-tilt mirror's driver process (`[dm] ttm_backend = "driver"`) |
//! | `sim/expose` | 4 | 6 | 16 | 0 | simulated camera (and replay, `bus send`) → plant, the recorders: the image of a state, asked for by an exposure |

use crate::schema::*;
use bytemuck::Pod;
use iceoryx2::prelude::ZeroCopySend;
use std::fmt::Debug;

/// Sizing of a topic's service (see the module table).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Qos {
    /// Maximum publishers.
    pub publishers: usize,
    /// Maximum subscribers.
    pub subscribers: usize,
    /// Samples buffered per subscriber.
    pub buffer: usize,
    /// Samples delivered to a new subscriber from the past.
    pub history: usize,
}

/// Slice lengths fixed by the bench: how long each topic's payload may be.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Sizing {
    /// DM actuators (n²).
    pub actuators: usize,
    /// Camera pixels (width × height).
    pub frame_pixels: usize,
    /// Photodiode samples per block.
    pub photodiode_block: usize,
    /// Largest estimate: complex values (fibxels or pixels × wavelengths).
    pub estimate_values: usize,
    /// Fibers of the bench.
    pub fibers: usize,
    /// Spectral channels at most: wavelengths of the broad band (a
    /// spectrometer's channels, the plant's per-wavelength powers).
    pub wavelengths: usize,
}

impl Default for Sizing {
    /// HCST-T: 12×12 DM, 256×256 camera at most, 1000-sample blocks, 4096
    /// values, 1 fiber, 5 wavelengths.
    fn default() -> Self {
        Sizing {
            actuators: 144,
            frame_pixels: 256 * 256,
            photodiode_block: 1000,
            estimate_values: 4096,
            fibers: 1,
            wavelengths: 5,
        }
    }
}

/// Everything that identifies a topic; implemented by a marker type per topic.
pub trait Topic: 'static {
    /// Topic name below `efc/<instance>/`.
    const NAME: &'static str;
    /// Stable id used in recordings.
    const ID: u16;
    /// Sizing of the service.
    const QOS: Qos;
}

/// A topic whose message is one fixed-size struct.
pub trait MsgTopic: Topic {
    /// The message.
    type Msg: Pod + ZeroCopySend + Debug + Send;
}

/// A topic whose message is a header plus a slice.
pub trait SliceTopic: Topic {
    /// The user header.
    type Header: Pod + ZeroCopySend + Debug + Default + Send;
    /// The slice element.
    type Elem: Pod + ZeroCopySend + Debug + Send;
    /// Maximum slice length for a bench.
    fn max_len(s: &Sizing) -> usize;
}

macro_rules! topic {
    ($(#[$m:meta])* $ty:ident, $name:literal, $id:literal, $qos:expr) => {
        $(#[$m])*
        #[derive(Debug, Clone, Copy)]
        pub struct $ty;
        impl Topic for $ty {
            const NAME: &'static str = $name;
            const ID: u16 = $id;
            const QOS: Qos = $qos;
        }
    };
}

const fn qos(publishers: usize, subscribers: usize, buffer: usize, history: usize) -> Qos {
    Qos {
        publishers,
        subscribers,
        buffer,
        history,
    }
}

const DM_CHANNEL_QOS: Qos = qos(2, 8, 16, 1);

topic!(
    /// `dm/channel/flat`: the flat map [m].
    DmFlat, "dm/channel/flat", 1, DM_CHANNEL_QOS);
topic!(
    /// `dm/channel/control`: the controller's correction [m].
    DmControl, "dm/channel/control", 2, DM_CHANNEL_QOS);
topic!(
    /// `dm/channel/probe`: the supervisor's probe [m].
    DmProbe, "dm/channel/probe", 3, DM_CHANNEL_QOS);
topic!(
    /// `dm/channel/user`: user offsets [m].
    DmUser, "dm/channel/user", 4, DM_CHANNEL_QOS);
topic!(
    /// `dm/applied`: the total command written to the DM [m].
    DmApplied, "dm/applied", 5, qos(2, 10, 32, 1));
topic!(
    /// `ttm/command`: tip-tilt command [λ0/D].
    TtmCommandTopic, "ttm/command", 6, qos(2, 8, 16, 1));
topic!(
    /// `ttm/applied`: tip-tilt applied [λ0/D].
    TtmAppliedTopic, "ttm/applied", 7, qos(2, 8, 16, 1));
topic!(
    /// `measure/request`: measurement requests.
    Measure, "measure/request", 8, qos(2, 8, 32, 0));
topic!(
    /// `photodiode/samples`: raw sample blocks [ADU].
    PdSamples, "photodiode/samples", 9, qos(2, 4, 256, 0));
topic!(
    /// `photodiode/reading`: integrated readings answering requests.
    PdReading, "photodiode/reading", 10, qos(2, 8, 64, 0));
topic!(
    /// `camera/frame`: camera frames [ADU].
    Frame, "camera/frame", 11, qos(2, 6, 8, 0));
topic!(
    /// `estimate/field`: complex field estimates.
    Estimate, "estimate/field", 12, qos(2, 6, 16, 1));
topic!(
    /// `loop/status`: per-iteration telemetry.
    Status, "loop/status", 13, qos(2, 8, 64, 1));
topic!(
    /// `health`: heartbeats of every daemon.
    Health, "health", 14, qos(16, 8, 256, 0));

topic!(
    /// `sim/dm`: the simulated DM's surface (DM writer → plant).
    SimDm, "sim/dm", 15, qos(2, 4, 16, 1));
topic!(
    /// `sim/ttm`: the simulated TTM's position (DM writer → plant).
    SimTtmTopic, "sim/ttm", 16, qos(2, 4, 16, 1));
topic!(
    /// `sim/state`: the light of the simulated bench (plant → detectors).
    SimState, "sim/state", 17, qos(2, 8, 16, 1));

topic!(
    /// `control/request`: efcctl → supervisor (start, stop, pause, resume, status).
    ControlIn, "control/request", 18, qos(4, 4, 16, 0));
topic!(
    /// `control/response`: supervisor → efcctl.
    ControlOut, "control/response", 19, qos(2, 8, 16, 0));

topic!(
    /// `dm/request`: efcctl → DM writer (operator commands: reset a trip, status).
    DmRequest, "dm/request", 20, qos(4, 4, 16, 0));
topic!(
    /// `dm/response`: DM writer → efcctl.
    DmResponse, "dm/response", 21, qos(2, 8, 16, 0));

topic!(
    /// `sim/expose`: a simulated camera asks the plant for an image.
    SimExposeTopic, "sim/expose", 22, qos(4, 6, 16, 0));

topic!(
    /// `estimate/plan`: the EKF estimator's probe plan of an iteration.
    EstimatePlan, "estimate/plan", 23, qos(2, 6, 16, 0));

topic!(
    /// `photodiode/spectrum`: a reading of every channel (wavelengths × fibers).
    PdSpectrum, "photodiode/spectrum", 24, qos(2, 8, 64, 0));

topic!(
    /// `loop/spectrum`: each channel's SMF NI of an iteration.
    LoopSpectrum, "loop/spectrum", 25, qos(2, 8, 64, 1));

topic!(
    /// `control/params`: the loop's parameters, from an iteration on.
    Params, "control/params", 26, qos(2, 8, 16, 1));

impl MsgTopic for Params {
    type Msg = LoopParams;
}

topic!(
    /// `driver/dm/command`: the DM writer → the DM's driver process.
    DriverDmCommand, "driver/dm/command", 27, qos(2, 4, 16, 0));
topic!(
    /// `driver/dm/ack`: the DM's driver process → the DM writer.
    DriverDmAck, "driver/dm/ack", 28, qos(2, 4, 16, 0));

impl SliceTopic for DriverDmCommand {
    type Header = DriverCommand;
    type Elem = f64;
    fn max_len(s: &Sizing) -> usize {
        s.actuators
    }
}
impl MsgTopic for DriverDmAck {
    type Msg = DriverAck;
}
topic!(
    /// `driver/ttm/command`: the DM writer → the tip-tilt mirror's driver process.
    DriverTtmCommand, "driver/ttm/command", 29, qos(2, 4, 16, 0));
topic!(
    /// `driver/ttm/ack`: the tip-tilt mirror's driver process → the DM writer.
    DriverTtmAck, "driver/ttm/ack", 30, qos(2, 4, 16, 0));

impl SliceTopic for DriverTtmCommand {
    type Header = DriverCommand;
    type Elem = f64;
    /// (tip, tilt) [λ0/D].
    fn max_len(_: &Sizing) -> usize {
        2
    }
}
impl MsgTopic for DriverTtmAck {
    type Msg = DriverAck;
}

impl SliceTopic for LoopSpectrum {
    type Header = LoopSpectrumHeader;
    type Elem = f64;
    fn max_len(s: &Sizing) -> usize {
        LOOP_SPECTRUM_FIELDS * s.fibers.max(1) * s.wavelengths.max(1)
    }
}

impl SliceTopic for PdSpectrum {
    type Header = SpectrumHeader;
    type Elem = f64;
    fn max_len(s: &Sizing) -> usize {
        SPECTRUM_FIELDS * s.fibers.max(1) * s.wavelengths.max(1)
    }
}

impl MsgTopic for SimExposeTopic {
    type Msg = SimExpose;
}

impl MsgTopic for DmRequest {
    type Msg = ControlRequest;
}
impl MsgTopic for DmResponse {
    type Msg = ControlResponse;
}
impl MsgTopic for ControlIn {
    type Msg = ControlRequest;
}
impl MsgTopic for ControlOut {
    type Msg = ControlResponse;
}

impl SliceTopic for SimDm {
    type Header = SimDmHeader;
    type Elem = f64;
    fn max_len(s: &Sizing) -> usize {
        s.actuators
    }
}
impl MsgTopic for SimTtmTopic {
    type Msg = SimTtm;
}
impl SliceTopic for SimState {
    type Header = SimStateHeader;
    type Elem = f64;
    fn max_len(s: &Sizing) -> usize {
        s.fibers * (1 + s.wavelengths.max(1)) + s.frame_pixels
    }
}

macro_rules! dm_channel {
    ($($ty:ident),*) => {$(
        impl SliceTopic for $ty {
            type Header = DmChannelHeader;
            type Elem = f64;
            fn max_len(s: &Sizing) -> usize { s.actuators }
        }
    )*};
}
dm_channel!(DmFlat, DmControl, DmProbe, DmUser);

impl SliceTopic for DmApplied {
    type Header = DmAppliedHeader;
    type Elem = f64;
    fn max_len(s: &Sizing) -> usize {
        s.actuators
    }
}
impl MsgTopic for TtmCommandTopic {
    type Msg = TtmCommand;
}
impl MsgTopic for TtmAppliedTopic {
    type Msg = TtmApplied;
}
impl MsgTopic for Measure {
    type Msg = MeasureRequest;
}
impl SliceTopic for PdSamples {
    type Header = PhotodiodeBlockHeader;
    type Elem = f64;
    fn max_len(s: &Sizing) -> usize {
        s.photodiode_block
    }
}
impl MsgTopic for PdReading {
    type Msg = PhotodiodeReading;
}
impl SliceTopic for Frame {
    type Header = FrameHeader;
    type Elem = f32;
    fn max_len(s: &Sizing) -> usize {
        s.frame_pixels
    }
}
impl SliceTopic for Estimate {
    type Header = EstimateHeader;
    type Elem = f64;
    /// Values and covariances: 2 + 3 f64 per complex value.
    fn max_len(s: &Sizing) -> usize {
        5 * s.estimate_values
    }
}
impl SliceTopic for EstimatePlan {
    type Header = EstimatePlanHeader;
    type Elem = f64;
    /// A triple (pair, sign, amplitude [m]) per step: at most both signs
    /// of every pair of up to 3 pairs, with room to spare.
    fn max_len(_: &Sizing) -> usize {
        3 * MAX_PLAN_STEPS
    }
}

/// The most steps an `estimate/plan` carries.
pub const MAX_PLAN_STEPS: usize = 16;

impl MsgTopic for Status {
    type Msg = LoopStatus;
}
impl MsgTopic for Health {
    type Msg = Heartbeat;
}

/// Static description of a topic, for listings and recordings.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TopicDesc {
    /// Topic name.
    pub name: &'static str,
    /// Recording id.
    pub id: u16,
    /// Type name of the header (or message).
    pub type_name: &'static str,
    /// Header (or message) size [bytes].
    pub header_size: usize,
    /// Slice element size [bytes], 0 for fixed messages.
    pub element_size: usize,
    /// Sizing.
    pub qos: Qos,
}

/// The iceoryx2 type name of a message type (its `#[type_name]`).
pub fn type_name<M: ZeroCopySend>() -> &'static str {
    // SAFETY: `type_name` only returns the static name given by the derive's
    // `#[type_name]`; its contract (identical layouts for every language that
    // uses the name) is what the schema promises by `#[repr(C)]` + `Pod`.
    unsafe { <M as ZeroCopySend>::type_name() }
}

fn msg_desc<T: MsgTopic>() -> TopicDesc {
    TopicDesc {
        name: T::NAME,
        id: T::ID,
        type_name: type_name::<T::Msg>(),
        header_size: size_of::<T::Msg>(),
        element_size: 0,
        qos: T::QOS,
    }
}

fn slice_desc<T: SliceTopic>() -> TopicDesc {
    TopicDesc {
        name: T::NAME,
        id: T::ID,
        type_name: type_name::<T::Header>(),
        header_size: size_of::<T::Header>(),
        element_size: size_of::<T::Elem>(),
        qos: T::QOS,
    }
}

/// `vec![$slice!(T), $msg!(U), …]` of every topic of the schema, in id
/// order, each through the macro of its kind: the one list of topics that
/// [`all_topics`], the recorder's taps (`tap`) and the schema's description
/// (`describe`) are made from, so that a new topic is in all of them.
macro_rules! for_each_topic {
    ($slice:ident, $msg:ident) => {
        vec![
            $slice!(DmFlat),
            $slice!(DmControl),
            $slice!(DmProbe),
            $slice!(DmUser),
            $slice!(DmApplied),
            $msg!(TtmCommandTopic),
            $msg!(TtmAppliedTopic),
            $msg!(Measure),
            $slice!(PdSamples),
            $msg!(PdReading),
            $slice!(Frame),
            $slice!(Estimate),
            $msg!(Status),
            $msg!(Health),
            $slice!(SimDm),
            $msg!(SimTtmTopic),
            $slice!(SimState),
            $msg!(ControlIn),
            $msg!(ControlOut),
            $msg!(DmRequest),
            $msg!(DmResponse),
            $msg!(SimExposeTopic),
            $slice!(EstimatePlan),
            $slice!(PdSpectrum),
            $slice!(LoopSpectrum),
            $msg!(Params),
            $slice!(DriverDmCommand),
            $msg!(DriverDmAck),
            $slice!(DriverTtmCommand),
            $msg!(DriverTtmAck),
        ]
    };
}
pub(crate) use for_each_topic;

/// Every topic of the schema, in id order.
pub fn all_topics() -> Vec<TopicDesc> {
    macro_rules! slice {
        ($t:ty) => {
            slice_desc::<$t>()
        };
    }
    macro_rules! msg {
        ($t:ty) => {
            msg_desc::<$t>()
        };
    }
    for_each_topic!(slice, msg)
}
