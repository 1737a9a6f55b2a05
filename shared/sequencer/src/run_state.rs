//! The run state machine: the states a run goes through (as published in
//! `loop/status`) and the events that move it.

efc_bus::wire_enum! {
    /// The supervisor's run state (as published in `loop/status`).
    pub enum RunState {
        /// No run.
        Idle = 0,
        /// Measuring calibrations (P0, dark) before a run.
        Calibrating = 1,
        /// Iterating.
        Running = 2,
        /// Paused by the operator or by a fault; resumes where it stopped.
        Paused = 3,
        /// Finishing the current step, then idle.
        Stopping = 4,
        /// A daemon is unhealthy: the loop waits for it.
        Faulted = 5,
    }
}

/// What drives the run state.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RunEvent {
    /// `control` start.
    Start,
    /// Calibrations done.
    Calibrated,
    /// `control` pause.
    Pause,
    /// `control` resume.
    Resume,
    /// `control` stop.
    Stop,
    /// A daemon went silent or died.
    Fault,
    /// Every daemon is healthy again.
    Recovered,
    /// The last iteration is done, or stopping finished.
    Done,
}

impl RunState {
    /// The state after `ev`, or why `ev` is refused in this state.
    pub fn next(self, ev: RunEvent) -> Result<RunState, &'static str> {
        use RunEvent as E;
        use RunState as S;
        match (self, ev) {
            (S::Idle, E::Start) => Ok(S::Calibrating),
            (S::Calibrating, E::Calibrated) => Ok(S::Running),
            (S::Running, E::Pause) => Ok(S::Paused),
            (S::Paused, E::Resume) => Ok(S::Running),
            (S::Running | S::Paused | S::Calibrating | S::Faulted, E::Stop) => Ok(S::Stopping),
            (S::Running | S::Calibrating | S::Paused, E::Fault) => Ok(S::Faulted),
            (S::Faulted, E::Recovered) => Ok(S::Paused),
            (S::Running | S::Stopping, E::Done) => Ok(S::Idle),
            (S::Faulted, E::Fault) => Ok(S::Faulted),
            (_, E::Start) => Err("a run is already in progress"),
            (S::Idle, _) => Err("no run in progress"),
            (S::Faulted, E::Resume) => {
                Err("a daemon is unhealthy: the loop resumes when it is back (or stop)")
            }
            _ => Err("not possible in this state"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::{RunEvent as E, RunState as S};

    #[test]
    fn every_transition() {
        let all_s = S::ALL;
        let all_e = [
            E::Start,
            E::Calibrated,
            E::Pause,
            E::Resume,
            E::Stop,
            E::Fault,
            E::Recovered,
            E::Done,
        ];
        let allowed = [
            (S::Idle, E::Start, S::Calibrating),
            (S::Calibrating, E::Calibrated, S::Running),
            (S::Calibrating, E::Stop, S::Stopping),
            (S::Calibrating, E::Fault, S::Faulted),
            (S::Running, E::Pause, S::Paused),
            (S::Running, E::Stop, S::Stopping),
            (S::Running, E::Fault, S::Faulted),
            (S::Running, E::Done, S::Idle),
            (S::Paused, E::Resume, S::Running),
            (S::Paused, E::Stop, S::Stopping),
            (S::Paused, E::Fault, S::Faulted),
            (S::Stopping, E::Done, S::Idle),
            (S::Faulted, E::Stop, S::Stopping),
            (S::Faulted, E::Fault, S::Faulted),
            (S::Faulted, E::Recovered, S::Paused),
        ];
        for s in all_s {
            for e in all_e {
                let want = allowed
                    .iter()
                    .find(|(a, b, _)| *a == s && *b == e)
                    .map(|t| t.2);
                assert_eq!(s.next(e).ok(), want, "{s:?} + {e:?}");
            }
            assert_eq!(S::from_u32(s as u32), Some(s));
            assert_eq!(S::try_from(s as u32), Ok(s));
        }
        assert_eq!(S::try_from(6), Err(6));
        assert!(S::Running.next(E::Start).unwrap_err().contains("already"));
        // A fault pauses the loop; recovery leaves it paused until resumed.
        let s = S::Running
            .next(E::Fault)
            .unwrap()
            .next(E::Recovered)
            .unwrap();
        assert_eq!(s.next(E::Resume), Ok(S::Running));
    }
}
