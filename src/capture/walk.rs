//! The rules of a capture's walk through its plan, as a plain state machine with no
//! devices and no clock: which step comes next, where the capture may pause (a light
//! boundary, every light off), when a bracket is taken again (the light was not as set
//! when it ended), when a device fault suspends the capture and where it starts again,
//! and where a capture resumed from disk begins. The [`runner`](super::runner) only
//! executes what [`Walker::next_action`] asks and reports each step's [`Outcome`].

use super::plan::Step;
use super::runner::{CaptureError, MAX_RETAKES};
use reflectd_devices::DeviceError;

/// What the runner is to do next.
#[derive(Clone, Debug, PartialEq)]
pub enum Action<'s> {
    /// A light boundary, every light off: the operator's pause is waited out here.
    Boundary,
    /// Execute this step (the plan's `index`-th), then [`Walker::record`] its outcome.
    Step { index: usize, step: &'s Step },
    /// The light was not as set when its bracket ended: the bracket is taken again from
    /// its light-on (tell the journal and the operator, then ask for the next action).
    Retake { light: usize, reason: String },
    /// A device failed: switch every light off, then wait for the operator and
    /// [`Walker::resume`] with their answer.
    Suspend {
        light: Option<usize>,
        reason: String,
    },
    /// Resumed after a fault: home the arm, dark, before the light is taken again (a
    /// fault may have cost it its position); then [`Walker::record`] the outcome.
    HomeAfterResume,
    /// Every step is done.
    Done,
}

/// How a step went.
#[derive(Debug)]
pub enum Outcome {
    Done,
    /// A device command failed.
    Failed(DeviceError),
    /// After the bracket (a `LightOff` step), the controller reported the light not as
    /// set, for this reason.
    LightChanged(String),
    /// At an `Expose` step, the camera reported another exposure than the step's: the
    /// bracket is taken again (the light is still on).
    WrongExposure(String),
    /// The merged frame could not be made durable (a full, read-only or vanished output
    /// drive): a fault like a device's, but of the computer's.
    NotStored(crate::store::StoreError),
}

/// The light on now, as the walk set it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Lit {
    /// The light position.
    pub light: usize,
    /// The LED (or the arm's lamp, 0) that lights it.
    pub source: usize,
    pub current_ma: u16,
}

/// Where a capture is in its plan.
#[derive(Debug)]
pub struct Walker<'s> {
    steps: &'s [Step],
    /// The next step to execute.
    next: usize,
    /// Where the bracket now being taken began (its `LightOn`), and how often it has been
    /// taken again.
    bracket_start: usize,
    retakes: usize,
    /// Where the light now being taken began (its move, or its light-on).
    light_start: usize,
    /// The step whose boundary has been offered (so it is offered once).
    boundary_at: Option<usize>,
    lit: Option<Lit>,
    /// Whether a device fault suspends the capture (an operator may resume it) or ends
    /// it.
    suspends: bool,
    has_arm: bool,
    /// Light positions the rig has.
    places: usize,
    state: State,
    /// The fault a suspension is about: the capture's error if the operator gives up.
    failure: Option<CaptureError>,
    /// Where a walk begun part-way goes on once the arm is homed.
    resume_at: Option<usize>,
}

#[derive(Debug, PartialEq)]
enum State {
    Walking,
    /// A retake to announce before walking on.
    Retaking {
        light: usize,
        reason: String,
    },
    /// A fault to announce; the walk waits for [`Walker::resume`].
    Suspending {
        light: Option<usize>,
        reason: String,
    },
    Suspended,
    /// Resumed: the arm is to be homed before the light is taken again.
    Homing,
}

impl<'s> Walker<'s> {
    /// A walk from the start of `steps`, on a rig with `places` light positions (and an
    /// arm, where `has_arm`); faults suspend it where `suspends`, else end it.
    pub fn new(steps: &'s [Step], places: usize, has_arm: bool, suspends: bool) -> Walker<'s> {
        Walker {
            steps,
            next: 0,
            bracket_start: 0,
            retakes: 0,
            light_start: 0,
            boundary_at: None,
            lit: None,
            suspends,
            has_arm,
            places,
            state: State::Walking,
            failure: None,
            resume_at: None,
        }
    }

    /// A walk that begins at the `light`-th light the plan takes (0 for the first): an
    /// arm homes first, as at every start, then the walk goes on from that light's move
    /// or light-on. Where a resumed capture begins.
    pub fn from_light(mut self, light: usize) -> Walker<'s> {
        let starts: Vec<usize> = (0..self.steps.len())
            .filter(|i| self.starts_light(*i) && !matches!(self.steps[*i], Step::Home))
            .collect();
        let home = matches!(self.steps.first(), Some(Step::Home));
        match starts.get(light) {
            // Homing first; once it is done the walk goes on at the light.
            Some(&start) if home && start > 0 => self.resume_at = Some(start),
            Some(&start) => self.next = start,
            None => self.next = self.steps.len(),
        }
        self
    }

    /// The light on now, as far as the walk knows.
    pub fn lit(&self) -> Option<Lit> {
        self.lit
    }

    /// The step the walk will execute next.
    pub fn position(&self) -> usize {
        self.next
    }

    /// The next thing to do; an error ends the capture (a malformed plan, or a light
    /// that would not stay lit).
    pub fn next_action(&mut self) -> Result<Action<'s>, CaptureError> {
        match std::mem::replace(&mut self.state, State::Walking) {
            State::Walking => {}
            State::Retaking { light, reason } => return Ok(Action::Retake { light, reason }),
            State::Suspending { light, reason } => {
                self.state = State::Suspended;
                return Ok(Action::Suspend { light, reason });
            }
            State::Suspended => {
                self.state = State::Suspended;
                return Err(self.bad_plan("the walk was asked to go on while suspended"));
            }
            State::Homing => {
                self.state = State::Homing;
                return Ok(Action::HomeAfterResume);
            }
        }
        let Some(step) = self.steps.get(self.next) else {
            return Ok(Action::Done);
        };
        let index = self.next;
        if self.starts_light(index) && self.lit.is_none() && self.boundary_at != Some(index) {
            self.boundary_at = Some(index);
            self.light_start = index;
            return Ok(Action::Boundary);
        }
        self.check(step)?;
        Ok(Action::Step { index, step })
    }

    /// How the step [`Walker::next_action`] gave (or the homing after a resume) went.
    pub fn record(&mut self, outcome: Outcome) -> Result<(), CaptureError> {
        if self.state == State::Homing {
            return match outcome {
                Outcome::Done => {
                    self.state = State::Walking;
                    Ok(())
                }
                // A device fault like any other (homing follows a resume, so an operator
                // is there): suspended again, it homes again when resumed.
                Outcome::Failed(error) => {
                    let failure = CaptureError::Device {
                        step: "Home (after resuming)".into(),
                        error,
                    };
                    self.state = State::Suspending {
                        light: self.steps.get(self.next).and_then(step_light),
                        reason: failure.to_string(),
                    };
                    self.failure = Some(failure);
                    Ok(())
                }
                Outcome::LightChanged(reason) => Err(self.bad_plan(&reason)),
                Outcome::NotStored(error) => Err(CaptureError::Store(error)),
                Outcome::WrongExposure(reason) => Err(self.bad_plan(&reason)),
            };
        }
        let index = self.next;
        let Some(step) = self.steps.get(index) else {
            return Err(self.bad_plan("an outcome after the last step"));
        };
        match outcome {
            Outcome::Done => {
                self.next += 1;
                match *step {
                    Step::Home => {
                        if let Some(at) = self.resume_at.take() {
                            self.next = at;
                        }
                    }
                    Step::LightOn {
                        light,
                        source,
                        current_ma,
                    } => {
                        if self.bracket_start != index {
                            (self.bracket_start, self.retakes) = (index, 0);
                        }
                        self.lit = Some(Lit {
                            light,
                            source,
                            current_ma,
                        });
                    }
                    Step::LightOff { .. } => self.lit = None,
                    _ => {}
                }
                Ok(())
            }
            Outcome::WrongExposure(reason) => {
                let Step::Expose { light, .. } = *step else {
                    return Err(
                        self.bad_plan("an exposure report for a step that is not an exposure")
                    );
                };
                self.retakes += 1;
                if self.retakes > MAX_RETAKES {
                    return Err(CaptureError::ExposureWrong { light, reason });
                }
                self.next = self.bracket_start;
                self.state = State::Retaking { light, reason };
                Ok(())
            }
            Outcome::LightChanged(reason) => {
                let Step::LightOff { light } = *step else {
                    return Err(self.bad_plan("a light report for a step that is not light-off"));
                };
                self.retakes += 1;
                if self.retakes > MAX_RETAKES {
                    return Err(CaptureError::LightUnstable { light, reason });
                }
                // The light is still set as far as the walk knows: no boundary before
                // the bracket is taken again.
                self.next = self.bracket_start;
                self.state = State::Retaking { light, reason };
                Ok(())
            }
            Outcome::Failed(_) | Outcome::NotStored(_) => {
                let (failure, reason) = match outcome {
                    Outcome::Failed(error) => {
                        let failure = CaptureError::Device {
                            step: format!("{step:?}"),
                            error,
                        };
                        let reason = failure.to_string();
                        (failure, reason)
                    }
                    Outcome::NotStored(error) => {
                        let reason = format!(
                            "{error}: the session's folder cannot be written (the drive is full, read-only or gone); what is already on disk is kept; make room or bring the drive back, then resume"
                        );
                        (CaptureError::Store(error), reason)
                    }
                    _ => unreachable!("matched above"),
                };
                if !self.suspends {
                    return Err(failure);
                }
                self.state = State::Suspending {
                    light: step_light(step),
                    reason,
                };
                // The runner switches every light off before it waits.
                self.lit = None;
                self.failure = Some(failure);
                Ok(())
            }
        }
    }

    /// The operator's answer to a suspension: carry on (the light is taken again from its
    /// start, after the arm is homed), or give up (the fault ends the capture).
    pub fn resume(&mut self, resumed: bool) -> Result<(), CaptureError> {
        if self.state != State::Suspended {
            return Err(self.bad_plan("resumed when not suspended"));
        }
        let failure = self.failure.take();
        if !resumed {
            self.state = State::Walking;
            return Err(failure.unwrap_or(CaptureError::Cancelled));
        }
        (self.next, self.retakes) = (self.light_start, 0);
        self.boundary_at = None;
        self.state = if self.has_arm {
            State::Homing
        } else {
            State::Walking
        };
        Ok(())
    }

    /// Whether step `index` begins a light: a move or homing, or a light-on that does not
    /// follow its own light's move.
    fn starts_light(&self, index: usize) -> bool {
        match (
            &self.steps[index],
            index.checked_sub(1).map(|i| &self.steps[i]),
        ) {
            (Step::Move { .. } | Step::Home, _) => true,
            (Step::LightOn { light, .. }, Some(Step::Move { light: moved, .. })) => light != moved,
            (Step::LightOn { .. }, _) => true,
            _ => false,
        }
    }

    /// The plan's own rules, checked before a step is executed.
    fn check(&self, step: &Step) -> Result<(), CaptureError> {
        if let Some(light) = step_light(step) {
            if light >= self.places {
                return Err(self.bad_plan("no such light position on this rig"));
            }
        }
        let lit = self.lit.map(|l| l.light);
        match *step {
            Step::Home if !self.has_arm => Err(self.bad_plan("homing on a rig without an arm")),
            Step::Move { .. } if !self.has_arm => {
                Err(self.bad_plan("a move on a rig without an arm"))
            }
            Step::Move { .. } if lit.is_some() => Err(self.bad_plan("move while a light is on")),
            Step::Expose { light, .. } if lit != Some(light) => {
                Err(self.bad_plan("exposure without its light on"))
            }
            Step::Merge { .. } if lit.is_some() => Err(self.bad_plan("merge while a light is on")),
            _ => Ok(()),
        }
    }

    fn bad_plan(&self, problem: &str) -> CaptureError {
        CaptureError::BadPlan {
            index: self.next,
            problem: problem.to_string(),
        }
    }
}

/// The light position a step is about.
pub fn step_light(step: &Step) -> Option<usize> {
    match *step {
        Step::Home => None,
        Step::Move { light, .. }
        | Step::LightOn { light, .. }
        | Step::Expose { light, .. }
        | Step::LightOff { light }
        | Step::Merge { light } => Some(light),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::capture::plan;
    use reflectd_core::profile::Profile;

    /// Walk `steps`, answering each step with what `script` says for its index (`Done`
    /// where it says nothing) and every suspension with `resume`; what was done, in
    /// order, as short words.
    fn walk(
        steps: &[Step],
        has_arm: bool,
        suspends: bool,
        script: impl FnMut(usize, &Step) -> Outcome,
        resume: bool,
    ) -> (Vec<String>, Result<(), CaptureError>) {
        walk_homing(steps, has_arm, suspends, script, resume, || Outcome::Done)
    }

    /// [`walk`], each homing after a resume answered by `home`.
    fn walk_homing(
        steps: &[Step],
        has_arm: bool,
        suspends: bool,
        mut script: impl FnMut(usize, &Step) -> Outcome,
        resume: bool,
        mut home: impl FnMut() -> Outcome,
    ) -> (Vec<String>, Result<(), CaptureError>) {
        let mut walker = Walker::new(steps, 16, has_arm, suspends);
        let mut done = Vec::new();
        let result = loop {
            let action = match walker.next_action() {
                Ok(a) => a,
                Err(e) => break Err(e),
            };
            let said = match &action {
                Action::Boundary => "boundary".to_string(),
                Action::Step { index, step } => format!("{index}:{}", word(step)),
                Action::Retake { light, .. } => format!("retake {light}"),
                Action::Suspend { light, .. } => format!("suspend {light:?}"),
                Action::HomeAfterResume => "home-after-resume".into(),
                Action::Done => break Ok(()),
            };
            done.push(said);
            let recorded = match action {
                Action::Step { index, step } => walker.record(script(index, step)),
                Action::Suspend { .. } => walker.resume(resume),
                Action::HomeAfterResume => walker.record(home()),
                _ => Ok(()),
            };
            if let Err(e) = recorded {
                break Err(e);
            }
        };
        (done, result)
    }

    fn word(step: &Step) -> String {
        match step {
            Step::Home => "home".into(),
            Step::Move { light, .. } => format!("move {light}"),
            Step::LightOn { light, .. } => format!("on {light}"),
            Step::Expose { .. } => "expose".into(),
            Step::LightOff { light } => format!("off {light}"),
            Step::Merge { light } => format!("merge {light}"),
        }
    }

    fn panel_steps(lights: &[usize]) -> Vec<Step> {
        let mut p = Profile::embedded_default();
        p.bracket.exposures = vec![0.01, 0.04];
        plan::plan(&p, Some(lights))
    }

    fn arm_steps() -> Vec<Step> {
        let text = include_str!("../../rig-profiles/sim-arm-halogen.toml");
        let mut p = Profile::from_toml(text, "sim-arm-halogen.toml".as_ref()).unwrap();
        p.bracket.exposures = vec![0.01];
        p.arm.as_mut().unwrap().zenith_deg = vec![30.0];
        p.arm.as_mut().unwrap().azimuth_steps = 2;
        plan::plan(&p, None)
    }

    fn failed() -> Outcome {
        Outcome::Failed(DeviceError::Timeout {
            device: "panel".into(),
            timeout_ms: 100,
        })
    }

    #[test]
    fn each_light_is_a_boundary_then_its_bracket_then_its_merge() {
        let steps = panel_steps(&[3, 7]);
        let (done, result) = walk(&steps, false, false, |_, _| Outcome::Done, false);
        result.unwrap();
        assert_eq!(
            done,
            [
                "boundary",
                "0:on 3",
                "1:expose",
                "2:expose",
                "3:off 3",
                "4:merge 3",
                "boundary",
                "5:on 7",
                "6:expose",
                "7:expose",
                "8:off 7",
                "9:merge 7"
            ]
        );
    }

    #[test]
    fn an_arm_pauses_before_homing_and_each_move_not_between_a_move_and_its_light() {
        let steps = arm_steps();
        let (done, result) = walk(&steps, true, false, |_, _| Outcome::Done, false);
        result.unwrap();
        assert_eq!(
            done,
            [
                "boundary",
                "0:home",
                "boundary",
                "1:move 0",
                "2:on 0",
                "3:expose",
                "4:off 0",
                "5:merge 0",
                "boundary",
                "6:move 1",
                "7:on 1",
                "8:expose",
                "9:off 1",
                "10:merge 1"
            ]
        );
    }

    #[test]
    fn a_light_that_went_out_is_taken_again_from_its_light_on_without_a_boundary() {
        let steps = panel_steps(&[3, 7]);
        let mut offs = 0;
        let (done, result) = walk(
            &steps,
            false,
            false,
            |_, step| {
                if *step == (Step::LightOff { light: 3 }) {
                    offs += 1;
                    if offs == 1 {
                        return Outcome::LightChanged("all off".into());
                    }
                }
                Outcome::Done
            },
            false,
        );
        result.unwrap();
        assert_eq!(
            done[..9],
            [
                "boundary", "0:on 3", "1:expose", "2:expose", "3:off 3", "retake 3", "0:on 3",
                "1:expose", "2:expose"
            ]
        );
        assert_eq!(done.iter().filter(|d| *d == "4:merge 3").count(), 1);
    }

    #[test]
    fn a_light_that_will_not_stay_lit_ends_the_capture_after_its_retakes() {
        let steps = panel_steps(&[3]);
        let (done, result) = walk(
            &steps,
            false,
            true,
            |_, step| match step {
                Step::LightOff { .. } => Outcome::LightChanged("the watchdog".into()),
                _ => Outcome::Done,
            },
            true,
        );
        assert_eq!(
            done.iter().filter(|d| d.starts_with("retake")).count(),
            MAX_RETAKES
        );
        assert!(matches!(
            result,
            Err(CaptureError::LightUnstable { light: 3, .. })
        ));
    }

    #[test]
    fn a_fault_suspends_and_resuming_takes_the_light_again_from_its_boundary() {
        let steps = panel_steps(&[3, 7]);
        let mut failures = 0;
        let (done, result) = walk(
            &steps,
            false,
            true,
            |index, _| {
                if index == 7 && failures == 0 {
                    failures += 1;
                    failed()
                } else {
                    Outcome::Done
                }
            },
            true,
        );
        result.unwrap();
        assert_eq!(
            done[6..],
            [
                "boundary",
                "5:on 7",
                "6:expose",
                "7:expose",
                "suspend Some(7)",
                "boundary",
                "5:on 7",
                "6:expose",
                "7:expose",
                "8:off 7",
                "9:merge 7"
            ]
        );
    }

    #[test]
    fn a_frame_that_cannot_be_stored_suspends_and_its_light_is_taken_again() {
        let steps = panel_steps(&[3, 7]);
        let full = || {
            Outcome::NotStored(crate::store::StoreError::Write {
                path: "frames/light_07.exr".into(),
                error: std::io::Error::from_raw_os_error(28),
            })
        };
        // The disk is full once, at light 7's merge.
        let mut failures = 0;
        let (done, result) = walk(
            &steps,
            false,
            true,
            |index, _| {
                if index == 9 && failures == 0 {
                    failures += 1;
                    full()
                } else {
                    Outcome::Done
                }
            },
            true,
        );
        result.unwrap();
        assert_eq!(
            done[11..],
            [
                "9:merge 7",
                "suspend Some(7)",
                "boundary",
                "5:on 7",
                "6:expose",
                "7:expose",
                "8:off 7",
                "9:merge 7"
            ]
        );
        // Its reason says what happened and what to do.
        let mut walker = Walker::new(&steps, 16, false, true);
        loop {
            match walker.next_action().unwrap() {
                Action::Step { index: 9, .. } => break,
                Action::Step { .. } => walker.record(Outcome::Done).unwrap(),
                _ => {}
            }
        }
        walker.record(full()).unwrap();
        let Action::Suspend { reason, .. } = walker.next_action().unwrap() else {
            panic!("a suspension")
        };
        assert!(reason.contains("No space left on device"), "{reason}");
        assert!(
            reason.contains("make room or bring the drive back, then resume"),
            "{reason}"
        );
        // Without an operator the capture ends with the store's error.
        let (_, result) = walk(
            &steps,
            false,
            false,
            |i, _| if i == 9 { full() } else { Outcome::Done },
            true,
        );
        assert!(matches!(result, Err(CaptureError::Store(_))));
    }

    #[test]
    fn a_camera_that_keeps_taking_the_wrong_exposure_ends_the_capture_after_its_retakes() {
        let steps = panel_steps(&[3, 7]);
        let (done, result) = walk(
            &steps,
            false,
            true,
            |_, step| match step {
                Step::Expose { light: 7, .. } => Outcome::WrongExposure("0.02 s for 0.01 s".into()),
                _ => Outcome::Done,
            },
            true,
        );
        let retakes = done.iter().filter(|d| *d == "retake 7").count();
        assert_eq!(retakes, MAX_RETAKES);
        assert!(
            matches!(result, Err(CaptureError::ExposureWrong { light: 7, .. })),
            "{result:?}"
        );
    }

    #[test]
    fn a_fault_on_an_arm_homes_it_before_the_light_is_taken_again() {
        let steps = arm_steps();
        let mut failures = 0;
        let (done, result) = walk(
            &steps,
            true,
            true,
            |_, step| match step {
                Step::Move { light: 1, .. } if failures == 0 => {
                    failures += 1;
                    failed()
                }
                _ => Outcome::Done,
            },
            true,
        );
        result.unwrap();
        assert_eq!(
            done[8..],
            [
                "boundary",
                "6:move 1",
                "suspend Some(1)",
                "home-after-resume",
                "boundary",
                "6:move 1",
                "7:on 1",
                "8:expose",
                "9:off 1",
                "10:merge 1"
            ]
        );
    }

    /// The homing after a resume fails (the controller does not finish it): the capture
    /// suspends again, at the same light, and the next resume homes again and goes on.
    #[test]
    fn a_homing_that_fails_after_a_resume_suspends_again() {
        let steps = arm_steps();
        let mut failures = 0;
        let mut homes = 0;
        let (done, result) = walk_homing(
            &steps,
            true,
            true,
            |_, step| match step {
                Step::Move { light: 1, .. } if failures == 0 => {
                    failures += 1;
                    failed()
                }
                _ => Outcome::Done,
            },
            true,
            || {
                homes += 1;
                if homes == 1 { failed() } else { Outcome::Done }
            },
        );
        result.unwrap();
        assert_eq!(
            done[8..],
            [
                "boundary",
                "6:move 1",
                "suspend Some(1)",
                "home-after-resume",
                "suspend Some(1)",
                "home-after-resume",
                "boundary",
                "6:move 1",
                "7:on 1",
                "8:expose",
                "9:off 1",
                "10:merge 1"
            ]
        );
    }

    #[test]
    fn without_an_operator_or_when_they_give_up_a_fault_ends_the_capture() {
        let steps = panel_steps(&[3]);
        let fail_on = |index: usize, _: &Step| if index == 1 { failed() } else { Outcome::Done };
        let (done, result) = walk(&steps, false, false, fail_on, true);
        assert_eq!(done, ["boundary", "0:on 3", "1:expose"]);
        assert!(matches!(result, Err(CaptureError::Device { .. })));
        let (done, result) = walk(&steps, false, true, fail_on, false);
        assert_eq!(done.last().unwrap(), "suspend Some(3)");
        assert!(matches!(result, Err(CaptureError::Device { .. })));
    }

    #[test]
    fn a_resumed_capture_begins_at_its_first_missing_light() {
        let steps = panel_steps(&[3, 7, 9]);
        let mut walker = Walker::new(&steps, 16, false, false).from_light(2);
        assert_eq!(walker.next_action().unwrap(), Action::Boundary);
        let Action::Step { index, step } = walker.next_action().unwrap() else {
            panic!("a step")
        };
        assert_eq!((index, word(step)), (10, "on 9".to_string()));
        // An arm homes first, then goes to the light's move.
        let steps = arm_steps();
        let mut walker = Walker::new(&steps, 16, true, false).from_light(1);
        let mut done = Vec::new();
        loop {
            match walker.next_action().unwrap() {
                Action::Step { index, step } => {
                    done.push(format!("{index}:{}", word(step)));
                    walker.record(Outcome::Done).unwrap();
                }
                Action::Done => break,
                _ => {}
            }
        }
        assert_eq!(done[..2], ["0:home", "6:move 1"]);
        assert_eq!(done.len(), 6);
        // Past the last light: nothing to do.
        let mut walker = Walker::new(&steps, 16, true, false).from_light(2);
        assert_eq!(walker.next_action().unwrap(), Action::Done);
    }

    #[test]
    fn a_malformed_plan_is_refused_before_its_step_runs() {
        let on = Step::LightOn {
            light: 0,
            source: 0,
            current_ma: 100,
        };
        let bad = [
            (vec![Step::Home], false, "homing on a rig without an arm"),
            (
                vec![Step::Expose {
                    light: 0,
                    exposure_s: 0.1,
                }],
                false,
                "exposure without its light on",
            ),
            (
                vec![on.clone(), Step::Merge { light: 0 }],
                false,
                "merge while a light is on",
            ),
            (
                vec![Step::Merge { light: 20 }],
                false,
                "no such light position",
            ),
        ];
        for (steps, arm, problem) in bad {
            let (_, result) = walk(&steps, arm, false, |_, _| Outcome::Done, false);
            let e = result.unwrap_err().to_string();
            assert!(e.contains(problem), "{e}");
        }
    }
}
