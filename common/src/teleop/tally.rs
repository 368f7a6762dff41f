//! Remote guidance over a session, counted from the controller's commands as recorded (the
//! `teleop` section of `summary.json`): how long the operator guided, how often the stream
//! held, the lease was lost and the reference handed back, and which bounds shaped it.

use rehab_wire::samples::TorqueCommand;
use serde::Serialize;

use super::stage::{flags, TeleopState};
use super::workspace::ServoStatus;

/// The counts (ticks, or entries into a state).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, schemars::JsonSchema)]
pub struct TeleopTally {
    /// Ticks a lease was held or its end was being handled (every state but idle).
    pub leased_ticks: u64,
    /// Ticks the operator's reference replaced or offset the exercise's.
    pub guided_ticks: u64,
    /// Entries into holding: the stream went stale or ended.
    pub holds: u64,
    /// Entries into lost: the lease expired, was revoked or the session stopped.
    pub losses: u64,
    /// Hand-backs begun.
    pub hand_backs: u64,
    /// Ticks a velocity or a target was capped (v_max, the workspace).
    pub clamped_ticks: u64,
    /// Ticks the safety filter braked at the workspace's edge.
    pub braked_ticks: u64,
    /// Ticks the singularity scaling slowed the motion.
    pub singularity_scaled_ticks: u64,
    /// Ticks a command's ignored components (z, angular) were dropped.
    pub ignored_component_ticks: u64,
    /// Ticks MoveIt Servo's status was a halt (for the singularity, or at a bound).
    pub halted_ticks: u64,
    #[serde(skip)]
    last_state: u8,
}

impl TeleopTally {
    /// Counts one tick's command.
    pub fn step(&mut self, c: &TorqueCommand) {
        let state = TeleopState::from_code(c.teleop_state).unwrap_or_default();
        let entered = |s: TeleopState| (c.teleop_state != self.last_state && state == s) as u64;
        self.holds += entered(TeleopState::Holding);
        self.losses += entered(TeleopState::Lost);
        self.hand_backs += entered(TeleopState::HandingBack);
        self.last_state = c.teleop_state;
        self.leased_ticks += (state != TeleopState::Idle) as u64;
        self.guided_ticks += matches!(
            state,
            TeleopState::Active
                | TeleopState::Holding
                | TeleopState::Lost
                | TeleopState::HandingBack
        ) as u64;
        let f = c.teleop_flags;
        self.clamped_ticks += (f
            & (flags::VELOCITY_CLAMPED | flags::TARGET_CLAMPED | flags::OFFSET_CLAMPED)
            != 0) as u64;
        self.braked_ticks += (f & flags::BRAKED != 0) as u64;
        self.singularity_scaled_ticks += (f & flags::SINGULARITY_SCALED != 0) as u64;
        self.ignored_component_ticks += (f & flags::IGNORED_COMPONENTS != 0) as u64;
        self.halted_ticks += matches!(
            ServoStatus::from_code(c.teleop_status),
            Some(ServoStatus::HaltForSingularity | ServoStatus::JointBound)
        ) as u64;
    }
}
