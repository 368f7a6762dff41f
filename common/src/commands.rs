//! Clinician commands (their wire form: `rehab_wire::commands`, re-exported here) resolved
//! against this robot's registry, and the one decision table that answers them, for the
//! session daemon between sessions and for the supervisor during one: the session's state and
//! the command in, the answer and the transition out. Pure: the callers carry the transition
//! out (orders to the plant, the session state machine) and send the reply.

use crate::config::ControllerKind;
pub use rehab_wire::commands::{
    ClinicianCommand, CommandReply, ControllerId, TeleopMode, TherapyPlan, MAX_COMMAND_BYTES,
    MAX_PLAN_DURATION_S,
};
use rehab_wire::session::SessionState;

/// A controller id resolved against this robot's registry.
pub trait ResolveController {
    /// This robot's controller of the id; the error names the id and lists the robot's.
    fn resolve(&self) -> Result<ControllerKind, String>;
}

impl ResolveController for ControllerId {
    fn resolve(&self) -> Result<ControllerKind, String> {
        self.0.parse()
    }
}

/// A therapy plan checked on this robot (its controller against the registry).
pub trait CheckPlan {
    /// What is wrong with the plan, if anything, in words naming the field.
    fn check(&self) -> Result<(), String>;
    /// The plan's controller on this robot, if it names one this robot runs ([`Self::check`]
    /// refuses a plan naming another).
    fn controller_kind(&self) -> Option<ControllerKind>;
}

impl CheckPlan for TherapyPlan {
    fn check(&self) -> Result<(), String> {
        self.check_with(|c| c.resolve().map(|_| ()))
    }
    fn controller_kind(&self) -> Option<ControllerKind> {
        self.controller.as_ref().and_then(|c| c.resolve().ok())
    }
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
    /// A lease request for remote guidance: the supervisor's lease table answers it (the reply
    /// then says granted or refused, and why).
    Teleop(TeleopRequest),
}

/// A lease request, as the supervisor's lease table takes it.
#[derive(Debug, Clone, PartialEq)]
pub enum TeleopRequest {
    /// Acquire (or take over, with `force`, from a lower role).
    Acquire {
        /// The operator.
        operator: String,
        /// Their role's name.
        role: String,
        /// The mode.
        mode: TeleopMode,
        /// Take over.
        force: bool,
    },
    /// Renew this lease.
    Renew(u64),
    /// Release this lease.
    Release(u64),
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
            lease: None,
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
        (C::TeleopAcquire { .. }, Some((_, S::Active))) => Decision::accept(
            Effect::Teleop(teleop_request(cmd)),
            "remote guidance asked",
            None,
        ),
        (C::TeleopAcquire { .. }, Some((_, s))) => {
            Decision::reject(format!("remote guidance needs an active session ({s:?})"))
        }
        (C::TeleopRenew { .. } | C::TeleopRelease { .. }, Some(_)) => {
            Decision::accept(Effect::Teleop(teleop_request(cmd)), "lease request", None)
        }
        (C::TeleopAcquire { .. } | C::TeleopRenew { .. } | C::TeleopRelease { .. }, None) => {
            Decision::reject("no session is running (Idle): remote guidance needs one")
        }
    }
}

fn teleop_request(cmd: &ClinicianCommand) -> TeleopRequest {
    match cmd {
        ClinicianCommand::TeleopAcquire {
            operator,
            role,
            mode,
            force,
        } => TeleopRequest::Acquire {
            operator: operator.clone(),
            role: role.clone(),
            mode: *mode,
            force: *force,
        },
        ClinicianCommand::TeleopRenew { lease } => TeleopRequest::Renew(*lease),
        ClinicianCommand::TeleopRelease { lease } => TeleopRequest::Release(*lease),
        // Only the three lease commands come here.
        _ => TeleopRequest::Renew(0),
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

    #[test]
    fn remote_guidance_needs_an_active_session() {
        let acquire = ClinicianCommand::parse(
            br#"{"command":"teleop_acquire","operator":"ana","role":"therapist","mode":"overlay"}"#,
        )
        .unwrap();
        assert!(decide(&acquire, &running(SessionState::Active)).accepted());
        assert!(!decide(&acquire, &running(SessionState::Paused)).accepted());
        let idle = CommandContext {
            running: None,
            offered: &[],
            daemon: true,
        };
        assert!(decide(&acquire, &idle)
            .reason
            .contains("no session is running"));
        let release = ClinicianCommand::TeleopRelease { lease: 3 };
        assert_eq!(
            decide(&release, &running(SessionState::Paused)).effect,
            Some(Effect::Teleop(TeleopRequest::Release(3)))
        );
    }
}
