//! efc-camera against a light source the test controls: the test plays
//! the plant (it publishes `sim/state`), sends `measure/request`s and reads
//! `camera/frame`, so it knows exactly when the light changed.
//!
//! - An exposure that spans a change of the DM state is discarded and
//!   retaken: the frame delivered is wholly of the new state.
//! - A loop that hangs stops feeding systemd's watchdog: an exposure blocks
//!   the camera's event loop (which is why its unit has `WatchdogSec=10`),
//!   and no `WATCHDOG=1` reaches the notify socket while it lasts, though
//!   the process runs; the pings come back after it.

use crate::common::*;
use efc_bus::clock::now_ns;
use efc_bus::schema::{DEVICE_CAMERA, MeasureRequest, NO_SEQ, SimStateHeader};
use efc_bus::topics::{Frame, Measure, SimState};
use std::os::unix::net::UnixDatagram;
use std::process::Command;
use std::time::{Duration, Instant};

/// A camera image of `n`² pixels, all `level` [fraction of the peak].
fn publish_state(p: &efc_bus::SlicePublisher<SimState>, dm_seq: u64, n: usize, level: f64) -> u64 {
    let h = SimStateHeader {
        dm_applied_seq: dm_seq,
        ttm_applied_seq: NO_SEQ,
        t_write_ns: 0,
        compute_s: 0.0,
        n_fibers: 1,
        width: n as u32,
        height: n as u32,
        drift_steps: 0,
        n_wavelengths: 0,
        reserved: 0,
    };
    let image = vec![level; n * n];
    let t = now_ns();
    p.send_parts(&h, &[&[1e-6], &image], |h| h.t_write_ns = now_ns())
        .unwrap();
    t
}

/// A camera request for the state on the bus now, exposed `exposure_s`.
fn request(p: &efc_bus::MsgPublisher<Measure>, req_seq: u64, exposure_s: f64) {
    p.send(&MeasureRequest {
        req_seq,
        dm_applied_seq: NO_SEQ,
        iteration: 0,
        t_write_ns: now_ns(),
        exposure_s,
        role: 0,
        probe_index: -1,
        probe_sign: 0,
        samples: 0,
        devices: DEVICE_CAMERA,
        mode: 0,
        after_channel_seq: [NO_SEQ; 4],
        ..Default::default()
    })
    .unwrap();
}

/// The frame of request `req_seq` (header, mean pixel [ADU]), ≤ `within`.
fn frame_of(
    sub: &efc_bus::SliceSubscriber<Frame>,
    req_seq: u64,
    within: Duration,
) -> (efc_bus::schema::FrameHeader, f64) {
    let end = Instant::now() + within;
    loop {
        while let Some(f) = sub.receive().unwrap() {
            if f.header().req_seq == req_seq {
                let px = f.payload();
                let mean = px.iter().map(|&v| f64::from(v)).sum::<f64>() / px.len() as f64;
                return (*f.header(), mean);
            }
        }
        assert!(Instant::now() < end, "no frame of request {req_seq}");
        sub.wait(Duration::from_millis(10)).unwrap();
    }
}

/// The test's ends of the camera's topics, and the camera's size [px].
struct Ends {
    bus: efc_bus::Bus,
    n: usize,
    state: efc_bus::SlicePublisher<SimState>,
    measure: efc_bus::MsgPublisher<Measure>,
    frames: efc_bus::SliceSubscriber<Frame>,
}

impl Ends {
    fn open(tb: &TestBus, cfg_path: &std::path::Path) -> Ends {
        let cfg = efc_config::Config::load(cfg_path).unwrap();
        let bus = efc_bus::Bus::open(&tb.params, "test-cam", cfg.bus_sizing()).unwrap();
        Ends {
            n: cfg.optics.camera.n_pixels,
            state: bus.publisher::<SimState>().unwrap(),
            measure: bus.msg_publisher::<Measure>().unwrap(),
            frames: bus.subscriber::<Frame>().unwrap(),
            bus,
        }
    }
}

/// Starts efc-camera on `tb`'s bus with `env`.
fn camera(cfg: &std::path::Path, tb: &TestBus, env: &[(&str, &str)]) -> Proc {
    Proc(
        Command::new(env!("CARGO_BIN_EXE_efc-camera"))
            .args(["--config", cfg.to_str().unwrap()])
            .args(tb.args())
            .env("RUST_LOG", "info")
            .envs(env.iter().copied())
            .spawn()
            .unwrap(),
    )
}

/// Light at 1e-8 of the peak, then 3e-8 from 0.3 s into a 1 s exposure:
/// the frame delivered is of the second state (its DM sequence number, an
/// exposure begun after the change, the brighter mean), and it is the only
/// frame of the request.
#[test]
fn an_exposure_spanning_a_dm_change_is_discarded_and_retaken() {
    let tb = TestBus::new("cam-span");
    let cfg_path = n64_config(&tb, |_| {});
    let _files = Cleanup {
        args: Vec::new(),
        stopped: Vec::new(),
        files: vec![cfg_path.clone()],
    };
    let Ends {
        bus,
        n,
        state,
        measure,
        frames,
    } = Ends::open(&tb, &cfg_path);
    let mut mon = efc_bus::Monitor::new(&bus).unwrap();
    publish_state(&state, 10, n, 1e-8);
    let _cam = camera(&cfg_path, &tb, &[]);
    wait_alive(&mut mon, &["efc-camera"]);
    // Again, now that the camera has subscribed.
    publish_state(&state, 10, n, 1e-8);

    // A frame of the steady state first: the level it reads.
    request(&measure, 1, 0.2);
    let (h1, dim) = frame_of(&frames, 1, Duration::from_secs(20));
    assert_eq!(h1.dm_applied_seq, 10);

    request(&measure, 2, 1.0);
    // The camera takes the request and starts its exposure within 0.3 s.
    std::thread::sleep(Duration::from_millis(300));
    let t_change = publish_state(&state, 11, n, 3e-8);
    let (h2, bright) = frame_of(&frames, 2, Duration::from_secs(20));
    assert_eq!(
        h2.dm_applied_seq, 11,
        "the frame is of the state before the change: {h2:?}"
    );
    assert!(
        h2.t_acq_ns >= t_change,
        "the frame's exposure began {} ms before the change",
        (t_change - h2.t_acq_ns) as f64 / 1e6
    );
    // 15× the signal (3× the light, 5× the exposure; the shipped camera
    // reads ≈ 200 e⁻ above a bias of 100 e⁻ in the dim frame): ≈ 10× the mean.
    assert!(
        bright > 5.0 * dim,
        "mean {bright} ADU, the dim 0.2 s frame {dim} ADU"
    );
    // The discarded exposure gave no frame.
    std::thread::sleep(Duration::from_millis(300));
    while let Some(f) = frames.receive().unwrap() {
        assert_ne!(f.header().req_seq, 2, "a second frame of request 2");
    }
}

/// efc-camera under a notify socket with a 2 s watchdog: it feeds the
/// watchdog at least every second while idle; during a 3 s exposure (its
/// event loop blocked in the device call) nothing reaches the socket; the
/// pings resume after the frame.
#[test]
fn a_blocked_camera_loop_stops_feeding_the_watchdog() {
    let tb = TestBus::new("cam-wd");
    let cfg_path = n64_config(&tb, |_| {});
    let sock_path = std::env::temp_dir().join(format!("{}notify", tb.params.prefix));
    let _ = std::fs::remove_file(&sock_path);
    let _files = Cleanup {
        args: Vec::new(),
        stopped: Vec::new(),
        files: vec![cfg_path.clone(), sock_path.clone()],
    };
    let sock = UnixDatagram::bind(&sock_path).unwrap();
    sock.set_read_timeout(Some(Duration::from_millis(20)))
        .unwrap();
    let Ends {
        bus: _bus,
        n,
        state,
        measure,
        frames,
    } = Ends::open(&tb, &cfg_path);
    publish_state(&state, 10, n, 1e-8);
    let _cam = camera(
        &cfg_path,
        &tb,
        &[
            ("NOTIFY_SOCKET", sock_path.to_str().unwrap()),
            ("WATCHDOG_USEC", "2000000"),
        ],
    );
    // Every datagram with the monotonic time it came [ns].
    let mut got: Vec<(u64, String)> = Vec::new();
    let take = |until: Instant, got: &mut Vec<(u64, String)>| {
        let mut buf = [0u8; 512];
        while Instant::now() < until {
            if let Ok(k) = sock.recv(&mut buf) {
                got.push((now_ns(), String::from_utf8_lossy(&buf[..k]).into_owned()));
            }
        }
    };
    take(Instant::now() + Duration::from_secs(3), &mut got);
    // Again, now that the camera has subscribed.
    publish_state(&state, 10, n, 1e-8);
    assert!(
        got.iter().any(|(_, m)| m.contains("READY=1")),
        "no READY=1: {got:?}"
    );
    let pings = |got: &[(u64, String)], from: u64, to: u64| -> Vec<u64> {
        got.iter()
            .filter(|(t, m)| *t > from && *t < to && m.contains("WATCHDOG=1"))
            .map(|(t, _)| *t)
            .collect()
    };
    let idle = pings(&got, 0, u64::MAX);
    assert!(
        idle.windows(2).all(|w| w[1] - w[0] <= 1_000_000_000) && idle.len() >= 2,
        "idle pings more than 1 s apart (the watchdog is 2 s): {idle:?}"
    );

    request(&measure, 1, 3.0);
    let end = Instant::now() + Duration::from_secs(20);
    let (h, _) = loop {
        take(Instant::now() + Duration::from_millis(100), &mut got);
        if let Some(f) = frames.receive().unwrap() {
            break (*f.header(), ());
        }
        assert!(Instant::now() < end, "no frame within 20 s");
    };
    assert!(h.exposure_s == 3.0, "{h:?}");
    take(Instant::now() + Duration::from_secs(2), &mut got);
    // The exposure: from its start to the frame's publication, less the
    // 100 ms a datagram may take to be read here.
    let during = pings(&got, h.t_acq_ns + 100_000_000, h.t_write_ns);
    assert!(
        during.is_empty(),
        "{} WATCHDOG=1 during the 3 s exposure (its loop was blocked)",
        during.len()
    );
    let after = pings(&got, h.t_write_ns, u64::MAX);
    assert!(
        after.len() >= 2,
        "the pings did not resume after the exposure: {after:?}"
    );
}
