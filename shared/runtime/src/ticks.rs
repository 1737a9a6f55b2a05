//! A periodic job of a command-line tool: called every period until it says
//! it is done, fails, or SIGTERM/SIGINT arrives (`efcctl bus heartbeat`,
//! `efcctl record`).

use std::time::Duration;

/// Calls `tick` every `period` (the first call at once) on a
/// current-thread runtime, until it returns `Ok(true)` (done), an error
/// (returned), or SIGTERM or SIGINT arrives (`Ok(())`). A `period` of zero
/// is taken as 1 ms.
pub fn until_signal<E: From<std::io::Error>>(
    period: Duration,
    mut tick: impl FnMut() -> Result<bool, E>,
) -> Result<(), E> {
    let period = period.max(Duration::from_millis(1));
    let rt = crate::runtime()?;
    rt.block_on(async {
        let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())?;
        let mut interval = tokio::time::interval(period);
        loop {
            tokio::select! {
                _ = interval.tick() => if tick()? { break; },
                _ = term.recv() => break,
                _ = tokio::signal::ctrl_c() => break,
            }
        }
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ticks_until_done_and_passes_errors_on() {
        let mut n = 0;
        let done: Result<(), std::io::Error> = until_signal(Duration::ZERO, || {
            n += 1;
            Ok(n == 3)
        });
        assert!(done.is_ok());
        assert_eq!(n, 3);
        let failed = until_signal(Duration::from_millis(1), || {
            Err::<bool, _>(std::io::Error::other("full disk"))
        });
        assert_eq!(failed.unwrap_err().to_string(), "full disk");
    }
}
