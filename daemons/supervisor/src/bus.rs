//! The sequencer's bus adapter: every message of the topics it reads
//! becomes an [`Event`], every [`Action`] a message; the health monitor is
//! read at each heartbeat, and the timer the sequencer asks for runs here.
//! [`Supervisor`] is efc-runtime's [`Daemon`] around the two.

use std::time::{Duration, Instant};

use crate::cpu_latency::{self, CpuLatencyRequest};
use crate::{mode_to_wire, observer};
use efc_bus::clock::now_ns;
use efc_bus::schema::{
    CLEAR_WITH_CONTROL, ChannelRole, ControlResponse, DmChannelHeader, LoopParams,
    LoopSpectrumHeader, LoopStatus, MeasureRequest, SPECTRUM_FIELDS,
};
use efc_bus::topics::{
    ControlIn, ControlOut, DmApplied, DmControl, DmProbe, EstimatePlan, Frame, LoopSpectrum,
    Measure, Params, PdReading, PdSpectrum, Status,
};
use efc_bus::{
    Bus, HeartbeatSender, Monitor, MsgPublisher, MsgSubscriber, SlicePublisher, SliceSubscriber,
};
use efc_runtime::Daemon;
use efc_sequencer::{Action, Ask, Event, ProbeId, Sequencer, StatusReport};

/// How long the supervisor sleeps when the sequencer asks for no timer.
const IDLE: Duration = Duration::from_secs(3600);

/// What woke the supervisor: a message on a topic it reads, or the timer
/// the sequencer asked for.
pub enum Wake {
    /// A subscriber has messages.
    Input,
    /// The sequencer's timer ran out.
    Timer,
}

/// The supervisor daemon: the sequencer and its bus adapter.
pub struct Supervisor {
    io: BusIo,
    seq: Sequencer,
}

impl Supervisor {
    /// The daemon running `seq` over `io`.
    pub fn new(io: BusIo, seq: Sequencer) -> Self {
        Supervisor { io, seq }
    }

    /// Hands every pending message to the sequencer; an error if it has
    /// finished before the daemon's shutdown.
    fn deliver(&mut self) -> anyhow::Result<()> {
        self.io.deliver(&mut self.seq)?;
        anyhow::ensure!(!self.seq.finished(), "the sequencer has finished");
        Ok(())
    }
}

impl Daemon for Supervisor {
    type Wake = Wake;

    async fn start(&mut self, _: &mut HeartbeatSender) -> anyhow::Result<()> {
        self.io.health(&mut self.seq)?;
        self.deliver()
    }

    async fn ready(&mut self) -> anyhow::Result<Wake> {
        let epoch = self.io.epoch;
        let wake = self.seq.poll_timeout().map_or(IDLE, |t| {
            (epoch + t).saturating_duration_since(Instant::now())
        });
        let io = &mut self.io;
        tokio::select! {
            r = io.ctrl_in.ready() => r?,
            r = io.applied.ready() => r?,
            r = io.readings.ready() => r?,
            r = io.frames.ready() => r?,
            r = io.control.ready() => r?,
            r = io.plans.ready() => r?,
            _ = tokio::time::sleep(wake) => return Ok(Wake::Timer),
        }
        Ok(Wake::Input)
    }

    async fn on_ready(&mut self, wake: Wake, _: &mut HeartbeatSender) -> anyhow::Result<()> {
        if let Wake::Timer = wake {
            self.io.feed(&mut self.seq, Event::Tick)?;
        }
        self.deliver()
    }

    /// After each heartbeat: the health monitor's report.
    async fn on_tick(&mut self, _: &mut HeartbeatSender) -> anyhow::Result<()> {
        self.io.health(&mut self.seq)?;
        self.deliver()
    }

    /// The run in progress ends (its last status says so).
    async fn on_shutdown(mut self, outcome: anyhow::Result<()>) -> anyhow::Result<()> {
        let fed = self.io.feed(&mut self.seq, Event::Shutdown);
        outcome.and(fed)
    }
}

/// The supervisor's endpoints and what it keeps between events.
pub struct BusIo {
    monitor: Monitor,
    probe: SlicePublisher<DmProbe>,
    measure: MsgPublisher<Measure>,
    status: MsgPublisher<Status>,
    /// The loop's parameters (`set`), from an iteration on.
    params: MsgPublisher<Params>,
    resp: MsgPublisher<ControlOut>,
    ctrl_in: MsgSubscriber<ControlIn>,
    applied: SliceSubscriber<DmApplied>,
    readings: MsgSubscriber<PdReading>,
    /// The spectra of a detector of several channels, handed to the model
    /// (its probe plan) before their readings.
    spectra: SliceSubscriber<PdSpectrum>,
    spectrum_store: super::model::Spectra,
    /// The detector's channels (their calibrations), and the newest
    /// spectrum of each DM state: each iteration's result is reported per
    /// channel on `loop/spectrum`.
    channels: efc_kit::Channels,
    spectrum_of_state: std::collections::BTreeMap<u64, Vec<f64>>,
    loop_spectrum: SlicePublisher<LoopSpectrum>,
    frames: SliceSubscriber<Frame>,
    control: SliceSubscriber<DmControl>,
    /// The EKF estimator's probe plans.
    plans: SliceSubscriber<EstimatePlan>,
    /// Photodiode samples per reading.
    samples: u32,
    /// `supervisor.cpu_wakeup_latency_us` [µs], and the bound while a run holds it.
    wakeup_latency: Option<u32>,
    latency: Option<CpuLatencyRequest>,
    status_seq: u64,
    epoch: Instant,
}

impl BusIo {
    /// Opens the endpoints on `bus`; the spectra go to `spectrum_store`
    /// (the model's), and are reported per channel of `channels`.
    pub fn open(
        bus: &Bus,
        monitor: Monitor,
        samples: u32,
        wakeup_latency: Option<u32>,
        (spectrum_store, channels): (super::model::Spectra, efc_kit::Channels),
    ) -> Result<Self, efc_bus::BusError> {
        Ok(BusIo {
            monitor,
            probe: bus.publisher::<DmProbe>()?,
            measure: bus.msg_publisher::<Measure>()?,
            status: bus.msg_publisher::<Status>()?,
            params: bus.msg_publisher::<Params>()?,
            resp: bus.msg_publisher::<ControlOut>()?,
            ctrl_in: bus.msg_subscriber::<ControlIn>()?,
            applied: bus.subscriber::<DmApplied>()?,
            readings: bus.msg_subscriber::<PdReading>()?,
            spectra: bus.subscriber::<PdSpectrum>()?,
            spectrum_store,
            channels,
            spectrum_of_state: Default::default(),
            loop_spectrum: bus.publisher::<LoopSpectrum>()?,
            frames: bus.subscriber::<Frame>()?,
            control: bus.subscriber::<DmControl>()?,
            plans: bus.subscriber::<EstimatePlan>()?,
            samples,
            wakeup_latency,
            latency: None,
            status_seq: 0,
            epoch: Instant::now(),
        })
    }

    /// Hands every pending message to `seq`, and carries out its actions.
    fn deliver(&mut self, seq: &mut Sequencer) -> anyhow::Result<()> {
        while let Some(req) = self.ctrl_in.receive()? {
            // A fresh report first: a run counts restarts from it.
            self.health(seq)?;
            self.feed(seq, Event::Request(req))?;
        }
        while let Some(a) = self.applied.receive()? {
            self.feed(seq, Event::Applied(*a.header(), a.payload().to_vec()))?;
        }
        while let Some(r) = self.readings.receive()? {
            // A reading's spectrum was published before it.
            while let Some(s) = self.spectra.receive()? {
                let h = *s.header();
                if let Ok(ni) = self.channels.check(&h, s.payload()).map(|()| {
                    (s.payload().chunks(SPECTRUM_FIELDS).enumerate())
                        .map(|(k, c)| self.channels.ni(k, c[2]))
                        .collect::<Vec<f64>>()
                }) {
                    self.spectrum_of_state.insert(h.dm_applied_seq, ni);
                    while self.spectrum_of_state.len() > 64 {
                        self.spectrum_of_state.pop_first();
                    }
                }
                self.spectrum_store.put(h, s.payload().to_vec());
            }
            self.feed(seq, Event::Reading(r))?;
        }
        while let Some(f) = self.frames.receive()? {
            self.feed(seq, Event::Frame(*f.header(), f.payload().to_vec()))?;
        }
        while let Some(c) = self.control.receive()? {
            self.feed(seq, Event::Control(*c.header(), c.payload().to_vec()))?;
        }
        while let Some(p) = self.plans.receive()? {
            self.feed(seq, Event::Plan(*p.header(), p.payload().to_vec()))?;
        }
        Ok(())
    }

    /// Reads the health monitor into `seq`.
    fn health(&mut self, seq: &mut Sequencer) -> anyhow::Result<()> {
        // A late `efcctl status` gets the latest loop status and its
        // channels (history 1).
        self.status.update_connections()?;
        self.loop_spectrum.update_connections()?;
        let report = self.monitor.poll()?;
        self.feed(seq, Event::Health(report))
    }

    /// Hands `ev` to `seq` and carries out its actions.
    fn feed(&mut self, seq: &mut Sequencer, ev: Event) -> anyhow::Result<()> {
        let mut actions = seq.on(ev, self.epoch.elapsed());
        loop {
            for a in actions {
                self.act(a)?;
            }
            if !seq.must_resume() {
                return Ok(());
            }
            actions = seq.resume(self.epoch.elapsed());
        }
    }

    fn act(&mut self, a: Action) -> anyhow::Result<()> {
        match a {
            Action::Probe {
                seq,
                iteration,
                after_req,
                with_control,
                probe,
                heights,
            } => {
                let (probe_index, mut probe_sign) = ProbeId::wire(probe);
                if with_control && probe.is_none() {
                    probe_sign = CLEAR_WITH_CONTROL;
                }
                let h = DmChannelHeader {
                    seq,
                    iteration,
                    cause_seq: after_req,
                    t_acq_ns: now_ns(),
                    t_write_ns: now_ns(),
                    role: ChannelRole::Probe as u32,
                    probe_index,
                    probe_sign,
                    n: heights.len() as u32,
                };
                self.probe.send(&h, &heights)?;
            }
            Action::Measure {
                req_seq,
                iteration,
                ask,
            } => {
                self.measure.send(&self.request(req_seq, iteration, &ask))?;
            }
            Action::Status(s) => self.publish(&s)?,
            Action::Respond {
                request_seq,
                iteration,
                state,
                code,
                text,
            } => {
                self.resp.send(&ControlResponse {
                    request_seq,
                    iteration,
                    state,
                    code,
                    message: ControlResponse::encode_message(&text),
                })?;
            }
            Action::Watch(name) => {
                self.monitor.watch(&name, observer::DEADLINE);
            }
            // Held for the run, withdrawn when it ends.
            Action::Running(true) => {
                self.latency = cpu_latency::hold(self.wakeup_latency);
            }
            Action::Running(false) => self.latency = None,
            Action::Params(p) => self.publish_params(p)?,
        }
        Ok(())
    }

    /// Publishes the loop's parameters `p` on `control/params` (at start,
    /// the configuration's; then each accepted `set`).
    pub fn publish_params(&mut self, p: LoopParams) -> Result<(), efc_bus::BusError> {
        self.params.send(&LoopParams {
            t_write_ns: now_ns(),
            ..p
        })?;
        Ok(())
    }

    /// The wire request of measurement `ask`.
    fn request(&self, req_seq: u64, iteration: u64, ask: &Ask) -> MeasureRequest {
        let (dm_applied_seq, after_channel_seq) = ask.target.wire();
        let (probe_index, probe_sign) = ProbeId::wire(ask.probe);
        MeasureRequest {
            req_seq,
            dm_applied_seq,
            after_channel_seq,
            iteration,
            t_write_ns: now_ns(),
            exposure_s: ask.exposure_s,
            role: ask.role as u32,
            probe_index,
            probe_sign,
            samples: self.samples,
            devices: ask.devices,
            mode: mode_to_wire(ask.mode),
            band: ProbeId::band_wire(ask.probe),
            reserved: 0,
        }
    }

    fn publish(&mut self, s: &StatusReport) -> Result<(), efc_bus::BusError> {
        self.status.send(&LoopStatus {
            seq: self.status_seq,
            iteration: s.iteration,
            t_write_ns: now_ns(),
            ni_smf: s.ni_smf,
            ni_camera: s.ni_camera,
            dm_rms_m: s.dm_rms_m,
            dm_pv_m: s.dm_pv_m,
            t_iteration_s: s.t_iteration_s,
            t_estimate_s: 0.0,
            t_control_s: 0.0,
            state: s.state,
            mode: mode_to_wire(s.mode),
            faults: 0,
            dm_states: u32::try_from(s.dm_states).unwrap_or(u32::MAX),
            params_seq: s.params_seq,
            gain: s.gain,
            log10reg: s.log10reg,
        })?;
        // Behind several channels: each channel's NI of the result.
        if let Some(ni) = s
            .measured_state
            .and_then(|d| self.spectrum_of_state.get(&d))
        {
            let c = &self.channels;
            let h = LoopSpectrumHeader {
                seq: self.status_seq,
                iteration: s.iteration,
                t_write_ns: now_ns(),
                n_channels: ni.len() as u32,
                n_fibers: c.n_fibers as u32,
            };
            let payload: Vec<f64> = (ni.iter().enumerate())
                .flat_map(|(k, &v)| {
                    let (lo, hi) = c.bands_m[k];
                    [(lo + hi) / 2.0, c.specs[k].fiber as f64, v]
                })
                .collect();
            self.loop_spectrum.send(&h, &payload)?;
        }
        self.status_seq += 1;
        Ok(())
    }
}
