//! efc-plant: the simulated testbed (the optical truth). It takes the
//! simulated DM's surface and TTM position from the bus (`sim/dm`,
//! `sim/ttm`), recomputes the light only when one of them changed, and
//! publishes it on `sim/state` for the simulated detectors: the fiber
//! powers first, then the same state with the camera image.

use efc_bus::clock::now_ns;
use efc_bus::schema::{NO_SEQ, SimStateHeader};
use efc_bus::topics::{SimDm, SimState, SimTtmTopic};
use efc_bus::{HeartbeatSender, MsgSubscriber, SlicePublisher, SliceSubscriber};
use efc_daemon::{ConfigInvalid, DaemonArgs};
use efc_hw::plant::Plant;
use efc_runtime::{Daemon, Node, Startup, serve};
use std::time::Instant;

const NAME: &str = "efc-plant";

fn main() -> std::process::ExitCode {
    serve(NAME, Bench::build)
}

/// The truth bench and the DM and TTM state it last computed the light of.
struct Bench {
    plant: Plant,
    dm_sub: SliceSubscriber<SimDm>,
    ttm_sub: MsgSubscriber<SimTtmTopic>,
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
            state_pub: node.bus.publisher::<SimState>()?,
            heights: vec![0.0; n_act],
            tip_tilt: [0.0; 2],
            dm_seq: NO_SEQ,
            ttm_seq: NO_SEQ,
        };
        Ok((b, node))
    }

    /// Computes and publishes the light of the current state.
    fn publish(&self) -> anyhow::Result<()> {
        let (dm_seq, ttm_seq) = (self.dm_seq, self.ttm_seq);
        let t = Instant::now();
        let light = self.plant.light(&self.heights, self.tip_tilt);
        let n_f = light.fiber_power.len();
        let mut h = SimStateHeader {
            dm_applied_seq: dm_seq,
            ttm_applied_seq: ttm_seq,
            t_write_ns: 0,
            compute_s: t.elapsed().as_secs_f64(),
            n_fibers: n_f as u32,
            width: 0,
            height: 0,
            reserved: 0,
        };
        let stamp = |h: &mut SimStateHeader| h.t_write_ns = now_ns();
        // The fiber powers at once (the DM's acknowledgement and the
        // photodiode wait for them), then the camera image (128² values to
        // copy) in a second message of the same state.
        self.state_pub
            .send_parts(&h, &[&light.fiber_power], stamp)?;
        h.width = light.camera_size as u32;
        h.height = light.camera_size as u32;
        self.state_pub
            .send_parts(&h, &[&light.fiber_power, &light.camera], stamp)?;
        tracing::debug!(
            dm_seq,
            ttm_seq,
            smf = light.fiber_power.first().copied().unwrap_or(0.0),
            "state published"
        );
        Ok(())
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

    /// Recomputes the light until no new state arrived meanwhile.
    fn follow(&mut self, hb: &mut HeartbeatSender) -> anyhow::Result<()> {
        while self.take()? {
            // Around a computation that may be long (a large pupil, a broad
            // band), but not on every state of a fast loop.
            hb.beat_if_due(0)?;
            self.publish()?;
            hb.beat_if_due(0)?;
        }
        Ok(())
    }
}

impl Daemon for Bench {
    type Wake = ();

    async fn start(&mut self, hb: &mut HeartbeatSender) -> anyhow::Result<()> {
        self.publish()?;
        hb.beat(0)?;
        self.follow(hb)
    }

    async fn ready(&mut self) -> anyhow::Result<()> {
        tokio::select! {
            r = self.dm_sub.ready() => r?,
            r = self.ttm_sub.ready() => r?,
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
