//! `efcctl pause`, `resume` and `stop`: one control request to the
//! supervisor, and its answer ([`ask`], also of the DM writer's requests).

use crate::bus::BusOpts;
use anyhow::bail;
use efc_bus::clock::now_ns;
use efc_bus::schema::{ControlCommand, ControlRequest, ControlResponse};
use efc_bus::topics::{ControlIn, ControlOut, MsgTopic};
use std::path::PathBuf;
use std::time::{Duration, Instant};

/// Arguments of `efcctl pause`, `resume`, `stop`.
#[derive(clap::Args, Debug, Clone)]
pub struct ControlArgs {
    #[command(flatten)]
    pub opts: BusOpts,
}

/// Sends request `command` on topic `I` and waits up to `timeout` for the
/// answer to it on topic `O` (`None`: no answer in time).
pub fn ask<I, O>(
    bus: &efc_bus::Bus,
    command: u32,
    timeout: Duration,
) -> anyhow::Result<Option<ControlResponse>>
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

/// Sends one control request to the supervisor and returns its answer.
pub fn control(bus: &efc_bus::Bus, command: ControlCommand) -> anyhow::Result<String> {
    let Some(r) = ask::<ControlIn, ControlOut>(bus, command as u32, Duration::from_secs(5))? else {
        bail!("no answer from efc-supervisor (is the instance up? `efcctl status`)");
    };
    let msg = r.message_str();
    let state = efc_daemon::RunState::from_u32(r.state)
        .map_or("unknown".to_string(), |s| format!("{s:?}").to_lowercase());
    if r.code != 0 {
        bail!(
            "the supervisor refused {command:?}: {msg} (state {state}, iteration {})",
            r.iteration
        );
    }
    Ok(format!("{msg}; state {state}, iteration {}", r.iteration))
}

/// `efcctl pause|resume|stop`.
pub fn control_cmd(a: &ControlArgs, command: ControlCommand) -> anyhow::Result<()> {
    let opts = BusOpts {
        config: Some(
            a.opts
                .config
                .clone()
                .unwrap_or_else(|| PathBuf::from("config/hcst-t.toml")),
        ),
        ..a.opts.clone()
    };
    let bus = opts.open(&format!("efcctl-control-{}", std::process::id()))?;
    println!("{}", control(&bus, command)?);
    Ok(())
}
