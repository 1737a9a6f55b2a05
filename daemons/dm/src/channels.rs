//! The DM's command channels drained into the guard, and the probes held
//! until their request's reading (efc-hw's `hold`).

use efc_bus::SliceSubscriber;
use efc_bus::clock::now_ns;
use efc_bus::schema::{CLEAR_WITH_CONTROL, ChannelRole, NO_SEQ};
use efc_bus::topics::{DmProbe, SliceTopic};
use efc_hw::dm_guard::DmGuard;
use efc_hw::hold::{HeldProbe, Hold};

/// Drains channel `role`, handing each command whose header agrees with
/// its payload to `take` (header, heights [m]); true if any `take` did.
fn drain_with<T: SliceTopic<Header = efc_bus::schema::DmChannelHeader, Elem = f64>>(
    sub: &SliceSubscriber<T>,
    role: ChannelRole,
    mut take: impl FnMut(&efc_bus::schema::DmChannelHeader, &[f64]) -> bool,
) -> anyhow::Result<bool> {
    let mut got = false;
    while let Some(s) = sub.receive()? {
        let h = s.header();
        if h.n as usize != s.payload().len() {
            tracing::error!(
                role = role.name(),
                n = h.n,
                len = s.payload().len(),
                "header length disagrees with the payload: rejected"
            );
            continue;
        }
        got |= take(h, s.payload());
    }
    Ok(got)
}

/// Takes command `seq` of control iteration `cmd_iteration`, heights `u`
/// [m], into channel `role` of the guard; true if accepted.
fn take_command(
    guard: &mut DmGuard,
    role: ChannelRole,
    seq: u64,
    cmd_iteration: u64,
    u: &[f64],
    iteration: &mut u64,
) -> bool {
    match guard.set_channel(role, u, seq) {
        Ok(()) => {
            *iteration = (*iteration).max(cmd_iteration);
            true
        }
        Err(e) => {
            tracing::error!(role = role.name(), seq, "command rejected: {e}");
            false
        }
    }
}

/// Drains channel `role` into the guard; true if it changed.
pub fn drain<T: SliceTopic<Header = efc_bus::schema::DmChannelHeader, Elem = f64>>(
    sub: &SliceSubscriber<T>,
    role: ChannelRole,
    guard: &mut DmGuard,
    iteration: &mut u64,
) -> anyhow::Result<bool> {
    drain_with(sub, role, |h, u| {
        take_command(guard, role, h.seq, h.iteration, u, iteration)
    })
}

/// Drains the probe channel: a probe naming a measurement request
/// (`cause_seq`), or a clear with control, is checked and held until that
/// request's reading (and the control update; see efc-hw's `hold`); one
/// for now is taken at once and supersedes the older held probes. True if
/// the probe channel changed.
pub fn drain_probe(
    sub: &SliceSubscriber<DmProbe>,
    guard: &mut DmGuard,
    hold: &mut Hold,
    iteration: &mut u64,
) -> anyhow::Result<bool> {
    let role = ChannelRole::Probe;
    drain_with(sub, role, |h, u| {
        let with_control = h.probe_index < 0 && h.probe_sign == CLEAR_WITH_CONTROL;
        if h.cause_seq == NO_SEQ && !with_control {
            for old in hold.supersede(h.seq) {
                tracing::debug!(seq = old.seq, by = h.seq, "held probe superseded");
            }
            return take_command(guard, role, h.seq, h.iteration, u, iteration);
        }
        if let Err(e) = guard.check(role, u) {
            tracing::error!(seq = h.seq, "held probe rejected: {e}");
            return false;
        }
        let probe = HeldProbe {
            after_req: h.cause_seq,
            seq: h.seq,
            iteration: h.iteration,
            heights_m: u.to_vec(),
            since_ns: now_ns(),
            with_control,
        };
        let (now, dropped) = hold.offer(probe);
        if let Some(old) = dropped {
            tracing::warn!(seq = old.seq, "too many held probes: the oldest dropped");
        }
        now.is_some_and(|p| release(p, guard, iteration))
    })
}

/// Takes a released held probe into the probe channel; true if accepted.
pub fn release(p: HeldProbe, guard: &mut DmGuard, iteration: &mut u64) -> bool {
    take_command(
        guard,
        ChannelRole::Probe,
        p.seq,
        p.iteration,
        &p.heights_m,
        iteration,
    )
}

/// Drops the held probe: its commander was lost.
pub fn drop_hold(hold: &mut Hold) {
    for p in hold.clear() {
        tracing::warn!(seq = p.seq, "held probe dropped: a watched daemon was lost");
    }
}
