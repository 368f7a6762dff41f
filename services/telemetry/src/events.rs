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
        from: SessionState,
        to: SessionState,
        reason: TransitionReason,
        /// The reason in words.
        text: String,
        tick: u64,
    },
    /// The plant entered protective stop, as it reported it.
    ProtectiveStop { tick: u64, reason: String },
    /// More ticks were shaped by the controller's or clamped by the plant's limits.
    Limit {
        controller_limited_ticks: u64,
        plant_limited_ticks: u64,
    },
    /// A movement (one lap of the exercise path) completed, with its outcome measures.
    Movement { measures: MovementMeasures },
    /// Frames were lost on the way (the clinic's own event, from the sequence numbers).
    Gap { text: String },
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
    pub state: SessionState,
    /// The plant's last tick seen.
    pub tick: u64,
    pub missed_ticks: u64,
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
