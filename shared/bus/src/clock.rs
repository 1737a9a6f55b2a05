//! Timestamps of the bus: `CLOCK_MONOTONIC` nanoseconds, the same clock in
//! every process of a machine (so one-way latencies can be computed from
//! message headers), and wall-clock time for recordings.

/// Now, in `CLOCK_MONOTONIC` nanoseconds.
pub fn now_ns() -> u64 {
    let t = rustix::time::clock_gettime(rustix::time::ClockId::Monotonic);
    t.tv_sec as u64 * 1_000_000_000 + t.tv_nsec as u64
}

/// Now, in nanoseconds since the Unix epoch (wall clock; may jump).
pub fn unix_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
}
