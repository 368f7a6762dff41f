//! The reference shaper (TELEOP.md T1, §5.2): a remote command becomes an end-point motion
//! with bounded velocity, acceleration and jerk that never leaves its region.
//!
//! Each tick, with the goal a velocity (a jog) or a point (a target, approached on its
//! braking curve v = √(2·0.9·a_max·d)):
//!
//! 1. the desired velocity, capped at v_max and scaled by the singularity scaling;
//! 2. the acceleration toward it, capped at a_max and at √(2 j_max |Δv|) (no overshoot),
//!    changed by at most j_max·Δt from the last (the jerk bound);
//! 3. v ← v + aΔt (capped at v_max: a projection onto a ball, so |a| stays ≤ a_max),
//!    p ← p + vΔt;
//! 4. the **safety filter**: if the straight stopping path from the new state (length
//!    |v|²/2a_max) leaves the region, the step is replaced by braking at a_max along the
//!    current velocity. The last state's stopping path lay inside, and braking follows it and
//!    only shortens it, so the point never leaves the region and |a| ≤ a_max always.

use crate::exercise::JointReference;
use crate::robot::{RobotModel, Trig, Vec2};

use super::workspace::Region;

/// The shaper's bounds.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MotionLimits {
    /// Top speed, m/s.
    pub v_max: f64,
    /// Top acceleration, m/s².
    pub a_max: f64,
    /// Top jerk, m/s³.
    pub j_max: f64,
}

/// A point's position, velocity and acceleration.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Kinematic {
    /// Position, m.
    pub p: Vec2,
    /// Velocity, m/s.
    pub v: Vec2,
    /// Acceleration, m/s².
    pub a: Vec2,
}

/// The Cartesian motion of a joint reference: ṗ = Jθ̇, p̈ = Jθ̈ + J̇θ̇.
pub fn cartesian(model: &RobotModel, r: &JointReference) -> Kinematic {
    let trig = Trig::new(&r.theta_r);
    let j = model.jacobian_trig(&trig);
    let j_dot = model.jacobian_dot_trig(&trig, &r.theta_r_dot);
    Kinematic {
        p: r.endpoint,
        v: j * r.theta_r_dot,
        a: j * r.theta_r_ddot + j_dot * r.theta_r_dot,
    }
}

/// What the shaper drives toward.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Goal {
    /// This velocity, m/s.
    Velocity(Vec2),
    /// This point, m (already inside the region).
    Target(Vec2),
}

/// What shaped a step.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ShapeFlags {
    /// The desired velocity was above v_max.
    pub velocity_clamped: bool,
    /// The safety filter braked (the region's edge ahead).
    pub braked: bool,
}

/// The shaper: its state and bounds.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Shaper {
    state: Kinematic,
    limits: MotionLimits,
}

/// The fraction of a_max a target is approached with (room for the jerk bound's lag).
const TARGET_BRAKING: f64 = 0.9;

/// A velocity this near the one asked for is taken as reached, m/s.
const SNAP_M_PER_S: f64 = 1e-9;

/// `v` scaled down to length `max` if longer.
pub(crate) fn clamp_norm(v: Vec2, max: f64) -> Vec2 {
    let n = v.norm();
    if n > max {
        v * (max / n)
    } else {
        v
    }
}

impl Shaper {
    /// A shaper at rest at the origin.
    pub fn new(limits: MotionLimits) -> Shaper {
        Shaper {
            state: Kinematic::default(),
            limits,
        }
    }

    /// Starts from this state (the reference at the moment the operator takes over).
    pub fn reset(&mut self, state: Kinematic) {
        self.state = state;
    }

    /// The state now.
    pub fn state(&self) -> Kinematic {
        self.state
    }

    /// The bounds.
    pub fn limits(&self) -> MotionLimits {
        self.limits
    }

    /// The velocity the goal asks for, before the singularity scaling.
    pub fn desired_velocity(&self, goal: Goal, dt: f64) -> (Vec2, bool) {
        let l = self.limits;
        match goal {
            Goal::Velocity(v) => (clamp_norm(v, l.v_max), v.norm() > l.v_max * (1.0 + 1e-12)),
            Goal::Target(t) => {
                let d = t - self.state.p;
                let dist = d.norm();
                if dist <= 1e-12 {
                    return (Vec2::zeros(), false);
                }
                let speed = l
                    .v_max
                    .min((2.0 * TARGET_BRAKING * l.a_max * dist).sqrt())
                    .min(dist / dt);
                (d * (speed / dist), false)
            }
        }
    }

    /// One tick toward `v_des` (already scaled), kept in `region`.
    pub fn step(&mut self, v_des: Vec2, region: &impl Region, dt: f64) -> ShapeFlags {
        let l = self.limits;
        let Kinematic { p, v, a } = self.state;
        let dv = v_des - v;
        let a_cap = l.a_max.min((2.0 * l.j_max * dv.norm()).sqrt());
        let a_des = clamp_norm(dv / dt, a_cap);
        let mut a_new = a + clamp_norm(a_des - a, l.j_max * dt);
        let mut v_new = v + a_new * dt;
        // Land exactly on the velocity asked for once within rounding of it (a halt must
        // reach zero, not approach it forever).
        if (v_new - v_des).norm() <= SNAP_M_PER_S && (v_des - v).norm() <= l.a_max * dt {
            v_new = v_des;
            a_new = (v_new - v) / dt;
        }
        // A projection onto the ball of the larger of v_max and the speed now (a state taken
        // over above v_max slows at a_max, never in one step); the ball holds v, so |a| stays
        // within a_max.
        let cap = l.v_max.max(v.norm());
        if v_new.norm() > cap {
            v_new = clamp_norm(v_new, cap);
            a_new = (v_new - v) / dt;
        }
        let p_new = p + v_new * dt;
        if self.stoppable(&p_new, &v_new, region) {
            self.state = Kinematic {
                p: p_new,
                v: v_new,
                a: a_new,
            };
            return ShapeFlags::default();
        }
        self.brake(region, dt);
        ShapeFlags {
            velocity_clamped: false,
            braked: true,
        }
    }

    /// Whether the straight stop from (p, v) at a_max stays in the region.
    fn stoppable(&self, p: &Vec2, v: &Vec2, region: &impl Region) -> bool {
        let speed = v.norm();
        let stop = if speed > 0.0 {
            // The discrete stop is no longer than the continuous one; a hair of margin for
            // the arithmetic.
            *v * (speed / (2.0 * self.limits.a_max) * (1.0 + 1e-9)) + *v * (1e-9 / speed)
        } else {
            Vec2::zeros()
        };
        region.segment_inside(p, &(p + stop))
    }

    /// Brakes at a_max along the current velocity (the safety filter's step).
    fn brake(&mut self, region: &impl Region, dt: f64) {
        let Kinematic { p, v, .. } = self.state;
        let speed = v.norm();
        let v_new = if speed > self.limits.a_max * dt {
            v * ((speed - self.limits.a_max * dt) / speed)
        } else {
            Vec2::zeros()
        };
        let p_new = p + v_new * dt;
        self.state = if region.contains(&p_new) {
            Kinematic {
                p: p_new,
                v: v_new,
                a: (v_new - v) / dt,
            }
        } else {
            // Only reachable from a state that started outside its stopping region: stay.
            Kinematic {
                p,
                v: Vec2::zeros(),
                a: -v / dt,
            }
        };
    }
}
