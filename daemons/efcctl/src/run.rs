//! `efcctl run`: asks the supervisor of a running instance for a closed-loop
//! run in fiber or pixel mode, shows its progress, records the bus, and
//! writes the run products (ARCHITECTURE §5): the config used,
//! `iterations.csv` (SMF NI and camera dark-hole NI), `ni.png`, the DM
//! surface (FITS, PNG), the PSF before and after (FITS, PNG: the unprobed
//! frames of the first and last iteration) and the bus recording
//! `bus.efcrec`.

use crate::InputError;
use crate::bus::BusOpts;
use crate::maps::{card, to_image, write_fits};
use anyhow::{Context, bail};
use efc_bus::clock::now_ns;
use efc_bus::schema::{ControlCommand, ControlRequest, LoopStatus, MeasureRole};
use efc_bus::tap::Recorder;
use efc_bus::topics::{ControlIn, ControlOut, DmApplied, Frame, Measure, Status};
use efc_daemon::Mode;
use efc_io::fits::CardValue;
use efc_io::plot::{PALETTE, PlotOptions, Series, write_line_plot};
use efc_io::render::{Colormap, Scale, write_png};
use nalgebra::{DMatrix, DVector};
use std::fmt::Write as _;
use std::path::PathBuf;
use std::time::{Duration, Instant};

/// Arguments of `efcctl run`.
#[derive(clap::Args, Debug, Clone)]
pub struct RunArgs {
    #[command(flatten)]
    pub opts: BusOpts,
    /// Control iterations.
    #[arg(long, default_value_t = 10)]
    pub iterations: u64,
    /// What is sensed and nulled: the fibxel (fiber: the photodiode) or the
    /// camera's dark-hole pixels around the fiber (pixel: conventional EFC).
    #[arg(long, default_value = "fiber", value_parser = ["fiber", "pixel"])]
    pub mode: String,
    /// Run directory (created).
    #[arg(long)]
    pub out: PathBuf,
    /// Give up if the loop makes no progress for this long [s].
    #[arg(long, default_value_t = 120.0)]
    pub stall_s: f64,
}

/// One line of telemetry.
#[derive(Debug, Clone)]
pub struct Row {
    /// Iteration.
    pub iteration: u64,
    /// SMF NI measured.
    pub ni_smf: f64,
    /// Mean camera NI over the dark-hole pixels (NaN without a frame).
    pub ni_camera: f64,
    /// DM RMS [m].
    pub dm_rms_m: f64,
    /// DM P-V [m].
    pub dm_pv_m: f64,
    /// Seconds since the start.
    pub t_s: f64,
}

/// Runs the loop and writes the products; returns the telemetry.
pub fn run(a: &RunArgs) -> anyhow::Result<Vec<Row>> {
    let mode = match a.mode.as_str() {
        "fiber" => Mode::Fiber,
        "pixel" => Mode::Pixel,
        other => return Err(InputError(format!("unknown mode `{other}` (fiber or pixel)")).into()),
    };
    let config_path = a
        .opts
        .config
        .clone()
        .unwrap_or_else(|| PathBuf::from("config/hcst-t.toml"));
    let opts = BusOpts {
        config: Some(config_path.clone()),
        ..a.opts.clone()
    };
    let cfg = efc_config::Config::load(&config_path).map_err(|e| InputError(e.to_string()))?;
    // Following and recording the run, on the CPUs the bench gives it.
    efc_daemon::cpus::place("efcctl", &cfg.cpus);
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    std::fs::copy(&config_path, a.out.join("config.toml"))?;
    let bus = opts.open(&format!("efcctl-run-{}", std::process::id()))?;
    let file = std::fs::File::create(a.out.join("bus.efcrec"))?;
    let mut recorder = Recorder::new(&bus, std::io::BufWriter::new(file))?;
    let status = bus.msg_subscriber::<Status>()?;
    let frames = bus.subscriber::<Frame>()?;
    let measure = bus.msg_subscriber::<Measure>()?;
    let applied = bus.subscriber::<DmApplied>()?;
    let requests = bus.msg_publisher::<ControlIn>()?;
    let responses = bus.msg_subscriber::<ControlOut>()?;
    while status.receive()?.is_some() {}
    let seq = now_ns();
    requests.send(&ControlRequest {
        seq,
        iterations: a.iterations,
        command: ControlCommand::Start as u32,
        mode: efc_daemon::mode_to_wire(mode),
    })?;
    let t0 = Instant::now();
    let mut answered = false;
    while !answered {
        if let Some(r) = responses.receive()? {
            if r.request_seq == seq {
                let msg = r.message_str();
                if r.code != 0 {
                    bail!("the supervisor refused the run: {msg}");
                }
                answered = true;
            }
            continue;
        }
        if t0.elapsed() > Duration::from_secs(10) {
            bail!("no answer from efc-supervisor (is the instance up? `efcctl status`)");
        }
        responses.wait(Duration::from_millis(50))?;
    }
    println!(
        "{}: {} EFC over the bus, {} iterations (instance {})",
        cfg.bench.name,
        a.mode,
        a.iterations,
        bus.params().instance
    );
    let mut rows: Vec<Row> = Vec::new();
    // The PSF before: the last unprobed frame of iteration 0 (a saturated
    // one is retaken); after: the last unprobed frame. Frames are matched to
    // their requests; without the request, the first and the last frame.
    let mut roles = Roles::new();
    let mut first_frame: Option<FrameData> = None;
    let mut last_frame = None;
    let mut last_dm: Option<Vec<f64>> = None;
    let mut last_progress = Instant::now();
    // Ctrl-C pauses the loop (the supervisor holds its state); `efcctl
    // resume` continues it, `efcctl stop` ends it.
    let interrupted = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    {
        let flag = interrupted.clone();
        std::thread::spawn(move || {
            if let Ok(rt) = tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()
            {
                rt.block_on(async {
                    if tokio::signal::ctrl_c().await.is_ok() {
                        flag.store(true, std::sync::atomic::Ordering::SeqCst);
                    }
                });
            }
        });
    }
    // The supervisor holds the run: if it dies or restarts, the run is lost.
    let mut supervisor = efc_bus::Monitor::new(&bus)?;
    supervisor.watch("efc-supervisor", Duration::from_secs(1));
    let mut last_check = Instant::now();
    let mut lost: Option<String> = None;
    let done = loop {
        if last_check.elapsed() > Duration::from_millis(200) {
            last_check = Instant::now();
            if let Some(how) = supervisor_lost(&mut supervisor)? {
                lost = Some(lost_message(how, rows.last().map_or(0, |r| r.iteration), a));
                break true;
            }
        }
        recorder.poll()?;
        while let Some(r) = measure.receive()? {
            roles.insert(r.req_seq, (r.iteration, MeasureRole::from_u32(r.role)));
        }
        while let Some(f) = frames.receive()? {
            let frame = (*f.header(), f.payload().to_vec());
            keep_frame(frame, &roles, &mut first_frame, &mut last_frame);
        }
        while let Some(s) = applied.receive()? {
            last_dm = Some(s.payload().to_vec());
        }
        let mut finished = false;
        while let Some(s) = status.receive()? {
            if s.ni_smf.is_finite() {
                print_row(&s, t0);
                // A negative NI is no result: written as NaN (printed with why).
                let valid = |ni: f64| efc_wfsc::metrics::reportable_ni(ni).unwrap_or(f64::NAN);
                rows.push(Row {
                    iteration: s.iteration,
                    ni_smf: valid(s.ni_smf),
                    ni_camera: valid(s.ni_camera),
                    dm_rms_m: s.dm_rms_m,
                    dm_pv_m: s.dm_pv_m,
                    t_s: t0.elapsed().as_secs_f64(),
                });
                last_progress = Instant::now();
            }
            if efc_daemon::RunState::from_u32(s.state) == Some(efc_daemon::RunState::Idle) {
                // Without a row yet, an idle status may be an earlier
                // run's: the supervisor confirms.
                finished = !rows.is_empty()
                    || control(&bus, ControlCommand::Status)
                        .is_ok_and(|m| m.contains("state idle"));
            }
        }
        if finished {
            break true;
        }
        if interrupted.load(std::sync::atomic::Ordering::SeqCst) {
            break false;
        }
        if last_progress.elapsed() > Duration::from_secs_f64(a.stall_s) {
            bail!("no progress for {} s; see `efcctl status`", a.stall_s);
        }
        status.wait(Duration::from_millis(5))?;
    };
    // The final PSF is exposed with the last measurement: let it arrive.
    let t_wait = Instant::now();
    // An iteration restarted after a fault has two rows (both kept in
    // iterations.csv): completion is the last iteration's row.
    let done_iterations = rows.last().map_or(0, |r| r.iteration);
    let complete = rows.last().is_some_and(|r| r.iteration == a.iterations);
    while done && complete && last_frame.is_none() && t_wait.elapsed() < Duration::from_secs(5) {
        recorder.poll()?;
        while let Some(r) = measure.receive()? {
            roles.insert(r.req_seq, (r.iteration, MeasureRole::from_u32(r.role)));
        }
        while let Some(f) = frames.receive()? {
            let frame = (*f.header(), f.payload().to_vec());
            keep_frame(frame, &roles, &mut first_frame, &mut last_frame);
        }
        frames.wait(Duration::from_millis(20))?;
    }
    recorder.poll()?;
    let counts = recorder.counts().values().sum::<u64>();
    recorder.finish()?;
    write_products(a, &cfg, &rows, first_frame, last_frame, last_dm)?;
    if let Some(why) = lost {
        bail!(why);
    }
    if done && !complete {
        // Why the supervisor ended the run early.
        let why = control(&bus, ControlCommand::Status).unwrap_or_else(|e| e.to_string());
        // A supervisor terminated mid-run says "idle" as it exits, and the
        // one restarted in its place answers the status: the run was lost
        // with the first, and the message says so.
        if let Some(how) = supervisor_lost(&mut supervisor)? {
            bail!(lost_message(how, done_iterations, a));
        }
        let msg = format!(
            "the run ended after {} of {} iterations: {why} (products so far in {})",
            done_iterations,
            a.iterations,
            a.out.display()
        );
        if why.contains("stopped by the operator") {
            println!("{msg}");
        } else {
            bail!(msg);
        }
    }
    println!(
        "{} iterations in {:.1} s; wrote {} ({} messages recorded)",
        done_iterations,
        t0.elapsed().as_secs_f64(),
        a.out.display(),
        counts
    );
    if !done {
        let r = control(&bus, ControlCommand::Pause)?;
        println!(
            "interrupted: {r}; `efcctl resume` continues the run, `efcctl stop` ends it (products so far in {})",
            a.out.display()
        );
    }
    Ok(rows)
}

/// Iteration and role of each measurement request, by `req_seq`.
type Roles = std::collections::BTreeMap<u64, (u64, Option<MeasureRole>)>;
/// A frame's header and pixels [ADU].
type FrameData = (efc_bus::schema::FrameHeader, Vec<f32>);

/// Keeps `frame` as the PSF before (an unprobed frame of iteration 0) or
/// after (a later unprobed frame); by arrival when its request is unknown.
/// "restarted" or "died" if the supervisor watched by `mon` did since the
/// run started.
fn supervisor_lost(mon: &mut efc_bus::Monitor) -> anyhow::Result<Option<&'static str>> {
    Ok(mon
        .poll()?
        .into_iter()
        .find(|d| d.name == "efc-supervisor")
        .and_then(|d| {
            if d.restarts > 0 {
                Some("restarted")
            } else if d.liveness == efc_bus::Liveness::Dead {
                Some("died")
            } else {
                None
            }
        }))
}

/// Why a run whose supervisor was lost (`how`) after `done` iterations ended.
fn lost_message(how: &str, done: u64, a: &RunArgs) -> String {
    format!(
        "efc-supervisor {how} during the run after {done} of {} iterations: the run is lost \
         (the DM writer put the DM in its safe state); products so far in {}",
        a.iterations,
        a.out.display()
    )
}

fn keep_frame(
    frame: FrameData,
    roles: &Roles,
    first: &mut Option<FrameData>,
    last: &mut Option<FrameData>,
) {
    match roles.get(&frame.0.req_seq) {
        Some((0, Some(MeasureRole::Unprobed))) => *first = Some(frame),
        Some((_, Some(MeasureRole::Unprobed))) => *last = Some(frame),
        Some(_) => {}
        None if first.is_none() => *first = Some(frame),
        None => *last = Some(frame),
    }
}

fn print_row(s: &LoopStatus, t0: Instant) {
    use efc_wfsc::metrics::{InvalidNi, reportable_ni};
    let camera = match reportable_ni(s.ni_camera) {
        Ok(ni) => format!("  camera NI {ni:.3e}"),
        Err(InvalidNi::NonFinite(_)) => String::new(),
        Err(e) => format!("  camera NI invalid, {e}"),
    };
    let smf = match reportable_ni(s.ni_smf) {
        Ok(ni) => format!("{ni:.3e}"),
        Err(e) => format!("invalid, {e}"),
    };
    println!(
        "it {:3}  SMF NI {smf}{camera}  DM rms {:6.2} nm  t {:7.2} s",
        s.iteration,
        s.dm_rms_m * 1e9,
        t0.elapsed().as_secs_f64()
    );
}

fn write_products(
    a: &RunArgs,
    cfg: &efc_config::Config,
    rows: &[Row],
    before: Option<(efc_bus::schema::FrameHeader, Vec<f32>)>,
    after: Option<(efc_bus::schema::FrameHeader, Vec<f32>)>,
    dm: Option<Vec<f64>>,
) -> anyhow::Result<()> {
    let mut csv = String::from("iteration,smf_ni,camera_ni,dm_rms_nm,dm_pv_nm,t_s\n");
    for r in rows {
        writeln!(
            csv,
            "{},{:e},{:e},{},{},{}",
            r.iteration,
            r.ni_smf,
            r.ni_camera,
            r.dm_rms_m * 1e9,
            r.dm_pv_m * 1e9,
            r.t_s
        )?;
    }
    std::fs::write(a.out.join("iterations.csv"), csv)?;
    if !rows.is_empty() {
        let mut series = vec![Series {
            label: "SMF NI (photodiode)".into(),
            x: rows.iter().map(|r| r.iteration as f64).collect(),
            y: rows.iter().map(|r| r.ni_smf.max(1e-30)).collect(),
            color: PALETTE[0],
            marker: true,
        }];
        let cam: Vec<&Row> = rows.iter().filter(|r| r.ni_camera.is_finite()).collect();
        if !cam.is_empty() {
            series.push(Series {
                label: "camera NI (dark-hole mean)".into(),
                x: cam.iter().map(|r| r.iteration as f64).collect(),
                y: cam.iter().map(|r| r.ni_camera.max(1e-30)).collect(),
                color: PALETTE[1],
                marker: true,
            });
        }
        let opts = PlotOptions {
            width: 800,
            height: 560,
            title: format!("{}: {} EFC over the bus", cfg.bench.name, a.mode),
            x_label: "iteration".into(),
            y_label: "normalized intensity".into(),
            log_y: true,
        };
        write_line_plot(&a.out.join("ni.png"), &series, &opts)?;
    }
    let bench =
        efc_optics::Bench::new(&cfg.optics, &efc_optics::Band::mono(cfg.optics.lambda0_nm))?;
    if let Some(u) = dm {
        let surface = bench.dm().surface(&DVector::from_column_slice(&u));
        let nm = surface.map(|v| v * 1e9);
        write_fits(
            &a.out.join("dm.fits"),
            &nm,
            &[card("BUNIT", CardValue::Str("nm".into()), "DM surface")],
        )?;
        let max_abs = nm.amax().max(1e-3);
        write_png(
            &a.out.join("dm.png"),
            &to_image(&nm),
            Scale::SymmetricLinear { max_abs },
            Colormap::Diverging,
            &[],
            4,
        )?;
    }
    let cam = efc_hw::detectors::CameraModel::new(cfg.plant.camera.as_ref(), cfg.camera.exposure_s);
    for (name, frame) in [("psf_before", before), ("psf_after", after)] {
        let Some((h, px)) = frame else { continue };
        let n = h.width as usize;
        let e_peak = cam.electrons_at_peak(h.exposure_s);
        let off = cam.offset_adu();
        let img = DMatrix::from_fn(n, n, |i, j| (px[i * n + j] as f64 - off) / e_peak);
        crate::simulate::save_psf(&a.out, name, &bench, &img)?;
    }
    Ok(())
}

/// Arguments of `efcctl demo`.
#[derive(clap::Args, Debug, Clone)]
pub struct DemoArgs {
    /// Bench configuration.
    #[arg(long, default_value = "config/hcst-t.toml")]
    pub config: PathBuf,
    /// Control iterations.
    #[arg(long, default_value_t = 10)]
    pub iterations: u64,
    /// Run directory.
    #[arg(long, default_value = "runs/demo")]
    pub out: PathBuf,
    /// Instance name (default: the config's).
    #[arg(long)]
    pub instance: Option<String>,
    /// iceoryx2 prefix (default: the config's).
    #[arg(long)]
    pub prefix: Option<String>,
    /// What is sensed and nulled: fiber (the photodiode) or pixel (the
    /// camera's dark hole around the fiber).
    #[arg(long, default_value = "fiber", value_parser = ["fiber", "pixel"])]
    pub mode: String,
}

/// `efcctl demo`: `up`, `run`, `down` (always down, even if the run fails).
pub fn demo(a: &DemoArgs) -> anyhow::Result<()> {
    let exe = std::env::current_exe().context("locating efcctl")?;
    let mut bus_args = vec!["--config".to_string(), a.config.display().to_string()];
    if let Some(i) = &a.instance {
        bus_args.extend(["--instance".into(), i.clone()]);
    }
    if let Some(p) = &a.prefix {
        bus_args.extend(["--prefix".into(), p.clone()]);
    }
    let status = std::process::Command::new(&exe)
        .arg("up")
        .args(&bus_args)
        .status()?;
    if !status.success() {
        let _ = std::process::Command::new(&exe)
            .arg("down")
            .args(&bus_args)
            .status();
        bail!("efcctl up failed ({status})");
    }
    let result = run(&RunArgs {
        opts: BusOpts {
            config: Some(a.config.clone()),
            instance: a.instance.clone(),
            prefix: a.prefix.clone(),
            root: None,
        },
        iterations: a.iterations,
        mode: a.mode.clone(),
        out: a.out.clone(),
        stall_s: 120.0,
    });
    let down = std::process::Command::new(&exe)
        .arg("down")
        .args(&bus_args)
        .status()?;
    let rows = result?;
    if !down.success() {
        bail!("efcctl down failed ({down})");
    }
    if let (Some(f), Some(l)) = (rows.first(), rows.last()) {
        println!(
            "demo: SMF NI {:.2e} → {:.2e} ({:.0}× in {} iterations)",
            f.ni_smf,
            l.ni_smf,
            f.ni_smf / l.ni_smf,
            l.iteration
        );
        if f.ni_camera.is_finite() && l.ni_camera.is_finite() {
            println!(
                "demo: camera dark-hole NI {:.2e} → {:.2e} ({:.0}×)",
                f.ni_camera,
                l.ni_camera,
                f.ni_camera / l.ni_camera
            );
        }
    }
    Ok(())
}

/// Sends one control request to the supervisor and returns its answer.
pub fn control(bus: &efc_bus::Bus, command: ControlCommand) -> anyhow::Result<String> {
    let requests = bus.msg_publisher::<ControlIn>()?;
    let responses = bus.msg_subscriber::<ControlOut>()?;
    let seq = now_ns();
    requests.send(&ControlRequest {
        seq,
        iterations: 0,
        command: command as u32,
        mode: 0,
    })?;
    let t0 = Instant::now();
    loop {
        while let Some(r) = responses.receive()? {
            if r.request_seq == seq {
                let msg = r.message_str();
                let state = efc_daemon::RunState::from_u32(r.state)
                    .map_or("unknown".to_string(), |s| format!("{s:?}").to_lowercase());
                if r.code != 0 {
                    bail!(
                        "the supervisor refused {command:?}: {msg} (state {state}, iteration {})",
                        r.iteration
                    );
                }
                return Ok(format!("{msg}; state {state}, iteration {}", r.iteration));
            }
        }
        if t0.elapsed() > Duration::from_secs(5) {
            bail!("no answer from efc-supervisor (is the instance up? `efcctl status`)");
        }
        responses.wait(Duration::from_millis(50))?;
    }
}

/// Arguments of `efcctl pause`, `resume`, `stop`.
#[derive(clap::Args, Debug, Clone)]
pub struct ControlArgs {
    #[command(flatten)]
    pub opts: BusOpts,
}

/// `efcctl pause|resume|stop`.
pub fn control_cmd(a: &ControlArgs, command: ControlCommand) -> anyhow::Result<()> {
    let opts = BusOpts {
        config: Some(
            a.opts
                .config
                .clone()
                .unwrap_or_else(|| PathBuf::from("config/hcst-t.toml")),
        ),
        ..a.opts.clone()
    };
    let bus = opts.open(&format!("efcctl-control-{}", std::process::id()))?;
    println!("{}", control(&bus, command)?);
    Ok(())
}
