//! The camera's rule for a frame of a requested DM state: expose until a
//! frame was taken entirely under that state (or a later one), discarding
//! a frame whose exposure spanned a DM change or came from an older state,
//! at most `retries` times more.

use crate::devices::{Camera, HwError, RawFrame};
use efc_bus::schema::NO_SEQ;

/// Exposes `device` for `exposure_s` [s] until a frame of DM state
/// `dm_state` or a later one comes (any frame when it is [`NO_SEQ`]),
/// retrying up to `retries` times; the last discard's reason otherwise. A
/// device error other than a DM change ends it at once.
pub fn expose_for(
    device: &mut dyn Camera,
    dm_state: u64,
    exposure_s: f64,
    retries: u32,
) -> Result<RawFrame, HwError> {
    let mut last = None;
    for _ in 0..=retries {
        match device.expose(exposure_s) {
            Ok(f) => {
                let state = f.dm_state.unwrap_or(NO_SEQ);
                if dm_state == NO_SEQ || (state != NO_SEQ && state >= dm_state) {
                    return Ok(f);
                }
                tracing::debug!(
                    state,
                    want = dm_state,
                    "frame of an older DM state discarded"
                );
                last = Some(HwError::StateChanged {
                    before: state,
                    after: dm_state,
                });
            }
            Err(e @ HwError::StateChanged { .. }) => {
                tracing::info!("frame discarded: {e}");
                last = Some(e);
            }
            Err(e) => return Err(e),
        }
    }
    Err(last.unwrap_or(HwError::Invalid {
        device: "camera",
        reason: "no exposure".into(),
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A camera whose frames come from the scripted states (`Err` for a
    /// DM change during the exposure).
    struct Scripted(Vec<Result<u64, ()>>);

    impl Camera for Scripted {
        fn size(&self) -> usize {
            1
        }
        fn expose(&mut self, _exposure_s: f64) -> Result<RawFrame, HwError> {
            match self.0.remove(0) {
                Ok(s) => Ok(RawFrame {
                    pixels_adu: vec![0.0],
                    size: 1,
                    saturated: 0,
                    t_start_ns: 0,
                    dm_state: Some(s),
                }),
                Err(()) => Err(HwError::StateChanged {
                    before: 0,
                    after: 1,
                }),
            }
        }
    }

    #[test]
    fn frames_of_older_states_and_spanning_a_change_are_retaken() {
        let mut cam = Scripted(vec![Ok(4), Err(()), Ok(5)]);
        let f = expose_for(&mut cam, 5, 0.01, 2).unwrap();
        assert_eq!(f.dm_state, Some(5));
        // Out of retries: the last discard's reason.
        let mut cam = Scripted(vec![Ok(4), Err(())]);
        let e = expose_for(&mut cam, 5, 0.01, 1).unwrap_err();
        assert!(matches!(e, HwError::StateChanged { .. }), "{e}");
        // Any state for a request of none; a later state for one.
        assert!(expose_for(&mut Scripted(vec![Ok(1)]), NO_SEQ, 0.01, 0).is_ok());
        assert!(expose_for(&mut Scripted(vec![Ok(9)]), 5, 0.01, 0).is_ok());
    }
}
