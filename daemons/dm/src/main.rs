//! efc-dm: the DM writer, the only process that touches the DM. It sums the
//! channels (flat, control, probe, user), validates every command in
//! efc-hw's `DmGuard` before anything reaches the device, writes it, waits
//! the settle time and publishes `dm/applied`. It starts into the safe
//! state, and returns to it on SIGTERM, on loss of a watched daemon's
//! heartbeat (the supervisor), and on a device failure. A probe whose
//! header names a measurement request (`cause_seq`) is checked on arrival
//! and held until the photodiode's reading of that request is published
//! (efc-hw's `hold`): a fiber-mode probe sequence steps on the readings.

use clap::Parser;
use efc_bus::clock::now_ns;
use efc_bus::schema::{
    APPLIED_RAMPING, APPLIED_SAFE, APPLIED_SETTLED, APPLIED_TRIPPED, ChannelRole, ControlRequest,
    ControlResponse, DmAppliedHeader, DmCommand, NO_SEQ,
};
use efc_bus::schema::{TtmApplied, TtmCommand};
use efc_bus::topics::SliceTopic;
use efc_bus::topics::{
    DmApplied, DmControl, DmFlat, DmProbe, DmRequest, DmResponse, DmUser, PdReading,
    TtmAppliedTopic, TtmCommandTopic,
};
use efc_bus::{Monitor, MsgPublisher, SlicePublisher, SliceSubscriber};
use efc_daemon::timer::PreciseTimer;
use efc_daemon::{ConfigInvalid, DaemonArgs, exit, init_logging, runtime, shutdown_signal};
use efc_hw::dm_guard::{DmGuard, DmLimits, SafeState};
use efc_hw::hold::{HeldProbe, Hold};
use efc_hw::threaded::{BenchLink, DmThread, TtmThread};
use efc_hw::watch::Watch;
use std::time::Duration;

const NAME: &str = "efc-dm";

fn main() -> std::process::ExitCode {
    init_logging();
    exit(NAME, run(&DaemonArgs::parse()))
}

/// The device (`[dm] backend`, on its own thread), the guard and the
/// applied state.
struct Writer {
    device: DmThread,
    guard: DmGuard,
    applied: SlicePublisher<DmApplied>,
    seq: u64,
    settle: Duration,
    /// The settle wait (µs resolution; tokio's timer rounds up to 1 ms).
    timer: PreciseTimer,
    iteration: u64,
}

impl Writer {
    async fn write(
        &mut self,
        heights: &[f64],
        flags: u32,
        clipped: u32,
        t_acq_ns: u64,
    ) -> anyhow::Result<()> {
        let seq = self.seq;
        self.device.write(heights, seq).await?;
        let t_write_ns = now_ns();
        self.timer.sleep(self.settle).await?;
        let h = DmAppliedHeader {
            applied_seq: seq,
            channel_seq: self.guard.channel_seq(),
            iteration: self.iteration,
            t_acq_ns,
            t_write_ns,
            t_settled_ns: now_ns(),
            clipped,
            rejected: self.guard.rejected().min(u32::MAX as u64) as u32,
            flags: flags | APPLIED_SETTLED,
            n: heights.len() as u32,
        };
        self.applied.send(&h, heights)?;
        self.seq += 1;
        Ok(())
    }

    /// Writes safe state `state` (flagged tripped while the loop is).
    async fn safe(&mut self, state: SafeState, why: &str) -> anyhow::Result<()> {
        let heights = self.guard.safe_command(state);
        tracing::warn!(?state, "DM to its safe state: {why}");
        let tripped = if self.guard.tripped() {
            APPLIED_TRIPPED
        } else {
            0
        };
        self.write(&heights, APPLIED_SAFE | tripped, 0, now_ns())
            .await
    }

    /// Writes the guard's next command; true while it is a step of a ramp
    /// (step-limited: the writer goes on until it holds the commanded
    /// heights). A command that trips the loop puts the DM in its safe state.
    async fn apply(&mut self, safe_state: SafeState, t_acq: u64) -> anyhow::Result<bool> {
        let cmd = self.guard.command();
        if cmd.tripped {
            let n = self.guard.limits().n_actuators;
            let why = format!(
                "the loop tripped open: {} of {n} actuators at their stroke limits for {} \
                 consecutive commands; `efcctl dm reset` closes it again",
                cmd.clipped_stroke,
                self.guard.limits().trip_updates
            );
            tracing::error!("{why}");
            self.safe(safe_state, &why).await?;
            return Ok(false);
        }
        let clipped = cmd.clipped_stroke + cmd.clipped_step + cmd.non_finite_sum;
        if clipped > 0 {
            tracing::warn!(
                stroke = cmd.clipped_stroke,
                step = cmd.clipped_step,
                non_finite = cmd.non_finite_sum,
                "command clipped"
            );
        }
        let ramping = cmd.clipped_step > 0;
        let flags = if ramping { APPLIED_RAMPING } else { 0 };
        if let Err(e) = self.write(&cmd.heights_m, flags, clipped, t_acq).await {
            tracing::error!("DM write failed: {e:#}");
            return Err(e);
        }
        Ok(ramping)
    }

    /// Answers an operator's request on `dm/request`; true if the DM must
    /// be written again (a trip was reset).
    fn operator(
        &mut self,
        req: &ControlRequest,
        resp: &MsgPublisher<DmResponse>,
    ) -> anyhow::Result<bool> {
        let (code, text, again) = match DmCommand::from_u32(req.command) {
            Some(DmCommand::ResetTrip) => match self.guard.try_reset_trip() {
                Ok(()) => {
                    tracing::warn!(
                        req = req.seq,
                        "trip reset by the operator: the loop may close again"
                    );
                    (
                        0,
                        "trip reset: control commands are accepted again".to_string(),
                        true,
                    )
                }
                Err(e) => {
                    tracing::warn!(req = req.seq, "trip reset refused: {e}");
                    (1, format!("trip reset refused: {e}"), false)
                }
            },
            Some(DmCommand::Status) => (
                0,
                if self.guard.tripped() {
                    "tripped"
                } else {
                    "not tripped"
                }
                .to_string(),
                false,
            ),
            None => (1, format!("unknown DM command {}", req.command), false),
        };
        resp.send(&ControlResponse {
            request_seq: req.seq,
            iteration: self.iteration,
            state: u32::from(self.guard.tripped()),
            code,
            message: ControlResponse::encode_message(&text),
        })?;
        Ok(again)
    }
}

/// The tip-tilt mirror (`[dm] ttm_backend`, on its own thread) and its
/// applied state.
struct Ttm {
    device: TtmThread,
    applied: MsgPublisher<TtmAppliedTopic>,
    seq: u64,
}

impl Ttm {
    /// Moves to `cmd` clamped to the range (a non-finite command is
    /// rejected) and publishes `ttm/applied`.
    async fn apply(&mut self, cmd: &TtmCommand) -> anyhow::Result<()> {
        let r = self.device.range_lam0_d();
        let finite = cmd.tip.is_finite() && cmd.tilt.is_finite();
        if !finite {
            tracing::error!(seq = cmd.seq, "non-finite tip-tilt command rejected");
            return Ok(());
        }
        let (tip, tilt) = (cmd.tip.clamp(-r, r), cmd.tilt.clamp(-r, r));
        self.device.write(tip, tilt, self.seq).await?;
        let t_write_ns = now_ns();
        self.applied.send(&TtmApplied {
            applied_seq: self.seq,
            command_seq: cmd.seq,
            t_write_ns,
            t_settled_ns: now_ns(),
            tip,
            tilt,
            clipped: u32::from(tip != cmd.tip || tilt != cmd.tilt),
            settled: 1,
        })?;
        self.seq += 1;
        Ok(())
    }
}

/// Drains channel `role`, handing each command whose header agrees with
/// its payload to `take` (header, heights [m]); true if any `take` did.
fn drain_with<T: SliceTopic<Header = efc_bus::schema::DmChannelHeader, Elem = f64>>(
    sub: &SliceSubscriber<T>,
    role: ChannelRole,
    mut take: impl FnMut(&efc_bus::schema::DmChannelHeader, &[f64]) -> bool,
) -> anyhow::Result<bool> {
    let mut got = false;
    while let Some(s) = sub.receive()? {
        let h = s.header();
        if h.n as usize != s.payload().len() {
            tracing::error!(
                role = role.name(),
                n = h.n,
                len = s.payload().len(),
                "header length disagrees with the payload: rejected"
            );
            continue;
        }
        got |= take(h, s.payload());
    }
    Ok(got)
}

/// Takes command `seq` of control iteration `cmd_iteration`, heights `u`
/// [m], into channel `role` of the guard; true if accepted.
fn take_command(
    guard: &mut DmGuard,
    role: ChannelRole,
    seq: u64,
    cmd_iteration: u64,
    u: &[f64],
    iteration: &mut u64,
) -> bool {
    match guard.set_channel(role, u, seq) {
        Ok(()) => {
            *iteration = (*iteration).max(cmd_iteration);
            true
        }
        Err(e) => {
            tracing::error!(role = role.name(), seq, "command rejected: {e}");
            false
        }
    }
}

/// Drains channel `role` into the guard; true if it changed.
fn drain<T: SliceTopic<Header = efc_bus::schema::DmChannelHeader, Elem = f64>>(
    sub: &SliceSubscriber<T>,
    role: ChannelRole,
    guard: &mut DmGuard,
    iteration: &mut u64,
) -> anyhow::Result<bool> {
    drain_with(sub, role, |h, u| {
        take_command(guard, role, h.seq, h.iteration, u, iteration)
    })
}

/// Drains the probe channel: a probe naming a measurement request
/// (`cause_seq`) is checked and held until that request's reading (see
/// efc-hw's `hold`); one for now is taken at once and supersedes the older
/// held probes. True if the probe channel changed.
fn drain_probe(
    sub: &SliceSubscriber<DmProbe>,
    guard: &mut DmGuard,
    hold: &mut Hold,
    iteration: &mut u64,
) -> anyhow::Result<bool> {
    let role = ChannelRole::Probe;
    drain_with(sub, role, |h, u| {
        if h.cause_seq == NO_SEQ {
            for old in hold.supersede(h.seq) {
                tracing::debug!(seq = old.seq, by = h.seq, "held probe superseded");
            }
            return take_command(guard, role, h.seq, h.iteration, u, iteration);
        }
        if let Err(e) = guard.check(role, u) {
            tracing::error!(seq = h.seq, "held probe rejected: {e}");
            return false;
        }
        let probe = HeldProbe {
            after_req: h.cause_seq,
            seq: h.seq,
            iteration: h.iteration,
            heights_m: u.to_vec(),
            since_ns: now_ns(),
        };
        let (now, dropped) = hold.offer(probe);
        if let Some(old) = dropped {
            tracing::warn!(seq = old.seq, "too many held probes: the oldest dropped");
        }
        now.is_some_and(|p| release(p, guard, iteration))
    })
}

/// Takes a released held probe into the probe channel; true if accepted.
fn release(p: HeldProbe, guard: &mut DmGuard, iteration: &mut u64) -> bool {
    take_command(
        guard,
        ChannelRole::Probe,
        p.seq,
        p.iteration,
        &p.heights_m,
        iteration,
    )
}

fn run(args: &DaemonArgs) -> anyhow::Result<()> {
    let setup = args.setup()?;
    let p = &setup.config.dm;
    let n = setup.config.optics.dm.n_act.pow(2);
    let limits = DmLimits::uniform(
        n,
        p.stroke_min_nm * 1e-9,
        p.stroke_max_nm * 1e-9,
        p.max_step_nm * 1e-9,
        p.trip_fraction,
        p.trip_updates,
    );
    let mut guard = DmGuard::new(limits).map_err(|e| ConfigInvalid(format!("dm: {e}")))?;
    if let Some(f) = &p.flat_file {
        let path = args.config_dir().join(f);
        let flat = load_flat(&path, setup.config.optics.dm.n_act)
            .map_err(|e| ConfigInvalid(format!("dm.flat_file {}: {e}", path.display())))?;
        guard
            .set_channel(ChannelRole::Flat, &flat, 0)
            .map_err(|e| ConfigInvalid(format!("dm.flat_file {}: {e}", path.display())))?;
        tracing::info!("flat map loaded from {}", path.display());
    }
    let (bus, mut hb) = setup.open(NAME, Duration::from_secs_f64(p.heartbeat_ms * 1e-3))?;
    let settle = Duration::from_secs_f64(p.settle_ms * 1e-3);
    // The devices of `[dm] backend` and `ttm_backend`, each on a thread of
    // its own (after the CPU placement of `setup.open`: they inherit it).
    let link = BenchLink {
        params: setup.bus_params.clone(),
        sizing: setup.sizing,
        daemon: NAME.into(),
    };
    let device = DmThread::open(p, n, link.clone())?;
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
    let mut ttm = Ttm {
        device: TtmThread::open(p, link)?,
        applied: bus.msg_publisher::<TtmAppliedTopic>()?,
        seq: 0,
    };
    let mut ttm_sub = bus.msg_subscriber::<TtmCommandTopic>()?;
    let mut subs = (
        bus.subscriber::<DmFlat>()?,
        bus.subscriber::<DmControl>()?,
        bus.subscriber::<DmProbe>()?,
        bus.subscriber::<DmUser>()?,
    );
    // Readings release a held probe (fiber-mode probe sequences).
    let mut readings = bus.msg_subscriber::<PdReading>()?;
    // Operators' requests (a trip reset) and their answers.
    let mut requests = bus.msg_subscriber::<DmRequest>()?;
    let responses = bus.msg_publisher::<DmResponse>()?;
    let mut hold = Hold::new();
    let mut monitor = Monitor::new(&bus)?;
    let deadline = Duration::from_secs_f64(p.deadline_ms * 1e-3);
    for w in &p.watch {
        monitor.watch(w, deadline);
    }
    let rt = runtime()?;
    let _enter = rt.enter();
    let mut w = Writer {
        device,
        guard,
        applied: bus.publisher::<DmApplied>()?,
        // A restarted writer's states must sort after its predecessor's
        // (readings and frames are matched to "this state or a later one"):
        // number them from the monotonic clock in µs at start.
        seq: now_ns() / 1000,
        settle,
        timer: PreciseTimer::new()?,
        iteration: 0,
    };
    let safe_state = p.safe_state;
    let result = rt.block_on(async {
        // The first heartbeat (systemd's READY, `efcctl up`'s "alive")
        // only once the device holds the safe state: a DM writer whose
        // device (the simulated one: the plant) has not answered yet is
        // not up. Beating before it made a run started at once find the
        // writer silent while its first write waited for a late plant.
        w.safe(safe_state, "start-up").await?;
        hb.beat(0)?;
        // The watched daemons, from now: one never heard within the
        // deadline is lost too (efc-hw's `watch`).
        let mut watch = Watch::new(&p.watch, deadline, now_ns());
        let mut last_health = std::time::Instant::now() - Duration::from_secs(1);
        let mut tick = tokio::time::interval(hb.period().min(deadline / 4));
        let stop = shutdown_signal();
        tokio::pin!(stop);
        // A step-limited write goes on towards the commanded heights, one
        // step per pass through the select (the heartbeat keeps its turn).
        let (mut ramping, mut ramp_now) = (false, false);
        loop {
            let t_acq = now_ns();
            let mut iteration = w.iteration;
            // Readings before the probes: the probe a reading releases was
            // sent before it; a probe sent after it (the supervisor woke by
            // the same reading first) is held for the next one. A reading
            // queued before its probe arrives is remembered by the hold.
            let mut got = false;
            while let Some(r) = readings.receive()? {
                if let Some(p) = hold.reading(r.req_seq, r.t_write_ns, now_ns()) {
                    got |= release(p, &mut w.guard, &mut iteration);
                }
            }
            got |= drain(&subs.0, ChannelRole::Flat, &mut w.guard, &mut iteration)?;
            got |= drain(&subs.1, ChannelRole::Control, &mut w.guard, &mut iteration)?;
            got |= drain_probe(&subs.2, &mut w.guard, &mut hold, &mut iteration)?;
            got |= drain(&subs.3, ChannelRole::User, &mut w.guard, &mut iteration)?;
            w.iteration = iteration;
            while let Some(req) = requests.receive()? {
                got |= w.operator(&req, &responses)?;
            }
            got |= std::mem::take(&mut ramp_now);
            while let Some(cmd) = ttm_sub.receive()? {
                if watch.is_lost() {
                    tracing::warn!("a watched daemon is not alive: tip-tilt command held");
                } else {
                    ttm.apply(&cmd).await?;
                }
            }
            if got {
                // Health first (at most every 20 ms: listing the nodes costs
                // ≈ 1 ms): a command must not slip through before the loss of
                // its commander is noticed.
                let due = last_health.elapsed() > Duration::from_millis(20);
                if due && let Some(why) = watch.update(&monitor.poll()?, now_ns()) {
                    drop_hold(&mut hold);
                    w.safe(safe_state, &why).await?;
                    ttm.apply(&TtmCommand::default()).await?;
                }
                if due {
                    last_health = std::time::Instant::now();
                }
                if watch.is_lost() {
                    tracing::warn!("a watched daemon is not alive: command held, DM stays safe");
                    ramping = false;
                } else if w.guard.tripped() {
                    tracing::warn!(
                        "the loop is tripped open: command held, the DM stays in its safe \
                         state until `efcctl dm reset`"
                    );
                    ramping = false;
                } else {
                    ramping = w.apply(safe_state, t_acq).await?;
                }
                continue;
            }
            tokio::select! {
                r = subs.0.ready() => r?,
                r = subs.1.ready() => r?,
                r = subs.2.ready() => r?,
                r = subs.3.ready() => r?,
                r = ttm_sub.ready() => r?,
                r = readings.ready(), if hold.is_holding() => r?,
                r = requests.ready() => r?,
                _ = std::future::ready(()), if ramping => ramp_now = true,
                _ = tick.tick() => {
                    hb.beat(u32::from(watch.is_lost()))?;
                    w.applied.update_connections()?;
                    last_health = std::time::Instant::now();
                    for p in hold.expire(now_ns()) {
                        tracing::warn!(seq = p.seq, req = p.after_req, "held probe dropped: no reading of its request");
                    }
                    if let Some(why) = watch.update(&monitor.poll()?, now_ns()) {
                        drop_hold(&mut hold);
                        w.safe(safe_state, &why).await?;
                        ttm.apply(&TtmCommand::default()).await?;
                        ramping = false;
                    }
                }
                _ = &mut stop => break,
            }
        }
        anyhow::Ok(())
    });
    // Whatever happened, leave the DM (and the TTM, centred) in their safe state.
    if let Err(e) = rt.block_on(ttm.apply(&TtmCommand::default())) {
        tracing::error!("could not centre the tip-tilt mirror: {e:#}");
    }
    let end = rt.block_on(w.safe(
        safe_state,
        if result.is_ok() {
            "shutdown"
        } else {
            "fatal error"
        },
    ));
    if let Err(e) = end {
        tracing::error!("could not write the safe state: {e:#}");
    }
    rt.block_on(w.device.close())?;
    w.device.shutdown()?;
    result
}

/// Drops the held probe: its commander was lost.
fn drop_hold(hold: &mut Hold) {
    for p in hold.clear() {
        tracing::warn!(seq = p.seq, "held probe dropped: a watched daemon was lost");
    }
}

/// The flat map from a FITS image of n×n heights [m].
fn load_flat(path: &std::path::Path, n: usize) -> anyhow::Result<Vec<f64>> {
    let (img, _) = efc_io::fits::read(path)?;
    if img.width != n || img.height != n {
        anyhow::bail!("{}×{} image for a {n}×{n} DM", img.width, img.height);
    }
    let mut out = Vec::with_capacity(n * n);
    for r in 0..n {
        for c in 0..n {
            out.push(img.get(c, r).unwrap_or(f64::NAN));
        }
    }
    Ok(out)
}
