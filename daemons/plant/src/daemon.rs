//! efc-plant: the simulated testbed (the optical truth). It takes the
//! simulated DM's surface and TTM position from the bus (`sim/dm`,
//! `sim/ttm`), recomputes the fiber powers when one of them changed (from
//! the pupil-plane modes, without a propagation) and publishes them on
//! `sim/state` for the simulated detectors; it propagates a camera image
//! only when a camera asks for one on `sim/expose`, and publishes the
//! current state again with it.

use crate::{ConfigInvalid, DaemonArgs};
use efc_bus::clock::now_ns;
use efc_bus::schema::{NO_SEQ, SimStateHeader};
use efc_bus::topics::{SimDm, SimExposeTopic, SimState, SimTtmTopic};
use efc_bus::{HeartbeatSender, MsgSubscriber, SlicePublisher, SliceSubscriber};
use efc_hw::plant::Plant;
use efc_runtime::{Daemon, Node, Startup, serve};
use std::time::Instant;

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
}

impl Bench {
    fn build(s: &Startup<'_, DaemonArgs>) -> anyhow::Result<(Bench, Node)> {
        let cfg = &s.setup.config;
        let band = cfg
            .band(s.args.band)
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
        };
        Ok((b, node))
    }

    /// Publishes the current state: its fiber powers and, with `image`, its
    /// camera image (propagated now).
    fn publish(&self, image: bool) -> anyhow::Result<()> {
        let (dm_seq, ttm_seq) = (self.dm_seq, self.ttm_seq);
        let t = Instant::now();
        let surface = self.plant.surface(&self.heights);
        let fiber_power = self.plant.fiber_power_of(&surface, self.tip_tilt);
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
            reserved: 0,
        };
        let stamp = |h: &mut SimStateHeader| h.t_write_ns = now_ns();
        self.state_pub
            .send_parts(&h, &[&fiber_power, &camera], stamp)?;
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

impl Daemon for Bench {
    type Wake = ();

    async fn start(&mut self, hb: &mut HeartbeatSender) -> anyhow::Result<()> {
        self.publish(false)?;
        hb.beat(0)?;
        self.follow(hb)
    }

    async fn ready(&mut self) -> anyhow::Result<()> {
        tokio::select! {
            r = self.dm_sub.ready() => r?,
            r = self.ttm_sub.ready() => r?,
            r = self.expose_sub.ready() => r?,
        }
        Ok(())
    }

    async fn on_ready(&mut self, (): (), hb: &mut HeartbeatSender) -> anyhow::Result<()> {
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
