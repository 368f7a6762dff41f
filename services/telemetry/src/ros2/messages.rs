//! A tick as ROS 2 messages, in CDR (with its encapsulation header, as rmw_zenoh sends it):
//!
//! - `sensor_msgs/msg/JointState` on `joint_states`: the measured angles θ, the velocities θ̇
//!   and, as efforts, the torques the drives applied (N·m);
//! - `sensor_msgs/msg/JointState` on `patient_torque`: the ESO's estimate of the patient's
//!   torque τ̂_h, as efforts only (positions and velocities empty, as the message allows);
//! - `std_msgs/msg/Int8` on `servo_node/status`: MoveIt Servo's status code of the remote
//!   guidance's shaped reference (0 none, 1/2 decelerating or halted near a singularity, 3
//!   collision-halt, 4 joint bound);
//! - `tf2_msgs/msg/TFMessage` on `/tf`: base → upper arm → forearm → handle, so that the
//!   chain's end is the handle's position p(θ) of the paper's eq. 6 (x = l1 s1 + l2 c12,
//!   y = l1 c1 − l2 s12): link 1 points at π/2 − θ1 from the base's x axis and link 2 turns
//!   −(θ2 + π/2) from link 1.

use rehab_recording::cdr::CdrWriter;

use crate::wire::TelemetrySample;

/// The joints' names in `JointState.name`.
pub const JOINT_NAMES: [&str; 2] = ["shoulder", "elbow"];
/// The frames, base first; each is prefixed with the robot's id (`robot1/base_link`).
pub const FRAMES: [&str; 4] = ["base_link", "upper_arm", "forearm", "handle"];

/// A robot's frame names, made once: `<robot>/base_link`, …
pub fn frame_names(robot_id: &str) -> [String; 4] {
    FRAMES.map(|f| format!("{robot_id}/{f}"))
}

/// A stamp, `builtin_interfaces/msg/Time`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Stamp {
    /// Seconds.
    pub sec: i32,
    /// Nanoseconds within the second.
    pub nanosec: u32,
}

impl Stamp {
    /// The stamp of a time in ns (negative times floor toward −∞, as ROS 2's do).
    pub fn from_ns(ns: i64) -> Stamp {
        Stamp {
            sec: ns.div_euclid(1_000_000_000) as i32,
            nanosec: ns.rem_euclid(1_000_000_000) as u32,
        }
    }
}

fn header(w: &mut CdrWriter, stamp: Stamp, frame_id: &str) {
    w.i32(stamp.sec);
    w.u32(stamp.nanosec);
    w.string(frame_id);
}

fn f64_sequence(w: &mut CdrWriter, values: &[f64]) {
    w.u32(values.len() as u32);
    for v in values {
        w.f64(*v);
    }
}

fn joint_state(
    buf: Vec<u8>,
    stamp: Stamp,
    position: &[f64],
    velocity: &[f64],
    effort: &[f64],
) -> Vec<u8> {
    let mut w = CdrWriter::with_buffer(buf);
    header(&mut w, stamp, "");
    w.u32(JOINT_NAMES.len() as u32);
    for n in JOINT_NAMES {
        w.string(n);
    }
    f64_sequence(&mut w, position);
    f64_sequence(&mut w, velocity);
    f64_sequence(&mut w, effort);
    w.into_bytes()
}

/// The arm's joint state: θ, θ̇ and the applied torques.
pub fn joints(buf: Vec<u8>, stamp: Stamp, s: &TelemetrySample) -> Vec<u8> {
    joint_state(buf, stamp, &s.theta, &s.theta_dot, &s.tau_applied)
}

/// The estimated patient torque τ̂_h, as a joint state's efforts.
pub fn patient_torque(buf: Vec<u8>, stamp: Stamp, s: &TelemetrySample) -> Vec<u8> {
    joint_state(buf, stamp, &[], &[], &s.tau_h_hat)
}

/// MoveIt Servo's status of the shaped reference (`std_msgs/msg/Int8` on `servo_node/status`).
pub fn servo_status(buf: Vec<u8>, s: &TelemetrySample) -> Vec<u8> {
    let mut w = CdrWriter::with_buffer(buf);
    w.u8(s.teleop_status as u8);
    w.into_bytes()
}

/// A rotation by `angle` about z, as a quaternion (x, y, z, w).
fn about_z(angle: f64) -> [f64; 4] {
    let (s, c) = (0.5 * angle).sin_cos();
    [0.0, 0.0, s, c]
}

/// The three transforms of the arm's chain: (parent, child, translation, rotation).
pub fn chain(theta: [f64; 2], link_lengths_m: [f64; 2]) -> [(usize, [f64; 3], [f64; 4]); 3] {
    let half_pi = std::f64::consts::FRAC_PI_2;
    [
        (0, [0.0; 3], about_z(half_pi - theta[0])),
        (
            1,
            [link_lengths_m[0], 0.0, 0.0],
            about_z(-(theta[1] + half_pi)),
        ),
        (2, [link_lengths_m[1], 0.0, 0.0], about_z(0.0)),
    ]
}

/// The arm's frames at this tick.
pub fn frames(
    buf: Vec<u8>,
    stamp: Stamp,
    s: &TelemetrySample,
    frame_names: &[String; 4],
    link_lengths_m: [f64; 2],
) -> Vec<u8> {
    let mut w = CdrWriter::with_buffer(buf);
    let links = chain(s.theta, link_lengths_m);
    w.u32(links.len() as u32);
    for (parent, t, q) in links {
        header(&mut w, stamp, &frame_names[parent]);
        w.string(&frame_names[parent + 1]);
        for v in t.iter().chain(q.iter()) {
            w.f64(*v);
        }
    }
    w.into_bytes()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Composes the chain's transforms (planar: rotations about z only).
    fn handle_position(theta: [f64; 2], l: [f64; 2]) -> [f64; 2] {
        let (mut x, mut y, mut heading) = (0.0, 0.0, 0.0f64);
        for (_, t, q) in chain(theta, l) {
            x += heading.cos() * t[0] - heading.sin() * t[1];
            y += heading.sin() * t[0] + heading.cos() * t[1];
            heading += 2.0 * q[2].atan2(q[3]);
        }
        [x, y]
    }

    #[test]
    fn the_chain_ends_at_the_handle_of_eq_6() {
        let l = [0.3, 0.25];
        for theta in [[0.0, 0.0], [0.4, 1.1], [-0.7, 2.0], [1.2, -0.3]] {
            let [x, y] = handle_position(theta, l);
            let (s1, c1) = theta[0].sin_cos();
            let (s12, c12) = (theta[0] + theta[1]).sin_cos();
            assert!((x - (l[0] * s1 + l[1] * c12)).abs() < 1e-12, "{theta:?}");
            assert!((y - (l[0] * c1 - l[1] * s12)).abs() < 1e-12, "{theta:?}");
        }
    }

    #[test]
    fn a_joint_state_is_laid_out_as_cdr_says() {
        let s = TelemetrySample {
            theta: [0.5, -0.25],
            theta_dot: [1.0, 2.0],
            tau_applied: [3.0, 4.0],
            ..TelemetrySample::default()
        };
        let bytes = joints(Vec::new(), Stamp::from_ns(1_500_000_000), &s);
        let mut r = rehab_recording::cdr::CdrReader::new(&bytes).unwrap();
        assert_eq!((r.i32().unwrap(), r.u32().unwrap()), (1, 500_000_000));
        assert_eq!(r.string().unwrap(), "");
        assert_eq!(r.u32().unwrap(), 2);
        assert_eq!(r.string().unwrap(), "shoulder");
        assert_eq!(r.string().unwrap(), "elbow");
        for want in [[0.5, -0.25], [1.0, 2.0], [3.0, 4.0]] {
            assert_eq!(r.u32().unwrap(), 2);
            assert_eq!([r.f64().unwrap(), r.f64().unwrap()], want);
        }
        r.finish().unwrap();
        assert_eq!(
            Stamp::from_ns(-1),
            Stamp {
                sec: -1,
                nanosec: 999_999_999
            }
        );
    }
}
