//! Error-based assist-as-needed with forgetting: Emken, Benitez, Sideris, Bobrow and
//! Reinkensmeyer, "Motor adaptation as a greedy optimization of error and effort",
//! J. Neurophysiol. 97:3997–4006 (2007). The robot's force on the next movement is
//! `F_{i+1} = f·F_i − g·x_i`: with a forgetting factor f < 1 the assistance fades wherever the
//! patient's own error x_i is small, and grows by g where it is not.
//!
//! Here in joint space, with this crate's error sign e = θ_r − θ (so −g·x becomes +g·e), and as a
//! function of where in the movement the hand is: one movement is one lap of the exercise, its
//! phase φ ∈ [0, 1) split into N bins, and for each bin b
//!
//! ```text
//! u_{i+1}(b) = f·u_i(b) + g·ē_i(b)        ē_i(b): movement i's mean error in bin b
//! τ = Kp e + Kd ė + u_i(φ)                u_i interpolated linearly between bin centres
//! ```
//!
//! The feedback is the compliant PD of `[assist_pd]` (the AAN controllers' fixed counterpart), on
//! θ_r itself: the AAN literature has no admittance. With f = 1 and g = 0, u stays zero and the
//! controller equals the compliant PD bit for bit (a test).
//!
//! Values the paper leaves to the robot (`[error_based_assist]` in `config/controllers.toml`):
//! f = 0.8 and g = Kp/2. Quasi-statically a constant deficit W then leaves the error
//! W/(Kp + g/(1 − f)) = W/(3.5 Kp), a 3.5th of the compliant PD's, the robot supplying 5/7 of W,
//! and each movement takes the assistance 70 % of the way to that (|f − g/Kp| = 0.3).

use serde::{Deserialize, Serialize};

use crate::control::law::ControlLaw;
use crate::control::law::{ImpedanceInput, ImpedanceOutput};
use crate::control::pd::Pd;
use crate::robot::Vec2;
use crate::trial_learning::{TrialLearner, MAX_BINS};
use rehab_wire::check::{Check, ConfigError};

/// `[error_based_assist]`: the law's parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ErrorBasedAssistConfig {
    /// f in (0, 1]: the share of a bin's assistance the next movement keeps (1: no forgetting).
    pub forgetting_factor: f64,
    /// g per joint: the assistance added per rad of the bin's mean error, N·m/rad.
    pub learning_gain_nm_per_rad: [f64; 2],
    /// N: phase bins per movement, 1 to [`MAX_BINS`], at most one per control tick of a lap.
    pub bins_per_movement: u32,
}

impl ErrorBasedAssistConfig {
    /// The rules, for a movement (lap) of `ticks_per_movement` control ticks.
    pub(crate) fn validate(&self, c: &Check, ticks_per_movement: f64) -> Result<(), ConfigError> {
        let at = |f: &str| format!("error_based_assist.{f}");
        if !(self.forgetting_factor > 0.0 && self.forgetting_factor <= 1.0) {
            return Err(c.err(
                &at("forgetting_factor"),
                "must be in (0, 1] (1: no forgetting)",
            ));
        }
        c.non_negative_pair(
            &at("learning_gain_nm_per_rad"),
            self.learning_gain_nm_per_rad,
        )?;
        let n = self.bins_per_movement;
        if n == 0 || n as usize > MAX_BINS {
            return Err(c.err(
                &at("bins_per_movement"),
                &format!("must be between 1 and {MAX_BINS}, got {n}"),
            ));
        }
        if f64::from(n) > ticks_per_movement {
            return Err(c.err(
                &at("bins_per_movement"),
                &format!(
                    "must be at most the control ticks of one movement ({ticks_per_movement:.0}), got {n}"
                ),
            ));
        }
        Ok(())
    }
}

/// AAN-E's assistance: a [`TrialLearner`] of the robot's force.
#[derive(Debug, Clone, PartialEq)]
pub struct ErrorBasedAssist {
    learner: TrialLearner,
    ticks_per_movement: f64,
}

impl ErrorBasedAssist {
    /// No assistance yet, for movements of `lap_s` at the control period `dt`.
    pub fn new(c: &ErrorBasedAssistConfig, lap_s: f64, dt: f64) -> ErrorBasedAssist {
        ErrorBasedAssist {
            learner: TrialLearner::new(
                c.forgetting_factor,
                Vec2::new(c.learning_gain_nm_per_rad[0], c.learning_gain_nm_per_rad[1]),
                c.bins_per_movement,
            ),
            ticks_per_movement: lap_s / dt,
        }
    }

    /// The assistance u_i(φ) at tick k, learning from this tick's error e = θ_r − θ.
    pub fn step(&mut self, tick: u64, e: &Vec2) -> Vec2 {
        self.learner.step(tick as f64 / self.ticks_per_movement, e)
    }
}

impl ControlLaw for ErrorBasedAssist {
    fn step(&mut self, x: &ImpedanceInput, pd: &Pd, _dt: f64) -> ImpedanceOutput {
        ImpedanceOutput::assisted(x, pd, ErrorBasedAssist::step(self, x.tick, &x.e))
    }

    fn clone_box(&self) -> Box<dyn ControlLaw> {
        Box::new(self.clone())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config(f: f64, g: f64, bins: u32) -> ErrorBasedAssistConfig {
        ErrorBasedAssistConfig {
            forgetting_factor: f,
            learning_gain_nm_per_rad: [g, g],
            bins_per_movement: bins,
        }
    }

    #[test]
    fn a_constant_error_is_learned_for_the_next_movement_and_forgotten_when_it_is_gone() {
        // 10 ticks a movement, 5 bins: a constant error of 0.1 rad in movement 0.
        let mut law = ErrorBasedAssist::new(&config(0.5, 2.0, 5), 10.0, 1.0);
        for k in 0..10 {
            assert_eq!(
                law.step(k, &Vec2::repeat(0.1)),
                Vec2::zeros(),
                "nothing learned yet"
            );
        }
        // Movement 1 applies g·ē = 0.2 N·m everywhere; no error now, so movement 2 gets f·0.2.
        for k in 10..20 {
            let u = law.step(k, &Vec2::zeros());
            assert!((u - Vec2::repeat(0.2)).norm() < 1e-15, "tick {k}: {u}");
        }
        for k in 20..30 {
            let u = law.step(k, &Vec2::zeros());
            assert!((u - Vec2::repeat(0.1)).norm() < 1e-15, "tick {k}: {u}");
        }
    }

    #[test]
    fn bad_parameters_are_refused_by_name() {
        let c = Check {
            file: std::path::Path::new("controllers.toml"),
        };
        let field = |cfg: ErrorBasedAssistConfig, ticks| cfg.validate(&c, ticks).unwrap_err().field;
        assert_eq!(
            field(config(1.5, 1.0, 10), 100.0),
            "error_based_assist.forgetting_factor"
        );
        assert_eq!(
            field(config(0.5, -1.0, 10), 100.0),
            "error_based_assist.learning_gain_nm_per_rad[0]"
        );
        assert_eq!(
            field(config(0.5, 1.0, 0), 100.0),
            "error_based_assist.bins_per_movement"
        );
        assert_eq!(
            field(config(0.5, 1.0, 150), 100.0),
            "error_based_assist.bins_per_movement"
        );
        assert!(config(0.5, 1.0, 100).validate(&c, 100.0).is_ok());
    }
}
