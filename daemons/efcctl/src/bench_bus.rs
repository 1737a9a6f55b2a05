//! `efcctl bench bus`: latency of the bus between two processes.
//!
//! This process pings on instance `<base>-ping`, a child `efcctl bench
//! bus-echo` answers on `<base>-pong` with the same topic, so each direction
//! has its own services. Per message: round trip (send → echo → receive)
//! and one-way latency of the pong (receive time − the echo's `t_write_ns`,
//! both `CLOCK_MONOTONIC`, stamped after the payload was written, so it is
//! the transport plus the wake-up). Three payloads: a 32-byte struct
//! (`ttm/command`), a DM command (`dm/channel/control`, 144 × f64 + header)
//! and a 256×256 f32 frame (`camera/frame`); three ways to wait: tokio on
//! the event's file descriptor (what the daemons use), a blocking wait on
//! the iceoryx2 listener, and busy-polling (reference only: never in a daemon).
//! The measurement is [`efc_bench::latency`]'s; this module starts the echo
//! and prints the table.

use anyhow::Context;
use efc_bench::latency::{self, Payload, Wait};
use efc_bus::BusParams;
use std::process::{Child, Command, Stdio};
use std::time::Duration;

/// Arguments of `efcctl bench bus`.
#[derive(clap::Args, Debug)]
pub struct BenchBusArgs {
    /// Measured round trips per case (after 1000 warm-up ones).
    #[arg(long, default_value_t = 10_000, allow_negative_numbers = true, value_parser = clap::value_parser!(u32).range(1..=100_000_000))]
    count: u32,
    /// Write the table (markdown) here too.
    #[arg(long)]
    out: Option<std::path::PathBuf>,
    /// Hold a PM QoS bound on the CPUs' wake-up latency [µs] while
    /// measuring (`/dev/cpu_dma_latency`, as `supervisor.cpu_wakeup_latency_us`
    /// does during a run).
    #[arg(long)]
    cpu_latency_us: Option<u32>,
    /// Idle time between round trips [µs] (both processes asleep), as
    /// between the loop's messages; 0: back to back.
    #[arg(long, default_value_t = 0, allow_negative_numbers = true, value_parser = crate::flags::count_in(0..=1_000_000))]
    gap_us: u64,
}

/// Arguments of the hidden echo side.
#[derive(clap::Args, Debug)]
pub struct EchoArgs {
    #[arg(long)]
    base: String,
    #[arg(long)]
    prefix: String,
    #[arg(long)]
    payload: String,
    #[arg(long)]
    wait: String,
}

struct ChildGuard(Child);
impl Drop for ChildGuard {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// The echo side (a separate process).
pub fn echo(a: &EchoArgs) -> anyhow::Result<()> {
    let (payload, wait) = (Payload::parse(&a.payload)?, Wait::parse(&a.wait)?);
    Ok(latency::echo(&a.base, &a.prefix, payload, wait)?)
}

/// Run `efcctl bench bus`.
pub fn run(a: &BenchBusArgs) -> anyhow::Result<()> {
    let pid = std::process::id();
    let base = format!("bench{pid}");
    let prefix = format!("efcbench{pid}_");
    let exe = std::env::current_exe().context("locating efcctl")?;
    let _latency = match a.cpu_latency_us {
        Some(us) => Some(
            efc_daemon::cpu_latency::CpuLatencyRequest::new(us).with_context(|| {
                format!("--cpu-latency-us {us}: {}", efc_daemon::cpu_latency::DEVICE)
            })?,
        ),
        None => None,
    };
    let (ping, pong) = latency::buses(&base, &prefix, "bench-main")?;
    let mut rows = Vec::new();
    for payload in Payload::ALL {
        for wait in Wait::ALL {
            let child = Command::new(&exe)
                .args(["bench", "bus-echo", "--base", &base, "--prefix", &prefix])
                .args(["--payload", payload.name(), "--wait", wait.name()])
                .stdin(Stdio::null())
                .spawn()
                .context("starting the echo process")?;
            let mut guard = ChildGuard(child);
            let gap = Duration::from_micros(a.gap_us);
            let (r, o) = latency::ping(&ping, &pong, payload, wait, a.count as usize, gap)?;
            let _ = guard.0.wait();
            eprintln!(
                "{:<6} {:<9} one-way median {:.1} µs p99 {:.1} µs",
                payload.name(),
                wait.name(),
                o.median,
                o.p99
            );
            rows.push((payload, wait, r, o));
        }
    }
    let mut table = format!(
        "{} round trips per case after 1000 warm-up, two processes, {} µs apart; µs\n\n\
         | payload | wait | one-way median | p99 | p99.9 | max | round trip median | p99 | p99.9 | max |\n\
         |---|---|---|---|---|---|---|---|---|---|\n",
        a.count, a.gap_us
    );
    for (p, w, r, o) in &rows {
        table += &format!(
            "| {} | {} | {:.1} | {:.1} | {:.1} | {:.0} | {:.1} | {:.1} | {:.1} | {:.0} |\n",
            p.label(),
            w.name(),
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
    print!("{table}");
    if let Some(out) = &a.out {
        std::fs::write(out, &table).with_context(|| format!("writing {}", out.display()))?;
    }
    drop(ping);
    drop(pong);
    for inst in ["ping", "pong"] {
        BusParams {
            instance: format!("{base}-{inst}"),
            prefix: prefix.clone(),
            root: None,
        }
        .remove_files();
    }
    Ok(())
}
