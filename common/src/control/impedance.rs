//! Impedance laws, the inner loop in series after the admittance.
//!
//! - **Fixed (HIPC)**, paper eq. 30: `τ_i = M_i(θ̈_d − θ̈) + D_i(θ̇_d − θ̇) + K_i(θ_d − θ)`,
//!   M_i = 1, K_i = 100, D_i = 14. ERRATA: θ̈ must **not** be last tick's acceleration — with
//!   M_i far above the joint inertia that discrete loop has gain > 1 and diverges. The algebraic
//!   loop is resolved through the nominal model: with `θ̈ = M̂⁻¹(τ + τ̂_h − Ĉθ̇)` and
//!   `τ = τ_PD + τ_i`, solve `(I + M_i M̂⁻¹) τ = τ_PD + M_i θ̈_d + D_i ė + K_i e − M_i M̂⁻¹(τ̂_h − Ĉθ̇)`
//!   (multiplied through by M̂, so one 2×2 solve).
//!   [`AccelerationFeedback::OneStepDelayed`] keeps the naive form for the test that guards this.
//! - **Adaptive (HAIPC)**, eqs. 31/33: `τ_i = D̂ ė + K̂ e` (no inertia term) with [D̂, K̂] from
//!   the RLS of eqs. 34–36 fitted online to τ̂_h ([`crate::control::rls`]).

use serde::{Deserialize, Serialize};

use crate::control::law::ControlLaw;
pub use crate::control::law::{AccelerationFeedback, ImpedanceInput, ImpedanceOutput};
use crate::control::pd::Pd;
use crate::control::rls::{Rls2, RlsConfig};
use crate::robot::{sin_cos, solve2, Mat2, RobotModel, Vec2};
use rehab_wire::check::{Check, ConfigError};

/// HIPC's fixed impedance (eq. 30).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ImpedanceConfig {
    /// Desired inertia M_d, kg·m².
    pub inertia_kgm2: f64,
    /// Desired damping D_d, N·m·s/rad.
    pub damping_nms_per_rad: f64,
    /// Desired stiffness K_d, N·m/rad.
    pub stiffness_nm_per_rad: f64,
}

impl ImpedanceConfig {
    /// The rules of `[hipc_impedance]`.
    pub(crate) fn validate(&self, c: &Check) -> Result<(), ConfigError> {
        c.non_negative("hipc_impedance.inertia_kgm2", self.inertia_kgm2)?;
        c.non_negative(
            "hipc_impedance.damping_nms_per_rad",
            self.damping_nms_per_rad,
        )?;
        c.non_negative(
            "hipc_impedance.stiffness_nm_per_rad",
            self.stiffness_nm_per_rad,
        )
    }
}

impl ControlLaw for FixedImpedance {
    fn step(&mut self, x: &ImpedanceInput, _pd: &Pd, dt: f64) -> ImpedanceOutput {
        FixedImpedance::step(self, x, dt)
    }

    fn clone_box(&self) -> Box<dyn ControlLaw> {
        Box::new(*self)
    }
}

impl ControlLaw for AdaptiveImpedance {
    fn step(&mut self, x: &ImpedanceInput, _pd: &Pd, dt: f64) -> ImpedanceOutput {
        AdaptiveImpedance::step(self, x, dt)
    }

    fn clone_box(&self) -> Box<dyn ControlLaw> {
        Box::new(*self)
    }
}

/// HIPC's fixed impedance (eq. 30), its algebraic loop resolved through the nominal model.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FixedImpedance {
    pub(crate) model: RobotModel,
    pub(crate) m_i: f64,
    pub(crate) d_i: f64,
    pub(crate) k_i: f64,
    pub(crate) feedback: AccelerationFeedback,
    pub(crate) last_accel: Vec2,
}

impl FixedImpedance {
    /// The fixed impedance of the config, on the nominal model, with θ̈ taken as `feedback` says.
    pub fn new(
        c: &ImpedanceConfig,
        model: RobotModel,
        feedback: AccelerationFeedback,
    ) -> FixedImpedance {
        FixedImpedance {
            model,
            m_i: c.inertia_kgm2,
            d_i: c.damping_nms_per_rad,
            k_i: c.stiffness_nm_per_rad,
            feedback,
            last_accel: Vec2::zeros(),
        }
    }

    /// τ and τ_i for one tick (eq. 30).
    pub fn step(&mut self, x: &ImpedanceInput, _dt: f64) -> ImpedanceOutput {
        let (s2, c2) = sin_cos(x.theta[1]);
        let m = self.model.mass_matrix_s2(s2);
        let bias = self.model.coriolis_matrix_c2(c2, &x.theta_dot) * x.theta_dot;
        let spring_damper = x.e_dot * self.d_i + x.e * self.k_i;
        let tau = match self.feedback {
            AccelerationFeedback::NominalModel => {
                // (I + M_i M̂⁻¹)τ = b − M_i M̂⁻¹(τ̂_h − Ĉθ̇), multiplied through by M̂:
                // (M̂ + M_i I)τ = M̂b − M_i(τ̂_h − Ĉθ̇) — one 2×2 solve, no inverse.
                let b = x.tau_pd + x.theta_d_ddot * self.m_i + spring_damper;
                let lhs = m + Mat2::identity() * self.m_i;
                solve2(&lhs, &(m * b - (x.tau_h_hat - bias) * self.m_i))
            }
            AccelerationFeedback::OneStepDelayed => {
                let tau = x.tau_pd + (x.theta_d_ddot - self.last_accel) * self.m_i + spring_damper;
                self.last_accel = solve2(&m, &(tau + x.tau_h_hat - bias));
                tau
            }
        };
        ImpedanceOutput {
            tau,
            tau_i: tau - x.tau_pd,
            d_hat: Vec2::repeat(self.d_i),
            k_hat: Vec2::repeat(self.k_i),
        }
    }
}

/// HAIPC's adaptive impedance (eq. 33): one RLS per joint fits [D̂, K̂] to τ̂_h.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdaptiveImpedance {
    pub(crate) rls: [Rls2; 2],
}

impl AdaptiveImpedance {
    /// Both joints' RLS at their initial estimates.
    pub fn new(c: &RlsConfig) -> AdaptiveImpedance {
        AdaptiveImpedance {
            rls: [Rls2::new(c), Rls2::new(c)],
        }
    }

    /// Updates each joint's [D̂, K̂] by one RLS step, then τ_i = D̂ ė + K̂ e.
    pub fn step(&mut self, x: &ImpedanceInput, _dt: f64) -> ImpedanceOutput {
        let mut d_hat = Vec2::zeros();
        let mut k_hat = Vec2::zeros();
        for j in 0..2 {
            let sigma = self.rls[j].update(&Vec2::new(x.e_dot[j], x.e[j]), x.tau_h_hat[j]);
            d_hat[j] = sigma[0];
            k_hat[j] = sigma[1];
        }
        let tau_i = d_hat.component_mul(&x.e_dot) + k_hat.component_mul(&x.e);
        ImpedanceOutput {
            tau: x.tau_pd + tau_i,
            tau_i,
            d_hat,
            k_hat,
        }
    }
}
