//! `efcctl bus ...`: tools on an instance's bus ([`efc_bus::tools`]: topics,
//! test traffic, heartbeats, health; [`efc_bus::describe`]: the schema); the options that name a bus ([`BusOpts`]).

use crate::InputError;
use crate::flags::{MAX_WAIT_MS, count_in, ms_in};
use efc_bus::{describe, tools};
pub use efc_runs::bus_opts::BusOpts;
use std::time::Duration;

/// Arguments of `efcctl bus`.
#[derive(clap::Args, Debug)]
pub struct BusArgs {
    #[command(flatten)]
    opts: BusOpts,
    #[command(subcommand)]
    command: BusCommand,
}

#[derive(clap::Subcommand, Debug)]
enum BusCommand {
    /// List the topics: service name, message type, sizes and sizing.
    Topics,
    /// The schema: every message type's size, alignment and fields (name,
    /// offset, type), every topic's service, header type, payload element
    /// and maximum length (from the config's sizing), the schema version.
    Schema {
        /// As JSON (what the Python package `python/` reads).
        #[arg(long)]
        json: bool,
    },
    /// Publish deterministic test messages (efc_bus::testdata) on every
    /// topic, or one: message k of each topic, k = 0..count.
    Send {
        /// Messages per topic.
        #[arg(long, default_value_t = 10, allow_negative_numbers = true, value_parser = count_in(0..=1_000_000_000))]
        count: u64,
        /// Only this topic (e.g. camera/frame).
        #[arg(long)]
        topic: Option<String>,
        /// Pause between rounds [ms].
        #[arg(long, default_value_t = 0,
              allow_negative_numbers = true, value_parser = ms_in(0..=MAX_WAIT_MS))]
        interval_ms: u64,
    },
    /// Publish this process's heartbeat and a loop/status message every
    /// period, until SIGTERM/SIGINT or `--count` beats.
    Heartbeat {
        /// Node (daemon) name.
        #[arg(long)]
        name: String,
        /// Period [ms].
        #[arg(long, default_value_t = 100, allow_negative_numbers = true, value_parser = ms_in(1..=60_000))]
        period_ms: u64,
        /// Stop after this many beats.
        #[arg(long)]
        count: Option<u64>,
    },
    /// Show the health of every daemon heard within `--listen-ms`.
    Health {
        /// How long to listen [ms].
        #[arg(long, default_value_t = 500,
              allow_negative_numbers = true, value_parser = ms_in(0..=MAX_WAIT_MS))]
        listen_ms: u64,
    },
}

/// Run `efcctl bus`.
pub fn run(a: &BusArgs) -> anyhow::Result<()> {
    let pid = std::process::id();
    match &a.command {
        BusCommand::Topics => {
            let (params, sizing) = a.opts.resolve()?;
            print!("{}", tools::topics_table(&params, &sizing));
        }
        BusCommand::Schema { json } => {
            let (params, sizing) = a.opts.resolve()?;
            if *json {
                print!("{}", describe::describe_json(&params, &sizing));
            } else {
                print!("{}", describe::describe_text(&params, &sizing));
            }
        }
        BusCommand::Send {
            count,
            topic,
            interval_ms,
        } => {
            let bus = a.opts.open(&format!("efcctl-send-{pid}"))?;
            let topics = tools::topics_named(topic.as_deref()).map_err(InputError)?;
            let n = tools::send(&bus, &topics, *count, Duration::from_millis(*interval_ms))?;
            println!("sent {count} messages on each of {n} topics");
        }
        BusCommand::Heartbeat {
            name,
            period_ms,
            count,
        } => {
            let bus = a.opts.open(name)?;
            let period = Duration::from_millis(*period_ms);
            let mut hb = tools::Heartbeat::new(&bus, period)?;
            efc_runtime::ticks::until_signal(period, || {
                let n = hb.beat()?;
                anyhow::Ok(count.is_some_and(|c| n >= c))
            })?;
        }
        BusCommand::Health { listen_ms } => {
            let bus = a.opts.open(&format!("efcctl-health-{pid}"))?;
            print!(
                "{}",
                tools::health(&bus, Duration::from_millis(*listen_ms))?
            );
        }
    }
    Ok(())
}
