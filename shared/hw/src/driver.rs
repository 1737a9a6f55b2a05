//! A deformable mirror (and a tip-tilt mirror) owned by a driver process
//! on the instance's bus (`[dm] backend = "driver"`, `ttm_backend =
//! "driver"`): a separate program, in any language, that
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
//! `[dm]`'s own stroke and step limits, which the lab sets to its device's,
//! and the tip-tilt mirror's range `[dm] ttm_range_lam0_d`. The tip-tilt
//! mirror's driver speaks the same protocol on `driver/ttm/command` and
//! `driver/ttm/ack`, the payload (tip, tilt) [λ0/D].

use crate::devices::{
    DeformableMirror, DmCapabilities, DmPhysicalLimits, DmWriterParams, HwError, TipTiltMirror,
};
use efc_bus::clock::now_ns;
use efc_bus::schema::{
    DRIVER_CLOSE, DRIVER_OK, DRIVER_PROTOCOL, DRIVER_SAFE, DRIVER_WRITE, DriverAck, DriverCommand,
};
use efc_bus::topics::{
    DriverDmAck, DriverDmCommand, DriverTtmAck, DriverTtmCommand, MsgTopic, SliceTopic,
};
use efc_bus::{Bus, MsgSubscriber, SlicePublisher};
use std::time::{Duration, Instant};

/// `[dm] backend`: the DM of a driver process on the bus.
pub const DRIVER_BACKEND: &str = "driver";

/// The command and acknowledgement topics of one device's driver, and
/// the state of its exchange.
struct Port<C: SliceTopic, A: MsgTopic> {
    commands: SlicePublisher<C>,
    acks: MsgSubscriber<A>,
    /// The device's name in errors.
    device: &'static str,
    /// What it is, in the log.
    what: &'static str,
    timeout: Duration,
    /// The last command's sequence number (the clock at opening [ns], +1
    /// each command).
    seq: u64,
    /// A fault seen: the driver was asked for its safe state already.
    faulted: bool,
}

impl<C, A> Port<C, A>
where
    C: SliceTopic<Header = DriverCommand, Elem = f64>,
    A: MsgTopic<Msg = DriverAck>,
{
    fn new(
        bus: &Bus,
        (device, what): (&'static str, &'static str),
        timeout: Duration,
    ) -> Result<Self, HwError> {
        Ok(Port {
            commands: bus.publisher::<C>()?,
            acks: bus.msg_subscriber::<A>()?,
            device,
            what,
            timeout,
            // Above every command a writer of this boot sent before, so
            // that a late acknowledgement to a restarted writer's
            // predecessor is never taken for one of its own.
            seq: now_ns(),
            faulted: false,
        })
    }

    /// Sends command `kind` (`payload`, as state `applied_seq`) and waits
    /// for its acknowledgement.
    fn command(&mut self, kind: u32, payload: &[f64], applied_seq: u64) -> Result<(), HwError> {
        self.seq += 1;
        let h = DriverCommand {
            seq: self.seq,
            applied_seq,
            t_write_ns: now_ns(),
            kind,
            n: payload.len() as u32,
        };
        // Acknowledgements of earlier commands that came too late are
        // dropped now, so that none is taken for this one.
        while self.acks.receive()?.is_some() {}
        self.commands.send(&h, payload)?;
        let end = Instant::now() + self.timeout;
        loop {
            while let Some(a) = self.acks.receive()? {
                if let Some(r) = check_ack(self.device, &a, self.seq) {
                    return r;
                }
            }
            let left = end.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return Err(HwError::Timeout {
                    device: self.device,
                    timeout: self.timeout,
                });
            }
            self.acks.wait(left)?;
        }
    }

    /// A write of `payload` as state `applied_seq`; on a fault, the
    /// driver is asked for the device's safe state (its vendor's call),
    /// once, and the fault returned.
    fn write(&mut self, payload: &[f64], applied_seq: u64) -> Result<(), HwError> {
        let r = self.command(DRIVER_WRITE, payload, applied_seq);
        r.map_err(|e| {
            if !self.faulted {
                self.faulted = true;
                tracing::error!(
                    "{} driver fault: {e}; asking the driver for the {}'s safe state",
                    self.what,
                    self.what
                );
                match self.command(DRIVER_SAFE, &[], 0) {
                    Ok(()) => tracing::warn!("the driver put the {} in its safe state", self.what),
                    Err(s) => tracing::error!("the driver did not confirm the safe state: {s}"),
                }
            }
            e
        })
    }

    /// Asks the driver for the safe state (unless it failed already),
    /// then closes it.
    fn close(&mut self) -> Result<(), HwError> {
        if !self.faulted {
            self.command(DRIVER_SAFE, &[], 0)?;
        }
        self.command(DRIVER_CLOSE, &[], 0)
    }
}

/// The DM behind a driver process.
pub struct DriverDm {
    port: Port<DriverDmCommand, DriverDmAck>,
    actuators: usize,
    settle: Duration,
    limits: DmPhysicalLimits,
}

impl DriverDm {
    /// The driver's DM of `[dm]` `p` with `actuators` on `bus`: commands
    /// acknowledged within `p.driver_timeout_ms`, settling in
    /// `p.settle_ms`, limited by `p`'s stroke and step limits.
    pub fn new(p: &DmWriterParams, actuators: usize, bus: &Bus) -> Result<Self, HwError> {
        let timeout = Duration::from_secs_f64(p.driver_timeout_ms * 1e-3);
        Ok(DriverDm {
            port: Port::new(bus, ("dm (driver)", "DM"), timeout)?,
            actuators,
            settle: Duration::from_secs_f64(p.settle_ms * 1e-3),
            limits: DmPhysicalLimits {
                device: "the driver's DM (its limits are [dm]'s)",
                stroke_min_m: p.stroke_min_nm * 1e-9,
                stroke_max_m: p.stroke_max_nm * 1e-9,
                max_step_m: p.max_step_nm * 1e-9,
            },
        })
    }
}

/// The tip-tilt mirror behind a driver process (`[dm] ttm_backend =
/// "driver"`): a write's payload is (tip, tilt) [λ0/D].
pub struct DriverTtm {
    port: Port<DriverTtmCommand, DriverTtmAck>,
    range: f64,
}

impl DriverTtm {
    /// The driver's tip-tilt mirror of `[dm]` `p` on `bus`: ±`p.ttm_range_lam0_d`,
    /// commands acknowledged within `p.driver_timeout_ms`.
    pub fn new(p: &DmWriterParams, bus: &Bus) -> Result<Self, HwError> {
        let timeout = Duration::from_secs_f64(p.driver_timeout_ms * 1e-3);
        Ok(DriverTtm {
            port: Port::new(bus, ("ttm (driver)", "tip-tilt mirror"), timeout)?,
            range: p.ttm_range_lam0_d,
        })
    }
}

impl TipTiltMirror for DriverTtm {
    fn range_lam0_d(&self) -> f64 {
        self.range
    }

    fn write(&mut self, tip: f64, tilt: f64, applied_seq: u64) -> Result<(), HwError> {
        let within = |v: f64| v.is_finite() && v.abs() <= self.range;
        if !(within(tip) && within(tilt)) {
            return Err(HwError::Invalid {
                device: "ttm (driver)",
                reason: format!("({tip}, {tilt}) outside ±{} λ0/D", self.range),
            });
        }
        self.port.write(&[tip, tilt], applied_seq)
    }
}

/// What acknowledgement `a` of `device`'s driver says of command `seq`:
/// None for an earlier command's (late: ignored), else its outcome.
pub fn check_ack(device: &'static str, a: &DriverAck, seq: u64) -> Option<Result<(), HwError>> {
    let invalid = |reason: String| Some(Err(HwError::Invalid { device, reason }));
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
                device: "dm (driver)",
                reason: format!(
                    "{} heights (all finite?) for {} actuators",
                    heights_m.len(),
                    self.actuators
                ),
            });
        }
        self.port.write(heights_m, applied_seq)
    }

    /// Asks the driver for the safe state, then closes it (both
    /// acknowledged, or the first fault).
    fn close(&mut self) -> Result<(), HwError> {
        self.port.close()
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
            check_ack("dm", &ack(3, DRIVER_OK, DRIVER_PROTOCOL), 3)
                .unwrap()
                .is_ok()
        );
        assert!(check_ack("dm", &ack(2, DRIVER_OK, DRIVER_PROTOCOL), 3).is_none());
        let e = |a| check_ack("dm", &a, 3).unwrap().unwrap_err().to_string();
        assert!(e(ack(4, DRIVER_OK, DRIVER_PROTOCOL)).contains("acknowledged command 4"));
        assert!(e(ack(3, DRIVER_OK, 9)).contains("driver protocol 9"));
        let failed = e(ack(3, 5, DRIVER_PROTOCOL));
        assert!(failed.contains("status 5 (oops)"), "{failed}");
    }
}
