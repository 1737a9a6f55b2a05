//! Arbitrary UTF-8 as a configuration file: `Config::from_toml` (what
//! `Config::load` runs on the file's text) must never panic, and every
//! error must name the origin and a key (the rules:
//! `fuzz/bodies/config_parse.rs`, also run over the seeds by
//! `tests/fuzz_targets.rs`).

#![no_main]

use libfuzzer_sys::fuzz_target;

#[path = "../bodies/config_parse.rs"]
mod body;

fuzz_target!(|text: &str| body::check(text));
