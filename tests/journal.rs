//! Logs for the journal: a daemon whose stderr is a journal stream
//! (`JOURNAL_STREAM` set, as systemd sets it) sends its log lines to the
//! journal's socket in the native protocol, each with its priority, its
//! daemon as `SYSLOG_IDENTIFIER` and the fields `DAEMON` and `INSTANCE`,
//! so that `journalctl -p err -u efc-dm` finds its errors. The test plays
//! journald: it binds `/run/systemd/journal/socket` (only where no journald
//! runs and it may create `/run/systemd/journal`; otherwise it says why it
//! skipped) and parses what the daemon sends.

use crate::common::*;
use std::collections::BTreeMap;
use std::os::unix::net::UnixDatagram;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

const SOCKET: &str = "/run/systemd/journal/socket";

/// One journal entry of the native protocol: `NAME=value` lines, or
/// `NAME`, a little-endian u64 length, the value and a newline.
fn parse_entry(mut b: &[u8]) -> BTreeMap<String, String> {
    let mut fields = BTreeMap::new();
    while !b.is_empty() {
        let Some(eol) = b.iter().position(|&c| c == b'\n') else {
            break;
        };
        let line = &b[..eol];
        if let Some(eq) = line.iter().position(|&c| c == b'=') {
            let (k, v) = (&line[..eq], &line[eq + 1..]);
            fields.insert(
                String::from_utf8_lossy(k).into_owned(),
                String::from_utf8_lossy(v).into_owned(),
            );
            b = &b[eol + 1..];
        } else {
            let name = String::from_utf8_lossy(line).into_owned();
            let rest = &b[eol + 1..];
            let len = u64::from_le_bytes(rest[..8].try_into().unwrap()) as usize;
            let value = String::from_utf8_lossy(&rest[8..8 + len]).into_owned();
            fields.insert(name, value);
            b = &rest[8 + len + 1..];
        }
    }
    fields
}

/// The fake journal's socket, removed when dropped.
struct Journal(UnixDatagram);

impl Drop for Journal {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(SOCKET);
    }
}

/// Binds the journal's socket, or why it cannot here.
fn fake_journal() -> Result<Journal, String> {
    if Path::new(SOCKET).exists() {
        return Err(format!("{SOCKET} exists (a journald runs here)"));
    }
    std::fs::create_dir_all("/run/systemd/journal")
        .map_err(|e| format!("cannot create /run/systemd/journal: {e}"))?;
    let s = UnixDatagram::bind(SOCKET).map_err(|e| format!("cannot bind {SOCKET}: {e}"))?;
    s.set_read_timeout(Some(Duration::from_millis(200)))
        .unwrap();
    Ok(Journal(s))
}

/// The entries received until `done` holds of them or `wait` passed.
fn entries(
    j: &Journal,
    wait: Duration,
    done: impl Fn(&[BTreeMap<String, String>]) -> bool,
) -> Vec<BTreeMap<String, String>> {
    let mut got = Vec::new();
    let mut buf = vec![0u8; 1 << 16];
    let end = Instant::now() + wait;
    while Instant::now() < end && !done(&got) {
        if let Ok(n) = j.0.recv(&mut buf) {
            got.push(parse_entry(&buf[..n]));
        }
    }
    got
}

#[test]
fn under_systemd_a_daemon_logs_to_the_journal_with_priority_and_fields() {
    let journal = match fake_journal() {
        Ok(j) => j,
        Err(why) => {
            if std::env::var_os("EFC_REQUIRE_JOURNAL").is_some() {
                panic!("EFC_REQUIRE_JOURNAL is set and {why}");
            }
            eprintln!("skipped: {why}");
            return;
        }
    };
    let tb = TestBus::new("journal");
    // 1. A bad configuration: the error at priority 3 on the journal, not
    //    printed on stderr again.
    let bad = std::env::temp_dir().join(format!("{}-bad.toml", tb.params.prefix));
    std::fs::write(&bad, "[optics]\npupil_samples = -1\n").unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_efc-controller"))
        .args(["--config", bad.to_str().unwrap()])
        .args(tb.args())
        .env("JOURNAL_STREAM", "8:12345")
        .output()
        .unwrap();
    let _ = std::fs::remove_file(&bad);
    assert_eq!(out.status.code(), Some(2), "a bad configuration exits 2");
    // This daemon's error (another test's daemons might log here too).
    let ours = |f: &BTreeMap<String, String>| {
        f.get("PRIORITY").is_some_and(|p| p == "3")
            && f.get("MESSAGE")
                .is_some_and(|m| m.contains(&tb.params.prefix))
    };
    let got = entries(&journal, Duration::from_secs(2), |e| e.iter().any(ours));
    let err = got
        .iter()
        .find(|f| ours(f))
        .unwrap_or_else(|| panic!("no error entry in {got:?}"));
    assert_eq!(err["SYSLOG_IDENTIFIER"], "efc-controller");
    assert!(err["MESSAGE"].contains("efc-controller"), "{err:?}");
    assert!(
        err["MESSAGE"].contains("pupil_samples"),
        "the error names the key: {err:?}"
    );
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        !stderr.contains("pupil_samples"),
        "the error went to the journal, not to stderr as well: {stderr}"
    );

    // 2. A daemon that starts: its lines carry DAEMON and INSTANCE, at the
    //    info priority (5), without a second timestamp in MESSAGE.
    let cfg = n64_config(&tb, |_| {});
    let mut plant = Command::new(env!("CARGO_BIN_EXE_efc-plant"))
        .args(["--config", cfg.to_str().unwrap()])
        .args(tb.args())
        .env("JOURNAL_STREAM", "8:12345")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let instance = tb.params.instance.clone();
    let ours = |f: &BTreeMap<String, String>| f.get("INSTANCE") == Some(&instance);
    let got = entries(&journal, Duration::from_secs(10), |e| e.iter().any(ours));
    let _ = plant.kill();
    let _ = plant.wait();
    let _ = std::fs::remove_file(&cfg);
    let line = got
        .iter()
        .find(|f| ours(f))
        .unwrap_or_else(|| panic!("no entry with the instance in {got:?}"));
    assert_eq!(line["DAEMON"], "efc-plant", "{line:?}");
    assert_eq!(line["INSTANCE"], tb.params.instance, "{line:?}");
    assert_eq!(line["SYSLOG_IDENTIFIER"], "efc-plant");
    assert!(
        ["3", "4", "5", "6", "7"].contains(&line["PRIORITY"].as_str()),
        "{line:?}"
    );
    let msg = &line["MESSAGE"];
    assert!(
        !msg.starts_with("20") && !msg.contains(" INFO "),
        "no timestamp or level in the message: {msg}"
    );
}
