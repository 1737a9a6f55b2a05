//! efc's system tests, as one test binary (one compile and link instead of
//! one per file): each module is one file of `tests/`, named as before, so
//! `cargo nextest run --release -E 'test(/^faults::/)'` or
//! `cargo test --release --test system faults::` runs one file's tests.
//! The shared set-up (a unique bus per test, process guards) is
//! [`common`].

#[path = "align.rs"]
mod align;
#[path = "bad_input.rs"]
mod bad_input;
#[path = "benches.rs"]
mod benches;
#[path = "bus.rs"]
mod bus;
#[path = "calibrate.rs"]
mod calibrate;
#[path = "camera.rs"]
mod camera;
#[path = "claims.rs"]
mod claims;
#[path = "closed_loop.rs"]
mod closed_loop;
mod common;
#[path = "devices.rs"]
mod devices;
#[path = "dm_limits.rs"]
mod dm_limits;
#[path = "dm_safety.rs"]
mod dm_safety;
#[path = "dm_watch.rs"]
mod dm_watch;
#[path = "drivers.rs"]
mod drivers;
#[path = "efcctl_model.rs"]
mod efcctl_model;
#[path = "efcctl_simulate.rs"]
mod efcctl_simulate;
#[path = "estimator.rs"]
mod estimator;
#[path = "faults.rs"]
mod faults;
#[path = "fits_astropy.rs"]
mod fits_astropy;
#[path = "fuzz_targets.rs"]
mod fuzz_targets;
#[path = "hold.rs"]
mod hold;
#[path = "instances.rs"]
mod instances;
#[path = "journal.rs"]
mod journal;
#[path = "json_output.rs"]
mod json_output;
#[path = "launcher.rs"]
mod launcher;
#[path = "measured_jacobian.rs"]
mod measured_jacobian;
#[path = "python_bindings.rs"]
mod python_bindings;
#[path = "python_package.rs"]
mod python_package;
#[path = "replay.rs"]
mod replay;
#[path = "run_products.rs"]
mod run_products;
#[path = "saturation.rs"]
mod saturation;
#[path = "spectral.rs"]
mod spectral;
#[path = "systemd.rs"]
mod systemd;
