//! A command log: an operator's inputs with the tick each arrives before, one JSON object a
//! line. The same log gives the same session in process (`rehab sim --teleop-log`) and across
//! the process group in lockstep (`rehab launch --mode lockstep --teleop-log`), bit for bit
//! (TELEOP.md A1.4):
//!
//! ```text
//! {"input":"grant","tick":100,"lease":1,"mode":"replace"}
//! {"input":"target","tick":120,"lease":1,"seq":1,"point":[0.2,0.3]}
//! {"input":"twist","tick":140,"lease":1,"seq":2,"linear":[0.05,0.0,0.0]}
//! {"input":"joint_jog","tick":160,"lease":1,"seq":3,"names":["shoulder"],"velocities":[0.1]}
//! {"input":"end","tick":200,"lease":1,"seq":4}
//! {"input":"lease_ended","tick":900,"reason":"expired"}
//! {"input":"hand_back","tick":1500}
//! ```

use serde::{Deserialize, Serialize};

use crate::robot::Vec2;

use super::arbiter::{Grant, GuidanceMode};
use super::command::{Frame, JointName, Motion, Source, TeleopCommand};
use super::stage::{LeaseEnd, TeleopInput};

/// The longest log a lockstep run takes (the controller's inbox holds it whole).
pub const MAX_LOG_ENTRIES: usize = 4096;

/// A guidance mode as a log names it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ModeName {
    /// [`GuidanceMode::Replace`].
    Replace,
    /// [`GuidanceMode::Overlay`].
    Overlay,
}

/// A lease's end as a log names it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EndName {
    /// [`LeaseEnd::Released`].
    Released,
    /// [`LeaseEnd::Expired`].
    Expired,
    /// [`LeaseEnd::Revoked`].
    Revoked,
    /// [`LeaseEnd::ClientLost`].
    ClientLost,
    /// [`LeaseEnd::Stopped`].
    Stopped,
}

/// One line of a log.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "input", rename_all = "snake_case", deny_unknown_fields)]
pub enum LogEntry {
    /// A lease granted.
    Grant {
        /// Arrives before this tick.
        tick: u64,
        /// The lease id.
        lease: u64,
        /// Its mode.
        mode: ModeName,
    },
    /// The lease ended.
    LeaseEnded {
        /// Arrives before this tick.
        tick: u64,
        /// Why.
        reason: EndName,
    },
    /// The session resumed: hand back.
    HandBack {
        /// Arrives before this tick.
        tick: u64,
    },
    /// Go to a point.
    Target {
        /// Arrives before this tick.
        tick: u64,
        /// Its lease.
        lease: u64,
        /// Its seq.
        seq: u64,
        /// The point (x, y), m.
        point: [f64; 2],
    },
    /// Move at a velocity.
    Twist {
        /// Arrives before this tick.
        tick: u64,
        /// Its lease.
        lease: u64,
        /// Its seq.
        seq: u64,
        /// linear x, y, z.
        linear: [f64; 3],
        /// angular x, y, z.
        #[serde(default)]
        angular: [f64; 3],
    },
    /// Turn joints.
    JointJog {
        /// Arrives before this tick.
        tick: u64,
        /// Its lease.
        lease: u64,
        /// Its seq.
        seq: u64,
        /// Joint names.
        names: Vec<String>,
        /// Their velocities.
        velocities: Vec<f64>,
    },
    /// The stream ended.
    End {
        /// Arrives before this tick.
        tick: u64,
        /// Its lease.
        lease: u64,
        /// Its seq.
        seq: u64,
    },
}

fn joint_name(n: &str) -> JointName {
    match n {
        "shoulder" => JointName::Shoulder,
        "elbow" => JointName::Elbow,
        _ => JointName::Unknown,
    }
}

/// A jog's motion: the first two names and their velocities (a name without one is NaN, so
/// refused); more than two names are refused whole.
fn jog(names: &[String], velocities: &[f64]) -> Motion {
    let mut n = [JointName::None; 2];
    let mut v = [0.0; 2];
    for (i, name) in names.iter().take(2).enumerate() {
        n[i] = joint_name(name);
        v[i] = velocities.get(i).copied().unwrap_or(f64::NAN);
    }
    Motion::JointJog {
        names: n,
        velocities: v,
        count: names.len().max(velocities.len()).min(3) as u8,
        displacements: false,
    }
}

impl LogEntry {
    /// The tick it arrives before.
    pub fn tick(&self) -> u64 {
        match *self {
            LogEntry::Grant { tick, .. }
            | LogEntry::LeaseEnded { tick, .. }
            | LogEntry::HandBack { tick }
            | LogEntry::Target { tick, .. }
            | LogEntry::Twist { tick, .. }
            | LogEntry::JointJog { tick, .. }
            | LogEntry::End { tick, .. } => tick,
        }
    }

    /// The stage's input.
    pub fn input(&self) -> TeleopInput {
        let command = |lease, seq, motion| {
            TeleopInput::Command(TeleopCommand {
                lease,
                seq,
                source: Source::Log,
                frame: Frame::Unstated,
                motion,
            })
        };
        match self {
            LogEntry::Grant { lease, mode, .. } => TeleopInput::Grant(Grant {
                lease: *lease,
                mode: match mode {
                    ModeName::Replace => GuidanceMode::Replace,
                    ModeName::Overlay => GuidanceMode::Overlay,
                },
            }),
            LogEntry::LeaseEnded { reason, .. } => TeleopInput::LeaseEnded(match reason {
                EndName::Released => LeaseEnd::Released,
                EndName::Expired => LeaseEnd::Expired,
                EndName::Revoked => LeaseEnd::Revoked,
                EndName::ClientLost => LeaseEnd::ClientLost,
                EndName::Stopped => LeaseEnd::Stopped,
            }),
            LogEntry::HandBack { .. } => TeleopInput::HandBack,
            LogEntry::Target {
                lease, seq, point, ..
            } => command(
                *lease,
                *seq,
                Motion::Target {
                    point: Vec2::new(point[0], point[1]),
                    z: 0.0,
                },
            ),
            LogEntry::Twist {
                lease,
                seq,
                linear,
                angular,
                ..
            } => command(
                *lease,
                *seq,
                Motion::Twist {
                    linear: *linear,
                    angular: *angular,
                },
            ),
            LogEntry::JointJog {
                lease,
                seq,
                names,
                velocities,
                ..
            } => command(*lease, *seq, jog(names, velocities)),
            LogEntry::End { lease, seq, .. } => command(*lease, *seq, Motion::End),
        }
    }
}

/// A log read whole: entries in tick order.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct TeleopLog {
    /// (tick, input), ticks never decreasing.
    pub entries: Vec<(u64, TeleopInput)>,
}

impl TeleopLog {
    /// Parses a log's text; an error names the line and what is wrong with it.
    pub fn parse(text: &str) -> Result<TeleopLog, String> {
        let mut entries = Vec::new();
        let mut last = 0;
        for (i, line) in text.lines().enumerate() {
            let line = line.trim();
            if line.is_empty() || line.starts_with('#') {
                continue;
            }
            let e: LogEntry =
                serde_json::from_str(line).map_err(|e| format!("line {}: {e}", i + 1))?;
            if e.tick() < last {
                return Err(format!(
                    "line {}: tick {} comes before the previous line's {last}: a log is in tick order",
                    i + 1,
                    e.tick()
                ));
            }
            last = e.tick();
            entries.push((e.tick(), e.input()));
        }
        if entries.len() > MAX_LOG_ENTRIES {
            return Err(format!(
                "{} entries: a log holds at most {MAX_LOG_ENTRIES}",
                entries.len()
            ));
        }
        Ok(TeleopLog { entries })
    }

    /// Reads and parses a log file; an error names the file.
    pub fn load(path: &std::path::Path) -> Result<TeleopLog, String> {
        let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
        TeleopLog::parse(&text).map_err(|e| format!("{}: {e}", path.display()))
    }
}
