//! `efcctl run`'s observer of its run. The loop belongs to the run, and
//! the observer beats on the bus for the whole run
//! ([`efc_sequencer::observer`]): it starts the run ([`session`]), follows
//! it ([`follow`]) and ends it ([`end`]). When it cannot follow the run any
//! more — SIGTERM, SIGHUP, its stdout closed, a write error of a product
//! ([`outside`]) — it stops the loop (the DM keeps its last correction),
//! takes in what the loop sent until it is idle, and closes its files.
//! Ctrl-C pauses the loop and lets go of it.
//!
//! This module holds what it decides apart from the bus endpoints it reads:
//! why it stopped following ([`Loss`], with its exit code), whether the
//! supervisor was lost ([`supervisor_lost`]), whether the run is complete
//! ([`complete`]), and the messages each end prints.

pub mod end;
pub mod follow;
pub mod outside;
pub mod session;

pub use follow::End;
pub use outside::{Say, watch_signals};
pub use session::{Observer, Plan};

use crate::bus_run::Row;
use efc_bus::{DaemonHealth, Liveness};
use std::path::Path;

/// SIGHUP's number.
pub const SIGHUP: i32 = 1;
/// SIGINT's number.
pub const SIGINT: i32 = 2;
/// SIGTERM's number.
pub const SIGTERM: i32 = 15;

/// The supervisor's node name, watched by the observer.
pub const SUPERVISOR: &str = "efc-supervisor";

/// Why `efcctl run` stopped following its run before the end.
#[derive(Debug)]
pub enum Loss {
    /// A signal (its number): SIGTERM or SIGHUP.
    Signal(i32),
    /// stdout's reader went away (`| head`).
    Stdout(std::io::Error),
    /// Writing a product failed (the message names the file).
    Write(String),
}

impl Loss {
    /// What happened, for the message.
    pub fn describe(&self) -> String {
        match self {
            Loss::Signal(SIGHUP) => "SIGHUP".into(),
            Loss::Signal(SIGINT) => "SIGINT".into(),
            Loss::Signal(SIGTERM) => "SIGTERM".into(),
            Loss::Signal(_) => "a signal".into(),
            Loss::Stdout(e) => format!("stdout closed ({e})"),
            Loss::Write(e) => format!("write error: {e}"),
        }
    }

    /// The exit code: 128 + the signal's number, 141 after stdout closed,
    /// 1 after a write error.
    pub fn code(&self) -> u8 {
        match self {
            Loss::Signal(n) => 128u8.saturating_add(u8::try_from(*n).unwrap_or(0)),
            Loss::Stdout(_) => 141,
            Loss::Write(_) => 1,
        }
    }
}

/// "restarted" or "died" if the supervisor, among the daemons `health`
/// reports, did since the run started.
pub fn supervisor_lost(health: &[DaemonHealth]) -> Option<&'static str> {
    health.iter().find(|d| d.name == SUPERVISOR).and_then(|d| {
        if d.restarts > 0 {
            Some("restarted")
        } else if d.liveness == Liveness::Dead {
            Some("died")
        } else {
            None
        }
    })
}

/// Whether the run of `iterations` is complete: an iteration restarted
/// after a fault has two rows (both kept in `iterations.csv`), so
/// completion is the last row being the last iteration's.
pub fn complete(rows: &[Row], iterations: u64) -> bool {
    rows.last().is_some_and(|r| r.iteration == iterations)
}

/// Why a run (of `total` iterations, products in `dir`) whose supervisor
/// was lost (`how`) after `done` iterations ended.
pub fn lost_message(how: &str, done: u64, total: u64, dir: &Path) -> String {
    format!(
        "efc-supervisor {how} during the run after {done} of {total} iterations: the run is lost \
         (the DM writer put the DM in its safe state); products so far in {}",
        dir.display()
    )
}

/// Why the observer stopped the loop (`loss`) after `done` of `total`
/// iterations, and what else failed (`problems`).
pub fn stopped_message(
    loss: &Loss,
    done: u64,
    total: u64,
    dir: &Path,
    problems: &[String],
) -> String {
    let mut message = format!(
        "{}: the loop was stopped after {} of {} iterations (the DM keeps its last \
         correction); products so far in {}",
        loss.describe(),
        done,
        total,
        dir.display()
    );
    for p in problems {
        message.push_str(&format!("; {p}"));
    }
    message
}

/// After Ctrl-C: the supervisor's answer to the pause (`answer`) and how to
/// go on.
pub fn interrupted_message(answer: &str, dir: &Path) -> String {
    format!(
        "interrupted: {answer}; `efcctl resume` continues the run, `efcctl stop` ends it (products so far in {})",
        dir.display()
    )
}

/// A run that ended after `done` of `total` iterations, as the supervisor
/// says (`why`).
pub fn ended_early_message(done: u64, total: u64, why: &str, dir: &Path) -> String {
    format!(
        "the run ended after {done} of {total} iterations: {why} (products so far in {})",
        dir.display()
    )
}

/// Whether the supervisor's reason for an early end (`why`) is the
/// operator's stop (no error).
pub fn stopped_by_operator(why: &str) -> bool {
    why.contains("stopped by the operator")
}

/// The last line of a run: `done` iterations in `elapsed_s` [s], the
/// products in `dir`, `messages` recorded.
pub fn done_message(done: u64, elapsed_s: f64, dir: &Path, messages: u64) -> String {
    format!(
        "{} iterations in {:.1} s; wrote {} ({} messages recorded)",
        done,
        elapsed_s,
        dir.display(),
        messages
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    fn health(name: &str, liveness: Liveness, restarts: u32) -> DaemonHealth {
        DaemonHealth {
            name: name.into(),
            liveness,
            age: None,
            deadline: Duration::from_secs(1),
            last: None,
            restarts,
        }
    }

    #[test]
    fn the_supervisor_is_lost_when_it_restarts_or_dies() {
        let alive = health(SUPERVISOR, Liveness::Alive, 0);
        assert_eq!(supervisor_lost(&[alive]), None);
        let dead = health(SUPERVISOR, Liveness::Dead, 0);
        assert_eq!(supervisor_lost(&[dead]), Some("died"));
        let restarted = health(SUPERVISOR, Liveness::Dead, 1);
        assert_eq!(supervisor_lost(&[restarted]), Some("restarted"));
        let other = health("efc-dm", Liveness::Dead, 3);
        assert_eq!(supervisor_lost(&[other]), None);
        assert_eq!(supervisor_lost(&[]), None);
    }

    #[test]
    fn a_loss_has_its_exit_code_and_words() {
        assert_eq!(Loss::Signal(SIGTERM).code(), 143);
        assert_eq!(Loss::Signal(SIGHUP).describe(), "SIGHUP");
        assert_eq!(Loss::Signal(9).describe(), "a signal");
        assert_eq!(Loss::Signal(300).code(), 128);
        let pipe = std::io::Error::from(std::io::ErrorKind::BrokenPipe);
        assert_eq!(Loss::Stdout(pipe).code(), 141);
        let w = Loss::Write("x.csv: full".into());
        assert_eq!(
            (w.code(), w.describe()),
            (1, "write error: x.csv: full".into())
        );
    }

    #[test]
    fn the_messages_name_the_counts_and_the_directory() {
        let dir = Path::new("runs/a");
        let m = stopped_message(&Loss::Signal(SIGTERM), 3, 10, dir, &["x: y".into()]);
        assert!(m.starts_with("SIGTERM: the loop was stopped after 3 of 10 iterations"));
        assert!(m.ends_with("products so far in runs/a; x: y"));
        assert!(lost_message("died", 2, 5, dir).starts_with("efc-supervisor died during"));
        assert!(interrupted_message("paused", dir).starts_with("interrupted: paused; "));
        let early = ended_early_message(1, 4, "stopped by the operator", dir);
        assert!(stopped_by_operator(&early));
        assert_eq!(
            done_message(4, 1.26, dir, 9),
            "4 iterations in 1.3 s; wrote runs/a (9 messages recorded)"
        );
    }

    #[test]
    fn a_run_is_complete_with_its_last_iterations_row() {
        let row = |iteration| Row {
            iteration,
            ni_smf: 1e-8,
            ni_camera: f64::NAN,
            dm_rms_m: 0.0,
            dm_pv_m: 0.0,
            t_s: 0.0,
            dm_states: 0,
            channels: Vec::new(),
        };
        assert!(!complete(&[], 0));
        assert!(complete(&[row(1), row(2), row(2)], 2));
        assert!(!complete(&[row(1), row(2), row(1)], 2));
    }
}
