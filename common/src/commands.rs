//! Clinician commands (ARCHITECTURE.md, "Zenoh": queries on `rehab/<robot>/cmd`, JSON) and the
//! one decision table that answers them, for the session daemon between sessions and for the
//! supervisor during one: the session's state and the command in, the answer and the
//! transition out. Pure: the callers carry the transition out (orders to the plant, the session
//! state machine) and send the reply.

use serde::{Deserialize, Serialize};

use crate::config::ControllerKind;
use rehab_wire::session::SessionState;

/// A clinician's command, the JSON payload of a query on `rehab/<robot>/cmd`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "command", rename_all = "snake_case", deny_unknown_fields)]
pub enum ClinicianCommand {
    /// Start a session from one of the robot's session configs (the exercise), for a patient
    /// and with the plan's controller and duration where given.
    Start {
        /// The session config's name among those the robot offers.
        session: String,
        /// The patient's pseudonym.
        #[serde(default)]
        patient_id: Option<String>,
        /// The controller, else the robot's selected one.
        #[serde(default)]
        controller: Option<ControllerId>,
        /// The session's length, else the config's.
        #[serde(default)]
        duration_s: Option<f64>,
    },
    /// Stop the session's clock; the arm holds its posture.
    Pause,
    /// Continue a paused session.
    Resume,
    /// End the session now (the arm is brought to rest).
    Stop,
    /// Take the torque off now (latched until a new session).
    ProtectiveStop,
    /// Choose the controller of the next session.
    SelectController {
        /// The controller.
        controller: ControllerId,
    },
}

/// A controller named on the wire by its id, as the sender knows it; the robot resolves it
/// against its own registry ([`ControllerId::resolve`]). A clinic need not be the robot's
/// build: a robot may run controllers the clinic has never heard of, and offers them by id.
#[derive(Debug, Clone, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(transparent)]
pub struct ControllerId(pub String);

impl ControllerId {
    /// This robot's controller of the id; the error names the id and lists the robot's.
    pub fn resolve(&self) -> Result<ControllerKind, String> {
        self.0.parse()
    }
}

impl From<ControllerKind> for ControllerId {
    fn from(k: ControllerKind) -> ControllerId {
        ControllerId(k.id().to_string())
    }
}

/// What a session is for and how it runs, beyond its exercise (the session config): the
/// pseudonymous patient it is for and the therapy plan's controller and duration. Each field
/// left out keeps the robot's own (its session config, or the clinician's selected controller).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct TherapyPlan {
    /// A pseudonym (1–32 of `A-Za-z0-9_-`), never a name: the clinic keeps who it is.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub patient_id: Option<String>,
    /// The controller, else the robot's selected one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub controller: Option<ControllerId>,
    /// The session's length; at most [`MAX_PLAN_DURATION_S`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub duration_s: Option<f64>,
}

/// The longest session a plan may ask for: one hour.
pub const MAX_PLAN_DURATION_S: f64 = 3600.0;

impl TherapyPlan {
    /// What is wrong with the plan, if anything, in words naming the field.
    pub fn check(&self) -> Result<(), String> {
        if let Some(p) = &self.patient_id {
            rehab_wire::check::validate_identifier_str(p).map_err(|e| format!("patient_id {e}"))?;
        }
        if let Some(c) = &self.controller {
            c.resolve()?;
        }
        if let Some(d) = self.duration_s {
            if !(d.is_finite() && d > 0.0 && d <= MAX_PLAN_DURATION_S) {
                return Err(format!(
                    "duration_s must be above 0 and at most {MAX_PLAN_DURATION_S} s, got {d}"
                ));
            }
        }
        Ok(())
    }

    /// The plan's controller on this robot, if it names one this robot runs ([`Self::check`]
    /// refuses a plan naming another).
    pub fn controller_kind(&self) -> Option<ControllerKind> {
        self.controller.as_ref().and_then(|c| c.resolve().ok())
    }
}

/// A command's payload may hold at most this many bytes; a longer one is rejected unread.
pub const MAX_COMMAND_BYTES: usize = 4096;

impl ClinicianCommand {
    /// A start's patient and plan (a default plan for every other command).
    pub fn plan(&self) -> TherapyPlan {
        match self {
            ClinicianCommand::Start {
                patient_id,
                controller,
                duration_s,
                ..
            } => TherapyPlan {
                patient_id: patient_id.clone(),
                controller: controller.clone(),
                duration_s: *duration_s,
            },
            _ => TherapyPlan::default(),
        }
    }

    /// Parses a payload; a malformed one is an error naming what is wrong.
    pub fn parse(payload: &[u8]) -> Result<ClinicianCommand, String> {
        if payload.len() > MAX_COMMAND_BYTES {
            return Err(format!(
                "the command is {} bytes; at most {MAX_COMMAND_BYTES} are read",
                payload.len()
            ));
        }
        let text = std::str::from_utf8(payload)
            .map_err(|_| "the command is not UTF-8 text".to_string())?;
        serde_json::from_str(text).map_err(|e| format!("malformed command: {e}"))
    }
}

/// The answer to a command.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CommandReply {
    /// Whether the robot took the command.
    pub accepted: bool,
    /// Why, in words (a rejection names what is wrong).
    pub reason: String,
    /// The session state after the command.
    pub state: SessionState,
}

/// What the robot is doing when a command comes.
#[derive(Debug, Clone, Copy)]
pub struct CommandContext<'a> {
    /// The running session's name and state; `None` between sessions (the daemon, idle).
    pub running: Option<(&'a str, SessionState)>,
    /// The sessions this robot can start (the daemon's; empty for `rehab launch`).
    pub offered: &'a [String],
    /// Whether a session daemon (`rehab serve`) answers: it takes `start` and
    /// `select_controller`; a single `rehab launch` runs the one session it was given.
    pub daemon: bool,
}

/// What an accepted command does. Each is carried out by the caller.
#[derive(Debug, Clone, PartialEq)]
pub enum Effect {
    /// Nothing runs that the command could change (a protective stop between sessions: the
    /// motors are already unpowered).
    Nothing,
    /// Pause the running session.
    Pause,
    /// Resume it.
    Resume,
    /// A controlled end of the running session.
    Stop,
    /// Command the plant's protective stop.
    ProtectiveStop,
    /// Start the named session (its config is offered) with the plan (checked).
    Start {
        /// The session config's name.
        session: String,
        /// Its plan.
        plan: TherapyPlan,
    },
    /// The next session runs this controller.
    SelectController {
        /// The controller.
        controller: ControllerKind,
    },
}

/// The decision: accepted with an effect, or rejected; the reason in words either way.
#[derive(Debug, Clone, PartialEq)]
pub struct Decision {
    /// `None`: rejected.
    pub effect: Option<Effect>,
    /// Why accepted or rejected, in words.
    pub reason: String,
    /// The state the command moves the session to, if it moves it.
    pub next_state: Option<SessionState>,
}

impl Decision {
    fn accept(effect: Effect, reason: impl Into<String>, next: Option<SessionState>) -> Decision {
        Decision {
            effect: Some(effect),
            reason: reason.into(),
            next_state: next,
        }
    }
    /// A rejection, with the reason.
    pub fn reject(reason: impl Into<String>) -> Decision {
        Decision {
            effect: None,
            reason: reason.into(),
            next_state: None,
        }
    }
    /// Whether the command was accepted.
    pub fn accepted(&self) -> bool {
        self.effect.is_some()
    }
    /// The reply, given the state the session is in now.
    pub fn reply(&self, state: SessionState) -> CommandReply {
        CommandReply {
            accepted: self.accepted(),
            reason: self.reason.clone(),
            state: self.next_state.unwrap_or(state),
        }
    }
}

/// The decision table: every (command, robot state) pair has one answer.
pub fn decide(cmd: &ClinicianCommand, ctx: &CommandContext) -> Decision {
    use ClinicianCommand as C;
    use SessionState as S;
    match (cmd, ctx.running) {
        (_, Some((_, s))) if s.is_terminal() => {
            Decision::reject(format!("the session is over ({s:?})"))
        }
        (C::SelectController { controller }, _) if ctx.daemon => match controller.resolve() {
            Ok(controller) => Decision::accept(
                Effect::SelectController { controller },
                format!("{} will run the next session", controller.name()),
                None,
            ),
            Err(why) => Decision::reject(why),
        },
        (C::SelectController { .. }, _) => Decision::reject(
            "this robot runs the one session it was launched with (`rehab launch`); \
             choosing the next controller needs its session daemon (`rehab serve`)",
        ),
        (C::Pause, Some((_, S::Active))) => {
            Decision::accept(Effect::Pause, "paused", Some(S::Paused))
        }
        (C::Pause, Some((_, S::Paused))) => Decision::reject("already paused"),
        (C::Pause, Some((_, s))) => {
            Decision::reject(format!("only an active session can pause ({s:?})"))
        }
        (C::Resume, Some((_, S::Paused))) => {
            Decision::accept(Effect::Resume, "resumed", Some(S::Active))
        }
        (C::Resume, Some((_, s))) => Decision::reject(format!("not paused ({s:?})")),
        (C::Stop, Some((_, S::Active | S::Paused))) => Decision::accept(
            Effect::Stop,
            "stopping: the torque ramps to zero, the arm is held, and the session ends",
            Some(S::Stopping),
        ),
        (C::Stop, Some((_, S::Stopping))) => Decision::reject("already stopping"),
        (C::Stop, Some((_, s))) => Decision::reject(format!("no session is running ({s:?})")),
        (C::ProtectiveStop, Some(_)) => Decision::accept(
            Effect::ProtectiveStop,
            "protective stop",
            Some(S::ProtectiveStop),
        ),
        (C::Start { .. }, Some((name, s))) => Decision::reject(format!(
            "session `{name}` is running ({s:?}): stop it before starting another"
        )),
        (C::Pause | C::Resume | C::Stop, None) => Decision::reject("no session is running (Idle)"),
        (C::ProtectiveStop, None) => Decision::accept(
            Effect::Nothing,
            "no session is running: the motors are unpowered",
            None,
        ),
        (C::Start { .. }, None) if cmd.plan().check().is_err() => {
            Decision::reject(cmd.plan().check().err().unwrap_or_default())
        }
        (C::Start { session, .. }, None) if ctx.offered.contains(session) => Decision::accept(
            Effect::Start {
                session: session.clone(),
                plan: cmd.plan(),
            },
            match &cmd.plan().patient_id {
                Some(p) => format!("starting session `{session}` for patient {p}"),
                None => format!("starting session `{session}`"),
            },
            Some(S::Ready),
        ),
        (C::Start { session, .. }, None) => Decision::reject(format!(
            "unknown session `{session}`; this robot offers: {}",
            ctx.offered.join(", ")
        )),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn running(state: SessionState) -> CommandContext<'static> {
        CommandContext {
            running: Some(("case1", state)),
            offered: &[],
            daemon: false,
        }
    }

    #[test]
    fn commands_parse_and_malformed_ones_are_named() {
        assert_eq!(
            ClinicianCommand::parse(br#"{"command":"pause"}"#),
            Ok(ClinicianCommand::Pause)
        );
        assert_eq!(
            ClinicianCommand::parse(br#"{"command":"select_controller","controller":"hipc"}"#),
            Ok(ClinicianCommand::SelectController {
                controller: ControllerKind::HIPC.into()
            })
        );
        assert!(ClinicianCommand::parse(b"{nope")
            .unwrap_err()
            .contains("malformed"));
        assert!(ClinicianCommand::parse(br#"{"command":"launch_missiles"}"#)
            .unwrap_err()
            .contains("launch_missiles"));
        assert!(ClinicianCommand::parse(&[0xff, 0xfe])
            .unwrap_err()
            .contains("UTF-8"));
        let mut long = br#"{"command":"pause","#.to_vec();
        long.resize(MAX_COMMAND_BYTES + 1, b' ');
        assert!(ClinicianCommand::parse(&long)
            .unwrap_err()
            .contains("at most 4096"));
    }

    #[test]
    fn a_running_session_pauses_resumes_and_stops_only_from_the_right_states() {
        use SessionState as S;
        let d = decide(&ClinicianCommand::Pause, &running(S::Active));
        assert_eq!(
            (d.effect, d.next_state),
            (Some(Effect::Pause), Some(S::Paused))
        );
        assert_eq!(
            decide(&ClinicianCommand::Pause, &running(S::Paused)).reason,
            "already paused"
        );
        assert!(!decide(&ClinicianCommand::Pause, &running(S::Idle)).accepted());
        assert!(!decide(&ClinicianCommand::Resume, &running(S::Active)).accepted());
        let d = decide(&ClinicianCommand::Resume, &running(S::Paused));
        assert_eq!(d.next_state, Some(S::Active));
        for s in [S::Active, S::Paused] {
            assert_eq!(
                decide(&ClinicianCommand::Stop, &running(s)).effect,
                Some(Effect::Stop)
            );
        }
        assert!(!decide(&ClinicianCommand::Stop, &running(S::Ready)).accepted());
        // Over is over: even a protective stop is refused (the arm is already safe).
        for s in [S::Finished, S::ProtectiveStop, S::Fault] {
            let d = decide(&ClinicianCommand::ProtectiveStop, &running(s));
            assert!(!d.accepted() && d.reason.contains("over"), "{s:?}");
        }
        let d = decide(&ClinicianCommand::ProtectiveStop, &running(S::Ready));
        assert_eq!(d.reply(S::Ready).state, S::ProtectiveStop);
    }

    #[test]
    fn start_and_select_controller_need_the_daemon_and_an_offered_session() {
        let offered = ["case1".to_string(), "case2".to_string()];
        let idle = CommandContext {
            running: None,
            offered: &offered,
            daemon: true,
        };
        let start = |s: &str| ClinicianCommand::Start {
            session: s.into(),
            patient_id: None,
            controller: None,
            duration_s: None,
        };
        let d = decide(&start("case2"), &idle);
        assert_eq!(d.reply(SessionState::Idle).state, SessionState::Ready);
        let d = decide(&start("case9"), &idle);
        assert!(!d.accepted() && d.reason.contains("case1, case2"));
        assert!(!decide(&start("case1"), &running(SessionState::Active)).accepted());
        let select = ClinicianCommand::SelectController {
            controller: ControllerKind::HIPC.into(),
        };
        assert!(decide(&select, &idle).accepted());
        assert!(!decide(&select, &running(SessionState::Active)).accepted());
        let mut daemon_running = running(SessionState::Active);
        daemon_running.daemon = true;
        assert!(decide(&select, &daemon_running).accepted());
        assert_eq!(
            decide(&ClinicianCommand::ProtectiveStop, &idle).effect,
            Some(Effect::Nothing)
        );
        assert!(!decide(&ClinicianCommand::Pause, &idle).accepted());
    }

    #[test]
    fn a_start_carries_its_patient_and_plan_and_a_bad_plan_is_rejected_naming_the_field() {
        let offered = ["case1".to_string()];
        let idle = CommandContext {
            running: None,
            offered: &offered,
            daemon: true,
        };
        let cmd = ClinicianCommand::parse(
            br#"{"command":"start","session":"case1","patient_id":"P-007","controller":"hipc","duration_s":20}"#,
        )
        .unwrap();
        let d = decide(&cmd, &idle);
        let Some(Effect::Start { plan, .. }) = &d.effect else {
            panic!("{d:?}")
        };
        assert_eq!(plan.patient_id.as_deref(), Some("P-007"));
        assert_eq!(plan.controller_kind(), Some(ControllerKind::HIPC));
        assert_eq!(plan.duration_s, Some(20.0));
        assert!(d.reason.contains("P-007"));
        for (body, field) in [
            (r#""patient_id":"Jane Doe""#, "patient_id"),
            (r#""duration_s":0"#, "duration_s"),
            (r#""duration_s":86400"#, "duration_s"),
        ] {
            let text = format!(r#"{{"command":"start","session":"case1",{body}}}"#);
            let d = decide(&ClinicianCommand::parse(text.as_bytes()).unwrap(), &idle);
            assert!(!d.accepted() && d.reason.contains(field), "{text}: {d:?}");
        }
        // A controller this robot does not run is a well-formed command the robot refuses,
        // naming the id and the ones it runs (another robot may run it).
        for text in [
            &br#"{"command":"start","session":"case1","controller":"pid"}"#[..],
            br#"{"command":"select_controller","controller":"pid"}"#,
        ] {
            let d = decide(&ClinicianCommand::parse(text).unwrap(), &idle);
            assert!(
                !d.accepted() && d.reason.contains(r#"got "pid""#) && d.reason.contains("hipc"),
                "{d:?}"
            );
        }
    }
}
