//! The operator's side of the DM writer's channels (`efcctl poke`, `efcctl
//! flat`): send heights on a channel, then follow `dm/applied` until the
//! writer applied them, holds them (its safe state, or the loop tripped
//! open), or let the time pass ([`send_channel`]).

use crate::devices::HwError;
use efc_bus::clock::now_ns;
use efc_bus::schema::{APPLIED_SAFE, APPLIED_TRIPPED, ChannelRole, DmChannelHeader};
use efc_bus::topics::{DmApplied, DmControl, DmFlat, DmProbe, DmUser, SliceTopic};
use efc_bus::{Bus, SlicePublisher};
use std::time::{Duration, Instant};

/// How long a held command is waited for before it is reported held.
pub const HOLD_GRACE: Duration = Duration::from_millis(500);
/// How long the writer has to apply a command.
pub const APPLY_TIMEOUT: Duration = Duration::from_secs(5);

/// What became of heights sent on a channel.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum ChannelOutcome {
    /// Applied.
    Applied {
        /// The DM state that holds them.
        applied_seq: u64,
        /// Actuators clipped in it.
        clipped: u32,
        /// Commands the writer rejected so far.
        rejected: u32,
        /// The largest |height| of the state [m].
        peak_m: f64,
    },
    /// The loop is tripped open: the channel (its name) is taken and applied
    /// after the trip is reset.
    Tripped(&'static str),
    /// The writer is in its safe state (not tripped) and holds commands.
    Held,
    /// The channel (its name) was not applied within [`APPLY_TIMEOUT`].
    TimedOut(&'static str),
}

impl ChannelOutcome {
    /// Whether the command failed (held, or not applied in time).
    pub fn failed(&self) -> bool {
        matches!(self, ChannelOutcome::Held | ChannelOutcome::TimedOut(_))
    }
}

/// What the operator is told.
impl std::fmt::Display for ChannelOutcome {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ChannelOutcome::Applied {
                applied_seq,
                clipped,
                rejected,
                peak_m,
            } => write!(
                f,
                "applied as state {applied_seq} ({clipped} clipped, {rejected} rejected so far), \
                 largest height {:.2} nm",
                peak_m * 1e9
            ),
            ChannelOutcome::Tripped(name) => write!(
                f,
                "the loop is tripped open: the DM holds its safe state; the {name} channel is \
                 taken and applied after `efcctl dm reset`"
            ),
            ChannelOutcome::Held => f.write_str(
                "the DM writer is in its safe state and holds commands (is efc-supervisor up?)",
            ),
            ChannelOutcome::TimedOut(name) => write!(
                f,
                "the DM writer did not apply the {name} channel within 5 s \
                 (is the instance up? `efcctl status`)"
            ),
        }
    }
}

/// The outcome for channel `name` when no state applied the command yet,
/// `waited` after it was sent, the newest flags `flags` (none: wait on).
pub fn pending(name: &'static str, flags: u32, waited: Duration) -> Option<ChannelOutcome> {
    if flags & APPLIED_TRIPPED != 0 && waited > HOLD_GRACE {
        Some(ChannelOutcome::Tripped(name))
    } else if waited > APPLY_TIMEOUT {
        Some(ChannelOutcome::TimedOut(name))
    } else {
        None
    }
}

/// Whether a state of flags `flags` seen `waited` after the send means the
/// writer holds commands in its safe state.
pub fn held(flags: u32, waited: Duration) -> bool {
    flags & APPLIED_SAFE != 0 && flags & APPLIED_TRIPPED == 0 && waited > HOLD_GRACE
}

/// Sends `heights` [m] on the channel of `role` of `bus` and follows
/// `dm/applied` until the outcome is known.
pub fn send(bus: &Bus, role: ChannelRole, heights: &[f64]) -> Result<ChannelOutcome, HwError> {
    match role {
        ChannelRole::Flat => send_channel::<DmFlat>(bus, role, heights),
        ChannelRole::Control => send_channel::<DmControl>(bus, role, heights),
        ChannelRole::Probe => send_channel::<DmProbe>(bus, role, heights),
        ChannelRole::User => send_channel::<DmUser>(bus, role, heights),
    }
}

/// Sends `heights` [m] on channel `T` (role `role`) of `bus` and follows
/// `dm/applied` until the outcome is known.
pub fn send_channel<T: SliceTopic<Header = DmChannelHeader, Elem = f64>>(
    bus: &Bus,
    role: ChannelRole,
    heights: &[f64],
) -> Result<ChannelOutcome, HwError> {
    let applied = bus.subscriber::<DmApplied>()?;
    // The newest state's flags (a tripped writer applies nothing new).
    let mut flags = 0;
    while let Some(s) = applied.receive()? {
        flags = s.header().flags;
    }
    let publisher: SlicePublisher<T> = bus.publisher::<T>()?;
    let seq = now_ns();
    let header = DmChannelHeader {
        seq,
        iteration: 0,
        cause_seq: u64::MAX,
        t_acq_ns: now_ns(),
        t_write_ns: now_ns(),
        role: role as u32,
        probe_index: -1,
        probe_sign: 0,
        n: heights.len() as u32,
    };
    publisher.send(&header, heights)?;
    let t0 = Instant::now();
    let idx = ChannelRole::ALL
        .iter()
        .position(|r| *r == role)
        .unwrap_or(0);
    loop {
        while let Some(s) = applied.receive()? {
            let h = s.header();
            if h.channel_seq.get(idx) == Some(&seq) {
                return Ok(ChannelOutcome::Applied {
                    applied_seq: h.applied_seq,
                    clipped: h.clipped,
                    rejected: h.rejected,
                    peak_m: s.payload().iter().fold(0.0f64, |m, v| m.max(v.abs())),
                });
            }
            flags = h.flags;
            if held(flags, t0.elapsed()) {
                return Ok(ChannelOutcome::Held);
            }
        }
        if let Some(outcome) = pending(role.name(), flags, t0.elapsed()) {
            return Ok(outcome);
        }
        applied.wait(Duration::from_millis(50))?;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_trip_or_a_safe_state_counts_only_after_the_grace() {
        let short = Duration::from_millis(100);
        let long = Duration::from_millis(600);
        assert!(!held(APPLIED_SAFE, short));
        assert!(held(APPLIED_SAFE, long));
        assert!(!held(APPLIED_SAFE | APPLIED_TRIPPED, long));
        assert!(!held(0, long));
        assert_eq!(pending("user", APPLIED_TRIPPED, short), None);
        let tripped = pending("user", APPLIED_TRIPPED, long).unwrap();
        assert!(!tripped.failed());
        assert!(
            tripped.to_string().contains("the user channel is taken"),
            "{tripped}"
        );
        assert_eq!(pending("user", 0, long), None);
        let late = pending("flat", 0, Duration::from_secs(6)).unwrap();
        assert!(late.failed());
        assert_eq!(
            late.to_string(),
            "the DM writer did not apply the flat channel within 5 s (is the instance up? `efcctl status`)"
        );
        let applied = ChannelOutcome::Applied {
            applied_seq: 7,
            clipped: 1,
            rejected: 0,
            peak_m: 5e-9,
        };
        assert_eq!(
            applied.to_string(),
            "applied as state 7 (1 clipped, 0 rejected so far), largest height 5.00 nm"
        );
    }
}
