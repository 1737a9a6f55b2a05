//! efc-controller: EFC. It holds the model Jacobian (relinearised at the
//! current DM as the config says) and the β schedule, and turns each
//! `estimate/field` into the DM's control channel. The estimate's kind says
//! which model it belongs to: fibxels (fiber mode) or the dark-hole pixels
//! (pixel mode, whose model is built on the first such estimate).

use clap::Parser;
use efc_bus::clock::now_ns;
use efc_bus::schema::{APPLIED_TRIPPED, ChannelRole, DmChannelHeader, NO_SEQ};
use efc_bus::topics::{DmApplied, DmControl, Estimate};
use efc_bus::{SlicePublisher, SliceSubscriber};
use efc_daemon::ahead::Ahead;
use efc_daemon::{
    ConfigInvalid, DaemonArgs, Kits, Mode, exit, init_logging, mode_of_kind, runtime,
    shutdown_signal,
};
use efc_optics::C64;
use efc_wfsc::engine::Linearization;
use efc_wfsc::jacobian_file::JacobianFile;
use nalgebra::DVector;
use std::time::Duration;

const NAME: &str = "efc-controller";

fn main() -> std::process::ExitCode {
    init_logging();
    exit(NAME, run(&DaemonArgs::parse()))
}

/// Publishes a zero correction of `n` actuators with seq [`NO_SEQ`] ("not
/// set", answering no estimate): at start-up, and after a trip.
fn publish_zero(control: &SlicePublisher<DmControl>, n: usize) -> anyhow::Result<()> {
    let t = now_ns();
    let zeros = vec![0.0; n];
    control.send(
        &DmChannelHeader {
            seq: NO_SEQ,
            iteration: 0,
            cause_seq: NO_SEQ,
            t_acq_ns: t,
            t_write_ns: t,
            role: ChannelRole::Control as u32,
            probe_index: -1,
            probe_sign: 0,
            n: n as u32,
        },
        &zeros,
    )?;
    Ok(())
}

/// Whether the newest `dm/applied` state (drained) is flagged tripped.
fn tripped(applied: &SliceSubscriber<DmApplied>) -> anyhow::Result<bool> {
    let mut newest = None;
    while let Some(s) = applied.receive()? {
        newest = Some(s.header().flags);
    }
    Ok(newest.is_some_and(|f| f & APPLIED_TRIPPED != 0))
}

/// Index of a mode's linearisation.
fn slot(mode: Mode) -> usize {
    match mode {
        Mode::Fiber => 0,
        Mode::Pixel => 1,
    }
}

fn run(args: &DaemonArgs) -> anyhow::Result<()> {
    let setup = args.setup()?;
    let mut kits = Kits::new(&setup.config)?;
    let mut command = DVector::zeros(kits.fiber().n_actuators());
    let optics = serde_json::to_string(&setup.config.optics)?;
    // Per mode: the linearisation at the command the next iteration starts
    // from, computed as soon as that command is published (a file's is
    // held for the first iteration only).
    let mut lins: [Ahead<Linearization>; 2] = [Ahead::new(), Ahead::new()];
    // A calibrated Jacobian for the first iteration, if the config names
    // one: `efcctl calibrate` writes fibxel Jacobians; a pixel one (its rows
    // the dark-hole pixels) is kept for the pixel model.
    let mut pixel_file: Option<JacobianFile> = None;
    let file_path = setup
        .config
        .control
        .jacobian_file
        .as_ref()
        .map(|f| args.config_dir().join(f));
    if let Some(path) = &file_path {
        let bad = |why: String| {
            ConfigInvalid(format!(
                "{}: control.jacobian_file {}: {why}",
                args.config.display(),
                path.display()
            ))
        };
        let text = std::fs::read_to_string(path).map_err(|e| bad(e.to_string()))?;
        let file: JacobianFile = serde_json::from_str(&text).map_err(|e| bad(e.to_string()))?;
        let fiber = kits.fiber();
        // The fiber and pixel models share the DM, the controlled actuators,
        // the wavelengths and the optics: the same checks hold for both.
        file.check(&fiber.engine, &optics).map_err(bad)?;
        let channels = fiber.engine.bench().channels().len();
        let fiber_rows: usize = fiber
            .engine
            .elements()
            .iter()
            .map(|e| e.elements.len())
            .sum();
        let pixel_rows = fiber.dark_hole.pixels().len() * channels;
        if file.rows == fiber_rows {
            tracing::info!("fiber-mode Jacobian from {}", path.display());
            lins[0].set(fiber.engine.linearization_from(&file.matrix())?, 0);
        } else if file.rows == pixel_rows {
            tracing::info!(
                "pixel-mode Jacobian from {} (for the first pixel-mode iteration)",
                path.display()
            );
            pixel_file = Some(file);
        } else {
            return Err(bad(format!(
                "{} rows: a fiber-mode Jacobian of this bench has {fiber_rows}, a pixel-mode one {pixel_rows}",
                file.rows
            ))
            .into());
        }
    }
    // The bus only once the configuration (and its Jacobian file) is good.
    let (bus, mut hb) = setup.open(NAME, efc_bus::health::periods::CONTROLLER)?;
    let mut estimates = bus.subscriber::<Estimate>()?;
    let control = bus.publisher::<DmControl>()?;
    // The correction a predecessor left on the control channel died with
    // its publisher (the channel's history is the publisher's): this
    // controller starts from zero, and says so on the channel (seq NO_SEQ:
    // "not set", answering no estimate), so the DM writer (within its step
    // limit), the estimator and the supervisor all start from the same
    // command as the controller. On a first start the channel is zero anyway.
    publish_zero(&control, command.len())?;
    tracing::info!("control channel set to zero: a controller starts from no correction");
    // The DM's states, read on the heartbeat tick (never woken by them): a
    // trip zeroes the DM's correction, and the controller follows.
    let applied = bus.subscriber::<DmApplied>()?;
    let mut said_pixel = false;
    let mut seq = 0u64;
    let rt = runtime()?;
    rt.block_on(async {
        let mut beat = tokio::time::interval(hb.period());
        let stop = shutdown_signal();
        tokio::pin!(stop);
        loop {
            tokio::select! {
                r = estimates.ready() => r?,
                _ = beat.tick() => {
                    hb.beat(0)?;
                    if tripped(&applied)? && command.iter().any(|&u| u != 0.0) {
                        command.fill(0.0);
                        lins.iter_mut().for_each(Ahead::forget);
                        publish_zero(&control, command.len())?;
                        tracing::warn!(
                            "the DM writer tripped the loop open and dropped the correction: \
                             the controller starts again from zero"
                        );
                    }
                    // A DM writer or estimator (re)started since the last
                    // command gets it from the channel's history now, not
                    // at the next command: a restarted DM writer restores
                    // the correction instead of applying none.
                    control.update_connections()?;
                    continue;
                }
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
                let Some(mode) = mode_of_kind(h.kind) else {
                    tracing::error!(
                        seq = h.seq,
                        kind = h.kind,
                        "estimate of unknown kind: ignored"
                    );
                    continue;
                };
                let xhat: Vec<C64> = (0..h.n as usize)
                    .map(|i| C64::new(p[2 * i], p[2 * i + 1]))
                    .collect();
                // The pixel model is built on first use (beating meanwhile).
                while !kits.prepare(mode)? {
                    hb.beat(0)?;
                    tokio::time::sleep(Duration::from_millis(20)).await;
                }
                let Some(kit) = kits.get(mode) else { continue };
                if mode == Mode::Pixel && !said_pixel {
                    said_pixel = true;
                    match (pixel_file.take(), &file_path) {
                        (Some(file), Some(path)) => {
                            file.check(&kit.engine, &optics).map_err(|why| {
                                ConfigInvalid(format!(
                                    "control.jacobian_file {}: {why}",
                                    path.display()
                                ))
                            })?;
                            lins[1].set(kit.engine.linearization_from(&file.matrix())?, 0);
                        }
                        (None, Some(path)) => tracing::info!(
                            "control.jacobian_file {} holds a fiber-mode Jacobian: pixel mode \
                             computes the pixel Jacobian from the model",
                            path.display()
                        ),
                        _ => tracing::info!("pixel mode: the pixel Jacobian from the model"),
                    }
                }
                let i = slot(mode);
                let rows: usize = kit.engine.elements().iter().map(|e| e.elements.len()).sum();
                if rows != xhat.len() {
                    tracing::error!(
                        seq = h.seq,
                        "estimate of {} values for a {mode:?} model of {rows}: ignored",
                        xhat.len()
                    );
                    continue;
                }
                let l = lins[i].for_iteration(
                    h.iteration,
                    |it, had| kit.relinearize(it, had),
                    || kit.engine.linearize(&command),
                )?;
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
                    ?mode,
                    log10reg = up.log10reg,
                    clipped = up.clipped,
                    "control published"
                );
                seq += 1;
                // The next iteration starts from this command: its
                // Jacobian is computed now, while the DM applies it.
                lins[i].prepare(
                    h.iteration + 1,
                    |it, had| kit.relinearize(it, had),
                    || kit.engine.linearize(&command),
                )?;
            }
        }
        anyhow::Ok(())
    })
}
