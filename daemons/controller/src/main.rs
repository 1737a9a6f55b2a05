//! efc-controller: EFC. It holds the model Jacobian (relinearised at the
//! current DM as the config says) and the β schedule, and turns each
//! `estimate/field` into the DM's control channel.

use clap::Parser;
use efc_bus::clock::now_ns;
use efc_bus::schema::{ChannelRole, DmChannelHeader};
use efc_bus::topics::{DmControl, Estimate};
use efc_daemon::{
    ConfigInvalid, DaemonArgs, LoopKit, exit, init_logging, runtime, shutdown_signal,
};
use efc_optics::C64;
use efc_wfsc::jacobian_file::JacobianFile;
use nalgebra::DVector;
use std::time::Duration;

const NAME: &str = "efc-controller";

fn main() -> std::process::ExitCode {
    init_logging();
    exit(NAME, run(&DaemonArgs::parse()))
}

fn run(args: &DaemonArgs) -> anyhow::Result<()> {
    let setup = args.setup()?;
    let kit = LoopKit::new(&setup.config)?;
    let (bus, mut hb) = setup.open(NAME, Duration::from_millis(50))?;
    let mut estimates = bus.subscriber::<Estimate>()?;
    let control = bus.publisher::<DmControl>()?;
    let mut command = DVector::zeros(kit.n_actuators());
    // A calibrated Jacobian for the first iteration, if the config names one.
    let mut from_file = false;
    let mut lin = match &setup.config.control.jacobian_file {
        Some(f) => {
            let path = args
                .config
                .parent()
                .unwrap_or(std::path::Path::new("."))
                .join(f);
            let bad = |why: String| {
                ConfigInvalid(format!("control.jacobian_file {}: {why}", path.display()))
            };
            let text = std::fs::read_to_string(&path).map_err(|e| bad(e.to_string()))?;
            let file: JacobianFile = serde_json::from_str(&text).map_err(|e| bad(e.to_string()))?;
            let optics = serde_json::to_string(&setup.config.optics)?;
            file.check(&kit.engine, &optics).map_err(bad)?;
            from_file = true;
            tracing::info!("Jacobian from {}", path.display());
            Some(kit.engine.linearization_from(&file.matrix())?)
        }
        None => None,
    };
    let mut seq = 0u64;
    let rt = runtime()?;
    rt.block_on(async {
        let mut beat = tokio::time::interval(hb.period());
        let stop = shutdown_signal();
        tokio::pin!(stop);
        loop {
            tokio::select! {
                r = estimates.ready() => r?,
                _ = beat.tick() => { hb.beat(0)?; continue; }
                _ = &mut stop => break,
            }
            while let Some(s) = estimates.receive()? {
                let h = *s.header();
                let p = s.payload();
                if p.len() < 2 * h.n as usize {
                    tracing::error!(
                        seq = h.seq,
                        "estimate shorter than its header says: ignored"
                    );
                    continue;
                }
                let xhat: Vec<C64> = (0..h.n as usize)
                    .map(|i| C64::new(p[2 * i], p[2 * i + 1]))
                    .collect();
                let keep_file = from_file && h.iteration == 0;
                if !keep_file && kit.relinearize(h.iteration, lin.is_some()) {
                    lin = Some(kit.engine.linearize(&command)?);
                }
                let Some(l) = lin.as_mut() else { continue };
                let t_acq_ns = now_ns();
                let up = kit
                    .engine
                    .control_step(l, &command, &xhat, h.iteration as usize)?;
                command = up.command;
                let ch = DmChannelHeader {
                    seq,
                    iteration: h.iteration,
                    cause_seq: h.seq,
                    t_acq_ns,
                    t_write_ns: now_ns(),
                    role: ChannelRole::Control as u32,
                    probe_index: -1,
                    probe_sign: 0,
                    n: command.len() as u32,
                };
                control.send(&ch, command.as_slice())?;
                tracing::debug!(
                    it = h.iteration,
                    log10reg = up.log10reg,
                    clipped = up.clipped,
                    "control published"
                );
                seq += 1;
            }
        }
        anyhow::Ok(())
    })
}
