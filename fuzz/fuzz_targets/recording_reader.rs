//! Arbitrary bytes as a recording: `RecordingReader` reads the header and
//! iterates every record to the end. It must never panic, and must report
//! errors at offsets inside the input, after the records it returned, with
//! the offset in the message (the rules: `fuzz/bodies/recording_reader.rs`,
//! also run over the seeds by `tests/fuzz_targets.rs`).

#![no_main]

use libfuzzer_sys::fuzz_target;

#[path = "../bodies/recording_reader.rs"]
mod body;

fuzz_target!(|data: &[u8]| body::check(data));
