//! What the efc daemons share beyond their runtime: the loop model kits
//! ([`LoopKit`], [`Kits`]), the dark hole, the run observer, and the
//! generic skeleton re-exported from efc-runtime ([`efc_runtime::serve`],
//! [`DaemonArgs`], [`Setup`], [`exit`], …), so that older code compiles
//! unchanged.

pub mod ahead;
pub mod darkhole;

pub use efc_launch::instance;
pub use efc_runtime::{cpu_latency, timer};

pub use darkhole::{DarkHole, DarkHoleFrame, FrameError};
pub use efc_runtime::cpus;
pub use efc_runtime::{
    ConfigInvalid, DaemonArgs, Node, Setup, exit, init_logging, runtime, shutdown_signal,
};
pub use efc_sequencer::observer;
pub use efc_sequencer::{RunEvent, RunState, mode_from_wire, mode_name, mode_to_wire};
pub use efc_wfsc::sim::Mode;

use efc_config::Config;

/// What an estimate of `mode` estimates (`EstimateHeader.kind`).
pub fn estimate_kind(mode: Mode) -> efc_bus::schema::EstimateKind {
    match mode {
        Mode::Fiber => efc_bus::schema::EstimateKind::Fibxel,
        Mode::Pixel => efc_bus::schema::EstimateKind::Pixel,
    }
}

/// The mode whose Jacobian an estimate of kind `kind` (wire value) needs.
pub fn mode_of_kind(kind: u32) -> Option<Mode> {
    match kind {
        k if k == efc_bus::schema::EstimateKind::Fibxel as u32 => Some(Mode::Fiber),
        k if k == efc_bus::schema::EstimateKind::Pixel as u32 => Some(Mode::Pixel),
        _ => None,
    }
}

/// What the supervisor, estimator and controller share: the model side of
/// the loop (efc-wfsc's `LoopModel`, over the control band) in one mode,
/// the photodiode calibration that turns a reading into model power, and
/// the camera's dark hole and calibration that turn a frame into model
/// intensities.
pub struct LoopKit {
    /// The model with the controlled actuators, elements and probes.
    pub engine: efc_wfsc::engine::LoopModel,
    /// The photodiode detector model (its calibration: ADU → power relative to P0).
    pub photodiode: efc_hw::detectors::PhotodiodeModel,
    /// The dark-hole pixels and the camera calibration (ADU → NI), in both
    /// modes (the fiber loop reports the camera NI of its PSF frames).
    pub dark_hole: DarkHole,
    /// Relinearise every this many iterations.
    pub relinearize_every: usize,
    mode: Mode,
}

impl LoopKit {
    /// Builds the model of `mode` over the mono band (one spectral channel:
    /// the photodiode sees one band-integrated power, the camera one image).
    pub fn new(config: &Config, mode: Mode) -> anyhow::Result<LoopKit> {
        let band = config
            .band(efc_config::BandKind::Mono)
            .map_err(|e| ConfigInvalid(e.to_string()))?;
        let engine = efc_wfsc::engine::LoopModel::new(&config.optics, &band, &config.control, mode)
            .map_err(|e| ConfigInvalid(e.to_string()))?;
        let dark_hole = DarkHole::from_config(config, engine.bench());
        if mode == Mode::Pixel {
            if dark_hole.pixels().is_empty() {
                return Err(ConfigInvalid(format!(
                    "control.dark_hole_radius_lam0_d: no camera pixel within {} λ0/D of the fibers",
                    config.control.dark_hole_radius_lam0_d
                ))
                .into());
            }
            // The frame reduction must give the intensities in the order of
            // the model's sensed pixels (the Jacobian's rows).
            let sensed: Vec<(usize, usize)> = engine.elements()[0]
                .elements
                .iter()
                .filter_map(|e| match e {
                    efc_wfsc::jacobian::Element::Pixel { row, col } => Some((*row, *col)),
                    _ => None,
                })
                .collect();
            anyhow::ensure!(
                sensed == dark_hole.pixels(),
                "the pixel model senses other pixels than the dark hole"
            );
        }
        Ok(LoopKit {
            engine,
            photodiode: efc_hw::detectors::PhotodiodeModel::new(
                config.plant.photodiode.as_ref(),
                config.photodiode.samples_per_reading,
            ),
            dark_hole,
            relinearize_every: config.control.relinearize_every.max(1),
            mode,
        })
    }

    /// The mode the model senses.
    pub fn mode(&self) -> Mode {
        self.mode
    }

    /// A reading's mean [ADU] as SMF NI (power relative to P0).
    pub fn ni(&self, mean_adu: f64) -> f64 {
        self.photodiode.relative_power(mean_adu)
    }

    /// A reading's mean [ADU] in the model's power units (NI × the model's P0),
    /// what the fiber-mode pairwise estimator takes.
    pub fn model_power(&self, mean_adu: f64) -> f64 {
        self.ni(mean_adu) * self.engine.norm(0)
    }

    /// A reduced frame's dark-hole intensities in the pixel model's units
    /// (NI × the model's non-coronagraphic peak, `LoopModel::norm(0)` in
    /// pixel mode), what the pixel-mode pairwise estimator and probe plan
    /// take. Pixel mode only: the fiber model's norm is P0.
    pub fn frame_power(&self, frame: &DarkHoleFrame) -> anyhow::Result<Vec<f64>> {
        anyhow::ensure!(
            self.mode == Mode::Pixel,
            "camera intensities feed the pixel model only"
        );
        let norm = self.engine.norm(0);
        Ok(frame.ni.iter().map(|v| v * norm).collect())
    }

    /// Number of actuators.
    pub fn n_actuators(&self) -> usize {
        self.engine.bench().dm().n_actuators()
    }

    /// Whether iteration `it` relinearises (the in-process simulation's rule).
    pub fn relinearize(&self, it: u64, have: bool) -> bool {
        !have || (it as usize).is_multiple_of(self.relinearize_every)
    }
}

/// A daemon's kits: the fiber one, built at start-up, and the pixel one,
/// built on first use in a thread of its own (it takes a second or more:
/// one adjoint vortex propagation per dark-hole pixel) so that the daemon
/// keeps its heartbeat meanwhile.
pub struct Kits {
    config: Config,
    fiber: LoopKit,
    pixel: Option<LoopKit>,
    building: Option<(
        std::time::Instant,
        std::thread::JoinHandle<anyhow::Result<LoopKit>>,
    )>,
}

impl Kits {
    /// Builds the fiber kit of `config`.
    pub fn new(config: &Config) -> anyhow::Result<Kits> {
        Ok(Kits {
            config: config.clone(),
            fiber: LoopKit::new(config, Mode::Fiber)?,
            pixel: None,
            building: None,
        })
    }

    /// The fiber kit.
    pub fn fiber(&self) -> &LoopKit {
        &self.fiber
    }

    /// The kit of `mode`, if built.
    pub fn get(&self, mode: Mode) -> Option<&LoopKit> {
        match mode {
            Mode::Fiber => Some(&self.fiber),
            Mode::Pixel => self.pixel.as_ref(),
        }
    }

    /// Whether the kit of `mode` is ready; starts building it if not (call
    /// again, beating, until it is). A failed build is an error.
    pub fn prepare(&mut self, mode: Mode) -> anyhow::Result<bool> {
        if self.get(mode).is_some() {
            return Ok(true);
        }
        match self.building.take() {
            None => {
                tracing::info!("building the {}-mode model", mode_name(mode));
                let config = self.config.clone();
                let handle = std::thread::Builder::new()
                    .name("kit".into())
                    .spawn(move || LoopKit::new(&config, mode))?;
                self.building = Some((std::time::Instant::now(), handle));
                Ok(false)
            }
            Some((t0, handle)) if handle.is_finished() => {
                let name = mode_name(mode);
                let kit = handle
                    .join()
                    .map_err(|_| anyhow::anyhow!("building the {name}-mode model panicked"))??;
                tracing::info!(
                    "{name}-mode model built in {:.2} s ({} dark-hole pixels, {} probe pairs)",
                    t0.elapsed().as_secs_f64(),
                    kit.engine.elements()[0].elements.len(),
                    kit.engine.pairs()
                );
                self.pixel = Some(kit);
                Ok(true)
            }
            Some(b) => {
                self.building = Some(b);
                Ok(false)
            }
        }
    }
}
