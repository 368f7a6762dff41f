//! The session's state as the supervisor tracks it: the state machine of `rehab_common`
//! (every transition with a typed reason, an illegal one refused and logged), the transitions
//! for the record, and how the session ends (the outcome and, for a failure, why in words).

use rehab_common::safety::StopReason;
use rehab_common::samples::Stage;
use rehab_common::session::{
    SessionMachine, SessionState, StageFailure, Transition, TransitionReason,
};
use tracing::{error, info, warn};

use crate::report::Outcome;

/// The session's state, its transitions (each logged), and how it ends.
pub struct Tracker {
    machine: SessionMachine,
    /// Every transition, in order.
    pub transitions: Vec<Transition>,
    /// How the session ends, as it stands.
    pub outcome: Outcome,
    /// Why it failed, in words, if it did.
    pub failure: Option<String>,
    /// The stage at fault, where one is known.
    pub culprit: Option<Stage>,
    /// The supervisor's diagnosis that the machine, not a stage, stopped the loop: a stage
    /// runnable but not run for a large part of the hold time, or the plant's own tick late.
    pub machine_stall: bool,
}

impl Default for Tracker {
    fn default() -> Self {
        Tracker {
            machine: SessionMachine::default(),
            transitions: Vec::new(),
            outcome: Outcome::Finished,
            failure: None,
            culprit: None,
            machine_stall: false,
        }
    }
}

impl Tracker {
    /// The session's state now.
    pub fn state(&self) -> SessionState {
        self.machine.state()
    }

    /// A transition; an illegal one is refused and logged, never applied.
    pub fn go(&mut self, to: SessionState, reason: TransitionReason, tick: u64) {
        match self.machine.transition(to, reason, tick) {
            Ok(t) => {
                match to {
                    SessionState::Fault | SessionState::ProtectiveStop => {
                        error!("session {:?} → {:?}: {}", t.from, t.to, t.reason)
                    }
                    _ => info!("session {:?} → {:?}: {}", t.from, t.to, t.reason),
                }
                self.transitions.push(t);
            }
            Err(e) => warn!("{e}"),
        }
    }

    /// A transition that ends the session other than by finishing: how, and why in words.
    pub fn end(
        &mut self,
        to: SessionState,
        reason: TransitionReason,
        tick: u64,
        outcome: Outcome,
        failure: String,
    ) {
        self.outcome = outcome;
        self.failure = Some(failure);
        self.go(to, reason, tick);
    }

    /// A stage died or hung: Fault, naming it.
    pub fn stage_failed(&mut self, stage: Stage, failure: StageFailure, tick: u64, words: String) {
        self.culprit.get_or_insert(stage);
        self.end(
            SessionState::Fault,
            TransitionReason::StageFailed { stage, failure },
            tick,
            Outcome::StageFailed,
            words,
        );
    }

    /// The plant entered protective stop (on its own or on command).
    pub fn plant_stopped(&mut self, reason: StopReason, tick: u64) {
        let words = match reason.culprit() {
            Some(stage) => {
                self.culprit.get_or_insert(stage);
                format!(
                    "plant in protective stop: {reason}; the fault is stage `{}`'s",
                    stage.name()
                )
            }
            None => format!("plant in protective stop: {reason}"),
        };
        self.end(
            SessionState::ProtectiveStop,
            TransitionReason::PlantStopped { stop: reason },
            tick,
            Outcome::ProtectiveStop,
            words,
        );
    }
}
