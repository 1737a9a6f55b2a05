//! The bus's latency between two processes: [`ping`] on one side,
//! [`echo`] (in a process of its own) on the other. Per message: the round
//! trip (send → echo → receive) and the one-way latency of the echo
//! (receive time − the echo's `t_write_ns`, both `CLOCK_MONOTONIC`, stamped
//! after the payload was written: the transport plus the wake-up).

use crate::BenchError;
use efc_bus::clock::now_ns;
use efc_bus::schema::{DmChannelHeader, FrameHeader, TtmCommand};
use efc_bus::topics::{DmControl, Frame, TtmCommandTopic};
use efc_bus::{Bus, BusParams, MsgPublisher, MsgSubscriber, SlicePublisher, SliceSubscriber};
use std::time::{Duration, Instant};

/// A payload of the measurement.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Payload {
    /// A 32-byte struct (`ttm/command`).
    Small,
    /// A DM command (`dm/channel/control`, 144 × f64 + header).
    Dm,
    /// A 256×256 f32 frame (`camera/frame`).
    Frame,
}

impl Payload {
    /// Every payload, in the table's order.
    pub const ALL: [Payload; 3] = [Payload::Small, Payload::Dm, Payload::Frame];

    /// Its name on the echo's command line.
    pub fn name(self) -> &'static str {
        match self {
            Payload::Small => "small",
            Payload::Dm => "dm",
            Payload::Frame => "frame",
        }
    }

    /// The payload named `s`.
    pub fn parse(s: &str) -> Result<Payload, BenchError> {
        Payload::ALL
            .into_iter()
            .find(|p| p.name() == s)
            .ok_or_else(|| BenchError::Input(format!("unknown payload {s}")))
    }

    /// What it is, for the table.
    pub fn label(self) -> &'static str {
        match self {
            Payload::Small => "32-byte struct (ttm/command)",
            Payload::Dm => "DM command, 144 × f64 + 56-byte header",
            Payload::Frame => "frame, 256×256 f32 (256 KiB) + 64-byte header",
        }
    }
}

/// The warm-up round trips before the measured ones.
pub const WARM_UP: usize = 1000;

const HELLO: u64 = u64::MAX;
const BYE: u64 = u64::MAX - 1;

/// How a receiver waits for its next message.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Wait {
    /// tokio on the event's file descriptor (what the daemons do).
    Tokio,
    /// A blocking wait on the iceoryx2 listener.
    Blocking,
    /// Busy-polling (a reference only: never in a daemon).
    Busy,
}

impl Wait {
    /// Every way to wait, in the table's order.
    pub const ALL: [Wait; 3] = [Wait::Tokio, Wait::Blocking, Wait::Busy];
}

impl Wait {
    /// The wait named `s` (`tokio`, `blocking`, `busy`).
    pub fn parse(s: &str) -> Result<Wait, BenchError> {
        Ok(match s {
            "tokio" => Wait::Tokio,
            "blocking" => Wait::Blocking,
            "busy" => Wait::Busy,
            _ => return Err(BenchError::Input(format!("unknown wait {s}"))),
        })
    }
    /// Its name.
    pub fn name(self) -> &'static str {
        match self {
            Wait::Tokio => "tokio",
            Wait::Blocking => "blocking",
            Wait::Busy => "busy",
        }
    }
}

/// One direction's sender.
trait Tx {
    fn ping(&self, seq: u64) -> Result<(), BenchError>;
}
/// One direction's receiver: (seq, t_write_ns) of the next message.
trait Rx {
    fn take(&self) -> Result<Option<(u64, u64)>, BenchError>;
    fn wait(&self, d: Duration) -> Result<bool, BenchError>;
    async fn ready(&mut self) -> Result<(), BenchError>;
}

impl Tx for MsgPublisher<TtmCommandTopic> {
    fn ping(&self, seq: u64) -> Result<(), BenchError> {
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
    fn take(&self) -> Result<Option<(u64, u64)>, BenchError> {
        Ok(self.receive()?.map(|m| (m.seq, m.t_write_ns)))
    }
    fn wait(&self, d: Duration) -> Result<bool, BenchError> {
        Ok(MsgSubscriber::wait(self, d)?)
    }
    async fn ready(&mut self) -> Result<(), BenchError> {
        Ok(MsgSubscriber::ready(self).await?)
    }
}
impl Tx for SlicePublisher<DmControl> {
    fn ping(&self, seq: u64) -> Result<(), BenchError> {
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
    fn take(&self) -> Result<Option<(u64, u64)>, BenchError> {
        Ok(self
            .receive()?
            .map(|s| (s.header().seq, s.header().t_write_ns)))
    }
    fn wait(&self, d: Duration) -> Result<bool, BenchError> {
        Ok(SliceSubscriber::wait(self, d)?)
    }
    async fn ready(&mut self) -> Result<(), BenchError> {
        Ok(SliceSubscriber::ready(self).await?)
    }
}
impl Tx for SlicePublisher<Frame> {
    fn ping(&self, seq: u64) -> Result<(), BenchError> {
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
    fn take(&self) -> Result<Option<(u64, u64)>, BenchError> {
        Ok(self
            .receive()?
            .map(|s| (s.header().frame_seq, s.header().t_write_ns)))
    }
    fn wait(&self, d: Duration) -> Result<bool, BenchError> {
        Ok(SliceSubscriber::wait(self, d)?)
    }
    async fn ready(&mut self) -> Result<(), BenchError> {
        Ok(SliceSubscriber::ready(self).await?)
    }
}

/// Waits for the next message whose seq `accept` takes (others are skipped).
async fn next<R: Rx>(
    rx: &mut R,
    wait: Wait,
    accept: impl Fn(u64) -> bool,
    timeout: Duration,
) -> Result<(u64, u64), BenchError> {
    let end = Instant::now() + timeout;
    loop {
        while let Some((s, t)) = rx.take()? {
            if accept(s) {
                return Ok((s, t));
            }
        }
        let left = end.saturating_duration_since(Instant::now());
        if left.is_zero() {
            return Err(BenchError::Timeout(
                "timed out waiting for a message".into(),
            ));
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

/// The ping and the pong instance of `base` (prefix `prefix`), opened
/// as nodes `<me>-a` and `<me>-b`.
pub fn buses(base: &str, prefix: &str, me: &str) -> Result<(Bus, Bus), BenchError> {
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

async fn echo_loop<R: Rx, T: Tx>(mut rx: R, tx: T, wait: Wait) -> Result<(), BenchError> {
    loop {
        let (seq, _) = next(&mut rx, wait, |_| true, Duration::from_secs(30)).await?;
        tx.ping(seq)?;
        if seq == BYE {
            return Ok(());
        }
    }
}

/// Latency statistics [µs].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Stats {
    /// Median [µs].
    pub median: f64,
    /// 99th percentile [µs].
    pub p99: f64,
    /// 99.9th percentile [µs].
    pub p999: f64,
    /// Maximum [µs].
    pub max: f64,
}

/// The statistics of latencies `v` [ns] (nearest rank) [µs].
pub fn stats(mut v: Vec<u64>) -> Stats {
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
) -> Result<(Stats, Stats), BenchError> {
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
            return Err(BenchError::Timeout(
                "the echo process did not answer".into(),
            ));
        }
    }
    while rx.take()?.is_some() {}
    let warm = WARM_UP;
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

/// Echoes `payload` from the ping instance of `base` to its pong instance,
/// waiting as `wait` says, until the last ping (a process of its own).
pub fn echo(base: &str, prefix: &str, payload: Payload, wait: Wait) -> Result<(), BenchError> {
    let (ping, pong) = buses(base, prefix, "bench-echo")?;
    let rt = runtime()?;
    match payload {
        Payload::Small => rt.block_on(echo_loop(
            ping.msg_subscriber::<TtmCommandTopic>()?,
            pong.msg_publisher::<TtmCommandTopic>()?,
            wait,
        )),
        Payload::Dm => rt.block_on(echo_loop(
            ping.subscriber::<DmControl>()?,
            pong.publisher::<DmControl>()?,
            wait,
        )),
        Payload::Frame => rt.block_on(echo_loop(
            ping.subscriber::<Frame>()?,
            pong.publisher::<Frame>()?,
            wait,
        )),
    }
}

/// tokio's current-thread runtime.
fn runtime() -> Result<tokio::runtime::Runtime, BenchError> {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(|e| BenchError::Config(format!("starting tokio: {e}")))
}

/// Measures `count` round trips of `payload` (after [`WARM_UP`]) through
/// the echo on buses `ping` and `pong`, `gap` apart, waiting as `wait`
/// says: (round trip, one way) [µs].
pub fn ping(
    ping: &Bus,
    pong: &Bus,
    payload: Payload,
    wait: Wait,
    count: usize,
    gap: Duration,
) -> Result<(Stats, Stats), BenchError> {
    let rt = runtime()?;
    match payload {
        Payload::Small => rt.block_on(ping_loop(
            ping.msg_publisher::<TtmCommandTopic>()?,
            pong.msg_subscriber::<TtmCommandTopic>()?,
            wait,
            count,
            gap,
        )),
        Payload::Dm => rt.block_on(ping_loop(
            ping.publisher::<DmControl>()?,
            pong.subscriber::<DmControl>()?,
            wait,
            count,
            gap,
        )),
        Payload::Frame => rt.block_on(ping_loop(
            ping.publisher::<Frame>()?,
            pong.subscriber::<Frame>()?,
            wait,
            count,
            gap,
        )),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_statistics_are_nearest_ranks() {
        for p in Payload::ALL {
            assert_eq!(Payload::parse(p.name()).unwrap(), p);
        }
        for w in Wait::ALL {
            assert_eq!(Wait::parse(w.name()).unwrap(), w);
        }
        assert!(Payload::parse("huge").is_err() && Wait::parse("nap").is_err());
        let s = stats((1..=1000).map(|i| i * 1000).collect());
        assert_eq!(
            s,
            Stats {
                median: 500.0,
                p99: 990.0,
                p999: 999.0,
                max: 1000.0
            }
        );
    }
}
