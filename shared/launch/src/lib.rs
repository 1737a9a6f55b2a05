//! efc-launch: the daemons of an instance as processes.
//!
//! Without systemd, `efcctl up` starts a *launcher* that runs the daemons
//! of the roster ([`efc_bus::roster::Daemon`]) as supervised children:
//! started in order, restarted when they exit (never after exit code 2, a
//! bad configuration), stopped in reverse order ([`supervise`]). Its state
//! — a pid file and one line per daemon — lives in the instance's state
//! directory ([`state`]), so that `status` and `down` can read it, also
//! after the launcher died; [`procs`] tells a live process from a reused
//! pid. With systemd, the daemons are units: [`systemd`] builds and parses
//! the `systemctl` calls, [`install`] writes the units, snippets and the
//! configuration into a root. [`alive`] waits for an instance's heartbeats.
//!
//! The commands are here too, for efcctl to parse arguments and print:
//! `up` ([`checks`], [`up`], then [`launcher`] in its own process), `down` ([`down`]),
//! both with systemd ([`target`]), `status` ([`status`], [`status_table`]) and `install`
//! ([`install_plan`]).
//!
//! ```
//! use efc_launch::select::selection;
//!
//! // `--only` keeps the start order of the roster.
//! let names = selection(&["efc-dm".to_string(), "efc-plant".to_string()]).unwrap();
//! assert_eq!(names, ["efc-plant", "efc-dm"]);
//! assert!(selection(&["efc-nope".to_string()]).unwrap_err().is_input());
//! ```

pub mod alive;
pub mod checks;
pub mod down;
pub mod error;
pub mod install;
pub mod install_plan;
pub mod instance;
pub mod launcher;
pub mod procs;
pub mod select;
pub mod state;
pub mod status;
pub mod status_json;
pub mod status_table;
pub mod supervise;
pub mod systemd;
pub mod target;
pub mod up;
pub mod watch;

pub use error::LaunchError;

/// A directory for a unit test, named for `name` and this process.
#[cfg(test)]
pub(crate) fn test_dir(name: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("efc-launch-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}
