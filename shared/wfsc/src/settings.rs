//! The loop parameters an operator changes while a run goes on (`efcctl
//! set`): the EFC gain, the regularisation, the probe amplitude bounds.
//! A change is the configuration's `[control]` with those values, and it is
//! validated by the same rules ([`ControlParams::validate`]), so a value
//! the configuration would refuse is refused with the same key and reason.

use crate::engine::LoopModel;
use crate::sim::ControlParams;
use efc_optics::ParamError;

/// The loop parameters `set` changes, as in force.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LoopSettings {
    /// EFC gain (`[control] gain`).
    pub gain: f64,
    /// log10 β/β_max for every iteration (None: the configuration's
    /// `[control] log10reg` schedule).
    pub log10reg: Option<f64>,
    /// Smallest probe amplitude [nm] (`[control.probes] min_amplitude_nm`).
    pub probe_min_nm: f64,
    /// Largest probe amplitude [nm] (`max_amplitude_nm`).
    pub probe_max_nm: f64,
}

impl LoopSettings {
    /// The settings of `[control]` `c`.
    pub fn of(c: &ControlParams) -> Self {
        LoopSettings {
            gain: c.gain,
            log10reg: None,
            probe_min_nm: c.probes.min_amplitude_nm,
            probe_max_nm: c.probes.max_amplitude_nm,
        }
    }
}

impl ControlParams {
    /// These control parameters with settings `s`, validated as a
    /// configuration's are for `n_actuators` (the error names the key,
    /// `control.gain`, `control.log10reg[0]`, `control.probes.…`).
    pub fn with_settings(
        &self,
        s: &LoopSettings,
        n_actuators: usize,
    ) -> Result<ControlParams, ParamError> {
        let mut c = self.clone();
        c.gain = s.gain;
        if let Some(r) = s.log10reg {
            c.log10reg = vec![r];
        }
        c.probes.min_amplitude_nm = s.probe_min_nm;
        c.probes.max_amplitude_nm = s.probe_max_nm;
        c.validate(n_actuators).map_err(|e| e.prefixed("control"))?;
        Ok(c)
    }
}

impl LoopModel {
    /// Applies settings `s` from now on (validated first: an invalid one
    /// changes nothing).
    pub fn apply_settings(&mut self, s: &LoopSettings) -> Result<(), ParamError> {
        let n = self.bench().dm().n_actuators();
        let c = self.control().with_settings(s, n)?;
        self.set_control_params(c);
        Ok(())
    }
}
