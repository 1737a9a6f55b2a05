//! efc-plant: the simulated testbed (the optical truth). It takes the
//! simulated DM's surface and TTM position from the bus (`sim/dm`,
//! `sim/ttm`), recomputes the light only when one of them changed, and
//! publishes it on `sim/state` for the simulated detectors: the fiber
//! powers first, then the same state with the camera image.

use clap::Parser;
use efc_bus::clock::now_ns;
use efc_bus::schema::{NO_SEQ, SimStateHeader};
use efc_bus::topics::{SimDm, SimState, SimTtmTopic};
use efc_config::BandKind;
use efc_daemon::{ConfigInvalid, DaemonArgs, exit, init_logging, runtime, shutdown_signal};
use efc_hw::plant::Plant;
use std::time::Instant;

const NAME: &str = "efc-plant";

fn main() -> std::process::ExitCode {
    init_logging();
    exit(NAME, run(&DaemonArgs::parse()))
}

fn run(args: &DaemonArgs) -> anyhow::Result<()> {
    let setup = args.setup()?;
    let cfg = &setup.config;
    let kind = if args.band == "broad" {
        BandKind::Broad
    } else {
        BandKind::Mono
    };
    let band = cfg.band(kind).map_err(|e| ConfigInvalid(e.to_string()))?;
    let t0 = Instant::now();
    let plant = Plant::new(&cfg.optics, &band, &cfg.plant, args.seed)
        .map_err(|e| ConfigInvalid(e.to_string()))?;
    tracing::info!(
        "truth bench built in {:.2} s ({} wavelengths)",
        t0.elapsed().as_secs_f64(),
        band.wavelengths_m.len()
    );
    let (bus, mut hb) = setup.open(NAME, efc_bus::health::periods::PLANT)?;
    let mut dm_sub = bus.subscriber::<SimDm>()?;
    let mut ttm_sub = bus.msg_subscriber::<SimTtmTopic>()?;
    let state_pub = bus.publisher::<SimState>()?;
    let n_act = plant.n_actuators();
    let mut heights = vec![0.0; n_act];
    let mut tip_tilt = [0.0; 2];
    let (mut dm_seq, mut ttm_seq) = (NO_SEQ, NO_SEQ);

    let publish =
        |heights: &[f64], tip_tilt: [f64; 2], dm_seq: u64, ttm_seq: u64| -> anyhow::Result<()> {
            let t = Instant::now();
            let light = plant.light(heights, tip_tilt);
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
            // photodiode wait for them), then the camera image (128² values
            // to copy) in a second message of the same state.
            state_pub.send_parts(&h, &[&light.fiber_power], stamp)?;
            h.width = light.camera_size as u32;
            h.height = light.camera_size as u32;
            state_pub.send_parts(&h, &[&light.fiber_power, &light.camera], stamp)?;
            tracing::debug!(
                dm_seq,
                ttm_seq,
                smf = light.fiber_power.first().copied().unwrap_or(0.0),
                "state published"
            );
            Ok(())
        };
    publish(&heights, tip_tilt, dm_seq, ttm_seq)?;
    hb.beat(0)?;

    let rt = runtime()?;
    rt.block_on(async {
        let mut tick = tokio::time::interval(hb.period());
        let stop = shutdown_signal();
        tokio::pin!(stop);
        loop {
            let mut changed = false;
            while let Some(s) = dm_sub.receive()? {
                if s.payload().len() != n_act {
                    tracing::error!(
                        len = s.payload().len(),
                        n_act,
                        "sim/dm of the wrong length ignored"
                    );
                    continue;
                }
                heights.copy_from_slice(s.payload());
                dm_seq = s.header().applied_seq;
                changed = true;
            }
            while let Some(t) = ttm_sub.receive()? {
                tip_tilt = [t.tip, t.tilt];
                ttm_seq = t.applied_seq;
                changed = true;
            }
            if changed {
                // Around a computation that may be long (a large pupil, a
                // broad band), but not on every state of a fast loop.
                hb.beat_if_due(0)?;
                publish(&heights, tip_tilt, dm_seq, ttm_seq)?;
                hb.beat_if_due(0)?;
                continue;
            }
            tokio::select! {
                r = dm_sub.ready() => r?,
                r = ttm_sub.ready() => r?,
                _ = tick.tick() => {
                    hb.beat(0)?;
                    state_pub.update_connections()?;
                }
                _ = &mut stop => break,
            }
        }
        tracing::info!("stopping");
        anyhow::Ok(())
    })
}
