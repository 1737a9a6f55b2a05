//! The observer of a run: the `efcctl run` process that started it. It
//! opens its bus node as [`name`]`(start request seq)` and beats every
//! [`PERIOD`]; the supervisor watches that heartbeat and ends the run when
//! the observer is unheard for [`DEADLINE`] or gone, and lets the run go
//! on (paused) after a heartbeat of state [`DETACHED`] (Ctrl-C).

use std::time::Duration;

/// Heartbeat state of an observer that let go of its run on purpose.
pub const DETACHED: u32 = 3;

/// Heartbeat period of `efcctl run`.
pub const PERIOD: Duration = Duration::from_millis(100);

/// How long the observer may be unheard before it counts as lost (30 of
/// its periods), and the time its first heartbeat may take after the start.
pub const DEADLINE: Duration = Duration::from_secs(3);

/// Node and heartbeat name of the observer of the run started by the
/// control request of sequence number `start_seq`: at most 31 bytes, so it
/// fits a heartbeat.
pub fn name(start_seq: u64) -> String {
    format!("efcctl-run-{start_seq}")
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_name_fits_a_heartbeat() {
        let n = super::name(u64::MAX);
        assert!(n.len() < efc_bus::schema::NAME_LEN, "{n}");
    }
}
