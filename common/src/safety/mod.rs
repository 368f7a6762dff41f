//! Safety limits, defined once and used twice: the controller shapes its command with them
//! ([`TorqueShaper`]) and the plant enforces them again ([`crate::plant`]), so one bug cannot
//! bypass both. The limits are not part of the paper's method (PARAMETERS.md).
//!
//! Failure semantics are types: [`StopReason`] says why a protective stop happened, and
//! [`LimitFlags`] which limit shaped a command. [`deadline`] is the plant's wall-clock deadline
//! decision within a tick, as a pure function of the times it is given.

pub mod deadline;

use serde::{Deserialize, Serialize};

// The stop reasons and fault codes are wire codes, below the samples; re-exported here.
pub use rehab_wire::codes::{
    ControllerFault, EstimatorFault, LimitFlags, SequenceFault, StopReason,
};

use crate::robot::Vec2;

/// Safety limits (not part of the paper's method; PARAMETERS.md).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LimitsConfig {
    /// The largest motor torque per joint, N·m.
    pub torque_limit_nm: [f64; 2],
    /// The largest change of the motor torque, N·m/s (shaped per tick).
    pub torque_rate_limit_nm_per_s: f64,
    /// The joint speed beyond which the plant stops, rad/s.
    pub joint_speed_limit_rad_s: f64,
    /// End point must stay inside this box (and the reachable annulus).
    pub workspace_x_m: [f64; 2],
    /// The end point's allowed y range, m.
    pub workspace_y_m: [f64; 2],
    /// Joint damping applied in protective stop (τ = −D θ̇).
    pub protective_stop_damping_nms_per_rad: f64,
    /// A missing command is replaced by the last one for at most this long.
    pub command_hold_time_s: f64,
}

/// The safety limits as the controller's shaping and the plant's enforcement use them
/// ([`LimitsConfig`], one field each).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Limits {
    /// The largest motor torque per joint, N·m.
    pub torque_nm: Vec2,
    /// The largest change of the motor torque, N·m/s.
    pub torque_rate_nm_per_s: f64,
    /// Beyond this joint speed the plant stops, rad/s.
    pub joint_speed_rad_s: f64,
    /// The end point's allowed x range, m.
    pub workspace_x_m: [f64; 2],
    /// The end point's allowed y range, m.
    pub workspace_y_m: [f64; 2],
    /// The joint damping of a protective stop, N·m·s/rad.
    pub protective_stop_damping: f64,
    /// How long a missing command may be replaced by the last one, s.
    pub command_hold_time_s: f64,
}

impl Limits {
    /// The limits of a limits file.
    pub fn new(c: &LimitsConfig) -> Limits {
        Limits {
            torque_nm: Vec2::new(c.torque_limit_nm[0], c.torque_limit_nm[1]),
            torque_rate_nm_per_s: c.torque_rate_limit_nm_per_s,
            joint_speed_rad_s: c.joint_speed_limit_rad_s,
            workspace_x_m: c.workspace_x_m,
            workspace_y_m: c.workspace_y_m,
            protective_stop_damping: c.protective_stop_damping_nms_per_rad,
            command_hold_time_s: c.command_hold_time_s,
        }
    }

    /// Clamps to the torque limit and the rate limit against `prev`. Finite for any input: a
    /// non-finite `prev` counts as 0, and a non-finite wish holds `prev` (the plant stops on
    /// a non-finite command before it shapes one; this keeps the function total).
    pub fn shape(&self, desired: &Vec2, prev: &Vec2, dt: f64) -> (Vec2, LimitFlags) {
        let mut flags = 0u8;
        let max_step = self.torque_rate_nm_per_s * dt;
        let prev = prev.map(|p| if p.is_finite() { p } else { 0.0 });
        let mut out = *desired;
        for j in 0..2 {
            if !out[j].is_finite() {
                out[j] = prev[j];
                flags |= LimitFlags::TORQUE_RATE;
            }
            let lo = prev[j] - max_step;
            let hi = prev[j] + max_step;
            if out[j] < lo || out[j] > hi {
                out[j] = out[j].clamp(lo, hi);
                flags |= LimitFlags::TORQUE_RATE;
            }
            let lim = self.torque_nm[j];
            if out[j].abs() > lim {
                out[j] = out[j].clamp(-lim, lim);
                flags |= LimitFlags::TORQUE;
            }
        }
        (out, LimitFlags(flags))
    }

    /// The first state limit violated, if any; `p` is the end point p(θ).
    pub fn check_state(&self, p: &Vec2, theta: &Vec2, theta_dot: &Vec2) -> Option<StopReason> {
        if !(theta
            .iter()
            .chain(theta_dot.iter())
            .chain(p.iter())
            .all(|v| v.is_finite()))
        {
            return Some(StopReason::NonFiniteState);
        }
        for j in 0..2 {
            if theta_dot[j].abs() > self.joint_speed_rad_s {
                return Some(StopReason::JointSpeedLimit { joint: j as u8 });
            }
        }
        let inside = p[0] >= self.workspace_x_m[0]
            && p[0] <= self.workspace_x_m[1]
            && p[1] >= self.workspace_y_m[0]
            && p[1] <= self.workspace_y_m[1];
        if !inside {
            return Some(StopReason::WorkspaceLimit);
        }
        None
    }

    /// Protective-stop torque: joint damping, within the torque limit; zero for a joint whose
    /// speed is not finite (never a non-finite torque).
    pub fn stop_torque(&self, theta_dot: &Vec2) -> Vec2 {
        let speed = theta_dot.map(|w| if w.is_finite() { w } else { 0.0 });
        let tau = -speed * self.protective_stop_damping;
        Vec2::new(
            tau[0].clamp(-self.torque_nm[0], self.torque_nm[0]),
            tau[1].clamp(-self.torque_nm[1], self.torque_nm[1]),
        )
    }
}

/// The deadline policy (ARCHITECTURE.md, libfranka's contract): a missing command is replaced
/// by the last one for at most `hold_ticks`; one more miss expires it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CommandWatchdog {
    hold_ticks: u64,
    missed_in_row: u64,
    last: Vec2,
    /// Ticks without their command since the start (held or expired).
    pub missed_total: u64,
}

/// What the watchdog says about one tick's command.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum WatchdogVerdict {
    /// The command came: apply this torque.
    Fresh(Vec2),
    /// It did not, and the hold time is not over: apply the last torque again.
    Held(Vec2),
    /// It did not, past the hold time: stop.
    Expired,
}

impl CommandWatchdog {
    /// A watchdog that holds for `hold_time_s` at the control period `dt`.
    pub fn new(hold_time_s: f64, dt: f64) -> CommandWatchdog {
        CommandWatchdog {
            hold_ticks: (hold_time_s / dt).round() as u64,
            missed_in_row: 0,
            last: Vec2::zeros(),
            missed_total: 0,
        }
    }

    /// How many ticks in a row a command may be held.
    pub fn hold_ticks(&self) -> u64 {
        self.hold_ticks
    }

    /// The verdict for one tick, given its command if it came.
    pub fn on_tick(&mut self, command: Option<Vec2>) -> WatchdogVerdict {
        match command {
            Some(tau) => {
                self.missed_in_row = 0;
                self.last = tau;
                WatchdogVerdict::Fresh(tau)
            }
            None => {
                self.missed_in_row += 1;
                self.missed_total += 1;
                if self.missed_in_row > self.hold_ticks {
                    WatchdogVerdict::Expired
                } else {
                    WatchdogVerdict::Held(self.last)
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rehab_wire::codes::DriverError;

    #[test]
    fn stop_reasons_round_trip_through_their_wire_form() {
        for r in [
            StopReason::CommandTimeout,
            StopReason::NonFiniteCommand { joint: 1 },
            StopReason::ControllerFault { fault: 3 },
            StopReason::NonFiniteState,
            StopReason::JointSpeedLimit { joint: 0 },
            StopReason::WorkspaceLimit,
            StopReason::Commanded,
            StopReason::StageFailure,
            StopReason::HardwareEstop,
            StopReason::SupervisorLost,
            StopReason::Terminated,
            StopReason::Driver(DriverError::DriveFault {
                joint: 1,
                node: 127,
                code: 0x2310,
            }),
            StopReason::Driver(DriverError::DriveLost { joint: 0, node: 1 }),
            StopReason::Driver(DriverError::FeedbackLost { joint: 1, node: 2 }),
            StopReason::Driver(DriverError::DriveDisabled {
                joint: 0,
                node: 3,
                statusword: 0x0250,
            }),
            StopReason::Driver(DriverError::Bus),
        ] {
            let (c, d, w) = r.encode();
            assert_eq!(StopReason::decode(c, d, w), Some(r));
        }
        assert_eq!(StopReason::decode(0, 0, 0), None);
        assert_eq!(StopReason::decode(200, 0, 0), None);
    }

    #[test]
    fn watchdog_holds_for_the_hold_time_then_expires() {
        let mut w = CommandWatchdog::new(0.020, 0.001);
        assert_eq!(
            w.on_tick(Some(Vec2::new(1.0, 2.0))),
            WatchdogVerdict::Fresh(Vec2::new(1.0, 2.0))
        );
        for _ in 0..20 {
            assert_eq!(w.on_tick(None), WatchdogVerdict::Held(Vec2::new(1.0, 2.0)));
        }
        assert_eq!(w.on_tick(None), WatchdogVerdict::Expired);
    }

    #[test]
    fn the_limit_functions_are_finite_for_any_input() {
        let lim = Limits {
            torque_nm: Vec2::new(10.0, 5.0),
            torque_rate_nm_per_s: 1000.0,
            joint_speed_rad_s: 3.0,
            workspace_x_m: [0.0, 1.0],
            workspace_y_m: [0.0, 1.0],
            protective_stop_damping: 0.5,
            command_hold_time_s: 0.02,
        };
        let bad = [
            f64::NAN,
            f64::INFINITY,
            f64::NEG_INFINITY,
            1e300,
            -1e300,
            0.0,
        ];
        for &a in &bad {
            for &b in &bad {
                let (t, _) = lim.shape(&Vec2::new(a, b), &Vec2::new(b, a), 1e-3);
                assert!(t.iter().all(|v| v.is_finite()), "shape({a}, {b}) = {t:?}");
                assert!(t[0].abs() <= 10.0 && t[1].abs() <= 5.0);
                let s = lim.stop_torque(&Vec2::new(a, b));
                assert!(
                    s.iter().all(|v| v.is_finite()),
                    "stop_torque({a}, {b}) = {s:?}"
                );
                assert!(s[0].abs() <= 10.0 && s[1].abs() <= 5.0);
            }
        }
        // A non-finite wish holds the last torque.
        let (t, f) = lim.shape(&Vec2::new(f64::NAN, 1.0), &Vec2::new(0.4, 1.0), 1e-3);
        assert_eq!(t, Vec2::new(0.4, 1.0));
        assert!(f.has(LimitFlags::TORQUE_RATE));
    }

    #[test]
    fn shaping_clamps_rate_then_magnitude() {
        let lim = Limits {
            torque_nm: Vec2::new(10.0, 5.0),
            torque_rate_nm_per_s: 1000.0,
            joint_speed_rad_s: 3.0,
            workspace_x_m: [0.0, 1.0],
            workspace_y_m: [0.0, 1.0],
            protective_stop_damping: 0.5,
            command_hold_time_s: 0.02,
        };
        let (t, f) = lim.shape(&Vec2::new(3.0, -0.5), &Vec2::zeros(), 1e-3);
        assert_eq!(t, Vec2::new(1.0, -0.5));
        assert!(f.has(LimitFlags::TORQUE_RATE) && !f.has(LimitFlags::TORQUE));
        let (t, f) = lim.shape(&Vec2::new(9.0, 5.6), &Vec2::new(9.5, 5.0), 1e-3);
        assert_eq!(t, Vec2::new(9.0, 5.0));
        assert!(f.has(LimitFlags::TORQUE));
    }
}
