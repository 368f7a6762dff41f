//! The recording's channels and their ros2msg schemas. The three samples of a tick are recorded
//! whole (every field the stages exchange, so that replay can feed a stage exactly what it
//! received); session events and the loop's timing have their own records; the arm's pose is a
//! `foxglove_msgs/msg/FrameTransforms`, the well-known schema Foxglove's 3D panel draws.

use rehab_wire::samples::{Estimate, JointState, TorqueCommand};

use crate::cdr::{CdrError, CdrReader, CdrRecord, CdrWriter};
use crate::cdr_record;

/// The plant's [`JointState`] every tick.
pub const JOINT_STATE_TOPIC: &str = "/joint_state";
/// The estimator's [`Estimate`] every tick.
pub const ESTIMATE_TOPIC: &str = "/estimate";
/// The controller's [`TorqueCommand`] every tick.
pub const TORQUE_COMMAND_TOPIC: &str = "/torque_command";
/// The session's events ([`SessionEvent`]).
pub const EVENT_TOPIC: &str = "/session/event";
/// The loop's timing once a second ([`LoopTimingSample`]).
pub const TIMING_TOPIC: &str = "/loop_timing";
/// The arm's frames ([`FRAME_TRANSFORMS_NAME`]) for a 3D view.
pub const TF_TOPIC: &str = "/tf";
/// Every remote-guidance input the controller judged ([`TeleopCommandRecord`]).
pub const TELEOP_COMMAND_TOPIC: &str = "/teleop/command";

/// The message encoding of every channel.
pub const MESSAGE_ENCODING: &str = "cdr";
/// The schema encoding of every channel.
pub const SCHEMA_ENCODING: &str = "ros2msg";

cdr_record!(
    JointState,
    "rehab_msgs/msg/JointState",
    [
        tick,
        timestamp_ns,
        theta,
        theta_dot,
        tau_applied_prev,
        endpoint,
        tau_h_true,
        truth_valid,
        plant_mode,
        stop_code,
        stop_detail,
        stop_word,
        limit_flags,
        held_command,
        command_latency_ns,
        stale_commands,
        duplicate_commands,
        future_commands,
        overrun_ticks,
        lost_feedback,
        bad_frames,
    ]
);

cdr_record!(
    Estimate,
    "rehab_msgs/msg/Estimate",
    [
        tick,
        timestamp_ns,
        theta,
        theta_hat,
        theta_hat_dot,
        disturbance_accel,
        tau_h_hat,
        fault,
    ]
);

cdr_record!(
    TorqueCommand,
    "rehab_msgs/msg/TorqueCommand",
    [
        tick,
        timestamp_ns,
        tau,
        theta_r,
        endpoint_r,
        theta_d,
        theta_d_dot,
        tau_pd,
        tau_i,
        d_hat,
        k_hat,
        limit_flags,
        fault,
        teleop_state,
        teleop_status,
        teleop_flags,
    ]
);

/// A session event: a state change, a stop, a clinician's command and its answer.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct SessionEvent {
    /// The plant's tick when it happened.
    pub tick: u64,
    /// CLOCK_MONOTONIC, ns.
    pub timestamp_ns: u64,
    /// `transition`, `stop`, `command`, `fault`, …
    pub kind: String,
    /// The event in words.
    pub text: String,
}

cdr_record!(
    SessionEvent,
    "rehab_msgs/msg/SessionEvent",
    [tick, timestamp_ns, kind, text]
);

/// One remote-guidance input as the robot received and judged it (TELEOP.md T10): who sent
/// it under which lease, its stamps at every hop, the tick it was applied before or why it was
/// refused, and its values as sent (the shaped reference each tick is the torque command's).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct TeleopCommandRecord {
    /// The tick it was judged before (applied from).
    pub tick: u64,
    /// The lease it claimed (or the lease granted, for a grant).
    pub lease: u64,
    /// Its seq under the lease.
    pub seq: u64,
    /// The ingress: `native`, `ros2`, `foxglove`, `dashboard`, `gamepad`, `log`.
    pub source: String,
    /// `target`, `twist`, `joint_jog`, `end`, `oversize`, `undecodable`, `grant`,
    /// `lease_ended`, `hand_back`.
    pub kind: String,
    /// `applied`, `noted`, or the refusal's reason.
    pub verdict: String,
    /// The client's CLOCK_MONOTONIC at sending, ns (0: unknown).
    pub t_client_ns: u64,
    /// When the clinic received it, ns (0: it did not pass the clinic).
    pub t_clinic_ns: u64,
    /// When the robot's link received it, ns.
    pub t_robot_ns: u64,
    /// When the controller judged it, ns.
    pub t_applied_ns: u64,
    /// Its numbers as sent (a target's x, y, z; a twist; a jog's velocities).
    pub values: [f64; 6],
}

cdr_record!(
    TeleopCommandRecord,
    "rehab_msgs/msg/TeleopCommand",
    [
        tick,
        lease,
        seq,
        source,
        kind,
        verdict,
        t_client_ns,
        t_clinic_ns,
        t_robot_ns,
        t_applied_ns,
        values,
    ]
);

/// The loop's timing so far, once a second.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct LoopTimingSample {
    /// The plant's tick when it was taken.
    pub tick: u64,
    /// CLOCK_MONOTONIC, ns.
    pub timestamp_ns: u64,
    /// Sensor-to-command latency, median so far, µs.
    pub latency_p50_us: f64,
    /// Its 99th percentile, µs.
    pub latency_p99_us: f64,
    /// Its maximum, µs.
    pub latency_max_us: f64,
    /// Ticks whose command missed its deadline, so far.
    pub missed_ticks: u64,
    /// Periods the plant's own loop lost (overruns), so far.
    pub plant_overrun_ticks: u64,
}

cdr_record!(
    LoopTimingSample,
    "rehab_msgs/msg/LoopTiming",
    [
        tick,
        timestamp_ns,
        latency_p50_us,
        latency_p99_us,
        latency_max_us,
        missed_ticks,
        plant_overrun_ticks,
    ]
);

/// `foxglove_msgs/msg/FrameTransforms` in ros2msg, with the types it uses.
pub const FRAME_TRANSFORMS_NAME: &str = "foxglove_msgs/msg/FrameTransforms";
/// Its ros2msg text, with the types it uses.
pub const FRAME_TRANSFORMS_SCHEMA: &str = "\
foxglove_msgs/FrameTransform[] transforms
================================================================================
MSG: foxglove_msgs/FrameTransform
builtin_interfaces/Time timestamp
string parent_frame_id
string child_frame_id
geometry_msgs/Vector3 translation
geometry_msgs/Quaternion rotation
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
================================================================================
MSG: geometry_msgs/Vector3
float64 x
float64 y
float64 z
================================================================================
MSG: geometry_msgs/Quaternion
float64 x
float64 y
float64 z
float64 w
";

/// One frame of the arm's pose.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameTransform {
    /// The parent frame's id.
    pub parent: &'static str,
    /// This frame's id.
    pub child: &'static str,
    /// The offset from the parent, m.
    pub translation: [f64; 3],
    /// A rotation about z, rad.
    pub yaw: f64,
}

/// The arm as frames: `base` → `link1` (joint 1 turns it), `link1` → `link2` (at the elbow,
/// joint 2 turns it), `link2` → `handle` (at the end point).
pub fn arm_frames(theta: [f64; 2], link_lengths_m: [f64; 2]) -> [FrameTransform; 3] {
    [
        FrameTransform {
            parent: "base",
            child: "link1",
            translation: [0.0; 3],
            yaw: theta[0],
        },
        FrameTransform {
            parent: "link1",
            child: "link2",
            translation: [link_lengths_m[0], 0.0, 0.0],
            yaw: theta[1],
        },
        FrameTransform {
            parent: "link2",
            child: "handle",
            translation: [link_lengths_m[1], 0.0, 0.0],
            yaw: 0.0,
        },
    ]
}

/// Encodes the frames as one `FrameTransforms` message stamped `timestamp_ns`.
pub fn encode_frame_transforms(timestamp_ns: u64, frames: &[FrameTransform]) -> Vec<u8> {
    let mut w = CdrWriter::new();
    w.u32(frames.len() as u32);
    let sec = (timestamp_ns / 1_000_000_000).min(i32::MAX as u64) as i32;
    let nanosec = (timestamp_ns % 1_000_000_000) as u32;
    for f in frames {
        w.i32(sec);
        w.u32(nanosec);
        w.string(f.parent);
        w.string(f.child);
        for x in f.translation {
            w.f64(x);
        }
        let half = f.yaw / 2.0;
        for q in [0.0, 0.0, half.sin(), half.cos()] {
            w.f64(q);
        }
    }
    w.into_bytes()
}

/// Decodes a `FrameTransforms` message: (parent, child, translation, quaternion) per frame.
#[allow(clippy::type_complexity)]
pub fn decode_frame_transforms(
    bytes: &[u8],
) -> Result<Vec<(String, String, [f64; 3], [f64; 4])>, CdrError> {
    let mut r = CdrReader::new(bytes)?;
    let n = r.u32()? as usize;
    if n > 1024 {
        return Err(CdrError {
            what: format!("{n} transforms"),
            offset: 4,
        });
    }
    let mut out = Vec::with_capacity(n);
    for _ in 0..n {
        let _sec = r.i32()?;
        let _nanosec = r.u32()?;
        let parent = r.string()?;
        let child = r.string()?;
        let t = [r.f64()?, r.f64()?, r.f64()?];
        let q = [r.f64()?, r.f64()?, r.f64()?, r.f64()?];
        out.push((parent, child, t, q));
    }
    r.finish()?;
    Ok(out)
}

/// The schema of each recorded channel: (topic, schema name, schema text).
pub fn channels() -> [(&'static str, &'static str, String); 7] {
    [
        (
            JOINT_STATE_TOPIC,
            JointState::SCHEMA_NAME,
            JointState::schema(),
        ),
        (ESTIMATE_TOPIC, Estimate::SCHEMA_NAME, Estimate::schema()),
        (
            TORQUE_COMMAND_TOPIC,
            TorqueCommand::SCHEMA_NAME,
            TorqueCommand::schema(),
        ),
        (
            EVENT_TOPIC,
            SessionEvent::SCHEMA_NAME,
            SessionEvent::schema(),
        ),
        (
            TIMING_TOPIC,
            LoopTimingSample::SCHEMA_NAME,
            LoopTimingSample::schema(),
        ),
        (
            TF_TOPIC,
            FRAME_TRANSFORMS_NAME,
            FRAME_TRANSFORMS_SCHEMA.to_string(),
        ),
        (
            TELEOP_COMMAND_TOPIC,
            TeleopCommandRecord::SCHEMA_NAME,
            TeleopCommandRecord::schema(),
        ),
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_sample_round_trips_bit_for_bit_including_nan_and_negative_zero() {
        let js = JointState {
            tick: 42,
            timestamp_ns: 123_456_789,
            theta: [f64::NAN, -0.0],
            theta_dot: [1e-300, f64::INFINITY],
            overrun_ticks: 7,
            held_command: 1,
            ..JointState::default()
        };
        let back = JointState::decode(&js.encode()).unwrap();
        assert_eq!(back.theta[0].to_bits(), js.theta[0].to_bits());
        assert_eq!(back.theta[1].to_bits(), js.theta[1].to_bits());
        assert_eq!(back.theta_dot, js.theta_dot);
        assert_eq!(
            (back.tick, back.overrun_ticks, back.held_command),
            (42, 7, 1)
        );
        let c = TorqueCommand {
            tick: 9,
            tau: [0.1, -0.2],
            k_hat: [3.0, 4.0],
            fault: 3,
            ..TorqueCommand::default()
        };
        assert_eq!(TorqueCommand::decode(&c.encode()).unwrap(), c);
        let e = Estimate {
            tick: 9,
            tau_h_hat: [0.5, 0.25],
            fault: 1,
            ..Estimate::default()
        };
        assert_eq!(Estimate::decode(&e.encode()).unwrap(), e);
        let ev = SessionEvent {
            tick: 3,
            timestamp_ns: 4,
            kind: "transition".into(),
            text: "Ready → Active".into(),
        };
        assert_eq!(SessionEvent::decode(&ev.encode()).unwrap(), ev);
    }

    #[test]
    fn the_schema_lists_every_recorded_field_in_order() {
        let s = JointState::schema();
        assert!(
            s.starts_with("uint64 tick\nuint64 timestamp_ns\nfloat64[2] theta\n"),
            "{s}"
        );
        assert!(s.contains("uint8 stop_detail\nuint16 stop_word\n"), "{s}");
        assert!(
            s.ends_with("uint32 overrun_ticks\nuint32 lost_feedback\nuint32 bad_frames\n"),
            "{s}"
        );
        assert_eq!(s.lines().count(), 21);
        assert!(TorqueCommand::schema().contains("float64[2] k_hat\n"));
        assert!(SessionEvent::schema().contains("string text\n"));
    }

    #[test]
    fn the_arm_frames_put_the_handle_at_the_end_point() {
        let (l1, l2) = (0.3, 0.25);
        let theta = [0.4, 0.9];
        let bytes = encode_frame_transforms(1_500_000_000, &arm_frames(theta, [l1, l2]));
        let frames = decode_frame_transforms(&bytes).unwrap();
        assert_eq!(frames.len(), 3);
        // Compose the planar transforms: base → handle.
        let (mut x, mut y, mut yaw) = (0.0f64, 0.0f64, 0.0f64);
        for (_, _, t, q) in &frames {
            x += yaw.cos() * t[0] - yaw.sin() * t[1];
            y += yaw.sin() * t[0] + yaw.cos() * t[1];
            yaw += 2.0 * q[2].atan2(q[3]);
        }
        let ex = l1 * theta[0].cos() + l2 * (theta[0] + theta[1]).cos();
        let ey = l1 * theta[0].sin() + l2 * (theta[0] + theta[1]).sin();
        assert!(
            (x - ex).abs() < 1e-12 && (y - ey).abs() < 1e-12,
            "{x} {y} vs {ex} {ey}"
        );
        assert_eq!(frames[2].1, "handle");
    }
}
