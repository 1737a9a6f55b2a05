//! The bus between real processes: every topic crosses from an `efcctl bus
//! send` process to this one byte-identically; a mismatched schema fails
//! with a clear error; a SIGKILLed daemon is reported dead within two
//! deadlines and its restart is heard again; a recording replays
//! byte-identically and a truncated one is reported with its offset.

use crate::common::*;
use efc_bus::recording::{RecordingReader, RecordingWriter};
use efc_bus::tap::{self, Recorder, Timing};
use efc_bus::testdata::{max_len, pattern};
use efc_bus::topics::{Status, all_topics};
use efc_bus::{Liveness, Monitor, Sizing};
use std::collections::BTreeMap;
use std::process::Command;
use std::time::{Duration, Instant};

const COUNT: u64 = 12;

/// Messages received per topic id, as (header bytes, payload bytes).
type Received = BTreeMap<u16, Vec<(Vec<u8>, Vec<u8>)>>;

/// Drains `taps` until each topic has `count` messages or `timeout` passes.
fn collect(taps: &mut [Box<dyn tap::Tap>], count: u64, timeout: Duration) -> Received {
    let mut got: Received = BTreeMap::new();
    let end = Instant::now() + timeout;
    while Instant::now() < end {
        for t in taps.iter_mut() {
            let id = t.desc().id;
            t.drain(&mut |h, p| {
                got.entry(id).or_default().push((h.to_vec(), p.to_vec()));
                Ok(())
            })
            .expect("drain");
        }
        if got.len() == taps.len() && got.values().all(|v| v.len() as u64 >= count) {
            break;
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    got
}

fn check_patterns(got: &Received, count: u64) {
    let sizing = Sizing::default();
    for t in all_topics() {
        let msgs = got
            .get(&t.id)
            .unwrap_or_else(|| panic!("nothing on {}", t.name));
        assert_eq!(msgs.len() as u64, count, "{}: message count", t.name);
        for (k, (h, p)) in msgs.iter().enumerate() {
            let (eh, ep) = pattern(&t, k as u64, max_len(t.id, &sizing));
            assert!(h == &eh, "{} message {k}: header differs", t.name);
            assert!(
                p == &ep,
                "{} message {k}: payload differs ({} vs {} bytes)",
                t.name,
                p.len(),
                ep.len()
            );
        }
    }
}

#[test]
fn every_topic_crosses_processes_byte_identical() {
    let tb = TestBus::new("cross");
    let bus = tb.open("test-receiver");
    let mut taps = tap::all_taps(&bus).unwrap();
    let mut args = s(&["bus"]);
    args.extend(tb.args());
    args.extend(s(&[
        "send",
        "--count",
        &COUNT.to_string(),
        "--interval-ms",
        "10",
    ]));
    let mut child = Proc::efcctl(&args);
    let got = collect(&mut taps, COUNT, Duration::from_secs(30));
    assert!(child.0.wait().unwrap().success());
    check_patterns(&got, COUNT);
}

#[test]
fn mismatched_schema_fails_with_a_clear_error() {
    // This process creates `health` as a service of another message type
    // (as a build with another schema would); a second process of this
    // build then cannot publish on it, and says why.
    let tb = TestBus::new("schema");
    let cfg = tb.params.iceoryx_config().unwrap();
    use iceoryx2::prelude::*;
    let node = NodeBuilder::new()
        .config(&cfg)
        .create::<ipc::Service>()
        .unwrap();
    let name = ServiceName::new(&tb.params.service_name("health")).unwrap();
    let _other = node
        .service_builder(&name)
        .publish_subscribe::<u64>()
        .open_or_create()
        .unwrap();
    let mut args = s(&["bus"]);
    args.extend(tb.args());
    args.extend(s(&["send", "--count", "1", "--topic", "health"]));
    let out = Command::new(env!("CARGO_BIN_EXE_efcctl"))
        .args(&args)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(err.contains("schema mismatch"), "stderr: {err}");
    assert!(
        err.contains(&tb.params.service_name("health")),
        "stderr: {err}"
    );
    let name = format!("efc_v{}_Heartbeat", efc_bus::SCHEMA_VERSION);
    assert!(err.contains(&name), "stderr: {err}");
}

#[test]
fn killed_daemon_is_dead_within_two_deadlines_and_its_restart_is_heard() {
    let tb = TestBus::new("health");
    let bus = tb.open("test-monitor");
    let mut mon = Monitor::new(&bus).unwrap();
    let status = bus.msg_subscriber::<Status>().unwrap();
    let deadline = Duration::from_millis(200);
    mon.watch("hb-daemon", deadline);
    let mut args = s(&["bus"]);
    args.extend(tb.args());
    args.extend(s(&[
        "heartbeat",
        "--name",
        "hb-daemon",
        "--period-ms",
        "50",
    ]));
    let liveness = |mon: &mut Monitor| {
        mon.poll()
            .unwrap()
            .into_iter()
            .find(|d| d.name == "hb-daemon")
            .unwrap()
    };
    let wait_for = |mon: &mut Monitor, want: Liveness, within: Duration| -> Duration {
        let t0 = Instant::now();
        loop {
            let d = liveness(mon);
            if d.liveness == want {
                return t0.elapsed();
            }
            assert!(
                t0.elapsed() < within,
                "still {:?} after {within:?}",
                d.liveness
            );
            std::thread::sleep(Duration::from_millis(5));
        }
    };

    let mut child = Proc::efcctl(&args);
    wait_for(&mut mon, Liveness::Alive, Duration::from_secs(20));
    child.0.kill().unwrap();
    let t_kill = Instant::now();
    child.0.wait().unwrap();
    // Dead (node dead / pid gone) or at least silent within two deadlines.
    loop {
        let d = liveness(&mut mon);
        if matches!(d.liveness, Liveness::Dead) {
            break;
        }
        assert!(
            t_kill.elapsed() < 2 * deadline,
            "after {:?} the monitor still says {:?}",
            t_kill.elapsed(),
            d.liveness
        );
        std::thread::sleep(Duration::from_millis(5));
    }
    while status.receive().unwrap().is_some() {}

    // The restarted daemon is alive again, counted as a restart, and its
    // messages are received.
    let _child2 = Proc::efcctl(&args);
    wait_for(&mut mon, Liveness::Alive, Duration::from_secs(20));
    assert_eq!(liveness(&mut mon).restarts, 1);
    let t0 = Instant::now();
    loop {
        if let Some(m) = status.receive().unwrap() {
            assert!(m.seq < 1000);
            break;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "no status from the restarted daemon"
        );
        status.wait(Duration::from_millis(100)).unwrap();
    }
}

#[test]
fn recording_replays_byte_identical_and_truncation_names_the_offset() {
    let tb = TestBus::new("rec");
    let rec_bus = tb.open("test-recorder");
    let mut recorder = Recorder::new(&rec_bus, Vec::new()).unwrap();
    let mut args = s(&["bus"]);
    args.extend(tb.args());
    args.extend(s(&[
        "send",
        "--count",
        &COUNT.to_string(),
        "--interval-ms",
        "10",
    ]));
    let mut child = Proc::efcctl(&args);
    let expected = COUNT * all_topics().len() as u64;
    let t0 = Instant::now();
    while recorder.counts().values().sum::<u64>() < expected {
        recorder.poll().unwrap();
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "recorded {:?}",
            recorder.counts()
        );
        std::thread::sleep(Duration::from_millis(2));
    }
    assert!(child.0.wait().unwrap().success());
    let file = recorder.finish().unwrap();

    // Replay it with `efcctl replay` (original timing) into a fresh
    // instance: the subscribers there see exactly the original bytes, in order.
    let path = std::env::temp_dir().join(format!("{}.efcrec", tb.params.prefix));
    std::fs::write(&path, &file).unwrap();
    let replay_params = tb.instance("replay");
    let replay_bus = efc_bus::Bus::open(&replay_params, "test-replay", Sizing::default()).unwrap();
    let mut taps = tap::all_taps(&replay_bus).unwrap();
    let mut args = s(&["replay"]);
    args.extend(args_of(&replay_params));
    args.push(path.to_str().unwrap().to_string());
    let mut child = Proc::efcctl(&args);
    let got = collect(&mut taps, COUNT, Duration::from_secs(30));
    assert!(child.0.wait().unwrap().success());
    let _ = std::fs::remove_file(&path);
    check_patterns(&got, COUNT);

    // Cut the file inside its 100th record: the reader and the replay both
    // stop there, name its offset, and keep the 99 before it.
    let (records, err) = RecordingReader::new(&file[..]).unwrap().read_all();
    assert!(err.is_none());
    let cut_at = records[99].offset as usize + 10;
    let cut = &file[..cut_at];
    let (kept, err) = RecordingReader::new(cut).unwrap().read_all();
    assert_eq!(kept.len(), 99);
    let err = err.expect("truncation is an error");
    assert_eq!(err.offset(), records[99].offset);
    assert!(
        err.to_string().contains(&records[99].offset.to_string()),
        "{err}"
    );
    let mut replayer = tap::Replayer::new(&replay_bus);
    let stats = replayer
        .play(
            RecordingReader::new(cut).unwrap(),
            Timing::AsFastAsPossible,
            |_| {},
        )
        .unwrap();
    assert_eq!(stats.published.values().sum::<u64>(), 99);
    assert_eq!(stats.error_offset, Some(records[99].offset));

    // The CLI says the same and exits 2.
    let path = std::env::temp_dir().join(format!("{}-cut.efcrec", tb.params.prefix));
    std::fs::write(&path, cut).unwrap();
    let mut args = s(&["replay"]);
    args.extend(args_of(&tb.instance("cli")));
    args.extend(s(&["--fast", path.to_str().unwrap()]));
    let out = Command::new(env!("CARGO_BIN_EXE_efcctl"))
        .args(&args)
        .output()
        .unwrap();
    let _ = std::fs::remove_file(&path);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "stderr: {stderr}");
    assert!(
        stderr.contains(&format!("byte {}", records[99].offset)),
        "stderr: {stderr}"
    );

    // Writing a record of the wrong size is refused by the writer too.
    let mut w = RecordingWriter::new(
        Vec::new(),
        &RecordingReader::new(&file[..]).unwrap().header().clone(),
    )
    .unwrap();
    assert!(w.write(5, 0, &[0u8; 3], &[]).is_err());
}

/// `efcctl bus topics | head -1`: a reader that closes the pipe stops
/// efcctl as it stops any pipeline writer (exit 141, or 0 if everything
/// fitted in the pipe before it closed), never with a panic message.
#[test]
fn a_closed_stdout_ends_efcctl_quietly() {
    for _ in 0..5 {
        let mut child = Command::new(env!("CARGO_BIN_EXE_efcctl"))
            .args(["bus", "topics"])
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        // Close the read end before efcctl writes its table.
        drop(child.stdout.take());
        let out = child.wait_with_output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!err.contains("panicked"), "{err}");
        assert!(
            matches!(out.status.code(), Some(141) | Some(0)),
            "{:?}: {err}",
            out.status
        );
    }
}
