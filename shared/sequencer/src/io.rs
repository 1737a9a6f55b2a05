//! What goes into the sequencer ([`Event`]) and what comes out
//! ([`Action`]): the bus messages it reads and the ones it asks to be
//! sent, in the bus's own wire types where one exists.

use efc_bus::DaemonHealth;
use efc_bus::schema::{
    ChannelRole, ControlRequest, DmAppliedHeader, DmChannelHeader, EstimatePlanHeader, FrameHeader,
    MeasureRole, NO_SEQ, PhotodiodeReading,
};
use efc_wfsc::sim::Mode;

/// Something the sequencer is told: a bus message, a health report, or
/// only that time passed ([`Event::Tick`]).
#[derive(Debug, Clone)]
pub enum Event {
    /// Nothing came; the time given with it passed (a timer the sequencer
    /// asked for, [`crate::Sequencer::poll_timeout`]).
    Tick,
    /// A `control/request` (start, stop, pause, resume, status).
    Request(ControlRequest),
    /// A state of `dm/applied`: header and the DM heights it holds [m].
    Applied(DmAppliedHeader, Vec<f64>),
    /// A photodiode reading.
    Reading(PhotodiodeReading),
    /// A camera frame: header and pixels [ADU].
    Frame(FrameHeader, Vec<f32>),
    /// A command on the DM's control channel: header and heights [m].
    Control(DmChannelHeader, Vec<f64>),
    /// An `estimate/plan`: the estimator's probe plan (header and its
    /// (pair, sign, amplitude [m]) triples), run when the model says the
    /// estimator chooses the plans ([`crate::Model::estimator_plans`]).
    Plan(EstimatePlanHeader, Vec<f64>),
    /// The health monitor's report of every daemon it watches.
    Health(Vec<DaemonHealth>),
    /// The daemon is shutting down: the run in progress ends and the
    /// sequencer finishes ([`crate::Sequencer::finished`]).
    Shutdown,
}

/// A probe of a plan: pair `k`, sign ±1, and the band it is read in.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ProbeId {
    /// Probe pair index.
    pub k: usize,
    /// +1 or −1.
    pub sign: i32,
    /// The wavelength index the probe is read in alone (a per-band plan,
    /// `[control.probes] per_band`); None: every channel of the detector.
    pub band: Option<usize>,
}

impl ProbeId {
    /// `(probe_index, probe_sign)` as the wire carries them (−1 and 0: none).
    pub fn wire(p: Option<ProbeId>) -> (i32, i32) {
        p.map_or((-1, 0), |p| (p.k as i32, p.sign))
    }

    /// [`efc_bus::schema::MeasureRequest::band`] of a measurement of `p`:
    /// its band, or −1 (every channel; the unprobed state's too).
    pub fn band_wire(p: Option<ProbeId>) -> i32 {
        p.and_then(|p| p.band).map_or(-1, |b| b as i32)
    }
}

/// The DM state a measurement is of.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Target {
    /// An applied state seen on `dm/applied`.
    State(u64),
    /// Armed: the first settled state that includes these commands, per
    /// channel (`NO_SEQ`: any); the devices wait for it themselves.
    After([u64; 4]),
}

impl Target {
    /// The first settled state that includes each of these commands
    /// (channel, seq).
    pub fn after(commands: &[(ChannelRole, u64)]) -> Self {
        let mut after = [NO_SEQ; 4];
        for &(role, seq) in commands {
            after[role as usize] = seq;
        }
        Target::After(after)
    }

    /// `(dm_applied_seq, after_channel_seq)` of a request.
    pub fn wire(self) -> (u64, [u64; 4]) {
        match self {
            Target::State(s) => (s, [NO_SEQ; 4]),
            Target::After(a) => (NO_SEQ, a),
        }
    }
}

/// A measurement to ask the devices for.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ask {
    /// The DM state it is of.
    pub target: Target,
    /// Unprobed or probe.
    pub role: MeasureRole,
    /// The probe applied, if any.
    pub probe: Option<ProbeId>,
    /// `DEVICE_*` bits: who measures.
    pub devices: u32,
    /// The loop's mode.
    pub mode: Mode,
    /// Camera exposure [s] (0 when the camera is not asked).
    pub exposure_s: f64,
}

/// Something the sequencer asks its adapter to do, in order.
#[derive(Debug, Clone, PartialEq)]
pub enum Action {
    /// Send a command on the DM's probe channel: `heights` [m], sequence
    /// number `seq`, held by the DM writer until the photodiode's reading
    /// of request `after_req` (`NO_SEQ`: apply at once).
    Probe {
        /// The command's sequence number on the probe channel.
        seq: u64,
        /// The run's iteration.
        iteration: u64,
        /// The request whose reading the DM writer waits for, or `NO_SEQ`.
        after_req: u64,
        /// A clear the DM writer holds until the iteration's control
        /// command too, and writes with it (`CLEAR_WITH_CONTROL`).
        with_control: bool,
        /// The probe (None: the probe cleared).
        probe: Option<ProbeId>,
        /// DM heights [m], one per actuator.
        heights: Vec<f64>,
    },
    /// Send measurement request `req_seq` for `ask`.
    Measure {
        /// The request's sequence number.
        req_seq: u64,
        /// The run's iteration.
        iteration: u64,
        /// What to measure.
        ask: Ask,
    },
    /// Publish a `loop/status`.
    Status(StatusReport),
    /// Answer control request `request_seq`.
    Respond {
        /// The request answered.
        request_seq: u64,
        /// The run's iteration.
        iteration: u64,
        /// The run state ([`crate::RunState`] as u32).
        state: u32,
        /// 0 ok, 1 refused.
        code: u32,
        /// Why, or "ok" (at most 111 bytes on the wire).
        text: String,
    },
    /// Watch the heartbeat of this node (the run's observer) with the
    /// observer's deadline.
    Watch(String),
    /// A run began (true: hold the CPU wake-up latency bound) or ended.
    Running(bool),
    /// Publish the loop's parameters on `control/params` (an accepted
    /// `set`; the adapter sets the time).
    Params(efc_bus::schema::LoopParams),
}

/// What a `loop/status` reports; the adapter adds the sequence number and
/// the time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StatusReport {
    /// The run's iteration.
    pub iteration: u64,
    /// The run state ([`crate::RunState`] as u32).
    pub state: u32,
    /// The loop's mode.
    pub mode: Mode,
    /// SMF normalized intensity (NaN: none this time).
    pub ni_smf: f64,
    /// Camera dark-hole mean normalized intensity (NaN: none).
    pub ni_camera: f64,
    /// RMS of the DM surface of the state measured (NaN: not seen) [m].
    pub dm_rms_m: f64,
    /// Peak-to-valley of that surface [m].
    pub dm_pv_m: f64,
    /// DM states measured in this run so far: the measurement requests
    /// answered since the run began (the reading, and the frame where one
    /// was asked for), a retried iteration's included; the state this
    /// report's NI was measured in is counted.
    pub dm_states: u64,
    /// Time since the run's previous report (for the first, since the run
    /// began) [s].
    pub t_iteration_s: f64,
    /// The DM state (`dm/applied` seq) whose reading gave `ni_smf`, when
    /// the report is an iteration's result (None: a state change's report).
    pub measured_state: Option<u64>,
    /// The `control/params` in force for the next iteration: its `seq`.
    pub params_seq: u64,
    /// Their gain.
    pub gain: f64,
    /// Their log10 β/β_max (NaN: the configuration's schedule).
    pub log10reg: f64,
}
