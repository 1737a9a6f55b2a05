//! efc's side of the HCIPy comparison (`bench/hcipy_compare.py`): medians of
//! the wall time (`wall_s`) and of the thread's CPU time (`cpu_s`), on one
//! thread, of the four computations the script also times in HCIPy, on the
//! bench of a configuration file at λ0:
//!
//! * `propagation`: DM command → surface → pupil field → vortex → fibxel
//!   (the Lyot stop and the fiber overlap through the precomputed Lyot mode);
//! * `fibxel_floor`: the same fibxel without a propagation — DM surface,
//!   pupil phasor and the inner product with the fiber's pupil-plane mode
//!   (`efc_optics::FiberFloor`), as the plant, model and estimator compute
//!   it where no image is needed;
//! * `camera_image`: the same plus the Lyot stop, the MFT onto the camera
//!   grid and |E|²;
//! * `jacobian`: the fibxel Jacobian at a DM command by efc's adjoint
//!   method (surface, pupil field, `Bench::fibxel_jacobian`, all actuators;
//!   the pupil-plane mode is made once when the bench is built);
//! * `iteration`: one fiber-EFC iteration with the configured probe pairs
//!   on the model (`engine::LoopModel`): relinearisation (Jacobian of the
//!   controlled actuators and its SVD), the unprobed and 2·pairs probed
//!   fibxels (at the floor, as the loop's model evaluates them), the probe
//!   plan, the pairwise estimate and the EFC step.
//!
//! It also evaluates the aberration-free bench at the same DM command, the
//! numbers the script checks HCIPy against: SMF NI, the camera image over the
//! non-coronagraphic peak (its sum and the pixel nearest the fiber), the
//! Jacobian's norm over √P0, the coupling P0 / total power, and the flat-DM
//! floor.
//! Everything is printed as one JSON object (times in seconds).
//!
//! Run: `cargo run --release -p efc-wfsc --example time_optics -- --config
//! config/hcst-t.toml --pupil-samples 128 [--repeats 15] [--warmup 3]`

use efc_optics::{Aberrations, Band, Bench, BenchParams, FiberFloor};
use efc_wfsc::engine::LoopModel;
use efc_wfsc::estimator::{Estimator, Measurement, PairwiseEstimator, Sign, Step};
use efc_wfsc::sim::{ControlParams, Mode};
use nalgebra::DVector;
use std::hint::black_box;
use std::time::Instant;

struct Args {
    config: String,
    pupil_samples: Option<usize>,
    repeats: usize,
    warmup: usize,
}

const USAGE: &str =
    "usage: time_optics --config FILE [--pupil-samples N] [--repeats R] [--warmup W]";

fn parse_args() -> Result<Args, String> {
    let mut args = Args {
        config: "config/hcst-t.toml".into(),
        pupil_samples: None,
        repeats: 15,
        warmup: 3,
    };
    let mut it = std::env::args().skip(1);
    while let Some(a) = it.next() {
        let mut value = |name: &str| it.next().ok_or(format!("{name} needs a value"));
        let number = |name: &str, v: String| {
            v.parse::<usize>()
                .map_err(|e| format!("{name}: {e} ({v:?})"))
        };
        match a.as_str() {
            "--config" => args.config = value("--config")?,
            "--pupil-samples" => args.pupil_samples = Some(number(&a, value("--pupil-samples")?)?),
            "--repeats" => args.repeats = number(&a, value("--repeats")?)?.max(1),
            "--warmup" => args.warmup = number(&a, value("--warmup")?)?,
            "-h" | "--help" => return Err(USAGE.into()),
            other => return Err(format!("unknown argument {other:?}\n{USAGE}")),
        }
    }
    Ok(args)
}

/// This thread's CPU time [s] (CLOCK_THREAD_CPUTIME_ID).
fn thread_cpu_s() -> f64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes one timespec through a valid pointer.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    if rc != 0 {
        return f64::NAN;
    }
    ts.tv_sec as f64 + ts.tv_nsec as f64 * 1e-9
}

fn median(mut t: Vec<f64>) -> f64 {
    t.sort_by(f64::total_cmp);
    let m = t.len() / 2;
    if t.len() % 2 == 1 {
        t[m]
    } else {
        0.5 * (t[m - 1] + t[m])
    }
}

/// Medians of the wall time and of this thread's CPU time [s] of `repeats`
/// runs of `f` after `warmup` runs.
fn median_time<T>(warmup: usize, repeats: usize, mut f: impl FnMut() -> T) -> (f64, f64) {
    for _ in 0..warmup {
        black_box(f());
    }
    let (wall, cpu): (Vec<f64>, Vec<f64>) = (0..repeats)
        .map(|_| {
            let (t0, c0) = (Instant::now(), thread_cpu_s());
            black_box(f());
            (t0.elapsed().as_secs_f64(), thread_cpu_s() - c0)
        })
        .unzip();
    (median(wall), median(cpu))
}

/// The DM command both codes use [m]: u_k = 1 nm · sin(0.37 k) (k = row·n + col).
fn command(n_act: usize) -> DVector<f64> {
    DVector::from_fn(n_act, |k, _| 1e-9 * (0.37 * k as f64).sin())
}

/// The first fiber's x position [λ0/D].
fn fiber_x(params: &BenchParams) -> f64 {
    params.fibers[0].position_lam0_d[0]
}

fn run() -> Result<(), String> {
    let args = parse_args()?;
    let text = std::fs::read_to_string(&args.config)
        .map_err(|e| format!("reading {}: {e}", args.config))?;
    let table: toml::Table = toml::from_str(&text).map_err(|e| format!("{}: {e}", args.config))?;
    let section = |k: &str| {
        table
            .get(k)
            .cloned()
            .ok_or(format!("{}: no [{k}] table", args.config))
    };
    let mut params: BenchParams = section("optics")?
        .try_into()
        .map_err(|e| format!("[optics]: {e}"))?;
    let control: ControlParams = section("control")?
        .try_into()
        .map_err(|e| format!("[control]: {e}"))?;
    if let Some(n) = args.pupil_samples {
        params.pupil_samples = n;
    }
    let band = Band::mono(params.lambda0_nm);
    let (w, r) = (args.warmup, args.repeats);

    // The configured (aberrated) bench, as the loop's model.
    let engine =
        LoopModel::new(&params, &band, &control, Mode::Fiber).map_err(|e| e.to_string())?;
    let bench = engine.bench();
    let n_act = bench.dm().n_actuators();
    let u = command(n_act);

    let propagation = median_time(w, r, || {
        let s = bench.dm().surface(&u);
        bench.propagate(0, &s).fibxels[0]
    });
    let floor = FiberFloor::new(bench);
    let fibxel_floor = median_time(w, r, || {
        let s = bench.dm().surface(&u);
        floor.channel_values(0, &s, [0.0, 0.0]).map(|x| x[0])
    });
    let camera_image = median_time(w, r, || {
        let s = bench.dm().surface(&u);
        let out = bench.propagate(0, &s);
        bench.camera_field(0, &out.lyot).intensity()
    });
    let jacobian = median_time(w, r, || {
        let e = bench.pupil_field(0, &bench.dm().surface(&u));
        bench.fibxel_jacobian(0, &e)
    });
    let p0 = bench.channels()[0].p0;
    let intensities = |cmd: &DVector<f64>| -> Vec<f64> {
        let s = bench.dm().surface(cmd);
        engine
            .element_values(0, &s)
            .iter()
            .map(|x| x.norm_sqr())
            .collect()
    };
    let one_iteration = || -> Result<DVector<f64>, String> {
        let mut lin = engine.linearize(&u).map_err(|e| e.to_string())?;
        let i0 = intensities(&u);
        let plan = engine.probe_plan(&lin.blocks[0], &i0);
        let mut est = PairwiseEstimator::new(i0.len(), plan.shapes.len());
        est.begin(plan.responses.clone());
        est.update(&Measurement::Intensity {
            step: Step::Unprobed,
            values: i0,
        })
        .map_err(|e| e.to_string())?;
        for k in 0..plan.shapes.len() {
            for (sign, f) in [(Sign::Plus, 1.0), (Sign::Minus, -1.0)] {
                let values = intensities(&(&u + plan.probe(k, f)));
                est.update(&Measurement::Intensity {
                    step: Step::Probe { k, sign },
                    values,
                })
                .map_err(|e| e.to_string())?;
            }
        }
        let xhat = est.estimate().map_err(|e| e.to_string())?.field;
        let up = engine
            .control_step(&mut lin, &u, &xhat, 0)
            .map_err(|e| e.to_string())?;
        Ok(up.command)
    };
    // One checked run, then the timed ones.
    let next = one_iteration()?;
    let ni_before = intensities(&u)[0] / p0;
    let ni_after = intensities(&next)[0] / p0;
    let iteration = median_time(w, r, || one_iteration().map(|c| c[0]).unwrap_or(f64::NAN));

    // The physical check: the aberration-free bench at the same command.
    let clean = Bench::with_aberrations(&params, &band, &Aberrations::none(params.pupil_samples))
        .map_err(|e| e.to_string())?;
    let ch = &clean.channels()[0];
    let s = clean.dm().surface(&u);
    let out = clean.propagate(0, &s);
    let image = clean.camera_field(0, &out.lyot).intensity() / ch.peak;
    let half = params.camera.n_pixels / 2;
    let fiber_px = (
        half,
        (half as f64 + fiber_x(&params) * params.camera.pixels_per_lam0_d).round() as usize,
    );
    let e = clean.pupil_field(0, &s);
    let jac = clean.fibxel_jacobian(0, &e);
    let illum = clean.dm().illuminated(clean.pupil());
    let jac_norm = |keep: &dyn Fn(usize) -> bool| -> f64 {
        (0..n_act)
            .filter(|&k| keep(k))
            .map(|k| jac[(0, k)].norm_sqr())
            .sum::<f64>()
            .sqrt()
            / ch.p0.sqrt()
    };
    let flat = clean.propagate(0, &clean.dm().surface(&DVector::zeros(n_act)));
    let floor = flat.fibxels[0].norm_sqr() / ch.p0;
    let x = out.fibxels[0] / ch.p0.sqrt();
    let controlled = engine.controlled().len();

    let fiber = params.fibers[0].position_lam0_d;
    let controlled_list: Vec<String> = engine.controlled().iter().map(|k| k.to_string()).collect();
    println!(
        "{{\"code\": \"efc\", \"pupil_samples\": {n}, \"wavelengths_nm\": [{wl}], \
         \"dm_actuators\": {n_act}, \"controlled_actuators\": {controlled}, \"controlled\": [{cl}], \"fibers\": {nf}, \
         \"fiber_lam0_d\": [{fx}, {fy}], \"camera_pixels\": {np}, \
         \"vortex\": {{\"charge\": {charge}, \"fft_pad\": {pad}, \"levels\": {lv}, \
         \"window_samples\": {ws}, \"level_scaling\": {ls}}}, \
         \"probe_pairs\": {pairs}, \"warmup\": {w}, \"repeats\": {r}, \
         \"wall_s\": {{\"propagation\": {:e}, \"fibxel_floor\": {:e}, \"camera_image\": {:e}, \
         \"jacobian\": {:e}, \"iteration\": {:e}}}, \"cpu_s\": {{\"propagation\": {:e}, \
         \"fibxel_floor\": {:e}, \"camera_image\": {:e}, \"jacobian\": {:e}, \"iteration\": {:e}}}, \
         \"iteration_smf_ni\": [{ni_before:e}, {ni_after:e}], \
         \"check\": {{\"command\": \"u_k = 1 nm sin(0.37 k)\", \"smf_ni\": {smf:e}, \
         \"fibxel_over_sqrt_p0\": [{xr:e}, {xi:e}], \"camera_sum_ni\": {cs:e}, \
         \"camera_fiber_pixel_ni\": {cp:e}, \"jacobian_norm_over_sqrt_p0_per_m\": {jn:e}, \
         \"jacobian_norm_illuminated_over_sqrt_p0_per_m\": {jni:e}, \
         \"coupling\": {cpl:e}, \"flat_floor_smf_ni\": {floor:e}}}}}",
        propagation.0,
        fibxel_floor.0,
        camera_image.0,
        jacobian.0,
        iteration.0,
        propagation.1,
        fibxel_floor.1,
        camera_image.1,
        jacobian.1,
        iteration.1,
        n = params.pupil_samples,
        wl = params.lambda0_nm,
        nf = params.fibers.len(),
        fx = fiber[0],
        fy = fiber[1],
        np = params.camera.n_pixels,
        charge = params.coronagraph.vortex.charge,
        pad = params.coronagraph.vortex.fft_pad,
        lv = params.coronagraph.vortex.levels,
        ws = params.coronagraph.vortex.window_samples,
        ls = params.coronagraph.vortex.level_scaling,
        pairs = engine.pairs(),
        cl = controlled_list.join(", "),
        smf = out.fibxels[0].norm_sqr() / ch.p0,
        xr = x.re,
        xi = x.im,
        cs = image.sum(),
        cp = image[fiber_px],
        jn = jac_norm(&|_| true),
        jni = jac_norm(&|k| illum[k]),
        cpl = ch.p0 / ch.total_power,
    );
    Ok(())
}

fn main() {
    if let Err(e) = run() {
        eprintln!("time_optics: {e}");
        std::process::exit(2);
    }
}
