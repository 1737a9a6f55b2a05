//! efc-estimator: pairwise-probe estimation of the fibxel (fiber mode) or
//! of the dark-hole pixels (pixel mode), or with `[estimator] kind = "ekf"`
//! the fibxel's extended Kalman filter across iterations, which chooses each
//! iteration's probes and publishes them on `estimate/plan` ([`ekf`]). It follows the supervisor's
//! measurement requests and, by their `req_seq`, the photodiode's readings
//! (fiber mode) or the camera's frames (pixel mode, as the request's `mode`
//! says), feeds efc-wfsc's estimator one measurement at a time (so a
//! recursive Kalman estimator can replace it), and publishes
//! `estimate/field` when an iteration's probes are complete. A frame whose
//! dark-hole pixels saturated is not used (the supervisor retakes it).
//! Each iteration linearises at the control command that the measured
//! DM state holds (`dm/applied`), not merely the newest one sent.

mod ekf;
mod estimation;
mod feed;

use crate::{DaemonArgs, Mode, mode_from_wire};
use efc_bus::schema::{FrameHeader, MeasureRequest, MeasureRole, PhotodiodeReading};
use efc_bus::topics::{
    DmApplied, DmControl, Estimate, EstimatePlan, Frame, Measure, Params, PdReading, PdSpectrum,
};
use efc_bus::{HeartbeatSender, MsgSubscriber, SlicePublisher, SliceSubscriber};
use efc_kit::Kits;
use efc_runtime::{Daemon, Node, Startup, serve};
use estimation::Estimation;
use feed::feed;
use std::collections::BTreeMap;

const NAME: &str = "efc-estimator";

/// Requests kept waiting for their answer, at most (older ones are dropped).
const KEEP: usize = 256;

/// The daemon's entry point: its binary's `main` (the process's exit code).
pub fn main() -> std::process::ExitCode {
    serve(NAME, Estimator::build)
}

/// The estimator daemon: its inputs, its outputs and what it waits for.
struct Estimator {
    kits: Kits,
    est: Estimation,
    requests: MsgSubscriber<Measure>,
    readings: MsgSubscriber<PdReading>,
    /// The channels of a detector of several (a spectrometer's, several
    /// fibers'), each published just before its reading's summary.
    spectra: SliceSubscriber<PdSpectrum>,
    /// The spectra by request, until their reading comes: each channel's
    /// value [model power units] and whether it saturated.
    spectrum_of: BTreeMap<u64, (Vec<f64>, Vec<bool>)>,
    /// With the EKF, the same spectra's channel variances [model
    /// power²] by request.
    variance_of: BTreeMap<u64, Vec<f64>>,
    frames: SliceSubscriber<Frame>,
    control: SliceSubscriber<DmControl>,
    applied: SliceSubscriber<DmApplied>,
    out: SlicePublisher<Estimate>,
    /// The EKF's probe plans (`[estimator] kind = "ekf"`).
    plans: SlicePublisher<EstimatePlan>,
    plan_seq: u64,
    /// The requests not answered yet, by `req_seq`.
    asked: BTreeMap<u64, MeasureRequest>,
    /// Pixel-mode frames (by request) waiting for the pixel model to be built.
    pending: BTreeMap<u64, (FrameHeader, Vec<f32>)>,
    seq: u64,
    /// Readings refused (saturated) since start.
    refused: u64,
    /// The loop's parameters (`control/params`), applied from their
    /// iteration on.
    params: MsgSubscriber<Params>,
    follower: efc_kit::settings::ParamsFollower,
}

impl Estimator {
    fn build(s: &Startup<'_, DaemonArgs>) -> anyhow::Result<(Estimator, Node)> {
        let config = &s.setup.config;
        let kits = crate::kits(config)?;
        let node = s.node(efc_bus::health::periods::ESTIMATOR)?;
        let bus = &node.bus;
        let ekf = match config.estimator.kind {
            efc_wfsc::sim::EstimatorKind::Ekf => {
                let params = efc_wfsc::ekf::EkfParams::default();
                let hold = efc_kit::ekf::Hold::of(&config.control.hold)
                    .map_err(|e| crate::ConfigInvalid(e.to_string()))?;
                Some(
                    efc_kit::ekf::EkfLoop::with_polarizations(
                        params,
                        config.control.probes.clone(),
                        config.control.opposite_polarization,
                    )
                    .with_hold(hold),
                )
            }
            _ => None,
        };
        let e = Estimator {
            est: Estimation::new(kits.fiber().n_actuators(), ekf),
            kits,
            requests: bus.msg_subscriber::<Measure>()?,
            readings: bus.msg_subscriber::<PdReading>()?,
            spectra: bus.subscriber::<PdSpectrum>()?,
            spectrum_of: BTreeMap::new(),
            variance_of: BTreeMap::new(),
            params: bus.msg_subscriber::<Params>()?,
            follower: efc_kit::settings::ParamsFollower::new(),
            frames: bus.subscriber::<Frame>()?,
            control: bus.subscriber::<DmControl>()?,
            applied: bus.subscriber::<DmApplied>()?,
            out: bus.publisher::<Estimate>()?,
            plans: bus.publisher::<EstimatePlan>()?,
            plan_seq: 0,
            asked: BTreeMap::new(),
            pending: BTreeMap::new(),
            seq: 0,
            refused: 0,
        };
        Ok((e, node))
    }

    /// Takes in the new requests (a request is published before its
    /// answers: drained again before each answer is looked up).
    fn drain_requests(&mut self) -> anyhow::Result<()> {
        while let Some(r) = self.requests.receive()? {
            if mode_from_wire(r.mode) == Some(Mode::Pixel) {
                self.kits.prepare(Mode::Pixel)?;
            }
            if MeasureRole::from_u32(r.role) == Some(MeasureRole::Unprobed) {
                self.apply_params(r.iteration)?;
            }
            self.asked.insert(r.req_seq, r);
        }
        while self.asked.len() > KEEP {
            self.asked.pop_first();
        }
        Ok(())
    }

    /// The loop's parameters due at iteration `it` (`efcctl set`; its
    /// unprobed request is their start): the probe bounds of its probe
    /// plans (the models', the EKF's), as the supervisor applies them.
    fn apply_params(&mut self, it: u64) -> anyhow::Result<()> {
        while let Some(p) = self.params.receive()? {
            self.follower.take(p);
        }
        let Some((seq, s)) = self.follower.due(it) else {
            return Ok(());
        };
        match self.kits.apply_settings(&s) {
            Ok(()) => {
                if let Some(ekf) = self.est.ekf.as_mut() {
                    ekf.set_probes(self.kits.fiber().engine.control().probes.clone());
                }
                tracing::info!(seq, it, "loop parameters applied");
            }
            Err(e) => tracing::error!(seq, "loop parameters refused, kept the last: {e}"),
        }
        Ok(())
    }

    /// One pass over the inputs: controls, requests, frames, readings, and
    /// the frames waiting for the pixel model.
    fn process(&mut self, hb: &mut HeartbeatSender) -> anyhow::Result<()> {
        self.est.take_controls(&self.control, &self.kits, hb)?;
        self.drain_requests()?;
        while let Some(s) = self.frames.receive()? {
            self.drain_requests()?;
            let rs = s.header().req_seq;
            if self.asked.get(&rs).map(|r| mode_from_wire(r.mode)) == Some(Some(Mode::Pixel)) {
                self.pending.insert(rs, (*s.header(), s.payload().to_vec()));
            }
        }
        while self.pending.len() > KEEP {
            self.pending.pop_first();
        }
        while let Some(reading) = self.readings.receive()? {
            // The control update a reading's state includes was published
            // before the reading: taken in first, so that a pass begun
            // before it arrived never estimates at the command before it.
            self.est.take_controls(&self.control, &self.kits, hb)?;
            self.drain_requests()?;
            self.drain_spectra()?;
            self.reading(&reading)?;
        }
        if self.pending.is_empty() || !self.kits.prepare(Mode::Pixel)? {
            return Ok(());
        }
        self.est.take_controls(&self.control, &self.kits, hb)?;
        self.frames_of_pixel_mode()
    }

    /// Takes in the spectra published so far (each before its reading),
    /// checked against the detector's channels: one that does not match is
    /// refused, counted and logged, and never reaches the estimation.
    fn drain_spectra(&mut self) -> anyhow::Result<()> {
        while let Some(s) = self.spectra.receive()? {
            let h = *s.header();
            let kit = self.kits.fiber();
            match kit.spectrum_power(&h, s.payload()) {
                Ok(values) => {
                    let saturated = efc_kit::Channels::saturated(s.payload());
                    if self.est.ekf.is_some() {
                        let var = kit.spectrum_variance(&h, s.payload(), &values);
                        self.variance_of.insert(h.req_seq, var);
                    }
                    self.spectrum_of.insert(h.req_seq, (values, saturated));
                }
                Err(e) => {
                    self.refused += 1;
                    tracing::error!(
                        req = h.req_seq,
                        refused = self.refused,
                        "spectrum refused: {e}"
                    );
                }
            }
        }
        while self.spectrum_of.len() > KEEP {
            self.spectrum_of.pop_first();
        }
        while self.variance_of.len() > KEEP {
            self.variance_of.pop_first();
        }
        Ok(())
    }

    /// The fiber-mode values of `reading` [model power units]: its one
    /// value, or with a detector of several channels its spectrum's, with
    /// the channels that saturated (None, said why, when that is missing).
    fn reading_values(&mut self, reading: &PhotodiodeReading) -> Option<(Vec<f64>, Vec<bool>)> {
        let kit = self.kits.fiber();
        if kit.channels.is_single() {
            return Some((vec![kit.model_power(reading.mean)], Vec::new()));
        }
        let v = self.spectrum_of.remove(&reading.req_seq);
        if v.is_none() {
            tracing::error!(
                req = reading.req_seq,
                "no usable spectrum of this reading: no estimate from it"
            );
        }
        v
    }

    /// Feeds a photodiode reading to the fiber-mode estimation.
    fn reading(&mut self, reading: &PhotodiodeReading) -> anyhow::Result<()> {
        let Some(mut req) = self.asked.get(&reading.req_seq).copied() else {
            return Ok(());
        };
        // The state measured (an armed request names commands).
        req.dm_applied_seq = reading.dm_applied_seq;
        if mode_from_wire(req.mode) != Some(Mode::Fiber) {
            return Ok(()); // a pixel-mode request is answered by its frame
        }
        self.asked.remove(&reading.req_seq);
        if self.est.ekf.is_some() {
            return self.ekf_reading(&req, reading);
        }
        // Saturated samples measure the ADC's range, not the light: the
        // iteration's estimate is abandoned (the supervisor, which applies
        // the same rule to the same reading, ends the run saying so).
        if let Err(e) = efc_hw::integrator::check_reading(reading) {
            self.refused += 1;
            self.est.fiber.current = None;
            tracing::error!(
                req = reading.req_seq,
                refused = self.refused,
                "{e}: reading not used, no estimate from it"
            );
            return Ok(());
        }
        if MeasureRole::from_u32(req.role) == Some(MeasureRole::Unprobed) {
            self.est.follow_dm(&self.applied, req.dm_applied_seq)?;
        }
        let Some((values, saturated)) = self.reading_values(reading) else {
            self.est.fiber.current = None;
            return Ok(());
        };
        let kit = self.kits.fiber();
        let est = &mut self.est;
        if let Some((mut h, data)) =
            feed(kit, &mut est.fiber, &est.command, &req, values, &saturated)?
        {
            h.seq = self.seq;
            self.out.send(&h, &data)?;
            est.last_mode = Some(Mode::Fiber);
            self.seq += 1;
        }
        Ok(())
    }

    /// Feeds the pending frames to the pixel-mode estimation (its model built).
    fn frames_of_pixel_mode(&mut self) -> anyhow::Result<()> {
        let Some(kit) = self.kits.get(Mode::Pixel) else {
            return Ok(());
        };
        while let Some((rs, (h, px))) = self.pending.pop_first() {
            let Some(mut req) = self.asked.remove(&rs) else {
                continue;
            };
            req.dm_applied_seq = h.dm_applied_seq;
            let frame = match kit.dark_hole.reduce(&h, &px) {
                Ok(f) => f,
                Err(e) => {
                    tracing::error!(req = rs, "frame not used: {e}");
                    continue;
                }
            };
            if frame.saturated > 0 {
                tracing::info!(
                    req = rs,
                    saturated = frame.saturated,
                    exposure_s = h.exposure_s,
                    "frame with saturated dark-hole pixels not used"
                );
                continue;
            }
            let est = &mut self.est;
            if MeasureRole::from_u32(req.role) == Some(MeasureRole::Unprobed) {
                est.follow_dm(&self.applied, req.dm_applied_seq)?;
            }
            let values = kit.frame_power(&frame)?;
            if let Some((mut e, data)) = feed(kit, &mut est.pixel, &est.command, &req, values, &[])?
            {
                e.seq = self.seq;
                self.out.send(&e, &data)?;
                est.last_mode = Some(Mode::Pixel);
                self.seq += 1;
            }
        }
        Ok(())
    }
}

impl Daemon for Estimator {
    type Wake = ();

    async fn ready(&mut self) -> anyhow::Result<()> {
        // Not woken by requests: they are drained before each answer is
        // looked up (a wake-up per request would cost the supervisor's
        // send, on the probe step's critical path).
        tokio::select! {
            r = self.readings.ready() => r?,
            r = self.frames.ready() => r?,
            r = self.control.ready() => r?,
        }
        Ok(())
    }

    async fn on_ready(&mut self, (): (), hb: &mut HeartbeatSender) -> anyhow::Result<()> {
        self.process(hb)
    }

    /// The tick also polls a pixel model being built.
    async fn on_tick(&mut self, hb: &mut HeartbeatSender) -> anyhow::Result<()> {
        self.process(hb)
    }
}
