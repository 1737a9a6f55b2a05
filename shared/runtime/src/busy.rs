//! A long computation in a handler without silencing the daemon.
//!
//! Heartbeats come from the daemon's loop ([`crate::serve`]), so a handler
//! that computes for longer than a watcher's deadline (the DM writer's
//! 300 ms by default) looks hung: a model linearisation with its SVD at a
//! thousand actuators takes that long on a busy CPU, and the DM went to its
//! safe state for it (`config/bench-34.toml`'s pixel mode). [`beating`]
//! runs the computation on a thread of its own while the loop's thread
//! beats for it, for at most a budget: a computation that never ends stops
//! the beats after [`BUSY_LIMIT`], and the daemon is then declared lost as
//! a hung one would be.

use efc_bus::HeartbeatSender;
use std::time::{Duration, Instant};

/// The longest a computation is beaten for [s]: long enough for any model
/// efc builds (a pixel model of a 34×34 DM: 1–2 s), short enough that a
/// hung one is still found.
pub const BUSY_LIMIT: Duration = Duration::from_secs(30);

/// How often the waiting thread looks at the computation [ms].
const POLL: Duration = Duration::from_millis(5);

/// Runs `f` on a scoped thread while this thread beats `hb` (state 0,
/// [`HeartbeatSender::beat_if_due`]) until it ends or [`BUSY_LIMIT`]
/// passes (then it waits without beating, after logging it). Returns what
/// `f` returned; a panic in `f` is resumed here. The beats' errors are
/// logged, not returned (the computation's result matters more).
pub fn beating<T: Send>(hb: &mut HeartbeatSender, f: impl FnOnce() -> T + Send) -> T {
    beating_for(hb, BUSY_LIMIT, f)
}

/// [`beating`] with the budget `limit`.
pub fn beating_for<T: Send>(
    hb: &mut HeartbeatSender,
    limit: Duration,
    f: impl FnOnce() -> T + Send,
) -> T {
    let start = Instant::now();
    std::thread::scope(|s| {
        let h = s.spawn(f);
        let mut said = false;
        while !h.is_finished() {
            if start.elapsed() < limit {
                if let Err(e) = hb.beat_if_due(0) {
                    tracing::warn!("heartbeat during a computation: {e}");
                }
            } else if !said {
                said = true;
                tracing::error!(
                    limit_s = limit.as_secs_f64(),
                    "a computation runs past its budget: no more heartbeats until it ends"
                );
            }
            std::thread::sleep(POLL);
        }
        match h.join() {
            Ok(v) => v,
            Err(p) => std::panic::resume_unwind(p),
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use efc_bus::topics::Health;

    /// Runs `test` with a bus of its own (prefix unique to this process and
    /// `tag`), then removes the bus's files.
    fn with_bus(tag: &str, test: impl FnOnce(&efc_bus::Bus)) {
        let pid = std::process::id();
        let params = efc_bus::BusParams {
            instance: format!("busy{pid}{tag}"),
            prefix: format!("efcbusy{pid}{tag}_"),
            root: None,
        };
        /// Removes the bus's files when the test ends, failed or not.
        struct Files(efc_bus::BusParams);
        impl Drop for Files {
            fn drop(&mut self) {
                self.0.remove_files();
            }
        }
        let files = Files(params.clone());
        let rt = crate::runtime().unwrap();
        let _enter = rt.enter();
        let bus = efc_bus::Bus::open(&params, "busy-test", efc_bus::Sizing::default()).unwrap();
        test(&bus);
        drop(bus);
        drop(files);
        assert!(
            params.files().is_empty(),
            "files left: {:?}",
            params.files()
        );
    }

    /// The heartbeats waiting on `sub`.
    fn count(sub: &efc_bus::MsgSubscriber<Health>) -> usize {
        std::iter::from_fn(|| sub.receive().unwrap()).count()
    }

    /// A computation of 300 ms beaten every 50 ms: the heartbeats keep
    /// coming while it runs (≥ 4 of them, where a blocked loop sends none),
    /// and its result comes back.
    #[test]
    fn a_long_computation_keeps_the_heartbeat() {
        with_bus("long", |b| {
            let beats = b.msg_subscriber::<Health>().unwrap();
            let mut hb = HeartbeatSender::new(b, Duration::from_millis(50)).unwrap();
            let v = beating(&mut hb, || {
                std::thread::sleep(Duration::from_millis(300));
                42
            });
            assert_eq!(v, 42);
            let n = count(&beats);
            assert!(n >= 4, "{n} heartbeats in 300 ms at 50 ms");
        });
    }

    /// Past the budget, the beats stop: a hung computation is not hidden.
    #[test]
    fn past_its_budget_a_computation_is_not_beaten_for() {
        with_bus("limit", |b| {
            let beats = b.msg_subscriber::<Health>().unwrap();
            let mut hb = HeartbeatSender::new(b, Duration::from_millis(20)).unwrap();
            beating_for(&mut hb, Duration::from_millis(60), || {
                std::thread::sleep(Duration::from_millis(400));
            });
            // 60 ms of beats, every 10 ms (half the period) at most, not
            // 400 ms' worth (40).
            let n = count(&beats);
            assert!((1..=8).contains(&n), "{n} heartbeats");
        });
    }
}
