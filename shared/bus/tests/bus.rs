//! efc-bus's integration tests, as one test binary (one compile and link
//! instead of one per file): each module is one file of `tests/`, named as
//! before, so `cargo test --release -p efc-bus --test bus <file>::` runs
//! one file's tests.

#[path = "endpoints.rs"]
mod endpoints;
#[path = "layout.rs"]
mod layout;
#[path = "recording_format.rs"]
mod recording_format;
