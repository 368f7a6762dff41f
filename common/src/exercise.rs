//! The exercise: an end-point ellipse mapped to the joint reference θ_r, θ̇_r, θ̈_r.
//!
//! `x = xc + a cos(2πt/T + φ0)`, `y = yc + b sin(2πt/T + φ0)` (PARAMETERS.md). θ_r is the
//! inverse kinematics of the point (ERRATA's branch cosθ2 ≥ 0); θ̇_r = J⁻¹ṗ and
//! θ̈_r = J⁻¹(p̈ − J̇θ̇_r), exact. A path that leaves the reachable annulus or comes within the
//! configured margin of the singularity θ2 = ±90° is rejected when the config is loaded.

use std::sync::Arc;

use crate::robot::{inverse2, sin_cos, RobotModel, Trig, Vec2};
use serde::{Deserialize, Serialize};

/// The exercise path: an ellipse the hand follows (a posture when both semi-axes are zero).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExerciseConfig {
    /// The ellipse's centre in the robot's base frame, m.
    pub centre_m: [f64; 2],
    /// Semi-axes a (along x) and b (along y); zero holds a posture.
    pub semi_axes_m: [f64; 2],
    /// One lap, s.
    pub period_s: f64,
    /// Where on the ellipse the session starts, rad (0: +x of the centre).
    pub start_phase_rad: f64,
    /// The path must keep |θ2| ≤ 90° − margin (θ2 = ±90° is singular).
    pub singularity_margin_deg: f64,
}

/// Joint reference at one instant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JointReference {
    /// The exercise's end point p(t) (= p(θ_r)).
    pub endpoint: Vec2,
    /// The reference joint angles θ_r = IK(p(t)), rad.
    pub theta_r: Vec2,
    /// Their velocity θ̇_r, rad/s.
    pub theta_r_dot: Vec2,
    /// Their acceleration θ̈_r, rad/s².
    pub theta_r_ddot: Vec2,
}

/// A path the arm cannot follow, found before the session starts.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ExerciseError {
    /// A point out of the arm's reach.
    #[error("at t = {t:.3} s the path point ({x:.4}, {y:.4}) m is unreachable: {reason}")]
    Unreachable {
        /// When on the path, s.
        t: f64,
        /// The point's x, m.
        x: f64,
        /// The point's y, m.
        y: f64,
        /// Why inverse kinematics failed.
        reason: String,
    },
    /// A point the arm reaches only too near its singularity (θ2 = ±90°).
    #[error("at t = {t:.3} s the path point ({x:.4}, {y:.4}) m needs θ2 = {theta2_deg:.1}°, within {margin_deg}° of the singularity at ±90°")]
    NearSingularity {
        /// When on the path, s.
        t: f64,
        /// The point's x, m.
        x: f64,
        /// The point's y, m.
        y: f64,
        /// The elbow angle it needs, degrees.
        theta2_deg: f64,
        /// The margin the config asks for, degrees.
        margin_deg: f64,
    },
}

/// The joint reference of an end-point motion (p, ṗ, p̈) at the posture `theta_r` = IK(p) whose
/// sines and cosines are `trig`: θ̇_r = J⁻¹ṗ, θ̈_r = J⁻¹(p̈ − J̇θ̇_r), exact.
pub fn joint_motion(
    model: &RobotModel,
    p: Vec2,
    theta_r: Vec2,
    trig: &Trig,
    p_dot: &Vec2,
    p_ddot: &Vec2,
) -> JointReference {
    let j_inv = inverse2(&model.jacobian_trig(trig));
    let theta_r_dot = j_inv * p_dot;
    let j_dot = model.jacobian_dot_trig(trig, &theta_r_dot);
    let theta_r_ddot = j_inv * (p_ddot - j_dot * theta_r_dot);
    JointReference {
        endpoint: p,
        theta_r,
        theta_r_dot,
        theta_r_ddot,
    }
}

/// The exercise path (an ellipse) and its joint reference, from the config and the arm.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Exercise {
    model: RobotModel,
    centre: Vec2,
    a: f64,
    b: f64,
    omega: f64,
    phase0: f64,
    margin_deg: f64,
}

impl Exercise {
    /// The exercise of a config, on this arm.
    pub fn new(c: &ExerciseConfig, model: &RobotModel) -> Exercise {
        Exercise {
            model: *model,
            centre: Vec2::new(c.centre_m[0], c.centre_m[1]),
            a: c.semi_axes_m[0],
            b: c.semi_axes_m[1],
            omega: 2.0 * std::f64::consts::PI / c.period_s,
            phase0: c.start_phase_rad,
            margin_deg: c.singularity_margin_deg,
        }
    }

    /// One lap (one movement), s.
    pub fn lap_s(&self) -> f64 {
        std::f64::consts::TAU / self.omega
    }

    /// End point on the ellipse at time t.
    pub fn point(&self, t: f64) -> Vec2 {
        let (s, c) = sin_cos(self.omega * t + self.phase0);
        self.centre + Vec2::new(self.a * c, self.b * s)
    }

    /// The joint reference at time t; the path must have passed [`Exercise::check_path`].
    /// A point that still fails inverse kinematics (it cannot after the check) holds the
    /// centre's posture rather than producing NaN.
    pub fn reference(&self, t: f64) -> JointReference {
        let (s, c) = sin_cos(self.omega * t + self.phase0);
        let p = self.centre + Vec2::new(self.a * c, self.b * s);
        let p_dot = Vec2::new(-self.a * s, self.b * c) * self.omega;
        let p_ddot = Vec2::new(-self.a * c, -self.b * s) * (self.omega * self.omega);
        let (theta_r, trig) = match self.model.inverse_trig(&p) {
            Ok(solution) => solution,
            Err(_) => {
                let theta = self
                    .model
                    .inverse(&self.centre)
                    .unwrap_or_else(|_| Vec2::zeros());
                (theta, Trig::new(&theta))
            }
        };
        joint_motion(&self.model, p, theta_r, &trig, &p_dot, &p_ddot)
    }

    /// Samples the path (one period, or the session if shorter) and rejects it if any point
    /// is unreachable or too close to the singularity, naming the point and the time.
    pub fn check_path(&self, duration_s: f64) -> Result<(), ExerciseError> {
        let period = 2.0 * std::f64::consts::PI / self.omega;
        let span = duration_s.min(period);
        let samples = 4000usize;
        let limit_deg = 90.0 - self.margin_deg;
        for i in 0..=samples {
            let t = span * i as f64 / samples as f64;
            let p = self.point(t);
            match self.model.inverse(&p) {
                Err(e) => {
                    return Err(ExerciseError::Unreachable {
                        t,
                        x: p[0],
                        y: p[1],
                        reason: e.to_string(),
                    })
                }
                Ok(theta) => {
                    let theta2_deg = theta[1].to_degrees();
                    if theta2_deg.abs() > limit_deg {
                        return Err(ExerciseError::NearSingularity {
                            t,
                            x: p[0],
                            y: p[1],
                            theta2_deg,
                            margin_deg: self.margin_deg,
                        });
                    }
                }
            }
        }
        Ok(())
    }
}

/// The exercise planned per control tick. When the period is a whole number of ticks (the
/// default: 10 s at 1 ms) one period of references is computed once, before the session,
/// and every tick reads its entry — the path is the same each lap, so the IK, Jacobian and
/// trigonometry are not repeated per tick. Otherwise each tick computes its reference.
/// Cloning shares the table.
#[derive(Debug, Clone)]
pub struct ExercisePlan {
    exercise: Exercise,
    dt: f64,
    lap: Arc<[JointReference]>,
}

/// Longest lap kept as a table (ticks): 10 min at 1 kHz, 64 B each.
pub const MAX_PLANNED_LAP_TICKS: f64 = 600_000.0;

impl ExercisePlan {
    /// The plan of an exercise at the period `dt` (a lap's table when a lap is a whole number of
    /// ticks, at most [`MAX_PLANNED_LAP_TICKS`]).
    pub fn new(exercise: Exercise, dt: f64) -> ExercisePlan {
        let ticks_per_lap = 2.0 * std::f64::consts::PI / exercise.omega / dt;
        let n = ticks_per_lap.round();
        let lap: Arc<[JointReference]> = if (ticks_per_lap - n).abs() < 1e-9 * n.max(1.0)
            && (1.0..=MAX_PLANNED_LAP_TICKS).contains(&n)
        {
            (0..n as u64)
                .map(|k| exercise.reference(k as f64 * dt))
                .collect()
        } else {
            Arc::from(Vec::new())
        };
        ExercisePlan { exercise, dt, lap }
    }

    /// The exercise planned.
    pub fn exercise(&self) -> &Exercise {
        &self.exercise
    }

    /// Whether `other` answers [`ExercisePlan::at`] from the same planned lap as this one
    /// (then the two give the same reference at every tick).
    pub(crate) fn shares_lap_with(&self, other: &ExercisePlan) -> bool {
        !self.lap.is_empty() && Arc::ptr_eq(&self.lap, &other.lap)
    }

    /// Ticks in one lap (rounded when a lap is not a whole number of ticks).
    pub fn lap_ticks(&self) -> u64 {
        if self.lap.is_empty() {
            (self.exercise.lap_s() / self.dt).round().max(1.0) as u64
        } else {
            self.lap.len() as u64
        }
    }

    /// The reference of tick k (t_k = k·Δt).
    pub fn at(&self, tick: u64) -> JointReference {
        if self.lap.is_empty() {
            self.exercise.reference(tick as f64 * self.dt)
        } else {
            self.lap[(tick % self.lap.len() as u64) as usize]
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn model() -> RobotModel {
        RobotModel {
            l1: 0.30,
            l2: 0.25,
            i1: 0.05,
            m2: 0.8,
            i2: 0.02,
            me: 0.3,
        }
    }

    fn default_exercise() -> ExerciseConfig {
        ExerciseConfig {
            centre_m: [0.25, 0.30],
            semi_axes_m: [0.10, 0.06],
            period_s: 10.0,
            start_phase_rad: 0.0,
            singularity_margin_deg: 15.0,
        }
    }

    #[test]
    fn reference_derivatives_match_finite_differences() {
        let ex = Exercise::new(&default_exercise(), &model());
        let h = 1e-5;
        for i in 0..50 {
            let t = 0.2 * i as f64;
            let r = ex.reference(t);
            let (rp, rm) = (ex.reference(t + h), ex.reference(t - h));
            let fd_v = (rp.theta_r - rm.theta_r) / (2.0 * h);
            let fd_a = (rp.theta_r_dot - rm.theta_r_dot) / (2.0 * h);
            assert!((fd_v - r.theta_r_dot).abs().max() < 1e-7, "t={t}");
            assert!((fd_a - r.theta_r_ddot).abs().max() < 1e-6, "t={t}");
            // And it is the ellipse.
            assert!((model().forward(&r.theta_r) - ex.point(t)).norm() < 1e-12);
        }
    }

    #[test]
    fn the_plan_repeats_the_lap_and_agrees_with_direct_evaluation() {
        let ex = Exercise::new(&default_exercise(), &model());
        let plan = ExercisePlan::new(ex, 1e-3);
        for k in [0u64, 1, 2500, 9999, 10_000, 17_321, 29_999] {
            let direct = ex.reference(k as f64 * 1e-3);
            let planned = plan.at(k);
            assert!(
                (direct.theta_r - planned.theta_r).abs().max() < 1e-12,
                "tick {k}"
            );
            assert!(
                (direct.theta_r_ddot - planned.theta_r_ddot).abs().max() < 1e-9,
                "tick {k}"
            );
        }
        // A period that is not a whole number of ticks falls back to direct evaluation.
        let mut c = default_exercise();
        c.period_s = 10.0005;
        let ex = Exercise::new(&c, &model());
        let plan = ExercisePlan::new(ex, 1e-3);
        assert_eq!(plan.at(12_345), ex.reference(12.345));
    }

    #[test]
    fn default_path_stays_far_from_the_singularity() {
        let ex = Exercise::new(&default_exercise(), &model());
        ex.check_path(30.0).unwrap();
        let max_theta2 = (0..1000)
            .map(|i| ex.reference(i as f64 * 0.01).theta_r[1].abs().to_degrees())
            .fold(0.0, f64::max);
        assert!(
            max_theta2 < 28.0 && max_theta2 > 20.0,
            "max |θ2| = {max_theta2}°"
        );
    }

    #[test]
    fn unreachable_and_near_singular_paths_are_rejected_with_point_and_time() {
        let mut c = default_exercise();
        c.semi_axes_m = [0.40, 0.06];
        let err = Exercise::new(&c, &model()).check_path(30.0).unwrap_err();
        assert!(matches!(err, ExerciseError::Unreachable { .. }), "{err}");
        assert!(err.to_string().contains("at t = "));

        let mut c = default_exercise();
        c.centre_m = [0.0, 0.535]; // r from 0.530 to 0.540 m: θ2 from −59° to −68° ...
        c.semi_axes_m = [0.005, 0.005];
        c.singularity_margin_deg = 30.0; // ... partly beyond 60°.
        let err = Exercise::new(&c, &model()).check_path(30.0).unwrap_err();
        assert!(
            matches!(err, ExerciseError::NearSingularity { .. }),
            "{err}"
        );
    }
}
