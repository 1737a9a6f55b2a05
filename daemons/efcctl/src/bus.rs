//! `efcctl bus ...`: tools on an instance's bus (topics, test traffic,
//! heartbeats, health); the options that name a bus ([`BusOpts`]).

use crate::InputError;
use anyhow::Context;
use efc_bus::clock::now_ns;
use efc_bus::schema::LoopStatus;
use efc_bus::tap;
use efc_bus::testdata;
use efc_bus::topics::{Status, all_topics};
use efc_bus::{Bus, BusParams, HeartbeatSender, Monitor, Sizing};
use std::path::PathBuf;
use std::time::{Duration, Instant};

/// Which bus: the config's `[bus]` section, overridden by the flags.
#[derive(clap::Args, Debug, Clone, Default)]
pub struct BusOpts {
    /// Bench configuration: its `[bus]` section and the bench's slice sizes.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Instance name (services are efc/<instance>/<topic>).
    #[arg(long)]
    pub instance: Option<String>,
    /// iceoryx2 file prefix.
    #[arg(long)]
    pub prefix: Option<String>,
    /// iceoryx2 root directory (absolute).
    #[arg(long)]
    pub root: Option<PathBuf>,
}

impl BusOpts {
    /// The bus parameters and slice sizes.
    pub fn resolve(&self) -> anyhow::Result<(BusParams, Sizing)> {
        let (mut params, sizing) = match &self.config {
            Some(path) => {
                let cfg = efc_config::Config::load(path).map_err(|e| InputError(e.to_string()))?;
                let sizing = cfg.bus_sizing();
                (cfg.bus, sizing)
            }
            None => (BusParams::default(), Sizing::default()),
        };
        if let Some(i) = &self.instance {
            params.instance = i.clone();
        }
        if let Some(p) = &self.prefix {
            params.prefix = p.clone();
        }
        if let Some(r) = &self.root {
            params.root = Some(r.clone());
        }
        params.validate().map_err(|e| InputError(e.to_string()))?;
        Ok((params, sizing))
    }

    /// Opens the bus as node `name`.
    pub fn open(&self, name: &str) -> anyhow::Result<Bus> {
        let (params, sizing) = self.resolve()?;
        Ok(Bus::open(&params, name, sizing)?)
    }
}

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
    /// Publish deterministic test messages (efc_bus::testdata) on every
    /// topic, or one: message k of each topic, k = 0..count.
    Send {
        /// Messages per topic.
        #[arg(long, default_value_t = 10, allow_negative_numbers = true, value_parser = crate::flags::count_in(0..=1_000_000_000))]
        count: u64,
        /// Only this topic (e.g. camera/frame).
        #[arg(long)]
        topic: Option<String>,
        /// Pause between rounds [ms].
        #[arg(long, default_value_t = 0,
              allow_negative_numbers = true, value_parser = crate::flags::ms_in(0..=crate::flags::MAX_WAIT_MS))]
        interval_ms: u64,
    },
    /// Publish this process's heartbeat and a loop/status message every
    /// period, until SIGTERM/SIGINT or `--count` beats.
    Heartbeat {
        /// Node (daemon) name.
        #[arg(long)]
        name: String,
        /// Period [ms].
        #[arg(long, default_value_t = 100, allow_negative_numbers = true, value_parser = crate::flags::ms_in(1..=60_000))]
        period_ms: u64,
        /// Stop after this many beats.
        #[arg(long)]
        count: Option<u64>,
    },
    /// Show the health of every daemon heard within `--listen-ms`.
    Health {
        /// How long to listen [ms].
        #[arg(long, default_value_t = 500,
              allow_negative_numbers = true, value_parser = crate::flags::ms_in(0..=crate::flags::MAX_WAIT_MS))]
        listen_ms: u64,
    },
}

/// Run `efcctl bus`.
pub fn run(a: &BusArgs) -> anyhow::Result<()> {
    match &a.command {
        BusCommand::Topics => {
            let (params, sizing) = a.opts.resolve()?;
            println!(
                "{:<24} {:<34} {:>6} {:>5} {:>8} {:>4} {:>4} {:>6} {:>4}",
                "service", "type", "header", "elem", "max len", "pubs", "subs", "buffer", "hist"
            );
            for t in all_topics() {
                println!(
                    "{:<24} {:<34} {:>6} {:>5} {:>8} {:>4} {:>4} {:>6} {:>4}",
                    params.service_name(t.name),
                    t.type_name,
                    t.header_size,
                    t.element_size,
                    testdata::max_len(t.id, &sizing),
                    t.qos.publishers,
                    t.qos.subscribers,
                    t.qos.buffer,
                    t.qos.history
                );
            }
            Ok(())
        }
        BusCommand::Send {
            count,
            topic,
            interval_ms,
        } => send(&a.opts, *count, topic.as_deref(), *interval_ms),
        BusCommand::Heartbeat {
            name,
            period_ms,
            count,
        } => heartbeat(&a.opts, name, *period_ms, *count),
        BusCommand::Health { listen_ms } => health(&a.opts, *listen_ms),
    }
}

fn send(opts: &BusOpts, count: u64, topic: Option<&str>, interval_ms: u64) -> anyhow::Result<()> {
    let bus = opts.open(&format!("efcctl-send-{}", std::process::id()))?;
    let topics: Vec<_> = all_topics()
        .into_iter()
        .filter(|t| topic.is_none_or(|n| n == t.name))
        .collect();
    if topics.is_empty() {
        return Err(InputError(format!("unknown topic {topic:?}; see `efcctl bus topics`")).into());
    }
    let mut sinks = Vec::new();
    for t in &topics {
        let s = tap::sink(&bus, t.id)?.context("no publisher for a schema topic")?;
        sinks.push((t, s, testdata::max_len(t.id, bus.sizing())));
    }
    for k in 0..count {
        for (t, s, max) in &sinks {
            let (h, p) = testdata::pattern(t, k, *max);
            s.publish_bytes(&h, &p)?;
        }
        if interval_ms > 0 {
            std::thread::sleep(Duration::from_millis(interval_ms));
        }
    }
    println!("sent {count} messages on each of {} topics", sinks.len());
    Ok(())
}

fn heartbeat(opts: &BusOpts, name: &str, period_ms: u64, count: Option<u64>) -> anyhow::Result<()> {
    let bus = opts.open(name)?;
    let period = Duration::from_millis(period_ms.max(1));
    let mut hb = HeartbeatSender::new(&bus, period)?;
    let status = bus.msg_publisher::<Status>()?;
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    rt.block_on(async {
        let mut term =
            tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())?;
        let mut tick = tokio::time::interval(period);
        let mut n = 0u64;
        loop {
            tokio::select! {
                _ = tick.tick() => {
                    hb.beat(0)?;
                    status.send(&LoopStatus { seq: n, iteration: n, t_write_ns: now_ns(), ..Default::default() })?;
                    n += 1;
                    if count.is_some_and(|c| n >= c) { break; }
                }
                _ = term.recv() => break,
                _ = tokio::signal::ctrl_c() => break,
            }
        }
        anyhow::Ok(())
    })
}

fn health(opts: &BusOpts, listen_ms: u64) -> anyhow::Result<()> {
    let bus = opts.open(&format!("efcctl-health-{}", std::process::id()))?;
    let mut mon = Monitor::new(&bus)?;
    let end = Instant::now() + Duration::from_millis(listen_ms);
    let mut report = mon.poll()?;
    while Instant::now() < end {
        mon.wait(end.saturating_duration_since(Instant::now()))?;
        report = mon.poll()?;
    }
    println!(
        "{:<24} {:<8} {:>10} {:>10} {:>8} {:>8}",
        "daemon", "state", "age [ms]", "deadline", "pid", "restarts"
    );
    for d in report {
        let state = d.liveness.label();
        println!(
            "{:<24} {:<8} {:>10} {:>10} {:>8} {:>8}",
            d.name,
            state,
            d.age
                .map_or("-".into(), |a| format!("{:.1}", a.as_secs_f64() * 1e3)),
            format!("{:.0}", d.deadline.as_secs_f64() * 1e3),
            d.last.map_or("-".into(), |h| h.pid.to_string()),
            d.restarts
        );
    }
    Ok(())
}
