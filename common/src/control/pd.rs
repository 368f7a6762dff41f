//! Joint-space PD position controller, paper eq. 17: `τ_PD = Kp e + Kd ė`, per motor, on
//! `e = θ_d − θ` (ERRATA: the paper says "PID" with Cartesian gains, but reports per-joint PD
//! gains with Ki = 0). The gains are the GA's (eq. 18).

use crate::config::PdConfig;
use crate::robot::Vec2;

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
