//! The operator's tools on an instance's bus (`efcctl bus …`): the table of
//! the topics, deterministic test traffic ([`testdata`]), a heartbeat of a
//! stand-in daemon, and the health of every daemon heard.

use crate::clock::now_ns;
use crate::schema::LoopStatus;
use crate::tap;
use crate::testdata;
use crate::topics::{Status, TopicDesc, all_topics};
use crate::{Bus, BusError, BusParams, HeartbeatSender, Monitor, MsgPublisher, Sizing};
use std::fmt::Write;
use std::time::{Duration, Instant};

/// The table of every topic of the bus `params` with slice sizes `sizing`:
/// service name, message type, header and element size [bytes], maximum
/// slice length [elements] and QoS, one line per topic after a heading.
pub fn topics_table(params: &BusParams, sizing: &Sizing) -> String {
    let mut s = format!(
        "{:<24} {:<34} {:>6} {:>5} {:>8} {:>4} {:>4} {:>6} {:>4}\n",
        "service", "type", "header", "elem", "max len", "pubs", "subs", "buffer", "hist"
    );
    for t in all_topics() {
        let _ = writeln!(
            s,
            "{:<24} {:<34} {:>6} {:>5} {:>8} {:>4} {:>4} {:>6} {:>4}",
            params.service_name(t.name),
            t.type_name,
            t.header_size,
            t.element_size,
            testdata::max_len(t.id, sizing),
            t.qos.publishers,
            t.qos.subscribers,
            t.qos.buffer,
            t.qos.history
        );
    }
    s
}

/// The topics named `topic` (every topic for `None`); when no topic has
/// that name, the message saying so.
pub fn topics_named(topic: Option<&str>) -> Result<Vec<TopicDesc>, String> {
    let topics: Vec<_> = all_topics()
        .into_iter()
        .filter(|t| topic.is_none_or(|n| n == t.name))
        .collect();
    if topics.is_empty() {
        return Err(format!("unknown topic {topic:?}; see `efcctl bus topics`"));
    }
    Ok(topics)
}

/// Publishes test message k of each of `topics` for k = 0..`count`, with a
/// pause of `interval` after each round; returns how many topics were sent on.
pub fn send(
    bus: &Bus,
    topics: &[TopicDesc],
    count: u64,
    interval: Duration,
) -> Result<usize, BusError> {
    let mut sinks = Vec::new();
    for t in topics {
        let s = tap::sink(bus, t.id)?.ok_or_else(|| BusError::Port {
            port: "publisher",
            service: t.name.to_string(),
            detail: "no publisher for a schema topic".into(),
        })?;
        sinks.push((t, s, testdata::max_len(t.id, bus.sizing())));
    }
    for k in 0..count {
        for (t, s, max) in &sinks {
            let (h, p) = testdata::pattern(t, k, *max);
            s.publish_bytes(&h, &p)?;
        }
        if !interval.is_zero() {
            std::thread::sleep(interval);
        }
    }
    Ok(sinks.len())
}

/// A stand-in daemon: its heartbeat and a `loop/status` message per beat.
pub struct Heartbeat {
    hb: HeartbeatSender,
    status: MsgPublisher<Status>,
    n: u64,
}

impl Heartbeat {
    /// The heartbeat of `bus`'s node, due every `period`.
    pub fn new(bus: &Bus, period: Duration) -> Result<Self, BusError> {
        Ok(Heartbeat {
            hb: HeartbeatSender::new(bus, period)?,
            status: bus.msg_publisher::<Status>()?,
            n: 0,
        })
    }

    /// Sends one beat and one status (its `seq` and `iteration` the beats
    /// before it); returns the beats sent so far.
    pub fn beat(&mut self) -> Result<u64, BusError> {
        self.hb.beat(0)?;
        let n = self.n;
        self.status.send(&LoopStatus {
            seq: n,
            iteration: n,
            t_write_ns: now_ns(),
            ..Default::default()
        })?;
        self.n += 1;
        Ok(self.n)
    }
}

/// The health of every daemon heard on `bus` within `listen`, as a table:
/// name, liveness, heartbeat age and deadline [ms], pid and restarts.
/// `listen` is at most a year.
pub fn health(bus: &Bus, listen: Duration) -> Result<String, BusError> {
    let mut mon = Monitor::new(bus)?;
    let end = Instant::now() + listen.min(Duration::from_secs(365 * 86_400));
    let mut report = mon.poll()?;
    while Instant::now() < end {
        mon.wait(end.saturating_duration_since(Instant::now()))?;
        report = mon.poll()?;
    }
    let mut s = format!(
        "{:<24} {:<8} {:>10} {:>10} {:>8} {:>8}\n",
        "daemon", "state", "age [ms]", "deadline", "pid", "restarts"
    );
    for d in report {
        let _ = writeln!(
            s,
            "{:<24} {:<8} {:>10} {:>10} {:>8} {:>8}",
            d.name,
            d.liveness.label(),
            d.age
                .map_or("-".into(), |a| format!("{:.1}", a.as_secs_f64() * 1e3)),
            format!("{:.0}", d.deadline.as_secs_f64() * 1e3),
            d.last.map_or("-".into(), |h| h.pid.to_string()),
            d.restarts
        );
    }
    Ok(s)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn topics_are_selected_by_name() {
        assert_eq!(topics_named(None).unwrap().len(), all_topics().len());
        let one = topics_named(Some("camera/frame")).unwrap();
        assert_eq!(one.len(), 1);
        assert_eq!(one[0].name, "camera/frame");
        let e = topics_named(Some("camera/nope")).unwrap_err();
        assert_eq!(
            e,
            "unknown topic Some(\"camera/nope\"); see `efcctl bus topics`"
        );
    }

    #[test]
    fn the_topic_table_has_a_line_per_topic() {
        let t = topics_table(&BusParams::default(), &Sizing::default());
        assert_eq!(t.lines().count(), all_topics().len() + 1);
        assert!(t.starts_with("service "));
        assert!(t.contains("camera/frame"));
    }
}
