//! A deformable mirror owned by a driver process on the instance's bus
//! (`[dm] backend = "driver"`): a separate program, in any language, that
//! holds the vendor's SDK and speaks the DM driver protocol
//! (`docs/DRIVERS.md`): the DM writer, still the only safety owner (it
//! validates, sums the channels, limits, trips and chooses the safe state),
//! sends each validated command on `driver/dm/command` and waits
//! `[dm] driver_timeout_ms` for the driver's `driver/dm/ack` of that
//! command. No acknowledgement in time (a driver dead, hung or late), one
//! of another command, of another protocol or with an error status, is a
//! device fault ([`HwError`]): the DM writer then asks the driver for the
//! DM's safe state by the vendor's own call ([`DRIVER_SAFE`]), once, and
//! fails (efc-dm exits; its launcher or systemd restarts it, and a run
//! waits for the DM as for any lost DM writer).
//!
//! The driver declares no limits on the bus: the DM's physical limits are
//! `[dm]`'s own stroke and step limits, which the lab sets to its device's.

use crate::devices::{DeformableMirror, DmCapabilities, DmPhysicalLimits, DmWriterParams, HwError};
use efc_bus::clock::now_ns;
use efc_bus::schema::{
    DRIVER_CLOSE, DRIVER_OK, DRIVER_PROTOCOL, DRIVER_SAFE, DRIVER_WRITE, DriverAck, DriverCommand,
};
use efc_bus::topics::{DriverDmAck, DriverDmCommand};
use efc_bus::{Bus, MsgSubscriber, SlicePublisher};
use std::time::{Duration, Instant};

/// `[dm] backend`: the DM of a driver process on the bus.
pub const DRIVER_BACKEND: &str = "driver";

/// The device name in errors.
const DEVICE: &str = "dm (driver)";

/// The DM behind a driver process.
pub struct DriverDm {
    commands: SlicePublisher<DriverDmCommand>,
    acks: MsgSubscriber<DriverDmAck>,
    actuators: usize,
    settle: Duration,
    timeout: Duration,
    limits: DmPhysicalLimits,
    /// The last command's sequence number (the clock at opening [ns], +1
    /// each command).
    seq: u64,
    /// A fault seen: the driver was asked for its safe state already.
    faulted: bool,
}

impl DriverDm {
    /// The driver's DM of `[dm]` `p` with `actuators` on `bus`: commands
    /// acknowledged within `p.driver_timeout_ms`, settling in
    /// `p.settle_ms`, limited by `p`'s stroke and step limits.
    pub fn new(p: &DmWriterParams, actuators: usize, bus: &Bus) -> Result<Self, HwError> {
        let commands = bus.publisher::<DriverDmCommand>()?;
        let acks = bus.msg_subscriber::<DriverDmAck>()?;
        Ok(DriverDm {
            commands,
            acks,
            actuators,
            settle: Duration::from_secs_f64(p.settle_ms * 1e-3),
            timeout: Duration::from_secs_f64(p.driver_timeout_ms * 1e-3),
            limits: DmPhysicalLimits {
                device: "the driver's DM (its limits are [dm]'s)",
                stroke_min_m: p.stroke_min_nm * 1e-9,
                stroke_max_m: p.stroke_max_nm * 1e-9,
                max_step_m: p.max_step_nm * 1e-9,
            },
            // Above every command a DM writer of this boot sent before, so
            // that a late acknowledgement to a restarted writer's
            // predecessor is never taken for one of its own.
            seq: now_ns(),
            faulted: false,
        })
    }

    /// Sends command `kind` (heights `heights_m` [m], as state
    /// `applied_seq`) and waits for its acknowledgement.
    fn command(&mut self, kind: u32, heights_m: &[f64], applied_seq: u64) -> Result<(), HwError> {
        self.seq += 1;
        let h = DriverCommand {
            seq: self.seq,
            applied_seq,
            t_write_ns: now_ns(),
            kind,
            n: heights_m.len() as u32,
        };
        // Acknowledgements of earlier commands that came too late are
        // dropped now, so that none is taken for this one.
        while self.acks.receive()?.is_some() {}
        self.commands.send(&h, heights_m)?;
        self.await_ack(self.seq)
    }

    /// Waits for the acknowledgement of command `seq`.
    fn await_ack(&mut self, seq: u64) -> Result<(), HwError> {
        let end = Instant::now() + self.timeout;
        loop {
            while let Some(a) = self.acks.receive()? {
                if let Some(r) = check_ack(&a, seq) {
                    return r;
                }
            }
            let left = end.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return Err(HwError::Timeout {
                    device: DEVICE,
                    timeout: self.timeout,
                });
            }
            self.acks.wait(left)?;
        }
    }

    /// After fault `e`: asks the driver for the DM's safe state (its
    /// vendor's call), once; returns `e`.
    fn fault(&mut self, e: HwError) -> HwError {
        if !self.faulted {
            self.faulted = true;
            tracing::error!("DM driver fault: {e}; asking the driver for the DM's safe state");
            match self.command(DRIVER_SAFE, &[], 0) {
                Ok(()) => tracing::warn!("the driver put the DM in its safe state"),
                Err(s) => tracing::error!("the driver did not confirm the safe state: {s}"),
            }
        }
        e
    }
}

/// What acknowledgement `a` says of command `seq`: None for an earlier
/// command's (late: ignored), else its outcome.
pub fn check_ack(a: &DriverAck, seq: u64) -> Option<Result<(), HwError>> {
    let invalid = |reason: String| {
        Some(Err(HwError::Invalid {
            device: DEVICE,
            reason,
        }))
    };
    if a.protocol != DRIVER_PROTOCOL {
        return invalid(format!(
            "an acknowledgement of driver protocol {}, efc speaks {DRIVER_PROTOCOL}",
            a.protocol
        ));
    }
    if a.seq < seq {
        tracing::warn!(
            ack = a.seq,
            seq,
            "late acknowledgement of an earlier command ignored"
        );
        return None;
    }
    if a.seq > seq {
        return invalid(format!(
            "the driver acknowledged command {}, the last sent is {seq}",
            a.seq
        ));
    }
    if a.status != DRIVER_OK {
        return invalid(format!(
            "the driver failed command {seq}: status {} ({})",
            a.status,
            a.text()
        ));
    }
    Some(Ok(()))
}

impl DeformableMirror for DriverDm {
    fn capabilities(&self) -> DmCapabilities {
        DmCapabilities {
            actuators: self.actuators,
            settle: self.settle,
        }
    }

    fn physical_limits(&self) -> DmPhysicalLimits {
        self.limits
    }

    fn write(&mut self, heights_m: &[f64], applied_seq: u64) -> Result<(), HwError> {
        if heights_m.len() != self.actuators || heights_m.iter().any(|h| !h.is_finite()) {
            return Err(HwError::Invalid {
                device: DEVICE,
                reason: format!(
                    "{} heights (all finite?) for {} actuators",
                    heights_m.len(),
                    self.actuators
                ),
            });
        }
        self.command(DRIVER_WRITE, heights_m, applied_seq)
            .map_err(|e| self.fault(e))
    }

    /// Asks the driver for the safe state, then closes it (both
    /// acknowledged, or the first fault).
    fn close(&mut self) -> Result<(), HwError> {
        if !self.faulted {
            self.command(DRIVER_SAFE, &[], 0)?;
        }
        self.command(DRIVER_CLOSE, &[], 0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ack(seq: u64, status: u32, protocol: u32) -> DriverAck {
        let mut a = DriverAck {
            seq,
            status,
            protocol,
            ..Default::default()
        };
        a.message[..4].copy_from_slice(b"oops");
        a
    }

    /// Late acknowledgements are skipped; one of a later command, of
    /// another protocol or with an error status is a fault, saying which.
    #[test]
    fn an_acknowledgement_is_of_the_command_sent_or_a_fault() {
        assert!(
            check_ack(&ack(3, DRIVER_OK, DRIVER_PROTOCOL), 3)
                .unwrap()
                .is_ok()
        );
        assert!(check_ack(&ack(2, DRIVER_OK, DRIVER_PROTOCOL), 3).is_none());
        let e = |a| check_ack(&a, 3).unwrap().unwrap_err().to_string();
        assert!(e(ack(4, DRIVER_OK, DRIVER_PROTOCOL)).contains("acknowledged command 4"));
        assert!(e(ack(3, DRIVER_OK, 9)).contains("driver protocol 9"));
        let failed = e(ack(3, 5, DRIVER_PROTOCOL));
        assert!(failed.contains("status 5 (oops)"), "{failed}");
    }
}
