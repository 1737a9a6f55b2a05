//! `efcctl status --json`: the same views as the text ([`crate::status`]),
//! as one JSON object a script reads. Every key is always present; what is
//! unknown is `null` (a NaN or ±∞ too: serde_json writes a non-finite
//! number as `null`). Durations are in milliseconds, digests the full 64
//! hexadecimal digits (`null` when a heartbeat states none).

use crate::instance::ConfigDigest;
use crate::status::{BusView, Launcher, LauncherView};
use crate::systemd::UnitState;
use serde_json::{Value, json};

/// The digest's 64 digits, or `null` when not stated.
fn digest(d: &ConfigDigest) -> Value {
    if d.is_stated() {
        Value::String(d.hex())
    } else {
        Value::Null
    }
}

/// The launcher's part: `instance`, `state_dir`, `launcher` (`state` =
/// `running` | `not_running` | `gone`, `pid`, `message`, the `daemons`
/// still running) and `config` (`path`, `sha256`, `copied_from`) or `null`.
pub fn launcher_json(v: &LauncherView) -> Value {
    let launcher = match &v.launcher {
        Launcher::Running(pid) => {
            json!({"state": "running", "pid": pid, "message": null, "daemons": []})
        }
        Launcher::NotRunning => {
            json!({"state": "not_running", "pid": null, "message": null, "daemons": []})
        }
        Launcher::Gone { message, daemons } => {
            let daemons: Vec<Value> = daemons
                .iter()
                .map(|(name, pid)| json!({"name": name, "pid": pid}))
                .collect();
            json!({"state": "gone", "pid": null, "message": message, "daemons": daemons})
        }
    };
    let config = match &v.config {
        Some((fixed, origin)) => json!({
            "path": fixed.path.display().to_string(),
            "sha256": digest(&fixed.digest),
            "copied_from": origin.as_ref().map(|o| o.display().to_string()),
        }),
        None => Value::Null,
    };
    json!({
        "instance": v.instance,
        "state_dir": v.dir.display().to_string(),
        "launcher": launcher,
        "config": config,
    })
}

/// The bus's part: `prefix`, `root_dir`, `daemons` (each `name`, `state`,
/// `heartbeat_age_ms`, `pid`, `restarts`, `config_sha256`,
/// `launcher_state`; `null` when the bus was not opened), `loop`
/// (`iteration`, `smf_ni`, `channels`: behind several channels each one's
/// `wavelength_nm`, `fiber` and `smf_ni` of that status, else empty; `null`
/// without a status message) and `files`
/// (`shm`, `root`: the prefix's iceoryx2 files).
pub fn bus_json(v: &BusView) -> Value {
    let daemons = v.daemons.as_ref().map(|rows| {
        rows.iter()
            .map(|r| {
                json!({
                    "name": r.name,
                    "state": r.state,
                    "heartbeat_age_ms": r.age_ms,
                    "pid": r.pid,
                    "restarts": r.restarts,
                    "config_sha256": r.digest.as_ref().map_or(Value::Null, digest),
                    "launcher_state": r.launcher_state,
                })
            })
            .collect::<Vec<Value>>()
    });
    let channels: Vec<Value> = (v.channels.iter())
        .map(|c| json!({"wavelength_nm": c.wavelength_m * 1e9, "fiber": c.fiber, "smf_ni": c.smf_ni}))
        .collect();
    let lp = v.loop_status.map_or(
        Value::Null,
        |(it, ni)| json!({"iteration": it, "smf_ni": ni, "channels": channels}),
    );
    json!({
        "prefix": v.prefix,
        "root_dir": v.root_dir.display().to_string(),
        "daemons": daemons,
        "loop": lp,
        "files": {"shm": v.shm_files, "root": v.root_files},
    })
}

/// The systemd units' part: each unit's `id`, `daemon`, `load_state`,
/// `active_state`, `sub_state`, `main_pid`, `restarts`.
pub fn units_json(units: &[UnitState]) -> Value {
    Value::Array(
        units
            .iter()
            .map(|u| {
                json!({
                    "id": u.id,
                    "daemon": u.daemon(),
                    "load_state": u.load_state,
                    "active_state": u.active_state,
                    "sub_state": u.sub_state,
                    "main_pid": u.main_pid,
                    "restarts": u.n_restarts,
                })
            })
            .collect(),
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::PathBuf;

    #[test]
    fn a_view_becomes_json_with_every_key_and_no_nan() {
        let l = LauncherView {
            instance: "i1".into(),
            dir: PathBuf::from("/run/efc/i1"),
            launcher: Launcher::Gone {
                message: "gone".into(),
                daemons: vec![("efc-dm".into(), 42)],
            },
            config: None,
        };
        let j = launcher_json(&l);
        assert_eq!(j["launcher"]["state"], "gone");
        assert_eq!(j["launcher"]["daemons"][0]["pid"], 42);
        assert!(j["config"].is_null());
        let b = BusView {
            prefix: "efc_".into(),
            root_dir: PathBuf::from("/tmp/iceoryx2"),
            daemons: None,
            loop_status: Some((3, f64::NAN)),
            channels: vec![crate::status::ChannelNi {
                wavelength_m: 6.25e-7,
                fiber: 1,
                smf_ni: 2.5e-7,
            }],
            shm_files: 2,
            root_files: 5,
        };
        let j = bus_json(&b);
        assert!(j["daemons"].is_null());
        assert_eq!(j["loop"]["iteration"], 3);
        assert!(j["loop"]["smf_ni"].is_null(), "NaN is not JSON");
        let c = &j["loop"]["channels"][0];
        assert_eq!(
            (c["fiber"].as_u64(), c["smf_ni"].as_f64()),
            (Some(1), Some(2.5e-7))
        );
        assert!((c["wavelength_nm"].as_f64().unwrap() - 625.0).abs() < 1e-9);
        assert_eq!(j["files"]["root"], 5);
        // What a script reads back is what was written.
        let text = serde_json::to_string(&j).unwrap();
        let back: Value = serde_json::from_str(&text).unwrap();
        assert_eq!(back, j);
    }
}
