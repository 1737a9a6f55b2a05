//! `efcctl simulate`'s runs: the closed loop of efc-wfsc in one process on
//! a bench configuration ([`closed_loop`]: its settings, its directory with
//! `config.toml` and `run.txt`, the run and its products through
//! [`crate::sim_run`]), the maintenance of its null on a drifting bench
//! ([`maintain`]), and the tip-tilt study after its null ([`tiptilt`]).

use crate::RunsError;
use crate::sim_run;
use efc_config::{BandKind, Config};
use efc_optics::Band;
use efc_wfsc::model_report::camera_ni;
use efc_wfsc::sim::maintain::{HoldKind, MaintainSettings};
use efc_wfsc::sim::{
    EstimatorKind, IterationRecord, Mode, PlantParams, Readout, SimSettings, Simulation,
};
use nalgebra::DVector;
use std::path::PathBuf;

/// What the operator asked of a simulated run (with the `clap` feature,
/// `efcctl simulate`'s flags: each doc line is a flag's help).
#[derive(Clone, Debug)]
#[cfg_attr(feature = "clap", derive(clap::Args))]
pub struct LoopRequest {
    /// Bench configuration file (TOML).
    #[cfg_attr(feature = "clap", arg(long))]
    pub config: PathBuf,
    /// Sense and null the fibxels (fiber) or camera pixels in a dark hole (pixel).
    #[cfg_attr(feature = "clap", arg(long, value_enum, default_value_t = Mode::Fiber))]
    pub mode: Mode,
    /// Field estimator.
    #[cfg_attr(feature = "clap", arg(long, value_enum, default_value_t = EstimatorKind::Pairwise))]
    pub estimator: EstimatorKind,
    /// Number of control iterations.
    #[cfg_attr(feature = "clap", arg(long, default_value_t = 10))]
    pub iterations: usize,
    /// Light the truth is evaluated in.
    #[cfg_attr(feature = "clap", arg(long, value_enum, default_value_t = BandKind::Mono))]
    pub band: BandKind,
    /// Wavelengths the Jacobian spans (and the estimator's spectral channels).
    #[cfg_attr(feature = "clap", arg(long, value_enum, default_value_t = BandKind::Mono))]
    pub control_band: BandKind,
    /// Seed of the noise and of the actuator gain errors.
    #[cfg_attr(feature = "clap", arg(long, default_value_t = 1))]
    pub seed: u64,
    /// Ignore [plant]: truth = model, noiseless.
    #[cfg_attr(feature = "clap", arg(long))]
    pub ideal_plant: bool,
    /// Output directory (created).
    #[cfg_attr(feature = "clap", arg(long))]
    pub out: PathBuf,
    /// Maintenance iterations after the dig (the null held while
    /// `[plant.drift]` drifts the truth; 0: none).
    #[cfg_attr(feature = "clap", arg(long, default_value_t = 0))]
    pub maintain: usize,
    /// How the null is held during maintenance.
    #[cfg_attr(feature = "clap", arg(long, value_enum, default_value_t = HoldKind::Ekf))]
    pub hold: HoldKind,
    /// Probed DM states per EKF maintenance iteration besides the unprobed one (0: none, a dither on the control command; 1 or 2; 2, 4 or 6 with [control.hold] pair_differences).
    #[cfg_attr(feature = "clap", arg(long, default_value_t = 1))]
    pub hold_probes: usize,
    /// Field drift per step the maintenance EKF assumes [model power units] (default: the model's, from [plant.drift]).
    #[cfg_attr(feature = "clap", arg(long))]
    pub drift_var: Option<f64>,
}

impl LoopRequest {
    /// The text of `run.txt`: one `key value` line per setting (the
    /// maintenance's only with `maintain` > 0).
    pub fn run_txt(&self) -> String {
        let mut s = format!(
            "mode {}\nestimator {}\niterations {}\nband {}\ncontrol_band {}\nseed {}\nideal_plant {}\n",
            self.mode,
            self.estimator,
            self.iterations,
            self.band,
            self.control_band,
            self.seed,
            self.ideal_plant
        );
        if self.maintain > 0 {
            let var = self
                .drift_var
                .map_or("model".to_string(), |v| format!("{v:e}"));
            s += &format!(
                "maintain {}\nhold {}\nhold_probes {}\ndrift_var {var}\n",
                self.maintain, self.hold, self.hold_probes
            );
        }
        s
    }

    /// The maintenance phase's settings.
    pub fn maintain_settings(&self) -> MaintainSettings {
        MaintainSettings {
            iterations: self.maintain,
            hold: self.hold,
            probes: self.hold_probes,
            drift_var: self.drift_var,
        }
    }

    /// The line that introduces the run of `sim` (prepared as `p` on `cfg`),
    /// without the setup time; in fiber mode it says how the fiber is read
    /// when by a spectrometer, or band by band.
    pub fn setup_line(&self, cfg: &Config, p: &Prepared, sim: &Simulation) -> String {
        let read = match (self.mode, p.settings.readout) {
            (Mode::Fiber, Readout::Spectrometer) => ", read by a spectrometer",
            (Mode::Fiber, Readout::PerBand) => ", each band probed alone",
            _ => "",
        };
        format!(
            "{} {} EFC, {} estimator, truth in {} light ({} λ), control over {} λ{read}, {} actuators controlled",
            cfg.bench.name,
            self.mode,
            self.estimator,
            self.band,
            p.eval.wavelengths_m.len(),
            p.control.wavelengths_m.len(),
            sim.controlled().len(),
        )
    }
}

/// A run's bands and settings, resolved from the configuration.
pub struct Prepared {
    /// The truth's band.
    pub eval: Band,
    /// The control band.
    pub control: Band,
    /// The loop's settings.
    pub settings: SimSettings,
}

/// Resolves `req` on `cfg` (read from `req.config`, named in a
/// [`RunsError::Input`] when a band is bad).
pub fn prepare(cfg: &Config, req: &LoopRequest) -> Result<Prepared, RunsError> {
    let band = |k| {
        cfg.band(k)
            .map_err(|e| RunsError::Input(format!("{}: {e}", req.config.display())))
    };
    let settings = SimSettings {
        mode: req.mode,
        estimator: req.estimator,
        iterations: req.iterations,
        control: cfg.control.clone(),
        plant: if req.ideal_plant {
            PlantParams::default()
        } else {
            cfg.plant.clone()
        },
        seed: req.seed,
        readout: readout(cfg),
    };
    Ok(Prepared {
        eval: band(req.band)?,
        control: band(req.control_band)?,
        settings,
    })
}

/// How `cfg`'s fiber light is read: [`Readout::Spectrometer`] when
/// `[photodiode] backend` names a detector of several wavelengths
/// ([`efc_hw::devices::is_spectrometer`]: a spectrometer or a filter),
/// [`Readout::PerBand`] there with `[control.probes] per_band`, else
/// channel by channel.
pub fn readout(cfg: &Config) -> Readout {
    if efc_hw::devices::is_spectrometer(&cfg.photodiode.backend) {
        if cfg.control.probes.per_band {
            return Readout::PerBand;
        }
        Readout::Spectrometer
    } else {
        Readout::PerChannel
    }
}

/// The closed loop and its records.
pub struct LoopRun {
    /// The simulation after the run (its command the last correction).
    pub sim: Simulation,
    /// One record per iteration.
    pub records: Vec<IterationRecord>,
}

/// Runs the closed loop of `p` on `cfg` (read from `req.config`) into
/// `req.out` (created): writes `config.toml` (and its `config.sha256`, the
/// `CFGSHA` of every FITS product) and `run.txt` of `req`, builds the
/// simulation (a bad configuration is a [`RunsError::Input`]), calls
/// `setup` with it, runs it calling `each` per record, and writes the
/// products.
pub fn closed_loop(
    cfg: &Config,
    req: &LoopRequest,
    p: &Prepared,
    setup: impl FnOnce(&Simulation),
    mut each: impl FnMut(&IterationRecord),
) -> Result<LoopRun, RunsError> {
    let (config, out) = (&req.config, &req.out);
    let text = std::fs::read_to_string(config)
        .map_err(RunsError::io(format!("cannot read {}", config.display())))?;
    std::fs::create_dir_all(out)
        .map_err(RunsError::io(format!("cannot create {}", out.display())))?;
    let digest = efc_launch::instance::ConfigDigest::of(text.as_bytes());
    crate::run_config::keep(out, text.as_bytes(), digest)?;
    let path = out.join("run.txt");
    std::fs::write(&path, req.run_txt())
        .map_err(RunsError::io(format!("cannot write {}", path.display())))?;
    let mut sim = Simulation::new(&cfg.optics, &p.eval, &p.control, p.settings.clone())
        .map_err(|e| RunsError::Input(format!("{}: {e}", config.display())))?;
    setup(&sim);
    let before = camera_ni(sim.truth(), &sim.true_surface(&sim.command));
    // When each record was made (the products' MJD of each DM plane).
    let mut times = Vec::new();
    let records = sim
        .run(|r| {
            times.push(std::time::SystemTime::now());
            each(r)
        })
        .map_err(|e| RunsError::Failed(format!("simulation failed: {e}")))?;
    let surface = sim.true_surface(&sim.command);
    let after = camera_ni(sim.truth(), &surface);
    let title = format!("{} {} EFC, {} light", cfg.bench.name, req.mode, req.band);
    sim_run::write_products(
        out,
        &title,
        &records,
        &times,
        sim.truth(),
        &surface,
        &before,
        &after,
    )?;
    Ok(LoopRun { sim, records })
}

/// Holds the null of `run` (after [`closed_loop`] of `req`) for
/// `req.maintain` iterations on the drifting truth, calling `each` with
/// each record and the DM states it measured in that iteration (0 for the
/// last, the state after the final correction), and writes
/// `maintain.csv` into `req.out`: per record its iteration, the band's
/// SMF NI of each fiber, the DM states of the iteration and since the
/// dig's start.
pub fn maintain(
    run: &mut LoopRun,
    req: &LoopRequest,
    mut each: impl FnMut(&IterationRecord, usize),
) -> Result<Vec<IterationRecord>, RunsError> {
    let before = run.sim.dm_states().len();
    let records = run
        .sim
        .maintain(&req.maintain_settings(), |r, used| each(r, used))
        .map_err(|e| match e {
            efc_wfsc::sim::SimError::Param(p) => RunsError::Input(format!("{p}")),
            e => RunsError::Failed(format!("maintenance failed: {e}")),
        })?;
    let states = &run.sim.dm_states()[before..];
    let mut csv = String::from("iteration,smf_ni,dm_states,dm_states_total\n");
    for (k, r) in records.iter().enumerate() {
        let used = states.get(k + 1).map_or(0, |n| n - states[k]);
        let ni: Vec<String> = r.band.smf_ni.iter().map(|v| format!("{v:e}")).collect();
        csv += &format!("{},{},{used},{}\n", r.iteration, ni.join(","), states[k]);
    }
    let path = req.out.join("maintain.csv");
    std::fs::write(&path, csv)
        .map_err(RunsError::io(format!("cannot write {}", path.display())))?;
    Ok(records)
}

/// λ0 [m] and the edges of `broad` [m], each weighed 1/3: the tip-tilt
/// study's band (a band without wavelengths is λ0 alone, thrice).
pub fn tiptilt_band(lambda0_nm: f64, broad: &Band) -> Band {
    let lam0 = lambda0_nm * 1e-9;
    let first = broad.wavelengths_m.first().copied().unwrap_or(lam0);
    let last = broad.wavelengths_m.last().copied().unwrap_or(lam0);
    Band {
        wavelengths_m: vec![first, lam0, last],
        weights: vec![1.0 / 3.0; 3],
    }
}

/// The tip-tilt study (paper §5.1, Fig. 5) of `cfg` at the null `command`
/// (of the run `req` prepared as `p`): writes `tiptilt.csv` and
/// `tiptilt.png` into `req.out`.
pub fn tiptilt(
    cfg: &Config,
    req: &LoopRequest,
    p: &Prepared,
    command: &DVector<f64>,
) -> Result<(), RunsError> {
    let out = &req.out;
    let broad = cfg
        .band(BandKind::Broad)
        .map_err(|e| RunsError::Input(e.to_string()))?;
    let band = tiptilt_band(cfg.optics.lambda0_nm, &broad);
    let mut study = Simulation::new(&cfg.optics, &band, &p.control, p.settings.clone())
        .map_err(|e| RunsError::Input(e.to_string()))?;
    study.command = command.clone();
    let (csv, series) = sim_run::tiptilt(&study, &band.wavelengths_m);
    let path = out.join("tiptilt.csv");
    std::fs::write(&path, csv)
        .map_err(RunsError::io(format!("cannot write {}", path.display())))?;
    sim_run::tiptilt_plot(out, &series, cfg.optics.lambda0_nm * 1e-9)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_study_band_is_the_edges_around_lambda0() {
        let broad = Band {
            wavelengths_m: vec![600e-9, 650e-9, 700e-9],
            weights: vec![1.0 / 3.0; 3],
        };
        let b = tiptilt_band(650.0, &broad);
        assert_eq!(b.wavelengths_m, [600e-9, 650e-9, 700e-9]);
        assert_eq!(b.weights, [1.0 / 3.0; 3]);
        let empty = Band {
            wavelengths_m: vec![],
            weights: vec![],
        };
        assert_eq!(tiptilt_band(650.0, &empty).wavelengths_m, [650e-9; 3]);
    }

    #[test]
    fn run_txt_names_every_setting() {
        let req = LoopRequest {
            config: "c.toml".into(),
            out: "o".into(),
            mode: Mode::Pixel,
            estimator: EstimatorKind::Pairwise,
            iterations: 3,
            band: BandKind::Broad,
            control_band: BandKind::Mono,
            seed: 7,
            ideal_plant: true,
            maintain: 0,
            hold: HoldKind::Ekf,
            hold_probes: 1,
            drift_var: None,
        };
        assert_eq!(
            req.run_txt(),
            format!(
                "mode pixel\nestimator {}\niterations 3\nband broad\ncontrol_band mono\nseed 7\nideal_plant true\n",
                EstimatorKind::Pairwise
            )
        );
    }

    fn request(config: &str) -> LoopRequest {
        LoopRequest {
            config: config.into(),
            out: "o".into(),
            mode: Mode::Fiber,
            estimator: EstimatorKind::Pairwise,
            iterations: 1,
            band: BandKind::Broad,
            control_band: BandKind::Broad,
            seed: 1,
            ideal_plant: true,
            maintain: 0,
            hold: HoldKind::Ekf,
            hold_probes: 1,
            drift_var: None,
        }
    }

    /// config/hcst-t-spectrometer.toml is the shipped bench with two
    /// changes (a 10 % broad band, a spectrometer photodiode backend), and
    /// `prepare` reads it by a spectrometer, the shipped bench channel by
    /// channel.
    #[test]
    fn the_spectrometer_config_is_the_shipped_bench_read_by_a_spectrometer() {
        let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/../../config/");
        let read = |name: &str| {
            let path = format!("{dir}{name}");
            let text = std::fs::read_to_string(&path).unwrap();
            let cfg = Config::from_toml(&text, name).unwrap();
            let p = prepare(&cfg, &request(&path)).unwrap();
            // The settings, without comments and blank lines.
            let lines: Vec<String> = text
                .lines()
                .map(|l| l.trim().to_string())
                .filter(|l| !l.is_empty() && !l.starts_with('#'))
                .collect();
            (p, lines)
        };
        let (shipped, a) = read("hcst-t.toml");
        let (spec, b) = read("hcst-t-spectrometer.toml");
        assert_eq!(shipped.settings.readout, Readout::PerChannel);
        assert_eq!(spec.settings.readout, Readout::Spectrometer);
        let undo: Vec<String> = b
            .iter()
            .filter(|l| *l != "[photodiode]" && *l != "backend = \"sim-spectrometer\"")
            .map(|l| l.replace("fractional_bandwidth = 0.10", "fractional_bandwidth = 0.08"))
            .collect();
        assert_eq!(undo, a, "more than the two changes");
        assert_eq!(b.len(), a.len() + 2);
        // 10 % against 8 %: the band's span scales by 10/8.
        let span = |band: &Band| {
            let w = &band.wavelengths_m;
            w[w.len() - 1] - w[0]
        };
        let r = span(&spec.eval) / span(&shipped.eval);
        assert!((r - 1.25).abs() < 1e-12, "span ratio {r}");
        assert_eq!(spec.eval.wavelengths_m.len(), 5);
    }
}
