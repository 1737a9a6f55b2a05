//! The device daemons on the simulated bench, as separate processes:
//! efc-plant, efc-dm, efc-camera and efc-photodiode. A DM poke shows its
//! satellite speckles where the DM's spatial frequency puts them and changes
//! the photodiode reading as the truth model predicts (within the noise); a
//! reading never mixes two DM states; the DM writer goes to its safe state
//! on SIGTERM and when the daemon that commands it dies.

use crate::common::*;
use efc_bus::schema::*;
use efc_bus::topics::{DmApplied, DmProbe, DmUser, Frame, Measure, PdReading};
use efc_bus::{Bus, Monitor};
use efc_hw::detectors::PhotodiodeModel;
use efc_hw::plant::Plant;
use std::path::PathBuf;
use std::time::{Duration, Instant};

const N_PUPIL: usize = 64;

/// The HCST-T config at N = 64 with `extra` TOML appended, in a temp file.
fn config(tb: &TestBus, extra: &str) -> PathBuf {
    let base = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/config/hcst-t.toml"))
        .unwrap()
        .replace("pupil_samples = 128", &format!("pupil_samples = {N_PUPIL}"));
    let path = std::env::temp_dir().join(format!("{}.toml", tb.params.prefix));
    std::fs::write(&path, format!("{base}\n{extra}\n")).unwrap();
    path
}

fn daemon(bin: &str, cfg: &std::path::Path, tb: &TestBus) -> Proc {
    let exe = match bin {
        "efc-plant" => env!("CARGO_BIN_EXE_efc-plant"),
        "efc-dm" => env!("CARGO_BIN_EXE_efc-dm"),
        "efc-camera" => env!("CARGO_BIN_EXE_efc-camera"),
        _ => env!("CARGO_BIN_EXE_efc-photodiode"),
    };
    let mut args = s(&["--config", cfg.to_str().unwrap()]);
    args.extend(tb.args());
    Proc(
        std::process::Command::new(exe)
            .args(&args)
            .env("RUST_LOG", "warn")
            .spawn()
            .unwrap(),
    )
}

/// The next `dm/applied` that `accept` takes.
fn applied_where(
    sub: &efc_bus::SliceSubscriber<DmApplied>,
    within: Duration,
    accept: impl Fn(&DmAppliedHeader) -> bool,
) -> (DmAppliedHeader, Vec<f64>) {
    let t0 = Instant::now();
    loop {
        while let Some(s) = sub.receive().unwrap() {
            if accept(s.header()) {
                return (*s.header(), s.payload().to_vec());
            }
        }
        assert!(
            t0.elapsed() < within,
            "no matching dm/applied within {within:?}"
        );
        sub.wait(Duration::from_millis(50)).unwrap();
    }
}

/// The first write the simulated DM (`sim/dm`, what the device received)
/// got after `t_ns` [ns, efc-bus clock], within `within`.
fn device_write_after(
    sub: &efc_bus::SliceSubscriber<efc_bus::topics::SimDm>,
    t_ns: u64,
    within: Duration,
) -> (SimDmHeader, Vec<f64>) {
    let t0 = Instant::now();
    loop {
        while let Some(s) = sub.receive().unwrap() {
            if s.header().t_write_ns > t_ns {
                return (*s.header(), s.payload().to_vec());
            }
        }
        assert!(t0.elapsed() < within, "no device write within {within:?}");
        sub.wait(Duration::from_millis(20)).unwrap();
    }
}

/// The DM writer's start-up state on `sub`: its safe command, settled.
fn safe_start(sub: &efc_bus::SliceSubscriber<DmApplied>) -> (DmAppliedHeader, Vec<f64>) {
    applied_where(sub, Duration::from_secs(30), |h| {
        h.flags & APPLIED_SAFE != 0
    })
}

fn poke(n: usize, fx: f64, fy: f64, amp_m: f64) -> Vec<f64> {
    // 10 actuators across D: pitch D/10, actuator (row, col) at ((col − 5.5)/10, (row − 5.5)/10) D.
    (0..n * n)
        .map(|k| {
            let (r, c) = ((k / n) as f64, (k % n) as f64);
            let (x, y) = ((c - 5.5) / 10.0, (r - 5.5) / 10.0);
            amp_m * (2.0 * std::f64::consts::PI * (fx * x + fy * y)).cos()
        })
        .collect()
}

/// Sends heights `u` [m] as command `seq` of the DM's user channel.
fn send_user(user: &efc_bus::SlicePublisher<DmUser>, seq: u64, u: &[f64]) {
    let h = DmChannelHeader {
        seq,
        n: u.len() as u32,
        role: ChannelRole::User as u32,
        ..Default::default()
    };
    user.send(&h, u).unwrap();
}

struct Measurer<'a> {
    req: efc_bus::MsgPublisher<Measure>,
    readings: efc_bus::MsgSubscriber<PdReading>,
    frames: efc_bus::SliceSubscriber<Frame>,
    seq: u64,
    _bus: &'a Bus,
}

/// A test bus `name`, the HCST-T config at N = 64 on it (file and parsed),
/// and this test's connection to the bus.
fn bench(name: &str) -> (TestBus, PathBuf, efc_config::Config, Bus) {
    let tb = TestBus::new(name);
    // No commander runs here: a DM writer watching one would hold every
    // command once its deadline passed without hearing it.
    let cfg_path = config(&tb, "[dm]\nwatch = []\n");
    let cfg = efc_config::Config::load(&cfg_path).unwrap();
    let bus = Bus::open(&tb.params, &format!("test-{name}"), cfg.bus_sizing()).unwrap();
    (tb, cfg_path, cfg, bus)
}

/// The four device daemons of the simulated bench, each its own process.
struct Devices {
    _plant: Proc,
    dm: Proc,
    _camera: Proc,
    _photodiode: Proc,
}

impl Devices {
    /// Starts them with config `cfg` on `tb` and waits until `bus` hears
    /// each one's heartbeat.
    fn start(cfg: &std::path::Path, tb: &TestBus, bus: &Bus) -> Devices {
        let d = Devices {
            _plant: daemon("efc-plant", cfg, tb),
            dm: daemon("efc-dm", cfg, tb),
            _camera: daemon("efc-camera", cfg, tb),
            _photodiode: daemon("efc-photodiode", cfg, tb),
        };
        let mut mon = Monitor::new(bus).unwrap();
        wait_alive(
            &mut mon,
            &["efc-plant", "efc-dm", "efc-camera", "efc-photodiode"],
        );
        d
    }
}

impl<'a> Measurer<'a> {
    fn new(bus: &'a Bus) -> Self {
        Measurer {
            req: bus.msg_publisher::<Measure>().unwrap(),
            readings: bus.msg_subscriber::<PdReading>().unwrap(),
            frames: bus.subscriber::<Frame>().unwrap(),
            seq: 0,
            _bus: bus,
        }
    }
    fn ask(&mut self, state: u64, samples: u32, devices: u32) -> u64 {
        self.ask_exposed(state, samples, devices, 0.0)
    }
    fn ask_exposed(&mut self, state: u64, samples: u32, devices: u32, exposure_s: f64) -> u64 {
        self.seq += 1;
        self.req
            .send(&MeasureRequest {
                req_seq: self.seq,
                dm_applied_seq: state,
                samples,
                devices,
                exposure_s,
                t_write_ns: efc_bus::clock::now_ns(),
                ..Default::default()
            })
            .unwrap();
        self.seq
    }
    fn reading(&self, req: u64) -> PhotodiodeReading {
        let t0 = Instant::now();
        loop {
            while let Some(r) = self.readings.receive().unwrap() {
                if r.req_seq == req {
                    return r;
                }
            }
            assert!(
                t0.elapsed() < Duration::from_secs(20),
                "no reading for request {req}"
            );
            self.readings.wait(Duration::from_millis(50)).unwrap();
        }
    }
    fn frame(&self, req: u64) -> (FrameHeader, Vec<f32>) {
        let t0 = Instant::now();
        loop {
            while let Some(f) = self.frames.receive().unwrap() {
                if f.header().req_seq == req {
                    return (*f.header(), f.payload().to_vec());
                }
            }
            assert!(
                t0.elapsed() < Duration::from_secs(20),
                "no frame for request {req}"
            );
            self.frames.wait(Duration::from_millis(50)).unwrap();
        }
    }
}

#[test]
fn a_poke_shows_satellites_and_changes_the_photodiode_as_predicted() {
    let (tb, cfg_path, cfg, bus) = bench("dev");
    let mut devices = Devices::start(&cfg_path, &tb, &bus);
    let applied = bus.subscriber::<DmApplied>().unwrap();
    let user = bus.publisher::<DmUser>().unwrap();
    let mut m = Measurer::new(&bus);
    // The start-up state: the safe (flat = zero) command, settled.
    let (h0, u0) = safe_start(&applied);
    assert!(u0.iter().all(|&v| v == 0.0) && h0.flags & APPLIED_SETTLED != 0);

    let samples = 2000;
    // Exposures 1000× shorter than the reference: 1e6 e⁻ at the PSF peak,
    // so the satellites (≈ 7e-3 of it) stay below the 1e5 e⁻ full well.
    let exposure = cfg.camera.exposure_s * 1e-3;
    let r0 = m.ask_exposed(
        h0.applied_seq,
        samples,
        DEVICE_PHOTODIODE | DEVICE_CAMERA,
        exposure,
    );
    let before = m.reading(r0);
    let (fh0, f0) = m.frame(r0);
    assert_eq!(before.dm_applied_seq, h0.applied_seq);
    assert_eq!(fh0.dm_applied_seq, h0.applied_seq);
    assert_eq!((before.n, before.flags), (samples, 0));

    // Poke a sinusoid of (3, 2) cycles per D, 10 nm: satellites of ≈ 1e-2
    // of the peak, far above the speckles they interfere with.
    let n = cfg.optics.dm.n_act;
    let u = poke(n, 3.0, 2.0, 10e-9);
    send_user(&user, 0, &u);
    let (h1, u1) = applied_where(&applied, Duration::from_secs(30), |h| h.channel_seq[3] == 0);
    assert_eq!(u1, u, "the poke is applied as sent (within limits)");
    let r1 = m.ask_exposed(
        h1.applied_seq,
        samples,
        DEVICE_PHOTODIODE | DEVICE_CAMERA,
        exposure,
    );
    let after = m.reading(r1);
    let (fh1, f1) = m.frame(r1);
    assert_eq!(
        (after.dm_applied_seq, fh1.dm_applied_seq),
        (h1.applied_seq, h1.applied_seq)
    );

    // Satellites: the brightest pixel of the difference image is at ±(3, 2) λ0/D.
    let size = fh1.width as usize;
    let (k, _) =
        f1.iter()
            .zip(&f0)
            .map(|(a, b)| a - b)
            .enumerate()
            .fold(
                (0, f32::MIN),
                |acc, (k, v)| if v > acc.1 { (k, v) } else { acc },
            );
    let scale = cfg.optics.camera.pixels_per_lam0_d;
    let c = (size / 2) as f64;
    let (x, y) = (
        ((k % size) as f64 - c) / scale,
        ((k / size) as f64 - c) / scale,
    );
    let d = ((x.abs() - 3.0).powi(2) + (y.abs() - 2.0).powi(2)).sqrt();
    assert!(
        d < 0.5 && x * y > 0.0,
        "brightest speckle at ({x:.2}, {y:.2}) λ0/D, expected ±(3, 2)"
    );

    // Photodiode: the truth model (same [plant], seed 1) predicts both readings.
    let plant = Plant::new(
        &cfg.optics,
        &cfg.band(efc_config::BandKind::Mono).unwrap(),
        &cfg.plant,
        1,
    )
    .unwrap();
    let model = PhotodiodeModel::new(
        cfg.plant.photodiode.as_ref(),
        cfg.photodiode.samples_per_reading,
    );
    for (r, cmd) in [(&before, vec![0.0; n * n]), (&after, u.clone())] {
        let want = plant.light(&cmd, [0.0, 0.0]).fiber_power[0];
        let got = model.relative_power(r.mean);
        let sigma =
            (r.variance / r.n as f64).sqrt() * model.electrons_per_adu() / model.electrons_at_p0;
        assert!(
            (got - want).abs() < 5.0 * sigma + 1e-3 * want,
            "reading {got:e} vs predicted {want:e} (σ {sigma:e})"
        );
        // The reading's variance is the noise model's.
        let (_, var) = model.expected(want);
        assert!(
            (r.variance / var - 1.0).abs() < 0.2,
            "variance {} vs model {var}",
            r.variance
        );
    }
    let p_before = plant.light(&vec![0.0; n * n], [0.0, 0.0]).fiber_power[0];
    let p_after = plant.light(&u, [0.0, 0.0]).fiber_power[0];
    // The change itself is resolved: far above the readings' noise.
    let sig = |r: &PhotodiodeReading| {
        (r.variance / r.n as f64).sqrt() * model.electrons_per_adu() / model.electrons_at_p0
    };
    let measured = model.relative_power(after.mean) - model.relative_power(before.mean);
    let tol =
        5.0 * (sig(&before).powi(2) + sig(&after).powi(2)).sqrt() + 2e-3 * p_after.max(p_before);
    assert!(
        (measured - (p_after - p_before)).abs() < tol
            && (p_after - p_before).abs() > 10.0 * sig(&after),
        "change {measured:e}, predicted {:e} ({p_before:e} → {p_after:e})",
        p_after - p_before
    );

    // A DM change during a long request: the reading stops at the change,
    // flagged incomplete, with only samples of the requested state.
    let long = 20_000; // 2 s at 10 kHz
    let r2 = m.ask(h1.applied_seq, long, DEVICE_PHOTODIODE);
    std::thread::sleep(Duration::from_millis(300));
    user.send(
        &DmChannelHeader {
            seq: 1,
            n: (n * n) as u32,
            role: 3,
            ..Default::default()
        },
        &vec![0.0; n * n],
    )
    .unwrap();
    let (h2, _) = applied_where(&applied, Duration::from_secs(30), |h| h.channel_seq[3] == 1);
    let cut = m.reading(r2);
    assert_eq!(cut.dm_applied_seq, h1.applied_seq);
    assert!(
        cut.flags & READING_INCOMPLETE != 0 && cut.n > 0 && cut.n < long,
        "{cut:?}"
    );
    let got = model.relative_power(cut.mean);
    let sigma =
        (cut.variance / cut.n as f64).sqrt() * model.electrons_per_adu() / model.electrons_at_p0;
    assert!(
        (got - p_after).abs() < 5.0 * sigma + 1e-3 * p_after,
        "mixed states? {got:e} vs {p_after:e}"
    );
    assert!(h2.applied_seq > h1.applied_seq);

    // The tip-tilt mirror: applied as sent, a NaN refused, out of range clipped.
    let ttm = bus
        .msg_publisher::<efc_bus::topics::TtmCommandTopic>()
        .unwrap();
    let ttm_applied = bus
        .msg_subscriber::<efc_bus::topics::TtmAppliedTopic>()
        .unwrap();
    for (seq, tip) in [(0, 0.5), (1, f64::NAN), (2, 3.0)] {
        ttm.send(&TtmCommand {
            seq,
            tip,
            ..Default::default()
        })
        .unwrap();
    }
    let mut got = Vec::new();
    let t0 = Instant::now();
    while got.len() < 2 && t0.elapsed() < Duration::from_secs(20) {
        while let Some(a) = ttm_applied.receive().unwrap() {
            got.push(a);
        }
        ttm_applied.wait(Duration::from_millis(50)).unwrap();
    }
    assert_eq!(got.len(), 2, "{got:?}");
    assert_eq!(
        (got[0].command_seq, got[0].tip, got[0].clipped),
        (0, 0.5, 0)
    );
    let range = cfg.dm.ttm_range_lam0_d;
    assert_eq!(
        (got[1].command_seq, got[1].tip, got[1].clipped),
        (2, range, 1)
    );

    // SIGTERM: the DM writer publishes its safe state and exits cleanly,
    // and the device's first write after the signal is the safe command
    // (flat, no flat file: zeros), the one of that safe state.
    let device = bus.subscriber::<efc_bus::topics::SimDm>().unwrap();
    while device.receive().unwrap().is_some() {}
    let t_term = efc_bus::clock::now_ns();
    let pid = devices.dm.pid().to_string();
    assert!(
        std::process::Command::new("kill")
            .args(["-TERM", &pid])
            .status()
            .unwrap()
            .success()
    );
    let (hs, us) = applied_where(&applied, Duration::from_secs(10), |h| {
        h.flags & APPLIED_SAFE != 0
    });
    assert!(hs.applied_seq > h2.applied_seq && us.iter().all(|&v| v == 0.0));
    let (dh, du) = device_write_after(&device, t_term, Duration::from_secs(10));
    assert_eq!(
        dh.applied_seq, hs.applied_seq,
        "the device's first write after SIGTERM is not the safe state"
    );
    assert!(
        du.len() == n * n && du.iter().all(|v| v.to_bits() == 0.0f64.to_bits()),
        "the device received {du:?}, not the safe command"
    );
    assert!(devices.dm.0.wait().unwrap().success());
    let _ = std::fs::remove_file(&cfg_path);
}

#[test]
fn losing_the_commanding_daemon_puts_the_dm_in_its_safe_state() {
    let tb = TestBus::new("safe");
    let deadline_ms = 300.0;
    let cfg_path = config(
        &tb,
        &format!(
            "[dm]\nwatch = [\"efc-supervisor\"]\ndeadline_ms = {deadline_ms}\nheartbeat_ms = 50\nsafe_state = \"zero\"\n"
        ),
    );
    let cfg = efc_config::Config::load(&cfg_path).unwrap();
    let _plant = daemon("efc-plant", &cfg_path, &tb);
    let _dm = daemon("efc-dm", &cfg_path, &tb);
    let mut hb_args = s(&["bus"]);
    hb_args.extend(tb.args());
    hb_args.extend(s(&[
        "heartbeat",
        "--name",
        "efc-supervisor",
        "--period-ms",
        "50",
    ]));
    let mut sup = Proc::efcctl(&hb_args);
    let bus = Bus::open(&tb.params, "test-safe", cfg.bus_sizing()).unwrap();
    let mut mon = Monitor::new(&bus).unwrap();
    wait_alive(&mut mon, &["efc-plant", "efc-dm", "efc-supervisor"]);
    let applied = bus.subscriber::<DmApplied>().unwrap();
    let user = bus.publisher::<DmUser>().unwrap();
    let n = cfg.optics.dm.n_act;
    let u = poke(n, 2.0, 0.0, 5e-9);
    // Let the DM writer see the supervisor alive (its monitor ticks every deadline/4).
    std::thread::sleep(Duration::from_millis(200));
    user.send(
        &DmChannelHeader {
            seq: 0,
            n: (n * n) as u32,
            role: 3,
            ..Default::default()
        },
        &u,
    )
    .unwrap();
    let (h1, u1) = applied_where(&applied, Duration::from_secs(30), |h| h.channel_seq[3] == 0);
    assert!(h1.flags & APPLIED_SAFE == 0 && u1 == u);
    let device = bus.subscriber::<efc_bus::topics::SimDm>().unwrap();
    while device.receive().unwrap().is_some() {}

    let t_kill = efc_bus::clock::now_ns();
    sup.0.kill().unwrap();
    sup.0.wait().unwrap();
    let (hs, us) = applied_where(&applied, Duration::from_secs(10), |h| {
        h.flags & APPLIED_SAFE != 0
    });
    assert!(hs.applied_seq > h1.applied_seq && us.iter().all(|&v| v == 0.0));
    // What the device received: its first write after the loss is the
    // safe state's, the safe command (`safe_state = "zero"`: zeros), bit
    // for bit; the time is the device topic's own stamp.
    let (dh, du) = device_write_after(&device, t_kill, Duration::from_secs(10));
    assert_eq!(
        dh.applied_seq, hs.applied_seq,
        "the device's first write after the loss is not the safe state"
    );
    assert!(
        du.len() == n * n && du.iter().all(|v| v.to_bits() == 0.0f64.to_bits()),
        "the device received {du:?}, not the safe command"
    );
    let took_ms = (dh.t_write_ns - t_kill) as f64 * 1e-6;
    assert!(
        took_ms < 2.0 * deadline_ms,
        "safe command at the device {took_ms:.0} ms after the kill, deadline {deadline_ms} ms"
    );
    // Commands are held while the supervisor is gone.
    user.send(
        &DmChannelHeader {
            seq: 1,
            n: (n * n) as u32,
            role: 3,
            ..Default::default()
        },
        &u,
    )
    .unwrap();
    std::thread::sleep(Duration::from_millis(300));
    while let Some(s) = applied.receive().unwrap() {
        assert!(
            s.header().flags & APPLIED_SAFE != 0,
            "a command reached the DM without its supervisor"
        );
    }
    let _ = std::fs::remove_file(&cfg_path);
}

/// A DM command of the wrong length, one with a NaN, and one beyond the
/// stroke, sent on the bus to a live DM writer: the first two are rejected
/// (counted in `dm/applied.rejected`, nothing written), the third is
/// clipped to the stroke limit; the simulated device (`sim/dm`) only ever
/// sees finite heights within the limits.
#[test]
fn malformed_dm_commands_on_the_bus_never_reach_the_device() {
    let tb = TestBus::new("baddm");
    let cfg_path = config(&tb, "[dm]\nwatch = []\n");
    let cfg = efc_config::Config::load(&cfg_path).unwrap();
    let _plant = daemon("efc-plant", &cfg_path, &tb);
    let _dm = daemon("efc-dm", &cfg_path, &tb);
    let bus = Bus::open(&tb.params, "test-baddm", cfg.bus_sizing()).unwrap();
    let mut mon = Monitor::new(&bus).unwrap();
    wait_alive(&mut mon, &["efc-plant", "efc-dm"]);
    let applied = bus.subscriber::<DmApplied>().unwrap();
    let device = bus.subscriber::<efc_bus::topics::SimDm>().unwrap();
    let user = bus.publisher::<DmUser>().unwrap();
    let n = cfg.optics.dm.n_act;
    let (h0, _) = safe_start(&applied);
    let send = |seq: u64, u: &[f64]| {
        user.send(
            &DmChannelHeader {
                seq,
                n: u.len() as u32,
                role: 3,
                ..Default::default()
            },
            u,
        )
        .unwrap();
    };
    // Wrong length (one actuator short), then a NaN.
    send(0, &vec![1e-9; n * n - 1]);
    let mut nan = vec![1e-9; n * n];
    nan[7] = f64::NAN;
    send(1, &nan);
    // Beyond the stroke: clipped, not rejected.
    let hi = cfg.dm.stroke_max_nm * 1e-9;
    send(2, &vec![10.0 * hi; n * n]);
    let (h, u) = applied_where(&applied, Duration::from_secs(30), |h| h.channel_seq[3] == 2);
    assert_eq!(
        h.rejected as u64,
        h0.rejected as u64 + 2,
        "the wrong-length and the NaN command must be counted as rejected"
    );
    assert!(h.clipped > 0, "the over-stroke command must be clipped");
    // The device saw exactly the states the writer published: finite and within the stroke.
    let lo = cfg.dm.stroke_min_nm * 1e-9;
    assert!(
        u.iter()
            .all(|v| v.is_finite() && *v <= hi + 1e-15 && *v >= lo - 1e-15)
    );
    let mut seen = 0;
    while let Some(s) = device.receive().unwrap() {
        assert_eq!(
            s.payload().len(),
            n * n,
            "a wrong-length write reached the device"
        );
        assert!(
            s.payload()
                .iter()
                .all(|v| v.is_finite() && *v <= hi + 1e-15 && *v >= lo - 1e-15),
            "a non-finite or out-of-stroke height reached the device"
        );
        seen += 1;
    }
    assert!(seen >= 1, "the device saw no write at all");
    let _ = std::fs::remove_file(&cfg_path);
}

/// The DM writer is up (its first heartbeat: `efcctl up`'s "alive",
/// systemd's READY) only once its device holds the safe state. Without a
/// plant (the simulated device's other end) it stays unheard; once the
/// plant answers it beats, and its first published state is the safe one.
#[test]
fn the_dm_writer_is_alive_only_once_its_device_is_safe() {
    let tb = TestBus::new("dmup");
    let cfg_path = config(&tb, "");
    let cfg = efc_config::Config::load(&cfg_path).unwrap();
    let bus = Bus::open(&tb.params, "test-dmup", cfg.bus_sizing()).unwrap();
    let mut mon = Monitor::new(&bus).unwrap();
    mon.watch("efc-dm", Duration::from_secs(2));
    let applied = bus.subscriber::<DmApplied>().unwrap();
    let _dm = daemon("efc-dm", &cfg_path, &tb);
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_millis(1500) {
        let r = mon.poll().unwrap();
        let dm = r.iter().find(|d| d.name == "efc-dm").unwrap();
        assert_eq!(
            dm.liveness,
            efc_bus::Liveness::Unknown,
            "the DM writer beat before its device answered: {dm:?}"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    let _plant = daemon("efc-plant", &cfg_path, &tb);
    wait_alive(&mut mon, &["efc-dm"]);
    let (h, _) = applied_where(&applied, Duration::from_secs(30), |_| true);
    assert!(
        h.flags & APPLIED_SAFE != 0,
        "first DM state not the safe one: {h:?}"
    );
    let _ = std::fs::remove_file(&cfg_path);
}

#[test]
fn an_armed_request_measures_the_state_that_includes_its_command() {
    // A request sent before its command (as the supervisor sends a probe's)
    // waits in the photodiode and the camera until `dm/applied` shows the
    // settled state that includes the command, and measures that state.
    let (tb, cfg_path, cfg, bus) = bench("arm");
    let _devices = Devices::start(&cfg_path, &tb, &bus);
    let applied = bus.subscriber::<DmApplied>().unwrap();
    let user = bus.publisher::<DmUser>().unwrap();
    let mut m = Measurer::new(&bus);
    let (h0, _) = safe_start(&applied);
    let samples = 500;
    let exposure = cfg.camera.exposure_s * 1e-3;
    let r0 = m.ask(h0.applied_seq, samples, DEVICE_PHOTODIODE);
    let before = m.reading(r0);
    assert_eq!((before.n, before.flags), (samples, 0));
    let mut after = [NO_SEQ; 4];
    after[ChannelRole::User as usize] = 0;
    let t_req = efc_bus::clock::now_ns();
    m.req
        .send(&MeasureRequest {
            req_seq: 10,
            dm_applied_seq: NO_SEQ,
            after_channel_seq: after,
            samples,
            devices: DEVICE_PHOTODIODE | DEVICE_CAMERA,
            exposure_s: exposure,
            t_write_ns: t_req,
            ..Default::default()
        })
        .unwrap();
    m.seq = 10;
    // Nothing answers while no state includes the command.
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_millis(400) {
        assert!(
            m.readings.receive().unwrap().is_none(),
            "answered before its DM state existed"
        );
        std::thread::sleep(Duration::from_millis(10));
    }
    send_user(&user, 0, &poke(cfg.optics.dm.n_act, 3.0, 2.0, 10e-9));
    let (h1, _) = applied_where(&applied, Duration::from_secs(30), |h| h.channel_seq[3] == 0);
    assert!(h1.applied_seq > h0.applied_seq);
    let armed = m.reading(10);
    let (fh, _) = m.frame(10);
    assert_eq!(
        (armed.dm_applied_seq, fh.dm_applied_seq),
        (h1.applied_seq, h1.applied_seq),
        "both devices measured the state with the command"
    );
    assert_eq!((armed.n, armed.flags), (samples, 0));
    assert!(
        armed.t0_ns >= h1.t_acq_ns,
        "no sample from before the DM writer had the command"
    );
    // The same state asked for by its seq: the same light, within the noise.
    let r2 = m.ask(h1.applied_seq, samples, DEVICE_PHOTODIODE);
    let classic = m.reading(r2);
    assert_eq!(classic.dm_applied_seq, h1.applied_seq);
    let sigma = ((armed.variance + classic.variance) / samples as f64).sqrt();
    assert!(
        (armed.mean - classic.mean).abs() < 5.0 * sigma,
        "armed {} vs classic {} ADU (σ {sigma})",
        armed.mean,
        classic.mean
    );
    // And not the light before the poke (its satellite is next to the fiber).
    let sigma0 = ((armed.variance + before.variance) / samples as f64).sqrt();
    assert!(
        (armed.mean - before.mean).abs() > 20.0 * sigma0,
        "armed {} vs before the poke {} ADU (σ {sigma0})",
        armed.mean,
        before.mean
    );
}

/// Sends heights `u` [m] as probe command `seq`, held by the DM writer
/// until the reading of request `after_req` (NO_SEQ: at once).
fn send_probe(probe: &efc_bus::SlicePublisher<DmProbe>, seq: u64, after_req: u64, u: &[f64]) {
    let h = DmChannelHeader {
        seq,
        cause_seq: after_req,
        n: u.len() as u32,
        role: ChannelRole::Probe as u32,
        ..Default::default()
    };
    probe.send(&h, u).unwrap();
}

/// Publishes a reading of request `req_seq` as the photodiode would.
fn send_reading(readings: &efc_bus::MsgPublisher<PdReading>, req_seq: u64) -> u64 {
    let t = efc_bus::clock::now_ns();
    readings
        .send(&PhotodiodeReading {
            req_seq,
            t_write_ns: t,
            ..Default::default()
        })
        .unwrap();
    t
}

/// No `dm/applied` accepted by `accept` for `quiet`.
fn no_applied_where(
    sub: &efc_bus::SliceSubscriber<DmApplied>,
    quiet: Duration,
    accept: impl Fn(&DmAppliedHeader) -> bool,
    why: &str,
) {
    let t0 = Instant::now();
    while t0.elapsed() < quiet {
        while let Some(s) = sub.receive().unwrap() {
            assert!(!accept(s.header()), "{why}: {:?}", s.header());
        }
        sub.wait(Duration::from_millis(20)).unwrap();
    }
}

#[test]
fn a_held_probe_is_applied_by_the_reading_it_names_and_no_other() {
    // The supervisor sends the next probe ahead, held until the reading of
    // the current state: the DM writer applies it when that reading (and
    // no other) is published, drops it when a newer probe is applied at
    // once, and refuses a held probe that could never be written.
    let (tb, cfg_path, cfg, bus) = bench("hold");
    let _devices = Devices::start(&cfg_path, &tb, &bus);
    let applied = bus.subscriber::<DmApplied>().unwrap();
    let probe = bus.publisher::<DmProbe>().unwrap();
    let readings = bus.msg_publisher::<PdReading>().unwrap();
    safe_start(&applied);
    let n = cfg.optics.dm.n_act;
    let p = poke(n, 3.0, 2.0, 10e-9);
    let probe_seq = |h: &DmAppliedHeader| h.channel_seq[ChannelRole::Probe as usize];

    send_probe(&probe, 5, 77, &p);
    no_applied_where(
        &applied,
        Duration::from_millis(300),
        |h| probe_seq(h) == 5,
        "applied before any reading",
    );
    send_reading(&readings, 76);
    no_applied_where(
        &applied,
        Duration::from_millis(300),
        |h| probe_seq(h) == 5,
        "applied by another request's reading",
    );
    let t_reading = send_reading(&readings, 77);
    let (h, u) = applied_where(&applied, Duration::from_secs(10), |h| probe_seq(h) == 5);
    assert!(
        h.t_acq_ns >= t_reading,
        "applied before its reading was published"
    );
    assert_eq!(h.flags & APPLIED_SAFE, 0);
    assert_eq!(
        u, p,
        "the held heights, bit for bit (flat 0, no other channel)"
    );

    // A newer probe for now supersedes the held one.
    send_probe(&probe, 6, 88, &p);
    send_probe(&probe, 7, NO_SEQ, &vec![0.0; n * n]);
    applied_where(&applied, Duration::from_secs(10), |h| probe_seq(h) == 7);
    send_reading(&readings, 88);
    no_applied_where(
        &applied,
        Duration::from_millis(300),
        |h| probe_seq(h) == 6,
        "a superseded probe applied",
    );

    // A non-finite held probe is refused on arrival: its reading writes nothing.
    let mut bad = p.clone();
    bad[17] = f64::NAN;
    send_probe(&probe, 8, 99, &bad);
    send_reading(&readings, 99);
    no_applied_where(
        &applied,
        Duration::from_millis(300),
        |h| probe_seq(h) == 8,
        "a NaN probe applied",
    );
    // A reading published before its probe arrives releases it on arrival.
    send_reading(&readings, 111);
    send_probe(&probe, 9, 111, &p);
    applied_where(&applied, Duration::from_secs(10), |h| probe_seq(h) == 9);
}

/// The CPUs the kernel lets each thread of process `pid` run on
/// (`Cpus_allowed_list` of /proc/PID/task/*/status), as written there.
fn allowed_cpus(pid: u32) -> Vec<String> {
    let mut out = Vec::new();
    for t in std::fs::read_dir(format!("/proc/{pid}/task")).unwrap() {
        let status = std::fs::read_to_string(t.unwrap().path().join("status")).unwrap();
        let line = status
            .lines()
            .find_map(|l| l.strip_prefix("Cpus_allowed_list:"))
            .unwrap();
        out.push(line.trim().to_string());
    }
    out
}

/// `[cpus]`: a daemon confines all its threads to its set once it is up;
/// one whose set names a CPU the machine lacks logs it and runs anyway, on
/// every CPU it had. (The last CPU of this process's own set is the one
/// used, so the test holds on a one-CPU machine too.)
#[test]
fn each_daemon_runs_on_the_cpus_of_its_cpus_entry() {
    let tb = TestBus::new("cpus");
    let mine = allowed_cpus(std::process::id());
    let last = rustix::thread::sched_getaffinity(None)
        .map(|s| (0..1024).rev().find(|&c| s.is_set(c)).unwrap())
        .unwrap();
    // The shipped [cpus] entries replaced by this test's.
    let cfg_path = config(&tb, "");
    let text = std::fs::read_to_string(&cfg_path).unwrap().replace(
        "dm = [1]\nplant = [1]\nphotodiode = [0]\ncamera = [0]\nestimator = [0]\n\
         controller = [0]\nsupervisor = [0]\nrecorder = [0]\nefcctl = [0]\n",
        &format!("photodiode = [{last}]\ncamera = [1023]\n"),
    );
    assert!(text.contains("camera = [1023]"), "the shipped [cpus] moved");
    std::fs::write(&cfg_path, text).unwrap();
    let cfg = efc_config::Config::load(&cfg_path).unwrap();
    let bus = Bus::open(&tb.params, "test-cpus", cfg.bus_sizing()).unwrap();
    let mut mon = Monitor::new(&bus).unwrap();
    let pd = daemon("efc-photodiode", &cfg_path, &tb);
    let cam = daemon("efc-camera", &cfg_path, &tb);
    wait_alive(&mut mon, &["efc-photodiode", "efc-camera"]);
    let pd_cpus = allowed_cpus(pd.0.id());
    assert!(
        pd_cpus.iter().all(|c| *c == last.to_string()),
        "photodiode threads on {pd_cpus:?}, not CPU {last}"
    );
    let cam_cpus = allowed_cpus(cam.0.id());
    assert!(
        cam_cpus.iter().all(|c| Some(c) == mine.first()),
        "camera threads on {cam_cpus:?}, not left on {mine:?}"
    );
    let _ = std::fs::remove_file(&cfg_path);
}

/// With `[plant.drift]` efc-plant steps the walk on its own clock (every
/// `step_period_s`) and publishes the light of the unchanged DM state again
/// after each step, counting the steps in `sim/state`'s `drift_steps`: the
/// light of each count equals efc-hw's `Plant` stepped as often in this
/// process (the same seeded walk) to 1e-12, and the count grows with the
/// bench's time.
#[test]
fn the_plant_drifts_on_its_own_clock_as_the_in_process_walk() {
    use efc_bus::topics::SimState;
    let tb = TestBus::new("drift");
    let period_s = 0.02;
    let cfg_path = config(
        &tb,
        &format!(
            "[plant.drift]\nseed = 3\nzernike_step_nm = 0.5\nfiber_step_lam0_d = 0.002\n\
             step_period_s = {period_s}\n"
        ),
    );
    let cfg = efc_config::Config::load(&cfg_path).unwrap();
    let bus = Bus::open(&tb.params, "test-drift", cfg.bus_sizing()).unwrap();
    let states = bus.subscriber::<SimState>().unwrap();
    let _plant = daemon("efc-plant", &cfg_path, &tb);
    let mut mon = Monitor::new(&bus).unwrap();
    wait_alive(&mut mon, &["efc-plant"]);
    // (drift steps, fiber power) of each state published, for 1.5 s.
    let mut seen: Vec<(u32, f64, u64)> = Vec::new();
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_millis(1500) {
        while let Some(s) = states.receive().unwrap() {
            let h = *s.header();
            seen.push((h.drift_steps, s.payload()[0], h.dm_applied_seq));
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    let elapsed = t0.elapsed().as_secs_f64();
    let last = seen.last().expect("the plant published its states").0;
    // The walk's clock runs from the plant's start, before the first
    // state was heard; steps are never faster than their period.
    assert!(
        f64::from(last) <= (elapsed + 5.0) / period_s,
        "{last} steps in {elapsed} s"
    );
    assert!(last >= 20, "only {last} drift steps in {elapsed:.2} s");
    assert!(
        seen.iter().all(|s| s.2 == NO_SEQ),
        "no DM state was applied"
    );
    let band = cfg.band(efc_config::BandKind::Mono).unwrap();
    let mut plant = Plant::new(&cfg.optics, &band, &cfg.plant, 1).unwrap();
    let mut k = 0;
    let mut compared = 0;
    for &(steps, power, _) in &seen {
        while k < steps {
            plant.step_drift().unwrap();
            k += 1;
        }
        if k == steps {
            let surface = plant.surface(&vec![0.0; plant.n_actuators()]);
            let want = plant.fiber_power_of(&surface, [0.0, 0.0])[0];
            assert!(
                (power - want).abs() <= 1e-12 * want,
                "after {steps} steps: bus {power:e}, in process {want:e}"
            );
            compared += 1;
        }
    }
    assert!(compared >= 20, "{compared} states compared");
    // The drift moved the light (a walk that never stepped would pass the above).
    let (lo, hi) = seen
        .iter()
        .fold((f64::MAX, 0.0f64), |(lo, hi), s| (lo.min(s.1), hi.max(s.1)));
    assert!(hi > 1.05 * lo, "the light did not drift: {lo:e}..{hi:e}");
    let _ = std::fs::remove_file(&cfg_path);
}

/// The simulated camera on a drifting bench: with the DM at rest, a frame
/// exposed after drift steps shows the drifted light, the plant's image of
/// the state current at the exposure (noiseless camera: the pixels are
/// the irradiance times the electrons at the peak), not the image of the
/// first exposure kept because the DM state number did not change.
#[test]
fn the_simulated_camera_sees_the_bench_drift_under_a_dm_at_rest() {
    use efc_bus::topics::SimState;
    use efc_hw::detectors::CameraModel;
    use efc_hw::devices::Camera;
    use efc_hw::sim::SimCamera;
    let tb = TestBus::new("camdrift");
    let cfg_path = config(
        &tb,
        "[plant.drift]\nseed = 5\nzernike_step_nm = 0.5\nfiber_step_lam0_d = 0.002\n\
         step_period_s = 0.02\n",
    );
    let cfg = efc_config::Config::load(&cfg_path).unwrap();
    let bus = Bus::open(&tb.params, "test-camdrift", cfg.bus_sizing()).unwrap();
    let states = bus.subscriber::<SimState>().unwrap();
    let _plant = daemon("efc-plant", &cfg_path, &tb);
    let mut mon = Monitor::new(&bus).unwrap();
    wait_alive(&mut mon, &["efc-plant"]);
    let size = cfg.optics.camera.n_pixels;
    let model = CameraModel::new(None, 0.01);
    let mut camera = SimCamera::new(&bus, size, model.clone(), 1).unwrap();
    // The newest image the plant published (its drift steps, its pixels).
    let mut image: Option<(u32, Vec<f64>)> = None;
    let take = |image: &mut Option<(u32, Vec<f64>)>| {
        while let Some(s) = states.receive().unwrap() {
            let h = *s.header();
            if h.width > 0 {
                let at = h.camera_offset();
                *image = Some((h.drift_steps, s.payload()[at..].to_vec()));
            }
        }
    };
    let mut frames = Vec::new();
    for _ in 0..2 {
        let f = camera.expose(0.01).unwrap();
        take(&mut image);
        let (steps, irradiance) = image.clone().expect("the plant published an image");
        let (want, _) = model.expose(&mut efc_optics::rng::SeededRng::new(0), &irradiance, 0.01);
        assert_eq!(
            f.pixels_adu, want,
            "the frame is the image of drift step {steps}"
        );
        assert_eq!(f.dm_state, Some(NO_SEQ), "the DM is at rest");
        frames.push((steps, f.pixels_adu));
        std::thread::sleep(Duration::from_millis(300));
    }
    let ((s0, f0), (s1, f1)) = (&frames[0], &frames[1]);
    assert!(
        s1 > s0,
        "the bench drifted between the exposures ({s0} → {s1} steps)"
    );
    let (sum0, sum1): (f64, f64) = (
        f0.iter().map(|&v| f64::from(v)).sum(),
        f1.iter().map(|&v| f64::from(v)).sum(),
    );
    let changed = f0.iter().zip(f1).filter(|(a, b)| a != b).count();
    assert!(
        changed > f0.len() / 10,
        "only {changed} of {} pixels changed after {} drift steps (sums {sum0:e}, {sum1:e})",
        f0.len(),
        s1 - s0
    );
    let _ = std::fs::remove_file(&cfg_path);
}
