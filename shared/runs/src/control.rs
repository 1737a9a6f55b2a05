//! One request to a daemon and its answer: [`ask`] sends a request on a
//! request topic and waits for the response to it (the supervisor's
//! `control/request` and `control/response`, the DM writer's `dm/request`
//! and `dm/response`); [`control`] is the supervisor's pause, resume, stop
//! and status, with its answer as a line ([`answer`]).

use crate::RunsError;
use efc_bus::clock::now_ns;
use efc_bus::schema::{ControlCommand, ControlRequest, ControlResponse};
use efc_bus::topics::{ControlIn, ControlOut, MsgTopic};
use efc_bus::{Bus, BusError};
use efc_sequencer::RunState;
use std::time::{Duration, Instant};

/// The error of a control request that efc-supervisor did not answer.
pub const NO_ANSWER: &str = "no answer from efc-supervisor (is the instance up? `efcctl status`)";

/// How long [`control`] waits for the supervisor's answer.
pub const CONTROL_TIMEOUT: Duration = Duration::from_secs(5);

/// Whether the supervisor says the loop is idle: an error saying why not
/// otherwise (a run going on, or no answer within [`CONTROL_TIMEOUT`]).
/// For the bring-up tools that move the DM themselves (their patterns
/// would mix with a run's probes).
pub fn require_idle(bus: &Bus) -> Result<(), RunsError> {
    let status = ask::<ControlIn, ControlOut>(bus, ControlCommand::Status as u32, CONTROL_TIMEOUT)?;
    match status.map(|r| RunState::from_u32(r.state)) {
        Some(Some(RunState::Idle)) => Ok(()),
        Some(s) => Err(RunsError::Failed(format!(
            "the loop is not idle ({s:?}): stop the run first"
        ))),
        None => Err(RunsError::Failed(NO_ANSWER.into())),
    }
}

/// Sends request `command` on topic `I` and waits up to `timeout` for the
/// answer to it on topic `O` (`None`: no answer in time).
pub fn ask<I, O>(
    bus: &Bus,
    command: u32,
    timeout: Duration,
) -> Result<Option<ControlResponse>, BusError>
where
    I: MsgTopic<Msg = ControlRequest>,
    O: MsgTopic<Msg = ControlResponse>,
{
    let req = ControlRequest {
        command,
        ..ControlRequest::of(ControlCommand::Status)
    };
    ask_with::<I, O>(bus, req, timeout)
}

/// [`ask`] of the whole request `req` (its `seq` set here).
pub fn ask_with<I, O>(
    bus: &Bus,
    mut req: ControlRequest,
    timeout: Duration,
) -> Result<Option<ControlResponse>, BusError>
where
    I: MsgTopic<Msg = ControlRequest>,
    O: MsgTopic<Msg = ControlResponse>,
{
    let requests = bus.msg_publisher::<I>()?;
    let responses = bus.msg_subscriber::<O>()?;
    req.seq = now_ns();
    requests.send(&req)?;
    let t0 = Instant::now();
    loop {
        while let Some(r) = responses.receive()? {
            if r.request_seq == req.seq {
                return Ok(Some(r));
            }
        }
        if t0.elapsed() > timeout {
            return Ok(None);
        }
        responses.wait(Duration::from_millis(50))?;
    }
}

/// The loop parameters a `set` changes (None: unchanged), in the
/// configuration's units.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct SetParams {
    /// EFC gain (`[control] gain`).
    pub gain: Option<f64>,
    /// log10 β/β_max for every later iteration (`[control] log10reg`).
    pub log10reg: Option<f64>,
    /// Probe amplitude bounds [nm] (`[control.probes]`).
    pub probe_min_nm: Option<f64>,
    /// See `probe_min_nm` [nm].
    pub probe_max_nm: Option<f64>,
    /// Pause before each iteration [s].
    pub pause_s: Option<f64>,
}

impl SetParams {
    /// The Set request of these values (NaN for each one left unchanged).
    pub fn request(&self) -> ControlRequest {
        let v = |x: Option<f64>| x.unwrap_or(f64::NAN);
        ControlRequest {
            gain: v(self.gain),
            log10reg: v(self.log10reg),
            probe_min_nm: v(self.probe_min_nm),
            probe_max_nm: v(self.probe_max_nm),
            pause_s: v(self.pause_s),
            ..ControlRequest::of(ControlCommand::Set)
        }
    }
}

/// Asks the supervisor to change the loop's parameters `p` from the next
/// iteration on; its answer as a line, or its refusal (which names the
/// key and changes nothing) as an error.
pub fn set(bus: &Bus, p: &SetParams) -> Result<String, RunsError> {
    match ask_with::<ControlIn, ControlOut>(bus, p.request(), CONTROL_TIMEOUT)? {
        Some(r) => answer(ControlCommand::Set, &r),
        None => Err(RunsError::Failed(NO_ANSWER.into())),
    }
}

/// Sends one control request to the supervisor and returns its answer
/// ([`answer`]); no answer within [`CONTROL_TIMEOUT`] is an error.
pub fn control(bus: &Bus, command: ControlCommand) -> Result<String, RunsError> {
    match ask::<ControlIn, ControlOut>(bus, command as u32, CONTROL_TIMEOUT)? {
        Some(r) => answer(command, &r),
        None => Err(RunsError::Failed(NO_ANSWER.into())),
    }
}

/// The supervisor's answer `r` to `command` as a line (its message, the
/// run's state and iteration), or the refusal as an error.
pub fn answer(command: ControlCommand, r: &ControlResponse) -> Result<String, RunsError> {
    let msg = r.message_str();
    let state = RunState::from_u32(r.state)
        .map_or("unknown".to_string(), |s| format!("{s:?}").to_lowercase());
    if r.code != 0 {
        return Err(RunsError::Failed(format!(
            "the supervisor refused {command:?}: {msg} (state {state}, iteration {})",
            r.iteration
        )));
    }
    Ok(format!("{msg}; state {state}, iteration {}", r.iteration))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn response(code: u32, state: u32, message: &str) -> ControlResponse {
        ControlResponse {
            request_seq: 1,
            iteration: 4,
            state,
            code,
            message: ControlResponse::encode_message(message),
        }
    }

    #[test]
    fn an_answer_is_its_message_state_and_iteration() {
        let paused = RunState::Paused as u32;
        let ok = answer(ControlCommand::Pause, &response(0, paused, "paused")).unwrap();
        assert_eq!(ok, "paused; state paused, iteration 4");
        let no = answer(ControlCommand::Resume, &response(1, 99, "not paused")).unwrap_err();
        assert_eq!(
            no.to_string(),
            "the supervisor refused Resume: not paused (state unknown, iteration 4)"
        );
    }
}
