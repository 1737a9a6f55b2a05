//! The sequencer's bus adapter: every message of the topics it reads
//! becomes an [`Event`], every [`Action`] a message; the heartbeat and
//! the health monitor run here, and the timer the sequencer asks for.

use std::time::{Duration, Instant};

use efc_bus::clock::now_ns;
use efc_bus::schema::{ChannelRole, ControlResponse, DmChannelHeader, LoopStatus, MeasureRequest};
use efc_bus::topics::{
    ControlIn, ControlOut, DmApplied, DmControl, DmProbe, Frame, Measure, PdReading, Status,
};
use efc_bus::{
    Bus, HeartbeatSender, Monitor, MsgPublisher, MsgSubscriber, SlicePublisher, SliceSubscriber,
};
use efc_daemon::cpu_latency::{self, CpuLatencyRequest};
use efc_daemon::{mode_to_wire, observer, shutdown_signal};
use efc_sequencer::{Action, Ask, Event, ProbeId, Sequencer, StatusReport};

/// How often the heartbeat beats and the health monitor is read.
const HEALTH: Duration = efc_bus::health::periods::SUPERVISOR;

/// The supervisor's endpoints and what it keeps between events.
pub struct BusIo {
    hb: HeartbeatSender,
    monitor: Monitor,
    probe: SlicePublisher<DmProbe>,
    measure: MsgPublisher<Measure>,
    status: MsgPublisher<Status>,
    resp: MsgPublisher<ControlOut>,
    ctrl_in: MsgSubscriber<ControlIn>,
    applied: SliceSubscriber<DmApplied>,
    readings: MsgSubscriber<PdReading>,
    frames: SliceSubscriber<Frame>,
    control: SliceSubscriber<DmControl>,
    /// Photodiode samples per reading.
    samples: u32,
    /// `supervisor.cpu_wakeup_latency_us` [µs], and the bound while a run holds it.
    wakeup_latency: Option<u32>,
    latency: Option<CpuLatencyRequest>,
    status_seq: u64,
    epoch: Instant,
    last_health: Instant,
}

impl BusIo {
    /// Opens the endpoints on `bus`.
    pub fn open(
        bus: &Bus,
        hb: HeartbeatSender,
        monitor: Monitor,
        samples: u32,
        wakeup_latency: Option<u32>,
    ) -> Result<Self, efc_bus::BusError> {
        let now = Instant::now();
        Ok(BusIo {
            hb,
            monitor,
            probe: bus.publisher::<DmProbe>()?,
            measure: bus.msg_publisher::<Measure>()?,
            status: bus.msg_publisher::<Status>()?,
            resp: bus.msg_publisher::<ControlOut>()?,
            ctrl_in: bus.msg_subscriber::<ControlIn>()?,
            applied: bus.subscriber::<DmApplied>()?,
            readings: bus.msg_subscriber::<PdReading>()?,
            frames: bus.subscriber::<Frame>()?,
            control: bus.subscriber::<DmControl>()?,
            samples,
            wakeup_latency,
            latency: None,
            status_seq: 0,
            epoch: now,
            last_health: now - HEALTH,
        })
    }

    /// Runs `seq` on the bus until a shutdown signal (or a bus error).
    pub async fn serve(&mut self, mut seq: Sequencer) -> anyhow::Result<()> {
        let stop = shutdown_signal();
        tokio::pin!(stop);
        let mut beat = tokio::time::interval(HEALTH);
        loop {
            self.deliver(&mut seq)?;
            if seq.finished() {
                return Ok(());
            }
            let wake = seq.poll_timeout().map_or(Duration::from_secs(3600), |t| {
                (self.epoch + t).saturating_duration_since(Instant::now())
            });
            tokio::select! {
                r = self.ctrl_in.ready() => r?,
                r = self.applied.ready() => r?,
                r = self.readings.ready() => r?,
                r = self.frames.ready() => r?,
                r = self.control.ready() => r?,
                _ = tokio::time::sleep(wake) => self.feed(&mut seq, Event::Tick)?,
                _ = beat.tick() => {}
                _ = &mut stop => self.feed(&mut seq, Event::Shutdown)?,
            }
        }
    }

    /// Hands every pending message (and, when due, the health report) to
    /// `seq`, and carries out its actions.
    fn deliver(&mut self, seq: &mut Sequencer) -> anyhow::Result<()> {
        while let Some(req) = self.ctrl_in.receive()? {
            // A fresh report first: a run counts restarts from it.
            self.health(seq, true)?;
            self.feed(seq, Event::Request(req))?;
        }
        while let Some(a) = self.applied.receive()? {
            self.feed(seq, Event::Applied(*a.header(), a.payload().to_vec()))?;
        }
        while let Some(r) = self.readings.receive()? {
            self.feed(seq, Event::Reading(r))?;
        }
        while let Some(f) = self.frames.receive()? {
            self.feed(seq, Event::Frame(*f.header(), f.payload().to_vec()))?;
        }
        while let Some(c) = self.control.receive()? {
            self.feed(seq, Event::Control(*c.header(), c.payload().to_vec()))?;
        }
        self.health(seq, false)
    }

    /// Beats and reads the health monitor, if due (or `now`).
    fn health(&mut self, seq: &mut Sequencer, now: bool) -> anyhow::Result<()> {
        if !now && self.last_health.elapsed() < HEALTH {
            return Ok(());
        }
        self.last_health = Instant::now();
        self.hb.beat(0)?;
        // A late `efcctl status` gets the latest loop status (history 1).
        self.status.update_connections()?;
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
                probe,
                heights,
            } => {
                let (probe_index, probe_sign) = ProbeId::wire(probe);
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
        }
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
            t_iteration_s: 0.0,
            t_estimate_s: 0.0,
            t_control_s: 0.0,
            state: s.state,
            mode: mode_to_wire(s.mode),
            faults: 0,
            reserved: 0,
        })?;
        self.status_seq += 1;
        Ok(())
    }
}
