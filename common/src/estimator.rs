//! Extended state observer for the patient's torque, paper eqs. 21–28, corrected.
//!
//! Per joint the observer tracks [θ̂, θ̂̇, ϑ̂3] of the model θ̈ = ρu + ϑ3 (eqs. 22–24):
//! `θ̂̇ = θ̂̇ + b1 ê`, `θ̂̈ = ϑ̂3 + b2 ê + ρu`, `ϑ̂̇3 = b3 ê` (eqs. 25–27).
//!
//! Corrections from ERRATA.md:
//! - the innovation is **ê = θ − θ̂** (measurement minus estimate); the paper's θ̂ − θ with
//!   +b·ê is unstable;
//! - gains by bandwidth parameterisation (s + ω_obs)³: **[3ω, 3ω², ω³]** (the paper prints 3ω³;
//!   `third_gain_factor = 3` reproduces it, with poles at −2.26ω and −0.37ω ± 1.09ωj);
//! - ω_obs = 6 ω_c, ω_c,i = √(Kp_i / M_ii(θ0)) unless configured;
//! - the third state is an acceleration: the model-assisted form uses ρu = [M̂(θ)⁻¹(τ − Ĉθ̇)]_i
//!   and reports **τ̂_h = M̂(θ)ϑ̂3** in N·m; the lumped form uses ρ = 1/M̂_ii(θ0) and
//!   τ̂_h,i = M̂_ii(θ0) ϑ̂3,i.
//!
//! Discretisation (one tick, period Δt): a current-estimator. Predict with forward Euler from
//! the previous tick and the torque applied over it, x̄ = Φx̂ + Γρu, then correct with the new
//! angle, x̂ = x̄ + L_c(θ_k − θ̄). With L_c = Φ⁻¹·Δt·L the error dynamics (I − L_cC)Φ has the
//! eigenvalues of I + Δt(A − LC), i.e. z = 1 + Δt·s for every continuous pole s.

use nalgebra::Matrix3;

use serde::{Deserialize, Serialize};

use crate::robot::{sin_cos, solve2, RobotConfig, RobotModel, Vec2};
use crate::safety::EstimatorFault;
use rehab_wire::check::{Check, ConfigError};
use rehab_wire::samples::{a, v, Estimate, JointState, Sample};

/// Which form of the ESO (eqs. 25–28) to run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EsoForm {
    /// ρu = [M̂(θ)⁻¹(τ − Ĉθ̇)]_i, τ̂_h = M̂(θ)ϑ̂3 (ERRATA default).
    ModelAssisted,
    /// ρ = 1/M̂_ii(θ0), τ̂_h,i = M̂_ii(θ0) ϑ̂3,i.
    Lumped,
}

/// The extended state observer of the patient's torque (eqs. 25–28).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EsoConfig {
    /// Model-assisted (ERRATA's default) or lumped.
    pub form: EsoForm,
    /// ω_obs = multiplier · ω_c (paper: 6).
    pub bandwidth_multiplier: f64,
    /// Third gain is factor·ω³ (ERRATA: 1; the paper's printed typo: 3).
    pub third_gain_factor: f64,
    /// ω_c per joint; when absent, √(Kp_i / M_ii(nominal posture)).
    #[serde(default)]
    pub crossover_rad_s: Option<[f64; 2]>,
}

impl EsoConfig {
    /// The rules of `[eso]` (the crossover's rule, which needs the PD's gains, is the session's).
    pub(crate) fn validate(&self, c: &Check) -> Result<(), ConfigError> {
        c.positive("eso.bandwidth_multiplier", self.bandwidth_multiplier)?;
        c.positive("eso.third_gain_factor", self.third_gain_factor)
    }
}

/// Continuous observer gains per joint, [b1, b2, b3].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EsoGains {
    /// [b1, b2, b3] of joint 1, then joint 2.
    pub joint: [[f64; 3]; 2],
    /// The observer bandwidth ω_obs per joint, rad/s.
    pub omega_obs: Vec2,
}

impl EsoGains {
    /// Bandwidth parameterisation: [3ω, 3ω², factor·ω³] with ω = multiplier·ω_c.
    pub fn from_bandwidth(omega_c: Vec2, multiplier: f64, third_gain_factor: f64) -> EsoGains {
        let omega_obs = omega_c * multiplier;
        let g = |w: f64| [3.0 * w, 3.0 * w * w, third_gain_factor * w * w * w];
        EsoGains {
            joint: [g(omega_obs[0]), g(omega_obs[1])],
            omega_obs,
        }
    }

    /// ω_c,i = √(Kp_i / M_ii(θ0)) (ERRATA), unless the config gives it.
    pub fn from_config(c: &EsoConfig, model: &RobotModel, kp: [f64; 2], posture: Vec2) -> EsoGains {
        let omega_c = match c.crossover_rad_s {
            Some(w) => Vec2::new(w[0], w[1]),
            None => {
                let m = model.mass_matrix(&posture);
                Vec2::new((kp[0] / m[(0, 0)]).sqrt(), (kp[1] / m[(1, 1)]).sqrt())
            }
        };
        EsoGains::from_bandwidth(omega_c, c.bandwidth_multiplier, c.third_gain_factor)
    }

    /// Current-estimator gains L_c = Φ⁻¹·Δt·L for one joint.
    pub fn discrete(&self, joint: usize, dt: f64) -> [f64; 3] {
        let [b1, b2, b3] = self.joint[joint];
        [
            dt * (b1 - dt * b2 + dt * dt * b3),
            dt * (b2 - dt * b3),
            dt * b3,
        ]
    }

    /// The discrete error dynamics (I − L_cC)Φ of one joint, for analysis and tests.
    pub fn error_dynamics(&self, joint: usize, dt: f64) -> Matrix3<f64> {
        let lc = self.discrete(joint, dt);
        let phi = Matrix3::new(1.0, dt, 0.0, 0.0, 1.0, dt, 0.0, 0.0, 1.0);
        let i_minus_lc = Matrix3::new(1.0 - lc[0], 0.0, 0.0, -lc[1], 1.0, 0.0, -lc[2], 0.0, 1.0);
        i_minus_lc * phi
    }
}

/// What the estimator reads at tick k.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EsoInput {
    /// Measured joint angles θ_k.
    pub theta: Vec2,
    /// Motor torque applied over [t_{k−1}, t_k].
    pub tau_applied_prev: Vec2,
}

/// What it publishes at tick k.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EsoOutput {
    /// θ̂, rad.
    pub theta_hat: Vec2,
    /// θ̂̇, rad/s.
    pub theta_hat_dot: Vec2,
    /// ϑ̂3, rad/s².
    pub disturbance_accel: Vec2,
    /// τ̂_h, N·m.
    pub tau_h_hat: Vec2,
}

/// The extended state observer of the patient's torque (eqs. 25–28), model-assisted or
/// lumped (ERRATA), discretised per tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Eso {
    pub(crate) model: RobotModel,
    pub(crate) form: EsoForm,
    pub(crate) gains: EsoGains,
    /// M̂_ii(θ0) for the lumped form.
    pub(crate) nominal_inertia: Vec2,
    pub(crate) theta_hat: Vec2,
    pub(crate) theta_hat_dot: Vec2,
    pub(crate) disturbance: Vec2,
    /// sin/cos of the previous measured θ2 (M̂(θ_{k−1}) of this tick is M̂(θ_k) of the last).
    pub(crate) prev_s2c2: (f64, f64),
    /// L_c for the Δt last used (recomputed only if Δt changes).
    pub(crate) discrete: (f64, [[f64; 3]; 2]),
    pub(crate) started: bool,
}

impl Eso {
    /// An observer on the nominal model with these gains (`nominal_posture`: the lumped form's
    /// inertias).
    pub fn new(model: RobotModel, form: EsoForm, gains: EsoGains, nominal_posture: Vec2) -> Eso {
        let m0 = model.mass_matrix(&nominal_posture);
        Eso {
            model,
            form,
            gains,
            nominal_inertia: Vec2::new(m0[(0, 0)], m0[(1, 1)]),
            theta_hat: Vec2::zeros(),
            theta_hat_dot: Vec2::zeros(),
            disturbance: Vec2::zeros(),
            prev_s2c2: (0.0, 1.0),
            discrete: (f64::NAN, [[0.0; 3]; 2]),
            started: false,
        }
    }

    /// The observer's gains.
    pub fn gains(&self) -> &EsoGains {
        &self.gains
    }

    /// One tick. The first call initialises θ̂ = θ, θ̂̇ = 0, ϑ̂3 = 0.
    pub fn step(&mut self, input: &EsoInput, dt: f64) -> EsoOutput {
        if !self.started {
            self.started = true;
            self.theta_hat = input.theta;
            self.theta_hat_dot = Vec2::zeros();
            self.disturbance = Vec2::zeros();
        } else {
            let rho_u = match self.form {
                EsoForm::ModelAssisted => {
                    let (s2, c2) = self.prev_s2c2;
                    let m = self.model.mass_matrix_s2(s2);
                    let c = self.model.coriolis_matrix_c2(c2, &self.theta_hat_dot);
                    solve2(&m, &(input.tau_applied_prev - c * self.theta_hat_dot))
                }
                EsoForm::Lumped => input.tau_applied_prev.component_div(&self.nominal_inertia),
            };
            if self.discrete.0 != dt {
                self.discrete = (dt, [self.gains.discrete(0, dt), self.gains.discrete(1, dt)]);
            }
            for j in 0..2 {
                let lc = self.discrete.1[j];
                let pos = self.theta_hat[j] + dt * self.theta_hat_dot[j];
                let vel = self.theta_hat_dot[j] + dt * (self.disturbance[j] + rho_u[j]);
                let dist = self.disturbance[j];
                let innovation = input.theta[j] - pos; // ê = θ − θ̂ (ERRATA)
                self.theta_hat[j] = pos + lc[0] * innovation;
                self.theta_hat_dot[j] = vel + lc[1] * innovation;
                self.disturbance[j] = dist + lc[2] * innovation;
            }
        }
        let (s2, c2) = sin_cos(input.theta[1]);
        self.prev_s2c2 = (s2, c2);
        let tau_h_hat = match self.form {
            EsoForm::ModelAssisted => self.model.mass_matrix_s2(s2) * self.disturbance,
            EsoForm::Lumped => self.disturbance.component_mul(&self.nominal_inertia),
        };
        EsoOutput {
            theta_hat: self.theta_hat,
            theta_hat_dot: self.theta_hat_dot,
            disturbance_accel: self.disturbance,
            tau_h_hat,
        }
    }
}

impl Eso {
    /// The estimator process's stage: JointState of tick k in, Estimate of tick k out.
    /// A joint state with a corrupt field is not fed to the observer (its memory would be
    /// poisoned): the estimate carries the fault instead, and the plant stops.
    pub fn step_sample(&mut self, js: &JointState, dt: f64) -> Estimate {
        if js.first_corrupt_field().is_some() {
            return Estimate {
                tick: js.tick,
                fault: EstimatorFault::CorruptJointState.code(),
                ..Estimate::default()
            };
        }
        let out = self.step(
            &EsoInput {
                theta: v(js.theta),
                tau_applied_prev: v(js.tau_applied_prev),
            },
            dt,
        );
        Estimate {
            tick: js.tick,
            timestamp_ns: 0,
            theta: js.theta,
            theta_hat: a(&out.theta_hat),
            theta_hat_dot: a(&out.theta_hat_dot),
            disturbance_accel: a(&out.disturbance_accel),
            tau_h_hat: a(&out.tau_h_hat),
            ..Estimate::default()
        }
    }

    /// Built from its section and the robot, as every process builds it: the bandwidth from
    /// the PD's K_p at the nominal posture (`crate::assembly::eso` reads them from a session).
    pub fn of_config(
        cfg: &EsoConfig,
        robot: &RobotConfig,
        pd_kp: [f64; 2],
        nominal_posture_rad: [f64; 2],
    ) -> Eso {
        let model = RobotModel::new(robot);
        let posture = v(nominal_posture_rad);
        let gains = EsoGains::from_config(cfg, &model, pd_kp, posture);
        Eso::new(model, cfg.form, gains, posture)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Complex;

    /// Characteristic polynomial z³ + c2 z² + c1 z + c0 of a 3×3 matrix.
    fn char_poly(m: &Matrix3<f64>) -> [f64; 3] {
        let tr = m.trace();
        let minors = m[(0, 0)] * m[(1, 1)] - m[(0, 1)] * m[(1, 0)] + m[(0, 0)] * m[(2, 2)]
            - m[(0, 2)] * m[(2, 0)]
            + m[(1, 1)] * m[(2, 2)]
            - m[(1, 2)] * m[(2, 1)];
        [-m.determinant(), minors, -tr]
    }

    fn eval(poly: &[f64; 3], z: Complex<f64>) -> Complex<f64> {
        z * z * z + z * z * poly[2] + z * poly[1] + poly[0]
    }

    #[test]
    fn discrete_poles_sit_at_one_plus_dt_times_the_continuous_triple_pole() {
        let dt = 1e-3;
        let gains = EsoGains::from_bandwidth(Vec2::new(17.3, 27.9), 6.0, 1.0);
        for j in 0..2 {
            let w = gains.omega_obs[j];
            let z = 1.0 - w * dt;
            let p = char_poly(&gains.error_dynamics(j, dt));
            // (λ − z)³ = λ³ − 3zλ² + 3z²λ − z³
            let expected = [-z * z * z, 3.0 * z * z, -3.0 * z];
            for i in 0..3 {
                assert!(
                    (p[i] - expected[i]).abs() < 1e-12,
                    "joint {j} coefficient {i}: {p:?} vs {expected:?}"
                );
            }
        }
    }

    #[test]
    fn the_papers_printed_third_gain_gives_the_poles_errata_names() {
        let dt = 1e-3;
        let gains = EsoGains::from_bandwidth(Vec2::new(17.3, 27.9), 6.0, 3.0);
        let w = gains.omega_obs[0];
        let poly = char_poly(&gains.error_dynamics(0, dt));
        // s³ + 3ωs² + 3ω²s + 3ω³ = 0  ⇔  (s/ω + 1)³ = −2: s/ω = −1 + 2^{1/3}·e^{iπ(2k+1)/3}.
        let cbrt2 = 2f64.cbrt();
        let roots: Vec<Complex<f64>> = [1.0, 3.0, 5.0]
            .iter()
            .map(|k| {
                Complex::new(-1.0, 0.0) + Complex::from_polar(cbrt2, k * std::f64::consts::PI / 3.0)
            })
            .collect();
        // ERRATA names them −2.26ω and −0.37ω ± 1.09ωj.
        let named = [(-0.37, 1.09), (-2.26, 0.0), (-0.37, -1.09)];
        for (r, (re, im)) in roots.iter().zip(named) {
            assert!(
                (r.re - re).abs() < 0.005 && (r.im - im).abs() < 0.005,
                "{r} vs {re}+{im}j"
            );
        }
        for s in roots {
            let z = Complex::new(1.0, 0.0) + s * (w * dt);
            assert!(
                eval(&poly, z).norm() < 1e-12,
                "pole {s} not a root: residual {}",
                eval(&poly, z).norm()
            );
        }
        // ... and they are not the default's triple pole.
        let z = Complex::new(1.0 - w * dt, 0.0);
        assert!(eval(&poly, z).norm() > 1e-6);
    }
}
