//! The two-link planar arm: kinematics (paper eq. 6) and dynamics (eq. 10 → eqs. 13/15).
//!
//! Corrections from ERRATA.md:
//! - θ2 is a **relative** angle; link 1 points along (sinθ1, cosθ1), link 2 along
//!   (cosθ12, −sinθ12), so θ2 = 0 means perpendicular links and θ2 = ±90° is singular.
//! - Eq. 9 drops a factor: the cross term is −2 l1 l2 θ̇1(θ̇1+θ̇2) sinθ2 (eq. 10 is right).
//! - Eq. 15's Coriolis term is wrong: joint 2 gets **h2 = +c θ̇1²** with c = me l1 l2 cosθ2.
//!   In Christoffel form C = c·[[−θ̇2, −(θ̇1+θ̇2)], [θ̇1, 0]], so Ṁ − 2C is skew-symmetric.
//! - The generalised forces are (τ1, τ2), not (τ1 − τ2); the plane is horizontal, G = 0.
//! - Sign convention everywhere: **M(θ)θ̈ + C(θ,θ̇)θ̇ = τ + τ_h**, τ_h the patient's torque.

// The arithmetic the model is written in (a leaf module below it); re-exported for its users.
pub use rehab_wire::math::{inverse2, sin_cos, sin_cos_offset, solve2, Mat2, Trig, Vec2};
use serde::{Deserialize, Serialize};

/// Physical parameters of the two-link arm (PARAMETERS.md; eq. 10 with ERRATA's mass matrix).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RobotConfig {
    /// Link 1, shoulder to elbow, m.
    pub link1_length_m: f64,
    /// Link 2, elbow to the handle, m.
    pub link2_length_m: f64,
    /// I1: link 1 plus motor-1 rotor about joint 1.
    pub link1_inertia_kgm2: f64,
    /// m2: motor 2 at the elbow.
    pub elbow_mass_kg: f64,
    /// I2: link 2 plus motor-2 rotor about joint 2.
    pub link2_inertia_kgm2: f64,
    /// me: handle at the end point.
    pub handle_mass_kg: f64,
    /// RK4 sub-steps per control period (torque held constant over the period).
    pub integrator_substeps: u32,
}

impl RobotConfig {
    /// The same robot with every mass and inertia off by `error` (a fraction: 0.1 is 10 %
    /// heavier): a controller's or observer's imperfect model of the plant.
    pub fn with_mass_error(&self, error: f64) -> RobotConfig {
        let f = 1.0 + error;
        RobotConfig {
            link1_inertia_kgm2: self.link1_inertia_kgm2 * f,
            elbow_mass_kg: self.elbow_mass_kg * f,
            link2_inertia_kgm2: self.link2_inertia_kgm2 * f,
            handle_mass_kg: self.handle_mass_kg * f,
            ..self.clone()
        }
    }
}

/// An end point that cannot be reached, with the point named.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum KinematicsError {
    /// Farther from the shoulder than the arm reaches, or nearer than it folds.
    #[error("point ({x:.4}, {y:.4}) m is unreachable: its distance {r:.4} m from the shoulder lies outside [{r_min:.4}, {r_max:.4}] m")]
    Unreachable {
        /// The point's x, m.
        x: f64,
        /// The point's y, m.
        y: f64,
        /// Its distance from the shoulder, m.
        r: f64,
        /// The nearest reachable distance |l1 − l2|, m.
        r_min: f64,
        /// The farthest reachable distance l1 + l2, m.
        r_max: f64,
    },
    /// A coordinate is NaN or infinite.
    #[error("point ({x:.4}, {y:.4}) m is not a finite number")]
    NotFinite {
        /// The point's x, m.
        x: f64,
        /// The point's y, m.
        y: f64,
    },
}

/// Kinematic and inertial model of the arm (also the controller's nominal model M̂, Ĉ).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RobotModel {
    /// Link 1's length l1, m.
    pub l1: f64,
    /// Link 2's length l2, m.
    pub l2: f64,
    /// I1: link 1 with motor 1's rotor about joint 1, kg·m².
    pub i1: f64,
    /// m2: motor 2 at the elbow, kg.
    pub m2: f64,
    /// I2: link 2 with motor 2's rotor about joint 2, kg·m².
    pub i2: f64,
    /// me: the handle at the end point, kg.
    pub me: f64,
}

impl RobotModel {
    /// The model of a robot file.
    pub fn new(c: &RobotConfig) -> RobotModel {
        RobotModel {
            l1: c.link1_length_m,
            l2: c.link2_length_m,
            i1: c.link1_inertia_kgm2,
            m2: c.elbow_mass_kg,
            i2: c.link2_inertia_kgm2,
            me: c.handle_mass_kg,
        }
    }

    /// Forward kinematics, eq. 6: x = l1 s1 + l2 c12, y = l1 c1 − l2 s12.
    pub fn forward(&self, theta: &Vec2) -> Vec2 {
        self.forward_trig(&Trig::new(theta))
    }

    /// As [`RobotModel::forward`], with the angles' sines and cosines given.
    pub fn forward_trig(&self, t: &Trig) -> Vec2 {
        Vec2::new(
            self.l1 * t.s1 + self.l2 * t.c12,
            self.l1 * t.c1 - self.l2 * t.s12,
        )
    }

    /// Jacobian ∂p/∂θ; det J = −l1 l2 cosθ2.
    pub fn jacobian(&self, theta: &Vec2) -> Mat2 {
        self.jacobian_trig(&Trig::new(theta))
    }

    /// As [`RobotModel::jacobian`], with the angles' sines and cosines given.
    pub fn jacobian_trig(&self, t: &Trig) -> Mat2 {
        Mat2::new(
            self.l1 * t.c1 - self.l2 * t.s12,
            -self.l2 * t.s12,
            -self.l1 * t.s1 - self.l2 * t.c12,
            -self.l2 * t.c12,
        )
    }

    /// dJ/dt for the given joint velocity.
    pub fn jacobian_dot_trig(&self, t: &Trig, theta_dot: &Vec2) -> Mat2 {
        let w1 = theta_dot[0];
        let w12 = theta_dot[0] + theta_dot[1];
        Mat2::new(
            -self.l1 * t.s1 * w1 - self.l2 * t.c12 * w12,
            -self.l2 * t.c12 * w12,
            -self.l1 * t.c1 * w1 + self.l2 * t.s12 * w12,
            self.l2 * t.s12 * w12,
        )
    }

    /// Inverse kinematics on the branch cosθ2 ≥ 0 (ERRATA). An unreachable point is an error.
    pub fn inverse(&self, p: &Vec2) -> Result<Vec2, KinematicsError> {
        self.inverse_trig(p).map(|(theta, _)| theta)
    }

    /// Inverse kinematics returning also the sines and cosines of the solution, obtained
    /// algebraically: with A = l1 − l2 s2, B = l2 c2 one has A² + B² = r², so
    /// sinθ1 = (xA − yB)/r², cosθ1 = (yA + xB)/r² — no further transcendental calls.
    pub fn inverse_trig(&self, p: &Vec2) -> Result<(Vec2, Trig), KinematicsError> {
        let (x, y) = (p[0], p[1]);
        if !(x.is_finite() && y.is_finite()) {
            return Err(KinematicsError::NotFinite { x, y });
        }
        let r2 = x * x + y * y;
        let (r_min, r_max) = ((self.l1 - self.l2).abs(), self.l1 + self.l2);
        let r = r2.sqrt();
        if r < r_min || r > r_max {
            return Err(KinematicsError::Unreachable {
                x,
                y,
                r,
                r_min,
                r_max,
            });
        }
        let s2 = ((self.l1 * self.l1 + self.l2 * self.l2 - r2) / (2.0 * self.l1 * self.l2))
            .clamp(-1.0, 1.0);
        let c2 = (1.0 - s2 * s2).max(0.0).sqrt();
        let theta2 = s2.atan2(c2);
        let a = self.l1 - self.l2 * s2;
        let b = self.l2 * c2;
        let inv_r2 = 1.0 / r2;
        let s1 = (x * a - y * b) * inv_r2;
        let c1 = (y * a + x * b) * inv_r2;
        let theta1 = s1.atan2(c1);
        let trig = Trig {
            s1,
            c1,
            s2,
            c2,
            s12: s1 * c2 + c1 * s2,
            c12: c1 * c2 - s1 * s2,
        };
        Ok((Vec2::new(theta1, theta2), trig))
    }

    /// Mass matrix (ERRATA, matches eqs. 13/15).
    pub fn mass_matrix(&self, theta: &Vec2) -> Mat2 {
        self.mass_matrix_s2(sin_cos(theta[1]).0)
    }

    /// As [`RobotModel::mass_matrix`], with sin θ2 given.
    pub fn mass_matrix_s2(&self, s2: f64) -> Mat2 {
        MassCoefficients::of(self).mass_matrix_s2(s2)
    }

    /// Christoffel-form Coriolis/centrifugal matrix, C = c·[[−θ̇2, −(θ̇1+θ̇2)], [θ̇1, 0]].
    pub fn coriolis_matrix(&self, theta: &Vec2, theta_dot: &Vec2) -> Mat2 {
        self.coriolis_matrix_c2(sin_cos(theta[1]).1, theta_dot)
    }

    /// As [`RobotModel::coriolis_matrix`], with cos θ2 given.
    pub fn coriolis_matrix_c2(&self, c2: f64, theta_dot: &Vec2) -> Mat2 {
        MassCoefficients::of(self).coriolis_matrix_c2(c2, theta_dot)
    }

    /// dM/dt along a motion (only θ2 enters M).
    pub fn mass_matrix_dot(&self, theta: &Vec2, theta_dot: &Vec2) -> Mat2 {
        let c = self.me * self.l1 * self.l2 * sin_cos(theta[1]).1;
        let w2 = theta_dot[1];
        Mat2::new(-2.0 * c * w2, -c * w2, -c * w2, 0.0)
    }

    /// θ̈ = M⁻¹(τ_total − Cθ̇).
    pub fn forward_dynamics(&self, theta: &Vec2, theta_dot: &Vec2, tau_total: &Vec2) -> Vec2 {
        let (s2, c2) = sin_cos(theta[1]);
        self.forward_dynamics_sc(s2, c2, theta_dot, tau_total)
    }

    /// As [`RobotModel::forward_dynamics`] with sinθ2 and cosθ2 given.
    pub fn forward_dynamics_sc(
        &self,
        s2: f64,
        c2: f64,
        theta_dot: &Vec2,
        tau_total: &Vec2,
    ) -> Vec2 {
        MassCoefficients::of(self).forward_dynamics_sc(s2, c2, theta_dot, tau_total)
    }

    /// The arm's kinetic energy ½ θ̇ᵀ M(θ) θ̇, J.
    pub fn kinetic_energy(&self, theta: &Vec2, theta_dot: &Vec2) -> f64 {
        0.5 * theta_dot.dot(&(self.mass_matrix(theta) * theta_dot))
    }
}

/// The parts of M(θ) and C(θ, θ̇) that do not depend on the state, computed once per model
/// use (RK4 evaluates the dynamics four times a step): M = [[a − 2b s2, g − b s2], [g − b s2,
/// m22]] and C's c = b c2, with a = I1 + m2 l1² + me(l1² + l2²), b = me l1 l2, g = me l2²,
/// m22 = I2 + me l2². Each product is formed in the order the expanded formula forms it, so
/// the matrices are the same bits as computing them whole.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MassCoefficients {
    /// I1 + m2 l1² + me(l1² + l2²), kg·m².
    pub a: f64,
    /// 2 me l1 l2, kg·m².
    pub two_b: f64,
    /// me l1 l2, kg·m².
    pub b: f64,
    /// me l2², kg·m².
    pub g: f64,
    /// I2 + me l2², kg·m².
    pub m22: f64,
}

impl MassCoefficients {
    /// The coefficients of a model.
    #[inline]
    pub fn of(m: &RobotModel) -> MassCoefficients {
        let (l1, l2, me) = (m.l1, m.l2, m.me);
        MassCoefficients {
            a: m.i1 + m.m2 * l1 * l1 + me * (l1 * l1 + l2 * l2),
            two_b: 2.0 * me * l1 * l2,
            b: me * l1 * l2,
            g: me * l2 * l2,
            m22: m.i2 + me * l2 * l2,
        }
    }

    /// M(θ) from sin θ2 (ERRATA, eqs. 13/15).
    #[inline]
    pub fn mass_matrix_s2(&self, s2: f64) -> Mat2 {
        let m12 = self.g - self.b * s2;
        Mat2::new(self.a - self.two_b * s2, m12, m12, self.m22)
    }

    /// C(θ, θ̇) from cos θ2, C = c·[[−θ̇2, −(θ̇1+θ̇2)], [θ̇1, 0]], c = me l1 l2 cos θ2.
    #[inline]
    pub fn coriolis_matrix_c2(&self, c2: f64, theta_dot: &Vec2) -> Mat2 {
        let c = self.b * c2;
        Mat2::new(
            -c * theta_dot[1],
            -c * (theta_dot[0] + theta_dot[1]),
            c * theta_dot[0],
            0.0,
        )
    }

    /// θ̈ = M⁻¹(τ_total − Cθ̇) from sin θ2 and cos θ2.
    #[inline]
    pub fn forward_dynamics_sc(
        &self,
        s2: f64,
        c2: f64,
        theta_dot: &Vec2,
        tau_total: &Vec2,
    ) -> Vec2 {
        let m = self.mass_matrix_s2(s2);
        let rhs = tau_total - self.coriolis_matrix_c2(c2, theta_dot) * theta_dot;
        solve2(&m, &rhs)
    }
}

/// Joint position and velocity.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ArmState {
    /// Joint angles θ, rad.
    pub theta: Vec2,
    /// Joint velocities θ̇, rad/s.
    pub theta_dot: Vec2,
}

/// One RK4 step of length `h` with the motor torque held (zero-order hold) and an external
/// torque that may depend on time and state (the virtual patient's spring, for instance).
/// `sc2` is (sinθ2, cosθ2) of `state`.
pub fn rk4_step<F>(
    model: &RobotModel,
    state: &ArmState,
    sc2: (f64, f64),
    t: f64,
    h: f64,
    tau: &Vec2,
    external: F,
) -> ArmState
where
    F: Fn(f64, &ArmState) -> Vec2,
{
    let (s2, c2) = sc2;
    let coefficients = MassCoefficients::of(model);
    let deriv = |t: f64, s: &ArmState| -> (Vec2, Vec2) {
        let total = tau + external(t, s);
        let (s2s, c2s) = sin_cos_offset(s2, c2, state.theta[1], s.theta[1] - state.theta[1]);
        (
            s.theta_dot,
            coefficients.forward_dynamics_sc(s2s, c2s, &s.theta_dot, &total),
        )
    };
    let add = |s: &ArmState, d: &(Vec2, Vec2), k: f64| ArmState {
        theta: s.theta + d.0 * k,
        theta_dot: s.theta_dot + d.1 * k,
    };
    let k1 = deriv(t, state);
    let k2 = deriv(t + 0.5 * h, &add(state, &k1, 0.5 * h));
    let k3 = deriv(t + 0.5 * h, &add(state, &k2, 0.5 * h));
    let k4 = deriv(t + h, &add(state, &k3, h));
    ArmState {
        theta: state.theta + (k1.0 + 2.0 * k2.0 + 2.0 * k3.0 + k4.0) * (h / 6.0),
        theta_dot: state.theta_dot + (k1.1 + 2.0 * k2.1 + 2.0 * k3.1 + k4.1) * (h / 6.0),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    pub fn default_model() -> RobotModel {
        RobotModel {
            l1: 0.30,
            l2: 0.25,
            i1: 0.05,
            m2: 0.8,
            i2: 0.02,
            me: 0.3,
        }
    }

    #[test]
    fn the_coefficients_give_the_expanded_formulas_bit_for_bit() {
        let model = default_model();
        let k = MassCoefficients::of(&model);
        let (l1, l2, me) = (model.l1, model.l2, model.me);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        for _ in 0..10_000 {
            let (s2, c2) = sin_cos(rng.gen_range(-1.5..1.5));
            let w = Vec2::new(rng.gen_range(-5.0..5.0), rng.gen_range(-5.0..5.0));
            let m11 =
                model.i1 + model.m2 * l1 * l1 + me * (l1 * l1 + l2 * l2) - 2.0 * me * l1 * l2 * s2;
            let m12 = me * l2 * l2 - me * l1 * l2 * s2;
            let m22 = model.i2 + me * l2 * l2;
            assert_eq!(
                k.mass_matrix_s2(s2),
                Mat2::new(m11, m12, m12, m22),
                "s2 = {s2}"
            );
            let c = me * l1 * l2 * c2;
            let cm = Mat2::new(-c * w[1], -c * (w[0] + w[1]), c * w[0], 0.0);
            assert_eq!(k.coriolis_matrix_c2(c2, &w), cm);
        }
    }

    #[test]
    fn mass_matrix_matches_parameters_md_at_theta2_zero() {
        let m = default_model().mass_matrix(&Vec2::zeros());
        assert!((m[(0, 0)] - 0.16775).abs() < 1e-12);
        assert!((m[(0, 1)] - 0.01875).abs() < 1e-12);
        assert!((m[(1, 1)] - 0.03875).abs() < 1e-12);
    }

    #[test]
    fn mdot_minus_2c_is_skew_symmetric_at_random_states() {
        let model = default_model();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        for _ in 0..1000 {
            let th = Vec2::new(rng.gen_range(-3.0..3.0), rng.gen_range(-1.5..1.5));
            let w = Vec2::new(rng.gen_range(-5.0..5.0), rng.gen_range(-5.0..5.0));
            let n = model.mass_matrix_dot(&th, &w) - 2.0 * model.coriolis_matrix(&th, &w);
            let sym = n + n.transpose();
            assert!(
                sym.abs().max() < 1e-12,
                "Ṁ−2C not skew at θ={th:?} θ̇={w:?}: {n}"
            );
            // A nonzero θ̇ gives a nonzero skew part in general: the test can fail.
            assert!(n[(0, 0)].abs() < 1e-12 && n[(1, 1)].abs() < 1e-12);
        }
        // Guard: the paper's eq. 15 (h2 = −2cθ̇1²) breaks the property.
        let th = Vec2::new(0.3, 0.2);
        let w = Vec2::new(1.0, 0.5);
        let c = model.me * model.l1 * model.l2 * th[1].cos();
        let mut wrong = model.coriolis_matrix(&th, &w);
        wrong[(1, 0)] = -2.0 * c * w[0];
        let n = model.mass_matrix_dot(&th, &w) - 2.0 * wrong;
        assert!((n + n.transpose()).abs().max() > 1e-3);
    }

    #[test]
    fn kinetic_energy_is_conserved_without_torque() {
        let model = default_model();
        let mut s = ArmState {
            theta: Vec2::new(0.2, -0.3),
            theta_dot: Vec2::new(1.5, -2.0),
        };
        let e0 = model.kinetic_energy(&s.theta, &s.theta_dot);
        let h = 1e-3;
        for k in 0..10_000 {
            s = rk4_step(
                &model,
                &s,
                s.theta[1].sin_cos(),
                k as f64 * h,
                h,
                &Vec2::zeros(),
                |_, _| Vec2::zeros(),
            );
        }
        let e1 = model.kinetic_energy(&s.theta, &s.theta_dot);
        assert!(
            ((e1 - e0) / e0).abs() < 1e-6,
            "relative energy drift {}",
            (e1 - e0) / e0
        );
        // It did move (the test would not pass vacuously).
        assert!((s.theta - Vec2::new(0.2, -0.3)).norm() > 1.0);
    }

    #[test]
    fn sin_cos_offset_matches_libm() {
        for i in 0..2000 {
            let theta = -3.0 + 6.0 * i as f64 / 2000.0;
            for delta in [0.0, 1e-9, -3e-4, 2e-3, -9.9e-3, 0.02, -0.5] {
                let (s, c) = sin_cos_offset(theta.sin(), theta.cos(), theta, delta);
                let (se, ce) = (theta + delta).sin_cos();
                assert!(
                    (s - se).abs() < 4e-16 && (c - ce).abs() < 4e-16,
                    "θ={theta} δ={delta}"
                );
            }
        }
    }

    #[test]
    fn fk_ik_round_trip_across_the_workspace() {
        let model = default_model();
        for i in 0..=60 {
            for j in 0..=60 {
                let th = Vec2::new(-2.5 + 5.0 * i as f64 / 60.0, -1.4 + 2.8 * j as f64 / 60.0);
                let p = model.forward(&th);
                let back = model.inverse(&p).expect("reachable");
                let diff = back - th;
                let wrapped = Vec2::new(diff[0].sin().atan2(diff[0].cos()), diff[1]);
                assert!(wrapped.abs().max() < 1e-12, "θ={th:?} back={back:?}");
            }
        }
    }

    #[test]
    fn unreachable_point_is_an_error_naming_it() {
        let model = default_model();
        let err = model.inverse(&Vec2::new(0.6, 0.1)).unwrap_err();
        assert!(matches!(err, KinematicsError::Unreachable { .. }));
        assert!(err.to_string().contains("(0.6000, 0.1000)"));
        assert!(model.inverse(&Vec2::new(0.01, 0.0)).is_err());
        assert!(model.inverse(&Vec2::new(f64::NAN, 0.3)).is_err());
    }

    #[test]
    fn jacobian_matches_finite_differences_and_its_determinant() {
        let model = default_model();
        let th = Vec2::new(0.4, -0.2);
        let j = model.jacobian(&th);
        let h = 1e-6;
        for col in 0..2 {
            let mut d = Vec2::zeros();
            d[col] = h;
            let fd = (model.forward(&(th + d)) - model.forward(&(th - d))) / (2.0 * h);
            assert!((fd - j.column(col)).abs().max() < 1e-8);
        }
        assert!((j.determinant() + model.l1 * model.l2 * th[1].cos()).abs() < 1e-12);
    }
}
