//! The DM and the tip-tilt mirror as the writer drives them: every DM
//! command through efc-hw's `DmGuard`, written, settled and published on
//! `dm/applied`; the safe state; the operator's requests.

use crate::timer::PreciseTimer;
use crate::{ConfigInvalid, DaemonArgs, Setup};
use efc_bus::MsgPublisher;
use efc_bus::SlicePublisher;
use efc_bus::clock::now_ns;
use efc_bus::schema::ChannelRole;
use efc_bus::schema::{
    APPLIED_RAMPING, APPLIED_SAFE, APPLIED_SETTLED, APPLIED_TRIPPED, ControlRequest,
    ControlResponse, DmAppliedHeader, DmCommand, TtmApplied, TtmCommand,
};
use efc_bus::topics::{DmApplied, DmResponse, TtmAppliedTopic};
use efc_hw::devices::DmWriterParams;
use efc_hw::dm_guard::{DmGuard, DmLimits, SafeState};
use efc_hw::threaded::{DmDevice, TtmThread};
use std::time::Duration;

/// The device (`[dm] backend`, on its own thread), the guard and the
/// applied state.
pub struct Writer {
    /// The DM device.
    pub device: DmDevice,
    /// The rules every command passes before it reaches the device.
    pub guard: DmGuard,
    /// `dm/applied`.
    pub applied: SlicePublisher<DmApplied>,
    /// The next applied state's sequence number.
    pub seq: u64,
    /// The settle time after each write.
    pub settle: Duration,
    /// The settle wait (µs resolution; tokio's timer rounds up to 1 ms).
    pub timer: PreciseTimer,
    /// The newest control iteration taken.
    pub iteration: u64,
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
    pub async fn safe(&mut self, state: SafeState, why: &str) -> anyhow::Result<()> {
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
    pub async fn apply(&mut self, safe_state: SafeState, t_acq: u64) -> anyhow::Result<bool> {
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
    pub fn operator(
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
pub struct Ttm {
    /// The TTM device.
    pub device: TtmThread,
    /// `ttm/applied`.
    pub applied: MsgPublisher<TtmAppliedTopic>,
    /// The next applied state's sequence number.
    pub seq: u64,
}

impl Ttm {
    /// Moves to `cmd` clamped to the range (a non-finite command is
    /// rejected) and publishes `ttm/applied`.
    pub async fn apply(&mut self, cmd: &TtmCommand) -> anyhow::Result<()> {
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

/// The guard of `[dm]` (`p`) with the flat map of `dm.flat_file`, if any.
pub fn guard_of(args: &DaemonArgs, setup: &Setup, p: &DmWriterParams) -> anyhow::Result<DmGuard> {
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
    Ok(guard)
}

/// The flat map from a FITS image of n×n heights [m].
pub fn load_flat(path: &std::path::Path, n: usize) -> anyhow::Result<Vec<f64>> {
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
