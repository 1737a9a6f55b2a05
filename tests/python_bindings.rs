//! The Python bindings on efc's bus: `examples/python/camera_frames.py`
//! subscribes to `camera/frame` and prints the frames an `efcctl bus send`
//! process publishes; every printed field must be efc's test pattern for
//! that message, the pixels by the CRC-32 of their bytes. Skipped (and
//! passing) where `python3 -c "import iceoryx2"` fails, so machines without
//! the bindings still pass — unless `EFC_REQUIRE_PYTHON=1` (CI: `.ci/run`
//! sets it after installing the bindings), where missing bindings fail the
//! test.

use efc_bus::testdata::{max_len, pattern};
use efc_bus::topics::all_topics;
use efc_bus::{BusParams, Sizing};
use std::collections::BTreeMap;
use std::io::{BufRead, BufReader, Read};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

const SCRIPT: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/examples/python/camera_frames.py"
);
/// Frames efcctl sends.
const SENT: u64 = 20;
/// Frames the script waits for.
const WANTED: usize = 3;
/// Longest wait for each step (the script subscribing, then exiting).
const STEP_TIMEOUT: Duration = Duration::from_secs(30);

/// Why the test cannot run here, if it cannot.
fn bindings_missing() -> Option<String> {
    match Command::new("python3")
        .args(["-c", "import iceoryx2"])
        .stdin(Stdio::null())
        .output()
    {
        Ok(o) if o.status.success() => None,
        Ok(o) => Some(format!(
            "`python3 -c \"import iceoryx2\"` failed ({}): {}",
            o.status,
            String::from_utf8_lossy(&o.stderr)
                .lines()
                .last()
                .unwrap_or("")
        )),
        Err(e) => Some(format!("cannot run python3: {e}")),
    }
}

/// The script's process and the instance's files: the process is killed
/// and reaped, then the prefix's files are removed, however the test ends.
struct Guard {
    child: Option<Child>,
    params: BusParams,
}

impl Drop for Guard {
    fn drop(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
        self.params.remove_files();
    }
}

/// What a frame's line says (or the pattern predicts), field by field.
#[derive(Debug, Clone, Copy)]
struct Frame {
    frame_seq: u64,
    req_seq: u64,
    dm_applied_seq: u64,
    exposure_s: f64,
    width: u32,
    height: u32,
    saturated: u32,
    n_pixels: usize,
    /// CRC-32 (IEEE, zlib's) of the pixels' bytes.
    pixels_crc32: u32,
}

impl PartialEq for Frame {
    /// Field-wise; the random exposure may be a NaN, which only prints as `nan`.
    fn eq(&self, o: &Frame) -> bool {
        let exposure = if self.exposure_s.is_nan() {
            o.exposure_s.is_nan()
        } else {
            self.exposure_s.to_bits() == o.exposure_s.to_bits()
        };
        exposure
            && (
                self.frame_seq,
                self.req_seq,
                self.dm_applied_seq,
                self.width,
                self.height,
                self.saturated,
                self.n_pixels,
                self.pixels_crc32,
            ) == (
                o.frame_seq,
                o.req_seq,
                o.dm_applied_seq,
                o.width,
                o.height,
                o.saturated,
                o.n_pixels,
                o.pixels_crc32,
            )
    }
}

/// efc's test message `k` of camera/frame, as the script should print it.
fn expected(k: u64) -> Frame {
    let t = all_topics()
        .into_iter()
        .find(|t| t.name == "camera/frame")
        .expect("camera/frame is a topic");
    let (h, p) = pattern(&t, k, max_len(t.id, &Sizing::default()));
    assert_eq!(h.len(), 64, "FrameHeader is 64 bytes");
    // Offsets of the `#[repr(C)]` FrameHeader (its layout is frozen by the schema).
    let u64_at = |o: usize| u64::from_le_bytes(h[o..o + 8].try_into().unwrap());
    let u32_at = |o: usize| u32::from_le_bytes(h[o..o + 4].try_into().unwrap());
    Frame {
        frame_seq: u64_at(0),
        req_seq: u64_at(8),
        dm_applied_seq: u64_at(16),
        exposure_s: f64::from_bits(u64_at(40)),
        width: u32_at(48),
        height: u32_at(52),
        saturated: u32_at(56),
        n_pixels: p.len() / t.element_size,
        pixels_crc32: crc32fast::hash(&p),
    }
}

/// One `key=value ...` line of the script.
fn parse(line: &str) -> Frame {
    let kv: BTreeMap<&str, &str> = line
        .split_whitespace()
        .map(|f| {
            f.split_once('=')
                .unwrap_or_else(|| panic!("no key=value: {line:?}"))
        })
        .collect();
    let get = |k: &str| *kv.get(k).unwrap_or_else(|| panic!("no {k} in {line:?}"));
    let int = |k: &str| {
        get(k)
            .parse::<u64>()
            .unwrap_or_else(|e| panic!("{k} in {line:?}: {e}"))
    };
    let small = |k: &str| u32::try_from(int(k)).unwrap_or_else(|e| panic!("{k}: {e}"));
    Frame {
        frame_seq: int("frame_seq"),
        req_seq: int("req_seq"),
        dm_applied_seq: int("dm_applied_seq"),
        // Python prints the float's shortest round-trip repr (or inf/nan).
        exposure_s: get("exposure_s")
            .parse()
            .unwrap_or_else(|e| panic!("exposure_s in {line:?}: {e}")),
        width: small("width"),
        height: small("height"),
        saturated: small("saturated"),
        n_pixels: int("n_pixels") as usize,
        pixels_crc32: u32::from_str_radix(get("pixels_crc32"), 16)
            .unwrap_or_else(|e| panic!("pixels_crc32 in {line:?}: {e}")),
    }
}

/// Reads `r` line by line in a thread: each line is sent on `tx` (if any)
/// and all of them are returned when the stream ends.
pub(crate) fn lines(
    r: impl Read + Send + 'static,
    tx: Option<mpsc::Sender<String>>,
) -> JoinHandle<Vec<String>> {
    std::thread::spawn(move || {
        let mut all = Vec::new();
        for l in BufReader::new(r).lines() {
            let Ok(l) = l else { break };
            if let Some(tx) = &tx {
                let _ = tx.send(l.clone());
            }
            all.push(l);
        }
        all
    })
}

/// Waits up to [`STEP_TIMEOUT`] for a script's stderr line "subscribed to
/// …" (sent on `rx` by [`lines`]): true once it came, false if stderr
/// closed before (panics after the timeout).
pub(crate) fn await_subscribed(rx: &mpsc::Receiver<String>) -> bool {
    let end = Instant::now() + STEP_TIMEOUT;
    loop {
        match rx.recv_timeout(Duration::from_millis(100)) {
            Ok(l) if l.starts_with("subscribed to ") => return true,
            Ok(_) | Err(mpsc::RecvTimeoutError::Timeout) => {}
            Err(mpsc::RecvTimeoutError::Disconnected) => return false,
        }
        assert!(
            Instant::now() < end,
            "the script did not subscribe within {STEP_TIMEOUT:?}"
        );
    }
}

/// Waits up to [`STEP_TIMEOUT`] for `child` to exit (panics after it,
/// saying "the script did not exit within … `after`").
pub(crate) fn wait_exit(child: &mut Child, after: &str) -> std::process::ExitStatus {
    let end = Instant::now() + STEP_TIMEOUT;
    loop {
        if let Some(s) = child.try_wait().expect("wait for the script") {
            return s;
        }
        assert!(
            Instant::now() < end,
            "the script did not exit within {STEP_TIMEOUT:?} {after}"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

#[test]
fn python_subscriber_receives_efc_camera_frames() {
    if let Some(reason) = bindings_missing() {
        // CI installs the bindings and says so: there a skip would hide a
        // broken install.
        assert!(
            std::env::var("EFC_REQUIRE_PYTHON").as_deref() != Ok("1"),
            "EFC_REQUIRE_PYTHON=1 but the Python bindings are missing: {reason}"
        );
        eprintln!("SKIPPED python_bindings: {reason}; install with pip install 'iceoryx2==0.10.*'");
        return;
    }
    let pid = std::process::id();
    let params = BusParams {
        instance: format!("py{pid}"),
        prefix: format!("efcpy{pid}_"),
        root: None,
    };
    // Leftovers of an earlier process with this pid, if any.
    params.remove_files();
    let mut guard = Guard {
        child: None,
        params: params.clone(),
    };

    let mut child = Command::new("python3")
        .arg(SCRIPT)
        .args(["--instance", &params.instance, "--prefix", &params.prefix])
        .args(["--count", &WANTED.to_string(), "--timeout", "60"])
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start the Python script");
    let out = lines(child.stdout.take().unwrap(), None);
    let (tx, rx) = mpsc::channel();
    let err = lines(child.stderr.take().unwrap(), Some(tx));
    guard.child = Some(child);

    // The script says when its subscriber exists: every frame sent from
    // then on reaches it (history 0, so none sent before would).
    if !await_subscribed(&rx) {
        let status = guard.child.as_mut().unwrap().wait().unwrap();
        panic!(
            "the script ended ({status}) before subscribing; stderr:\n{}",
            err.join().unwrap().join("\n")
        );
    }

    let sent = Command::new(env!("CARGO_BIN_EXE_efcctl"))
        .args([
            "bus",
            "--instance",
            &params.instance,
            "--prefix",
            &params.prefix,
        ])
        .args([
            "send",
            "--topic",
            "camera/frame",
            "--count",
            &SENT.to_string(),
        ])
        .args(["--interval-ms", "50"])
        .output()
        .expect("run efcctl bus send");
    assert!(
        sent.status.success(),
        "efcctl bus send failed: {}",
        String::from_utf8_lossy(&sent.stderr)
    );

    // The script exits by itself once it has its frames.
    let status = wait_exit(guard.child.as_mut().unwrap(), "of the last frame");
    guard.child = None;
    let stdout = out.join().unwrap();
    let stderr = err.join().unwrap().join("\n");
    assert!(
        status.success(),
        "the script failed ({status}); stdout:\n{}\nstderr:\n{stderr}",
        stdout.join("\n")
    );

    let got: Vec<Frame> = stdout.iter().map(|l| parse(l)).collect();
    assert_eq!(got.len(), WANTED, "frames printed: {stdout:#?}");
    let want: Vec<Frame> = (0..SENT).map(expected).collect();
    // A contiguous run of the messages sent (ordinarily the first ones).
    let start = want
        .iter()
        .position(|w| w.frame_seq == got[0].frame_seq)
        .unwrap_or_else(|| panic!("frame_seq {} is no test message", got[0].frame_seq));
    assert!(
        start + WANTED <= want.len(),
        "the run starting at message {start} is longer than what was sent"
    );
    for (i, g) in got.iter().enumerate() {
        assert_eq!(
            *g,
            want[start + i],
            "frame {i} (test message {}): {}",
            start + i,
            stdout[i]
        );
    }
    eprintln!(
        "the script received test messages {start}..{}",
        start + WANTED
    );
}
