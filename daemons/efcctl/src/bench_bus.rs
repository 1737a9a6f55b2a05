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

use anyhow::{Context, bail};
use efc_bus::clock::now_ns;
use efc_bus::schema::{DmChannelHeader, FrameHeader, TtmCommand};
use efc_bus::topics::{DmControl, Frame, TtmCommandTopic};
use efc_bus::{Bus, BusParams, MsgPublisher, MsgSubscriber, SlicePublisher, SliceSubscriber};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

const HELLO: u64 = u64::MAX;
const BYE: u64 = u64::MAX - 1;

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

#[derive(Clone, Copy, Debug, PartialEq)]
enum Wait {
    Tokio,
    Blocking,
    Busy,
}

impl Wait {
    fn parse(s: &str) -> anyhow::Result<Wait> {
        Ok(match s {
            "tokio" => Wait::Tokio,
            "blocking" => Wait::Blocking,
            "busy" => Wait::Busy,
            _ => bail!("unknown wait {s}"),
        })
    }
    fn name(self) -> &'static str {
        match self {
            Wait::Tokio => "tokio",
            Wait::Blocking => "blocking",
            Wait::Busy => "busy",
        }
    }
}

/// One direction's sender.
trait Tx {
    fn ping(&self, seq: u64) -> anyhow::Result<()>;
}
/// One direction's receiver: (seq, t_write_ns) of the next message.
trait Rx {
    fn take(&self) -> anyhow::Result<Option<(u64, u64)>>;
    fn wait(&self, d: Duration) -> anyhow::Result<bool>;
    async fn ready(&mut self) -> anyhow::Result<()>;
}

impl Tx for MsgPublisher<TtmCommandTopic> {
    fn ping(&self, seq: u64) -> anyhow::Result<()> {
        self.send(&TtmCommand {
            seq,
            t_write_ns: now_ns(),
            tip: 0.0,
            tilt: 0.0,
        })?;
        Ok(())
    }
}
impl Rx for MsgSubscriber<TtmCommandTopic> {
    fn take(&self) -> anyhow::Result<Option<(u64, u64)>> {
        Ok(self.receive()?.map(|m| (m.seq, m.t_write_ns)))
    }
    fn wait(&self, d: Duration) -> anyhow::Result<bool> {
        Ok(MsgSubscriber::wait(self, d)?)
    }
    async fn ready(&mut self) -> anyhow::Result<()> {
        Ok(MsgSubscriber::ready(self).await?)
    }
}
impl Tx for SlicePublisher<DmControl> {
    fn ping(&self, seq: u64) -> anyhow::Result<()> {
        self.send_with(&DmChannelHeader::default(), 144, |h, d| {
            d.fill(1e-9);
            h.seq = seq;
            h.n = 144;
            h.t_write_ns = now_ns();
        })?;
        Ok(())
    }
}
impl Rx for SliceSubscriber<DmControl> {
    fn take(&self) -> anyhow::Result<Option<(u64, u64)>> {
        Ok(self
            .receive()?
            .map(|s| (s.header().seq, s.header().t_write_ns)))
    }
    fn wait(&self, d: Duration) -> anyhow::Result<bool> {
        Ok(SliceSubscriber::wait(self, d)?)
    }
    async fn ready(&mut self) -> anyhow::Result<()> {
        Ok(SliceSubscriber::ready(self).await?)
    }
}
impl Tx for SlicePublisher<Frame> {
    fn ping(&self, seq: u64) -> anyhow::Result<()> {
        self.send_with(&FrameHeader::default(), 256 * 256, |h, _| {
            h.frame_seq = seq;
            h.width = 256;
            h.height = 256;
            h.t_write_ns = now_ns();
        })?;
        Ok(())
    }
}
impl Rx for SliceSubscriber<Frame> {
    fn take(&self) -> anyhow::Result<Option<(u64, u64)>> {
        Ok(self
            .receive()?
            .map(|s| (s.header().frame_seq, s.header().t_write_ns)))
    }
    fn wait(&self, d: Duration) -> anyhow::Result<bool> {
        Ok(SliceSubscriber::wait(self, d)?)
    }
    async fn ready(&mut self) -> anyhow::Result<()> {
        Ok(SliceSubscriber::ready(self).await?)
    }
}

/// Waits for the next message whose seq `accept` takes (others are skipped).
async fn next<R: Rx>(
    rx: &mut R,
    wait: Wait,
    accept: impl Fn(u64) -> bool,
    timeout: Duration,
) -> anyhow::Result<(u64, u64)> {
    let end = Instant::now() + timeout;
    loop {
        while let Some((s, t)) = rx.take()? {
            if accept(s) {
                return Ok((s, t));
            }
        }
        let left = end.saturating_duration_since(Instant::now());
        if left.is_zero() {
            bail!("timed out waiting for a message");
        }
        match wait {
            Wait::Busy => std::hint::spin_loop(),
            Wait::Blocking => {
                rx.wait(left.min(Duration::from_millis(100)))?;
            }
            Wait::Tokio => {
                let _ =
                    tokio::time::timeout(left.min(Duration::from_millis(100)), rx.ready()).await;
            }
        }
    }
}

fn buses(base: &str, prefix: &str, me: &str) -> anyhow::Result<(Bus, Bus)> {
    let p = |inst: String| BusParams {
        instance: inst,
        prefix: prefix.to_string(),
        root: None,
    };
    let sizing = efc_bus::Sizing::default();
    Ok((
        Bus::open(&p(format!("{base}-ping")), &format!("{me}-a"), sizing)?,
        Bus::open(&p(format!("{base}-pong")), &format!("{me}-b"), sizing)?,
    ))
}

/// The echo side (a separate process).
pub fn echo(a: &EchoArgs) -> anyhow::Result<()> {
    let (ping, pong) = buses(&a.base, &a.prefix, "bench-echo")?;
    let wait = Wait::parse(&a.wait)?;
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    match a.payload.as_str() {
        "small" => rt.block_on(echo_loop(
            ping.msg_subscriber::<TtmCommandTopic>()?,
            pong.msg_publisher::<TtmCommandTopic>()?,
            wait,
        )),
        "dm" => rt.block_on(echo_loop(
            ping.subscriber::<DmControl>()?,
            pong.publisher::<DmControl>()?,
            wait,
        )),
        "frame" => rt.block_on(echo_loop(
            ping.subscriber::<Frame>()?,
            pong.publisher::<Frame>()?,
            wait,
        )),
        p => bail!("unknown payload {p}"),
    }
}

async fn echo_loop<R: Rx, T: Tx>(mut rx: R, tx: T, wait: Wait) -> anyhow::Result<()> {
    loop {
        let (seq, _) = next(&mut rx, wait, |_| true, Duration::from_secs(30)).await?;
        tx.ping(seq)?;
        if seq == BYE {
            return Ok(());
        }
    }
}

/// Latency statistics [µs].
#[derive(Debug, Clone, Copy)]
struct Stats {
    median: f64,
    p99: f64,
    p999: f64,
    max: f64,
}

fn stats(mut v: Vec<u64>) -> Stats {
    v.sort_unstable();
    let q = |p: f64| {
        let i = ((p * v.len() as f64).ceil() as usize).clamp(1, v.len()) - 1;
        v[i] as f64 / 1e3
    };
    Stats {
        median: q(0.5),
        p99: q(0.99),
        p999: q(0.999),
        max: v.last().copied().unwrap_or(0) as f64 / 1e3,
    }
}

async fn ping_loop<T: Tx, R: Rx>(
    tx: T,
    mut rx: R,
    wait: Wait,
    count: usize,
    gap: Duration,
) -> anyhow::Result<(Stats, Stats)> {
    // Handshake: ping HELLO until the echo answers.
    let t_end = Instant::now() + Duration::from_secs(20);
    loop {
        tx.ping(HELLO)?;
        if next(
            &mut rx,
            Wait::Busy,
            |s| s == HELLO,
            Duration::from_millis(20),
        )
        .await
        .is_ok()
        {
            break;
        }
        if Instant::now() > t_end {
            bail!("the echo process did not answer");
        }
    }
    while rx.take()?.is_some() {}
    let warm = 1000;
    let mut rtt = Vec::with_capacity(count);
    let mut oneway = Vec::with_capacity(count);
    for i in 0..(warm + count) as u64 {
        let t0 = now_ns();
        tx.ping(i)?;
        let (_, t_echo) = next(&mut rx, wait, |s| s == i, Duration::from_secs(5)).await?;
        let t1 = now_ns();
        if i >= warm as u64 {
            rtt.push(t1 - t0);
            oneway.push(t1.saturating_sub(t_echo));
        }
        if !gap.is_zero() {
            std::thread::sleep(gap);
        }
    }
    tx.ping(BYE)?;
    Ok((stats(rtt), stats(oneway)))
}

struct ChildGuard(Child);
impl Drop for ChildGuard {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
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
    let (ping, pong) = buses(&base, &prefix, "bench-main")?;
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    let mut rows = Vec::new();
    for payload in ["small", "dm", "frame"] {
        for wait in [Wait::Tokio, Wait::Blocking, Wait::Busy] {
            let child = Command::new(&exe)
                .args(["bench", "bus-echo", "--base", &base, "--prefix", &prefix])
                .args(["--payload", payload, "--wait", wait.name()])
                .stdin(Stdio::null())
                .spawn()
                .context("starting the echo process")?;
            let mut guard = ChildGuard(child);
            let (r, o) = match payload {
                "small" => rt.block_on(ping_loop(
                    ping.msg_publisher::<TtmCommandTopic>()?,
                    pong.msg_subscriber::<TtmCommandTopic>()?,
                    wait,
                    a.count as usize,
                    Duration::from_micros(a.gap_us),
                ))?,
                "dm" => rt.block_on(ping_loop(
                    ping.publisher::<DmControl>()?,
                    pong.subscriber::<DmControl>()?,
                    wait,
                    a.count as usize,
                    Duration::from_micros(a.gap_us),
                ))?,
                _ => rt.block_on(ping_loop(
                    ping.publisher::<Frame>()?,
                    pong.subscriber::<Frame>()?,
                    wait,
                    a.count as usize,
                    Duration::from_micros(a.gap_us),
                ))?,
            };
            let _ = guard.0.wait();
            eprintln!(
                "{payload:<6} {:<9} one-way median {:.1} µs p99 {:.1} µs",
                wait.name(),
                o.median,
                o.p99
            );
            rows.push((payload, wait, r, o));
        }
    }
    let label = |p: &str| match p {
        "small" => "32-byte struct (ttm/command)",
        "dm" => "DM command, 144 × f64 + 56-byte header",
        _ => "frame, 256×256 f32 (256 KiB) + 64-byte header",
    };
    let mut table = format!(
        "{} round trips per case after 1000 warm-up, two processes, {} µs apart; µs\n\n\
         | payload | wait | one-way median | p99 | p99.9 | max | round trip median | p99 | p99.9 | max |\n\
         |---|---|---|---|---|---|---|---|---|---|\n",
        a.count, a.gap_us
    );
    for (p, w, r, o) in &rows {
        table += &format!(
            "| {} | {} | {:.1} | {:.1} | {:.1} | {:.0} | {:.1} | {:.1} | {:.1} | {:.0} |\n",
            label(p),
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
