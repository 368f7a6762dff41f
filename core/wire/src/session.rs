//! The session state machine the supervisor owns (ARCHITECTURE.md, "Safety"):
//! Idle → Ready → Active ⇄ Paused → Finished, with ProtectiveStop and Fault. Every transition
//! carries a typed reason; an illegal one is refused, not silently applied. A protective stop
//! is never left automatically.

use serde::{Deserialize, Serialize};

use crate::codes::StopReason;
use crate::samples::Stage;

/// Where a session is (the module doc has the machine).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum SessionState {
    /// Launched; the stages are starting.
    Idle,
    /// Every stage reported ready; no torque is commanded yet.
    Ready,
    /// The plant ticks and the controller's torque is applied.
    Active,
    /// The session's clock stands still: no ticks, the posture held.
    Paused,
    /// A controlled stop (IEC 60204-1 category 2) is ramping the torque to zero; then the
    /// session is finished.
    Stopping,
    /// All ticks done, or a controlled stop settled.
    Finished,
    /// The plant holds the safe state (zero torque plus damping).
    ProtectiveStop,
    /// A stage died or hung; the plant was commanded to stop.
    Fault,
}

impl SessionState {
    /// Whether the session has ended (finished, stopped or faulted): no edge leaves it but
    /// a protective stop's to Fault.
    pub fn is_terminal(self) -> bool {
        matches!(
            self,
            SessionState::Finished | SessionState::ProtectiveStop | SessionState::Fault
        )
    }
}

/// How a stage failed.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, schemars::JsonSchema)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum StageFailure {
    /// The process exited (status or signal in words).
    Exited {
        /// The exit status or the signal, in words.
        status: String,
    },
    /// iceoryx2 reports the stage's node dead.
    NodeDead,
    /// Its output is overdue.
    Hung {
        /// How late its output is, ms.
        late_ms: u64,
    },
    /// It did not report ready in time.
    NotReady,
}

impl std::fmt::Display for StageFailure {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            StageFailure::Exited { status } => write!(f, "process exited: {status}"),
            StageFailure::NodeDead => write!(f, "iceoryx2 reports its node dead"),
            StageFailure::Hung { late_ms } => {
                write!(f, "its output is {late_ms} ms overdue (hung or stalled)")
            }
            StageFailure::NotReady => write!(f, "did not report ready before the start-up timeout"),
        }
    }
}

/// Why a transition happened (each has its words in `Display`).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, schemars::JsonSchema)]
#[serde(tag = "reason", rename_all = "snake_case")]
pub enum TransitionReason {
    /// Every stage reported ready.
    StagesReady,
    /// The session was started (by the launch or a clinician).
    StartCommanded,
    /// A clinician paused it.
    PauseCommanded,
    /// A clinician resumed it.
    ResumeCommanded,
    /// The remote operator's lease lapsed unrenewed (their network or client gone) and the
    /// robot's `[teleop] lost_action` is to pause (TELEOP.md T2).
    RemoteGuidanceLost,
    /// The plant finished the session's last tick.
    SessionComplete,
    /// A clinician ended the session.
    StopCommanded,
    /// A clinician commanded a protective stop.
    ProtectiveStopCommanded,
    /// The plant entered protective stop on its own or on command.
    PlantStopped {
        /// The plant's reason.
        stop: StopReason,
    },
    /// The supervisor saw a stage fail.
    StageFailed {
        /// The stage.
        stage: Stage,
        /// How it failed.
        failure: StageFailure,
    },
    /// Ctrl-C or SIGTERM to the supervisor.
    Interrupted,
}

impl std::fmt::Display for TransitionReason {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            TransitionReason::StagesReady => write!(f, "every stage is ready"),
            TransitionReason::StartCommanded => write!(f, "start commanded"),
            TransitionReason::PauseCommanded => write!(f, "pause commanded"),
            TransitionReason::ResumeCommanded => write!(f, "resume commanded"),
            TransitionReason::RemoteGuidanceLost => {
                write!(f, "remote guidance lost (the lease lapsed unrenewed)")
            }
            TransitionReason::SessionComplete => write!(f, "all ticks done"),
            TransitionReason::StopCommanded => write!(f, "stop commanded"),
            TransitionReason::ProtectiveStopCommanded => write!(f, "protective stop commanded"),
            TransitionReason::PlantStopped { stop } => {
                write!(f, "plant in protective stop: {stop}")
            }
            TransitionReason::StageFailed { stage, failure } => {
                write!(f, "stage `{}` failed: {failure}", stage.name())
            }
            TransitionReason::Interrupted => write!(f, "interrupted (signal)"),
        }
    }
}

/// One edge the session took, for the record and the clinic.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, schemars::JsonSchema)]
pub struct Transition {
    /// The state it left.
    pub from: SessionState,
    /// The state it entered.
    pub to: SessionState,
    /// Why.
    pub reason: TransitionReason,
    /// Plant tick when it happened (the last seen).
    pub tick: u64,
}

/// A transition the machine has no edge for: refused, the state unchanged.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("session cannot go from {from:?} to {to:?} ({reason})")]
pub struct InvalidTransition {
    /// The state the session is in.
    pub from: SessionState,
    /// The state asked for.
    pub to: SessionState,
    /// The reason given.
    pub reason: TransitionReason,
}

/// The machine: its state, changed only through [`SessionMachine::transition`].
#[derive(Debug, Clone)]
pub struct SessionMachine {
    state: SessionState,
}

impl Default for SessionMachine {
    fn default() -> Self {
        SessionMachine {
            state: SessionState::Idle,
        }
    }
}

impl SessionMachine {
    /// The current state.
    pub fn state(&self) -> SessionState {
        self.state
    }

    /// Whether `from → to` is an edge of the machine.
    pub fn allowed(from: SessionState, to: SessionState) -> bool {
        use SessionState::*;
        match (from, to) {
            (Idle, Ready)
            | (Ready, Active)
            | (Active, Paused)
            | (Paused, Active)
            | (Active, Finished)
            | (Active | Paused, Stopping)
            | (Stopping, Finished) => true,
            // Anything not yet ended may fault or stop protectively.
            (Idle | Ready | Active | Paused | Stopping, Fault | ProtectiveStop) => true,
            // A protective stop that then sees a stage die is still recorded.
            (ProtectiveStop, Fault) => true,
            (Idle | Ready | Active | Paused | Stopping | Finished | ProtectiveStop | Fault, _) => {
                false
            }
        }
    }

    /// Takes the edge to `to`, or refuses it (the state unchanged) when there is none.
    pub fn transition(
        &mut self,
        to: SessionState,
        reason: TransitionReason,
        tick: u64,
    ) -> Result<Transition, InvalidTransition> {
        let from = self.state;
        if !SessionMachine::allowed(from, to) {
            return Err(InvalidTransition { from, to, reason });
        }
        self.state = to;
        Ok(Transition {
            from,
            to,
            reason,
            tick,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_normal_path_and_the_refusals() {
        let mut m = SessionMachine::default();
        m.transition(SessionState::Ready, TransitionReason::StagesReady, 0)
            .unwrap();
        m.transition(SessionState::Active, TransitionReason::StartCommanded, 0)
            .unwrap();
        m.transition(SessionState::Paused, TransitionReason::PauseCommanded, 10)
            .unwrap();
        assert!(m
            .transition(
                SessionState::Finished,
                TransitionReason::SessionComplete,
                10
            )
            .is_err());
        m.transition(SessionState::Active, TransitionReason::ResumeCommanded, 10)
            .unwrap();
        m.transition(
            SessionState::Finished,
            TransitionReason::SessionComplete,
            30_000,
        )
        .unwrap();
        assert!(m
            .transition(SessionState::Active, TransitionReason::StartCommanded, 0)
            .is_err());
    }

    #[test]
    fn a_protective_stop_is_never_left_automatically() {
        let mut m = SessionMachine::default();
        m.transition(SessionState::Ready, TransitionReason::StagesReady, 0)
            .unwrap();
        m.transition(SessionState::Active, TransitionReason::StartCommanded, 0)
            .unwrap();
        m.transition(
            SessionState::ProtectiveStop,
            TransitionReason::PlantStopped {
                stop: StopReason::CommandTimeout,
            },
            5,
        )
        .unwrap();
        for to in [
            SessionState::Active,
            SessionState::Paused,
            SessionState::Ready,
            SessionState::Finished,
        ] {
            assert!(
                m.transition(to, TransitionReason::ResumeCommanded, 6)
                    .is_err(),
                "{to:?}"
            );
        }
        assert_eq!(m.state(), SessionState::ProtectiveStop);
    }
}
