//! How long the loop's models take to build (wall time, median of 5, after
//! one warm-up): the bench (`Bench::new`: the vortex's convolution kernel,
//! the fiber modes, the camera), the vortex kernel alone, and the loop's
//! model (`LoopModel::new`: the bench plus the sensed elements' pupil-plane
//! modes) in fiber and pixel mode, at λ0 and over the broad band, for the
//! configuration file's `[optics]` and `[control]`.
//!
//! The independent parts of a build run on every core the process may use
//! (`efc_optics::par`); `taskset -c 0` gives one.
//!
//! Run: `cargo run --release -p efc-wfsc --example time_models [-- config/hcst-t.toml]`

use efc_optics::{Band, BandParams, Bench, BenchParams, Vortex};
use efc_wfsc::engine::LoopModel;
use efc_wfsc::sim::{ControlParams, Mode};
use std::time::Instant;

/// Median wall time [s] of `f` over 5 runs after one warm-up.
fn median(mut f: impl FnMut()) -> f64 {
    f();
    let mut t: Vec<f64> = (0..5)
        .map(|_| {
            let t0 = Instant::now();
            f();
            t0.elapsed().as_secs_f64()
        })
        .collect();
    t.sort_by(f64::total_cmp);
    t[2]
}

fn run() -> Result<(), String> {
    let path = std::env::args()
        .nth(1)
        .unwrap_or_else(|| "config/hcst-t.toml".into());
    let text = std::fs::read_to_string(&path).map_err(|e| format!("{path}: {e}"))?;
    let t: toml::Table = toml::from_str(&text).map_err(|e| format!("{path}: {e}"))?;
    let get = |k: &str| t.get(k).cloned().ok_or(format!("{path}: no [{k}]"));
    let p: BenchParams = get("optics")?
        .try_into()
        .map_err(|e| format!("[optics]: {e}"))?;
    let c: ControlParams = get("control")?
        .try_into()
        .map_err(|e| format!("[control]: {e}"))?;
    let broad: BandParams = get("bands")?
        .get("broad")
        .cloned()
        .ok_or("no [bands.broad]")?
        .try_into()
        .map_err(|e| format!("[bands.broad]: {e}"))?;
    let broad = broad.resolve().map_err(|e| e.to_string())?;
    let mono = Band::mono(p.lambda0_nm);
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    println!(
        "{path}, N = {}, {threads} thread(s); median wall time [s] of 5:",
        p.pupil_samples
    );
    let grid = *Bench::new(&p, &mono).map_err(|e| e.to_string())?.grid();
    let vortex = median(|| drop(Vortex::new(&p.coronagraph.vortex, grid)));
    println!("  vortex convolution kernel        {vortex:.3}");
    for (name, band) in [("λ0", &mono), ("broad", &broad)] {
        let bench = median(|| drop(Bench::new(&p, band)));
        println!("  bench, {name:<6}                   {bench:.3}");
        for mode in [Mode::Fiber, Mode::Pixel] {
            let m = median(|| drop(LoopModel::new(&p, band, &c, mode)));
            println!("  loop model, {name:<6} {:<5}        {m:.3}", mode.name());
        }
    }
    Ok(())
}

fn main() {
    if let Err(e) = run() {
        eprintln!("time_models: {e}");
        std::process::exit(2);
    }
}
