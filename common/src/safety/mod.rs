//! Safety limits, defined once and used twice: the controller shapes its command with them
//! ([`TorqueShaper`]) and the plant enforces them again ([`crate::plant`]), so one bug cannot
//! bypass both. The limits are not part of the paper's method (PARAMETERS.md).
//!
//! Failure semantics are types: [`StopReason`] says why a protective stop happened, and
//! [`LimitFlags`] which limit shaped a command. [`deadline`] is the plant's wall-clock deadline
//! decision within a tick, as a pure function of the times it is given.

pub mod deadline;

use serde::Serialize;

use crate::samples::{Sample, Stage, TorqueCommand};

use crate::config::LimitsConfig;
use crate::robot::Vec2;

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
    /// A servo drive reported a fault: its EMCY code or error code 0x603F.
    DriveFault {
        /// The joint, 0 (shoulder) or 1 (elbow).
        joint: u8,
        /// The drive's CANopen node id.
        node: u8,
        /// The EMCY error code (CiA 301/402), or 0x603F's.
        code: u16,
    },
    /// A drive's heartbeat went silent (the master's consumer).
    DriveLost {
        /// The joint, 0 (shoulder) or 1 (elbow).
        joint: u8,
        /// The drive's CANopen node id.
        node: u8,
    },
    /// A run of a drive's feedback frames (TPDO) did not come.
    FeedbackLost {
        /// The joint, 0 (shoulder) or 1 (elbow).
        joint: u8,
        /// The drive's CANopen node id.
        node: u8,
    },
    /// A drive left operation enabled on its own; the statusword it showed.
    DriveDisabled {
        /// The joint, 0 (shoulder) or 1 (elbow).
        joint: u8,
        /// The drive's CANopen node id.
        node: u8,
        /// Its statusword 0x6041 at the time.
        statusword: u16,
    },
    /// The bus refused a frame (interface down, bus-off).
    BusFailure,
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
        let drive = |joint: u8, node: u8| (joint & 1) << 7 | (node & 0x7F);
        match self {
            StopReason::DriveFault { joint, node, code } => return (15, drive(joint, node), code),
            StopReason::DriveLost { joint, node } => return (16, drive(joint, node), 0),
            StopReason::FeedbackLost { joint, node } => return (17, drive(joint, node), 0),
            StopReason::DriveDisabled {
                joint,
                node,
                statusword,
            } => return (18, drive(joint, node), statusword),
            _ => {}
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
            StopReason::BusFailure => (19, 0),
            StopReason::DriveFault { .. }
            | StopReason::DriveLost { .. }
            | StopReason::FeedbackLost { .. }
            | StopReason::DriveDisabled { .. } => (0, 0),
        }
    }

    /// Inverse of [`StopReason::encode`]; `None` for code 0 (no stop) or an unknown code.
    pub fn decode(code: u8, detail: u8, word: u16) -> Option<StopReason> {
        let (joint, node) = (detail >> 7, detail & 0x7F);
        Some(match code {
            15 => StopReason::DriveFault {
                joint,
                node,
                code: word,
            },
            16 => StopReason::DriveLost { joint, node },
            17 => StopReason::FeedbackLost { joint, node },
            18 => StopReason::DriveDisabled {
                joint,
                node,
                statusword: word,
            },
            19 => StopReason::BusFailure,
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

impl std::fmt::Display for StopReason {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            StopReason::CommandTimeout => write!(f, "no torque command within the hold time"),
            StopReason::NonFiniteCommand { joint } => {
                write!(f, "non-finite torque command for joint {}", joint + 1)
            }
            StopReason::ControllerFault { fault } => match ControllerFault::from_code(*fault) {
                Some(c) => write!(f, "controller fault: {c}"),
                None => write!(f, "controller fault code {fault}"),
            },
            StopReason::NonFiniteState => write!(f, "non-finite joint state"),
            StopReason::JointSpeedLimit { joint } => {
                write!(f, "joint {} exceeded the speed limit", joint + 1)
            }
            StopReason::WorkspaceLimit => write!(f, "end point left the workspace"),
            StopReason::Commanded => write!(f, "protective stop commanded"),
            StopReason::StageFailure => write!(f, "a stage of the control loop failed"),
            StopReason::HardwareEstop => write!(f, "hardware emergency stop open"),
            StopReason::SupervisorLost => write!(f, "supervisor heartbeat lost"),
            StopReason::Terminated => write!(f, "plant process terminated"),
            StopReason::CommandOutOfRange { joint } => write!(
                f,
                "torque command for joint {} beyond the torque limit",
                joint + 1
            ),
            StopReason::CorruptCommand { field } => {
                let name = <TorqueCommand as Sample>::FIELDS
                    .get(*field as usize)
                    .unwrap_or(&"?");
                write!(
                    f,
                    "torque command with a corrupt `{name}` (non-finite or implausible)"
                )
            }
            StopReason::CommandSequence { fault } => {
                write!(f, "torque command out of sequence: {fault}")
            }
            StopReason::DriveFault { joint, node, code } => write!(
                f,
                "drive fault on joint {} (node {node}): error code 0x{code:04X}",
                joint + 1
            ),
            StopReason::DriveLost { joint, node } => write!(
                f,
                "drive of joint {} (node {node}) lost: its heartbeat went silent",
                joint + 1
            ),
            StopReason::FeedbackLost { joint, node } => write!(
                f,
                "feedback of joint {} (node {node}) lost: a run of its position frames did not come",
                joint + 1
            ),
            StopReason::DriveDisabled {
                joint,
                node,
                statusword,
            } => write!(
                f,
                "drive of joint {} (node {node}) left operation enabled: statusword 0x{statusword:04X}",
                joint + 1
            ),
            StopReason::BusFailure => write!(f, "the CAN bus refused a frame"),
        }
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
            | StopReason::DriveFault { .. }
            | StopReason::DriveLost { .. }
            | StopReason::FeedbackLost { .. }
            | StopReason::DriveDisabled { .. }
            | StopReason::BusFailure => None,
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
    /// The fault's wire code in [`TorqueCommand::fault`] (never 0).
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
    pub fn any(self) -> bool {
        self.0 != 0
    }
    /// Whether the limit `bit` shaped the command.
    pub fn has(self, bit: u8) -> bool {
        self.0 & bit != 0
    }
}

/// The safety limits as the controller's shaping and the plant's enforcement use them
/// ([`LimitsConfig`], one field each).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Limits {
    /// The largest motor torque per joint, N·m.
    pub torque_nm: Vec2,
    /// The largest change of the motor torque, N·m/s.
    pub torque_rate_nm_per_s: f64,
    /// Beyond this joint speed the plant stops, rad/s.
    pub joint_speed_rad_s: f64,
    /// The end point's allowed x range, m.
    pub workspace_x_m: [f64; 2],
    /// The end point's allowed y range, m.
    pub workspace_y_m: [f64; 2],
    /// The joint damping of a protective stop, N·m·s/rad.
    pub protective_stop_damping: f64,
    /// How long a missing command may be replaced by the last one, s.
    pub command_hold_time_s: f64,
}

impl Limits {
    /// The limits of a limits file.
    pub fn new(c: &LimitsConfig) -> Limits {
        Limits {
            torque_nm: Vec2::new(c.torque_limit_nm[0], c.torque_limit_nm[1]),
            torque_rate_nm_per_s: c.torque_rate_limit_nm_per_s,
            joint_speed_rad_s: c.joint_speed_limit_rad_s,
            workspace_x_m: c.workspace_x_m,
            workspace_y_m: c.workspace_y_m,
            protective_stop_damping: c.protective_stop_damping_nms_per_rad,
            command_hold_time_s: c.command_hold_time_s,
        }
    }

    /// Clamps to the torque limit and the rate limit against `prev`. Finite for any input: a
    /// non-finite `prev` counts as 0, and a non-finite wish holds `prev` (the plant stops on
    /// a non-finite command before it shapes one; this keeps the function total).
    pub fn shape(&self, desired: &Vec2, prev: &Vec2, dt: f64) -> (Vec2, LimitFlags) {
        let mut flags = 0u8;
        let max_step = self.torque_rate_nm_per_s * dt;
        let prev = prev.map(|p| if p.is_finite() { p } else { 0.0 });
        let mut out = *desired;
        for j in 0..2 {
            if !out[j].is_finite() {
                out[j] = prev[j];
                flags |= LimitFlags::TORQUE_RATE;
            }
            let lo = prev[j] - max_step;
            let hi = prev[j] + max_step;
            if out[j] < lo || out[j] > hi {
                out[j] = out[j].clamp(lo, hi);
                flags |= LimitFlags::TORQUE_RATE;
            }
            let lim = self.torque_nm[j];
            if out[j].abs() > lim {
                out[j] = out[j].clamp(-lim, lim);
                flags |= LimitFlags::TORQUE;
            }
        }
        (out, LimitFlags(flags))
    }

    /// The first state limit violated, if any; `p` is the end point p(θ).
    pub fn check_state(&self, p: &Vec2, theta: &Vec2, theta_dot: &Vec2) -> Option<StopReason> {
        if !(theta
            .iter()
            .chain(theta_dot.iter())
            .chain(p.iter())
            .all(|v| v.is_finite()))
        {
            return Some(StopReason::NonFiniteState);
        }
        for j in 0..2 {
            if theta_dot[j].abs() > self.joint_speed_rad_s {
                return Some(StopReason::JointSpeedLimit { joint: j as u8 });
            }
        }
        let inside = p[0] >= self.workspace_x_m[0]
            && p[0] <= self.workspace_x_m[1]
            && p[1] >= self.workspace_y_m[0]
            && p[1] <= self.workspace_y_m[1];
        if !inside {
            return Some(StopReason::WorkspaceLimit);
        }
        None
    }

    /// Protective-stop torque: joint damping, within the torque limit; zero for a joint whose
    /// speed is not finite (never a non-finite torque).
    pub fn stop_torque(&self, theta_dot: &Vec2) -> Vec2 {
        let speed = theta_dot.map(|w| if w.is_finite() { w } else { 0.0 });
        let tau = -speed * self.protective_stop_damping;
        Vec2::new(
            tau[0].clamp(-self.torque_nm[0], self.torque_nm[0]),
            tau[1].clamp(-self.torque_nm[1], self.torque_nm[1]),
        )
    }
}

/// The deadline policy (ARCHITECTURE.md, libfranka's contract): a missing command is replaced
/// by the last one for at most `hold_ticks`; one more miss expires it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CommandWatchdog {
    hold_ticks: u64,
    missed_in_row: u64,
    last: Vec2,
    /// Ticks without their command since the start (held or expired).
    pub missed_total: u64,
}

/// What the watchdog says about one tick's command.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum WatchdogVerdict {
    /// The command came: apply this torque.
    Fresh(Vec2),
    /// It did not, and the hold time is not over: apply the last torque again.
    Held(Vec2),
    /// It did not, past the hold time: stop.
    Expired,
}

impl CommandWatchdog {
    /// A watchdog that holds for `hold_time_s` at the control period `dt`.
    pub fn new(hold_time_s: f64, dt: f64) -> CommandWatchdog {
        CommandWatchdog {
            hold_ticks: (hold_time_s / dt).round() as u64,
            missed_in_row: 0,
            last: Vec2::zeros(),
            missed_total: 0,
        }
    }

    /// How many ticks in a row a command may be held.
    pub fn hold_ticks(&self) -> u64 {
        self.hold_ticks
    }

    /// The verdict for one tick, given its command if it came.
    pub fn on_tick(&mut self, command: Option<Vec2>) -> WatchdogVerdict {
        match command {
            Some(tau) => {
                self.missed_in_row = 0;
                self.last = tau;
                WatchdogVerdict::Fresh(tau)
            }
            None => {
                self.missed_in_row += 1;
                self.missed_total += 1;
                if self.missed_in_row > self.hold_ticks {
                    WatchdogVerdict::Expired
                } else {
                    WatchdogVerdict::Held(self.last)
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stop_reasons_round_trip_through_their_wire_form() {
        for r in [
            StopReason::CommandTimeout,
            StopReason::NonFiniteCommand { joint: 1 },
            StopReason::ControllerFault { fault: 3 },
            StopReason::NonFiniteState,
            StopReason::JointSpeedLimit { joint: 0 },
            StopReason::WorkspaceLimit,
            StopReason::Commanded,
            StopReason::StageFailure,
            StopReason::HardwareEstop,
            StopReason::SupervisorLost,
            StopReason::Terminated,
            StopReason::DriveFault {
                joint: 1,
                node: 127,
                code: 0x2310,
            },
            StopReason::DriveLost { joint: 0, node: 1 },
            StopReason::FeedbackLost { joint: 1, node: 2 },
            StopReason::DriveDisabled {
                joint: 0,
                node: 3,
                statusword: 0x0250,
            },
            StopReason::BusFailure,
        ] {
            let (c, d, w) = r.encode();
            assert_eq!(StopReason::decode(c, d, w), Some(r));
        }
        assert_eq!(StopReason::decode(0, 0, 0), None);
        assert_eq!(StopReason::decode(200, 0, 0), None);
    }

    #[test]
    fn watchdog_holds_for_the_hold_time_then_expires() {
        let mut w = CommandWatchdog::new(0.020, 0.001);
        assert_eq!(
            w.on_tick(Some(Vec2::new(1.0, 2.0))),
            WatchdogVerdict::Fresh(Vec2::new(1.0, 2.0))
        );
        for _ in 0..20 {
            assert_eq!(w.on_tick(None), WatchdogVerdict::Held(Vec2::new(1.0, 2.0)));
        }
        assert_eq!(w.on_tick(None), WatchdogVerdict::Expired);
    }

    #[test]
    fn the_limit_functions_are_finite_for_any_input() {
        let lim = Limits {
            torque_nm: Vec2::new(10.0, 5.0),
            torque_rate_nm_per_s: 1000.0,
            joint_speed_rad_s: 3.0,
            workspace_x_m: [0.0, 1.0],
            workspace_y_m: [0.0, 1.0],
            protective_stop_damping: 0.5,
            command_hold_time_s: 0.02,
        };
        let bad = [
            f64::NAN,
            f64::INFINITY,
            f64::NEG_INFINITY,
            1e300,
            -1e300,
            0.0,
        ];
        for &a in &bad {
            for &b in &bad {
                let (t, _) = lim.shape(&Vec2::new(a, b), &Vec2::new(b, a), 1e-3);
                assert!(t.iter().all(|v| v.is_finite()), "shape({a}, {b}) = {t:?}");
                assert!(t[0].abs() <= 10.0 && t[1].abs() <= 5.0);
                let s = lim.stop_torque(&Vec2::new(a, b));
                assert!(
                    s.iter().all(|v| v.is_finite()),
                    "stop_torque({a}, {b}) = {s:?}"
                );
                assert!(s[0].abs() <= 10.0 && s[1].abs() <= 5.0);
            }
        }
        // A non-finite wish holds the last torque.
        let (t, f) = lim.shape(&Vec2::new(f64::NAN, 1.0), &Vec2::new(0.4, 1.0), 1e-3);
        assert_eq!(t, Vec2::new(0.4, 1.0));
        assert!(f.has(LimitFlags::TORQUE_RATE));
    }

    #[test]
    fn shaping_clamps_rate_then_magnitude() {
        let lim = Limits {
            torque_nm: Vec2::new(10.0, 5.0),
            torque_rate_nm_per_s: 1000.0,
            joint_speed_rad_s: 3.0,
            workspace_x_m: [0.0, 1.0],
            workspace_y_m: [0.0, 1.0],
            protective_stop_damping: 0.5,
            command_hold_time_s: 0.02,
        };
        let (t, f) = lim.shape(&Vec2::new(3.0, -0.5), &Vec2::zeros(), 1e-3);
        assert_eq!(t, Vec2::new(1.0, -0.5));
        assert!(f.has(LimitFlags::TORQUE_RATE) && !f.has(LimitFlags::TORQUE));
        let (t, f) = lim.shape(&Vec2::new(9.0, 5.6), &Vec2::new(9.5, 5.0), 1e-3);
        assert_eq!(t, Vec2::new(9.0, 5.0));
        assert!(f.has(LimitFlags::TORQUE));
    }
}
