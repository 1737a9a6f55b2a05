//! The loop kits: the model side of the loop in one mode ([`LoopKit`]) and
//! a daemon's pair of them ([`Kits`]), built from their parameter structs
//! ([`KitParams`]), not from the whole configuration.

use crate::KitError;
use crate::darkhole::{DarkHole, DarkHoleFrame};
use efc_bus::schema::PhotodiodeReading;
use efc_hw::devices::{CameraParams, PhotodiodeParams};
use efc_optics::{Band, BenchParams};
use efc_wfsc::noise::{CameraNoise, PhotodiodeNoise};
use efc_wfsc::plant::PlantParams;
use efc_wfsc::sim::{ControlParams, Mode};

/// What a kit is built from: the model's optics, its bands, the control
/// settings and the detectors' calibration.
#[derive(Clone, Debug)]
pub struct KitParams {
    /// The model bench (`[optics]`).
    pub optics: BenchParams,
    /// The band the pixel model spans (the mono band: one camera image).
    pub band: Band,
    /// The band the fiber model spans: one control channel per wavelength
    /// the fiber detector resolves (`[bands] broad` behind a spectrometer,
    /// else the mono band).
    pub fiber_band: Band,
    /// The fiber detector's channels (wavelengths × fibers) and their
    /// calibrations.
    pub channels: crate::Channels,
    /// The control settings (`[control]`): probes, regularisation, the dark
    /// hole's radius [λ0/D], the relinearisation period.
    pub control: ControlParams,
    /// The photodiode's noise and calibration (`[plant.photodiode]`; none: ideal).
    pub photodiode: Option<PhotodiodeNoise>,
    /// Samples averaged into one photodiode reading (`[photodiode]`).
    pub samples_per_reading: usize,
    /// The camera's noise and calibration (`[plant.camera]`; none: ideal).
    pub camera: Option<CameraNoise>,
    /// The camera's configured exposure [s] (`[camera]`).
    pub exposure_s: f64,
}

/// The bands a kit is built from (`[bands]`).
#[derive(Clone, Debug)]
pub struct KitBands {
    /// The mono band: the pixel model's, and the fiber model's behind a
    /// photodiode.
    pub mono: Band,
    /// The broad band: a spectrometer's (or filter's) channels.
    pub broad: Band,
    /// The light the bench shines (`[bands] light`): the band a
    /// photodiode's channel integrates, as the fiber detector reports it.
    pub light: Band,
}

impl KitParams {
    /// The kit parameters of a bench: its model optics, its bands, the
    /// control settings, the plant's detector calibrations and the
    /// photodiode's and camera's settings.
    pub fn new(
        optics: &BenchParams,
        bands: KitBands,
        control: &ControlParams,
        plant: &PlantParams,
        photodiode: &PhotodiodeParams,
        camera: &CameraParams,
    ) -> KitParams {
        let KitBands {
            mono: band,
            broad,
            light,
        } = bands;
        let channels = crate::Channels::new(
            photodiode,
            plant.photodiode.as_ref(),
            optics.fibers.len(),
            &light,
            &broad,
        );
        let fiber_band = if efc_hw::devices::is_spectrometer(&photodiode.backend) {
            broad
        } else {
            band.clone()
        };
        KitParams {
            optics: optics.clone(),
            band,
            fiber_band,
            channels,
            control: control.clone(),
            photodiode: plant.photodiode.clone(),
            samples_per_reading: photodiode.samples_per_reading,
            camera: plant.camera.clone(),
            exposure_s: camera.exposure_s,
        }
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
    /// The fiber detector's channels (their calibrations: ADU → SMF NI).
    pub channels: crate::Channels,
    mode: Mode,
}

impl LoopKit {
    /// Builds the model of `mode`: in fiber mode over the band the fiber
    /// detector resolves (`KitParams::fiber_band`: the mono band for a
    /// photodiode, which sees one band-integrated power; every wavelength
    /// of a spectrometer), in pixel mode over the mono band (the camera
    /// takes one image).
    pub fn new(p: &KitParams, mode: Mode) -> Result<LoopKit, KitError> {
        let band = if mode == Mode::Fiber {
            &p.fiber_band
        } else {
            &p.band
        };
        let engine = efc_wfsc::engine::LoopModel::new(&p.optics, band, &p.control, mode)
            .map_err(|e| KitError::Model(e.to_string()))?;
        let dark_hole = DarkHole::of(engine.bench(), p);
        if mode == Mode::Pixel {
            if dark_hole.pixels().is_empty() {
                return Err(KitError::Config(format!(
                    "control.dark_hole_radius_lam0_d: no camera pixel within {} λ0/D of the fibers",
                    p.control.dark_hole_radius_lam0_d
                )));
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
            if sensed != dark_hole.pixels() {
                return Err(KitError::Model(
                    "the pixel model senses other pixels than the dark hole".into(),
                ));
            }
        }
        Ok(LoopKit {
            engine,
            photodiode: efc_hw::detectors::PhotodiodeModel::new(
                p.photodiode.as_ref(),
                p.samples_per_reading,
            ),
            dark_hole,
            relinearize_every: p.control.relinearize_every.max(1),
            channels: p.channels.clone(),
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

    /// The values of a `photodiode/spectrum` payload (checked against the
    /// channels: [`crate::Channels::check`]) in the model's power units:
    /// channel k's NI (its own calibration) × the P0 of its wavelength's
    /// control channel, in channel order — the rows of the stacked
    /// Jacobian ([`efc_wfsc::engine::LoopModel::stacked`]).
    pub fn spectrum_power(
        &self,
        h: &efc_bus::schema::SpectrumHeader,
        payload: &[f64],
    ) -> Result<Vec<f64>, KitError> {
        let ch = &self.channels;
        ch.check(h, payload).map_err(KitError::Model)?;
        let n_control = self.engine.bench().channels().len();
        if ch.n_wavelengths != n_control {
            return Err(KitError::Model(format!(
                "the detector resolves {} wavelengths, the model {n_control}",
                ch.n_wavelengths
            )));
        }
        Ok(payload
            .chunks(efc_bus::schema::SPECTRUM_FIELDS)
            .enumerate()
            .map(|(k, c)| ch.ni(k, c[2]) * self.engine.norm(k / ch.n_fibers))
            .collect())
    }

    /// The variance [model power²] of photodiode reading `r` whose mean is
    /// `value` [model power units]: with a detector model, the reading's
    /// own, the sample variance over its `n` samples (at least the ADC's
    /// quantisation, 1/12 ADU²) scaled by (model power per ADU)²; without
    /// one (a noiseless plant, whose readings vary by nothing), the nominal
    /// variance the in-process loop uses (`ekf::nominal_variance`), so the
    /// two agree to the bit.
    pub fn reading_variance(&self, r: &PhotodiodeReading, value: f64) -> f64 {
        let norm = self.engine.norm(0);
        let pd = &self.photodiode;
        if pd.is_noiseless() || r.n == 0 || !r.variance.is_finite() {
            return efc_wfsc::ekf::nominal_variance(value, norm);
        }
        let per_adu = pd.electrons_per_adu() / pd.electrons_at_p0 * norm;
        r.variance.max(1.0 / 12.0) / f64::from(r.n) * per_adu * per_adu
    }

    /// The variances [model power²] of a `photodiode/spectrum` payload's
    /// channels whose values are `values` [model power units]
    /// ([`Self::spectrum_power`]): channel k's as [`Self::reading_variance`]
    /// gives a reading's, with channel k's own calibration and its
    /// wavelength's P0; nominal without a detector model.
    pub fn spectrum_variance(
        &self,
        h: &efc_bus::schema::SpectrumHeader,
        payload: &[f64],
        values: &[f64],
    ) -> Vec<f64> {
        let ch = &self.channels;
        (payload
            .chunks(efc_bus::schema::SPECTRUM_FIELDS)
            .zip(values)
            .enumerate())
        .map(|(k, (c, &value))| {
            let norm = self.engine.norm(k / ch.n_fibers);
            let pd = &ch.specs[k].model;
            if pd.is_noiseless() || h.n == 0 || !c[3].is_finite() {
                return efc_wfsc::ekf::nominal_variance(value, norm);
            }
            let per_adu = pd.electrons_per_adu() / pd.electrons_at_p0 * norm;
            c[3].max(1.0 / 12.0) / f64::from(h.n) * per_adu * per_adu
        })
        .collect()
    }

    /// Each fibxel's normalisation [model power]: the P0 of its channel's
    /// wavelength, in channel order (the stacked Jacobian's rows).
    pub fn element_norms(&self) -> Vec<f64> {
        let ch = &self.channels;
        (0..ch.len())
            .map(|k| self.engine.norm(k / ch.n_fibers.max(1)))
            .collect()
    }

    /// A reduced frame's dark-hole intensities in the pixel model's units
    /// (NI × the model's non-coronagraphic peak, `LoopModel::norm(0)` in
    /// pixel mode), what the pixel-mode pairwise estimator and probe plan
    /// take. Pixel mode only: the fiber model's norm is P0.
    pub fn frame_power(&self, frame: &DarkHoleFrame) -> Result<Vec<f64>, KitError> {
        if self.mode != Mode::Pixel {
            return Err(KitError::Model(
                "camera intensities feed the pixel model only".into(),
            ));
        }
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
    params: KitParams,
    fiber: LoopKit,
    pixel: Option<LoopKit>,
    building: Option<(
        std::time::Instant,
        std::thread::JoinHandle<Result<LoopKit, KitError>>,
    )>,
}

impl Kits {
    /// Builds the fiber kit of `params` (the pixel kit is built on demand).
    pub fn new(params: &KitParams) -> Result<Kits, KitError> {
        Ok(Kits {
            params: params.clone(),
            fiber: LoopKit::new(params, Mode::Fiber)?,
            pixel: None,
            building: None,
        })
    }

    /// The fiber kit.
    pub fn fiber(&self) -> &LoopKit {
        &self.fiber
    }

    /// Applies the loop settings `s` (`efcctl set`: gain, regularisation,
    /// probe bounds) to every model built, and to the pixel model's still
    /// to be built; validated first (an invalid one changes nothing).
    pub fn apply_settings(
        &mut self,
        s: &efc_wfsc::settings::LoopSettings,
    ) -> Result<(), efc_optics::ParamError> {
        let n = self.fiber.engine.bench().dm().n_actuators();
        self.params.control = self.params.control.with_settings(s, n)?;
        self.fiber.engine.apply_settings(s)?;
        if let Some(p) = self.pixel.as_mut() {
            p.engine.apply_settings(s)?;
        }
        Ok(())
    }

    /// The kit of `mode`, if built.
    pub fn get(&self, mode: Mode) -> Option<&LoopKit> {
        match mode {
            Mode::Fiber => Some(&self.fiber),
            Mode::Pixel => self.pixel.as_ref(),
        }
    }

    /// The kit of `mode`; an error if it is not built yet.
    pub fn require(&self, mode: Mode) -> Result<&LoopKit, KitError> {
        self.get(mode)
            .ok_or_else(|| KitError::Model(format!("no {}-mode model", mode.name())))
    }

    /// Whether the kit of `mode` is ready; starts building it if not (call
    /// again, beating, until it is). A failed build is an error.
    pub fn prepare(&mut self, mode: Mode) -> Result<bool, KitError> {
        if self.get(mode).is_some() {
            return Ok(true);
        }
        match self.building.take() {
            None => {
                tracing::info!("building the {}-mode model", mode.name());
                let params = self.params.clone();
                let handle = std::thread::Builder::new()
                    .name("kit".into())
                    .spawn(move || LoopKit::new(&params, mode))
                    .map_err(|e| KitError::Model(format!("cannot start the kit thread: {e}")))?;
                self.building = Some((std::time::Instant::now(), handle));
                Ok(false)
            }
            Some((t0, handle)) if handle.is_finished() => {
                let name = mode.name();
                let mut kit = handle.join().map_err(|_| {
                    KitError::Model(format!("building the {name}-mode model panicked"))
                })??;
                // A `set` while it was built: its settings, as the others'.
                kit.engine.apply_control(&self.params.control);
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
