//! Session metrics (ERRATA, "Results"): SAE as ∫|x|dt = Σ|x_k|·Δt, with the raw sum and the
//! mean absolute value beside it, for the control torque, the contact-torque estimation error
//! τ_h − τ̂_h and the end-point tracking error ‖p(θ_d) − p(θ)‖ (how well the arm follows the
//! admittance's desired trajectory, as the paper's figs. 5–6); the error against the exercise
//! reference θ_r separately; mechanical work ∫|τᵀθ̇|dt and ∫‖τ‖²dt; peak torques; whether any
//! limit was reached. Two-joint quantities sum the joints' absolute values. A reduction is
//! always (baseline − proposed)/baseline.
//!
//! The accumulator is a pure stage fed one [`TickRecord`] per tick, so the in-process
//! simulation and the process group's supervisor compute the same numbers the same way.

use serde::Serialize;

use crate::robot::{RobotModel, Vec2};
use crate::safety::StopReason;
use rehab_wire::samples::{v, TickRecord};
// The figures a session reports are wire types (the clinic reads them); computed here.
pub use rehab_wire::report::{AbsReport, SessionMetrics};

/// Σ|x|, its count and Δt: SAE, raw sum and mean from one accumulator.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct AbsIntegral {
    /// Σ|x_k|.
    pub sum: f64,
    /// N, the samples added.
    pub n: u64,
}

impl AbsIntegral {
    /// Adds one sample's absolute value.
    pub fn add(&mut self, abs_value: f64) {
        self.sum += abs_value;
        self.n += 1;
    }
    /// SAE ∫|x|dt = Σ|x_k|·Δt.
    pub fn sae(&self, dt: f64) -> f64 {
        self.sum * dt
    }
    /// Σ|x_k| / N (0 with no samples).
    pub fn mean(&self) -> f64 {
        if self.n == 0 {
            0.0
        } else {
            self.sum / self.n as f64
        }
    }
    fn report(&self, dt: f64) -> AbsReport {
        AbsReport {
            sae: self.sae(dt),
            raw_sum: self.sum,
            mean_abs: self.mean(),
        }
    }
}

/// The metrics' pure stage: one [`TickRecord`] a tick in, [`SessionMetrics`] out.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MetricsAccumulator {
    pub(crate) model: RobotModel,
    pub(crate) dt: f64,
    pub(crate) ticks: u64,
    pub(crate) control_torque: AbsIntegral,
    pub(crate) control_torque_joint: [AbsIntegral; 2],
    pub(crate) contact_error: AbsIntegral,
    pub(crate) contact_error_joint: [AbsIntegral; 2],
    pub(crate) endpoint_desired: AbsIntegral,
    pub(crate) endpoint_reference: AbsIntegral,
    pub(crate) work: f64,
    pub(crate) torque_squared: f64,
    pub(crate) peak_torque: Vec2,
    pub(crate) peak_impedance_torque: Vec2,
    pub(crate) controller_limited_ticks: u64,
    pub(crate) plant_limited_ticks: u64,
    pub(crate) held_ticks: u64,
    pub(crate) d_hat_range: [[f64; 2]; 2],
    pub(crate) k_hat_range: [[f64; 2]; 2],
    pub(crate) non_finite_ticks: u64,
    pub(crate) protective_stop: Option<(u64, StopReason)>,
    /// p(θ_d) of the last tick added (NaN after a non-finite tick).
    pub(crate) endpoint_desired_last: Vec2,
}

/// The paper's Table 2 (and its case I text): the pattern to reproduce, not values to match —
/// its robot's parameters are unpublished and its contact-torque error is in the wrong units.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PaperRow {
    /// The patient's torque amplitude of the case, N·m.
    pub amplitude_nm: f64,
    /// HAIPC's [control torque, contact-torque error, end-point error] SAE.
    pub haipc: [f64; 3],
    /// HIPC's, in the same order.
    pub hipc: [f64; 3],
}

/// [control-torque SAE, contact-torque error SAE, end-point error SAE] per case.
pub const PAPER_TABLE2: [PaperRow; 2] = [
    PaperRow {
        amplitude_nm: 5.0,
        haipc: [8.563, 82.16, 0.300],
        hipc: [14.025, 95.55, 0.241],
    },
    PaperRow {
        amplitude_nm: 3.0,
        haipc: [6.274, 58.702, 0.206],
        hipc: [10.633, 63.480, 0.150],
    },
];

/// The paper's row for a patient amplitude, if it reported one.
pub fn paper_row(amplitude_nm: f64) -> Option<PaperRow> {
    PAPER_TABLE2
        .iter()
        .copied()
        .find(|r| (r.amplitude_nm - amplitude_nm).abs() < 1e-9)
}

/// (baseline − proposed)/baseline.
pub fn reduction(baseline: f64, proposed: f64) -> f64 {
    (baseline - proposed) / baseline
}

fn finite(x: &[f64; 2]) -> bool {
    x[0].is_finite() & x[1].is_finite()
}

impl MetricsAccumulator {
    /// A fresh accumulator for the model (p(θ) of the errors) at the period `dt`.
    pub fn new(model: RobotModel, dt: f64) -> MetricsAccumulator {
        MetricsAccumulator {
            model,
            dt,
            ticks: 0,
            control_torque: AbsIntegral::default(),
            control_torque_joint: [AbsIntegral::default(); 2],
            contact_error: AbsIntegral::default(),
            contact_error_joint: [AbsIntegral::default(); 2],
            endpoint_desired: AbsIntegral::default(),
            endpoint_reference: AbsIntegral::default(),
            work: 0.0,
            torque_squared: 0.0,
            peak_torque: Vec2::zeros(),
            peak_impedance_torque: Vec2::zeros(),
            controller_limited_ticks: 0,
            plant_limited_ticks: 0,
            held_ticks: 0,
            d_hat_range: [[f64::INFINITY, f64::NEG_INFINITY]; 2],
            k_hat_range: [[f64::INFINITY, f64::NEG_INFINITY]; 2],
            non_finite_ticks: 0,
            protective_stop: None,
            endpoint_desired_last: Vec2::repeat(f64::NAN),
        }
    }

    /// p(θ_d), the admittance's desired end point, of the last tick added (NaN if that tick
    /// was not finite): computed once for the metrics, read by whoever else needs it (the
    /// tuning's fitness) instead of a second forward kinematics.
    pub fn endpoint_desired(&self) -> Vec2 {
        self.endpoint_desired_last
    }

    /// Adds one tick.
    pub fn step(&mut self, r: &TickRecord) {
        let (js, est, cmd) = (&r.joint_state, &r.estimate, &r.command);
        self.ticks += 1;
        // By reference and without a branch per value: every tick of every study passes here.
        let all_finite = [
            &js.theta,
            &js.theta_dot,
            &js.endpoint,
            &cmd.endpoint_r,
            &est.tau_h_hat,
            &est.theta_hat_dot,
            &cmd.tau,
            &cmd.theta_d,
            &cmd.d_hat,
            &cmd.k_hat,
        ]
        .iter()
        .fold(true, |all, x| all & finite(x));
        if !all_finite {
            self.non_finite_ticks += 1;
            self.endpoint_desired_last = Vec2::repeat(f64::NAN);
            return;
        }
        let tau = v(cmd.tau);
        self.control_torque.add(tau[0].abs() + tau[1].abs());
        let err = v(js.tau_h_true) - v(est.tau_h_hat);
        self.contact_error.add(err[0].abs() + err[1].abs());
        for j in 0..2 {
            self.control_torque_joint[j].add(tau[j].abs());
            self.contact_error_joint[j].add(err[j].abs());
            self.peak_torque[j] = self.peak_torque[j].max(tau[j].abs());
            self.peak_impedance_torque[j] = self.peak_impedance_torque[j].max(cmd.tau_i[j].abs());
            let d = &mut self.d_hat_range[j];
            *d = [d[0].min(cmd.d_hat[j]), d[1].max(cmd.d_hat[j])];
            let k = &mut self.k_hat_range[j];
            *k = [k[0].min(cmd.k_hat[j]), k[1].max(cmd.k_hat[j])];
        }
        let p = v(js.endpoint);
        self.endpoint_desired_last = self.model.forward(&v(cmd.theta_d));
        self.endpoint_desired
            .add((self.endpoint_desired_last - p).norm());
        self.endpoint_reference.add((v(cmd.endpoint_r) - p).norm());
        self.work += tau.dot(&v(js.theta_dot)).abs() * self.dt;
        self.torque_squared += tau.norm_squared() * self.dt;
        self.controller_limited_ticks += (cmd.limit_flags != 0) as u64;
        self.plant_limited_ticks += (js.limit_flags != 0) as u64;
        self.held_ticks += js.held_command as u64;
        if self.protective_stop.is_none() {
            if let Some(reason) = js.stop_reason() {
                self.protective_stop = Some((js.tick, reason));
            }
        }
    }

    /// The metrics so far.
    pub fn summary(&self) -> SessionMetrics {
        let dt = self.dt;
        let range =
            |r: [[f64; 2]; 2]| r.map(|[lo, hi]| if lo <= hi { [lo, hi] } else { [0.0, 0.0] });
        SessionMetrics {
            ticks: self.ticks,
            control_period_s: dt,
            control_torque: self.control_torque.report(dt),
            control_torque_joint: self.control_torque_joint.map(|a| a.report(dt)),
            contact_torque_error: self.contact_error.report(dt),
            contact_torque_error_joint: self.contact_error_joint.map(|a| a.report(dt)),
            endpoint_error_desired: self.endpoint_desired.report(dt),
            endpoint_error_reference: self.endpoint_reference.report(dt),
            mechanical_work_j: self.work,
            torque_squared_integral: self.torque_squared,
            peak_torque_nm: [self.peak_torque[0], self.peak_torque[1]],
            peak_impedance_torque_nm: [
                self.peak_impedance_torque[0],
                self.peak_impedance_torque[1],
            ],
            controller_limited_ticks: self.controller_limited_ticks,
            plant_limited_ticks: self.plant_limited_ticks,
            held_command_ticks: self.held_ticks,
            d_hat_range: range(self.d_hat_range),
            k_hat_range: range(self.k_hat_range),
            non_finite_ticks: self.non_finite_ticks,
            protective_stop: self.protective_stop,
        }
    }
}
