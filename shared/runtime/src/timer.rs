//! A timer with microsecond resolution for the daemons' tokio loops.
//!
//! tokio's timer wheel has a 1 ms resolution: a `sleep` of 100 µs (or of 0)
//! ends on the next millisecond tick. That was ≈ 1 ms added to every DM
//! state of the loop (the DM writer's settle wait, the photodiode's wait
//! for the samples of a pending reading). [`PreciseTimer`] is a Linux
//! `timerfd` on `CLOCK_MONOTONIC` (the bus's clock, [`efc_bus::clock`])
//! armed at an absolute time and awaited through tokio's reactor, so the
//! daemon still sleeps (no busy-wait) and wakes when the kernel's
//! high-resolution timer fires.

use rustix::time::{
    Itimerspec, TimerfdClockId, TimerfdFlags, TimerfdTimerFlags, timerfd_create, timerfd_settime,
};
use std::os::fd::{AsRawFd, OwnedFd, RawFd};
use std::time::Duration;
use tokio::io::Interest;
use tokio::io::unix::AsyncFd;

/// The timerfd, registered with tokio.
struct Fd(OwnedFd);

impl AsRawFd for Fd {
    fn as_raw_fd(&self) -> RawFd {
        self.0.as_raw_fd()
    }
}

/// A one-shot timer at an absolute `CLOCK_MONOTONIC` time [ns].
pub struct PreciseTimer {
    fd: AsyncFd<Fd>,
}

impl PreciseTimer {
    /// Creates the timer (within a tokio runtime with IO enabled).
    pub fn new() -> std::io::Result<PreciseTimer> {
        let fd = timerfd_create(
            TimerfdClockId::Monotonic,
            TimerfdFlags::NONBLOCK | TimerfdFlags::CLOEXEC,
        )?;
        // SAFETY: `Fd` owns the timerfd (an `OwnedFd`), so the descriptor
        // is open and refers to the same timer for as long as the `AsyncFd`
        // that owns the `Fd` lives, and `as_raw_fd` always returns it: what
        // `register_with_interest` requires. (tokio has no safe constructor
        // for a raw descriptor; this is not an iceoryx2 need but tokio's.)
        let fd = unsafe { AsyncFd::register_with_interest(Fd(fd), Interest::READABLE) }
            .map_err(std::io::Error::from)?;
        Ok(PreciseTimer { fd })
    }

    /// Sleeps until `CLOCK_MONOTONIC` reaches `deadline_ns` (returns at once
    /// if it has).
    pub async fn sleep_until(&mut self, deadline_ns: u64) -> std::io::Result<()> {
        if deadline_ns <= efc_bus::clock::now_ns() {
            return Ok(());
        }
        let spec = Itimerspec {
            it_interval: rustix::time::Timespec {
                tv_sec: 0,
                tv_nsec: 0,
            },
            it_value: rustix::time::Timespec {
                tv_sec: (deadline_ns / 1_000_000_000) as _,
                tv_nsec: (deadline_ns % 1_000_000_000) as _,
            },
        };
        timerfd_settime(&self.fd.get_ref().0, TimerfdTimerFlags::ABSTIME, &spec)?;
        loop {
            let mut guard = self.fd.readable().await?;
            let mut buf = [0u8; 8];
            match rustix::io::read(&guard.get_inner().0, &mut buf) {
                Ok(_) => return Ok(()),
                Err(rustix::io::Errno::AGAIN) => guard.clear_ready(),
                Err(e) => return Err(e.into()),
            }
        }
    }

    /// Sleeps until `ahead_ns` [ns] before `deadline_ns`, then waits the
    /// rest on the clock without yielding the CPU, so it returns within
    /// about a microsecond of the deadline instead of a timer wake-up's
    /// latency after it (20–60 µs on the VMs here, `BENCHMARKS.md`). The
    /// wait costs at most `ahead_ns` of CPU, and none when the wake-up is
    /// that late; `ahead_ns` = 0 is [`Self::sleep_until`].
    pub async fn sleep_until_ahead(
        &mut self,
        deadline_ns: u64,
        ahead_ns: u64,
    ) -> std::io::Result<()> {
        self.sleep_until(deadline_ns.saturating_sub(ahead_ns))
            .await?;
        while efc_bus::clock::now_ns() < deadline_ns {
            std::hint::spin_loop();
        }
        Ok(())
    }

    /// Sleeps for `d` (returns at once for zero).
    pub async fn sleep(&mut self, d: Duration) -> std::io::Result<()> {
        if d.is_zero() {
            return Ok(());
        }
        let deadline = efc_bus::clock::now_ns().saturating_add(d.as_nanos() as u64);
        self.sleep_until(deadline).await
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The timer never ends before its deadline (how late it is, is a
    /// benchmark's matter: `efcctl bench loop`).
    #[test]
    fn wakes_at_the_deadline_not_before() {
        let rt = crate::runtime().expect("runtime");
        rt.block_on(async {
            let mut t = PreciseTimer::new().expect("timerfd");
            for _ in 0..50 {
                let deadline = efc_bus::clock::now_ns() + 200_000;
                t.sleep_until(deadline).await.expect("sleep");
                let now = efc_bus::clock::now_ns();
                assert!(now >= deadline, "woke {} ns early", deadline - now);
            }
            // A past deadline and a zero sleep return at once.
            t.sleep_until(0).await.expect("past");
            // Woken 2 ms ahead, it waits the rest on the clock and still
            // returns at the deadline, not before.
            for _ in 0..20 {
                let deadline = efc_bus::clock::now_ns() + 3_000_000;
                t.sleep_until_ahead(deadline, 2_000_000)
                    .await
                    .expect("ahead");
                let now = efc_bus::clock::now_ns();
                assert!(now >= deadline, "woke {} ns early", deadline - now);
            }
            t.sleep(Duration::ZERO).await.expect("zero");
        });
    }
}
