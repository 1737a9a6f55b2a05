//! efc-bench: measurements of a running efc system.
//!
//! [`latency`] measures the bus between two processes: one pings on an
//! instance `<base>-ping`, the other echoes on `<base>-pong` (each direction
//! its own services), for three payloads ([`latency::Payload`]) and three
//! ways to wait ([`latency::Wait`]); per message the round trip and the
//! one-way latency of the echo. [`loop_config`] makes the configuration of
//! `efcctl bench loop` (a fast bench, a private instance, CPU placement)
//! from a bench configuration, [`loop_run`] starts, measures and reports
//! it; [`bus_bench`] runs every latency case against an echo process.
//!
//! ```
//! use efc_bench::latency::{Wait, stats};
//!
//! assert_eq!(Wait::parse("tokio").unwrap(), Wait::Tokio);
//! // Latencies [ns] in, statistics [µs] out.
//! let s = stats(vec![1_000, 2_000, 3_000]);
//! assert_eq!((s.median, s.max), (2.0, 3.0));
//! ```

pub mod bus_bench;
pub mod latency;
pub mod loop_config;
pub mod loop_run;

/// An error of a measurement.
#[derive(Debug, thiserror::Error)]
pub enum BenchError {
    /// The bus failed.
    #[error(transparent)]
    Bus(#[from] efc_bus::BusError),
    /// A bad argument (an unknown payload or wait).
    #[error("{0}")]
    Input(String),
    /// The other side did not answer in time (what was awaited).
    #[error("{0}")]
    Timeout(String),
    /// The configuration could not be read or made.
    #[error("{0}")]
    Config(String),
    /// An I/O operation failed.
    #[error(transparent)]
    Io(#[from] std::io::Error),
    /// A run's recording could not be read.
    #[error(transparent)]
    Runs(#[from] efc_runs::RunsError),
    /// Any other failure, said in full.
    #[error("{0}")]
    Failed(String),
}
