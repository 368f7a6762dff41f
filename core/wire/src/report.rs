//! The figures a session reports, as the supervisor publishes them and the clinic stores and
//! shows them: the session's metrics ([`SessionMetrics`], the paper's measures and the limits
//! reached) and each movement's outcome measures ([`MovementMeasures`]). Plain data; the
//! control core computes them (`rehab_common::metrics`, `rehab_common::outcomes`).

use serde::Serialize;

use crate::codes::StopReason;

/// One quantity's SAE, raw sum and mean.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, schemars::JsonSchema)]
pub struct AbsReport {
    /// ∫|x|dt.
    pub sae: f64,
    /// Σ|x_k|.
    pub raw_sum: f64,
    /// Σ|x_k| / N.
    pub mean_abs: f64,
}

/// The metrics of one session, as printed and published.
#[derive(Debug, Clone, PartialEq, Serialize, schemars::JsonSchema)]
pub struct SessionMetrics {
    /// Ticks the metrics cover.
    pub ticks: u64,
    /// Δt, s.
    pub control_period_s: f64,
    /// |τ|, both joints summed, N·m.
    pub control_torque: AbsReport,
    /// |τ| per joint, N·m.
    pub control_torque_joint: [AbsReport; 2],
    /// |τ_h − τ̂_h|, both joints summed, N·m (where the true τ_h is known).
    pub contact_torque_error: AbsReport,
    /// |τ_h − τ̂_h| per joint, N·m.
    pub contact_torque_error_joint: [AbsReport; 2],
    /// ‖p(θ_d) − p(θ)‖ (the paper's end-point tracking error).
    pub endpoint_error_desired: AbsReport,
    /// ‖p(θ_r) − p(θ)‖ (against the exercise itself).
    pub endpoint_error_reference: AbsReport,
    /// ∫|τᵀθ̇|dt, J.
    pub mechanical_work_j: f64,
    /// ∫‖τ‖²dt, N²·m²·s.
    pub torque_squared_integral: f64,
    /// The largest |τ| per joint, N·m.
    pub peak_torque_nm: [f64; 2],
    /// The largest |τ_i| per joint (the impedance term), N·m.
    pub peak_impedance_torque_nm: [f64; 2],
    /// Ticks whose command the controller's limits shaped.
    pub controller_limited_ticks: u64,
    /// Ticks whose command the plant's limits clamped again.
    pub plant_limited_ticks: u64,
    /// Ticks on which the plant applied a held (late) command.
    pub held_command_ticks: u64,
    /// The impedance's damping (D̂, or HIPC's D_i) per joint: [min, max] over the session.
    pub d_hat_range: [[f64; 2]; 2],
    /// The impedance's stiffness (K̂, or HIPC's K_i) per joint: [min, max] over the session.
    pub k_hat_range: [[f64; 2]; 2],
    /// Ticks with a non-finite value in any sample (left out of the sums).
    pub non_finite_ticks: u64,
    /// First protective stop: tick and reason.
    pub protective_stop: Option<(u64, StopReason)>,
}

impl SessionMetrics {
    /// Whether any limit was reached, in words.
    pub fn limits_line(&self) -> String {
        let stop = match self.protective_stop {
            Some((tick, reason)) => format!("PROTECTIVE STOP at tick {tick}: {reason}"),
            None => "no protective stop".into(),
        };
        format!(
            "limits reached: {} (controller shaped {} ticks, plant clamped {}, held {}); {stop}; non-finite ticks {}",
            if self.any_limit_reached() { "YES" } else { "none" },
            self.controller_limited_ticks,
            self.plant_limited_ticks,
            self.held_command_ticks,
            self.non_finite_ticks
        )
    }

    /// Whether either side's limits shaped a command or the plant stopped.
    pub fn any_limit_reached(&self) -> bool {
        self.controller_limited_ticks > 0
            || self.plant_limited_ticks > 0
            || self.protective_stop.is_some()
    }
}

/// The measures of one movement (or of a whole session where no lap completed).
#[derive(Debug, Clone, PartialEq, Serialize, schemars::JsonSchema)]
pub struct MovementMeasures {
    /// The movement's number, from 0.
    pub index: u32,
    /// The tick the movement began.
    pub start_tick: u64,
    /// Its duration, s.
    pub movement_time_s: f64,
    /// Mean end-point speed, m/s.
    pub mean_speed_m_per_s: f64,
    /// Peak end-point speed, m/s.
    pub peak_speed_m_per_s: f64,
    /// Speed peaks (`rehab_common::outcomes`): 1 for a smooth movement.
    pub speed_peaks: u32,
    /// SPARC: closer to 0 is smoother.
    pub sparc: f64,
    /// LDLJ: larger is smoother.
    pub ldlj: f64,
    /// The length of the end point's path, m.
    pub path_length_m: f64,
    /// The length of the exercise's path over the same time, m.
    pub reference_path_length_m: f64,
    /// Path length over the reference's (1: as long as the exercise).
    pub path_length_ratio: f64,
    /// Mean distance |p − p_r|, m.
    pub tracking_error_mean_m: f64,
    /// RMS distance |p − p_r|, m.
    pub tracking_error_rms_m: f64,
    /// max − min θ per joint, rad.
    pub range_of_motion_rad: [f64; 2],
    /// Area of the convex hull of the end point's path, m².
    pub workspace_area_m2: f64,
    /// The robot's positive work Σ max(τ·θ̇, 0)·Δt, J.
    pub robot_positive_work_j: f64,
    /// The patient's positive work Σ max(τ_h·θ̇, 0)·Δt, J.
    pub patient_positive_work_j: f64,
    /// The robot's share of the two, in [0, 1] (0 when neither did work).
    pub robot_work_share: f64,
    /// The work the robot's torque took out of the motion, Σ max(−τ·θ̇, 0)·Δt, J (braking).
    pub robot_braking_work_j: f64,
}
