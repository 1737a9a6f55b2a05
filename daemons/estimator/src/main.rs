//! efc-estimator: pairwise-probe estimation of the fibxel (fiber mode) or
//! of the dark-hole pixels (pixel mode). It follows the supervisor's
//! measurement requests and, by their `req_seq`, the photodiode's readings
//! (fiber mode) or the camera's frames (pixel mode, as the request's `mode`
//! says), feeds efc-wfsc's estimator one measurement at a time (so a
//! recursive Kalman estimator can replace it), and publishes
//! `estimate/field` when an iteration's probes are complete. A frame whose
//! dark-hole pixels saturated is not used (the supervisor retakes it).
//! Each iteration linearises at the control command that the measured
//! DM state holds (`dm/applied`), not merely the newest one sent.

use clap::Parser;
use efc_bus::clock::now_ns;
use efc_bus::schema::{
    ChannelRole, EstimateHeader, FrameHeader, MeasureRequest, MeasureRole, NO_SEQ,
};
use efc_bus::topics::{DmApplied, DmControl, Estimate, Frame, Measure, PdReading};
use efc_daemon::ahead::Ahead;
use efc_daemon::{
    DaemonArgs, Kits, LoopKit, Mode, estimate_kind, exit, init_logging, mode_from_wire, runtime,
    shutdown_signal,
};
use efc_hw::dm_guard::check_command;
use efc_wfsc::engine::Linearization;
use efc_wfsc::estimator::{Estimator, Measurement, PairwiseEstimator, Sign, Step};
use nalgebra::DVector;
use std::collections::{BTreeMap, VecDeque};

const NAME: &str = "efc-estimator";

/// Requests kept waiting for their answer, at most (older ones are dropped).
const KEEP: usize = 256;

fn main() -> std::process::ExitCode {
    init_logging();
    exit(NAME, run(&DaemonArgs::parse()))
}

/// The estimation state of one mode.
#[derive(Default)]
struct Feed {
    /// The Jacobian at the command of the iteration being estimated,
    /// computed when that command was published.
    lin: Ahead<Linearization>,
    /// (iteration, estimator, first request, the unprobed DM state it
    /// estimates: its `dm/applied` sequence number).
    current: Option<(u64, PairwiseEstimator, u64, u64)>,
}

/// Feeds one measurement (`values` in model units, one per sensed element)
/// of request `req`; returns the estimate when it completes an iteration.
fn feed(
    kit: &LoopKit,
    f: &mut Feed,
    command: &DVector<f64>,
    req: &MeasureRequest,
    values: Vec<f64>,
) -> anyhow::Result<Option<(EstimateHeader, Vec<f64>)>> {
    let pairs = kit.engine.pairs();
    match MeasureRole::from_u32(req.role) {
        Some(MeasureRole::Unprobed) => {
            let l = f.lin.for_iteration(
                req.iteration,
                |i, h| kit.relinearize(i, h),
                || kit.engine.linearize(command),
            )?;
            let plan = kit.engine.probe_plan(&l.blocks[0], &values);
            let mut est = PairwiseEstimator::new(values.len(), pairs);
            est.begin(plan.responses.clone());
            if let Err(e) = est.update(&Measurement::Intensity {
                step: Step::Unprobed,
                values,
            }) {
                return dropped(f, req, &e);
            }
            f.current = Some((req.iteration, est, req.req_seq, req.dm_applied_seq));
            Ok(None)
        }
        Some(MeasureRole::Probe) => {
            let Some((it, est, first, unprobed)) = f.current.as_mut() else {
                return Ok(None);
            };
            if *it != req.iteration || req.probe_index < 0 {
                return Ok(None);
            }
            if req.req_seq < *first {
                // Asked before this iteration's unprobed measurement: a
                // probe of an attempt the supervisor started again.
                tracing::info!(
                    req = req.req_seq,
                    "probe reading of an abandoned attempt ignored"
                );
                return Ok(None);
            }
            let sign = if req.probe_sign > 0 {
                Sign::Plus
            } else {
                Sign::Minus
            };
            if let Err(e) = est.update(&Measurement::Intensity {
                step: Step::Probe {
                    k: req.probe_index as usize,
                    sign,
                },
                values,
            }) {
                return dropped(f, req, &e);
            }
            if req.probe_index as usize != pairs - 1 || sign != Sign::Minus {
                return Ok(None);
            }
            let e = match est.estimate() {
                Ok(e) => e,
                Err(e) => return dropped(f, req, &e),
            };
            let q = e.quality.first().copied();
            let h = EstimateHeader {
                seq: 0,
                iteration: *it,
                t_write_ns: now_ns(),
                first_req_seq: *first,
                last_req_seq: req.req_seq,
                // The field estimated is the unprobed state's, not the
                // last probe's.
                dm_applied_seq: *unprobed,
                condition: q.map_or(f64::NAN, |q| q.condition),
                residual: q.map_or(f64::NAN, |q| q.residual),
                kind: estimate_kind(kit.mode()) as u32,
                n: e.field.len() as u32,
                n_wavelengths: 1,
                has_covariance: 0,
            };
            let data: Vec<f64> = e.field.iter().flat_map(|z| [z.re, z.im]).collect();
            f.current = None;
            Ok(Some((h, data)))
        }
        _ => Ok(None),
    }
}

/// A measurement that does not fit the iteration being estimated (a probe
/// of another plan, a pair missing after a retried step, a non-finite
/// value): the iteration's estimate is abandoned, saying why, and the
/// estimator goes on with the next unprobed measurement (the supervisor,
/// which then hears no control update, says so).
fn dropped(
    f: &mut Feed,
    req: &MeasureRequest,
    why: &efc_wfsc::estimator::EstimatorError,
) -> anyhow::Result<Option<(EstimateHeader, Vec<f64>)>> {
    tracing::error!(
        req = req.req_seq,
        iteration = req.iteration,
        "no estimate for this iteration: {why}"
    );
    f.current = None;
    Ok(None)
}

/// What the estimator carries from one measurement to the next: the DM
/// command the current iteration starts from, each mode's estimation
/// state, and the mode of the last estimate.
struct Estimation {
    /// The command [m] the iteration being estimated starts from.
    command: DVector<f64>,
    fiber: Feed,
    pixel: Feed,
    /// The mode of the last estimate: the controller's next command is its answer.
    last_mode: Option<Mode>,
    /// Control commands refused (the DM writer's validity rule) since start.
    rejected: u64,
    /// The newest control commands taken: (channel seq, heights [m]).
    taken: VecDeque<(u64, Vec<f64>)>,
    /// The newest DM states seen: (`dm/applied` seq, the control channel
    /// seq it holds).
    states: VecDeque<(u64, u64)>,
}

/// Control commands and DM states remembered, at most.
const REMEMBER: usize = 32;

impl Estimation {
    /// Takes in the controller's new commands: `command` [m] is what the
    /// next iteration starts from, and (after an estimate in `last_mode`)
    /// its linearisation is computed now, while the DM applies it.
    fn take_controls(
        &mut self,
        control: &efc_bus::SliceSubscriber<DmControl>,
        kits: &Kits,
    ) -> anyhow::Result<()> {
        while let Some(c) = control.receive()? {
            let h = c.header();
            // The DM writer's rule: a command it refuses never reaches the
            // DM, so it must not move the point the estimate linearises at.
            if let Err(e) = check_command(ChannelRole::Control, c.payload(), self.command.len()) {
                self.rejected += 1;
                tracing::error!(
                    seq = h.seq,
                    rejected = self.rejected,
                    "control command ignored, as the DM writer refuses it: {e}"
                );
                continue;
            }
            self.command.copy_from_slice(c.payload());
            self.taken.push_back((h.seq, c.payload().to_vec()));
            while self.taken.len() > REMEMBER {
                self.taken.pop_front();
            }
            if h.seq == NO_SEQ {
                // A (re)started controller zeroed the correction.
                self.fiber.lin.forget();
                self.pixel.lin.forget();
            } else if let Some(mode) = self.last_mode
                && let Some(kit) = kits.get(mode)
            {
                // The next iteration starts from this command: its
                // Jacobian is computed now, while the DM applies it.
                let f = if mode == Mode::Pixel {
                    &mut self.pixel
                } else {
                    &mut self.fiber
                };
                let command = &self.command;
                f.lin.prepare(
                    h.iteration + 1,
                    |i, had| kit.relinearize(i, had),
                    || kit.engine.linearize(command),
                )?;
            }
        }
        Ok(())
    }

    /// Makes the iteration that measured DM state `applied_seq` start
    /// from the control command that state holds (`dm/applied` is the
    /// truth of what the DM holds): a command the DM writer did not apply
    /// (it was tripped, say) never becomes the linearisation point. A state
    /// not seen, or a command not remembered, leaves the point as it is.
    fn follow_dm(
        &mut self,
        applied: &efc_bus::SliceSubscriber<DmApplied>,
        applied_seq: u64,
    ) -> anyhow::Result<()> {
        while let Some(a) = applied.receive()? {
            let h = a.header();
            self.states
                .push_back((h.applied_seq, h.channel_seq[ChannelRole::Control as usize]));
            while self.states.len() > REMEMBER {
                self.states.pop_front();
            }
        }
        let Some(&(_, held)) = self.states.iter().rev().find(|s| s.0 == applied_seq) else {
            return Ok(());
        };
        let target = if held == NO_SEQ {
            DVector::zeros(self.command.len())
        } else if let Some((_, u)) = self.taken.iter().rev().find(|t| t.0 == held) {
            DVector::from_column_slice(u)
        } else {
            tracing::warn!(
                held,
                "the DM holds a control command this estimator never took"
            );
            return Ok(());
        };
        if target != self.command {
            tracing::warn!(
                applied_seq,
                held,
                "the DM does not hold the last control command: the estimate linearises at \
                 the command it holds"
            );
            self.command = target;
            self.fiber.lin.forget();
            self.pixel.lin.forget();
        }
        Ok(())
    }
}

fn run(args: &DaemonArgs) -> anyhow::Result<()> {
    let setup = args.setup()?;
    let mut kits = Kits::new(&setup.config)?;
    let (bus, mut hb) = setup.open(NAME, efc_bus::health::periods::ESTIMATOR)?;
    let requests = bus.msg_subscriber::<Measure>()?;
    let mut readings = bus.msg_subscriber::<PdReading>()?;
    let mut frames = bus.subscriber::<Frame>()?;
    let mut control = bus.subscriber::<DmControl>()?;
    let applied = bus.subscriber::<DmApplied>()?;
    let out = bus.publisher::<Estimate>()?;
    let mut est = Estimation {
        command: DVector::zeros(kits.fiber().n_actuators()),
        fiber: Feed::default(),
        pixel: Feed::default(),
        last_mode: None,
        rejected: 0,
        taken: VecDeque::new(),
        states: VecDeque::new(),
    };
    let mut asked: BTreeMap<u64, MeasureRequest> = BTreeMap::new();
    // Pixel-mode frames (by request) waiting for the pixel model to be built.
    let mut pending: BTreeMap<u64, (FrameHeader, Vec<f32>)> = BTreeMap::new();
    let mut seq = 0u64;
    // Readings refused (saturated) since start.
    let mut refused = 0u64;
    let rt = runtime()?;
    rt.block_on(async {
        let mut beat = tokio::time::interval(hb.period());
        let stop = shutdown_signal();
        tokio::pin!(stop);
        loop {
            // Not woken by requests: they are drained before each answer
            // is looked up (a wake-up per request would cost the
            // supervisor's send, on the probe step's critical path).
            tokio::select! {
                r = readings.ready() => r?,
                r = frames.ready() => r?,
                r = control.ready() => r?,
                // Also polls a pixel model being built.
                _ = beat.tick() => hb.beat(0)?,
                _ = &mut stop => break,
            }
            est.take_controls(&control, &kits)?;
            // A request is published before its answers: drained again
            // before each answer is looked up.
            let drain = |asked: &mut BTreeMap<u64, MeasureRequest>,
                         kits: &mut Kits|
             -> anyhow::Result<()> {
                while let Some(r) = requests.receive()? {
                    if mode_from_wire(r.mode) == Some(Mode::Pixel) {
                        kits.prepare(Mode::Pixel)?;
                    }
                    asked.insert(r.req_seq, r);
                }
                while asked.len() > KEEP {
                    asked.pop_first();
                }
                Ok(())
            };
            drain(&mut asked, &mut kits)?;
            while let Some(s) = frames.receive()? {
                drain(&mut asked, &mut kits)?;
                let rs = s.header().req_seq;
                if asked.get(&rs).map(|r| mode_from_wire(r.mode)) == Some(Some(Mode::Pixel)) {
                    pending.insert(rs, (*s.header(), s.payload().to_vec()));
                }
            }
            while pending.len() > KEEP {
                pending.pop_first();
            }
            while let Some(reading) = readings.receive()? {
                // The control update a reading's state includes was
                // published before the reading: taken in first, so that a
                // pass begun before it arrived never estimates at the
                // command before it.
                est.take_controls(&control, &kits)?;
                drain(&mut asked, &mut kits)?;
                let Some(mut req) = asked.get(&reading.req_seq).copied() else {
                    continue;
                };
                // The state measured (an armed request names commands).
                req.dm_applied_seq = reading.dm_applied_seq;
                if mode_from_wire(req.mode) != Some(Mode::Fiber) {
                    continue; // a pixel-mode request is answered by its frame
                }
                asked.remove(&reading.req_seq);
                // Saturated samples measure the ADC's range, not the light:
                // the iteration's estimate is abandoned (the supervisor,
                // which applies the same rule to the same reading, ends
                // the run saying so).
                if let Err(e) = efc_hw::integrator::check_reading(&reading) {
                    refused += 1;
                    est.fiber.current = None;
                    tracing::error!(
                        req = reading.req_seq,
                        refused,
                        "{e}: reading not used, no estimate from it"
                    );
                    continue;
                }
                if MeasureRole::from_u32(req.role) == Some(MeasureRole::Unprobed) {
                    est.follow_dm(&applied, req.dm_applied_seq)?;
                }
                let kit = kits.fiber();
                let value = kit.model_power(reading.mean);
                if let Some((mut h, data)) =
                    feed(kit, &mut est.fiber, &est.command, &req, vec![value])?
                {
                    h.seq = seq;
                    out.send(&h, &data)?;
                    est.last_mode = Some(Mode::Fiber);
                    seq += 1;
                }
            }
            if pending.is_empty() || !kits.prepare(Mode::Pixel)? {
                continue;
            }
            est.take_controls(&control, &kits)?;
            let Some(kit) = kits.get(Mode::Pixel) else {
                continue;
            };
            while let Some((rs, (h, px))) = pending.pop_first() {
                let Some(mut req) = asked.remove(&rs) else {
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
                if MeasureRole::from_u32(req.role) == Some(MeasureRole::Unprobed) {
                    est.follow_dm(&applied, req.dm_applied_seq)?;
                }
                let values = kit.frame_power(&frame)?;
                if let Some((mut e, data)) = feed(kit, &mut est.pixel, &est.command, &req, values)?
                {
                    e.seq = seq;
                    out.send(&e, &data)?;
                    est.last_mode = Some(Mode::Pixel);
                    seq += 1;
                }
            }
        }
        anyhow::Ok(())
    })
}
