//! efc-config's integration tests, as one test binary (one compile and link
//! instead of one per file): each module is one file of `tests/`, named as
//! before, so `cargo test --release -p efc-config --test config <file>::` runs
//! one file's tests.

#[path = "maps.rs"]
mod maps;
#[path = "validation.rs"]
mod validation;
