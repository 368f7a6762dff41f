//! Recursive least squares for the adaptive impedance, paper eqs. 34–36, per joint.
//!
//! `σ̂(t) = σ̂(t−1) + J(t)[y − φᵀσ̂(t−1)]`, `J = βφ/(λ + φᵀβφ)`, `β = (I − Jφᵀ)β/λ`, with
//! ERRATA's corrected regressor **φ = [ė, e]ᵀ** so that σ̂ = [D̂, K̂]ᵀ (the paper swaps the order),
//! target y = τ̂_h,i, β(0) = β0·I (β0 = 10⁴), σ̂(0) = 0. λ = 1 (no forgetting) and no projection
//! are the paper's; a forgetting factor λ < 1 and projection onto D̂, K̂ ≥ 0 are options.

use serde::{Deserialize, Serialize};

use crate::robot::{Mat2, Vec2};
use rehab_wire::check::{Check, ConfigError};

/// Optional constraint on the RLS estimates.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RlsProjection {
    /// Faithful to the paper: D̂ and K̂ may go negative.
    None,
    /// Project D̂, K̂ onto ≥ 0 after every update (a passive impedance).
    NonNegative,
}

/// HAIPC's recursive least squares (eqs. 34–36).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RlsConfig {
    /// The covariance P_0 = this · I at the start.
    pub initial_covariance: f64,
    /// λ in (0, 1]: how fast old samples are forgotten (1: never).
    pub forgetting_factor: f64,
    /// An optional constraint on D̂ and K̂.
    pub projection: RlsProjection,
}

impl RlsConfig {
    /// The rules of `[rls]`.
    pub(crate) fn validate(&self, c: &Check) -> Result<(), ConfigError> {
        c.positive("rls.initial_covariance", self.initial_covariance)?;
        if !(self.forgetting_factor > 0.0 && self.forgetting_factor <= 1.0) {
            return Err(c.err("rls.forgetting_factor", "must be in (0, 1]"));
        }
        Ok(())
    }
}

/// One joint's RLS (eqs. 34–36) over the regressor φ = [ė, e]ᵀ.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rls2 {
    /// σ̂ = [D̂, K̂].
    pub sigma: Vec2,
    /// The covariance β.
    pub beta: Mat2,
    pub(crate) lambda: f64,
    pub(crate) projection: RlsProjection,
}

impl Rls2 {
    /// The RLS at σ̂ = 0 and β = β0·I.
    pub fn new(c: &RlsConfig) -> Rls2 {
        Rls2 {
            sigma: Vec2::zeros(),
            beta: Mat2::identity() * c.initial_covariance,
            lambda: c.forgetting_factor,
            projection: c.projection,
        }
    }

    /// One update with regressor φ = [ė, e] and target y; returns σ̂ = [D̂, K̂].
    pub fn update(&mut self, phi: &Vec2, y: f64) -> Vec2 {
        let beta_phi = self.beta * phi;
        let denom = self.lambda + phi.dot(&beta_phi);
        let gain = beta_phi / denom;
        let residual = y - phi.dot(&self.sigma);
        let sigma = self.sigma + gain * residual;
        let beta = (self.beta - gain * beta_phi.transpose()) / self.lambda;
        // A non-finite input must not poison the estimator's memory: keep the last good state.
        if sigma.iter().all(|v| v.is_finite()) && beta.iter().all(|v| v.is_finite()) {
            self.sigma = sigma;
            // Keep β exactly symmetric against round-off.
            self.beta = (beta + beta.transpose()) * 0.5;
        }
        if self.projection == RlsProjection::NonNegative {
            self.sigma = self.sigma.map(|v| v.max(0.0));
        }
        self.sigma
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn config(lambda: f64, projection: RlsProjection) -> RlsConfig {
        RlsConfig {
            initial_covariance: 1e4,
            forgetting_factor: lambda,
            projection,
        }
    }

    #[test]
    fn converges_to_known_damping_and_stiffness_under_noise() {
        let (d, k) = (3.5, 42.0);
        let mut rls = Rls2::new(&config(1.0, RlsProjection::None));
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        for i in 0..5000 {
            let t = i as f64 * 1e-3;
            let e = 0.05 * (3.0 * t).sin() + 0.02 * (11.0 * t).cos();
            let e_dot = 0.15 * (3.0 * t).cos() - 0.22 * (11.0 * t).sin();
            let noise: f64 = rng.gen_range(-0.05..0.05);
            rls.update(&Vec2::new(e_dot, e), d * e_dot + k * e + noise);
        }
        assert!((rls.sigma[0] - d).abs() < 0.05 * d, "D̂ = {}", rls.sigma[0]);
        assert!((rls.sigma[1] - k).abs() < 0.01 * k, "K̂ = {}", rls.sigma[1]);
    }

    #[test]
    fn forgetting_tracks_a_change_and_projection_keeps_estimates_non_negative() {
        let mut rls = Rls2::new(&config(0.995, RlsProjection::None));
        let mut proj = Rls2::new(&config(1.0, RlsProjection::NonNegative));
        for i in 0..8000 {
            let t = i as f64 * 1e-3;
            let (d, k) = if t < 4.0 { (2.0, 20.0) } else { (5.0, 60.0) };
            let e = 0.05 * (3.0 * t).sin();
            let e_dot = 0.15 * (3.0 * t).cos();
            rls.update(&Vec2::new(e_dot, e), d * e_dot + k * e);
            proj.update(&Vec2::new(e_dot, e), -2.0 * e_dot - 20.0 * e);
        }
        assert!(
            (rls.sigma - Vec2::new(5.0, 60.0)).norm() < 0.1,
            "{}",
            rls.sigma
        );
        assert!(proj.sigma.iter().all(|&v| v >= 0.0), "{}", proj.sigma);
    }

    #[test]
    fn a_nan_sample_does_not_poison_the_estimate() {
        let mut rls = Rls2::new(&config(1.0, RlsProjection::None));
        rls.update(&Vec2::new(0.1, 0.2), 1.0);
        let before = rls;
        rls.update(&Vec2::new(f64::NAN, 0.2), 1.0);
        assert_eq!(rls.sigma, before.sigma);
        assert!(rls.sigma.iter().all(|v| v.is_finite()));
    }
}
