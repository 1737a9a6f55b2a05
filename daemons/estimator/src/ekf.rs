//! The EKF's readings (`[estimator] kind = "ekf"`, fiber mode): each
//! reading goes to efc-kit's [`EkfLoop`](efc_kit::ekf::EkfLoop) with its
//! own variance and flags; what comes back is published: the iteration's
//! probe plan (or its next part) on `estimate/plan`, the estimate with its
//! covariances on `estimate/field`.

use super::Estimator;
use crate::{Mode, estimate_kind};
use efc_bus::clock::now_ns;
use efc_bus::schema::{
    EstimateHeader, EstimatePlanHeader, MeasureRequest, MeasureRole, PLAN_MORE, PLAN_RETRY,
    PhotodiodeReading, READING_INCOMPLETE, READING_TIMEOUT,
};
use efc_kit::ekf::{Next, Plan, Reading, Responses};
use efc_wfsc::ekf::{EkfError, ReadingFlags};
use efc_wfsc::estimator::Estimate;

impl Estimator {
    /// Feeds photodiode reading `reading` of fiber-mode request `req` to
    /// the EKF and publishes what follows from it.
    pub(crate) fn ekf_reading(
        &mut self,
        req: &MeasureRequest,
        reading: &PhotodiodeReading,
    ) -> anyhow::Result<()> {
        let role = MeasureRole::from_u32(req.role);
        if role == Some(MeasureRole::Unprobed) {
            self.est.follow_dm(&self.applied, req.dm_applied_seq)?;
        }
        // One channel: the reading itself; several (a spectrometer, several
        // fibers): its spectrum, each channel with its own variance, the
        // channels that saturated left out.
        let Some((values, var, skip)) = self.ekf_values(reading) else {
            return Ok(());
        };
        let flags = ReadingFlags {
            saturated: reading.saturated > 0,
            incomplete: reading.flags & (READING_INCOMPLETE | READING_TIMEOUT) != 0,
        };
        let r = Reading::new(&values, &var, flags).except(&skip);
        let kit = self.kits.fiber();
        let est = &mut self.est;
        let Some(ekf) = est.ekf.as_mut() else {
            return Ok(());
        };
        let next = match role {
            Some(MeasureRole::Unprobed) => {
                let l = est.fiber.lin.for_iteration(
                    req.iteration,
                    |i, h| kit.relinearize(i, h),
                    || kit.engine.linearize(&est.command),
                )?;
                // Every channel read at once: the stacked Jacobian (one
                // channel: its block).
                let g = efc_wfsc::engine::LoopModel::stacked(l);
                // With two polarizations, G₋ (stacked too) and its probe
                // responses.
                let minus = (!l.minus.is_empty()).then(|| {
                    let gm = efc_wfsc::engine::weighted_stack(&l.minus, &[], 0.0, g.ncols());
                    let unit = kit.engine.unit_responses(&gm);
                    (gm, unit)
                });
                let resp = Responses {
                    unit: kit.engine.unit_responses(&g),
                    g,
                    minus,
                };
                est.ekf_at = (req.iteration, req.req_seq, req.dm_applied_seq);
                ekf.unprobed(req.iteration, resp, &kit.element_norms(), r)
            }
            Some(MeasureRole::Probe) if req.probe_index >= 0 => {
                let k = req.probe_index as usize;
                ekf.probe(req.iteration, k, req.probe_sign, r)
            }
            _ => return Ok(()),
        };
        let unprobed = role == Some(MeasureRole::Unprobed);
        self.ekf_answer(req, reading, unprobed, next)
    }

    /// The values [model power units], variances [model power²] and the
    /// channels left out (saturated) of `reading`: one channel's reading
    /// itself; behind several channels its spectrum's (None, said why,
    /// when that is missing).
    fn ekf_values(
        &mut self,
        reading: &PhotodiodeReading,
    ) -> Option<(Vec<f64>, Vec<f64>, Vec<bool>)> {
        let kit = self.kits.fiber();
        if kit.channels.is_single() {
            let value = kit.model_power(reading.mean);
            return Some((
                vec![value],
                vec![kit.reading_variance(reading, value)],
                Vec::new(),
            ));
        }
        let (values, saturated) = self.reading_values(reading)?;
        let var = self.variance_of.remove(&reading.req_seq)?;
        Some((values, var, saturated))
    }

    /// Publishes what reading `reading` of request `req` (`unprobed` or a
    /// probe's) led to, or logs why nothing.
    fn ekf_answer(
        &mut self,
        req: &MeasureRequest,
        reading: &PhotodiodeReading,
        unprobed: bool,
        next: Result<Next, EkfError>,
    ) -> anyhow::Result<()> {
        match next {
            Ok(Next::Plan(plan)) => self.send_plan(req, reading, &plan),
            Ok(Next::Estimate(e)) => {
                if unprobed {
                    // A plan of no probe: the supervisor goes on to the control update.
                    let none = Plan {
                        steps: Vec::new(),
                        more: false,
                    };
                    self.send_plan(req, reading, &none)?;
                }
                self.send_estimate(req, &e)
            }
            Ok(Next::Wait) => Ok(()),
            Ok(Next::Ignored(why)) => {
                tracing::info!(req = req.req_seq, "reading not used by the EKF: {why}");
                Ok(())
            }
            Ok(Next::Diverged(why)) => {
                tracing::error!(
                    req = req.req_seq,
                    iteration = req.iteration,
                    "no EKF estimate for this iteration: {why}; asking for it again"
                );
                let retry = Plan {
                    steps: Vec::new(),
                    more: false,
                };
                self.send_plan_flagged(req, reading, &retry, PLAN_RETRY)
            }
            Ok(Next::Refused(why)) => {
                self.refused += 1;
                tracing::error!(
                    req = req.req_seq,
                    iteration = req.iteration,
                    refused = self.refused,
                    "no EKF estimate for this iteration: {why}"
                );
                Ok(())
            }
            Err(e) => {
                tracing::error!(
                    req = req.req_seq,
                    iteration = req.iteration,
                    "no EKF estimate for this iteration, reading refused: {e}"
                );
                Ok(())
            }
        }
    }

    /// Publishes `plan`, which follows the reading of request `req`.
    fn send_plan(
        &mut self,
        req: &MeasureRequest,
        reading: &PhotodiodeReading,
        plan: &Plan,
    ) -> anyhow::Result<()> {
        self.send_plan_flagged(req, reading, plan, 0)
    }

    /// [`Self::send_plan`] with `flags` besides [`PLAN_MORE`].
    fn send_plan_flagged(
        &mut self,
        req: &MeasureRequest,
        reading: &PhotodiodeReading,
        plan: &Plan,
        flags: u32,
    ) -> anyhow::Result<()> {
        let h = EstimatePlanHeader {
            seq: self.plan_seq,
            iteration: req.iteration,
            req_seq: req.req_seq,
            dm_applied_seq: reading.dm_applied_seq,
            t_write_ns: now_ns(),
            n: plan.steps.len() as u32,
            flags: flags | if plan.more { PLAN_MORE } else { 0 },
        };
        let data: Vec<f64> = (plan.steps.iter())
            .flat_map(|s| [s.k as f64, f64::from(s.sign), s.amplitude_m])
            .collect();
        self.plans.send(&h, &data)?;
        self.plan_seq += 1;
        Ok(())
    }

    /// Publishes the EKF's estimate `e` of the iteration, whose last
    /// reading answered `req`: the fields (with two polarizations, every
    /// x₊ then every x₋: `EstimateKind::FibxelTwoPolarizations`), then
    /// each value's (var Re x, var Im x, cov(Re x, Im x)).
    fn send_estimate(&mut self, req: &MeasureRequest, e: &Estimate) -> anyhow::Result<()> {
        let (iteration, first, unprobed) = self.est.ekf_at;
        let condition = e.quality.iter().map(|q| q.condition).fold(1.0, f64::max);
        let h = EstimateHeader {
            seq: self.seq,
            iteration,
            t_write_ns: now_ns(),
            first_req_seq: first,
            last_req_seq: req.req_seq,
            dm_applied_seq: unprobed,
            condition,
            residual: 0.0,
            kind: estimate_kind(Mode::Fiber, self.kits.fiber().engine.polarizations()) as u32,
            n: e.field.len() as u32,
            n_wavelengths: self.kits.fiber().engine.bench().channels().len() as u32,
            has_covariance: 1,
        };
        let mut data: Vec<f64> = e.field.iter().flat_map(|z| [z.re, z.im]).collect();
        for p in e.covariance.iter().flatten() {
            data.extend([p[(0, 0)], p[(1, 1)], p[(0, 1)]]);
        }
        self.out.send(&h, &data)?;
        self.est.last_mode = Some(Mode::Fiber);
        self.seq += 1;
        Ok(())
    }
}
