//! What a session publishes besides its frames, as types (JSON on the wire, tagged by `type`):
//! the session's events on `…/session/<id>/events` and its running metrics on `…/metrics`.

use rehab_wire::report::MovementMeasures;
use rehab_wire::report::SessionMetrics;
use rehab_wire::session::{SessionState, Transition, TransitionReason};
use serde::Serialize;

/// One event of a session, as the clinic receives it.
#[derive(Debug, Clone, PartialEq, Serialize, schemars::JsonSchema)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum SessionEvent {
    /// A transition of the session state machine.
    Transition {
        /// The state it left.
        from: SessionState,
        /// The state it entered.
        to: SessionState,
        /// Why.
        reason: TransitionReason,
        /// The reason in words.
        text: String,
        /// The tick it happened at.
        tick: u64,
    },
    /// The plant entered protective stop, as it reported it.
    ProtectiveStop {
        /// The tick.
        tick: u64,
        /// Why, in words.
        reason: String,
    },
    /// More ticks were shaped by the controller's or clamped by the plant's limits.
    Limit {
        /// Ticks the controller's limits shaped, so far.
        controller_limited_ticks: u64,
        /// Ticks the plant's limits clamped again, so far.
        plant_limited_ticks: u64,
    },
    /// A movement (one lap of the exercise path) completed, with its outcome measures.
    Movement {
        /// Its measures.
        measures: MovementMeasures,
    },
    /// Frames were lost on the way (the clinic's own event, from the sequence numbers).
    Gap {
        /// What was lost, in words.
        text: String,
    },
}

impl From<&Transition> for SessionEvent {
    fn from(t: &Transition) -> Self {
        SessionEvent::Transition {
            from: t.from,
            to: t.to,
            reason: t.reason.clone(),
            text: t.reason.to_string(),
            tick: t.tick,
        }
    }
}

/// The running metrics, about once a second.
#[derive(Debug, Clone, PartialEq, Serialize, schemars::JsonSchema)]
pub struct RunningMetrics {
    /// The session's state.
    pub state: SessionState,
    /// The plant's last tick seen.
    pub tick: u64,
    /// Ticks whose command was held or lost, so far.
    pub missed_ticks: u64,
    /// The session's metrics so far.
    pub metrics: SessionMetrics,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn events_carry_their_type_tag_and_fields_on_the_wire() {
        let t = Transition {
            from: SessionState::Ready,
            to: SessionState::Active,
            reason: TransitionReason::StartCommanded,
            tick: 0,
        };
        let v = serde_json::to_value(SessionEvent::from(&t)).unwrap();
        assert_eq!(v["type"], "transition");
        assert_eq!(v["to"], "active");
        assert_eq!(v["reason"]["reason"], "start_commanded");
        assert_eq!(v["text"], "start commanded");
        let v = serde_json::to_value(SessionEvent::ProtectiveStop {
            tick: 7,
            reason: "x".into(),
        })
        .unwrap();
        assert_eq!(
            (v["type"].as_str(), v["tick"].as_u64()),
            (Some("protective_stop"), Some(7))
        );
    }
}
