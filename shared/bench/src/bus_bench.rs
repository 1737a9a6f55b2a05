//! `efcctl bench bus`: every case of [`crate::latency`] (each payload with
//! each way to wait), each against a fresh echo process, and the table of
//! their latencies.

use crate::BenchError;
use crate::latency::{self, Payload, Stats, Wait};
use efc_bus::BusParams;
use efc_runtime::cpu_latency::{CpuLatencyRequest, DEVICE};
use std::fmt::Write;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::Duration;

/// The latencies of one case [µs].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Row {
    /// The payload.
    pub payload: Payload,
    /// How both sides waited.
    pub wait: Wait,
    /// Send → echo → receive [µs].
    pub round_trip: Stats,
    /// The echo's message alone [µs].
    pub one_way: Stats,
}

impl Row {
    /// The line said while measuring: the one-way median and p99 [µs].
    pub fn progress(&self) -> String {
        format!(
            "{:<6} {:<9} one-way median {:.1} µs p99 {:.1} µs",
            self.payload.name(),
            self.wait.name(),
            self.one_way.median,
            self.one_way.p99
        )
    }
}

/// Holds a PM QoS bound of `us` on the CPUs' wake-up latency [µs] while the
/// returned request lives (`None`: none asked for).
pub fn hold_cpu_latency(us: Option<u32>) -> Result<Option<CpuLatencyRequest>, BenchError> {
    us.map(|us| {
        CpuLatencyRequest::new(us)
            .map_err(|e| BenchError::Failed(format!("--cpu-latency-us {us}: {DEVICE}: {e}")))
    })
    .transpose()
}

/// Kills and reaps the echo when dropped.
struct ChildGuard(Child);

impl Drop for ChildGuard {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Measures every case, `count` round trips each `gap` apart, against an
/// echo started as `<exe> bench bus-echo …` on private buses of this
/// process (removed afterwards); `on_row` sees each case when it is done.
pub fn measure(
    exe: &Path,
    count: u32,
    gap: Duration,
    mut on_row: impl FnMut(&Row),
) -> Result<Vec<Row>, BenchError> {
    let pid = std::process::id();
    let (base, prefix) = (format!("bench{pid}"), format!("efcbench{pid}_"));
    let (ping, pong) = latency::buses(&base, &prefix, "bench-main")?;
    let mut rows = Vec::new();
    let mut case = |payload: Payload, wait: Wait| -> Result<(), BenchError> {
        let child = Command::new(exe)
            .args(["bench", "bus-echo", "--base", &base, "--prefix", &prefix])
            .args(["--payload", payload.name(), "--wait", wait.name()])
            .stdin(Stdio::null())
            .spawn()
            .map_err(|e| BenchError::Failed(format!("starting the echo process: {e}")))?;
        let mut guard = ChildGuard(child);
        let (round_trip, one_way) =
            latency::ping(&ping, &pong, payload, wait, count as usize, gap)?;
        let _ = guard.0.wait();
        let row = Row {
            payload,
            wait,
            round_trip,
            one_way,
        };
        on_row(&row);
        rows.push(row);
        Ok(())
    };
    let done = Payload::ALL
        .into_iter()
        .flat_map(|p| Wait::ALL.into_iter().map(move |w| (p, w)))
        .try_for_each(|(p, w)| case(p, w));
    drop((ping, pong));
    for inst in ["ping", "pong"] {
        BusParams {
            instance: format!("{base}-{inst}"),
            prefix: prefix.clone(),
            root: None,
        }
        .remove_files();
    }
    done.map(|()| rows)
}

/// The markdown table of `rows`, measured with `count` round trips per case
/// `gap_us` apart [µs].
pub fn table(count: u32, gap_us: u64, rows: &[Row]) -> String {
    let mut table = format!(
        "{count} round trips per case after 1000 warm-up, two processes, {gap_us} µs apart; µs\n\n\
         | payload | wait | one-way median | p99 | p99.9 | max | round trip median | p99 | p99.9 | max |\n\
         |---|---|---|---|---|---|---|---|---|---|\n",
    );
    for Row {
        payload,
        wait,
        round_trip: r,
        one_way: o,
    } in rows
    {
        let _ = writeln!(
            table,
            "| {} | {} | {:.1} | {:.1} | {:.1} | {:.0} | {:.1} | {:.1} | {:.1} | {:.0} |",
            payload.label(),
            wait.name(),
            o.median,
            o.p99,
            o.p999,
            o.max,
            r.median,
            r.p99,
            r.p999,
            r.max
        );
    }
    table
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_table_has_a_row_per_case() {
        let s = |m: f64| Stats {
            median: m,
            p99: 2.0 * m,
            p999: 3.0 * m,
            max: 4.0 * m,
        };
        let row = Row {
            payload: Payload::Small,
            wait: Wait::Tokio,
            round_trip: s(10.0),
            one_way: s(5.0),
        };
        let t = table(100, 0, &[row, row]);
        assert!(
            t.starts_with("100 round trips per case after 1000 warm-up, two processes, 0 µs apart")
        );
        let body: Vec<&str> = t
            .lines()
            .filter(|l| l.starts_with("| ") && !l.starts_with("| payload"))
            .collect();
        assert_eq!(body.len(), 2);
        assert!(
            body[0].ends_with("| tokio | 5.0 | 10.0 | 15.0 | 20 | 10.0 | 20.0 | 30.0 | 40 |"),
            "{}",
            body[0]
        );
        assert!(row.progress().contains("one-way median 5.0 µs p99 10.0 µs"));
    }
}
