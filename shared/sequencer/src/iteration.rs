//! One iteration: the unprobed measurement, the strategy's plan, its
//! probes (fiber mode: each next DM state sent ahead; pixel mode: each
//! frame retaken while it saturates), the probe cleared, the controller's
//! update.

use efc_bus::schema::{
    ChannelRole, DEVICE_PHOTODIODE, EstimatePlanHeader, MeasureRole, NO_SEQ, PLAN_MORE, PLAN_RETRY,
    PhotodiodeReading,
};
use efc_wfsc::sim::Mode;

use crate::core::{Abort, Core, Shot};
use crate::io::{Ask, ProbeId, Target};
use crate::model::{Chosen, DarkHoleStats, Model, Plan};

/// The steps of an `estimate/plan` payload `p` (triples: pair k, sign ±1,
/// amplitude [m]), or why it is malformed.
pub(crate) fn chosen_steps(h: &EstimatePlanHeader, p: &[f64]) -> Result<Vec<Chosen>, String> {
    let n = h.n as usize;
    if p.len() != 3 * n {
        return Err(format!("{} values for {n} steps (3 each)", p.len()));
    }
    p.chunks_exact(3)
        .enumerate()
        .map(|(i, t)| {
            let (k, sign, a) = (t[0], t[1], t[2]);
            let pair = k >= 0.0 && k.fract() == 0.0 && k < 1e6;
            if !pair || (sign != 1.0 && sign != -1.0) || !(a.is_finite() && a > 0.0) {
                return Err(format!(
                    "step {i} is ({k}, {sign}, {a}): not (pair, ±1, amplitude > 0)"
                ));
            }
            Ok(Chosen {
                probe: ProbeId {
                    k: k as usize,
                    sign: sign as i32,
                    band: None,
                },
                amplitude_m: a,
            })
        })
        .collect()
}

/// An iteration's result: SMF NI, camera NI, the PSF exposure [s], the
/// applied state measured; published once the next DM state is on its
/// way (its followers, `efcctl run` and the recorder, wake on it and would
/// take the CPUs from the next probe).
type Report = Option<(f64, f64, f64, u64)>;

impl<M: Model> Core<M> {
    /// Iteration `it` of `iterations`, its unprobed measurement of
    /// `unprobed`: `Ok(None)` after the last measurement, else the target of
    /// the next unprobed measurement. `command` [m] is the control command
    /// (updated), `exposure_s` the next unprobed dark-hole exposure [s].
    pub(crate) async fn iteration(
        &mut self,
        it: u64,
        iterations: u64,
        unprobed: Target,
        command: &mut Vec<f64>,
        exposure_s: &mut f64,
    ) -> Result<Option<Target>, Abort> {
        self.checkpoint().await?;
        // A pause set before this iteration (`set --pause`), taking
        // requests meanwhile; then the settings in force from it on.
        if it > 0 {
            self.pause().await?;
        }
        self.apply_settings(it);
        if self.mode == Mode::Pixel && self.model.estimator_plans() {
            return Err(Abort::Failed(
                "the EKF estimator runs fiber mode only ([estimator] kind = \"ekf\"); \
                 pixel mode needs kind = \"pairwise\""
                    .into(),
            ));
        }
        let ask = self.unprobed_ask(unprobed, it, iterations, *exposure_s);
        let Shot { reading, frame } = match self.mode {
            Mode::Fiber => self.measure(ask).await?,
            Mode::Pixel => {
                let (reading, frame) = self.measure_dark_hole(ask).await?;
                Shot {
                    reading,
                    frame: Some(frame),
                }
            }
        };
        let mut report = Some(self.result(it, &reading, frame.as_ref()));
        if it == iterations {
            self.report(&mut report).await;
            return Ok(None);
        }
        // The probe cleared while the estimator and the controller work;
        // the next unprobed measurement is of the state with both the clear
        // and the control update.
        let clear_seq = if self.model.estimator_plans() {
            self.chosen_probes(it, command, reading.req_seq, &mut report)
                .await?
        } else {
            let plan = self
                .model
                .plan(it, command, &reading, frame.as_ref())
                .map_err(Abort::Failed)?;
            if let Some(t) = plan.next_exposure_s {
                *exposure_s = t;
            }
            match self.mode {
                Mode::Fiber => self.fiber_probes(&plan, &mut report, true).await?.0,
                Mode::Pixel => self.pixel_probes(&plan, &mut report).await?,
            }
        };
        let ctrl_seq = self.control_update(it, command).await?;
        // The next iteration's linearisation, at the command now being
        // applied: computed while the DM and the plant work.
        if it + 1 < iterations {
            self.model
                .look_ahead(it + 1, command)
                .map_err(Abort::Failed)?;
        }
        Ok(Some(Target::after(&[
            (ChannelRole::Control, ctrl_seq),
            (ChannelRole::Probe, clear_seq),
        ])))
    }

    /// The result of iteration `it`'s unprobed measurement (see [`Report`]).
    fn result(&self, it: u64, r: &PhotodiodeReading, f: Option<&M::Frame>) -> (f64, f64, f64, u64) {
        let ni = self.model.smf_ni(r.mean);
        let ni_camera = match f {
            Some(f) if f.saturated() == 0 => f.mean_ni(),
            Some(f) => {
                tracing::warn!(
                    it,
                    saturated = f.saturated(),
                    "PSF frame saturated in the dark hole"
                );
                f64::NAN
            }
            None => f64::NAN,
        };
        let exposure = f.map_or(f64::NAN, |f| f.exposure_s());
        (ni, ni_camera, exposure, r.dm_applied_seq)
    }

    /// Publishes and logs an iteration's result, once (`report` is taken),
    /// after the actions before it went out (the status's DM statistics
    /// take tens of µs: not before the first probe).
    async fn report(&mut self, report: &mut Report) {
        if let Some((ni, ni_camera, exposure, state)) = report.take() {
            self.port.flush().await;
            self.publish_status_of(ni, ni_camera, Some(state));
            tracing::info!(
                it = self.iteration,
                smf_ni = ni,
                camera_ni = ni_camera,
                camera_exposure_s = exposure,
                "iteration"
            );
        }
    }

    /// Fiber mode's probes: each next DM state (the next probe, then the
    /// clear) is sent ahead, held by the DM writer until the photodiode's
    /// reading of the current one, and its measurement armed on it: the
    /// supervisor is off the path from one integration to the next. With
    /// `close`, the clear is held for the control update too, and written
    /// with it; without, the probe stays until the next part of the plan.
    /// Returns the clear's sequence number ([`NO_SEQ`] without `close`)
    /// and the last step's request ([`NO_SEQ`] without a step).
    async fn fiber_probes(
        &mut self,
        plan: &Plan,
        report: &mut Report,
        close: bool,
    ) -> Result<(u64, u64), Abort> {
        let mut after = NO_SEQ;
        let mut in_flight: Option<(u64, Ask)> = None;
        for step in &plan.steps {
            let hold = self.unless_read(after);
            let seq = self.set_probe(step.heights.clone(), Some(step.probe), hold);
            let ask = Ask {
                target: Target::after(&[(ChannelRole::Probe, seq)]),
                role: MeasureRole::Probe,
                probe: Some(step.probe),
                devices: DEVICE_PHOTODIODE,
                mode: Mode::Fiber,
                exposure_s: 0.0,
            };
            let req = self.request(&ask);
            self.report(report).await;
            if let Some((r, a)) = in_flight.replace((req, ask)) {
                self.answer(r, &a).await?;
            }
            after = req;
        }
        self.report(report).await;
        // The clear goes on the DM with the control update, as one state
        // (nothing is measured between them).
        let clear_seq = if close {
            let hold = self.unless_read(after);
            self.clear_with_control(hold)
        } else {
            NO_SEQ
        };
        if let Some((r, a)) = in_flight {
            self.answer(r, &a).await?;
        }
        Ok((clear_seq, after))
    }

    /// The probes the estimator chooses (fiber mode): its plan after the
    /// unprobed reading of request `unprobed_req`, run as
    /// [`Self::fiber_probes`] does; a plan flagged [`PLAN_MORE`] is followed,
    /// once its last step is read, by the next part, which follows that
    /// step's reading. Returns the clear's sequence number.
    async fn chosen_probes(
        &mut self,
        it: u64,
        command: &[f64],
        unprobed_req: u64,
        report: &mut Report,
    ) -> Result<u64, Abort> {
        let mut follows = unprobed_req;
        loop {
            let (more, chosen) = self.estimator_plan(it, follows).await?;
            let plan = self
                .model
                .plan_of(it, command, &chosen)
                .map_err(Abort::Failed)?;
            if !more {
                return Ok(self.fiber_probes(&plan, report, true).await?.0);
            }
            if plan.steps.is_empty() {
                return Err(Abort::Failed(format!(
                    "the estimator's plan for iteration {it} asks for more after no probe"
                )));
            }
            follows = self.fiber_probes(&plan, report, false).await?.1;
        }
    }

    /// Waits for the estimator's plan of iteration `it` that follows the
    /// reading of request `follows` (plans of other attempts are dropped):
    /// whether more follows, and its steps.
    async fn estimator_plan(
        &mut self,
        it: u64,
        follows: u64,
    ) -> Result<(bool, Vec<Chosen>), Abort> {
        let end = self.now() + self.params.timeout;
        loop {
            while let Some((h, p)) = self.plans.pop_front() {
                if h.iteration == it && h.flags & PLAN_RETRY != 0 {
                    return Err(Abort::Retry(format!(
                        "the estimator's filter diverged in iteration {it}: the iteration starts again"
                    )));
                }
                if h.iteration == it && h.req_seq == follows {
                    let steps = chosen_steps(&h, &p).map_err(|why| {
                        Abort::Failed(format!("the estimator's plan for iteration {it}: {why}"))
                    })?;
                    return Ok((h.flags & PLAN_MORE != 0, steps));
                }
                tracing::debug!(it, req = h.req_seq, "a plan of another attempt dropped");
            }
            self.checkpoint().await?;
            if self.now() > end {
                return Err(Abort::Failed(format!(
                    "no probe plan from the estimator for iteration {it} (after request {follows})"
                )));
            }
            self.step(end).await;
        }
    }

    /// Pixel mode's probes: each probe, and its measurement armed on it
    /// (the devices start when the DM has settled), at the plan's exposure.
    /// Returns the clear's sequence number.
    async fn pixel_probes(&mut self, plan: &Plan, report: &mut Report) -> Result<u64, Abort> {
        self.report(report).await;
        for step in &plan.steps {
            let seq = self.set_probe(step.heights.clone(), Some(step.probe), NO_SEQ);
            let ask = Ask {
                target: Target::after(&[(ChannelRole::Probe, seq)]),
                role: MeasureRole::Probe,
                probe: Some(step.probe),
                devices: 0,
                mode: Mode::Pixel,
                exposure_s: step.exposure_s,
            };
            self.measure_dark_hole(ask).await?;
        }
        Ok(self.clear_with_control(NO_SEQ))
    }

    /// Waits for the controller's answer to iteration `it`'s estimate on
    /// the control channel; takes it as the loop's command (`command`, [m])
    /// and returns its sequence number.
    async fn control_update(&mut self, it: u64, command: &mut Vec<f64>) -> Result<u64, Abort> {
        let end = self.now() + self.params.timeout;
        loop {
            let mut got = None;
            while let Some((h, u)) = self.controls.pop_front() {
                // A controller's start-up zero (seq NO_SEQ) answers no estimate.
                if h.iteration == it && h.seq != NO_SEQ && self.valid_control(&h, &u) {
                    got = Some(h.seq);
                    command.clone_from(&u);
                    self.last_control = Some((h, u));
                }
            }
            if let Some(seq) = got {
                return Ok(seq);
            }
            // The estimator says no estimate of this iteration will come.
            if self
                .plans
                .iter()
                .any(|(h, _)| h.iteration == it && h.flags & PLAN_RETRY != 0)
            {
                self.plans.clear();
                return Err(Abort::Retry(format!(
                    "the estimator's filter diverged in iteration {it}: the iteration starts again"
                )));
            }
            self.checkpoint().await?;
            if self.now() > end {
                return Err(Abort::Failed(format!(
                    "no control update for iteration {it}"
                )));
            }
            self.step(end).await;
        }
    }
}
