//! efc-dm: the DM writer, the only process that touches the DM. It sums the
//! channels (flat, control, probe, user), validates every command in
//! efc-hw's `DmGuard` before anything reaches the device, writes it, waits
//! the settle time and publishes `dm/applied`. It starts into the safe
//! state, and returns to it on SIGTERM, on loss of a watched daemon's
//! heartbeat (the supervisor), and on a device failure. A probe whose
//! header names a measurement request (`cause_seq`) is checked on arrival
//! and held until the photodiode's reading of that request is published
//! (efc-hw's `hold`): a fiber-mode probe sequence steps on the readings.

mod channels;
mod pass;
mod writer;

use crate::timer::PreciseTimer;
use crate::{ConfigInvalid, DaemonArgs};
use efc_bus::clock::now_ns;
use efc_bus::schema::TtmCommand;
use efc_bus::topics::{
    DmApplied, DmControl, DmFlat, DmProbe, DmRequest, DmResponse, DmUser, PdReading,
    TtmAppliedTopic, TtmCommandTopic,
};
use efc_bus::{HeartbeatSender, Monitor, MsgPublisher, MsgSubscriber, SliceSubscriber};
use efc_hw::dm_guard::SafeState;
use efc_hw::hold::Hold;
use efc_hw::threaded::{BenchLink, DmDevice, TtmThread};
use efc_hw::watch::Watch;
use efc_runtime::{Daemon, Node, Startup, serve};
use std::time::{Duration, Instant};
use writer::{Ttm, Writer, guard_of};

const NAME: &str = "efc-dm";

/// The daemon's entry point: its binary's `main` (the process's exit code).
pub fn main() -> std::process::ExitCode {
    serve(NAME, DmWriter::build)
}

/// The DM writer: the devices, its inputs, and the health of the daemons it
/// watches.
struct DmWriter {
    w: Writer,
    ttm: Ttm,
    safe_state: SafeState,
    ttm_sub: MsgSubscriber<TtmCommandTopic>,
    subs: (
        SliceSubscriber<DmFlat>,
        SliceSubscriber<DmControl>,
        SliceSubscriber<DmProbe>,
        SliceSubscriber<DmUser>,
    ),
    /// Readings release a held probe (fiber-mode probe sequences).
    readings: MsgSubscriber<PdReading>,
    /// Operators' requests (a trip reset) and their answers.
    requests: MsgSubscriber<DmRequest>,
    responses: MsgPublisher<DmResponse>,
    hold: Hold,
    monitor: Monitor,
    /// The watched daemons' names (`[dm] watch`) and their deadline.
    watched: Vec<String>,
    deadline: Duration,
    watch: Watch,
    last_health: Instant,
    /// A step-limited write goes on towards the commanded heights, one step
    /// per pass through the select (the heartbeat keeps its turn).
    ramping: bool,
    ramp_now: bool,
    /// A held clear was released outside a pass (timed out): write it.
    released: bool,
}

/// What woke the DM writer.
enum Wake {
    /// A command channel, a request or a reading.
    Input,
    /// The next step of a ramp is due.
    Ramp,
}

impl DmWriter {
    fn build(s: &Startup<'_, DaemonArgs>) -> anyhow::Result<(DmWriter, Node)> {
        let (args, setup) = (s.args, s.setup);
        let p = &setup.config.dm;
        let n = setup.config.optics.dm.n_act.pow(2);
        let guard = guard_of(args, setup, p)?;
        let node = s.node(Duration::from_secs_f64(p.heartbeat_ms * 1e-3))?;
        let bus = &node.bus;
        // The devices of `[dm] backend` and `ttm_backend`, each on a thread
        // of its own (after the CPU placement of `s.node`: they inherit it).
        let link = BenchLink {
            params: setup.bus_params.clone(),
            sizing: setup.sizing,
            daemon: NAME.into(),
        };
        let device = DmDevice::open(p, n, link.clone())?;
        // `[dm]` may only narrow the device's physical limits (checked before
        // anything is written to it).
        device.physical_limits().admit(p).map_err(|e| {
            ConfigInvalid(format!(
                "{}: dm.{}: {}",
                args.config.display(),
                e.key,
                e.reason
            ))
        })?;
        let ttm = Ttm {
            device: TtmThread::open(p, link)?,
            applied: bus.msg_publisher::<TtmAppliedTopic>()?,
            seq: 0,
        };
        let ttm_sub = bus.msg_subscriber::<TtmCommandTopic>()?;
        let subs = (
            bus.subscriber()?,
            bus.subscriber()?,
            bus.subscriber()?,
            bus.subscriber()?,
        );
        let readings = bus.msg_subscriber::<PdReading>()?;
        let requests = bus.msg_subscriber::<DmRequest>()?;
        let responses = bus.msg_publisher::<DmResponse>()?;
        let mut monitor = Monitor::new(bus)?;
        let deadline = Duration::from_secs_f64(p.deadline_ms * 1e-3);
        for w in &p.watch {
            monitor.watch(w, deadline);
        }
        let w = Writer {
            device,
            guard,
            applied: bus.publisher::<DmApplied>()?,
            // A restarted writer's states must sort after its predecessor's
            // (readings and frames are matched to "this state or a later
            // one"): number them from the monotonic clock in µs at start.
            seq: now_ns() / 1000,
            settle: Duration::from_secs_f64(p.settle_ms * 1e-3),
            timer: PreciseTimer::new()?,
            iteration: 0,
        };
        let d = DmWriter {
            w,
            ttm,
            safe_state: p.safe_state,
            ttm_sub,
            subs,
            readings,
            requests,
            responses,
            hold: Hold::new(),
            monitor,
            watch: Watch::new(&p.watch, deadline, now_ns()),
            watched: p.watch.clone(),
            deadline,
            last_health: Instant::now() - Duration::from_secs(1),
            ramping: false,
            ramp_now: false,
            released: false,
        };
        Ok((d, node))
    }
}

impl Daemon for DmWriter {
    type Wake = Wake;

    fn tick_period(&self, heartbeat: Duration) -> Duration {
        heartbeat.min(self.deadline / 4)
    }

    fn state(&self) -> u32 {
        u32::from(self.watch.is_lost())
    }

    async fn start(&mut self, hb: &mut HeartbeatSender) -> anyhow::Result<()> {
        // The first heartbeat (systemd's READY, `efcctl up`'s "alive") only
        // once the device holds the safe state: a DM writer whose device
        // (the simulated one: the plant) has not answered yet is not up.
        // Beating before it made a run started at once find the writer
        // silent while its first write waited for a late plant.
        self.w.safe(self.safe_state, "start-up").await?;
        hb.beat(0)?;
        // The watched daemons, from now: one never heard within the
        // deadline is lost too (efc-hw's `watch`).
        self.watch = Watch::new(&self.watched, self.deadline, now_ns());
        self.last_health = Instant::now() - Duration::from_secs(1);
        self.passes().await
    }

    async fn ready(&mut self) -> anyhow::Result<Wake> {
        let (subs, ramping) = (&mut self.subs, self.ramping);
        let holding = self.hold.is_holding();
        tokio::select! {
            r = subs.0.ready() => r?,
            r = subs.1.ready() => r?,
            r = subs.2.ready() => r?,
            r = subs.3.ready() => r?,
            r = self.ttm_sub.ready() => r?,
            r = self.readings.ready(), if holding => r?,
            r = self.requests.ready() => r?,
            _ = std::future::ready(()), if ramping => return Ok(Wake::Ramp),
        }
        Ok(Wake::Input)
    }

    async fn on_ready(&mut self, wake: Wake, _: &mut HeartbeatSender) -> anyhow::Result<()> {
        if let Wake::Ramp = wake {
            self.ramp_now = true;
        }
        self.passes().await
    }

    async fn on_tick(&mut self, _: &mut HeartbeatSender) -> anyhow::Result<()> {
        self.w.applied.update_connections()?;
        self.last_health = Instant::now();
        let (dropped, alone) = self.hold.expire(now_ns());
        for p in dropped {
            tracing::warn!(
                seq = p.seq,
                req = p.after_req,
                "held probe dropped: no reading of its request"
            );
        }
        for p in alone {
            tracing::warn!(
                seq = p.seq,
                "no control update for the held clear: applied alone"
            );
            let mut iteration = self.w.iteration;
            self.released |= channels::release(p, &mut self.w.guard, &mut iteration);
            self.w.iteration = iteration;
        }
        if let Some(why) = self.watch.update(&self.monitor.poll()?, now_ns()) {
            self.lost(&why).await?;
            self.ramping = false;
        }
        self.passes().await
    }

    async fn on_shutdown(mut self, outcome: anyhow::Result<()>) -> anyhow::Result<()> {
        // Whatever happened, leave the DM (and the TTM, centred) in their
        // safe state.
        if let Err(e) = self.ttm.apply(&TtmCommand::default()).await {
            tracing::error!("could not centre the tip-tilt mirror: {e:#}");
        }
        let why = if outcome.is_ok() {
            "shutdown"
        } else {
            "fatal error"
        };
        if let Err(e) = self.w.safe(self.safe_state, why).await {
            tracing::error!("could not write the safe state: {e:#}");
        }
        self.w.device.close().await?;
        self.w.device.shutdown()?;
        outcome
    }
}
