//! Typed endpoints within one process: sizes are enforced, a service made
//! with another schema version is refused with a clear error, tokio and
//! blocking waits wake on a send, and a silent heartbeat is reported.

use efc_bus::schema::{DmChannelHeader, LoopStatus};
use efc_bus::topics::{DmControl, Status};
use efc_bus::{Bus, BusError, BusParams, HeartbeatSender, Liveness, Monitor, Sizing};
use std::time::{Duration, Instant};

struct Scoped(BusParams);
impl Drop for Scoped {
    fn drop(&mut self) {
        self.0.remove_files();
    }
}

fn params(tag: &str) -> Scoped {
    Scoped(BusParams {
        instance: format!("u{}-{tag}", std::process::id()),
        prefix: format!("efcu{}{tag}_", std::process::id()),
        root: None,
    })
}

/// A daemon's bus (node `t-daemon`) and a monitor on another node of the
/// same instance, with that node; the scope guard comes first (dropped last).
fn daemon_and_monitor(tag: &str) -> (Scoped, Bus, Monitor, Bus) {
    let p = params(tag);
    let daemon = Bus::open(&p.0, "t-daemon", Sizing::default()).unwrap();
    let monitor_bus = Bus::open(&p.0, "t-monitor", Sizing::default()).unwrap();
    let mon = Monitor::new(&monitor_bus).unwrap();
    (p, daemon, mon, monitor_bus)
}

#[test]
fn slices_longer_than_the_bench_are_refused_and_exact_ones_arrive() {
    let p = params("len");
    let bus = Bus::open(&p.0, "t-len", Sizing::default()).unwrap();
    let publ = bus.publisher::<DmControl>().unwrap();
    let sub = bus.subscriber::<DmControl>().unwrap();
    let err = publ
        .send(&DmChannelHeader::default(), &[0.0; 145])
        .unwrap_err();
    assert!(
        matches!(
            err,
            BusError::TooLong {
                len: 145,
                max: 144,
                ..
            }
        ),
        "{err}"
    );
    assert!(err.to_string().contains("dm/channel/control"));
    let data: Vec<f64> = (0..144).map(|k| k as f64 * 1e-9).collect();
    let h = DmChannelHeader {
        seq: 7,
        n: 144,
        ..Default::default()
    };
    assert_eq!(publ.send(&h, &data).unwrap(), 1);
    let got = sub.receive().unwrap().expect("a sample");
    assert_eq!(got.header().seq, 7);
    assert_eq!(got.payload(), &data[..]);
    assert!(sub.receive().unwrap().is_none(), "exactly one sample");
}

#[test]
fn another_schema_version_is_refused_with_a_clear_error() {
    use iceoryx2::prelude::*;
    use iceoryx2::service::attribute::{AttributeKey, AttributeValue};
    let p = params("ver");
    let cfg = p.0.iceoryx_config().unwrap();
    let node = NodeBuilder::new()
        .config(&cfg)
        .create::<ipc::Service>()
        .unwrap();
    let name = ServiceName::new(&p.0.service_name("loop/status")).unwrap();
    // Same message type, but schema version 0 (an older build).
    let spec = AttributeVerifier::new()
        .require(
            &AttributeKey::new(b"efc.schema").unwrap(),
            &AttributeValue::new(b"0").unwrap(),
        )
        .unwrap();
    let _old = node
        .service_builder(&name)
        .publish_subscribe::<LoopStatus>()
        .max_publishers(2)
        .max_subscribers(8)
        .subscriber_max_buffer_size(64)
        .history_size(1)
        .open_or_create_with_attributes(&spec)
        .unwrap();
    let bus = Bus::open(&p.0, "t-ver", Sizing::default()).unwrap();
    let err = bus.msg_subscriber::<Status>().err().expect("refused");
    let text = err.to_string();
    assert!(
        matches!(err, BusError::SchemaMismatch { ours, .. } if ours == efc_bus::SCHEMA_VERSION),
        "{text}"
    );
    assert!(
        text.contains(&format!("schema v{}", efc_bus::SCHEMA_VERSION))
            && text.contains(&format!("efc_v{}_LoopStatus", efc_bus::SCHEMA_VERSION)),
        "{text}"
    );
}

#[test]
fn blocking_and_tokio_waits_wake_on_send() {
    let p = params("wake");
    let bus = Bus::open(&p.0, "t-wake", Sizing::default()).unwrap();
    let publ = bus.msg_publisher::<Status>().unwrap();
    let mut sub = bus.msg_subscriber::<Status>().unwrap();
    // Nothing sent: the blocking wait times out.
    let t0 = Instant::now();
    assert!(!sub.wait(Duration::from_millis(50)).unwrap());
    assert!(t0.elapsed() >= Duration::from_millis(45));
    publ.send(&LoopStatus {
        seq: 1,
        ..Default::default()
    })
    .unwrap();
    assert!(sub.wait(Duration::from_secs(5)).unwrap());
    assert_eq!(sub.receive().unwrap().unwrap().seq, 1);
    // Through tokio: a send wakes `ready()`.
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        publ.send(&LoopStatus {
            seq: 2,
            ..Default::default()
        })
        .unwrap();
        tokio::time::timeout(Duration::from_secs(5), sub.ready())
            .await
            .expect("woken")
            .unwrap();
        assert_eq!(sub.receive().unwrap().unwrap().seq, 2);
        // And with nothing sent, it does not wake.
        assert!(
            tokio::time::timeout(Duration::from_millis(50), sub.ready())
                .await
                .is_err()
        );
    });
}

#[test]
fn a_heartbeat_that_stops_is_silent_after_its_deadline() {
    let (_p, daemon, mut mon, _mb) = daemon_and_monitor("hb");
    mon.watch("t-daemon", Duration::from_millis(100));
    mon.watch("never-started", Duration::from_millis(100));
    let mut hb = HeartbeatSender::new(&daemon, Duration::from_millis(20)).unwrap();
    hb.beat(0).unwrap();
    let r = mon.poll().unwrap();
    let of =
        |r: &[efc_bus::DaemonHealth], n: &str| r.iter().find(|d| d.name == n).unwrap().liveness;
    assert_eq!(of(&r, "t-daemon"), Liveness::Alive);
    assert_eq!(of(&r, "never-started"), Liveness::Unknown);
    std::thread::sleep(Duration::from_millis(150));
    let r = mon.poll().unwrap();
    assert_eq!(of(&r, "t-daemon"), Liveness::Silent);
    hb.beat(0).unwrap();
    assert_eq!(of(&mon.poll().unwrap(), "t-daemon"), Liveness::Alive);
}

/// `beat_if_due` sends at most one heartbeat per half period: the first
/// call beats, an immediate second one does not, one after half a period
/// does; the monitor hears exactly the beats sent.
#[test]
fn beat_if_due_beats_at_most_every_half_period() {
    let (_p, daemon, mut mon, _mb) = daemon_and_monitor("hbdue");
    let mut hb = HeartbeatSender::new(&daemon, Duration::from_millis(200)).unwrap();
    assert!(hb.beat_if_due(0).unwrap());
    assert!(!hb.beat_if_due(0).unwrap());
    std::thread::sleep(Duration::from_millis(110));
    assert!(hb.beat_if_due(0).unwrap());
    assert!(!hb.beat_if_due(0).unwrap());
    let r = mon.poll().unwrap();
    let d = r.iter().find(|d| d.name == "t-daemon").unwrap();
    // Sequence numbers count the beats sent: 0 then 1.
    assert_eq!(d.last.map(|h| h.seq), Some(1));
    assert_eq!(d.liveness, Liveness::Alive);
}

/// A heartbeat is as old as its stamp, not its receipt: one that waited
/// in the queue while the monitor was busy is silent once it is older than
/// the deadline, even though the monitor only now receives it.
#[test]
fn a_queued_heartbeat_ages_from_its_stamp() {
    let (_p, daemon, mut mon, _mb) = daemon_and_monitor("hbage");
    mon.watch("t-daemon", Duration::from_millis(100));
    let mut hb = HeartbeatSender::new(&daemon, Duration::from_millis(20)).unwrap();
    hb.beat(0).unwrap();
    std::thread::sleep(Duration::from_millis(150));
    let r = mon.poll().unwrap();
    let d = r.iter().find(|d| d.name == "t-daemon").unwrap();
    assert_eq!(d.last.map(|h| h.seq), Some(0), "the beat was received");
    assert_eq!(d.liveness, Liveness::Silent, "{d:?}");
    assert!(
        d.age.is_some_and(|a| a >= Duration::from_millis(150)),
        "{d:?}"
    );
}
