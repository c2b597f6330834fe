//! A scan session's life as an explicit transition table: what each state allows, and
//! where each input leads. The daemon's API answers a request with what this table says
//! (202 when the input is allowed now, 409 when it is not), and every transition it takes
//! is published as an event.

use serde::{Deserialize, Serialize};

/// Where a session is.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "kebab-case")]
pub enum State {
    /// Created, not started (waiting in the queue).
    Idle,
    /// Capturing.
    Running,
    /// A pause was asked for; it takes effect at the next light boundary.
    Pausing,
    /// Stopped between two lights, every light off; resumes where it stopped.
    Paused,
    /// A device fault or a safety limit stopped it between lights, every light off; it
    /// resumes from the light it was on when the operator says so.
    Suspended,
    /// The capture waits, every light off, for the operator to do something at the rig
    /// (lay the white board over the artwork, or take it away) and confirm it.
    Waiting,
    /// An abort was asked for: lights going off, arm parking.
    Stopping,
    /// Every frame is captured and the rig given back (the queue's next capture may
    /// start); the reconstruction runs in the daemon's pool.
    Reconstructing,
    /// Every frame captured and the reconstruction written.
    Completed,
    /// Stopped by the operator before the end.
    Aborted,
    /// Stopped by an error it cannot resume from.
    Failed,
    /// The daemon stopped (a crash, a power cut) while the session ran: the frames on
    /// disk are kept; `resume` goes on from the first that is not durable, as the
    /// uninterrupted session would have.
    Interrupted,
}

/// What can happen to a session: an operator's request, or the capture's report.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "kebab-case")]
pub enum Input {
    /// The rig is free and the session's turn came.
    Start,
    /// Operator: pause at the next light boundary.
    Pause,
    /// Capture: a light boundary was reached while a pause was pending.
    BoundaryReached,
    /// Operator: carry on after a pause or a suspension (or cancel a pending pause).
    Resume,
    /// Operator: stop now, lights off, arm parked.
    Abort,
    /// Capture: the operator must do something at the rig (the session's message says
    /// what); the lights are off.
    Prompt,
    /// Operator: what the prompt asked is done.
    Confirm,
    /// Capture: a device fault or safety limit; the lights are off.
    Fault,
    /// Capture: stopping is done.
    Stopped,
    /// Capture: every frame is taken and the rig is free; the reconstruction starts.
    Captured,
    /// Capture and reconstruction: everything is written.
    Finished,
    /// An error that cannot be resumed from.
    Error,
}

use Input::*;
use State::*;

/// Every allowed transition: (from, input, to). Anything not listed is refused.
pub const TABLE: &[(State, Input, State)] = &[
    (Idle, Start, Running),
    (Idle, Abort, Aborted),
    (Running, Pause, Pausing),
    (Running, Abort, Stopping),
    (Running, Fault, Suspended),
    (Running, Captured, Reconstructing),
    (Running, Error, Failed),
    (Pausing, BoundaryReached, Paused),
    (Pausing, Resume, Running),
    (Pausing, Abort, Stopping),
    (Pausing, Fault, Suspended),
    // The last light was the boundary: nothing is left to pause.
    (Pausing, Captured, Reconstructing),
    (Pausing, Error, Failed),
    (Paused, Resume, Running),
    (Paused, Abort, Stopping),
    (Paused, Error, Failed),
    (Suspended, Resume, Running),
    (Suspended, Abort, Stopping),
    (Suspended, Error, Failed),
    // A pending pause gives way to the prompt: the session waits for the operator
    // either way, dark.
    (Running, Prompt, Waiting),
    (Pausing, Prompt, Waiting),
    (Waiting, Confirm, Running),
    (Waiting, Abort, Stopping),
    (Waiting, Error, Failed),
    (Stopping, Stopped, Aborted),
    (Stopping, Error, Failed),
    // No light or motion to stop: the fit is cancelled and the abort stands at once.
    (Reconstructing, Abort, Aborted),
    (Reconstructing, Finished, Completed),
    (Reconstructing, Error, Failed),
    // After a restart: the rig is free, so resuming takes it as a start would.
    (Interrupted, Resume, Running),
    (Interrupted, Abort, Aborted),
];

impl State {
    /// Where `input` leads from here, or None when this state does not allow it.
    pub fn next(self, input: Input) -> Option<State> {
        TABLE
            .iter()
            .find(|(from, on, _)| *from == self && *on == input)
            .map(|(_, _, to)| *to)
    }

    /// Its name, as the API and the ledger write it.
    pub fn name(self) -> String {
        match serde_json::to_value(self) {
            Ok(serde_json::Value::String(name)) => name,
            _ => format!("{self:?}"),
        }
    }

    /// A finished session: nothing leads out of it, and its data may be deleted.
    pub fn is_final(self) -> bool {
        matches!(self, Completed | Aborted | Failed)
    }

    /// Holding the rig: a second session cannot start while one is here.
    pub fn holds_rig(self) -> bool {
        !self.is_final() && !matches!(self, Idle | Reconstructing | Interrupted)
    }

    /// The inputs this state allows, for messages that say what would be accepted.
    pub fn allowed(self) -> Vec<Input> {
        TABLE
            .iter()
            .filter(|(from, _, _)| *from == self)
            .map(|(_, input, _)| *input)
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const ALL: [State; 12] = [
        Idle,
        Running,
        Pausing,
        Paused,
        Suspended,
        Waiting,
        Stopping,
        Reconstructing,
        Completed,
        Aborted,
        Failed,
        Interrupted,
    ];

    #[test]
    fn the_table_has_one_answer_per_state_and_input() {
        for (i, a) in TABLE.iter().enumerate() {
            for b in &TABLE[i + 1..] {
                assert!((a.0, a.1) != (b.0, b.1), "{a:?} and {b:?}");
            }
        }
    }

    #[test]
    fn finished_sessions_go_nowhere_and_every_other_state_can_be_ended() {
        for state in ALL {
            if state.is_final() {
                assert!(state.allowed().is_empty(), "{state:?}");
            } else {
                // From anywhere live, an abort or the capture's own end leads to a final
                // state in at most two steps.
                let ends = [Abort, Stopped, Finished, Error].iter().any(|i| {
                    state.next(*i).is_some_and(|s| {
                        s.is_final() || s.next(Stopped).is_some_and(State::is_final)
                    })
                });
                assert!(ends, "{state:?} cannot be ended");
            }
        }
    }

    #[test]
    fn pause_waits_for_a_light_boundary_and_resume_carries_on() {
        let paused = Running
            .next(Pause)
            .and_then(|s| s.next(BoundaryReached))
            .unwrap();
        assert_eq!(paused, Paused);
        assert_eq!(paused.next(Resume), Some(Running));
        assert_eq!(Pausing.next(Resume), Some(Running));
        assert_eq!(Paused.next(Pause), None, "already paused");
        assert_eq!(Completed.next(Resume), None);
        assert_eq!(Suspended.next(Resume), Some(Running));
        assert_eq!(
            Running.next(Abort).and_then(|s| s.next(Stopped)),
            Some(Aborted)
        );
    }

    #[test]
    fn only_live_sessions_hold_the_rig() {
        let holding: Vec<State> = ALL.into_iter().filter(|s| s.holds_rig()).collect();
        assert_eq!(
            holding,
            [Running, Pausing, Paused, Suspended, Waiting, Stopping]
        );
    }

    #[test]
    fn a_prompt_waits_for_the_operator() {
        assert_eq!(Running.next(Prompt), Some(Waiting));
        assert_eq!(Waiting.next(Confirm), Some(Running));
        assert_eq!(Waiting.next(Resume), None, "confirm, not resume");
        assert_eq!(Waiting.next(Abort), Some(Stopping));
        assert_eq!(Idle.next(Confirm), None);
    }
}
