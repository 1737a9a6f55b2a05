//! The body of the `recording_reader` fuzz target, shared with the bounded
//! run in `tests/fuzz_targets.rs`: arbitrary bytes as a recording,
//! `RecordingReader` reads the header and iterates every record to the
//! end. It must never panic, and must report errors at offsets inside the
//! input, after the records it returned, with the offset in the message.

use efc_bus::recording::RecordingReader;

/// Reads `data` as a recording to its end; panics on a broken rule.
pub fn check(data: &[u8]) {
    let len = data.len() as u64;
    let reader = match RecordingReader::new(data) {
        Ok(r) => r,
        Err(e) => {
            assert!(
                e.offset() <= len,
                "header error at {} of {len}: {e}",
                e.offset()
            );
            return;
        }
    };
    let mut last: Option<u64> = None;
    for item in reader {
        match item {
            Ok(rec) => {
                assert!(
                    last.is_none_or(|l| rec.offset > l),
                    "record offsets must grow"
                );
                assert!(rec.offset < len, "record at {} of {len}", rec.offset);
                last = Some(rec.offset);
            }
            Err(e) => {
                assert!(e.offset() <= len, "error at {} of {len}: {e}", e.offset());
                assert!(
                    last.is_none_or(|l| e.offset() > l),
                    "error at {} before the last good record at {last:?}",
                    e.offset()
                );
                let msg = e.to_string();
                assert!(
                    msg.contains(&e.offset().to_string()),
                    "offset not in: {msg}"
                );
            }
        }
    }
}
