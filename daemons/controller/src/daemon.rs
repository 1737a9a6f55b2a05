//! efc-controller: EFC. It holds the model Jacobian (relinearised at the
//! current DM as the config says) and the β schedule, and turns each
//! `estimate/field` into the DM's control channel. The estimate's kind says
//! which model it belongs to: fibxels (fiber mode) or the dark-hole pixels
//! (pixel mode, whose model is built on the first such estimate).

mod channel;
mod jacobian;

use crate::{DaemonArgs, Mode, mode_of_kind};
use channel::{publish_zero, tripped};
use efc_bus::clock::now_ns;
use efc_bus::schema::{ChannelRole, DmChannelHeader, EstimateHeader};
use efc_bus::topics::{DmApplied, DmControl, Estimate, Params};
use efc_bus::{HeartbeatSender, MsgSubscriber, SlicePublisher, SliceSubscriber};
use efc_kit::Kits;
use efc_kit::ahead::Ahead;
use efc_optics::C64;
use efc_runtime::{Daemon, Startup, serve};
use efc_wfsc::engine::Linearization;
use efc_wfsc::jacobian_file::JacobianFile;
use jacobian::FileJacobian;
use nalgebra::DVector;
use std::path::PathBuf;
use std::time::Duration;

const NAME: &str = "efc-controller";

/// The daemon's entry point: its binary's `main` (the process's exit code).
pub fn main() -> std::process::ExitCode {
    serve(NAME, Controller::build)
}

/// Index of a mode's linearisation.
fn slot(mode: Mode) -> usize {
    match mode {
        Mode::Fiber => 0,
        Mode::Pixel => 1,
    }
}

/// The controller's state between estimates.
struct Controller {
    kits: Kits,
    /// The DM command [m] the controller last published.
    command: DVector<f64>,
    /// Per mode: the linearisation at the command the next iteration starts
    /// from, computed as soon as that command is published (a file's is
    /// held for the first iteration only).
    lins: [Ahead<Linearization>; 2],
    /// A pixel-mode Jacobian of `control.jacobian_file`, for the first
    /// pixel-mode iteration.
    pixel_file: Option<JacobianFile>,
    file_path: Option<PathBuf>,
    /// The configuration's optics (JSON), which a Jacobian file must match.
    optics: String,
    said_pixel: bool,
    seq: u64,
    estimates: SliceSubscriber<Estimate>,
    control: SlicePublisher<DmControl>,
    /// The DM's states, read on the heartbeat tick (never woken by them):
    /// a trip zeroes the DM's correction, and the controller follows.
    applied: SliceSubscriber<DmApplied>,
    /// The loop's parameters (`control/params`), applied from their
    /// iteration on.
    params: MsgSubscriber<Params>,
    follower: efc_kit::settings::ParamsFollower,
}

impl Controller {
    fn build(s: &Startup<'_, DaemonArgs>) -> anyhow::Result<(Controller, efc_runtime::Node)> {
        let (args, config) = (s.args, &s.setup.config);
        let kits = crate::kits(config)?;
        let optics = serde_json::to_string(&config.optics)?;
        let mut lins: [Ahead<Linearization>; 2] = [Ahead::new(), Ahead::new()];
        let mut pixel_file = None;
        let file_path = config
            .control
            .jacobian_file
            .as_ref()
            .map(|f| args.config_dir().join(f));
        if let Some(path) = &file_path {
            match jacobian::load(args, path, kits.fiber(), &optics)? {
                FileJacobian::Fiber(l) => lins[0].set(l, 0),
                FileJacobian::Pixel(file) => pixel_file = Some(file),
            }
        }
        // The bus only once the configuration (and its Jacobian file) is good.
        let node = s.node(efc_bus::health::periods::CONTROLLER)?;
        let command = DVector::zeros(kits.fiber().n_actuators());
        let control = node.bus.publisher::<DmControl>()?;
        // The correction a predecessor left on the control channel died with
        // its publisher (the channel's history is the publisher's): this
        // controller starts from zero, and says so on the channel (seq NO_SEQ:
        // "not set", answering no estimate), so the DM writer (within its step
        // limit), the estimator and the supervisor all start from the same
        // command as the controller. On a first start the channel is zero anyway.
        publish_zero(&control, command.len())?;
        tracing::info!("control channel set to zero: a controller starts from no correction");
        let c = Controller {
            kits,
            command,
            lins,
            pixel_file,
            file_path,
            optics,
            said_pixel: false,
            seq: 0,
            estimates: node.bus.subscriber::<Estimate>()?,
            control,
            applied: node.bus.subscriber::<DmApplied>()?,
            params: node.bus.msg_subscriber::<Params>()?,
            follower: efc_kit::settings::ParamsFollower::new(),
        };
        Ok((c, node))
    }

    /// Answers estimate `h` (values `xhat`) of the model of `mode` with a
    /// control command; the estimate has `polarizations` fields per
    /// element, which must be as many as the model has.
    async fn answer(
        &mut self,
        h: &EstimateHeader,
        (mode, polarizations): (Mode, usize),
        xhat: &[C64],
        hb: &mut HeartbeatSender,
    ) -> anyhow::Result<()> {
        // The pixel model is built on first use (beating meanwhile).
        while !self.kits.prepare(mode)? {
            hb.beat(0)?;
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        let Some(kit) = self.kits.get(mode) else {
            return Ok(());
        };
        if mode == Mode::Pixel && !self.said_pixel {
            self.said_pixel = true;
            let (file, path) = (self.pixel_file.take(), self.file_path.as_deref());
            if let Some(l) = jacobian::first_pixel(file, path, kit, &self.optics)? {
                self.lins[1].set(l, 0);
            }
        }
        // The loop's parameters due at this iteration (`efcctl set`).
        while let Some(p) = self.params.receive()? {
            self.follower.take(p);
        }
        if let Some((seq, s)) = self.follower.due(h.iteration) {
            match self.kits.apply_settings(&s) {
                Ok(()) => tracing::info!(
                    seq,
                    it = h.iteration,
                    gain = s.gain,
                    log10reg = ?s.log10reg,
                    "loop parameters applied"
                ),
                Err(e) => tracing::error!(seq, "loop parameters refused, kept the last: {e}"),
            }
        }
        let Some(kit) = self.kits.get(mode) else {
            return Ok(());
        };
        let i = slot(mode);
        let model = kit.engine.polarizations();
        if polarizations != model {
            tracing::error!(
                seq = h.seq,
                "estimate of {polarizations} polarization(s) for a model of {model} \
                 (control.opposite_polarization): ignored"
            );
            return Ok(());
        }
        let elements: usize = kit.engine.elements().iter().map(|e| e.elements.len()).sum();
        let rows = elements * model;
        if rows != xhat.len() {
            tracing::error!(
                seq = h.seq,
                "estimate of {} values for a {mode:?} model of {rows}: ignored",
                xhat.len()
            );
            return Ok(());
        }
        let command = &self.command;
        let l = self.lins[i].for_iteration(
            h.iteration,
            |it, had| kit.relinearize(it, had),
            || linearized(kit, command, hb),
        )?;
        let t_acq_ns = now_ns();
        let up = kit
            .engine
            .control_step(l, &self.command, xhat, h.iteration as usize)?;
        self.command = up.command;
        let ch = DmChannelHeader {
            seq: self.seq,
            iteration: h.iteration,
            cause_seq: h.seq,
            t_acq_ns,
            t_write_ns: now_ns(),
            role: ChannelRole::Control as u32,
            probe_index: -1,
            probe_sign: 0,
            n: self.command.len() as u32,
        };
        self.control.send(&ch, self.command.as_slice())?;
        tracing::debug!(
            it = h.iteration,
            ?mode,
            log10reg = up.log10reg,
            clipped = up.clipped,
            "control published"
        );
        self.seq += 1;
        // The next iteration starts from this command: its Jacobian is
        // computed now, while the DM applies it.
        let command = &self.command;
        self.lins[i].prepare(
            h.iteration + 1,
            |it, had| kit.relinearize(it, had),
            || linearized(kit, command, hb),
        )?;
        Ok(())
    }
}

/// The linearisation of `kit`'s model at `command` [m] with its EFC solver
/// made (the SVD), computed on a thread of its own while this one beats
/// `hb` (`efc_runtime::beating`): at a thousand actuators it takes longer
/// than the DM writer's deadline for this daemon's heartbeat.
fn linearized(
    kit: &efc_kit::LoopKit,
    command: &DVector<f64>,
    hb: &mut HeartbeatSender,
) -> Result<Linearization, efc_wfsc::sim::SimError> {
    efc_runtime::beating(hb, || {
        let mut l = kit.engine.linearize(command)?;
        l.solver()?;
        Ok(l)
    })
}

impl Daemon for Controller {
    type Wake = ();

    async fn ready(&mut self) -> anyhow::Result<()> {
        Ok(self.estimates.ready().await?)
    }

    async fn on_ready(&mut self, (): (), hb: &mut HeartbeatSender) -> anyhow::Result<()> {
        while let Some(s) = self.estimates.receive()? {
            let h = *s.header();
            let p = s.payload();
            if p.len() < 2 * h.n as usize {
                tracing::error!(
                    seq = h.seq,
                    "estimate shorter than its header says: ignored"
                );
                continue;
            }
            let Some((mode, polarizations)) = mode_of_kind(h.kind) else {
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
            drop(s);
            self.answer(&h, (mode, polarizations), &xhat, hb).await?;
        }
        Ok(())
    }

    async fn on_tick(&mut self, _: &mut HeartbeatSender) -> anyhow::Result<()> {
        if tripped(&self.applied)? && self.command.iter().any(|&u| u != 0.0) {
            self.command.fill(0.0);
            self.lins.iter_mut().for_each(Ahead::forget);
            publish_zero(&self.control, self.command.len())?;
            tracing::warn!(
                "the DM writer tripped the loop open and dropped the correction: \
                 the controller starts again from zero"
            );
        }
        // A DM writer or estimator (re)started since the last command gets
        // it from the channel's history now, not at the next command: a
        // restarted DM writer restores the correction instead of applying
        // none.
        self.control.update_connections()?;
        Ok(())
    }
}
