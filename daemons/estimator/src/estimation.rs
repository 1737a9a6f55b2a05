//! What the estimator carries from one measurement to the next: the DM
//! command the iteration starts from, and how it follows the controller and
//! the DM writer.

use super::feed::Feed;
use crate::Mode;
use efc_bus::schema::{ChannelRole, NO_SEQ};
use efc_bus::topics::{DmApplied, DmControl};
use efc_hw::dm_guard::check_command;
use efc_kit::Kits;
use efc_kit::ekf::EkfLoop;
use nalgebra::DVector;
use std::collections::VecDeque;

/// What the estimator carries from one measurement to the next: the DM
/// command the current iteration starts from, each mode's estimation
/// state, and the mode of the last estimate.
pub struct Estimation {
    /// The command [m] the iteration being estimated starts from.
    pub command: DVector<f64>,
    pub fiber: Feed,
    pub pixel: Feed,
    /// With `[estimator] kind = "ekf"`: the fiber mode's filter across
    /// iterations, and the iteration it estimates (iteration, unprobed
    /// request, its `dm/applied` state).
    pub ekf: Option<EkfLoop>,
    pub ekf_at: (u64, u64, u64),
    /// The mode of the last estimate: the controller's next command is its answer.
    pub last_mode: Option<Mode>,
    /// Control commands refused (the DM writer's validity rule) since start.
    rejected: u64,
    /// The newest control commands taken: (channel seq, heights [m]).
    taken: VecDeque<(u64, Vec<f64>)>,
    /// The newest DM states seen: (`dm/applied` seq, the control channel
    /// seq it holds).
    states: VecDeque<(u64, u64)>,
}

/// Control commands and DM states remembered, at most.
const REMEMBER: usize = 32;

impl Estimation {
    /// Takes in the controller's new commands: `command` [m] is what the
    /// next iteration starts from, and (after an estimate in `last_mode`)
    /// its linearisation is computed now, while the DM applies it (and
    /// this daemon beats `hb`).
    pub fn take_controls(
        &mut self,
        control: &efc_bus::SliceSubscriber<DmControl>,
        kits: &Kits,
        hb: &mut efc_bus::HeartbeatSender,
    ) -> anyhow::Result<()> {
        while let Some(c) = control.receive()? {
            let h = c.header();
            // The DM writer's rule: a command it refuses never reaches the
            // DM, so it must not move the point the estimate linearises at.
            if let Err(e) = check_command(ChannelRole::Control, c.payload(), self.command.len()) {
                self.rejected += 1;
                tracing::error!(
                    seq = h.seq,
                    rejected = self.rejected,
                    "control command ignored, as the DM writer refuses it: {e}"
                );
                continue;
            }
            if let Some(ekf) = self.ekf.as_mut() {
                // The filter follows the command change (in process: the
                // applied step after the clip, on the controlled actuators).
                let u = c.payload();
                let du: Vec<f64> = (kits.fiber().engine.controlled().iter())
                    .map(|&k| u[k] - self.command[k])
                    .collect();
                if let Err(e) = ekf.control(&du, h.t_write_ns) {
                    tracing::error!(seq = h.seq, "EKF prediction refused: {e}");
                }
            }
            self.command.copy_from_slice(c.payload());
            self.taken.push_back((h.seq, c.payload().to_vec()));
            while self.taken.len() > REMEMBER {
                self.taken.pop_front();
            }
            if h.seq == NO_SEQ {
                // A (re)started controller zeroed the correction.
                self.fiber.lin.forget();
                self.pixel.lin.forget();
            } else if let Some(mode) = self.last_mode
                && let Some(kit) = kits.get(mode)
            {
                // The next iteration starts from this command: its
                // Jacobian is computed now, while the DM applies it.
                let f = if mode == Mode::Pixel {
                    &mut self.pixel
                } else {
                    &mut self.fiber
                };
                // On a thread of its own while this one beats: at a
                // thousand actuators the Jacobian outlasts the DM writer's
                // deadline for this daemon's heartbeat.
                let command = &self.command;
                f.lin.prepare(
                    h.iteration + 1,
                    |i, had| kit.relinearize(i, had),
                    || efc_runtime::beating(hb, || kit.engine.linearize(command)),
                )?;
            }
        }
        Ok(())
    }

    /// Makes the iteration that measured DM state `applied_seq` start
    /// from the control command that state holds (`dm/applied` is the
    /// truth of what the DM holds): a command the DM writer did not apply
    /// (it was tripped, say) never becomes the linearisation point. A state
    /// not seen, or a command not remembered, leaves the point as it is.
    pub fn follow_dm(
        &mut self,
        applied: &efc_bus::SliceSubscriber<DmApplied>,
        applied_seq: u64,
    ) -> anyhow::Result<()> {
        while let Some(a) = applied.receive()? {
            let h = a.header();
            self.states
                .push_back((h.applied_seq, h.channel_seq[ChannelRole::Control as usize]));
            while self.states.len() > REMEMBER {
                self.states.pop_front();
            }
        }
        let Some(&(_, held)) = self.states.iter().rev().find(|s| s.0 == applied_seq) else {
            return Ok(());
        };
        let target = if held == NO_SEQ {
            DVector::zeros(self.command.len())
        } else if let Some((_, u)) = self.taken.iter().rev().find(|t| t.0 == held) {
            DVector::from_column_slice(u)
        } else {
            tracing::warn!(
                held,
                "the DM holds a control command this estimator never took"
            );
            return Ok(());
        };
        if target != self.command {
            tracing::warn!(
                applied_seq,
                held,
                "the DM does not hold the last control command: the estimate linearises at \
                 the command it holds"
            );
            self.command = target;
            self.fiber.lin.forget();
            self.pixel.lin.forget();
            if let Some(ekf) = self.ekf.as_mut() {
                tracing::warn!("the EKF lost track of the DM: every element reset, next fresh");
                ekf.lost_track();
            }
        }
        Ok(())
    }
}

impl Estimation {
    /// The state of an estimator of `n` actuators at start: zero command,
    /// nothing estimated, nothing remembered; `ekf`, the EKF's loop filter
    /// (`[estimator] kind = "ekf"`), or None (pairwise).
    pub fn new(n: usize, ekf: Option<EkfLoop>) -> Estimation {
        Estimation {
            command: DVector::zeros(n),
            fiber: Feed::default(),
            pixel: Feed::default(),
            ekf,
            ekf_at: (0, 0, 0),
            last_mode: None,
            rejected: 0,
            taken: VecDeque::new(),
            states: VecDeque::new(),
        }
    }
}
