//! `efcctl align` on a bench over the bus: the scan of [`crate::align`]
//! measured through the instance's own DM writer and fiber detector (its
//! user channel for the sines, a measurement request per DM state), while
//! the loop is idle; the user channel is zeroed afterwards, whatever
//! happened.

use crate::RunsError;
use crate::align::{Alignment, PHASES, estimate, grid, model_couplings, sine};
use efc_bus::Bus;
use efc_bus::clock::now_ns;
use efc_bus::schema::{
    ChannelRole, DEVICE_PHOTODIODE, MeasureRequest, MeasureRole, NO_SEQ, SPECTRUM_FIELDS,
};
use efc_bus::topics::{Measure, PdReading, PdSpectrum};
use efc_config::{BandKind, Config};
use efc_hw::dm_client::{ChannelOutcome, send};
use efc_wfsc::engine::LoopModel;
use efc_wfsc::sim::Mode;
use std::time::{Duration, Instant};

/// How long a reading is waited for.
const READING_TIMEOUT: Duration = Duration::from_secs(5);

/// What `efcctl align` scans.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ScanParams {
    /// The fiber (index in `[[optics.fibers]]`).
    pub fiber: usize,
    /// The grid's spacing [λ0/D] and its side (points).
    pub step: f64,
    /// See `step`.
    pub n: usize,
    /// The sine's height [m].
    pub height_m: f64,
}

/// Scans fiber `p.fiber` of `cfg`'s bench through `bus` and estimates its
/// position (see [`crate::align`]). The loop must be idle (a run's probes
/// would mix with the scan's sines).
pub fn scan(bus: &Bus, cfg: &Config, p: &ScanParams) -> Result<Alignment, RunsError> {
    let input = |e: &dyn std::fmt::Display| RunsError::Input(e.to_string());
    check_reader(cfg, p.fiber)?;
    let band = cfg.band(BandKind::Mono).map_err(|e| input(&e))?;
    let model =
        LoopModel::new(&cfg.optics, &band, &cfg.control, Mode::Fiber).map_err(|e| input(&e))?;
    let pos = cfg.optics.fibers[p.fiber].position_lam0_d;
    let points = grid(pos, p.step, p.n);
    let predicted = model_couplings(&model, p.fiber, &points, p.height_m);
    let mut reader = Reader::new(bus, cfg, p.fiber, "a smaller --nm")?;
    let (n, across) = (cfg.optics.dm.n_act, cfg.optics.dm.act_across_pupil);
    let result = (|| {
        let none = reader.at(bus, &vec![0.0; n * n])?;
        let mut measured = Vec::with_capacity(points.len());
        for &f in &points {
            let mut c = 0.0;
            for &ph in &PHASES {
                let plus = reader.at(bus, &sine(n, across, f, p.height_m, ph))?;
                let minus = reader.at(bus, &sine(n, across, f, -p.height_m, ph))?;
                c += crate::align::coupling(plus, minus, none);
            }
            measured.push(c / PHASES.len() as f64);
        }
        Ok::<_, RunsError>(measured)
    })();
    // The user channel back to zero, whatever happened.
    let zeroed = send(bus, ChannelRole::User, &vec![0.0; n * n]);
    let measured = result?;
    zeroed.map_err(|e| RunsError::Failed(format!("zeroing the user channel: {e}")))?;
    estimate(p.fiber, pos, points, measured, predicted).ok_or_else(|| {
        RunsError::Failed(
            "no peak in the scan (the couplings do not fall around the model's fiber \
             position: a larger --step, or a bench far off its model)"
                .into(),
        )
    })
}

/// Whether [`Reader`] can read fiber `fiber` of `cfg`'s bench: a fiber of
/// it, behind a photodiode per fiber (not a spectrometer).
pub(crate) fn check_reader(cfg: &Config, fiber: usize) -> Result<(), RunsError> {
    let fibers = cfg.optics.fibers.len();
    if fiber >= fibers {
        return Err(RunsError::Input(format!(
            "--fiber {fiber}: the bench has {fibers} fiber(s)"
        )));
    }
    if efc_hw::devices::is_spectrometer(&cfg.photodiode.backend) {
        return Err(RunsError::Input(
            "photodiode.backend: reads a photodiode per fiber (\"sim\"), not a spectrometer".into(),
        ));
    }
    Ok(())
}

/// Reads fiber `fiber`'s SMF NI of DM states through the photodiode
/// (also [`crate::measured_bus`]'s).
pub(crate) struct Reader {
    measure: efc_bus::MsgPublisher<Measure>,
    readings: efc_bus::MsgSubscriber<PdReading>,
    spectra: efc_bus::SliceSubscriber<PdSpectrum>,
    /// The detector's channels (their calibrations: a spectrometer's each
    /// its band weight of the photons).
    channels: efc_kit::Channels,
    samples: u32,
    fiber: usize,
    seq: u64,
    /// What to try when the photodiode saturates (the caller's flag).
    hint: &'static str,
}

impl Reader {
    /// A reader of fiber `fiber` (and with [`Self::at_all`] of every
    /// channel); `hint` is what a saturated reading's error suggests (e.g.
    /// "a smaller --nm").
    pub(crate) fn new(
        bus: &Bus,
        cfg: &Config,
        fiber: usize,
        hint: &'static str,
    ) -> Result<Self, RunsError> {
        let input = |e: &dyn std::fmt::Display| RunsError::Input(e.to_string());
        let light = cfg.band(cfg.bands.light).map_err(|e| input(&e))?;
        let broad = cfg.band(BandKind::Broad).map_err(|e| input(&e))?;
        let channels = efc_kit::Channels::new(
            &cfg.photodiode,
            cfg.plant.photodiode.as_ref(),
            cfg.optics.fibers.len(),
            &light,
            &broad,
        );
        Ok(Reader {
            measure: bus.msg_publisher::<Measure>()?,
            readings: bus.msg_subscriber::<PdReading>()?,
            spectra: bus.subscriber::<PdSpectrum>()?,
            channels,
            samples: cfg.photodiode.samples_per_reading as u32,
            fiber,
            // Far from the supervisor's request numbers.
            seq: now_ns(),
            hint,
        })
    }

    /// The fiber's SMF NI of the DM holding `heights` [m] on its user
    /// channel.
    pub(crate) fn at(&mut self, bus: &Bus, heights: &[f64]) -> Result<f64, RunsError> {
        let fiber = self.fiber;
        let all = self.at_all(bus, heights)?;
        all.get(fiber)
            .copied()
            .ok_or_else(|| RunsError::Failed(format!("the reading has no fiber {fiber}")))
    }

    /// Every channel's SMF NI of the DM holding `heights` [m] on its user
    /// channel, in the detector's channel order (wavelength-major, then
    /// fiber: behind photodiodes, every fiber in `[[optics.fibers]]`
    /// order), each by its own calibration.
    /// Takes in the spectra received: the one of request `req_seq`
    /// (each channel's mean [ADU]) into `spectrum`.
    fn take_spectrum(
        &mut self,
        req_seq: u64,
        spectrum: &mut Option<Vec<f64>>,
    ) -> Result<(), RunsError> {
        while let Some(s) = self.spectra.receive()? {
            if s.header().req_seq == req_seq {
                *spectrum = Some(s.payload().chunks(SPECTRUM_FIELDS).map(|c| c[2]).collect());
            }
        }
        Ok(())
    }

    pub(crate) fn at_all(&mut self, bus: &Bus, heights: &[f64]) -> Result<Vec<f64>, RunsError> {
        let applied_seq = match send(bus, ChannelRole::User, heights)
            .map_err(|e| RunsError::Failed(e.to_string()))?
        {
            ChannelOutcome::Applied { applied_seq, .. } => applied_seq,
            other => {
                return Err(RunsError::Failed(format!(
                    "the DM writer did not apply the scan's sine: {other:?}"
                )));
            }
        };
        self.seq += 1;
        let req_seq = self.seq;
        self.measure.send(&MeasureRequest {
            req_seq,
            dm_applied_seq: applied_seq,
            iteration: 0,
            t_write_ns: now_ns(),
            role: MeasureRole::Unprobed as u32,
            probe_index: -1,
            samples: self.samples,
            devices: DEVICE_PHOTODIODE,
            after_channel_seq: [NO_SEQ; 4],
            ..Default::default()
        })?;
        let end = Instant::now() + READING_TIMEOUT;
        let mut spectrum: Option<Vec<f64>> = None;
        loop {
            self.take_spectrum(req_seq, &mut spectrum)?;
            while let Some(r) = self.readings.receive()? {
                if r.req_seq != req_seq {
                    continue;
                }
                // The photodiode sends a reading's spectrum before it: one
                // sent since the drain above is in the buffer now.
                if spectrum.is_none() {
                    self.take_spectrum(req_seq, &mut spectrum)?;
                }
                if r.saturated > 0 {
                    return Err(RunsError::Failed(format!(
                        "photodiode saturated at a DM state ({} samples): {}",
                        r.saturated, self.hint
                    )));
                }
                let means = if self.channels.is_single() {
                    Some(vec![r.mean])
                } else {
                    spectrum.take()
                };
                let means = means.ok_or_else(|| {
                    RunsError::Failed(format!("no spectrum of reading {req_seq}"))
                })?;
                if means.len() != self.channels.len() {
                    return Err(RunsError::Failed(format!(
                        "a spectrum of {} channels, the detector has {}",
                        means.len(),
                        self.channels.len()
                    )));
                }
                return Ok((means.iter().enumerate())
                    .map(|(k, &m)| self.channels.ni(k, m))
                    .collect());
            }
            if Instant::now() > end {
                return Err(RunsError::Failed(format!(
                    "no photodiode reading of request {req_seq} within {} s",
                    READING_TIMEOUT.as_secs()
                )));
            }
            self.readings.wait(Duration::from_millis(5))?;
        }
    }
}
