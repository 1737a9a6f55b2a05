//! efc-wfsc's integration tests, as one test binary (one compile and link
//! instead of one per file): each module is one file of `tests/`, named as
//! before, so `cargo test --release -p efc-wfsc --test wfsc <file>::` runs
//! one file's tests.

mod common;
#[path = "drift.rs"]
mod drift;
#[path = "ekf.rs"]
mod ekf;
#[path = "floor.rs"]
mod floor;
#[path = "loop.rs"]
mod in_process_loop;
#[path = "jacobian.rs"]
mod jacobian;
#[path = "polarization.rs"]
mod polarization;
#[path = "spectrometer.rs"]
mod spectrometer;
#[path = "studies.rs"]
mod studies;
