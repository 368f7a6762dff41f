//! The `[ros2]` table of `robot_pc.toml` (opt-in): the supervisor's telemetry also publishes
//! the arm as a ROS 2 node over rmw_zenoh (`rehab_telemetry::ros2`), so that `ros2 topic echo`
//! and rviz2 read it with no package of ours. Absent: nothing of ROS 2 is declared.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::check::{Check, ConfigError};

/// The highest ROS 2 domain id (`ROS_DOMAIN_ID`, REP 2000: 0–232 on Linux).
pub const MAX_DOMAIN_ID: u32 = 232;

/// The `[ros2]` table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Ros2Config {
    /// The ROS 2 domain (`ROS_DOMAIN_ID` of the ROS 2 side), 0–232.
    #[serde(default)]
    pub domain_id: u32,
    /// The node's namespace, absolute (`/robot1`); absent: `/<robot_id>`. Its topics are
    /// `<namespace>/joint_states` and `<namespace>/patient_torque`; the frames go on `/tf`.
    #[serde(default)]
    pub namespace: Option<String>,
    /// The node's name.
    #[serde(default = "default_node_name")]
    pub node_name: String,
    /// How often the joint states and frames go out (every n-th tick, n = the control rate
    /// over this, rounded); at most the control rate.
    #[serde(default = "default_publish_rate_hz")]
    pub publish_rate_hz: f64,
}

fn default_node_name() -> String {
    "rehab_arm".into()
}

fn default_publish_rate_hz() -> f64 {
    100.0
}

impl Default for Ros2Config {
    /// The table with every field at its default (domain 0, `/<robot_id>`, 100 Hz).
    fn default() -> Ros2Config {
        Ros2Config {
            domain_id: 0,
            namespace: None,
            node_name: default_node_name(),
            publish_rate_hz: default_publish_rate_hz(),
        }
    }
}

impl Ros2Config {
    /// The namespace the node runs in: the configured one, or `/<robot_id>`.
    pub fn namespace_for(&self, robot_id: &str) -> String {
        self.namespace
            .clone()
            .unwrap_or_else(|| format!("/{robot_id}"))
    }

    /// Publish every this many ticks (at least 1).
    pub fn decimation(&self, control_period_s: f64) -> u64 {
        let n = (1.0 / (self.publish_rate_hz * control_period_s)).round();
        if n.is_finite() && n >= 1.0 {
            n as u64
        } else {
            1
        }
    }

    /// Checks the table against its rules and the session's control period.
    pub fn validate(&self, file: &Path, control_period_s: f64) -> Result<(), ConfigError> {
        let c = Check { file };
        if self.domain_id > MAX_DOMAIN_ID {
            return Err(c.err(
                "ros2.domain_id",
                &format!("must be 0–{MAX_DOMAIN_ID}, got {}", self.domain_id),
            ));
        }
        if let Some(ns) = &self.namespace {
            ros_name_rule(ns, true).map_err(|rule| c.err("ros2.namespace", &rule))?;
        }
        ros_name_rule(&self.node_name, false).map_err(|rule| c.err("ros2.node_name", &rule))?;
        c.positive("ros2.publish_rate_hz", self.publish_rate_hz)?;
        let control_rate_hz = 1.0 / control_period_s;
        if self.publish_rate_hz > control_rate_hz {
            return Err(c.err(
                "ros2.publish_rate_hz",
                &format!("must be at most the control rate ({control_rate_hz} Hz)"),
            ));
        }
        Ok(())
    }
}

/// ROS 2's rules for a node name (one token) or an absolute namespace (`/`-separated tokens):
/// a token is letters, digits and `_`, not starting with a digit, with no `__`.
fn ros_name_rule(v: &str, namespace: bool) -> Result<(), String> {
    let tokens: Vec<&str> = if namespace {
        let Some(rest) = v.strip_prefix('/') else {
            return Err(format!("must be absolute (start with '/'), got {v:?}"));
        };
        if rest.is_empty() {
            return Ok(());
        }
        rest.split('/').collect()
    } else {
        vec![v]
    };
    if v.len() > 64 {
        return Err(format!("must be at most 64 characters, got {v:?}"));
    }
    for t in tokens {
        let ok = !t.is_empty()
            && !t.starts_with(|ch: char| ch.is_ascii_digit())
            && !t.contains("__")
            && t.chars().all(|ch| ch.is_ascii_alphanumeric() || ch == '_');
        if !ok {
            return Err(format!(
                "each name in it must be letters, digits and '_', not start with a digit and \
                 hold no '__' (ROS 2's rules), got {v:?}"
            ));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config() -> Ros2Config {
        Ros2Config::default()
    }

    #[test]
    fn the_defaults_validate_and_name_the_robot_s_namespace() {
        let c = config();
        c.validate(Path::new("robot_pc.toml"), 0.001).unwrap();
        assert_eq!(c.namespace_for("robot1"), "/robot1");
        assert_eq!(c.decimation(0.001), 10);
        assert_eq!(c.decimation(0.002), 5);
    }

    #[test]
    fn each_rule_names_its_field() {
        let f = Path::new("robot_pc.toml");
        type Break = fn(&mut Ros2Config);
        let cases: [(&str, Break); 6] = [
            ("ros2.domain_id", |c| c.domain_id = 233),
            ("ros2.namespace", |c| c.namespace = Some("robot1".into())),
            ("ros2.namespace", |c| c.namespace = Some("/a//b".into())),
            ("ros2.node_name", |c| c.node_name = "9arm".into()),
            ("ros2.publish_rate_hz", |c| c.publish_rate_hz = 0.0),
            ("ros2.publish_rate_hz", |c| c.publish_rate_hz = 2000.0),
        ];
        for (field, break_it) in cases {
            let mut c = config();
            break_it(&mut c);
            let e = c.validate(f, 0.001).unwrap_err();
            assert_eq!(e.field, field, "{e}");
        }
        let mut c = config();
        c.namespace = Some("/clinic_a/robot1".into());
        c.validate(f, 0.001).unwrap();
    }
}
