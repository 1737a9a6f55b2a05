//! The systemd units: `efcctl install --root DIR` lands every file, the
//! installed units pass `systemd-analyze verify` without a word, and each
//! unit's `systemd-analyze security --offline=yes` exposure stays at or
//! below [`MAX_EXPOSURE`]. `efcctl install` refuses when a binary is missing.
//! The units carry the directives the README documents (start order,
//! restart policy and limits, watchdogs, `RemoveIPC=no`).
//!
//! Needs `systemd-analyze` (Debian's `systemd` package; `.ci/run` installs
//! it where it is missing) but not a running systemd.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// The daemons' units, as `efcctl install` writes them: one per daemon of
/// the roster.
const UNITS: [&str; 8] = efc_bus::roster::Daemon::ALL_NAMES;

/// The highest `systemd-analyze security` exposure a unit may have (0 is
/// best, 10 worst). Every unit measures 0.2 (systemd 252, README's table;
/// the tool prints one decimal): 0.3 leaves room for one more finding of
/// the smallest weight, no more.
const MAX_EXPOSURE: f64 = 0.3;

/// A temporary directory, removed on drop.
struct TempDir(PathBuf);

impl TempDir {
    fn new(tag: &str) -> TempDir {
        let d = std::env::temp_dir().join(format!("efc-systemd-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        TempDir(d)
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn repo(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(rel)
}

fn text(o: &Output) -> String {
    format!(
        "exit {:?}\n--- stdout\n{}--- stderr\n{}",
        o.status.code(),
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

fn install(efcctl: &Path, root: &Path, extra: &[&str]) -> Output {
    Command::new(efcctl)
        .arg("install")
        .arg("--root")
        .arg(root)
        .args(extra)
        .output()
        .expect("run efcctl install")
}

/// `systemd-analyze`, or a failure that says how to get it.
fn systemd_analyze() -> Command {
    let found = Command::new("systemd-analyze")
        .arg("--version")
        .output()
        .is_ok_and(|o| o.status.success());
    assert!(
        found,
        "systemd-analyze is not installed: this test needs it (Debian's `systemd` package; \
         `.ci/run` installs it with `apt-get install -y --no-install-recommends systemd`)"
    );
    Command::new("systemd-analyze")
}

/// Every file `efcctl install` writes, relative to the root, with the
/// repository file it must equal (None: checked otherwise).
fn expected_files() -> Vec<(String, Option<PathBuf>)> {
    let mut v: Vec<(String, Option<PathBuf>)> = Vec::new();
    for b in std::iter::once("efcctl").chain(UNITS) {
        v.push((format!("usr/local/bin/{b}"), None));
    }
    for u in UNITS {
        v.push((
            format!("etc/systemd/system/{u}.service"),
            Some(repo(&format!("systemd/{u}.service"))),
        ));
    }
    for (dst, src) in [
        ("etc/systemd/system/efc.target", "systemd/efc.target"),
        (
            "etc/systemd/system/efc-.service.d/10-efc.conf",
            "systemd/efc-.service.d/10-efc.conf",
        ),
        ("etc/sysusers.d/efc.conf", "systemd/sysusers.d/efc.conf"),
        ("etc/tmpfiles.d/efc.conf", "systemd/tmpfiles.d/efc.conf"),
    ] {
        v.push((dst.into(), Some(repo(src))));
    }
    v.push(("etc/efc/efc.toml".into(), None));
    v
}

/// (a) install, (b) verify, (c) security, on one installation.
#[test]
fn installed_units_verify_cleanly_and_are_sandboxed() {
    let tmp = TempDir::new("install");
    let root = tmp.0.join("root");
    let efcctl = Path::new(env!("CARGO_BIN_EXE_efcctl"));

    // (a) Every file lands.
    let out = install(efcctl, &root, &[]);
    assert!(
        out.status.success(),
        "efcctl install failed (is every daemon built, efc-recorder too?):\n{}",
        text(&out)
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    for (rel, src) in expected_files() {
        let p = root.join(&rel);
        let meta = std::fs::metadata(&p).unwrap_or_else(|e| panic!("{rel} not installed: {e}"));
        assert!(meta.is_file(), "{rel} is not a file");
        assert!(
            stdout.contains(&p.display().to_string()),
            "efcctl install did not say it wrote {rel}:\n{stdout}"
        );
        if rel.starts_with("usr/local/bin/") {
            use std::os::unix::fs::PermissionsExt;
            assert_eq!(meta.permissions().mode() & 0o777, 0o755, "{rel} mode");
            let name = rel.rsplit('/').next().unwrap();
            let built = Path::new(efcctl).with_file_name(name);
            assert_eq!(
                std::fs::read(&p).unwrap(),
                std::fs::read(&built).unwrap(),
                "{rel} is not {}",
                built.display()
            );
        }
        if let Some(src) = src {
            assert_eq!(
                std::fs::read_to_string(&p).unwrap(),
                std::fs::read_to_string(&src).unwrap(),
                "{rel} differs from {}",
                src.display()
            );
        }
    }
    let cfg = efc_config::Config::load(&root.join("etc/efc/efc.toml"))
        .expect("the installed configuration loads");
    let shipped = efc_config::Config::load(&repo("config/hcst-t.toml")).unwrap();
    assert_eq!(cfg.bus.root, Some(PathBuf::from("/run/efc/iceoryx2")));
    assert_eq!(cfg.bus.instance, shipped.bus.instance);
    assert_eq!(cfg.optics.dm.n_act, shipped.optics.dm.n_act);
    for next in [
        "systemd-sysusers",
        "systemd-tmpfiles --create",
        "systemctl daemon-reload",
        "systemctl start efc.target",
    ] {
        assert!(
            stdout.contains(next),
            "no `{next}` among the next steps:\n{stdout}"
        );
    }

    // (b) systemd-analyze verify, offline: the units' dependencies
    // (sysinit.target, …) must be found under the root, so systemd's own
    // units are copied in next to ours.
    let own = ["/usr/lib/systemd/system", "/lib/systemd/system"]
        .into_iter()
        .map(Path::new)
        .find(|p| p.join("sysinit.target").is_file())
        .expect("systemd's units (sysinit.target) on this machine");
    let into = root.join("usr/lib/systemd/system");
    std::fs::create_dir_all(&into).unwrap();
    let cp = Command::new("cp")
        .arg("-a")
        .arg(format!("{}/.", own.display()))
        .arg(&into)
        .output()
        .unwrap();
    assert!(
        cp.status.success(),
        "copying systemd's units: {}",
        text(&cp)
    );
    let sys = root.join("etc/systemd/system");
    let mut units: Vec<PathBuf> = UNITS
        .iter()
        .map(|u| sys.join(format!("{u}.service")))
        .collect();
    units.push(sys.join("efc.target"));
    let verify = |files: &[PathBuf]| {
        systemd_analyze()
            .arg("verify")
            .arg(format!("--root={}", root.display()))
            .args(files)
            .output()
            .expect("run systemd-analyze verify")
    };
    let out = verify(&units);
    assert!(
        out.stdout.is_empty() && out.stderr.is_empty() && out.status.success(),
        "systemd-analyze verify --root={} said something of the units:\n{}",
        root.display(),
        text(&out)
    );
    // The check can fail: a broken unit is reported.
    let broken = sys.join("selfcheck-broken.service");
    std::fs::write(
        &broken,
        "[Service]\nTpye=notify\nExecStart=/usr/local/bin/efc-nothing\n",
    )
    .unwrap();
    let out = verify(std::slice::from_ref(&broken));
    assert!(
        !out.stderr.is_empty() || !out.stdout.is_empty(),
        "systemd-analyze verify passed a broken unit: this test checks nothing\n{}",
        text(&out)
    );
    std::fs::remove_file(&broken).unwrap();

    // (c) The exposure of each unit.
    let mut table = String::from("| unit | exposure |\n|---|---|\n");
    let mut worst = Vec::new();
    for u in UNITS {
        let unit = format!("{u}.service");
        let out = systemd_analyze()
            .arg("security")
            .arg("--offline=yes")
            .arg(format!("--root={}", root.display()))
            .arg(&unit)
            .output()
            .expect("run systemd-analyze security");
        let all = text(&out);
        let marker = format!("Overall exposure level for {unit}: ");
        let level: f64 = all
            .lines()
            .find_map(|l| l.split_once(&marker))
            .and_then(|(_, rest)| rest.split_whitespace().next())
            .and_then(|x| x.parse().ok())
            .unwrap_or_else(|| panic!("no exposure level for {unit}:\n{all}"));
        table.push_str(&format!("| {unit} | {level:.1} |\n"));
        if level > MAX_EXPOSURE {
            worst.push(format!("{unit}: {level}\n{all}"));
        }
    }
    println!("{table}");
    assert!(
        worst.is_empty(),
        "exposure above {MAX_EXPOSURE}:\n{}",
        worst.join("\n")
    );
}

/// A missing binary is refused before anything is written; `--prefix`
/// moves the binaries and the units' ExecStart=; an edited configuration
/// is kept.
#[test]
fn install_refuses_a_missing_binary_follows_the_prefix_and_keeps_an_edited_config() {
    let tmp = TempDir::new("refuse");
    let alone = tmp.0.join("bin");
    std::fs::create_dir_all(&alone).unwrap();
    let lonely = alone.join("efcctl");
    std::fs::copy(env!("CARGO_BIN_EXE_efcctl"), &lonely).unwrap();
    let root = tmp.0.join("root");
    let out = install(&lonely, &root, &[]);
    assert_eq!(out.status.code(), Some(2), "{}", text(&out));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("refusing to install"), "{err}");
    for u in UNITS {
        assert!(err.contains(u), "the refusal does not name {u}: {err}");
    }
    assert!(!root.exists(), "a refused install wrote {}", root.display());

    let efcctl = Path::new(env!("CARGO_BIN_EXE_efcctl"));
    let out = install(efcctl, &root, &["--prefix", "/opt/efc"]);
    assert!(out.status.success(), "{}", text(&out));
    assert!(root.join("opt/efc/bin/efc-dm").is_file());
    assert!(!root.join("usr/local/bin").exists());
    let dm = std::fs::read_to_string(root.join("etc/systemd/system/efc-dm.service")).unwrap();
    assert!(
        dm.contains("\nExecStart=/opt/efc/bin/efc-dm --config /etc/efc/efc.toml\n"),
        "{dm}"
    );

    let cfg = root.join("etc/efc/efc.toml");
    let edited = std::fs::read_to_string(&cfg)
        .unwrap()
        .replace("instance = \"hcst\"", "instance = \"lab\"");
    std::fs::write(&cfg, &edited).unwrap();
    let out = install(efcctl, &root, &["--prefix", "/opt/efc"]);
    assert!(out.status.success(), "{}", text(&out));
    assert_eq!(std::fs::read_to_string(&cfg).unwrap(), edited);
    let new = efc_config::Config::load(&root.join("etc/efc/efc.toml.new")).unwrap();
    assert_eq!(new.bus.instance, "hcst");
    assert!(
        String::from_utf8_lossy(&out.stdout).contains("kept"),
        "{}",
        text(&out)
    );
}

/// A unit file's directives: (section, key) → the values of every line of
/// that key, in order (comments and blank lines skipped).
fn directives(text: &str) -> std::collections::BTreeMap<(String, String), Vec<String>> {
    let mut out: std::collections::BTreeMap<(String, String), Vec<String>> = Default::default();
    let mut section = String::new();
    for l in text.lines().map(str::trim) {
        if l.is_empty() || l.starts_with('#') {
            continue;
        }
        if let Some(name) = l.strip_prefix('[').and_then(|l| l.strip_suffix(']')) {
            section = name.to_string();
        } else if let Some((k, v)) = l.split_once('=') {
            out.entry((section.clone(), k.trim().to_string()))
                .or_default()
                .push(v.trim().to_string());
        }
    }
    out
}

/// What the README's "Running as systemd services" promises of the units
/// `units` (name → text), the drop-in `dropin` and `target`; each broken
/// promise as a line.
fn broken_promises(units: &[(String, String)], dropin: &str, target: &str) -> Vec<String> {
    let mut bad = Vec::new();
    let mut after: std::collections::BTreeMap<String, Vec<String>> = Default::default();
    for (name, text) in units {
        let d = directives(text);
        let one = |sec: &str, key: &str| -> Option<String> {
            d.get(&(sec.to_string(), key.to_string()))
                .map(|v| v.join(" "))
        };
        let mut want = |sec: &str, key: &str, value: &str| {
            if one(sec, key).as_deref() != Some(value) {
                bad.push(format!(
                    "{name}: {key}={:?}, documented {value}",
                    one(sec, key)
                ));
            }
        };
        want("Unit", "PartOf", "efc.target");
        want("Service", "Type", "notify");
        want("Service", "NotifyAccess", "main");
        want("Service", "Restart", "on-failure");
        want("Service", "RestartPreventExitStatus", "2");
        want("Unit", "StartLimitBurst", "3");
        // efc-dm: 3 starts in 5 minutes; the others 3 a minute.
        let interval = if name == "efc-dm" { "300" } else { "60" };
        want("Unit", "StartLimitIntervalSec", interval);
        // The plant 5 s, the camera 10 s (an exposure blocks its loop), 3 s.
        let watchdog = match name.as_str() {
            "efc-plant" => "5",
            "efc-camera" => "10",
            _ => "3",
        };
        want("Service", "WatchdogSec", watchdog);
        if name == "efc-dm" {
            want("Service", "WatchdogSignal", "SIGTERM");
        }
        let mut deps: Vec<String> = one("Unit", "After")
            .unwrap_or_default()
            .split_whitespace()
            .map(|u| u.trim_end_matches(".service").to_string())
            .collect();
        // `Before=` of another unit orders it the same way.
        for b in one("Unit", "Before").unwrap_or_default().split_whitespace() {
            after
                .entry(b.trim_end_matches(".service").to_string())
                .or_default()
                .push(name.clone());
        }
        after.entry(name.clone()).or_default().append(&mut deps);
    }
    // Order: efc-plant, then efc-dm, then the loop's daemons and the
    // recorder, efc-supervisor last (systemd stops in the reverse order).
    let ordered = |a: &str, b: &str| after.get(b).is_some_and(|v| v.iter().any(|x| x == a));
    if !ordered("efc-plant", "efc-dm") {
        bad.push("efc-dm is not ordered after efc-plant".into());
    }
    for (name, _) in units {
        if name != "efc-plant" && name != "efc-dm" && !ordered("efc-dm", name) {
            bad.push(format!("{name} is not ordered after efc-dm"));
        }
        if name != "efc-supervisor"
            && name != "efc-plant"
            && name != "efc-dm"
            && !ordered(name, "efc-supervisor")
        {
            bad.push(format!("efc-supervisor is not ordered after {name}"));
        }
    }
    let d = directives(dropin);
    for (key, value) in [
        ("RemoveIPC", "no"),
        ("User", "efc"),
        ("PrivateTmp", "yes"),
        ("PrivateDevices", "yes"),
        ("ProtectSystem", "strict"),
        ("ReadWritePaths", "/run/efc/iceoryx2"),
        ("RestrictAddressFamilies", "AF_UNIX"),
        ("NoNewPrivileges", "yes"),
    ] {
        let got = d.get(&("Service".to_string(), key.to_string()));
        if got.map(|v| v.join(" ")).as_deref() != Some(value) {
            bad.push(format!("10-efc.conf: {key}={got:?}, documented {value}"));
        }
    }
    let wants: Vec<String> = directives(target)
        .get(&("Unit".to_string(), "Wants".to_string()))
        .map(|v| v.join(" "))
        .unwrap_or_default()
        .split_whitespace()
        .map(str::to_string)
        .collect();
    for (name, _) in units {
        if !wants.contains(&format!("{name}.service")) {
            bad.push(format!("efc.target does not want {name}.service"));
        }
    }
    bad
}

/// The directives README documents, read from the shipped files (the ones
/// `efcctl install` writes, byte for byte, as the test above checks). A
/// copy with one directive changed shows the check can fail.
#[test]
fn the_units_carry_the_documented_order_restart_policy_and_watchdogs() {
    let units: Vec<(String, String)> = UNITS
        .iter()
        .map(|u| {
            let t = std::fs::read_to_string(repo(&format!("systemd/{u}.service"))).unwrap();
            (u.to_string(), t)
        })
        .collect();
    let dropin = std::fs::read_to_string(repo("systemd/efc-.service.d/10-efc.conf")).unwrap();
    let target = std::fs::read_to_string(repo("systemd/efc.target")).unwrap();
    let bad = broken_promises(&units, &dropin, &target);
    assert!(bad.is_empty(), "{}", bad.join("\n"));
    // Each mutation is caught.
    let swap = |i: usize, from: &str, to: &str| {
        let mut u = units.clone();
        assert!(u[i].1.contains(from), "{} has no {from}", u[i].0);
        u[i].1 = u[i].1.replace(from, to);
        broken_promises(&u, &dropin, &target)
    };
    assert!(
        !swap(
            1,
            "RestartPreventExitStatus=2",
            "RestartPreventExitStatus=3"
        )
        .is_empty()
    );
    assert!(!swap(1, "StartLimitIntervalSec=300", "StartLimitIntervalSec=60").is_empty());
    assert!(!swap(7, "efc-estimator.service ", "").is_empty());
    assert!(!swap(0, "WatchdogSec=5", "WatchdogSec=30").is_empty());
    assert!(
        !broken_promises(
            &units,
            &dropin.replace("RemoveIPC=no", "RemoveIPC=yes"),
            &target
        )
        .is_empty()
    );
}
