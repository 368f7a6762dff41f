//! Model-based assist-as-needed with a force-decay term: Wolbrecht, Chan, Reinkensmeyer and
//! Bobrow, "Optimizing compliant, model-based robotic assistance to promote
//! neurorehabilitation", IEEE Trans. Neural Syst. Rehabil. Eng. 16(3):286–297 (2008).
//!
//! The patient's weakness along the path is modelled by Gaussian radial basis functions and
//! compensated adaptively, on top of a compliant PD; the adaptive law's added decay term lets the
//! robot's force fade where the tracking error is small:
//!
//! ```text
//! τ = Kp e + Kd ė + Y(θ) â              Y: the basis functions g_i(θ), one weight per joint
//! â̇ = Γ Yᵀ s − â/τ_f                    s = ė + Λ e
//! ```
//!
//! written with this crate's error sign e = θ_r − θ (the paper's x̃ is x − x_d, so its −Γ⁻¹Yᵀs
//! is +Γ Yᵀ s here), in joint space, the bases on a grid over the joint range the exercise
//! covers (the paper's cover the workspace), each
//! `g_i(θ) = exp(−½ Σ_j ((θ_j − c_ij)/σ_j)²)` with σ_j the grid's spacing. The Gaussian is
//! separable, so a tick evaluates 2n exponentials for n² bases. â is integrated by forward Euler
//! at the control period. With Γ = 0 and no decay, â stays zero and the controller equals the
//! compliant PD bit for bit (a test).
//!
//! Values the paper leaves to the robot (`[model_based_assist]`, `config/controllers.toml`):
//! Λ = 5 /s (s weighs the position error over about 0.2 s of its rate); τ_f = 2 s (the paper's
//! order: the assistance fades in a few seconds once the error is gone); Γ = 3 Kp/(τ_f Λ), so that
//! at a basis centre the decay balances the adaptation when the robot supplies about three
//! quarters of a constant deficit; a 5 × 5 grid, 0.05 rad beyond the path's range.

use serde::{Deserialize, Serialize};

use crate::control::law::ControlLaw;
use crate::control::law::{ImpedanceInput, ImpedanceOutput};
use crate::control::pd::Pd;
use crate::exercise::Exercise;
use crate::robot::Vec2;
use rehab_wire::check::{Check, ConfigError};

/// The most basis functions per joint axis (n² in all, held in the controller).
pub const MAX_BASIS_PER_JOINT: usize = 8;

/// `[model_based_assist]`: the law's parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelBasedAssistConfig {
    /// Γ per joint: how fast a weight grows with s, N·m/rad.
    pub adaptation_gain_nm_per_rad: [f64; 2],
    /// Λ in s = ė + Λe, 1/s.
    pub sliding_gain_per_s: f64,
    /// 1/τ_f: the force-decay rate (0: none, the plain adaptive law), 1/s.
    pub force_decay_rate_per_s: f64,
    /// n: basis functions per joint axis, 2 to [`MAX_BASIS_PER_JOINT`] (n² in all).
    pub basis_per_joint: u32,
    /// How far the grid reaches beyond the joint range the exercise covers, rad.
    pub basis_margin_rad: f64,
}

impl ModelBasedAssistConfig {
    /// The rules.
    pub(crate) fn validate(&self, c: &Check) -> Result<(), ConfigError> {
        let at = |f: &str| format!("model_based_assist.{f}");
        c.non_negative_pair(
            &at("adaptation_gain_nm_per_rad"),
            self.adaptation_gain_nm_per_rad,
        )?;
        c.non_negative(&at("sliding_gain_per_s"), self.sliding_gain_per_s)?;
        c.non_negative(&at("force_decay_rate_per_s"), self.force_decay_rate_per_s)?;
        let n = self.basis_per_joint;
        if n < 2 || n as usize > MAX_BASIS_PER_JOINT {
            return Err(c.err(
                &at("basis_per_joint"),
                &format!("must be between 2 and {MAX_BASIS_PER_JOINT}, got {n}"),
            ));
        }
        c.positive(&at("basis_margin_rad"), self.basis_margin_rad)
    }
}

/// The basis grid and its adapted weights â.
#[derive(Debug, Clone, PartialEq)]
pub struct ModelBasedAssist {
    gamma: Vec2,
    lambda: f64,
    decay_per_s: f64,
    n: usize,
    /// c_j: the grid's coordinates on joint j's axis.
    centres: [[f64; MAX_BASIS_PER_JOINT]; 2],
    /// 1/(2σ_j²).
    inv_two_sigma_sq: [f64; 2],
    /// â for basis (i, j): one torque weight per joint.
    a_hat: [[Vec2; MAX_BASIS_PER_JOINT]; MAX_BASIS_PER_JOINT],
}

/// Samples of a lap that fix the grid's range.
const RANGE_SAMPLES: u32 = 360;

impl ModelBasedAssist {
    /// Zero weights on a grid over the joint range of `exercise`.
    pub fn new(c: &ModelBasedAssistConfig, exercise: &Exercise) -> ModelBasedAssist {
        let n = (c.basis_per_joint as usize).clamp(2, MAX_BASIS_PER_JOINT);
        let lap = exercise.lap_s();
        let (mut lo, mut hi) = (Vec2::repeat(f64::INFINITY), Vec2::repeat(f64::NEG_INFINITY));
        for k in 0..RANGE_SAMPLES {
            let theta = exercise
                .reference(lap * f64::from(k) / f64::from(RANGE_SAMPLES))
                .theta_r;
            lo = lo.inf(&theta);
            hi = hi.sup(&theta);
        }
        let mut centres = [[0.0; MAX_BASIS_PER_JOINT]; 2];
        let mut inv_two_sigma_sq = [0.0; 2];
        for j in 0..2 {
            let (a, b) = (lo[j] - c.basis_margin_rad, hi[j] + c.basis_margin_rad);
            let spacing = (b - a) / (n - 1) as f64;
            for (i, centre) in centres[j][..n].iter_mut().enumerate() {
                *centre = a + spacing * i as f64;
            }
            inv_two_sigma_sq[j] = 1.0 / (2.0 * spacing * spacing);
        }
        ModelBasedAssist {
            gamma: Vec2::new(
                c.adaptation_gain_nm_per_rad[0],
                c.adaptation_gain_nm_per_rad[1],
            ),
            lambda: c.sliding_gain_per_s,
            decay_per_s: c.force_decay_rate_per_s,
            n,
            centres,
            inv_two_sigma_sq,
            a_hat: [[Vec2::zeros(); MAX_BASIS_PER_JOINT]; MAX_BASIS_PER_JOINT],
        }
    }

    /// The assistance Y(θ)â at t_k, then â advanced to t_{k+1}.
    pub fn step(&mut self, theta: &Vec2, e: &Vec2, e_dot: &Vec2, dt: f64) -> Vec2 {
        let mut basis = [[0.0; MAX_BASIS_PER_JOINT]; 2];
        for (j, row) in basis.iter_mut().enumerate() {
            for (g, c) in row[..self.n].iter_mut().zip(&self.centres[j][..self.n]) {
                let d = theta[j] - c;
                *g = libm::exp(-d * d * self.inv_two_sigma_sq[j]);
            }
        }
        let s = e_dot + e * self.lambda;
        let push = self.gamma.component_mul(&s);
        let mut u = Vec2::zeros();
        for (row, g1) in self.a_hat[..self.n].iter_mut().zip(&basis[0][..self.n]) {
            for (a, g2) in row[..self.n].iter_mut().zip(&basis[1][..self.n]) {
                let g = g1 * g2;
                u += *a * g;
                *a += (push * g - *a * self.decay_per_s) * dt;
            }
        }
        u
    }

    /// The largest weight's size, N·m (how much the law has learned).
    pub fn largest_weight(&self) -> f64 {
        self.a_hat[..self.n]
            .iter()
            .flat_map(|row| row[..self.n].iter())
            .map(|a| a.amax())
            .fold(0.0, f64::max)
    }
}

impl ControlLaw for ModelBasedAssist {
    fn step(&mut self, x: &ImpedanceInput, pd: &Pd, dt: f64) -> ImpedanceOutput {
        let u = ModelBasedAssist::step(self, &x.theta, &x.e, &x.e_dot, dt);
        ImpedanceOutput::assisted(x, pd, u)
    }

    fn clone_box(&self) -> Box<dyn ControlLaw> {
        Box::new(self.clone())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::ExerciseConfig;
    use crate::robot::RobotModel;

    fn config(gamma: f64, decay: f64) -> ModelBasedAssistConfig {
        ModelBasedAssistConfig {
            adaptation_gain_nm_per_rad: [gamma, gamma],
            sliding_gain_per_s: 5.0,
            force_decay_rate_per_s: decay,
            basis_per_joint: 5,
            basis_margin_rad: 0.05,
        }
    }

    fn exercise() -> Exercise {
        let model = RobotModel {
            l1: 0.3,
            l2: 0.25,
            i1: 0.05,
            m2: 0.8,
            i2: 0.02,
            me: 0.3,
        };
        Exercise::new(
            &ExerciseConfig {
                centre_m: [0.25, 0.30],
                semi_axes_m: [0.10, 0.06],
                period_s: 10.0,
                start_phase_rad: 0.0,
                singularity_margin_deg: 15.0,
            },
            &model,
        )
    }

    #[test]
    fn a_held_error_grows_the_assistance_and_the_decay_takes_it_away() {
        let mut law = ModelBasedAssist::new(&config(3.0, 0.5), &exercise());
        let theta = exercise().reference(0.0).theta_r;
        let e = Vec2::new(0.05, -0.02);
        let mut u = Vec2::zeros();
        for _ in 0..2000 {
            u = law.step(&theta, &e, &Vec2::zeros(), 0.001);
        }
        assert!(u[0] > 0.0 && u[1] < 0.0, "pushes toward the path: {u}");
        let learned = u;
        for _ in 0..4000 {
            u = law.step(&theta, &Vec2::zeros(), &Vec2::zeros(), 0.001);
        }
        // No error for 4 s at 1/τ_f = 0.5 /s: e^−2 of the assistance is left.
        let left = u.component_div(&learned);
        assert!(
            left.iter().all(|r| (r - (-2.0f64).exp()).abs() < 0.01),
            "{left}"
        );
    }

    #[test]
    fn without_adaptation_and_decay_the_weights_stay_exactly_zero() {
        let mut law = ModelBasedAssist::new(&config(0.0, 0.0), &exercise());
        for k in 0..1000 {
            let x = f64::from(k) * 1e-3;
            let u = law.step(
                &Vec2::new(x, -x),
                &Vec2::new(-x, x),
                &Vec2::new(1.0, -1.0),
                0.001,
            );
            assert_eq!(u.map(f64::to_bits), Vec2::zeros().map(f64::to_bits));
        }
        assert_eq!(law.largest_weight(), 0.0);
    }

    #[test]
    fn the_grid_covers_the_exercise() {
        let law = ModelBasedAssist::new(&config(1.0, 0.0), &exercise());
        for k in 0..100 {
            let theta = exercise().reference(f64::from(k) * 0.1).theta_r;
            for j in 0..2 {
                assert!(theta[j] > law.centres[j][0] && theta[j] < law.centres[j][law.n - 1]);
            }
        }
    }
}
