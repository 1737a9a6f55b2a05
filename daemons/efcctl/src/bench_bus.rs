//! `efcctl bench bus`: latency of the bus between two processes.
//!
//! A child `efcctl bench bus-echo` answers this process's pings; the
//! measurement is [`efc_bench::bus_bench`]'s, this module parses and prints.

use anyhow::Context;
use efc_bench::bus_bench;
use efc_bench::latency::{self, Payload, Wait};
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

/// The echo side (a separate process).
pub fn echo(a: &EchoArgs) -> anyhow::Result<()> {
    let (payload, wait) = (Payload::parse(&a.payload)?, Wait::parse(&a.wait)?);
    Ok(latency::echo(&a.base, &a.prefix, payload, wait)?)
}

/// Run `efcctl bench bus`.
pub fn run(a: &BenchBusArgs) -> anyhow::Result<()> {
    let exe = std::env::current_exe().context("locating efcctl")?;
    let _latency = bus_bench::hold_cpu_latency(a.cpu_latency_us)?;
    let gap = Duration::from_micros(a.gap_us);
    let rows = bus_bench::measure(&exe, a.count, gap, |r| eprintln!("{}", r.progress()))?;
    let table = bus_bench::table(a.count, a.gap_us, &rows);
    print!("{table}");
    if let Some(out) = &a.out {
        std::fs::write(out, &table).with_context(|| format!("writing {}", out.display()))?;
    }
    Ok(())
}
