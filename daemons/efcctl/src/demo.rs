//! `efcctl demo`: `up`, `run`, `down` on the simulated HCST-T bench.

use crate::bus::BusOpts;
use crate::run::{RunArgs, run};
use anyhow::{Context, bail};
use std::path::{Path, PathBuf};

/// Arguments of `efcctl demo`.
#[derive(clap::Args, Debug, Clone)]
pub struct DemoArgs {
    /// Bench configuration.
    #[arg(long, default_value = "config/hcst-t.toml")]
    pub config: PathBuf,
    /// Control iterations.
    #[arg(long, default_value_t = 10, allow_negative_numbers = true, value_parser = crate::flags::count_in(0..=crate::flags::MAX_ITERATIONS))]
    pub iterations: u64,
    /// Run directory (default `runs/demo`, which each demo replaces: the
    /// earlier demo's products are removed first). Another directory must
    /// be new or empty unless `--force`, as for `efcctl run`.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Take a non-empty `--out`, replacing the earlier run's products.
    #[arg(long)]
    pub force: bool,
    /// Instance name (default: the config's).
    #[arg(long)]
    pub instance: Option<String>,
    /// iceoryx2 prefix (default: the config's).
    #[arg(long)]
    pub prefix: Option<String>,
    /// What is sensed and nulled: fiber (the photodiode) or pixel (the
    /// camera's dark hole around the fiber).
    #[arg(long, value_enum, default_value_t = efc_wfsc::sim::Mode::Fiber)]
    pub mode: efc_wfsc::sim::Mode,
    /// The light: `mono` (the configuration as it is) or `broad`: the
    /// simulated bench shines `[bands.broad]` and a spectrometer behind
    /// the fiber reads each of its wavelengths (the configuration with
    /// `[bands] light = "broad"` and `[photodiode] backend =
    /// "sim-spectrometer"`, written to the run directory as
    /// `demo-config.toml`), so the loop controls every wavelength; a
    /// configuration whose photodiode already reads several wavelengths
    /// (`"sim-filter"`) keeps it.
    #[arg(long, value_enum, default_value_t = efc_config::BandKind::Mono)]
    pub band: efc_config::BandKind,
}

/// The configuration of a broadband demo, derived from `config` and
/// written into the run directory `out`: its path.
fn broadband_config(config: &Path, out: &Path) -> anyhow::Result<PathBuf> {
    let mut t = efc_config::derived_table(config)?;
    let bands = t
        .entry("bands")
        .or_insert_with(|| toml::Value::Table(Default::default()));
    if let Some(b) = bands.as_table_mut() {
        b.insert("light".into(), "broad".into());
    }
    let pd = t
        .entry("photodiode")
        .or_insert_with(|| toml::Value::Table(Default::default()));
    // A detector of several wavelengths the configuration names (a
    // filter) is kept; a photodiode of one band becomes the spectrometer.
    let mut backend = efc_hw::devices::SIM_SPECTROMETER_BACKEND.to_string();
    if let Some(p) = pd.as_table_mut() {
        if let Some(own) = (p.get("backend").and_then(|v| v.as_str()))
            .filter(|b| efc_hw::devices::is_spectrometer(b))
        {
            backend = own.to_string();
        }
        p.insert("backend".into(), backend.clone().into());
    }
    let path = out.join("demo-config.toml");
    let text = format!(
        "# efcctl demo --band broad: {} with the broad band's light, read by `{backend}`.\n{}",
        config.display(),
        toml::to_string(&t)?
    );
    std::fs::write(&path, text).with_context(|| format!("writing {}", path.display()))?;
    // Checked now: a configuration that cannot run is refused before `up`.
    efc_config::Config::load(&path)?;
    Ok(path)
}

/// `efcctl demo`: `up`, `run`, `down` (always down, even if the run fails).
pub fn demo(a: &DemoArgs) -> anyhow::Result<()> {
    // The run directory is checked before anything starts.
    let (out, force) = match &a.out {
        Some(o) => (o.clone(), a.force),
        None => (PathBuf::from("runs/demo"), true),
    };
    efc_runs::rundir::prepare(Some(&out), force, Path::new("runs"), 0)?;
    let config = match a.band {
        efc_config::BandKind::Mono => a.config.clone(),
        efc_config::BandKind::Broad => broadband_config(&a.config, &out)?,
    };
    let exe = std::env::current_exe().context("locating efcctl")?;
    let t0 = std::time::Instant::now();
    let mut bus_args = vec!["--config".to_string(), config.display().to_string()];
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
    let t_up = t0.elapsed().as_secs_f64();
    let result = run(&RunArgs {
        opts: BusOpts {
            config: Some(config.clone()),
            instance: a.instance.clone(),
            prefix: a.prefix.clone(),
            root: None,
        },
        iterations: a.iterations,
        mode: a.mode,
        out: Some(out.clone()),
        // The directory was prepared above (it holds the broadband
        // configuration just written).
        force: force || a.band == efc_config::BandKind::Broad,
        stall_s: 120.0,
        json: false,
    });
    let t_run = t0.elapsed().as_secs_f64();
    let down = std::process::Command::new(&exe)
        .arg("down")
        .args(&bus_args)
        .status()?;
    let t_all = t0.elapsed().as_secs_f64();
    let rows = result?;
    if !down.success() {
        bail!("efcctl down failed ({down})");
    }
    print_gain(&rows);
    // The loop's wall time against the physics it waited for.
    let settle_s = efc_config::Config::load(&config).map(|c| c.dm.settle_ms * 1e-3);
    match settle_s.map(|s| efc_runs::budget::of_run(&out, s)) {
        Ok(Ok(b)) => println!("demo: {}", b.line()),
        Ok(Err(e)) => eprintln!("demo: no time budget: {e}"),
        Err(e) => eprintln!("demo: no time budget: {e}"),
    }
    println!(
        "demo: {t_all:.2} s in all: up {t_up:.2} s, run {:.2} s, down {:.2} s",
        t_run - t_up,
        t_all - t_run
    );
    Ok(())
}

/// The run's NI gain, SMF and (when measured) camera, from its first and
/// last rows.
fn print_gain(rows: &[efc_runs::bus_run::Row]) {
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
}
