//! The codes the loop's samples carry and its processes agree on: why the plant stopped
//! ([`StopReason`], latched), how a stream broke its sequence, what the estimator and the
//! controller found wrong, which limits shaped a command, why a controlled stop was asked
//! for, what the plant is doing ([`PlantMode`]) and which stage is which. Each has its wire
//! code and back. A leaf: it names no other module of the crate (a stop's words, which name
//! the command's fields, are beside the samples).

use serde::Serialize;

/// The loop's stages, as the supervisor names them.
#[repr(u8)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum Stage {
    /// The plant process (or the hardware driver).
    Plant = 1,
    /// The estimator process (the ESO).
    Estimator = 2,
    /// The controller process.
    Controller = 3,
}

impl Stage {
    /// The three stages, in the loop's order.
    pub const ALL: [Stage; 3] = [Stage::Plant, Stage::Estimator, Stage::Controller];
    /// The stage's name in logs, reports and the record.
    pub fn name(self) -> &'static str {
        match self {
            Stage::Plant => "plant",
            Stage::Estimator => "estimator",
            Stage::Controller => "controller",
        }
    }
    /// The stage with this wire code, if any.
    pub fn from_code(c: u8) -> Option<Stage> {
        Stage::ALL.into_iter().find(|s| *s as u8 == c)
    }
}

/// Why the plant is in protective stop. A protective stop is latched: only a new session,
/// started by an explicit command, leaves it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, schemars::JsonSchema)]
#[serde(tag = "reason", rename_all = "snake_case")]
pub enum StopReason {
    /// No command for longer than the hold time (deadline policy).
    CommandTimeout,
    /// A command carried a non-finite torque for this joint.
    NonFiniteCommand {
        /// The joint, 0 (shoulder) or 1 (elbow).
        joint: u8,
    },
    /// The controller flagged a non-finite input or output.
    ControllerFault {
        /// The [`ControllerFault`] code.
        fault: u8,
    },
    /// The arm's own state became non-finite.
    NonFiniteState,
    /// A joint moved faster than the joint speed limit.
    JointSpeedLimit {
        /// The joint, 0 (shoulder) or 1 (elbow).
        joint: u8,
    },
    /// The end point left the workspace.
    WorkspaceLimit,
    /// Commanded by the supervisor or a clinician.
    Commanded,
    /// The supervisor saw a stage die or hang.
    StageFailure,
    /// The hardware emergency-stop circuit is open.
    HardwareEstop,
    /// The supervisor's heartbeat stopped: the plant stops on its own.
    SupervisorLost,
    /// The plant process was asked to terminate (SIGTERM/SIGINT).
    Terminated,
    /// A command's torque beyond the torque limit: the controller shapes within it, so this
    /// is a broken controller, not saturation.
    CommandOutOfRange {
        /// The joint, 0 (shoulder) or 1 (elbow).
        joint: u8,
    },
    /// A command's record field (a [`crate::samples::Sample::FIELDS`] index) non-finite or
    /// implausible.
    CorruptCommand {
        /// The field's index in [`crate::samples::Sample::FIELDS`].
        field: u8,
    },
    /// A command out of sequence: a second one for the tick, or one for a tick not yet
    /// published.
    CommandSequence {
        /// How the sequence broke.
        fault: SequenceFault,
    },
    /// The driver failed its period ([`DriverError`]): a drive's fault, silence, lost
    /// feedback or disabling, or the bus. Serialized as the driver error itself (its own
    /// `reason`), so the stop reads as before the error was held here.
    #[serde(untagged)]
    Driver(DriverError),
}

/// What a driver's period failed with. `rehab_common::plant::Enforced` turns it into a
/// protective stop ([`StopReason::Driver`]) naming the joint, the node and the drive's own
/// code.
///
/// Bus-neutral: `node` is the drive's address on its bus (a CANopen node id; an EtherCAT
/// station would be another), `code` a CiA 301/402 error code, `statusword` 0x6041.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, schemars::JsonSchema)]
#[serde(tag = "reason", rename_all = "snake_case")]
pub enum DriverError {
    /// The drive reported a fault: its EMCY code, or 0x603F.
    DriveFault {
        /// The joint, 0 (shoulder) or 1 (elbow).
        joint: u8,
        /// The drive's CANopen node id.
        node: u8,
        /// The EMCY error code, or 0x603F's.
        code: u16,
    },
    /// The drive's heartbeat went silent.
    DriveLost {
        /// The joint, 0 (shoulder) or 1 (elbow).
        joint: u8,
        /// The drive's CANopen node id.
        node: u8,
    },
    /// A run of feedback frames did not come (one alone is held and counted).
    FeedbackLost {
        /// The joint, 0 (shoulder) or 1 (elbow).
        joint: u8,
        /// The drive's CANopen node id.
        node: u8,
    },
    /// The drive left operation enabled on its own.
    DriveDisabled {
        /// The joint, 0 (shoulder) or 1 (elbow).
        joint: u8,
        /// The drive's CANopen node id.
        node: u8,
        /// Its statusword 0x6041 at the time.
        statusword: u16,
    },
    /// The bus refused a frame (interface down, bus-off).
    #[serde(rename = "bus_failure")]
    Bus,
}

impl DriverError {
    /// The protective stop this failure causes.
    pub fn stop_reason(self) -> StopReason {
        StopReason::Driver(self)
    }

    /// Its stop's wire form (codes 15–19 of [`StopReason::encode`]): the joint (bit 7) and the
    /// node (bits 6–0) in the detail, the error code or statusword in the word.
    fn encode(self) -> (u8, u8, u16) {
        let drive = |joint: u8, node: u8| (joint & 1) << 7 | (node & 0x7F);
        match self {
            DriverError::DriveFault { joint, node, code } => (15, drive(joint, node), code),
            DriverError::DriveLost { joint, node } => (16, drive(joint, node), 0),
            DriverError::FeedbackLost { joint, node } => (17, drive(joint, node), 0),
            DriverError::DriveDisabled {
                joint,
                node,
                statusword,
            } => (18, drive(joint, node), statusword),
            DriverError::Bus => (19, 0, 0),
        }
    }

    /// Inverse of [`DriverError::encode`]; `None` for a code that is not a driver's.
    fn decode(code: u8, detail: u8, word: u16) -> Option<DriverError> {
        let (joint, node) = (detail >> 7, detail & 0x7F);
        Some(match code {
            15 => DriverError::DriveFault {
                joint,
                node,
                code: word,
            },
            16 => DriverError::DriveLost { joint, node },
            17 => DriverError::FeedbackLost { joint, node },
            18 => DriverError::DriveDisabled {
                joint,
                node,
                statusword: word,
            },
            19 => DriverError::Bus,
            _ => return None,
        })
    }
}

/// A driver's failure in words, as its protective stop reads.
impl std::fmt::Display for DriverError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            DriverError::DriveFault { joint, node, code } => write!(
                f,
                "drive fault on joint {} (node {node}): error code 0x{code:04X}",
                joint + 1
            ),
            DriverError::DriveLost { joint, node } => write!(
                f,
                "drive of joint {} (node {node}) lost: its heartbeat went silent",
                joint + 1
            ),
            DriverError::FeedbackLost { joint, node } => write!(
                f,
                "feedback of joint {} (node {node}) lost: a run of its position frames did not come",
                joint + 1
            ),
            DriverError::DriveDisabled {
                joint,
                node,
                statusword,
            } => write!(
                f,
                "drive of joint {} (node {node}) left operation enabled: statusword 0x{statusword:04X}",
                joint + 1
            ),
            DriverError::Bus => write!(f, "the CAN bus refused a frame"),
        }
    }
}

/// How a stream of samples broke its sequence.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum SequenceFault {
    /// A sample for a tick already handled.
    Stale,
    /// A second sample for the same tick.
    Duplicate,
    /// A sample for a tick not yet due (a tick skipped).
    Future,
}

impl SequenceFault {
    /// The fault's wire code (1–3).
    pub fn code(self) -> u8 {
        match self {
            SequenceFault::Stale => 1,
            SequenceFault::Duplicate => 2,
            SequenceFault::Future => 3,
        }
    }
    /// The fault with this wire code, if any.
    pub fn from_code(c: u8) -> Option<SequenceFault> {
        Some(match c {
            1 => SequenceFault::Stale,
            2 => SequenceFault::Duplicate,
            3 => SequenceFault::Future,
            _ => return None,
        })
    }
    /// The fault of a sample of tick `got` after the last one handled, `last` (`None`: none
    /// yet, when any first tick is in sequence). `None`: in sequence (`got == last + 1`).
    pub fn judge(last: Option<u64>, got: u64) -> Option<SequenceFault> {
        let last = last?;
        match got.cmp(&last.saturating_add(1)) {
            std::cmp::Ordering::Equal => None,
            std::cmp::Ordering::Greater => Some(SequenceFault::Future),
            std::cmp::Ordering::Less if got == last => Some(SequenceFault::Duplicate),
            std::cmp::Ordering::Less => Some(SequenceFault::Stale),
        }
    }
}

impl std::fmt::Display for SequenceFault {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            SequenceFault::Stale => "stale tick",
            SequenceFault::Duplicate => "duplicate tick",
            SequenceFault::Future => "future tick",
        })
    }
}

impl StopReason {
    /// Compact wire form for fixed-layout samples: (code, detail, word). A drive's stop packs
    /// its joint (bit 7) and node id (bits 6–0) in the detail, its code or statusword in the
    /// word; every other stop has word 0.
    pub fn encode(self) -> (u8, u8, u16) {
        if let StopReason::Driver(e) = self {
            return e.encode();
        }
        let (c, d) = self.encode_short();
        (c, d, 0)
    }

    fn encode_short(self) -> (u8, u8) {
        match self {
            StopReason::CommandTimeout => (1, 0),
            StopReason::NonFiniteCommand { joint } => (2, joint),
            StopReason::ControllerFault { fault } => (3, fault),
            StopReason::NonFiniteState => (4, 0),
            StopReason::JointSpeedLimit { joint } => (5, joint),
            StopReason::WorkspaceLimit => (6, 0),
            StopReason::Commanded => (7, 0),
            StopReason::StageFailure => (8, 0),
            StopReason::HardwareEstop => (9, 0),
            StopReason::SupervisorLost => (10, 0),
            StopReason::Terminated => (11, 0),
            StopReason::CommandOutOfRange { joint } => (12, joint),
            StopReason::CorruptCommand { field } => (13, field),
            StopReason::CommandSequence { fault } => (14, fault.code()),
            StopReason::Driver(_) => (0, 0),
        }
    }

    /// Inverse of [`StopReason::encode`]; `None` for code 0 (no stop) or an unknown code.
    pub fn decode(code: u8, detail: u8, word: u16) -> Option<StopReason> {
        Some(match code {
            15..=19 => StopReason::Driver(DriverError::decode(code, detail, word)?),
            1 => StopReason::CommandTimeout,
            2 => StopReason::NonFiniteCommand { joint: detail },
            3 => StopReason::ControllerFault { fault: detail },
            4 => StopReason::NonFiniteState,
            5 => StopReason::JointSpeedLimit { joint: detail },
            6 => StopReason::WorkspaceLimit,
            7 => StopReason::Commanded,
            8 => StopReason::StageFailure,
            9 => StopReason::HardwareEstop,
            10 => StopReason::SupervisorLost,
            11 => StopReason::Terminated,
            12 => StopReason::CommandOutOfRange { joint: detail },
            13 => StopReason::CorruptCommand { field: detail },
            14 => StopReason::CommandSequence {
                fault: SequenceFault::from_code(detail)?,
            },
            _ => return None,
        })
    }
}

impl StopReason {
    /// The stage whose output caused the stop, where the stop itself says so (a command
    /// timeout does not: the supervisor tells which output stopped).
    pub fn culprit(self) -> Option<Stage> {
        match self {
            StopReason::ControllerFault { fault } => Some(
                ControllerFault::from_code(fault)
                    .map_or(Stage::Controller, ControllerFault::culprit),
            ),
            StopReason::NonFiniteCommand { .. }
            | StopReason::CommandOutOfRange { .. }
            | StopReason::CorruptCommand { .. }
            | StopReason::CommandSequence { .. } => Some(Stage::Controller),
            StopReason::NonFiniteState
            | StopReason::JointSpeedLimit { .. }
            | StopReason::WorkspaceLimit
            | StopReason::CommandTimeout
            | StopReason::Commanded
            | StopReason::StageFailure
            | StopReason::HardwareEstop
            | StopReason::SupervisorLost
            | StopReason::Terminated
            | StopReason::Driver(_) => None,
        }
    }
}

/// What the estimator found wrong with its input (or was told to report, in a fault test).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum EstimatorFault {
    /// A JointState field non-finite or implausible.
    CorruptJointState,
    /// A JointState out of sequence.
    JointStateOutOfSequence(SequenceFault),
    /// A fault code injected by a fault test.
    Injected,
}

impl EstimatorFault {
    /// The fault's wire code in [`crate::samples::Estimate::fault`] (never 0).
    pub fn code(self) -> u8 {
        match self {
            EstimatorFault::CorruptJointState => 1,
            EstimatorFault::JointStateOutOfSequence(s) => 1 + s.code(),
            EstimatorFault::Injected => 9,
        }
    }
    /// The fault with this wire code, if any.
    pub fn from_code(c: u8) -> Option<EstimatorFault> {
        Some(match c {
            1 => EstimatorFault::CorruptJointState,
            2..=4 => EstimatorFault::JointStateOutOfSequence(SequenceFault::from_code(c - 1)?),
            9 => EstimatorFault::Injected,
            _ => return None,
        })
    }
}

impl std::fmt::Display for EstimatorFault {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            EstimatorFault::CorruptJointState => f.write_str("corrupt joint state"),
            EstimatorFault::JointStateOutOfSequence(s) => {
                write!(f, "joint state out of sequence ({s})")
            }
            EstimatorFault::Injected => f.write_str("fault code (injected)"),
        }
    }
}

/// What the controller found wrong, naming the field or the stage (the code travels in
/// `TorqueCommand::fault`; 100 + the code for an estimator's fault passed on).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum ControllerFault {
    /// The estimate's measured angle θ was non-finite.
    NonFiniteJointAngle,
    /// The ESO's velocity θ̂̇ was non-finite.
    NonFiniteVelocityEstimate,
    /// The ESO's patient torque τ̂_h was non-finite.
    NonFiniteTorqueEstimate,
    /// The controller's own torque came out non-finite.
    NonFiniteTorque,
    /// An Estimate field (a [`crate::samples::Sample::FIELDS`] index) non-finite or implausible.
    CorruptEstimate,
    /// An Estimate out of sequence.
    EstimateOutOfSequence(SequenceFault),
    /// A fault code injected by a fault test.
    Injected,
    /// The estimate carried the estimator's fault.
    Estimator(EstimatorFault),
}

impl ControllerFault {
    /// The fault's wire code in [`crate::samples::TorqueCommand::fault`] (never 0).
    pub fn code(self) -> u8 {
        match self {
            ControllerFault::NonFiniteJointAngle => 1,
            ControllerFault::NonFiniteVelocityEstimate => 2,
            ControllerFault::NonFiniteTorqueEstimate => 3,
            ControllerFault::NonFiniteTorque => 4,
            ControllerFault::CorruptEstimate => 5,
            ControllerFault::EstimateOutOfSequence(s) => 5 + s.code(),
            ControllerFault::Injected => 9,
            ControllerFault::Estimator(e) => 100 + e.code(),
        }
    }
    /// The fault with this wire code, if any.
    pub fn from_code(c: u8) -> Option<ControllerFault> {
        Some(match c {
            1 => ControllerFault::NonFiniteJointAngle,
            2 => ControllerFault::NonFiniteVelocityEstimate,
            3 => ControllerFault::NonFiniteTorqueEstimate,
            4 => ControllerFault::NonFiniteTorque,
            5 => ControllerFault::CorruptEstimate,
            6..=8 => ControllerFault::EstimateOutOfSequence(SequenceFault::from_code(c - 5)?),
            9 => ControllerFault::Injected,
            101..=255 => ControllerFault::Estimator(EstimatorFault::from_code(c - 100)?),
            _ => return None,
        })
    }
    /// The stage whose output was wrong.
    pub fn culprit(self) -> Stage {
        match self {
            ControllerFault::NonFiniteTorque | ControllerFault::Injected => Stage::Controller,
            ControllerFault::NonFiniteJointAngle
            | ControllerFault::NonFiniteVelocityEstimate
            | ControllerFault::NonFiniteTorqueEstimate
            | ControllerFault::CorruptEstimate
            | ControllerFault::EstimateOutOfSequence(_)
            | ControllerFault::Estimator(_) => Stage::Estimator,
        }
    }
}

impl std::fmt::Display for ControllerFault {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ControllerFault::NonFiniteJointAngle => {
                f.write_str("non-finite joint angle θ in the estimate")
            }
            ControllerFault::NonFiniteVelocityEstimate => {
                f.write_str("non-finite velocity estimate θ̂̇")
            }
            ControllerFault::NonFiniteTorqueEstimate => {
                f.write_str("non-finite patient torque estimate τ̂_h")
            }
            ControllerFault::NonFiniteTorque => f.write_str("non-finite computed torque"),
            ControllerFault::CorruptEstimate => {
                f.write_str("corrupt estimate (a field non-finite or implausible)")
            }
            ControllerFault::EstimateOutOfSequence(s) => {
                write!(f, "estimate out of sequence ({s})")
            }
            ControllerFault::Injected => f.write_str("fault code (injected)"),
            ControllerFault::Estimator(e) => write!(f, "the estimator reported: {e}"),
        }
    }
}

/// Which limits shaped a command (bit set).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
pub struct LimitFlags(pub u8);

impl LimitFlags {
    /// The torque limit clipped the command.
    pub const TORQUE: u8 = 1;
    /// The torque-rate limit slowed the command.
    pub const TORQUE_RATE: u8 = 2;
    /// Whether any limit shaped the command.
    #[inline]
    pub fn any(self) -> bool {
        self.0 != 0
    }
    /// Whether the limit `bit` shaped the command.
    #[inline]
    pub fn has(self, bit: u8) -> bool {
        self.0 & bit != 0
    }
}

/// Why a controlled stop was asked for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ControlledStopCause {
    /// A clinician's (or the supervisor's) Stop.
    Commanded,
    /// The session's last tick was done.
    SessionEnd,
    /// The supervisor was interrupted (Ctrl-C, SIGTERM, SIGHUP).
    Interrupted,
}

impl ControlledStopCause {
    /// The cause's wire code (1–3).
    pub fn code(self) -> u8 {
        match self {
            ControlledStopCause::Commanded => 1,
            ControlledStopCause::SessionEnd => 2,
            ControlledStopCause::Interrupted => 3,
        }
    }
    /// The cause with this wire code, if any.
    pub fn from_code(c: u8) -> Option<ControlledStopCause> {
        Some(match c {
            1 => ControlledStopCause::Commanded,
            2 => ControlledStopCause::SessionEnd,
            3 => ControlledStopCause::Interrupted,
            _ => return None,
        })
    }
}

impl std::fmt::Display for ControlledStopCause {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            ControlledStopCause::Commanded => "stop commanded",
            ControlledStopCause::SessionEnd => "end of the session",
            ControlledStopCause::Interrupted => "supervisor interrupted",
        })
    }
}

/// What the plant is doing with the commands.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PlantMode {
    /// Applying them (checked and limited).
    Running,
    /// Controlled stop (IEC 60204-1 category 2); `settled` once the torque reached zero and
    /// the drive holds.
    ControlledStop {
        /// Why.
        cause: ControlledStopCause,
        /// The torque is zero and the drive holds.
        settled: bool,
    },
    /// Protective stop, latched: the first reason stays.
    ProtectiveStop(StopReason),
}

impl PlantMode {
    /// Whether commands are still applied (only while running).
    #[inline]
    pub fn is_running(self) -> bool {
        matches!(self, PlantMode::Running)
    }
    /// The protective stop's reason, if the plant is in one.
    #[inline]
    pub fn protective_stop(self) -> Option<StopReason> {
        match self {
            PlantMode::ProtectiveStop(r) => Some(r),
            PlantMode::Running | PlantMode::ControlledStop { .. } => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A stop held as a driver error reads as the drive stops read before they were held
    /// once: the same `reason`, the same fields, the same words.
    #[test]
    fn a_driver_stop_serializes_and_reads_as_before() {
        let json = |r: StopReason| serde_json::to_value(r).unwrap();
        let fault = StopReason::Driver(DriverError::DriveFault {
            joint: 1,
            node: 2,
            code: 0x2310,
        });
        assert_eq!(
            json(fault),
            serde_json::json!({"reason": "drive_fault", "joint": 1, "node": 2, "code": 0x2310})
        );
        assert_eq!(
            json(StopReason::Driver(DriverError::DriveDisabled {
                joint: 0,
                node: 3,
                statusword: 0x0250
            })),
            serde_json::json!({"reason": "drive_disabled", "joint": 0, "node": 3, "statusword": 0x0250})
        );
        assert_eq!(
            json(StopReason::Driver(DriverError::Bus)),
            serde_json::json!({"reason": "bus_failure"})
        );
        assert_eq!(
            json(StopReason::JointSpeedLimit { joint: 1 }),
            serde_json::json!({"reason": "joint_speed_limit", "joint": 1})
        );
        assert_eq!(
            DriverError::DriveLost { joint: 0, node: 1 }.to_string(),
            "drive of joint 1 (node 1) lost: its heartbeat went silent"
        );
        assert_eq!(fault.encode(), (15, 0x82, 0x2310));
        assert_eq!(StopReason::decode(15, 0x82, 0x2310), Some(fault));
        assert_eq!(DriverError::Bus.stop_reason().encode(), (19, 0, 0));
    }
}
