//! The daemons as systemd services: the `systemctl` calls of `efcctl up`,
//! `down` and `status` with `--systemd` (one unit per daemon of the roster,
//! in `systemd/`, installed by [`crate::install`]).
//!
//! The command lines are built by pure functions ([`systemctl_args`]) and
//! `systemctl show`'s output is parsed by one ([`parse_show`]), so both are
//! tested without systemd; [`explain`] turns a failed call into an error
//! that says what to do, above all on a machine not run by systemd.

use crate::LaunchError;
use efc_bus::roster::Daemon;
use std::process::Command;

/// The target that wants every unit.
pub const TARGET: &str = "efc.target";

/// The configuration the units run with (`--config`).
pub const INSTALLED_CONFIG: &str = "/etc/efc/efc.toml";

/// The properties `status --systemd` shows.
pub const PROPERTIES: [&str; 6] = [
    "Id",
    "LoadState",
    "ActiveState",
    "SubState",
    "MainPID",
    "NRestarts",
];

/// A `systemctl` call of efcctl.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Action {
    /// `systemctl start efc.target`.
    Start,
    /// `systemctl stop efc.target`.
    Stop,
    /// `systemctl show` of the target and every unit.
    Show,
}

impl Action {
    /// The plain `efcctl` command that does the same without systemd, and
    /// what it does.
    fn without_systemd(self) -> &'static str {
        match self {
            Action::Start => "`efcctl up` runs the daemons under efcctl's own launcher",
            Action::Stop => "`efcctl down` stops the daemons of efcctl's own launcher",
            Action::Show => "`efcctl status` shows the daemons of efcctl's own launcher",
        }
    }

    /// The flag's command, for messages.
    fn with_systemd(self) -> &'static str {
        match self {
            Action::Start => "efcctl up --systemd",
            Action::Stop => "efcctl down --systemd",
            Action::Show => "efcctl status --systemd",
        }
    }
}

/// The arguments of `systemctl` (without the program name) for `action`.
pub fn systemctl_args(action: Action) -> Vec<String> {
    match action {
        Action::Start => vec!["start".into(), TARGET.into()],
        Action::Stop => vec!["stop".into(), TARGET.into()],
        Action::Show => {
            let mut v = vec![
                "show".to_string(),
                format!("--property={}", PROPERTIES.join(",")),
                TARGET.to_string(),
            ];
            v.extend(Daemon::ALL.map(Daemon::unit));
            v
        }
    }
}

/// What `systemctl show` says of one unit.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct UnitState {
    /// The unit's name (`efc-dm.service`).
    pub id: String,
    /// `loaded`, `not-found`, …
    pub load_state: String,
    /// `active`, `activating`, `deactivating`, `inactive`, `failed`.
    pub active_state: String,
    /// `running`, `auto-restart`, `dead`, …
    pub sub_state: String,
    /// The main process (none when 0).
    pub main_pid: Option<u32>,
    /// Automatic restarts since the unit was last started by hand.
    pub n_restarts: Option<u32>,
}

impl UnitState {
    /// The daemon's name (the unit's without `.service`).
    pub fn daemon(&self) -> &str {
        self.id.strip_suffix(".service").unwrap_or(&self.id)
    }

    /// Started and not stopping (running, or still starting).
    pub fn is_up(&self) -> bool {
        matches!(self.active_state.as_str(), "active" | "activating")
    }
}

/// Parses `systemctl show --property=…` of several units: one block of
/// `Key=value` lines per unit, blocks separated by empty lines.
pub fn parse_show(text: &str) -> Vec<UnitState> {
    let mut out = Vec::new();
    let mut cur: Option<UnitState> = None;
    for line in text.lines().chain(std::iter::once("")) {
        if line.trim().is_empty() {
            if let Some(u) = cur.take() {
                out.push(u);
            }
            continue;
        }
        let Some((k, v)) = line.split_once('=') else {
            continue;
        };
        let u = cur.get_or_insert_with(UnitState::default);
        let v = v.trim().to_string();
        match k.trim() {
            "Id" => u.id = v,
            "LoadState" => u.load_state = v,
            "ActiveState" => u.active_state = v,
            "SubState" => u.sub_state = v,
            "MainPID" => u.main_pid = v.parse().ok().filter(|&p: &u32| p != 0),
            "NRestarts" => u.n_restarts = v.parse().ok(),
            _ => {}
        }
    }
    out
}

/// Whether `systemctl`'s stderr says that systemd does not run this system.
pub fn not_run_by_systemd(stderr: &str) -> bool {
    stderr.contains("System has not been booted with systemd")
        || stderr.contains("Failed to connect to bus")
        || stderr.contains("Failed to connect to system scope bus")
}

/// The error of a failed `systemctl` call for `action`: `code` its exit
/// code (`None`: killed by a signal), `stderr` what it said.
pub fn explain(action: Action, code: Option<i32>, stderr: &str) -> LaunchError {
    let said = stderr.trim();
    let cmd = format!("systemctl {}", systemctl_args(action).join(" "));
    if not_run_by_systemd(said) {
        return LaunchError::Input(format!(
            "`{}`: this system is not run by systemd (`{cmd}` said: {}); without --systemd, {}",
            action.with_systemd(),
            said.lines().next().unwrap_or(""),
            action.without_systemd()
        ));
    }
    let hint = if said.contains("not found") || said.contains("not loaded") {
        "; are the units installed? `efcctl install`, then `systemctl daemon-reload`"
    } else if said.contains("Access denied") || said.contains("Interactive authentication") {
        "; run it as root (sudo)"
    } else {
        "; `systemctl status 'efc-*'` and `journalctl -u 'efc-*'` tell more"
    };
    LaunchError::Failed(format!(
        "`{cmd}` failed ({}): {said}{hint}",
        code.map_or("killed by a signal".to_string(), |c| format!("exit {c}"))
    ))
}

/// Runs `systemctl` for `action`; its standard output.
pub fn systemctl(action: Action) -> Result<String, LaunchError> {
    let args = systemctl_args(action);
    let out = match Command::new("systemctl").args(&args).output() {
        Ok(o) => o,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return Err(LaunchError::Input(format!(
                "`{}`: systemctl is not installed, this system is not run by systemd; \
                 without --systemd, {}",
                action.with_systemd(),
                action.without_systemd()
            )));
        }
        Err(e) => return Err(LaunchError::io("running systemctl")(e)),
    };
    if !out.status.success() {
        return Err(explain(
            action,
            out.status.code(),
            &String::from_utf8_lossy(&out.stderr),
        ));
    }
    Ok(String::from_utf8_lossy(&out.stdout).into_owned())
}

/// The target's and every unit's state (target first, then the units of
/// [`Daemon::ALL`]).
pub fn states() -> Result<Vec<UnitState>, LaunchError> {
    Ok(parse_show(&systemctl(Action::Show)?))
}

/// The table of `status --systemd`.
pub fn table(states: &[UnitState]) -> String {
    let mut s = format!(
        "{:<24} {:<12} {:<14} {:>8} {:>9}\n",
        "unit", "active", "sub", "main pid", "restarts"
    );
    for u in states {
        let active = if u.load_state == "loaded" || u.load_state.is_empty() {
            u.active_state.clone()
        } else {
            u.load_state.clone()
        };
        s.push_str(&format!(
            "{:<24} {:<12} {:<14} {:>8} {:>9}\n",
            u.id,
            active,
            u.sub_state,
            u.main_pid.map_or("-".into(), |p| p.to_string()),
            u.n_restarts.map_or("-".into(), |n| n.to_string())
        ));
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn command_lines() {
        assert_eq!(systemctl_args(Action::Start), ["start", "efc.target"]);
        assert_eq!(systemctl_args(Action::Stop), ["stop", "efc.target"]);
        let show = systemctl_args(Action::Show);
        assert_eq!(
            show[..3],
            [
                "show",
                "--property=Id,LoadState,ActiveState,SubState,MainPID,NRestarts",
                "efc.target"
            ]
        );
        assert_eq!(show.len(), 3 + Daemon::ALL.len());
        assert_eq!(show[3], "efc-plant.service");
        assert_eq!(show[10], "efc-supervisor.service");
    }

    #[test]
    fn show_output_is_parsed_per_unit() {
        let text = "Id=efc.target\nLoadState=loaded\nActiveState=active\nSubState=active\n\
                    MainPID=0\nNRestarts=\n\n\
                    Id=efc-dm.service\nLoadState=loaded\nActiveState=active\nSubState=running\n\
                    MainPID=4242\nNRestarts=2\n\n\
                    Id=efc-recorder.service\nLoadState=not-found\nActiveState=inactive\n\
                    SubState=dead\nMainPID=0\nNRestarts=0\n";
        let s = parse_show(text);
        assert_eq!(s.len(), 3);
        assert_eq!(s[0].id, "efc.target");
        assert_eq!(s[0].main_pid, None);
        assert_eq!(s[0].n_restarts, None);
        assert_eq!(
            s[1],
            UnitState {
                id: "efc-dm.service".into(),
                load_state: "loaded".into(),
                active_state: "active".into(),
                sub_state: "running".into(),
                main_pid: Some(4242),
                n_restarts: Some(2),
            }
        );
        assert_eq!(s[1].daemon(), "efc-dm");
        assert!(s[1].is_up());
        assert!(!s[2].is_up());
        let t = table(&s);
        assert!(t.lines().nth(2).unwrap().contains("4242"), "{t}");
        assert!(t.lines().nth(3).unwrap().contains("not-found"), "{t}");
    }

    #[test]
    fn a_system_without_systemd_is_named_with_the_plain_command() {
        let stderr = "System has not been booted with systemd as init system (PID 1). Can't operate.\n\
                      Failed to connect to bus: Host is down\n";
        let e = explain(Action::Start, Some(1), stderr);
        let msg = e.to_string();
        assert!(e.is_input());
        assert!(msg.contains("`efcctl up --systemd`"), "{msg}");
        assert!(
            msg.contains("without --systemd, `efcctl up` runs the daemons"),
            "{msg}"
        );
        assert!(msg.contains("not run by systemd"), "{msg}");
        let msg = explain(Action::Show, Some(1), stderr).to_string();
        assert!(
            msg.contains("without --systemd, `efcctl status` shows"),
            "{msg}"
        );
        let e = explain(Action::Stop, Some(5), "Unit efc.target not loaded.");
        assert!(!e.is_input());
        assert!(e.to_string().contains("efcctl install"), "{e}");
        assert!(e.to_string().contains("exit 5"), "{e}");
    }
}
