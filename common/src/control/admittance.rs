//! Position-based admittance, paper eq. 19: `M_a θ̈_d + D_a θ̇_d + K_a(θ_d − θ_r) = τ̂_h`.
//!
//! Driven by the ESO's estimate τ̂_h (ERRATA's sign convention: a positive patient torque moves
//! θ_d positive, so the robot complies). As printed the law has no θ̇_r/θ̈_r feed-forward and
//! θ_d lags θ_r even with no patient torque (gain 0.962, −22.5° at a 10 s period); that is the
//! default. ERRATA's error form `M_a(θ̈_d−θ̈_r) + D_a(θ̇_d−θ̇_r) + K_a(θ_d−θ_r) = τ̂_h` is the option.
//!
//! Discretisation: the stage holds the state at t_k; a step computes θ̈_d(t_k) from the law,
//! outputs (θ_d, θ̇_d, θ̈_d) at t_k and advances to t_{k+1} by semi-implicit Euler. The first
//! step outputs the initial state θ_d(0) = θ_r(0), θ̇_d(0) = 0 exactly.

use serde::{Deserialize, Serialize};

use crate::exercise::JointReference;
use crate::robot::Vec2;
use rehab_wire::check::{Check, ConfigError};

/// Which form of the admittance law (eq. 19) to run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AdmittanceForm {
    /// Eq. 19 as printed: no θ̇_r/θ̈_r feed-forward (θ_d lags θ_r).
    Printed,
    /// ERRATA's error form: M_a(θ̈_d−θ̈_r) + D_a(θ̇_d−θ̇_r) + K_a(θ_d−θ_r) = τ̂_h.
    Error,
}

/// The admittance model (eq. 19): the compliant trajectory θ_d the patient's torque produces.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AdmittanceConfig {
    /// Eq. 19 as printed or in ERRATA's error form.
    pub form: AdmittanceForm,
    /// Virtual inertia M_a, kg·m².
    pub inertia_kgm2: f64,
    /// Virtual damping D_a, N·m·s/rad.
    pub damping_nms_per_rad: f64,
    /// Virtual stiffness K_a, N·m/rad.
    pub stiffness_nm_per_rad: f64,
}

impl AdmittanceConfig {
    /// The rules of `[admittance]`.
    pub(crate) fn validate(&self, c: &Check) -> Result<(), ConfigError> {
        c.positive("admittance.inertia_kgm2", self.inertia_kgm2)?;
        c.non_negative("admittance.damping_nms_per_rad", self.damping_nms_per_rad)?;
        c.non_negative("admittance.stiffness_nm_per_rad", self.stiffness_nm_per_rad)
    }
}

/// What the admittance reads at one tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdmittanceInput {
    /// The exercise's reference θ_r (with its derivatives) at t_k.
    pub reference: JointReference,
    /// The ESO's patient torque τ̂_h, N·m.
    pub tau_h_hat: Vec2,
}

/// The admittance's output at t_k: the compliant trajectory the PD and impedance track.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DesiredMotion {
    /// θ_d, rad.
    pub theta_d: Vec2,
    /// θ̇_d, rad/s.
    pub theta_d_dot: Vec2,
    /// θ̈_d, rad/s².
    pub theta_d_ddot: Vec2,
}

/// The admittance stage (eq. 19, printed or error form).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Admittance {
    pub(crate) form: AdmittanceForm,
    pub(crate) m_a: f64,
    pub(crate) d_a: f64,
    pub(crate) k_a: f64,
    /// Printed form: (θ_d, θ̇_d). Error form: (θ_d − θ_r, θ̇_d − θ̇_r).
    pub(crate) state: Option<(Vec2, Vec2)>,
}

impl Admittance {
    /// The admittance of the config, starting at θ_r(0) on its first step.
    pub fn new(c: &AdmittanceConfig) -> Admittance {
        Admittance {
            form: c.form,
            m_a: c.inertia_kgm2,
            d_a: c.damping_nms_per_rad,
            k_a: c.stiffness_nm_per_rad,
            state: None,
        }
    }

    /// Outputs (θ_d, θ̇_d, θ̈_d) at t_k and advances to t_{k+1}.
    pub fn step(&mut self, input: &AdmittanceInput, dt: f64) -> DesiredMotion {
        let r = &input.reference;
        let (x, v) = *self.state.get_or_insert_with(|| match self.form {
            AdmittanceForm::Printed => (r.theta_r, Vec2::zeros()),
            AdmittanceForm::Error => (Vec2::zeros(), -r.theta_r_dot),
        });
        match self.form {
            AdmittanceForm::Printed => {
                let a = (input.tau_h_hat - v * self.d_a - (x - r.theta_r) * self.k_a) / self.m_a;
                self.state = Some((x + (v + a * dt) * dt, v + a * dt));
                DesiredMotion {
                    theta_d: x,
                    theta_d_dot: v,
                    theta_d_ddot: a,
                }
            }
            AdmittanceForm::Error => {
                let a = (input.tau_h_hat - v * self.d_a - x * self.k_a) / self.m_a;
                self.state = Some((x + (v + a * dt) * dt, v + a * dt));
                DesiredMotion {
                    theta_d: r.theta_r + x,
                    theta_d_dot: r.theta_r_dot + v,
                    theta_d_ddot: r.theta_r_ddot + a,
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config(form: AdmittanceForm) -> AdmittanceConfig {
        AdmittanceConfig {
            form,
            inertia_kgm2: 1.0,
            damping_nms_per_rad: 2.0 * 10f64.sqrt(),
            stiffness_nm_per_rad: 10.0,
        }
    }

    fn sine(t: f64, w: f64) -> JointReference {
        JointReference {
            endpoint: Vec2::zeros(),
            theta_r: Vec2::repeat((w * t).sin()),
            theta_r_dot: Vec2::repeat(w * (w * t).cos()),
            theta_r_ddot: Vec2::repeat(-w * w * (w * t).sin()),
        }
    }

    /// ERRATA: as printed, at a 10 s period θ_d follows θ_r with gain 0.962 and −22.5°.
    #[test]
    fn printed_form_lags_the_reference_as_errata_says_and_error_form_does_not() {
        let w = 2.0 * std::f64::consts::PI / 10.0;
        let dt = 1e-3;
        for (form, gain, phase_deg) in [
            (AdmittanceForm::Printed, 0.962, -22.5),
            (AdmittanceForm::Error, 1.0, 0.0),
        ] {
            let mut adm = Admittance::new(&config(form));
            // Fit θ_d ≈ A sin(wt) + B cos(wt) over the 4th–6th periods (transient gone).
            let (mut ss, mut sc, mut n) = (0.0, 0.0, 0.0);
            for k in 0..60_000 {
                let t = k as f64 * dt;
                let out = adm.step(
                    &AdmittanceInput {
                        reference: sine(t, w),
                        tau_h_hat: Vec2::zeros(),
                    },
                    dt,
                );
                if t >= 30.0 {
                    ss += out.theta_d[0] * (w * t).sin();
                    sc += out.theta_d[0] * (w * t).cos();
                    n += 1.0;
                }
            }
            let (a, b) = (2.0 * ss / n, 2.0 * sc / n);
            let g = (a * a + b * b).sqrt();
            let ph = b.atan2(a).to_degrees();
            assert!((g - gain).abs() < 0.002, "{form:?}: gain {g}");
            assert!((ph - phase_deg).abs() < 0.2, "{form:?}: phase {ph}°");
        }
    }

    #[test]
    fn constant_torque_displaces_theta_d_by_tau_over_ka() {
        let mut adm = Admittance::new(&config(AdmittanceForm::Printed));
        let r = JointReference {
            endpoint: Vec2::zeros(),
            theta_r: Vec2::new(0.1, -0.2),
            theta_r_dot: Vec2::zeros(),
            theta_r_ddot: Vec2::zeros(),
        };
        let first = adm.step(
            &AdmittanceInput {
                reference: r,
                tau_h_hat: Vec2::new(2.0, -1.0),
            },
            1e-3,
        );
        assert_eq!(first.theta_d, r.theta_r);
        let mut out = first;
        for _ in 0..20_000 {
            out = adm.step(
                &AdmittanceInput {
                    reference: r,
                    tau_h_hat: Vec2::new(2.0, -1.0),
                },
                1e-3,
            );
        }
        assert!((out.theta_d - (r.theta_r + Vec2::new(0.2, -0.1))).norm() < 1e-9);
    }
}
