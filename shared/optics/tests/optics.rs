//! efc-optics's integration tests, as one test binary (one compile and link
//! instead of one per file): each module is one file of `tests/`, named as
//! before, so `cargo test --release -p efc-optics --test optics <file>::` runs
//! one file's tests.

#[path = "bench_model.rs"]
mod bench_model;
mod common;
#[path = "coupling.rs"]
mod coupling;
#[path = "floor.rs"]
mod floor;
#[path = "lp_modes.rs"]
mod lp_modes;
#[path = "physics.rs"]
mod physics;
#[path = "zernike.rs"]
mod zernike;
