//! The `[teleop]` table of the robot PC's config (TELEOP.md §0, "Default parameters"): every
//! bound the robot enforces on a remote operator, whatever the clinic sends. Units are in the
//! names; each field is checked at load, an error naming the file, the field and the rule.

use std::path::Path;

use rehab_wire::check::{Check, ConfigError};
use serde::{Deserialize, Serialize};

/// How a velocity command's numbers are read (MoveIt Servo's `command_in_type`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CommandInType {
    /// m/s and rad/s.
    SpeedUnits,
    /// [−1, 1], scaled by `linear_scale_m_per_s` and `joint_scale_rad_per_s`.
    Unitless,
}

/// What the robot does once a lease is lost (expired, revoked, the clinic gone).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LostAction {
    /// Hold, and the session pauses: resuming needs an explicit Resume.
    Pause,
    /// Hold, then blend (minimum jerk) back to the re-phased exercise.
    HandBack,
}

/// The robot's bounds on remote guidance, `[teleop]` in `robot_pc.toml`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TeleopConfig {
    /// The per-robot switch: whether a remote operator may guide this arm at all.
    pub remote_guidance_allowed: bool,
    /// A stream silent this long (judged by arrival on the robot's clock) holds.
    pub incoming_command_timeout_s: f64,
    /// A lease not renewed (by a command or a renew) within this long expires.
    pub lease_ttl_s: f64,
    /// How velocity commands are read.
    pub command_in_type: CommandInType,
    /// The end point's top speed v_max (and `unitless`'s scale), m/s.
    pub linear_scale_m_per_s: f64,
    /// A joint jog's top speed per joint (and `unitless`'s scale), rad/s.
    pub joint_scale_rad_per_s: f64,
    /// The end point's top acceleration a_max, m/s².
    pub max_acceleration_m_per_s2: f64,
    /// The end point's top jerk, m/s³.
    pub max_jerk_m_per_s3: f64,
    /// The arm's joint ranges [[shoulder min, max], [elbow min, max]], rad.
    pub joint_limits_rad: [[f64; 2]; 2],
    /// Teleop keeps this far inside each joint range, rad.
    pub joint_limit_margin_rad: f64,
    /// The teleop workspace is the limits box ∩ the reachable annulus, shrunk this much, m.
    pub workspace_shrink_m: f64,
    /// κ(J) above which motion toward the singularity slows (MoveIt Servo's default 17).
    pub lower_singularity_threshold: f64,
    /// κ(J) at which motion toward the singularity stops (MoveIt Servo's default 30).
    pub hard_stop_singularity_threshold: f64,
    /// Motion away from the singularity slows only beyond the thresholds times this.
    pub leaving_singularity_threshold_multiplier: f64,
    /// Overlay mode: the largest offset on the exercise, m.
    pub overlay_offset_max_m: f64,
    /// Overlay mode: the offset fades with this time constant once the stream stops, s.
    pub overlay_fade_tau_s: f64,
    /// What a lost lease leads to.
    pub lost_action: LostAction,
    /// The hand-back's move to the exercise's path (longer if the distance needs it), s.
    pub hand_back_s: f64,
    /// Then the exercise's clock ramps from standstill to its pace over this long, s.
    pub hand_back_ramp_s: f64,
    /// Grant the ROS 2 ingress (which knows no lease) a standing lease that any other
    /// operator's acquire or a Stop revokes.
    pub ros2_standing_lease: bool,
    /// A teleop payload longer than this is dropped unread, bytes.
    pub max_command_bytes: usize,
    /// A Foxglove client streaming slower than this is told to raise its rate, Hz.
    pub min_stream_rate_hz: f64,
}

impl Default for TeleopConfig {
    /// TELEOP.md's defaults, with remote guidance switched off: a robot allows it only when
    /// its own config says so.
    fn default() -> TeleopConfig {
        TeleopConfig {
            remote_guidance_allowed: false,
            incoming_command_timeout_s: 0.1,
            lease_ttl_s: 1.0,
            command_in_type: CommandInType::SpeedUnits,
            linear_scale_m_per_s: 0.10,
            joint_scale_rad_per_s: 0.5,
            max_acceleration_m_per_s2: 1.0,
            max_jerk_m_per_s3: 1000.0,
            joint_limits_rad: [[-1.75, 1.75], [-1.57, 1.57]],
            joint_limit_margin_rad: 0.1,
            workspace_shrink_m: 0.010,
            lower_singularity_threshold: 17.0,
            hard_stop_singularity_threshold: 30.0,
            leaving_singularity_threshold_multiplier: 2.0,
            overlay_offset_max_m: 0.030,
            overlay_fade_tau_s: 0.5,
            lost_action: LostAction::Pause,
            hand_back_s: 2.0,
            hand_back_ramp_s: 1.0,
            ros2_standing_lease: false,
            max_command_bytes: 1024,
            min_stream_rate_hz: 20.0,
        }
    }
}

impl TeleopConfig {
    /// Checks the table's own rules (the workspace's, against the arm and the limits, are
    /// checked when the stage is built: [`super::workspace::TeleopWorkspace::new`]).
    pub fn validate(&self, file: &Path, control_period_s: f64) -> Result<(), ConfigError> {
        let c = Check { file };
        self.validate_positive(&c)?;
        self.validate_joints(&c)?;
        self.validate_timing(&c, control_period_s)?;
        self.validate_shaping(&c)
    }

    fn validate_positive(&self, c: &Check) -> Result<(), ConfigError> {
        let f = |name: &str| format!("teleop.{name}");
        for (name, v) in [
            (
                "incoming_command_timeout_s",
                self.incoming_command_timeout_s,
            ),
            ("lease_ttl_s", self.lease_ttl_s),
            ("linear_scale_m_per_s", self.linear_scale_m_per_s),
            ("joint_scale_rad_per_s", self.joint_scale_rad_per_s),
            ("max_acceleration_m_per_s2", self.max_acceleration_m_per_s2),
            ("max_jerk_m_per_s3", self.max_jerk_m_per_s3),
            ("workspace_shrink_m", self.workspace_shrink_m),
            ("overlay_offset_max_m", self.overlay_offset_max_m),
            ("overlay_fade_tau_s", self.overlay_fade_tau_s),
            ("hand_back_s", self.hand_back_s),
            ("hand_back_ramp_s", self.hand_back_ramp_s),
            ("min_stream_rate_hz", self.min_stream_rate_hz),
        ] {
            c.positive(&f(name), v)?;
        }
        Ok(())
    }

    fn validate_joints(&self, c: &Check) -> Result<(), ConfigError> {
        let f = |name: &str| format!("teleop.{name}");
        c.non_negative(&f("joint_limit_margin_rad"), self.joint_limit_margin_rad)?;
        for (i, joint) in ["shoulder", "elbow"].iter().enumerate() {
            c.ordered(
                &format!("teleop.joint_limits_rad[{i}] ({joint})"),
                self.joint_limits_rad[i],
            )?;
            let [lo, hi] = self.joint_limits_rad[i];
            if hi - lo <= 2.0 * self.joint_limit_margin_rad {
                return Err(c.err(
                    &f("joint_limit_margin_rad"),
                    &format!("leaves nothing of the {joint}'s range {lo}..{hi} rad"),
                ));
            }
        }
        Ok(())
    }

    fn validate_timing(&self, c: &Check, control_period_s: f64) -> Result<(), ConfigError> {
        let f = |name: &str| format!("teleop.{name}");
        let ticks = |s: f64| s / control_period_s;
        if ticks(self.incoming_command_timeout_s) < 5.0 || self.incoming_command_timeout_s > 2.0 {
            return Err(c.err(
                &f("incoming_command_timeout_s"),
                "must be between five control periods and 2 s",
            ));
        }
        if self.lease_ttl_s < 2.0 * self.incoming_command_timeout_s || self.lease_ttl_s > 60.0 {
            return Err(c.err(
                &f("lease_ttl_s"),
                "must be at least twice incoming_command_timeout_s and at most 60 s",
            ));
        }
        if self.linear_scale_m_per_s > 0.5 {
            return Err(c.err(
                &f("linear_scale_m_per_s"),
                "must be at most 0.5 m/s: a remote guide is slower than a therapist's hand",
            ));
        }
        if self.max_jerk_m_per_s3 * control_period_s < self.max_acceleration_m_per_s2 / 2.0 {
            return Err(c.err(
                &f("max_jerk_m_per_s3"),
                &format!(
                    "must let the acceleration reach its bound within two control periods (at least {} m/s³), or a halt overruns its time bound",
                    self.max_acceleration_m_per_s2 / (2.0 * control_period_s)
                ),
            ));
        }
        Ok(())
    }

    fn validate_shaping(&self, c: &Check) -> Result<(), ConfigError> {
        let f = |name: &str| format!("teleop.{name}");
        let (lo, hi) = (
            self.lower_singularity_threshold,
            self.hard_stop_singularity_threshold,
        );
        if !(lo.is_finite() && hi.is_finite() && 1.0 < lo && lo < hi && hi <= 1e3) {
            return Err(c.err(
                &f("hard_stop_singularity_threshold"),
                &format!("needs 1 < lower ({lo}) < hard stop ({hi}) ≤ 1000"),
            ));
        }
        let m = self.leaving_singularity_threshold_multiplier;
        if !(m.is_finite() && m >= 1.0) {
            return Err(c.err(
                &f("leaving_singularity_threshold_multiplier"),
                &format!("must be at least 1, got {m}"),
            ));
        }
        if self.overlay_offset_max_m > 0.1 {
            return Err(c.err(&f("overlay_offset_max_m"), "must be at most 0.1 m"));
        }
        if !(64..=65_536).contains(&self.max_command_bytes) {
            return Err(c.err(&f("max_command_bytes"), "must be 64 to 65,536 bytes"));
        }
        Ok(())
    }
}
