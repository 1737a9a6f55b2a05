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
    let requests = bus.msg_publisher::<I>()?;
    let responses = bus.msg_subscriber::<O>()?;
    let seq = now_ns();
    requests.send(&ControlRequest {
        seq,
        iterations: 0,
        command,
        mode: 0,
    })?;
    let t0 = Instant::now();
    loop {
        while let Some(r) = responses.receive()? {
            if r.request_seq == seq {
                return Ok(Some(r));
            }
        }
        if t0.elapsed() > timeout {
            return Ok(None);
        }
        responses.wait(Duration::from_millis(50))?;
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
