//! A bound on the CPUs' wake-up latency, asked of the kernel's PM QoS
//! (`/dev/cpu_dma_latency`) for as long as the request is held.
//!
//! An idle CPU goes to a sleep state; waking it for an event (a bus
//! notification to a blocked daemon) costs that state's exit latency. On
//! the VMs used here the guest's `haltpoll` idle driver halts the vCPU at
//! once, and every hop of the loop then pays a host-side vCPU wake-up
//! (tens of µs). With a bound of 0 µs the kernel keeps idle CPUs in their
//! polling state: no daemon busy-waits (each still blocks on its event),
//! but idle CPUs spin in the kernel's idle loop and draw power. This is the
//! `cpu_dma_latency` setting of real-time tuning (tuned's
//! `latency-performance` profile); the supervisor holds it only while a
//! run is in progress, so an idle bench idles.

use std::fs::File;
use std::io::Write;

/// The PM QoS device: writing an `i32` [µs] and keeping the file open
/// holds the request; closing it drops the request.
pub const DEVICE: &str = "/dev/cpu_dma_latency";

/// A held wake-up latency request; dropped, it is withdrawn.
#[derive(Debug)]
pub struct CpuLatencyRequest {
    _file: File,
    /// The bound asked for [µs].
    pub latency_us: u32,
}

impl CpuLatencyRequest {
    /// Asks the kernel to keep every CPU's wake-up latency ≤ `latency_us`
    /// [µs]. Fails when the device is missing or not writable (it is
    /// root's by default; a testbed grants it to the `efc` group).
    pub fn new(latency_us: u32) -> std::io::Result<Self> {
        let value = i32::try_from(latency_us).map_err(|_| {
            std::io::Error::new(
                std::io::ErrorKind::InvalidInput,
                format!("{latency_us} µs exceeds the PM QoS range"),
            )
        })?;
        let mut file = File::options().write(true).open(DEVICE)?;
        file.write_all(&value.to_ne_bytes())?;
        Ok(CpuLatencyRequest {
            _file: file,
            latency_us,
        })
    }
}

/// Holds `latency_us` if set (`supervisor.cpu_wakeup_latency_us`), saying
/// so in the log; a device that refuses is logged and the caller goes on
/// without the bound (it makes hops faster, it is not needed for a run).
pub fn hold(latency_us: Option<u32>) -> Option<CpuLatencyRequest> {
    let us = latency_us?;
    match CpuLatencyRequest::new(us) {
        Ok(r) => {
            tracing::info!("CPU wake-up latency held at ≤ {us} µs");
            Some(r)
        }
        Err(e) => {
            tracing::warn!(
                "supervisor.cpu_wakeup_latency_us = {us}: {DEVICE}: {e}; going on without it"
            );
            None
        }
    }
}

/// The bound in force now (the smallest request held by any process) [µs];
/// `None` when the device cannot be read.
pub fn current_us() -> Option<i64> {
    let bytes = std::fs::read(DEVICE).ok()?;
    let b: [u8; 4] = bytes.get(..4)?.try_into().ok()?;
    Some(i64::from(i32::from_ne_bytes(b)))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A held request is the bound in force (or a smaller one another
    /// process holds); dropping it restores what was there. Where the
    /// device is not accessible (an unprivileged CI runner) the request
    /// must fail with an error, never pretend.
    #[test]
    fn a_held_request_bounds_the_latency_and_dropping_it_withdraws_it() {
        let before = current_us();
        match CpuLatencyRequest::new(3) {
            Ok(r) => {
                let now = current_us().expect("readable while writable");
                assert!(now <= 3, "bound in force {now} µs with a request of 3 µs");
                drop(r);
                assert_eq!(current_us(), before, "the request outlived its guard");
            }
            Err(e) => {
                eprintln!("{DEVICE} not writable here ({e}): only the error path is checked");
                assert!(matches!(
                    e.kind(),
                    std::io::ErrorKind::PermissionDenied | std::io::ErrorKind::NotFound
                ));
            }
        }
        assert!(CpuLatencyRequest::new(u32::MAX).is_err());
    }
}
