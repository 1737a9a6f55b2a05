//! efc-hw's integration tests, as one test binary (one compile and link
//! instead of one per file): each module is one file of `tests/`, named as
//! before, so `cargo test --release -p efc-hw --test hw <file>::` runs
//! one file's tests.

#[path = "dm_guard.rs"]
mod dm_guard;
#[path = "plant_drift.rs"]
mod plant_drift;
#[path = "plant_floor.rs"]
mod plant_floor;
#[path = "sim_models.rs"]
mod sim_models;
