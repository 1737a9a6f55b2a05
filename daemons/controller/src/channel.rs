//! The controller's side of the DM: its control channel, and the DM's
//! states that say whether the writer tripped the loop open.

use efc_bus::clock::now_ns;
use efc_bus::schema::{APPLIED_TRIPPED, ChannelRole, DmChannelHeader, NO_SEQ};
use efc_bus::topics::{DmApplied, DmControl};
use efc_bus::{SlicePublisher, SliceSubscriber};

/// Publishes a zero correction of `n` actuators with seq [`NO_SEQ`] ("not
/// set", answering no estimate): at start-up, and after a trip.
pub fn publish_zero(control: &SlicePublisher<DmControl>, n: usize) -> anyhow::Result<()> {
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
pub fn tripped(applied: &SliceSubscriber<DmApplied>) -> anyhow::Result<bool> {
    let mut newest = None;
    while let Some(s) = applied.receive()? {
        newest = Some(s.header().flags);
    }
    Ok(newest.is_some_and(|f| f & APPLIED_TRIPPED != 0))
}
