//! The hand-back (TELEOP.md T2): once the operator's lease is lost (or released), the held
//! reference returns to the exercise in two movements, each within v_max and a_max:
//!
//! 1. a minimum-jerk move (Flash & Hogan 1985), p = p_hold + σ(s)(p* − p_hold),
//!    σ(s) = 10s³ − 15s⁴ + 6s⁵, from rest at the hold to rest at the exercise's point nearest
//!    it, p* = p(φ*), φ* = argmin ‖p(φ) − p_hold‖ (the exercise re-phased), over `hand_back_s`
//!    or longer when the distance needs it (peak speed 1.875 d/T ≤ v_max, peak acceleration
//!    5.77 d/T² ≤ a_max);
//! 2. the exercise's clock ramps from standstill to its own pace over `hand_back_ramp_s`
//!    (φ̇ = σ(s), so φ advances by half the ramp), the hand on the path all along: its speed
//!    is the exercise's times φ̇, never more.
//!
//! The overlay's fade uses the same minimum-jerk move, from the offset to zero.

use crate::exercise::Exercise;
use crate::robot::{RobotModel, Vec2};

use super::shaper::{Kinematic, MotionLimits};

/// σ(s), σ'(s), σ''(s) of the minimum-jerk profile (derivatives in s), s clamped to [0, 1].
pub fn min_jerk(s: f64) -> (f64, f64, f64) {
    let s = s.clamp(0.0, 1.0);
    let s2 = s * s;
    (
        s2 * s * (10.0 - 15.0 * s + 6.0 * s2),
        30.0 * s2 * (1.0 - 2.0 * s + s2),
        60.0 * s * (1.0 - 3.0 * s + 2.0 * s2),
    )
}

/// ∫₀ˢ σ(u) du = 2.5s⁴ − 3s⁵ + s⁶ (½ at s = 1).
fn min_jerk_integral(s: f64) -> f64 {
    let s = s.clamp(0.0, 1.0);
    let s4 = s * s * s * s;
    s4 * (2.5 - 3.0 * s + s * s)
}

/// The exercise tick (within one lap of `lap_ticks`) whose point lies nearest `p`.
pub fn nearest_phase(lap_ticks: u64, at: impl Fn(u64) -> Vec2, p: &Vec2) -> u64 {
    (0..lap_ticks)
        .map(|k| (k, (at(k) - p).norm_squared()))
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .map_or(0, |(k, _)| k)
}

/// A minimum-jerk move between two points, from rest to rest.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Blend {
    from: Vec2,
    to: Vec2,
    elapsed_ticks: u64,
    duration_ticks: u64,
}

impl Blend {
    /// A move from `from` to `to` lasting `min_s` or as long as v_max and a_max need.
    pub fn new(from: Vec2, to: Vec2, min_s: f64, limits: &MotionLimits, dt: f64) -> Blend {
        let d = (to - from).norm();
        let t = min_s
            .max(1.875 * d / limits.v_max)
            .max((5.7735 * d / limits.a_max).sqrt());
        Blend {
            from,
            to,
            elapsed_ticks: 0,
            duration_ticks: (t / dt).ceil().max(1.0) as u64,
        }
    }

    /// How long it lasts, ticks.
    pub fn duration_ticks(&self) -> u64 {
        self.duration_ticks
    }

    /// The motion this tick; `None` once it has arrived (the last `Some` is `to` at rest).
    pub fn step(&mut self, dt: f64) -> Option<Kinematic> {
        if self.elapsed_ticks > self.duration_ticks {
            return None;
        }
        let t = self.duration_ticks as f64 * dt;
        let (s, ds, dds) = min_jerk(self.elapsed_ticks as f64 / self.duration_ticks as f64);
        self.elapsed_ticks += 1;
        let gap = self.to - self.from;
        Some(Kinematic {
            p: if s == 1.0 {
                self.to
            } else {
                self.from + gap * s
            },
            v: gap * (ds / t),
            a: gap * (dds / (t * t)),
        })
    }
}

/// The exercise's clock ramping from standstill to its pace, from tick `k_star` of its lap.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PhaseRamp {
    k_star: u64,
    elapsed_ticks: u64,
    duration_ticks: u64,
}

impl PhaseRamp {
    /// A ramp of about `ramp_s` (an even number of ticks, so it ends on a whole tick).
    pub fn new(k_star: u64, ramp_s: f64, dt: f64) -> PhaseRamp {
        let n = ((ramp_s / dt / 2.0).round().max(1.0) as u64) * 2;
        PhaseRamp {
            k_star,
            elapsed_ticks: 0,
            duration_ticks: n,
        }
    }

    /// The exercise tick the ramp ends on (its clock runs on from there).
    pub fn end_tick(&self) -> u64 {
        self.k_star + self.duration_ticks / 2
    }

    /// The hand's motion this tick, on the path; `None` once the clock runs at its pace.
    pub fn step(&mut self, exercise: &Exercise, model: &RobotModel, dt: f64) -> Option<Kinematic> {
        if self.elapsed_ticks > self.duration_ticks {
            return None;
        }
        let n = self.duration_ticks as f64;
        let s = self.elapsed_ticks as f64 / n;
        self.elapsed_ticks += 1;
        let (rate, d_rate, _) = min_jerk(s);
        let t = (self.k_star as f64 + n * min_jerk_integral(s)) * dt;
        let k = super::shaper::cartesian(model, &exercise.reference(t));
        let rate_dot = d_rate / (n * dt);
        Some(Kinematic {
            p: k.p,
            v: k.v * rate,
            a: k.a * (rate * rate) + k.v * rate_dot,
        })
    }
}
