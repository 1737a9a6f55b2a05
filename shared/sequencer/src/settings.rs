//! `set`: the loop's parameters changed while it runs ([`ControlCommand::Set`]).
//! The sequencer merges a request into the parameters in force, asks the
//! model to validate the result by the configuration's rules
//! ([`Model::check_settings`]: an invalid one is refused with its key and
//! reason and changes nothing), numbers it, announces it
//! ([`Action::Params`], recorded on the bus, and on every `loop/status`),
//! and applies it from the next iteration: the model's probe bounds at that
//! iteration's start, the pause before it; the controller and the
//! estimator apply theirs from the same iteration.
//!
//! [`ControlCommand::Set`]: efc_bus::schema::ControlCommand::Set

use efc_bus::schema::{ControlRequest, LoopParams};
use efc_wfsc::settings::LoopSettings;

use crate::core::Core;
use crate::io::Action;
use crate::model::Model;

/// The parameters in force (or to be, from `from_iteration`), numbered.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Settings {
    /// Sequence number: 0 the configuration's, then one per accepted `set`.
    pub seq: u64,
    /// The `set` request they come from (0: the configuration's).
    pub request_seq: u64,
    /// The first iteration of a run they apply to.
    pub from_iteration: u64,
    /// Gain, regularisation and probe bounds.
    pub loop_settings: LoopSettings,
    /// Pause before each iteration [s].
    pub pause_s: f64,
}

impl Settings {
    /// The configuration's: `s`, no pause.
    pub fn initial(s: LoopSettings) -> Self {
        Settings {
            seq: 0,
            request_seq: 0,
            from_iteration: 0,
            loop_settings: s,
            pause_s: 0.0,
        }
    }

    /// These with request `r`'s values (NaN: unchanged), numbered next,
    /// from iteration `from`.
    pub fn merged(&self, r: &ControlRequest, from: u64) -> Settings {
        let pick = |v: f64, old: f64| if v.is_nan() { old } else { v };
        let l = &self.loop_settings;
        Settings {
            seq: self.seq + 1,
            request_seq: r.seq,
            from_iteration: from,
            loop_settings: LoopSettings {
                gain: pick(r.gain, l.gain),
                log10reg: if r.log10reg.is_nan() {
                    l.log10reg
                } else {
                    Some(r.log10reg)
                },
                probe_min_nm: pick(r.probe_min_nm, l.probe_min_nm),
                probe_max_nm: pick(r.probe_max_nm, l.probe_max_nm),
            },
            pause_s: pick(r.pause_s, self.pause_s),
        }
    }

    /// The `control/params` message of these (its time set by the adapter).
    pub fn wire(&self) -> LoopParams {
        let l = &self.loop_settings;
        LoopParams {
            seq: self.seq,
            request_seq: self.request_seq,
            from_iteration: self.from_iteration,
            t_write_ns: 0,
            gain: l.gain,
            log10reg: l.log10reg.unwrap_or(f64::NAN),
            probe_min_nm: l.probe_min_nm,
            probe_max_nm: l.probe_max_nm,
            pause_s: self.pause_s,
        }
    }

    /// The pause's own rule (the model checks the rest): finite, ≥ 0 and
    /// at most an hour.
    fn check_pause(&self) -> Result<(), String> {
        let p = self.pause_s;
        if p.is_finite() && (0.0..=3600.0).contains(&p) {
            Ok(())
        } else {
            Err(format!("pause_s: must be in [0, 3600] s, got {p}"))
        }
    }
}

impl<M: Model> Core<M> {
    /// A `set` request, in a run (applied from the next iteration) or
    /// between runs (from the next run's first): validated, announced and
    /// answered; refused with the reason, changing nothing.
    pub(crate) fn set_request(&mut self, req: &ControlRequest) {
        let running = !matches!(self.state, crate::RunState::Idle);
        let from = if running { self.iteration + 1 } else { 0 };
        let next = self.settings.merged(req, from);
        if let Err(why) = next
            .check_pause()
            .and_then(|()| self.model.check_settings(&next.loop_settings))
        {
            tracing::warn!(request = req.seq, "set refused: {why}");
            self.respond(req, 1, &format!("refused, nothing changed: {why}"));
            return;
        }
        let l = &next.loop_settings;
        let text = format!(
            "set {}: gain {}, log10reg {}, probes {}–{} nm, pause {} s, from iteration {from}",
            next.seq,
            l.gain,
            l.log10reg.map_or("as configured".into(), |r| r.to_string()),
            l.probe_min_nm,
            l.probe_max_nm,
            next.pause_s
        );
        tracing::info!(request = req.seq, "{text}");
        self.settings = next;
        self.port.act(Action::Params(next.wire()));
        self.respond(req, 0, &text);
    }

    /// Waits the pause in force before an iteration (none: at once),
    /// taking control requests and health meanwhile (a stop ends it).
    pub(crate) async fn pause(&mut self) -> Result<(), crate::core::Abort> {
        let end = self.now() + std::time::Duration::from_secs_f64(self.settings.pause_s);
        while self.now() < end {
            let t = (self.now() + crate::core::POLL).min(end);
            self.step(t).await;
            self.checkpoint().await?;
        }
        Ok(())
    }

    /// At the start of iteration `it`: the settings in force from it on go
    /// to the model (its probe bounds), once.
    pub(crate) fn apply_settings(&mut self, it: u64) {
        let s = self.settings;
        if s.from_iteration <= it && self.applied_settings != Some(s.seq) {
            self.model.apply_settings(&s.loop_settings);
            self.applied_settings = Some(s.seq);
        }
    }
}
