//! The teleop stage's inputs in their shared-memory form ([`TeleopSample`], the supervisor's to
//! the controller) and back. A sample the controller cannot read (an unknown code) becomes a
//! malformed command, refused and counted like any other; it never panics.

pub use rehab_wire::teleop::{frame, joint, kind, source, verdict, TeleopSample, TeleopVerdict};

use crate::robot::Vec2;

use super::arbiter::{Grant, GuidanceMode};
use super::command::{Frame, JointName, Malformed, Motion, Source, TeleopCommand};
use super::stage::{LeaseEnd, TeleopInput};

fn frame_code(f: Frame) -> u8 {
    match f {
        Frame::Unstated => frame::UNSTATED,
        Frame::Base => frame::BASE,
        Frame::Other => frame::OTHER,
    }
}

fn joint_code(j: JointName) -> u8 {
    match j {
        JointName::None => joint::NONE,
        JointName::Shoulder => joint::SHOULDER,
        JointName::Elbow => joint::ELBOW,
        JointName::Unknown => joint::UNKNOWN,
    }
}

fn joint_of(c: u8) -> JointName {
    match c {
        joint::NONE => JointName::None,
        joint::SHOULDER => JointName::Shoulder,
        joint::ELBOW => JointName::Elbow,
        _ => JointName::Unknown,
    }
}

/// The sample of an input, applied on arrival (`apply_tick` 0) unless a log sets it.
pub fn to_sample(input: &TeleopInput) -> TeleopSample {
    let mut s = TeleopSample::default();
    match *input {
        TeleopInput::Command(c) => {
            s.lease = c.lease;
            s.seq = c.seq;
            s.source = c.source as u8;
            s.frame = frame_code(c.frame);
            command_fields(&mut s, &c.motion);
        }
        TeleopInput::Grant(g) => {
            s.kind = kind::GRANT;
            s.lease = g.lease;
            s.code = g.mode as u8;
        }
        TeleopInput::LeaseEnded(e) => {
            s.kind = kind::LEASE_ENDED;
            s.code = e as u8;
        }
        TeleopInput::HandBack => s.kind = kind::HAND_BACK,
    }
    s
}

fn command_fields(s: &mut TeleopSample, m: &Motion) {
    match *m {
        Motion::Target { point, z } => {
            s.kind = kind::TARGET;
            s.values[..3].copy_from_slice(&[point[0], point[1], z]);
        }
        Motion::Twist { linear, angular } => {
            s.kind = kind::TWIST;
            s.values[..3].copy_from_slice(&linear);
            s.values[3..].copy_from_slice(&angular);
        }
        Motion::JointJog {
            names,
            velocities,
            count,
            displacements,
        } => {
            s.kind = kind::JOINT_JOG;
            s.values[..2].copy_from_slice(&velocities);
            s.joints = names.map(joint_code);
            s.joint_count = count;
            s.displacements = displacements as u8;
        }
        Motion::End => s.kind = kind::END,
        Motion::Malformed(Malformed::Oversize) => s.kind = kind::OVERSIZE,
        Motion::Malformed(Malformed::Undecodable) => s.kind = kind::UNDECODABLE,
    }
}

/// The input of a sample. Unknown codes give a malformed command (refused, counted).
pub fn from_sample(s: &TeleopSample) -> TeleopInput {
    let v = s.values;
    let motion = match s.kind {
        kind::GRANT => {
            return match GuidanceMode::from_code(s.code) {
                Some(mode) if s.lease != 0 => TeleopInput::Grant(Grant {
                    lease: s.lease,
                    mode,
                }),
                _ => malformed(s),
            }
        }
        kind::LEASE_ENDED => {
            return LeaseEnd::from_code(s.code)
                .map_or_else(|| malformed(s), TeleopInput::LeaseEnded)
        }
        kind::HAND_BACK => return TeleopInput::HandBack,
        kind::TARGET => Motion::Target {
            point: Vec2::new(v[0], v[1]),
            z: v[2],
        },
        kind::TWIST => Motion::Twist {
            linear: [v[0], v[1], v[2]],
            angular: [v[3], v[4], v[5]],
        },
        kind::JOINT_JOG => Motion::JointJog {
            names: s.joints.map(joint_of),
            velocities: [v[0], v[1]],
            count: s.joint_count,
            displacements: s.displacements != 0,
        },
        kind::END => Motion::End,
        kind::OVERSIZE => Motion::Malformed(Malformed::Oversize),
        _ => Motion::Malformed(Malformed::Undecodable),
    };
    TeleopInput::Command(TeleopCommand {
        lease: s.lease,
        seq: s.seq,
        source: Source::from_code(s.source).unwrap_or_default(),
        frame: match s.frame {
            frame::UNSTATED => Frame::Unstated,
            frame::BASE => Frame::Base,
            _ => Frame::Other,
        },
        motion,
    })
}

fn malformed(s: &TeleopSample) -> TeleopInput {
    TeleopInput::Command(TeleopCommand {
        lease: s.lease,
        seq: s.seq,
        source: Source::from_code(s.source).unwrap_or_default(),
        frame: Frame::Unstated,
        motion: Motion::Malformed(Malformed::Undecodable),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_input_survives_its_sample_and_unknown_codes_are_malformed() {
        let inputs = [
            TeleopInput::Grant(Grant {
                lease: 9,
                mode: GuidanceMode::Overlay,
            }),
            TeleopInput::LeaseEnded(LeaseEnd::ClientLost),
            TeleopInput::HandBack,
            TeleopInput::Command(TeleopCommand {
                lease: 9,
                seq: 4,
                source: Source::Ros2,
                frame: Frame::Base,
                motion: Motion::JointJog {
                    names: [JointName::Elbow, JointName::Unknown],
                    velocities: [0.1, -0.2],
                    count: 2,
                    displacements: true,
                },
            }),
            TeleopInput::Command(TeleopCommand {
                lease: 1,
                seq: 2,
                source: Source::Foxglove,
                frame: Frame::Other,
                motion: Motion::Twist {
                    linear: [0.1, 0.2, 0.3],
                    angular: [0.4, 0.5, 0.6],
                },
            }),
            TeleopInput::Command(TeleopCommand {
                lease: 1,
                seq: 3,
                source: Source::Dashboard,
                frame: Frame::Unstated,
                motion: Motion::Target {
                    point: Vec2::new(0.2, 0.3),
                    z: 0.0,
                },
            }),
        ];
        for i in inputs {
            assert_eq!(from_sample(&to_sample(&i)), i);
        }
        for bad in [
            TeleopSample {
                kind: 99,
                ..TeleopSample::default()
            },
            TeleopSample {
                kind: kind::GRANT,
                lease: 0,
                ..TeleopSample::default()
            },
            TeleopSample {
                kind: kind::LEASE_ENDED,
                code: 77,
                ..TeleopSample::default()
            },
        ] {
            assert!(matches!(
                from_sample(&bad),
                TeleopInput::Command(TeleopCommand {
                    motion: Motion::Malformed(Malformed::Undecodable),
                    ..
                })
            ));
        }
    }
}
