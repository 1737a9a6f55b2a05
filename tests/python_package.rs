//! The Python package (`python/`, `import efc`) against the Rust side:
//! - its shipped schema is exactly what `efcctl bus schema --json` prints
//!   (no Python needed: a schema change that forgets the package fails here);
//! - `efc.Bus` receives `efcctl bus send`'s test messages on every topic,
//!   each header field by name equal to the pattern's bytes at the field's
//!   Rust offset, and the payloads by length and CRC-32;
//! - `efc.read_recording` reads tests/data/replay/run.efcrec record for
//!   record as efc_bus::recording does, and stops at the same byte offset,
//!   with the same good records, on a corrupted and a truncated copy, on
//!   every cut of the first ~700 bytes and on 300 flipped bits;
//! - `efc-rec truth` pairs each iteration's true and measured SMF NI of a
//!   recording made here with known values;
//! - a short real run (`efcctl demo`) reads back: `efc-rec truth`'s
//!   measured NI is `iterations.csv`'s, and near the true one;
//! - `latest` gives the newest message (`efcctl bus heartbeat`'s status);
//! - the README's "From Python" recording example runs, and its live-camera
//!   example shows live frames headless (matplotlib's Agg);
//! - `efc.to_fits` writes a topic as efc_io reads it, equal to the Rust
//!   recording reader's payloads and headers.
//!
//! The package is run from the tree (`PYTHONPATH=python/src`). Tests that
//! need Python skip, saying so, where `import numpy, iceoryx2` fails,
//! unless `EFC_REQUIRE_PYTHON=1` (CI: `.ci/run` installs the package).

use crate::common::TestBus;
use crate::python_bindings::{await_subscribed, lines, wait_exit};
use efc_bus::describe::{self, TypeLayout};
use efc_bus::recording::{self, RecordingHeader, TopicInfo};
use efc_bus::schema::*;
use efc_bus::testdata::{max_len, pattern};
use efc_bus::topics::{TopicDesc, all_topics};
use efc_bus::{BusParams, Sizing};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::mpsc;

const ROOT: &str = env!("CARGO_MANIFEST_DIR");
const EFCCTL: &str = env!("CARGO_BIN_EXE_efcctl");
/// Messages `efcctl bus send` sends per topic.
const SENT: u64 = 8;
/// Messages the script waits for per topic.
const WANTED: usize = 3;

fn src() -> PathBuf {
    Path::new(ROOT).join("python/src")
}

/// `python3` with the tree's package first on the path.
fn python() -> Command {
    let mut c = Command::new("python3");
    c.env("PYTHONPATH", src()).stdin(Stdio::null());
    c
}

/// Why Python tests cannot run here (None: they can); panics instead when
/// `EFC_REQUIRE_PYTHON=1`.
fn skip() -> Option<String> {
    crate::common::python_missing(python(), "numpy, iceoryx2, efc")
}

/// Runs python with `args`; its stdout (it must succeed).
fn run_python(args: &[&str], cwd: Option<&Path>) -> String {
    let mut c = python();
    c.args(args);
    if let Some(d) = cwd {
        c.current_dir(d);
    }
    let o = c.output().expect("run python3");
    assert!(
        o.status.success(),
        "python3 {args:?} failed ({}):\n{}",
        o.status,
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8(o.stdout).expect("UTF-8 output")
}

/// A new directory of this test, removed however the test ends.
fn temp_dir(tag: &str) -> (PathBuf, crate::common::Cleanup) {
    let dir = std::env::temp_dir().join(format!("efc-{tag}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("make a temporary directory");
    let clean = crate::common::Cleanup {
        args: vec![],
        files: vec![dir.clone()],
        stopped: vec![],
    };
    (dir, clean)
}

#[test]
fn the_package_schema_is_what_efcctl_prints() {
    let o = Command::new(EFCCTL)
        .args(["bus", "schema", "--json"])
        .output()
        .expect("run efcctl");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let shipped = std::fs::read(src().join("efc/schema.json")).expect("python/src/efc/schema.json");
    assert!(
        o.stdout == shipped,
        "python/src/efc/schema.json differs from `efcctl bus schema --json`: regenerate it with \
         `efcctl bus schema --json > python/src/efc/schema.json`"
    );
    // And it is the description of the default bus and sizing.
    assert_eq!(
        String::from_utf8_lossy(&shipped),
        describe::describe_json(&BusParams::default(), &Sizing::default())
    );
}

/// The value of every element of field `f` in `bytes`, as the script
/// prints it (floats as their bits).
fn field_values(bytes: &[u8], f: &describe::FieldLayout) -> Vec<i128> {
    let elem = f.size / f.count;
    (0..f.count)
        .map(|i| {
            let b = &bytes[f.offset + i * elem..f.offset + (i + 1) * elem];
            match f.element {
                "i32" => i128::from(i32::from_le_bytes(b.try_into().unwrap())),
                _ => {
                    let mut a = [0u8; 16];
                    a[..elem].copy_from_slice(b);
                    i128::from_le_bytes(a)
                }
            }
        })
        .collect()
}

/// One message of the script, or the pattern: fields by name, length, CRC.
type Seen = (Vec<(String, Vec<i128>)>, u64, u32);

fn expected(t: &TopicDesc, layout: &TypeLayout, k: u64) -> Seen {
    let (h, p) = pattern(t, k, max_len(t.id, &Sizing::default()));
    let fields = layout
        .fields
        .iter()
        .map(|f| (f.name.to_string(), field_values(&h, f)))
        .collect();
    let n = p.len().checked_div(t.element_size).unwrap_or(0);
    (fields, n as u64, crc32fast::hash(&p))
}

fn seen(v: &serde_json::Value, layout: &TypeLayout) -> Seen {
    let fields = layout
        .fields
        .iter()
        .map(|f| {
            let vals = v["fields"][f.name]
                .as_array()
                .unwrap_or_else(|| panic!("no field {} in {v}", f.name))
                .iter()
                .map(|x| {
                    x.as_u64()
                        .map(i128::from)
                        .or(x.as_i64().map(i128::from))
                        .unwrap_or_else(|| panic!("{x} is no integer"))
                })
                .collect();
            (f.name.to_string(), vals)
        })
        .collect();
    let n = v["n"].as_u64().expect("n");
    let crc = v["crc"].as_u64().expect("crc") as u32;
    (fields, n, crc)
}

#[test]
fn the_package_receives_every_topic_live() {
    if skip().is_some() {
        return;
    }
    let tb = TestBus::new("pylive");
    let p = &tb.params;
    let script = Subscribed::start(
        python()
            .arg(Path::new(ROOT).join("python/tests/live_topics.py"))
            .args(["--instance", &p.instance, "--prefix", &p.prefix])
            .args(["--count", &WANTED.to_string(), "--timeout", "60"]),
        "the script",
    );
    let sent = Command::new(EFCCTL)
        .arg("bus")
        .args(tb.args())
        .args(["send", "--count", &SENT.to_string(), "--interval-ms", "20"])
        .output()
        .expect("run efcctl bus send");
    assert!(
        sent.status.success(),
        "{}",
        String::from_utf8_lossy(&sent.stderr)
    );
    let lines = script.finish("of the last message");

    let layouts = describe::types();
    let mut got = std::collections::BTreeMap::<String, Vec<u64>>::new();
    for l in &lines {
        let v: serde_json::Value = serde_json::from_str(l).expect("a JSON line");
        let name = v["topic"].as_str().expect("topic");
        let t = all_topics()
            .into_iter()
            .find(|t| t.name == name)
            .unwrap_or_else(|| panic!("unknown topic {name}"));
        let layout = layouts.iter().find(|x| x.name == t.type_name).unwrap();
        let s = seen(&v, layout);
        let k = (0..SENT)
            .find(|&k| expected(&t, layout, k) == s)
            .unwrap_or_else(|| panic!("{name}: no test message is {l}"));
        got.entry(name.to_string()).or_default().push(k);
    }
    for t in all_topics() {
        let ks = got.get(t.name).cloned().unwrap_or_default();
        assert!(ks.len() >= WANTED, "{}: {} messages", t.name, ks.len());
        assert!(
            ks.windows(2).all(|w| w[1] == w[0] + 1),
            "{}: consecutive messages {ks:?}",
            t.name
        );
    }
}

fn common_proc(c: &mut Command) -> crate::common::Proc {
    crate::common::Proc(c.spawn().expect("start python3"))
}

/// A Python script (`what` in messages) started with its output piped,
/// once it said on stderr that it subscribed ([`await_subscribed`]); the
/// process is killed if the test fails before [`Subscribed::finish`].
struct Subscribed {
    what: &'static str,
    child: crate::common::Proc,
    out: std::thread::JoinHandle<Vec<String>>,
    err: std::thread::JoinHandle<Vec<String>>,
}

impl Subscribed {
    /// Starts `c` and waits for its subscription (panics, with its
    /// stderr, if it ended before).
    fn start(c: &mut Command, what: &'static str) -> Subscribed {
        let mut child = common_proc(c.stdout(Stdio::piped()).stderr(Stdio::piped()));
        let out = lines(child.0.stdout.take().expect("stdout"), None);
        let (tx, rx) = mpsc::channel();
        let err = lines(child.0.stderr.take().expect("stderr"), Some(tx));
        if !await_subscribed(&rx) {
            let _ = child.0.wait();
            panic!(
                "{what} ended before subscribing:\n{}",
                err.join().unwrap().join("\n")
            );
        }
        Subscribed {
            what,
            child,
            out,
            err,
        }
    }

    /// Waits for it to exit by itself (`after` what, in the timeout's
    /// message) and returns its stdout's lines; panics, with its stderr,
    /// if it failed.
    fn finish(mut self, after: &str) -> Vec<String> {
        let status = wait_exit(&mut self.child.0, after);
        let lines = self.out.join().unwrap();
        assert!(
            status.success(),
            "{} failed ({status}):\n{}",
            self.what,
            self.err.join().unwrap().join("\n")
        );
        lines
    }
}

/// What the script prints for `path`, computed by efc_bus::recording.
fn rust_dump(path: &Path) -> String {
    let r = recording::open_file(path).expect("the header reads");
    let names: std::collections::HashMap<u16, String> = r
        .header()
        .topics
        .iter()
        .map(|t| (t.id, t.name.clone()))
        .collect();
    let sizes: std::collections::HashMap<u16, u32> = r
        .header()
        .topics
        .iter()
        .map(|t| (t.id, t.element_size))
        .collect();
    let (records, error) = r.read_all();
    let mut s = String::new();
    for x in &records {
        let el = sizes[&x.topic] as usize;
        s += &format!(
            "{} {} {} {} {} {} {}\n",
            names[&x.topic],
            x.seq,
            x.t_ns,
            x.offset,
            crc32fast::hash(&x.header),
            crc32fast::hash(&x.payload),
            x.payload.len().checked_div(el).unwrap_or(0)
        );
    }
    match error {
        None => s += &format!("end {}\n", records.len()),
        Some(e) => s += &format!("error {} {}\n", records.len(), e.offset()),
    }
    s
}

#[test]
fn the_package_reads_recordings_as_the_rust_reader() {
    if skip().is_some() {
        return;
    }
    let data = Path::new(ROOT).join("tests/data/replay/run.efcrec");
    let dump = Path::new(ROOT).join("python/tests/dump_recording.py");
    let py = |p: &Path| run_python(&[dump.to_str().unwrap(), p.to_str().unwrap()], None);
    let whole = rust_dump(&data);
    assert!(whole.ends_with("end 80\n"), "{whole}");
    assert_eq!(py(&data), whole);

    // A flipped byte in record 40, and the file cut inside record 60.
    let bytes = std::fs::read(&data).unwrap();
    let offsets: Vec<u64> = recording::open_file(&data)
        .unwrap()
        .read_all()
        .0
        .iter()
        .map(|r| r.offset)
        .collect();
    let (dir, _clean) = temp_dir("pyrec");
    let mut flipped = bytes.clone();
    flipped[offsets[40] as usize + 40] ^= 0x10;
    let cut = &bytes[..offsets[60] as usize + 50];
    for (name, b, at) in [
        ("flipped.efcrec", &flipped[..], 40),
        ("cut.efcrec", cut, 60),
    ] {
        let p = dir.join(name);
        std::fs::write(&p, b).unwrap();
        let rust = rust_dump(&p);
        assert!(
            rust.ends_with(&format!("error {at} {}\n", offsets[at])),
            "{name}: {}",
            rust.lines().last().unwrap_or("")
        );
        assert_eq!(py(&p), rust, "{name}");
        // The command line names the offset.
        let o = python()
            .args(["-m", "efc.cli", "truth", p.to_str().unwrap()])
            .output()
            .unwrap();
        assert_eq!(o.status.code(), Some(1), "{name}");
        let msg = String::from_utf8_lossy(&o.stderr);
        assert!(
            msg.contains(&format!("at byte {}", offsets[at])),
            "{name}: {msg}"
        );
    }

    // `efc-rec summary`: every topic of the table with the Rust counts.
    let summary = run_python(&["-m", "efc.cli", "summary", data.to_str().unwrap()], None);
    let (records, _) = recording::open_file(&data).unwrap().read_all();
    let header = recording::open_file(&data).unwrap().header().clone();
    for t in &header.topics {
        let n = records.iter().filter(|r| r.topic == t.id).count();
        let line = summary
            .lines()
            .find(|l| l.split_whitespace().next() == Some(&t.name))
            .unwrap_or_else(|| panic!("no line of {} in\n{summary}", t.name));
        let cols: Vec<&str> = line.split_whitespace().collect();
        assert_eq!(cols[2], n.to_string(), "{line}");
    }
    assert!(summary.contains("80 records in 30 topics"), "{summary}");
}

fn desc(name: &str) -> TopicDesc {
    all_topics().into_iter().find(|t| t.name == name).unwrap()
}

fn info(t: &TopicDesc) -> TopicInfo {
    TopicInfo {
        id: t.id,
        name: t.name.into(),
        type_name: t.type_name.into(),
        header_size: t.header_size as u32,
        element_size: t.element_size as u32,
    }
}

#[test]
fn efc_rec_truth_pairs_the_true_and_measured_ni() {
    if skip().is_some() {
        return;
    }
    let (req, rd, st, ls) = (
        desc("measure/request"),
        desc("photodiode/reading"),
        desc("sim/state"),
        desc("loop/status"),
    );
    let header = RecordingHeader {
        schema_version: SCHEMA_VERSION,
        start_unix_ns: 1_700_000_000_000_000_000,
        instance: "truth".into(),
        topics: vec![info(&req), info(&rd), info(&st), info(&ls)],
    };
    let (dir, _clean) = temp_dir("pytruth");
    let path = dir.join("truth.efcrec");
    let mut w = recording::create_file(&path, &header).unwrap();
    let f64s = |v: &[f64]| bytemuck::cast_slice::<f64, u8>(v).to_vec();
    // Iteration k: an unprobed request 10k (and a probe 10k+1) of DM state
    // 100 + k, true NI 1e-6 / 2^k, measured 1.5 × that. Iteration 2 is
    // retried: its second unprobed request (10k+2, state 300) counts.
    let truth = |k: u64| 1e-6 / f64::powi(2.0, k as i32);
    let mut t = 0;
    let state = |w: &mut recording::RecordingWriter<_>, das: u64, ni: f64, t: &mut u64| {
        let h = SimStateHeader {
            dm_applied_seq: das,
            n_fibers: 1,
            ..Default::default()
        };
        *t += 1000;
        w.write(st.id, *t, bytemuck::bytes_of(&h), &f64s(&[ni]))
            .unwrap();
        // The image of the state (width > 0) is not the fiber's truth.
        let img = SimStateHeader {
            width: 2,
            height: 1,
            ..h
        };
        *t += 1000;
        w.write(
            st.id,
            *t,
            bytemuck::bytes_of(&img),
            &f64s(&[0.5, 0.25, 0.125]),
        )
        .unwrap();
    };
    for k in 0..3u64 {
        state(&mut w, 100 + k, truth(k), &mut t);
        let attempts: &[(u64, u64)] = if k == 2 {
            &[(10 * k, 100 + k), (10 * k + 2, 300)]
        } else {
            &[(10 * k, 100 + k)]
        };
        for &(rs, das) in attempts {
            if das == 300 {
                state(&mut w, 300, 7e-9, &mut t);
            }
            for (rs, role) in [(rs, 0), (rs + 1, 1)] {
                let r = MeasureRequest {
                    req_seq: rs,
                    iteration: k,
                    role,
                    ..Default::default()
                };
                t += 1000;
                w.write(req.id, t, bytemuck::bytes_of(&r), &[]).unwrap();
                let reading = PhotodiodeReading {
                    req_seq: rs,
                    dm_applied_seq: if role == 0 { das } else { 999 },
                    mean: 123.0,
                    ..Default::default()
                };
                t += 1000;
                w.write(rd.id, t, bytemuck::bytes_of(&reading), &[])
                    .unwrap();
            }
        }
        let s = LoopStatus {
            iteration: k,
            ni_smf: 1.5 * if k == 2 { 7e-9 } else { truth(k) },
            ..Default::default()
        };
        t += 1000;
        w.write(ls.id, t, bytemuck::bytes_of(&s), &[]).unwrap();
    }
    w.flush().unwrap();
    drop(w);

    let out = run_python(&["-m", "efc.cli", "truth", path.to_str().unwrap()], None);
    let rows: Vec<Vec<&str>> = out
        .lines()
        .skip(1)
        .map(|l| l.split_whitespace().collect())
        .collect();
    assert_eq!(rows.len(), 3, "{out}");
    for (k, r) in rows.iter().enumerate() {
        let want = if k == 2 { 7e-9 } else { truth(k as u64) };
        let num = |i: usize| r[i].parse::<f64>().unwrap_or_else(|e| panic!("{out}: {e}"));
        assert_eq!(r[0], k.to_string(), "{out}");
        // Printed to 5 significant digits.
        assert!((num(1) / want - 1.0).abs() < 1e-4, "true NI of {k}: {out}");
        assert!(
            (num(2) / (1.5 * want) - 1.0).abs() < 1e-4,
            "measured NI of {k}: {out}"
        );
        assert!((num(3) - 1.5).abs() < 1e-3, "ratio of {k}: {out}");
    }
    assert_eq!(
        rows[2][4], "22",
        "the retried iteration's last request: {out}"
    );
}

/// The README's first ```python block after "From Python".
fn readme_example() -> String {
    let readme = std::fs::read_to_string(Path::new(ROOT).join("README.md")).unwrap();
    let section = readme
        .split("\n## From Python")
        .nth(1)
        .expect("README has a \"## From Python\" section");
    let block = section
        .split("```python\n")
        .nth(1)
        .expect("a python block in the section");
    block.split("```").next().unwrap().to_string()
}

#[test]
fn the_readme_recording_example_runs() {
    if skip().is_some() {
        return;
    }
    let code = readme_example();
    assert!(
        code.contains("read_recording(\"run/bus.efcrec\")"),
        "{code}"
    );
    let (dir, _clean) = temp_dir("pyreadme");
    std::fs::create_dir_all(dir.join("run")).unwrap();
    std::fs::copy(
        Path::new(ROOT).join("tests/data/replay/run.efcrec"),
        dir.join("run/bus.efcrec"),
    )
    .unwrap();
    let out = run_python(&["-c", &code], Some(&dir));
    // The recorded run's loop/status: 5 reports of iterations 0..=3.
    assert!(
        out.contains("(19, 144)"),
        "the DM states × actuators: {out}"
    );
    assert!(!out.trim().is_empty());
}

/// A short real run (`efcctl demo`, N = 64, 3 iterations) read back by
/// `efc-rec truth`: the measured column is the run's `iterations.csv`, and
/// at iteration 0 (NI ~5e-4, the photodiode's noise ~2e-8) the measured
/// NI is the plant's true one within 5 %, later within a factor 1.25;
/// `efc-rec fits` of its `camera/frame` is its `frames.fits` exactly.
#[test]
fn a_short_run_reads_back_through_the_package() {
    if skip().is_some() {
        return;
    }
    let tb = TestBus::new("pyrun");
    let (out, _clean) = crate::common::short_demo(&tb, "pyrun", 3);
    let (measured, _) = crate::common::ni_columns(&out);
    let rec = out.join("bus.efcrec");
    let table = run_python(&["-m", "efc.cli", "truth", rec.to_str().unwrap()], None);
    let rows: Vec<Vec<f64>> = table
        .lines()
        .skip(1)
        .map(|l| {
            l.split_whitespace()
                .take(4)
                .map(|x| x.parse().unwrap_or(f64::NAN))
                .collect()
        })
        .collect();
    assert_eq!(rows.len(), measured.len(), "{table}");
    // `efc-rec fits` (efc.to_fits) of the frames is the run's frames.fits
    // (efc-runs' own writer), pixel for pixel, if astropy is here.
    if crate::common::python_missing(python(), "astropy").is_none() {
        let fits = out.join("py_frames.fits");
        let args = [
            "-m",
            "efc.cli",
            "fits",
            rec.to_str().unwrap(),
            "camera/frame",
        ];
        run_python(&[&args[..], &[fits.to_str().unwrap()]].concat(), None);
        let py = efc_io::fits_hdus::read_hdus(&fits).unwrap();
        let rust = efc_io::fits_hdus::read_hdus(&out.join("frames.fits")).unwrap();
        let image = |h: &efc_io::fits_hdus::ReadHdu| match &h.data {
            efc_io::fits_hdus::HduData::Image(c, _) => c.clone(),
            d => panic!("{d:?}"),
        };
        assert_eq!(image(&py[0]), image(&rust[0]));
        assert_eq!(image(&py[0]).axes[2], 2); // iteration 0's and the last's
    }
    for (i, r) in rows.iter().enumerate() {
        assert_eq!(r[0], i as f64, "{table}");
        assert!(
            (r[2] / measured[i] - 1.0).abs() < 1e-4,
            "iteration {i}: measured {} in iterations.csv\n{table}",
            measured[i]
        );
        let tol = if i == 0 { 0.05 } else { 0.25 };
        assert!(
            (r[2] / r[1] - 1.0).abs() < tol,
            "iteration {i}: measured/true beyond {tol}\n{table}"
        );
    }
}

/// `Subscription.latest` drops what is buffered but the newest message, and
/// `receive` goes on from it: against `efcctl bus heartbeat`'s
/// `loop/status` (seq 0, 1, 2, … every 5 ms), the message after the latest
/// is the latest's seq + 1, and `Bus.latest` on a new subscriber gives the
/// current status (history 1); a schema of another version is refused
/// with `efc.SchemaMismatch`.
#[test]
fn latest_is_the_newest_message_and_receive_goes_on_from_it() {
    if skip().is_some() {
        return;
    }
    let tb = TestBus::new("pylatest");
    let _beat = crate::common::Proc(
        Command::new(EFCCTL)
            .arg("bus")
            .args(tb.args())
            .args(["heartbeat", "--name", "beat", "--period-ms", "5"])
            .args(["--count", "20000"])
            .stdout(Stdio::null())
            .spawn()
            .expect("start efcctl bus heartbeat"),
    );
    let code = format!(
        r#"
import time, efc
bus = efc.Bus({:?}, {:?})
s = bus.subscribe("loop/status")
first = s.receive(timeout=30)
time.sleep(0.1)
newest = s.latest(timeout=30)
after = s.receive(timeout=30)
current = bus.latest("loop/status", timeout=30)
print(first.header.seq, newest.header.seq, after.header.seq, current.header.seq, current.data)
# A build of another schema version cannot join the service.
j = dict(bus.schema.json, schema_version=99)
try:
    efc.Bus({:?}, {:?}, schema=efc.Schema(j), name="py-v99").subscribe("loop/status")
    print("opened")
except efc.SchemaMismatch as e:
    print("refused:", e)
"#,
        tb.params.instance, tb.params.prefix, tb.params.instance, tb.params.prefix
    );
    let out = run_python(&["-c", &code], None);
    let v: Vec<&str> = out.split_whitespace().collect();
    let seq = |i: usize| v[i].parse::<u64>().unwrap_or_else(|e| panic!("{out}: {e}"));
    assert!(seq(1) > seq(0), "{out}");
    assert_eq!(
        seq(2),
        seq(1) + 1,
        "receive goes on after the latest: {out}"
    );
    assert!(
        seq(3) >= seq(2),
        "a new subscriber's latest is current: {out}"
    );
    assert_eq!(v[4], "None", "loop/status has no payload: {out}");
    let refused = out.lines().nth(1).unwrap_or("");
    assert!(
        refused.starts_with(&format!(
            "refused: schema mismatch on efc/{}/loop/status: this package speaks efc bus schema v99",
            tb.params.instance
        )) && refused.contains("IncompatibleAttributes"),
        "{out}"
    );
}

/// What efc_bus::recording makes of `bytes`, as `read_outcomes.py` prints it.
fn rust_outcome(bytes: &[u8]) -> String {
    match recording::RecordingReader::new(bytes) {
        Err(e) => format!("header-error {}", e.offset()),
        Ok(r) => match r.read_all() {
            (records, None) => format!("end {}", records.len()),
            (records, Some(e)) => format!("error {} {}", records.len(), e.offset()),
        },
    }
}

/// Every cut of the file header and the first records, and a flipped bit
/// at 300 places spread over the file: the package stops where the Rust
/// reader stops, with as many good records (or refuses the same header
/// byte).
#[test]
fn corrupt_recordings_fail_at_the_rust_readers_offset() {
    if skip().is_some() {
        return;
    }
    let bytes = std::fs::read(Path::new(ROOT).join("tests/data/replay/run.efcrec")).unwrap();
    let (records, _) = recording::RecordingReader::new(&bytes[..])
        .unwrap()
        .read_all();
    let first = records[0].offset as usize;
    let mut cases: Vec<Vec<u8>> = (0..first + 600).map(|n| bytes[..n].to_vec()).collect();
    let mut x: u64 = 0x9E37_79B9_7F4A_7C15;
    for i in 0..300 {
        // A position in the header for the first 100, anywhere after.
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        let span = if i < 100 { first } else { bytes.len() };
        let at = (x % span as u64) as usize;
        let mut b = bytes.clone();
        b[at] ^= 1 << (x % 8);
        cases.push(b);
    }
    let (dir, _clean) = temp_dir("pycorrupt");
    let paths: Vec<String> = cases
        .iter()
        .enumerate()
        .map(|(i, b)| {
            let p = dir.join(format!("{i}.efcrec"));
            std::fs::write(&p, b).unwrap();
            p.display().to_string()
        })
        .collect();
    let script = Path::new(ROOT).join("python/tests/read_outcomes.py");
    let mut args = vec![script.to_str().unwrap()];
    args.extend(paths.iter().map(String::as_str));
    let out = run_python(&args, None);
    let got: Vec<&str> = out.lines().collect();
    assert_eq!(got.len(), cases.len());
    let mut kinds = std::collections::BTreeSet::new();
    for (i, (b, g)) in cases.iter().zip(&got).enumerate() {
        let want = rust_outcome(b);
        assert_eq!(*g, want, "case {i} ({} bytes)", b.len());
        kinds.insert(want.split(' ').next().unwrap_or("").to_string());
    }
    assert_eq!(
        kinds.len(),
        3,
        "header errors, record errors, clean ends: {kinds:?}"
    );
}

/// The physical value of an unsigned 64-bit column astropy writes as `K`
/// with `TZERO = 2^63` (the raw value + 2^63).
fn unsigned(raw: i64) -> u64 {
    (raw as u64).wrapping_add(1 << 63)
}

/// Runs `python/tests/to_fits_topics.py` on recording `rec` for `topics`
/// into `dir`; the HDUs of each file, read by efc_io.
fn to_fits(rec: &Path, dir: &Path, topics: &[&str]) -> Vec<Vec<efc_io::fits_hdus::ReadHdu>> {
    let script = Path::new(ROOT).join("python/tests/to_fits_topics.py");
    let mut args = vec![
        script.to_str().unwrap(),
        rec.to_str().unwrap(),
        dir.to_str().unwrap(),
    ];
    args.extend(topics);
    run_python(&args, None);
    topics
        .iter()
        .map(|t| {
            let file = dir.join(format!("{}.fits", t.replace('/', "_")));
            efc_io::fits_hdus::read_hdus(&file).unwrap()
        })
        .collect()
}

/// `efc.to_fits` of `dm/applied` (tests/data/replay/run.efcrec, 19 states
/// of 12 × 12 actuators) read back by efc_io's own FITS reader: the cube
/// (19 × 12 × 12, `BUNIT = 'm'`) is the Rust recording reader's payloads
/// bit for bit, the `HEADERS` table's `applied_seq` its headers'; without
/// astropy the call raises ImportError naming the extra.
#[test]
fn to_fits_writes_a_topic_as_the_rust_reader_reads_it() {
    if skip().is_some() || crate::common::python_missing(python(), "astropy").is_some() {
        return;
    }
    let data = Path::new(ROOT).join("tests/data/replay/run.efcrec");
    let (dir, _clean) = temp_dir("pytofits");
    let files = to_fits(&data, &dir, &["dm/applied"]);
    let hdus = &files[0];
    let (records, _) = recording::open_file(&data).unwrap().read_all();
    let states: Vec<&recording::Record> = records
        .iter()
        .filter(|r| r.topic == <efc_bus::topics::DmApplied as efc_bus::Topic>::ID)
        .collect();
    assert_eq!(states.len(), 19);
    let efc_io::fits_hdus::HduData::Image(cube, _) = &hdus[0].data else {
        panic!("no image: {:?}", hdus[0].cards)
    };
    assert_eq!(cube.axes, [12, 12, 19]);
    let heights: Vec<f64> = states
        .iter()
        .flat_map(|r| r.payload.chunks_exact(8))
        .map(|b| f64::from_le_bytes(b.try_into().unwrap()))
        .collect();
    assert_eq!(cube.data, heights);
    let s = |v: &str| efc_io::fits::CardValue::Str(v.into());
    assert_eq!(hdus[0].card("BUNIT"), Some(&s("m")));
    assert_eq!(hdus[0].card("TOPIC"), Some(&s("dm/applied")));
    let col = hdus[1]
        .column("applied_seq")
        .expect("an applied_seq column");
    let efc_io::fits_hdus::ColumnData::I64(raw) = &col.data else {
        panic!("{col:?}")
    };
    let seqs: Vec<u64> = states
        .iter()
        .map(|r| bytemuck::pod_read_unaligned::<DmAppliedHeader>(&r.header).applied_seq)
        .collect();
    assert_eq!(raw.iter().map(|&v| unsigned(v)).collect::<Vec<_>>(), seqs);
    // Without astropy: an ImportError that says what to install.
    let blocked = dir.join("noastropy");
    std::fs::create_dir_all(blocked.join("astropy")).unwrap();
    std::fs::write(
        blocked.join("astropy/__init__.py"),
        "raise ImportError('blocked')\n",
    )
    .unwrap();
    let code = format!(
        "import efc\nrec = efc.read_recording({:?})\ntry:\n    efc.to_fits(rec['dm/applied'], 'x.fits')\nexcept ImportError as e:\n    print(e)\n",
        data.display().to_string()
    );
    let o = Command::new("python3")
        .env(
            "PYTHONPATH",
            format!("{}:{}", blocked.display(), src().display()),
        )
        .args(["-c", &code])
        .current_dir(&dir)
        .output()
        .unwrap();
    let msg = String::from_utf8_lossy(&o.stdout);
    assert!(
        msg.contains("python[fits]") && msg.contains("astropy>=6"),
        "{msg}"
    );
}

/// The README's `n`-th ```python block of the section "From Python".
fn readme_block(n: usize) -> String {
    let readme = std::fs::read_to_string(Path::new(ROOT).join("README.md")).unwrap();
    let section = readme
        .split("\n## From Python")
        .nth(1)
        .expect("the section");
    let section = section.split("\n## ").next().unwrap_or(section);
    let block = section
        .split("```python\n")
        .nth(n)
        .unwrap_or_else(|| panic!("no python block {n} in the section"));
    block.split("```").next().unwrap().to_string()
}

/// Frames of the live test: 16 × 16, frame k's pixel i = 1000 k + i [ADU].
const LIVE_FRAMES: u64 = 30;

/// The README's live-camera example (its second python block, unchanged)
/// runs headless (matplotlib's Agg) on live `camera/frame` traffic: a
/// recording of 30 frames 100 ms apart replayed into the test's bus
/// (`efcctl replay`); `python/tests/readme_live.py` points `efc.Bus` at that
/// bus and closes the figure after 4 different frames. Each frame shown is
/// one sent (its image's sum that of its pixels), in the order sent.
/// Skipped, saying so, without matplotlib (unless `EFC_REQUIRE_PYTHON=1`).
#[test]
fn the_readme_live_camera_example_shows_live_frames() {
    if skip().is_some() || crate::common::python_missing(python(), "matplotlib").is_some() {
        return;
    }
    let code = readme_block(2);
    assert!(code.contains("subscribe(\"camera/frame\")"), "{code}");
    let (dir, _clean) = temp_dir("pyreadmelive");
    let example = dir.join("example.py");
    std::fs::write(&example, &code).unwrap();
    let fr = desc("camera/frame");
    let header = RecordingHeader {
        schema_version: SCHEMA_VERSION,
        start_unix_ns: 1_700_000_000_000_000_000,
        instance: "live".into(),
        topics: vec![info(&fr)],
    };
    let rec = dir.join("frames.efcrec");
    let mut w = recording::create_file(&rec, &header).unwrap();
    let pixels = |k: u64| -> Vec<f32> { (0..256).map(|i| (1000 * k + i) as f32).collect() };
    for k in 0..LIVE_FRAMES {
        let h = FrameHeader {
            frame_seq: k,
            width: 16,
            height: 16,
            exposure_s: 0.01,
            ..Default::default()
        };
        let px = pixels(k);
        w.write(
            fr.id,
            k * 100_000_000,
            bytemuck::bytes_of(&h),
            bytemuck::cast_slice(&px),
        )
        .unwrap();
    }
    w.into_inner().unwrap();
    let tb = TestBus::new("pyreadmelive");
    let p = &tb.params;
    let script = Path::new(ROOT).join("python/tests/readme_live.py");
    let shown = Subscribed::start(
        python().env("MPLBACKEND", "Agg").arg(&script).args([
            example.to_str().unwrap(),
            &p.instance,
            &p.prefix,
            "4",
        ]),
        "the example",
    );
    let replay = Command::new(EFCCTL)
        .arg("replay")
        .arg(&rec)
        .args(tb.args())
        .output()
        .expect("run efcctl replay");
    assert!(
        replay.status.success(),
        "{}",
        String::from_utf8_lossy(&replay.stderr)
    );
    let shown = shown.finish("after the replay");
    let seqs: Vec<u64> = shown
        .iter()
        .filter_map(|l| {
            let mut f = l.strip_prefix("shown ")?.split_whitespace();
            let seq: u64 = f.next()?.parse().ok()?;
            let sum: f64 = f.next()?.parse().ok()?;
            let expected: f64 = pixels(seq).iter().map(|&v| f64::from(v)).sum();
            assert_eq!(sum, expected, "frame {seq}: {l}");
            Some(seq)
        })
        .collect();
    assert_eq!(seqs.len(), 4, "{shown:?}");
    assert!(seqs.windows(2).all(|w| w[0] < w[1]), "{seqs:?}");
    assert!(seqs.iter().all(|&s| s < LIVE_FRAMES), "{seqs:?}");
}
