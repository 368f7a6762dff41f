//! The samples that travel between the stages of one control tick (ARCHITECTURE.md,
//! "One control tick"). Fixed layout (`#[repr(C)]`, arrays and integers only) so that the same
//! structs cross iceoryx2 shared memory unchanged; every sample carries its tick and a
//! monotonic timestamp (0 in the in-process simulation, which has no clock).

use crate::robot::Vec2;
use crate::safety::{LimitFlags, StopReason};

pub fn v(a: [f64; 2]) -> Vec2 {
    Vec2::new(a[0], a[1])
}

pub fn a(v: &Vec2) -> [f64; 2] {
    [v[0], v[1]]
}

/// Plant mode as carried on the wire.
pub const PLANT_RUNNING: u8 = 0;
pub const PLANT_PROTECTIVE_STOP: u8 = 1;

/// Step 1: the plant's reading at tick k.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct JointState {
    pub tick: u64,
    pub timestamp_ns: u64,
    /// Measured joint angles θ_k (encoders).
    pub theta: [f64; 2],
    /// Joint velocity as the driver knows it (simulation: exact; for the record only —
    /// the controllers use the ESO's θ̂̇).
    pub theta_dot: [f64; 2],
    /// Torque applied over [t_{k−1}, t_k], after the plant's limits.
    pub tau_applied_prev: [f64; 2],
    /// End point p(θ_k), m (the plant computes it for its workspace check).
    pub endpoint: [f64; 2],
    /// The patient's true torque at t_k where the driver knows it (simulation), else 0.
    pub tau_h_true: [f64; 2],
    /// 1 when `tau_h_true` is meaningful.
    pub truth_valid: u8,
    /// [`PLANT_RUNNING`] or [`PLANT_PROTECTIVE_STOP`].
    pub plant_mode: u8,
    pub stop_code: u8,
    pub stop_detail: u8,
    /// Limits the plant applied to the previous command.
    pub limit_flags: u8,
    /// 1 when the previous tick's torque was a held (late) command.
    pub held_command: u8,
    pub _reserved: [u8; 2],
}

impl JointState {
    pub fn stop_reason(&self) -> Option<StopReason> {
        if self.plant_mode == PLANT_PROTECTIVE_STOP {
            StopReason::decode(self.stop_code, self.stop_detail)
        } else {
            None
        }
    }
}

/// Step 2: the estimator's output at tick k (the measured angle travels along).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Estimate {
    pub tick: u64,
    pub timestamp_ns: u64,
    pub theta: [f64; 2],
    pub theta_hat: [f64; 2],
    pub theta_hat_dot: [f64; 2],
    pub disturbance_accel: [f64; 2],
    pub tau_h_hat: [f64; 2],
}

/// Step 3: the controller's command for tick k, plus for the record what it computed.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct TorqueCommand {
    pub tick: u64,
    pub timestamp_ns: u64,
    /// Motor torque to apply over [t_k, t_{k+1}], already shaped by the limits.
    pub tau: [f64; 2],
    pub theta_r: [f64; 2],
    /// The exercise's end point p(θ_r), m.
    pub endpoint_r: [f64; 2],
    pub theta_d: [f64; 2],
    pub theta_d_dot: [f64; 2],
    pub tau_pd: [f64; 2],
    pub tau_i: [f64; 2],
    pub d_hat: [f64; 2],
    pub k_hat: [f64; 2],
    /// [`LimitFlags`] bits the controller's shaping applied.
    pub limit_flags: u8,
    /// 0, or a [`crate::safety::ControllerFault`] code: the plant must stop.
    pub fault: u8,
    pub _reserved: [u8; 6],
}

impl TorqueCommand {
    pub fn limits(&self) -> LimitFlags {
        LimitFlags(self.limit_flags)
    }
}

/// Everything one tick produced, as the supervisor and the in-process simulation record it.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct TickRecord {
    pub joint_state: JointState,
    pub estimate: Estimate,
    pub command: TorqueCommand,
}
