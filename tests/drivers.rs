//! The DM behind a driver process (`[dm] backend = "driver"`, the DM
//! driver protocol of `docs/DRIVERS.md`): the Python package's fake DM
//! driver (`python3 -m efc.drivers fake-dm`, in front of the simulated
//! bench) in place of efc's simulated DM. The whole loop runs through it,
//! and each driver fault — a driver that hangs, crashes, acknowledges the
//! wrong command or fails one — is a device fault of efc-dm, named in its
//! log, with the driver asked for the DM's safe state when it is alive;
//! the run ends saying so, and nothing panics.

use crate::common::{
    TestBus, efcctl_output, iterations_csv, n64_config, python_missing, up_instance,
};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

const ROOT: &str = env!("CARGO_MANIFEST_DIR");

/// python3 with the tree's package first on its path.
fn python() -> Command {
    let mut c = Command::new("python3");
    c.env("PYTHONPATH", Path::new(ROOT).join("python/src"))
        .stdin(Stdio::null());
    c
}

/// The fake driver process, killed when dropped.
struct Driver(Child, PathBuf);

impl Drop for Driver {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

impl Driver {
    /// The fake DM driver on `tb`'s bus with fault options `faults`, its
    /// output in `log`; returned once it serves.
    fn start(tb: &TestBus, log: PathBuf, faults: &[&str]) -> Driver {
        Driver::start_kind(tb, "dm", log, faults)
    }

    /// The fake driver of `kind` (`dm`, `ttm`), as [`Self::start`].
    fn start_kind(tb: &TestBus, kind: &str, log: PathBuf, faults: &[&str]) -> Driver {
        let out = std::fs::File::create(&log).unwrap();
        let child = python()
            .args(["-m", "efc.drivers", &format!("fake-{kind}")])
            .args(tb.args())
            .args(faults)
            .stdout(out.try_clone().unwrap())
            .stderr(out)
            .spawn()
            .expect("start python3");
        let d = Driver(child, log);
        let end = Instant::now() + Duration::from_secs(20);
        let serving = format!("serving Fake{}", if kind == "dm" { "Dm" } else { "Ttm" });
        while !d.log().contains(&serving) {
            assert!(
                Instant::now() < end,
                "the driver did not start: {}",
                d.log()
            );
            std::thread::sleep(Duration::from_millis(50));
        }
        d
    }

    fn log(&self) -> String {
        std::fs::read_to_string(&self.1).unwrap_or_default()
    }
}

/// HCST-T at N = 64 with the DM behind the driver, `timeout_ms` an
/// acknowledgement.
fn config(tb: &TestBus, timeout_ms: f64) -> PathBuf {
    config_of(tb, "backend", timeout_ms)
}

/// HCST-T at N = 64 with `[dm] key = "driver"` (`backend`, `ttm_backend`),
/// `timeout_ms` an acknowledgement.
fn config_of(tb: &TestBus, key: &str, timeout_ms: f64) -> PathBuf {
    n64_config(tb, |t| {
        let dm = t
            .entry("dm")
            .or_insert_with(|| toml::Value::Table(Default::default()))
            .as_table_mut()
            .unwrap();
        dm.insert(key.into(), "driver".into());
        dm.insert("driver_timeout_ms".into(), timeout_ms.into());
    })
}

/// 3 iterations with every DM command through the Python driver: the
/// fiber's SMF NI falls ≥ 30× (the simulated DM's run: ≈ 100× in 3),
/// every DM state the run measured was a write the driver acknowledged,
/// and `efcctl status` lists the driver by its heartbeat.
#[test]
fn the_loop_runs_through_the_python_fake_dm_driver() {
    if python_missing(python(), "numpy, iceoryx2, efc.drivers").is_some() {
        return;
    }
    let tb = TestBus::new("drv");
    let cfg = config(&tb, 5000.0);
    let log = std::env::temp_dir().join(format!("{}-driver.log", tb.params.prefix));
    let out = std::env::temp_dir().join(format!("{}-run", tb.params.prefix));
    let driver = Driver::start(&tb, log.clone(), &[]);
    let (args, _clean) = up_instance(&tb, &cfg, vec![log, out.clone()]);
    let run = efcctl_output(
        "run",
        &args,
        &["--iterations", "3", "--out", out.to_str().unwrap()],
    );
    let err = String::from_utf8_lossy(&run.stderr);
    assert!(run.status.success(), "{err}\ndriver: {}", driver.log());
    // The driver's heartbeat: `efcctl status` lists it.
    let status = efcctl_output("status", &args, &["--json"]);
    let text = String::from_utf8_lossy(&status.stdout);
    assert!(
        text.contains("efc-driver-dm"),
        "the driver not in efcctl status: {text}"
    );
    let (head, rows) = iterations_csv(&out);
    let ni = head.iter().position(|h| h == "smf_ni").unwrap();
    let states = head.iter().position(|h| h == "dm_states").unwrap();
    let (first, last) = (rows[0][ni], rows.last().unwrap()[ni]);
    assert!(last < first / 30.0, "SMF NI {first:e} → {last:e}");
    let writes = driver.log().matches(" write ").count();
    let measured = rows.last().unwrap()[states] as usize;
    assert!(
        writes >= measured,
        "{writes} writes acknowledged, {measured} DM states measured"
    );
    let log = driver.log();
    let answers: Vec<&str> = log.lines().filter(|l| l.starts_with("command ")).collect();
    assert!(
        answers.iter().all(|l| l.ends_with("status=0")),
        "every command done: {log}"
    );
}

/// Each driver fault, 1 s allowed an acknowledgement, after the start-up
/// and a few writes: `faults` for the driver, `reason` in efc-dm's log;
/// `alive`: the driver is then asked for the DM's safe state (its log
/// shows the safe command). efc-dm exits (restarted by its launcher, which
/// gives up after 3 restarts: the fault persists), the supervisor pauses
/// the loop, and the run gives up after 3 s without progress; nothing
/// panics.
fn a_driver_fault(tag: &str, faults: &[&str], reason: &str, alive: bool) {
    if python_missing(python(), "numpy, iceoryx2, efc.drivers").is_some() {
        return;
    }
    let tb = TestBus::new(tag);
    let cfg = config(&tb, 1000.0);
    let log = std::env::temp_dir().join(format!("{}-driver.log", tb.params.prefix));
    let out = std::env::temp_dir().join(format!("{}-run", tb.params.prefix));
    let driver = Driver::start(&tb, log.clone(), faults);
    let (args, _clean) = up_instance(&tb, &cfg, vec![log, out.clone()]);
    // The loop pauses while the DM writer is gone; the run gives up after
    // 3 s without progress (120 s by default).
    let run = efcctl_output(
        "run",
        &args,
        &[
            "--iterations",
            "3",
            "--stall-s",
            "3",
            "--out",
            out.to_str().unwrap(),
        ],
    );
    let err = String::from_utf8_lossy(&run.stderr);
    assert!(!run.status.success(), "the run must end: {err}");
    assert!(err.contains("no progress for 3 s"), "{err}");
    assert!(!err.contains("panicked"), "{err}");
    let logs = efc_daemon::instance::state_dir(&tb.params);
    let read = |name: &str| std::fs::read_to_string(logs.join(name)).unwrap_or_default();
    let supervisor = read("efc-supervisor.log");
    assert!(
        supervisor.contains("pausing the loop") && supervisor.contains("efc-dm"),
        "the loop did not pause on the DM writer: {supervisor}"
    );
    let dm_log = read("efc-dm.log");
    assert!(
        dm_log.contains(reason),
        "`{reason}` not in efc-dm's log:\n{dm_log}"
    );
    assert!(
        dm_log.contains("asking the driver for the DM's safe state"),
        "{dm_log}"
    );
    assert!(!dm_log.contains("panicked"), "{dm_log}");
    if alive {
        assert!(
            driver.log().contains(" safe "),
            "no safe command: {}",
            driver.log()
        );
    }
}

/// A driver that stops acknowledging (hung, or answering later than the
/// timeout): a device fault after 1 s; asked for the safe state, which it
/// receives (but does not acknowledge either).
#[test]
fn a_hung_driver_is_a_device_fault() {
    a_driver_fault(
        "drvhang",
        &["--stuck-after", "6"],
        "no answer within 1s",
        true,
    );
}

/// A driver that crashes mid-run: no acknowledgement, a device fault.
#[test]
fn a_crashed_driver_is_a_device_fault() {
    a_driver_fault(
        "drvcrash",
        &["--crash-after", "6"],
        "no answer within 1s",
        false,
    );
}

/// A driver that acknowledges another command than the last sent.
#[test]
fn an_acknowledgement_of_the_wrong_command_is_a_device_fault() {
    a_driver_fault(
        "drvseq",
        &["--wrong-seq-after", "6"],
        "the driver acknowledged command",
        true,
    );
}

/// A driver whose device fails a command (its status and reason in the
/// acknowledgement).
#[test]
fn a_failed_command_is_a_device_fault_with_the_drivers_reason() {
    a_driver_fault(
        "drvfail",
        &["--fail-after", "6"],
        "status 7 (fake failure)",
        true,
    );
}

/// The tip-tilt mirror behind the Python driver (`[dm] ttm_backend =
/// "driver"`): a `ttm/command` reaches the driver as a write of (tip,
/// tilt) and the plant, and comes back on `ttm/applied`; then a driver in
/// its place that fails its commands is a device fault of efc-dm, named
/// in its log, with the safe command sent to the driver.
#[test]
fn the_tip_tilt_mirror_runs_through_its_python_driver_and_its_faults_are_device_faults() {
    use efc_bus::schema::TtmCommand;
    use efc_bus::topics::{SimState, TtmAppliedTopic, TtmCommandTopic};
    if python_missing(python(), "numpy, iceoryx2, efc.drivers").is_some() {
        return;
    }
    let tb = TestBus::new("drvttm");
    let cfg = config_of(&tb, "ttm_backend", 2000.0);
    let log = std::env::temp_dir().join(format!("{}-ttm.log", tb.params.prefix));
    // A good driver first (efc-dm may centre the mirror before the test's
    // move, when a watched daemon is late at start-up), then one that
    // fails every command.
    let good = Driver::start_kind(&tb, "ttm", log.clone(), &[]);
    let failing_log = std::env::temp_dir().join(format!("{}-ttm-fail.log", tb.params.prefix));
    let (_args, _clean) = up_instance(&tb, &cfg, vec![log, failing_log.clone()]);
    let bus = tb.open("ttm-test");
    let cmd = bus.msg_publisher::<TtmCommandTopic>().unwrap();
    let applied = bus.msg_subscriber::<TtmAppliedTopic>().unwrap();
    let state = bus.subscriber::<SimState>().unwrap();
    let move_to = |seq: u64, tip: f64, tilt: f64| {
        cmd.send(&TtmCommand {
            seq,
            t_write_ns: efc_bus::clock::now_ns(),
            tip,
            tilt,
        })
        .unwrap();
    };
    // Sent again every 0.5 s until applied: a DM writer holding its safe
    // state at start-up (a watched daemon late) drops a command.
    let end = Instant::now() + Duration::from_secs(10);
    let mut resend = Instant::now();
    let a = loop {
        if Instant::now() >= resend {
            move_to(1, 0.3, -0.2);
            resend = Instant::now() + Duration::from_millis(500);
        }
        if let Some(a) = applied.receive().unwrap()
            && a.command_seq == 1
        {
            break a;
        }
        assert!(Instant::now() < end, "no ttm/applied: {}", good.log());
        applied.wait(Duration::from_millis(100)).unwrap();
    };
    assert_eq!((a.tip, a.tilt), (0.3, -0.2));
    // The plant took the move from the driver: its state names it.
    let end = Instant::now() + Duration::from_secs(5);
    loop {
        if let Some(s) = state.receive().unwrap()
            && s.header().ttm_applied_seq == a.applied_seq
        {
            break;
        }
        assert!(Instant::now() < end, "the plant never showed the move");
        state.wait(Duration::from_millis(100)).unwrap();
    }
    assert!(good.log().contains(" write "), "{}", good.log());
    drop(good);
    // The next move fails at the driver: a device fault.
    let driver = Driver::start_kind(&tb, "ttm", failing_log, &["--fail-after", "0"]);
    let logs = efc_daemon::instance::state_dir(&tb.params);
    let end = Instant::now() + Duration::from_secs(15);
    let mut resend = Instant::now();
    let dm_log = loop {
        if Instant::now() >= resend {
            move_to(2, 0.1, 0.1);
            resend = Instant::now() + Duration::from_millis(500);
        }
        let l = std::fs::read_to_string(logs.join("efc-dm.log")).unwrap_or_default();
        if l.contains("asking the driver for the tip-tilt mirror's safe state") {
            break l;
        }
        assert!(
            Instant::now() < end,
            "no device fault in efc-dm's log:\n{l}"
        );
        std::thread::sleep(Duration::from_millis(100));
    };
    assert!(dm_log.contains("status 7 (fake failure)"), "{dm_log}");
    assert!(!dm_log.contains("panicked"), "{dm_log}");
    let end = Instant::now() + Duration::from_secs(5);
    while !driver.log().contains(" safe ") {
        assert!(Instant::now() < end, "no safe command: {}", driver.log());
        std::thread::sleep(Duration::from_millis(50));
    }
}
