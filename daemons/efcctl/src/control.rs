//! `efcctl pause`, `resume` and `stop`: one control request to the
//! supervisor, and its answer.

use crate::bus::BusOpts;
use anyhow::bail;
use efc_bus::clock::now_ns;
use efc_bus::schema::{ControlCommand, ControlRequest};
use efc_bus::topics::{ControlIn, ControlOut};
use std::path::PathBuf;
use std::time::{Duration, Instant};

/// Arguments of `efcctl pause`, `resume`, `stop`.
#[derive(clap::Args, Debug, Clone)]
pub struct ControlArgs {
    #[command(flatten)]
    pub opts: BusOpts,
}

/// Sends one control request to the supervisor and returns its answer.
pub fn control(bus: &efc_bus::Bus, command: ControlCommand) -> anyhow::Result<String> {
    let requests = bus.msg_publisher::<ControlIn>()?;
    let responses = bus.msg_subscriber::<ControlOut>()?;
    let seq = now_ns();
    requests.send(&ControlRequest {
        seq,
        iterations: 0,
        command: command as u32,
        mode: 0,
    })?;
    let t0 = Instant::now();
    loop {
        while let Some(r) = responses.receive()? {
            if r.request_seq == seq {
                let msg = r.message_str();
                let state = efc_daemon::RunState::from_u32(r.state)
                    .map_or("unknown".to_string(), |s| format!("{s:?}").to_lowercase());
                if r.code != 0 {
                    bail!(
                        "the supervisor refused {command:?}: {msg} (state {state}, iteration {})",
                        r.iteration
                    );
                }
                return Ok(format!("{msg}; state {state}, iteration {}", r.iteration));
            }
        }
        if t0.elapsed() > Duration::from_secs(5) {
            bail!("no answer from efc-supervisor (is the instance up? `efcctl status`)");
        }
        responses.wait(Duration::from_millis(50))?;
    }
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
