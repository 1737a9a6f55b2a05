//! efc-plant: the simulated testbed (the optical truth). It takes the
//! simulated DM's surface and TTM position from the bus (`sim/dm`,
//! `sim/ttm`), recomputes the fiber powers when one of them changed (from
//! the pupil-plane modes, without a propagation) and publishes them on
//! `sim/state` for the simulated detectors; it propagates a camera image
//! only when a camera asks for one on `sim/expose`, and publishes the
//! current state again with it. With `[plant.drift]` the bench drifts on
//! its own clock: a step of the walk every `step_period_s`, after which
//! the light of the current DM and TTM state is published again (the same
//! state numbers: the detectors see the light change under a DM at rest).

use crate::{ConfigInvalid, DaemonArgs};
use efc_bus::clock::now_ns;
use efc_bus::schema::{NO_SEQ, SimStateHeader};
use efc_bus::topics::{SimDm, SimExposeTopic, SimState, SimTtmTopic};
use efc_bus::{HeartbeatSender, MsgSubscriber, SlicePublisher, SliceSubscriber};
use efc_hw::plant::Plant;
use efc_runtime::{Daemon, Node, Startup, serve};
use std::time::{Duration, Instant};

const NAME: &str = "efc-plant";

/// The daemon's entry point: its binary's `main` (the process's exit code).
pub fn main() -> std::process::ExitCode {
    serve(NAME, Bench::build)
}

/// The truth bench and the DM and TTM state it last computed the light of.
struct Bench {
    plant: Plant,
    dm_sub: SliceSubscriber<SimDm>,
    ttm_sub: MsgSubscriber<SimTtmTopic>,
    expose_sub: MsgSubscriber<SimExposeTopic>,
    state_pub: SlicePublisher<SimState>,
    /// The DM surface [m], one height per actuator.
    heights: Vec<f64>,
    /// The TTM position (tip, tilt) [λ0/D].
    tip_tilt: [f64; 2],
    dm_seq: u64,
    ttm_seq: u64,
    /// With drift: the step period and when the next step is due.
    drift: Option<(Duration, tokio::time::Instant)>,
    /// Drift steps taken since start.
    drift_steps: u64,
}

/// What woke the plant.
pub enum Woken {
    /// A message on the bus.
    Bus,
    /// The drift's next step is due.
    Drift,
}

/// At most this many drift steps are caught up at once; further behind,
/// the walk's clock starts again from now (and says so).
const MAX_CATCH_UP: u32 = 10;

impl Bench {
    fn build(s: &Startup<'_, DaemonArgs>) -> anyhow::Result<(Bench, Node)> {
        let cfg = &s.setup.config;
        let band = cfg
            .band(s.args.band.unwrap_or(cfg.bands.light))
            .map_err(|e| ConfigInvalid(e.to_string()))?;
        let t0 = Instant::now();
        let plant = Plant::new(&cfg.optics, &band, &cfg.plant, s.args.seed)
            .map_err(|e| ConfigInvalid(e.to_string()))?;
        tracing::info!(
            "truth bench built in {:.2} s ({} wavelengths)",
            t0.elapsed().as_secs_f64(),
            band.wavelengths_m.len()
        );
        let node = s.node(efc_bus::health::periods::PLANT)?;
        let n_act = plant.n_actuators();
        let drift = plant.drift_period_s().map(|p| {
            let period = Duration::from_secs_f64(p);
            tracing::info!(
                period_s = p,
                "the bench drifts: a step of the walk every period"
            );
            (period, tokio::time::Instant::now() + period)
        });
        let b = Bench {
            plant,
            dm_sub: node.bus.subscriber::<SimDm>()?,
            ttm_sub: node.bus.msg_subscriber::<SimTtmTopic>()?,
            expose_sub: node.bus.msg_subscriber::<SimExposeTopic>()?,
            state_pub: node.bus.publisher::<SimState>()?,
            heights: vec![0.0; n_act],
            tip_tilt: [0.0; 2],
            dm_seq: NO_SEQ,
            ttm_seq: NO_SEQ,
            drift,
            drift_steps: 0,
        };
        Ok((b, node))
    }

    /// Publishes the current state: its fiber powers and, with `image`, its
    /// camera image (propagated now).
    fn publish(&self, image: bool) -> anyhow::Result<()> {
        let (dm_seq, ttm_seq) = (self.dm_seq, self.ttm_seq);
        let t = Instant::now();
        let surface = self.plant.surface(&self.heights);
        let (fiber_power, per_wavelength) = self.plant.fiber_powers_of(&surface, self.tip_tilt);
        let (camera, size) = if image {
            self.plant.camera_of(&surface, self.tip_tilt)
        } else {
            (Vec::new(), 0)
        };
        let h = SimStateHeader {
            dm_applied_seq: dm_seq,
            ttm_applied_seq: ttm_seq,
            t_write_ns: 0,
            compute_s: t.elapsed().as_secs_f64(),
            n_fibers: fiber_power.len() as u32,
            width: size as u32,
            height: size as u32,
            drift_steps: self.drift_steps as u32,
            n_wavelengths: (per_wavelength.len() / fiber_power.len().max(1)) as u32,
            reserved: 0,
        };
        let stamp = |h: &mut SimStateHeader| h.t_write_ns = now_ns();
        self.state_pub
            .send_parts(&h, &[&fiber_power, &per_wavelength, &camera], stamp)?;
        tracing::debug!(
            dm_seq,
            ttm_seq,
            image,
            smf = fiber_power.first().copied().unwrap_or(0.0),
            "state published"
        );
        Ok(())
    }

    /// Drains the cameras' requests; true if any camera asked for an image.
    fn asked(&mut self) -> anyhow::Result<bool> {
        let mut asked = false;
        while self.expose_sub.receive()?.is_some() {
            asked = true;
        }
        Ok(asked)
    }

    /// Takes in the new DM and TTM states; true if either changed.
    fn take(&mut self) -> anyhow::Result<bool> {
        let mut changed = false;
        let n_act = self.heights.len();
        while let Some(s) = self.dm_sub.receive()? {
            if s.payload().len() != n_act {
                tracing::error!(
                    len = s.payload().len(),
                    n_act,
                    "sim/dm of the wrong length ignored"
                );
                continue;
            }
            self.heights.copy_from_slice(s.payload());
            self.dm_seq = s.header().applied_seq;
            changed = true;
        }
        while let Some(t) = self.ttm_sub.receive()? {
            self.tip_tilt = [t.tip, t.tilt];
            self.ttm_seq = t.applied_seq;
            changed = true;
        }
        Ok(changed)
    }

    /// Publishes the light of each new state, and an image when a camera
    /// asked for one (of the state current then: a camera wants the light
    /// it will expose), until nothing new arrived meanwhile.
    fn follow(&mut self, hb: &mut HeartbeatSender) -> anyhow::Result<()> {
        loop {
            let changed = self.take()?;
            let image = self.asked()?;
            if !(changed || image) {
                return Ok(());
            }
            // Around a computation that may be long (an image of a large
            // pupil, a broad band), but not on every state of a fast loop.
            hb.beat_if_due(0)?;
            self.publish(image)?;
            hb.beat_if_due(0)?;
        }
    }
}

impl Bench {
    /// Takes the drift's due steps (at most [`MAX_CATCH_UP`]) and
    /// publishes the light of the current state after them.
    fn drift(&mut self) -> anyhow::Result<()> {
        let Some((period, mut next)) = self.drift else {
            return Ok(());
        };
        let now = tokio::time::Instant::now();
        let t = Instant::now();
        let mut steps = 0;
        while next <= now && steps < MAX_CATCH_UP {
            self.plant.step_drift()?;
            next += period;
            steps += 1;
        }
        if next <= now {
            tracing::warn!(
                behind_s = (now - next).as_secs_f64(),
                "the drift fell behind its clock (a step takes longer than its period?): \
                 its clock starts again from now"
            );
            next = now + period;
        }
        self.drift = Some((period, next));
        self.drift_steps += u64::from(steps);
        tracing::debug!(
            steps,
            total = self.drift_steps,
            step_s = t.elapsed().as_secs_f64(),
            "drift stepped"
        );
        self.publish(false)
    }
}

impl Daemon for Bench {
    type Wake = Woken;

    async fn start(&mut self, hb: &mut HeartbeatSender) -> anyhow::Result<()> {
        self.publish(false)?;
        hb.beat(0)?;
        self.follow(hb)
    }

    async fn ready(&mut self) -> anyhow::Result<Woken> {
        let due = self.drift.map(|(_, next)| next);
        let drift = async move {
            match due {
                Some(t) => tokio::time::sleep_until(t).await,
                None => std::future::pending().await,
            }
        };
        tokio::select! {
            r = self.dm_sub.ready() => r?,
            r = self.ttm_sub.ready() => r?,
            r = self.expose_sub.ready() => r?,
            () = drift => return Ok(Woken::Drift),
        }
        Ok(Woken::Bus)
    }

    async fn on_ready(&mut self, woken: Woken, hb: &mut HeartbeatSender) -> anyhow::Result<()> {
        if let Woken::Drift = woken {
            self.drift()?;
        }
        self.follow(hb)
    }

    async fn on_tick(&mut self, hb: &mut HeartbeatSender) -> anyhow::Result<()> {
        self.state_pub.update_connections()?;
        self.follow(hb)
    }

    async fn on_shutdown(self, outcome: anyhow::Result<()>) -> anyhow::Result<()> {
        if outcome.is_ok() {
            tracing::info!("stopping");
        }
        outcome
    }
}
