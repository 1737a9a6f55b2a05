//! efc-runs: a closed-loop run as it is kept on disk.
//!
//! A run writes one directory ([`rundir`]: new for each run, never mixed
//! with another's files) holding its products ([`products`]: the
//! configuration, `iterations.csv`, the NI plot, the DM surface, the PSF
//! before and after, as FITS and PNG), written by one writer for the loop
//! over the bus (`efcctl run`, [`bus_run`]) and the loop in one process
//! (`efcctl simulate`, [`sim_run`], run by [`sim_loop`]), and its bus recording, a file that only
//! ever holds whole records ([`record_file`]). [`analysis`] reads a
//! recording back: where an iteration's time went, hop by hop; [`budget`]
//! the loop's wall time against the bench's physics.
//! [`observe`] is `efcctl run`'s observer: it starts the run, follows it,
//! decides why it stopped and whether the supervisor was lost, and ends it
//! with its products and messages; [`run_config`] checks and keeps the
//! configuration the daemons run, and [`control`] is one request to the
//! supervisor (pause, resume, stop, status) and its answer.
//! [`tap_file`] records an instance's traffic into a file and replays one;
//! [`bus_opts`] says which bus a tool talks on.
//! `efcctl model`'s evaluation and products are [`model_run`] and
//! [`model_products`]; `efcctl calibrate`'s Jacobian file is [`calibration`].
//!
//! ```
//! use efc_runs::rundir::dated_name;
//!
//! // A run without `--out` gets a directory named by its start (UTC).
//! assert_eq!(dated_name(951_868_799), "20000229-235959");
//! ```

pub mod align;
pub mod align_bus;
pub mod analysis;
pub mod budget;
pub mod bus_opts;
pub mod bus_run;
pub mod calibration;
pub mod control;
pub mod cubes;
pub mod fits_meta;
pub mod maps;
pub mod measured;
pub mod measured_bus;
pub mod model_products;
pub mod model_run;
pub mod observe;
pub mod products;
pub mod record_file;
pub mod run_config;
pub mod rundir;
pub mod sim_loop;
pub mod sim_run;
pub mod spectral;
pub mod tap_file;
pub mod trace;
pub mod traffic;

/// An error of writing or reading a run's files.
#[derive(Debug, thiserror::Error)]
pub enum RunsError {
    /// The operator's input is at fault (a usage error, exit code 2).
    #[error("{0}")]
    Input(String),
    /// An I/O operation failed; `what` says which, naming its file.
    #[error("{what}: {err}")]
    Io {
        /// What was being done (`creating runs/x`).
        what: String,
        /// The failure.
        err: std::io::Error,
    },
    /// A FITS file could not be written or read.
    #[error(transparent)]
    Fits(#[from] efc_io::fits::FitsError),
    /// A PNG could not be rendered or written.
    #[error(transparent)]
    Render(#[from] efc_io::render::RenderError),
    /// A recording could not be read.
    #[error(transparent)]
    Recording(#[from] efc_bus::recording::RecordingError),
    /// The bus failed.
    #[error(transparent)]
    Bus(#[from] efc_bus::BusError),
    /// `efcctl run`'s observer stopped the loop (a signal, its stdout
    /// closed, a write error): the process exits with `code`.
    #[error("{message}")]
    Stopped {
        /// The exit code ([`observe::Loss::code`]).
        code: u8,
        /// What happened, and where the products are.
        message: String,
    },
    /// Recording or replaying the bus's traffic failed.
    #[error(transparent)]
    Tap(#[from] efc_bus::tap::TapError),
    /// Any other failure, said in full.
    #[error("{0}")]
    Failed(String),
}

impl RunsError {
    /// Whether the operator's input is at fault.
    pub fn is_input(&self) -> bool {
        matches!(self, RunsError::Input(_))
    }

    /// A mapper of an I/O error to [`RunsError::Io`] saying `what`.
    pub fn io(what: impl Into<String>) -> impl FnOnce(std::io::Error) -> RunsError {
        let what = what.into();
        move |err| RunsError::Io { what, err }
    }
}

/// `e` and each of its sources, joined by `": "` (as `anyhow` shows an error
/// with `{:#}`).
pub fn chain(e: &dyn std::error::Error) -> String {
    let mut s = e.to_string();
    let mut cur = e.source();
    while let Some(c) = cur {
        s.push_str(": ");
        s.push_str(&c.to_string());
        cur = c.source();
    }
    s
}

/// A new scratch directory for a unit test, named by `what` and the process.
#[cfg(test)]
pub(crate) fn scratch(what: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("efc-runs-{what}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}
