//! Clinician commands on the wire (ARCHITECTURE.md, "Zenoh": queries on `rehab/<robot>/cmd`,
//! JSON): the command, the therapy plan a start carries, the robot's answer. What the robot
//! does with a command (the decision table, and resolving a controller against its registry)
//! is `rehab_common::commands`.

use serde::{Deserialize, Serialize};

use crate::session::SessionState;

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
    /// Take remote guidance of the arm: a lease, one operator at a time (TELEOP.md T10). The
    /// clinic names the user it authenticated and their role.
    TeleopAcquire {
        /// The operator's user name.
        operator: String,
        /// Their role (`therapist`, `admin`): a takeover needs a higher one.
        role: String,
        /// How their commands act on the exercise.
        #[serde(default)]
        mode: TeleopMode,
        /// Take the lease over from a lower role (audited).
        #[serde(default)]
        force: bool,
    },
    /// Keep the lease (any accepted command also does).
    TeleopRenew {
        /// The lease.
        lease: u64,
    },
    /// Give the lease back: the arm returns to the exercise.
    TeleopRelease {
        /// The lease.
        lease: u64,
    },
}

/// How a remote operator's commands act on the exercise.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TeleopMode {
    /// The exercise is suspended; the operator's reference replaces it.
    #[default]
    Replace,
    /// An offset of a few centimetres on the running exercise.
    Overlay,
}

/// A controller named on the wire by its id, as the sender knows it; the robot resolves it
/// against its own registry (`rehab_common::commands::ResolveController`). A clinic need not be the robot's
/// build: a robot may run controllers the clinic has never heard of, and offers them by id.
#[derive(Debug, Clone, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(transparent)]
pub struct ControllerId(pub String);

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
    /// What is wrong with the plan, if anything, in words naming the field; `resolve` says
    /// whether the robot runs the plan's controller (`rehab_common::commands::CheckPlan` asks
    /// the robot's registry).
    pub fn check_with(
        &self,
        resolve: impl Fn(&ControllerId) -> Result<(), String>,
    ) -> Result<(), String> {
        if let Some(p) = &self.patient_id {
            crate::check::validate_identifier_str(p).map_err(|e| format!("patient_id {e}"))?;
        }
        if let Some(c) = &self.controller {
            resolve(c)?;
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
    /// The lease a `teleop_acquire` was granted.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lease: Option<u64>,
}
