//! iceoryx2's own log messages go through `tracing` (efc builds iceoryx2
//! with its `tracing` logger instead of its console one), so `RUST_LOG`,
//! the journal and every log line of a daemon treat them alike.
//! iceoryx2 filters by its own level before handing a message on:
//! [`follow_tracing_level`] sets it to the most verbose level the tracing
//! filter lets through.

use iceoryx2::prelude::{LogLevel, set_log_level};
use tracing::level_filters::LevelFilter;

/// iceoryx2's level for the tracing filter's most verbose level `max`
/// (`None`: no hint, every level may pass).
pub fn iceoryx2_level(max: Option<LevelFilter>) -> LogLevel {
    match max {
        None => LogLevel::Trace,
        Some(LevelFilter::OFF) => LogLevel::Fatal,
        Some(l) if l >= LevelFilter::TRACE => LogLevel::Trace,
        Some(l) if l >= LevelFilter::DEBUG => LogLevel::Debug,
        Some(l) if l >= LevelFilter::INFO => LogLevel::Info,
        Some(l) if l >= LevelFilter::WARN => LogLevel::Warn,
        Some(_) => LogLevel::Error,
    }
}

/// Sets iceoryx2's level to let through what a tracing filter whose most
/// verbose level is `max` would show (call once the subscriber is set).
pub fn follow_tracing_level(max: Option<LevelFilter>) {
    set_log_level(iceoryx2_level(max));
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::{Arc, Mutex};

    /// A writer into a shared buffer (what the subscriber printed).
    #[derive(Clone, Default)]
    struct Buf(Arc<Mutex<Vec<u8>>>);

    impl std::io::Write for Buf {
        fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
            self.0.lock().unwrap().extend_from_slice(b);
            Ok(b.len())
        }
        fn flush(&mut self) -> std::io::Result<()> {
            Ok(())
        }
    }

    #[test]
    fn iceoryx2_messages_reach_the_tracing_subscriber_at_their_level() {
        let buf = Buf::default();
        let out = buf.clone();
        let subscriber = tracing_subscriber::fmt()
            .with_max_level(LevelFilter::WARN)
            .with_ansi(false)
            .with_writer(move || out.clone())
            .finish();
        tracing::subscriber::with_default(subscriber, || {
            follow_tracing_level(Some(LevelFilter::WARN));
            iceoryx2_log::warn!("efc logging test: a warning");
            iceoryx2_log::info!("efc logging test: an info");
        });
        let text = String::from_utf8(buf.0.lock().unwrap().clone()).unwrap();
        assert!(
            text.contains("WARN") && text.contains("efc logging test: a warning"),
            "{text:?}"
        );
        assert!(!text.contains("an info"), "below the filter: {text:?}");
        assert_eq!(iceoryx2_level(Some(LevelFilter::DEBUG)), LogLevel::Debug);
        assert_eq!(iceoryx2_level(Some(LevelFilter::ERROR)), LogLevel::Error);
        assert_eq!(iceoryx2_level(Some(LevelFilter::OFF)), LogLevel::Fatal);
    }
}
