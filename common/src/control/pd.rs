//! Joint-space PD position controller, paper eq. 17: `τ_PD = Kp e + Kd ė`, per motor, on
//! `e = θ_d − θ` (ERRATA: the paper says "PID" with Cartesian gains, but reports per-joint PD
//! gains with Ki = 0). The gains are the GA's (eq. 18).

use serde::{Deserialize, Serialize};

use crate::robot::Vec2;
use rehab_wire::check::{Check, ConfigError};

/// The PD stage's gains (eq. 17), per joint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PdConfig {
    /// Proportional gains K_p, N·m/rad.
    pub kp_nm_per_rad: [f64; 2],
    /// Derivative gains K_d, N·m·s/rad.
    pub kd_nms_per_rad: [f64; 2],
}

impl PdConfig {
    /// The rules, for the section `at` (`pd`, or the AAN controllers' `assist_pd`).
    pub(crate) fn validate(&self, c: &Check, at: &str) -> Result<(), ConfigError> {
        c.non_negative_pair(&format!("{at}.kp_nm_per_rad"), self.kp_nm_per_rad)?;
        c.non_negative_pair(&format!("{at}.kd_nms_per_rad"), self.kd_nms_per_rad)
    }
}

/// The PD stage (eq. 17).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pd {
    /// K_p per joint, N·m/rad.
    pub kp: Vec2,
    /// K_d per joint, N·m·s/rad.
    pub kd: Vec2,
}

impl Pd {
    /// The PD of the config's gains.
    pub fn new(c: &PdConfig) -> Pd {
        Pd {
            kp: Vec2::new(c.kp_nm_per_rad[0], c.kp_nm_per_rad[1]),
            kd: Vec2::new(c.kd_nms_per_rad[0], c.kd_nms_per_rad[1]),
        }
    }

    /// `e` and `ė` are the tracking error and its rate.
    pub fn step(&self, e: &Vec2, e_dot: &Vec2) -> Vec2 {
        self.kp.component_mul(e) + self.kd.component_mul(e_dot)
    }
}
