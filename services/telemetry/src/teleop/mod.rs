//! Remote guidance coming in (TELEOP.md T6, T7): the messages an operator's client sends,
//! decoded from ROS 2 CDR into the robot's [`TeleopSample`], with the native key's attachment.
//! Every payload gives a sample: one that does not decode is an `UNDECODABLE` (or `OVERSIZE`)
//! sample the robot refuses and counts, with the reason logged — never a panic.
//!
//! - `geometry_msgs/msg/Twist` (and Foxglove's ROS 1 name `geometry_msgs/Twist`),
//!   `geometry_msgs/msg/TwistStamped`: a jog; linear x, y in the base frame;
//! - `control_msgs/msg/JointJog`: joint names ⊆ {shoulder, elbow} and velocities;
//! - `geometry_msgs/msg/PointStamped`: a target;
//! - `rehab_msgs/msg/TeleopEnd` (empty): the stream's explicit end.
//!
//! The native key's attachment (32 bytes, little-endian): lease u64, seq u64, the client's
//! CLOCK_MONOTONIC ns u64, its wall clock ns u64; a command the clinic relays (Foxglove, the
//! dashboard) adds the clinic's CLOCK_MONOTONIC at receipt and the ingress code (48 bytes).
//! [`json`] writes a message Foxglove sent as JSON in CDR.

use std::os::unix::net::UnixDatagram;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::SyncSender;
use std::sync::Arc;

pub mod json;

use rehab_recording::cdr::{CdrError, CdrReader};
pub use rehab_wire::teleop::TeleopSample;
use rehab_wire::teleop::{frame, joint, kind};

/// Where remote-guidance samples go, decoded on Zenoh's threads (the native key, the ROS 2
/// subscriptions): a bounded queue to the supervisor, a full one dropping and counting.
/// Each queued sample also writes a byte to `wake`, whose other end the supervisor polls
/// beside its stages' statuses: a command is passed on when it arrives, not at the next
/// recorder period.
#[derive(Clone)]
pub(crate) struct Intake {
    pub(crate) tx: SyncSender<TeleopSample>,
    pub(crate) dropped: Arc<AtomicU64>,
    pub(crate) max_bytes: usize,
    pub(crate) wake: Arc<UnixDatagram>,
}

impl Intake {
    /// Queues a sample (and wakes the supervisor), or counts it dropped.
    pub(crate) fn push(&self, s: TeleopSample) {
        if self.tx.try_send(s).is_err() {
            self.dropped.fetch_add(1, Ordering::Relaxed);
            return;
        }
        // Non-blocking: a full socket already holds a wake-up.
        let _ = self.wake.send(&[1]);
    }
}

/// Remote-guidance samples queued for the supervisor.
pub(crate) const QUEUE: usize = 256;

/// The native key's attachment length.
pub const ATTACHMENT_LEN: usize = 32;
/// A relayed command's attachment length (the clinic's, for Foxglove and the dashboard).
pub const RELAYED_ATTACHMENT_LEN: usize = 48;

/// The native key's attachment: lease, seq, the client's monotonic and wall clocks (ns); a
/// command the clinic relays (Foxglove, the dashboard) adds its own receipt time and the
/// ingress it came in by.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct TeleopAttachment {
    /// The lease the command claims.
    pub lease: u64,
    /// Its seq under the lease.
    pub seq: u64,
    /// The client's CLOCK_MONOTONIC at sending, ns (0: unknown).
    pub t_client_mono_ns: u64,
    /// The client's wall clock at sending, ns.
    pub t_client_wall_ns: u64,
    /// A relay's (the clinic's) CLOCK_MONOTONIC at receipt and the ingress code
    /// (`rehab_wire::teleop::source`), if relayed.
    pub relayed: Option<(u64, u8)>,
}

impl TeleopAttachment {
    /// Its 32 bytes, or 48 when relayed.
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut fields = vec![
            self.lease,
            self.seq,
            self.t_client_mono_ns,
            self.t_client_wall_ns,
        ];
        if let Some((t, source)) = self.relayed {
            fields.extend([t, source as u64]);
        }
        fields.iter().flat_map(|v| v.to_le_bytes()).collect()
    }

    /// The attachment of exactly 32 or 48 bytes, else `None`.
    pub fn parse(b: &[u8]) -> Option<TeleopAttachment> {
        if b.len() != ATTACHMENT_LEN && b.len() != RELAYED_ATTACHMENT_LEN {
            return None;
        }
        let u = |i: usize| u64::from_le_bytes(b[8 * i..8 * i + 8].try_into().unwrap_or_default());
        let relayed = (b.len() == RELAYED_ATTACHMENT_LEN)
            .then(|| (u(4), u8::try_from(u(5)).unwrap_or(u8::MAX)));
        Some(TeleopAttachment {
            lease: u(0),
            seq: u(1),
            t_client_mono_ns: u(2),
            t_client_wall_ns: u(3),
            relayed,
        })
    }
}

/// The message types remote guidance takes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TeleopType {
    /// `geometry_msgs/msg/Twist`.
    Twist,
    /// `geometry_msgs/msg/TwistStamped`.
    TwistStamped,
    /// `control_msgs/msg/JointJog`.
    JointJog,
    /// `geometry_msgs/msg/PointStamped`.
    PointStamped,
    /// `rehab_msgs/msg/TeleopEnd`.
    End,
}

impl TeleopType {
    /// The type a schema name names (ROS 2 `pkg/msg/Type` or ROS 1 `pkg/Type`).
    pub fn of_schema(name: &str) -> Option<TeleopType> {
        let name = name.replace("/msg/", "/");
        Some(match name.as_str() {
            "geometry_msgs/Twist" => TeleopType::Twist,
            "geometry_msgs/TwistStamped" => TeleopType::TwistStamped,
            "control_msgs/JointJog" => TeleopType::JointJog,
            "geometry_msgs/PointStamped" => TeleopType::PointStamped,
            "rehab_msgs/TeleopEnd" => TeleopType::End,
            _ => return None,
        })
    }

    /// Its ROS 2 name.
    pub fn ros2_name(self) -> &'static str {
        match self {
            TeleopType::Twist => "geometry_msgs/msg/Twist",
            TeleopType::TwistStamped => "geometry_msgs/msg/TwistStamped",
            TeleopType::JointJog => "control_msgs/msg/JointJog",
            TeleopType::PointStamped => "geometry_msgs/msg/PointStamped",
            TeleopType::End => "rehab_msgs/msg/TeleopEnd",
        }
    }
}

fn frame_code(frame_id: &str, robot: &str) -> u8 {
    if frame_id.is_empty() {
        frame::UNSTATED
    } else if frame_id
        .strip_prefix(robot)
        .and_then(|r| r.strip_prefix('/'))
        == Some("base_link")
    {
        frame::BASE
    } else {
        frame::OTHER
    }
}

fn f64s<const N: usize>(r: &mut CdrReader) -> Result<[f64; N], CdrError> {
    let mut v = [0.0; N];
    for x in &mut v {
        *x = r.f64()?;
    }
    Ok(v)
}

/// A header's frame id (its stamp is read and dropped: staleness is judged on arrival).
fn header_frame(r: &mut CdrReader) -> Result<String, CdrError> {
    r.i32()?;
    r.u32()?;
    r.string()
}

/// More names or values than a two-joint arm has are refused whole (count 3).
const MAX_JOG_ENTRIES: u32 = 16;

fn joint_jog(r: &mut CdrReader, s: &mut TeleopSample) -> Result<(), CdrError> {
    let n = r.u32()?;
    if n > MAX_JOG_ENTRIES {
        return Err(CdrError {
            what: format!("{n} joint names"),
            offset: r.position(),
        });
    }
    for i in 0..n as usize {
        let name = r.string()?;
        if i < 2 {
            s.joints[i] = match name.as_str() {
                "shoulder" => joint::SHOULDER,
                "elbow" => joint::ELBOW,
                _ => joint::UNKNOWN,
            };
        }
    }
    s.joint_count = n.min(3) as u8;
    let displacements = r.u32()?;
    for _ in 0..displacements.min(MAX_JOG_ENTRIES + 1) {
        r.f64()?;
    }
    s.displacements = (displacements > 0) as u8;
    let velocities = r.u32()?;
    if velocities > MAX_JOG_ENTRIES {
        return Err(CdrError {
            what: format!("{velocities} velocities"),
            offset: r.position(),
        });
    }
    for i in 0..velocities as usize {
        let v = r.f64()?;
        if i < 2 {
            s.values[i] = v;
        }
    }
    if velocities < n {
        // A name without a velocity: not a jog this arm can run.
        s.values[velocities as usize..2]
            .iter_mut()
            .for_each(|v| *v = f64::NAN);
    }
    r.f64()?; // duration
    Ok(())
}

fn decode_into(
    ty: TeleopType,
    payload: &[u8],
    robot: &str,
    s: &mut TeleopSample,
) -> Result<(), CdrError> {
    let mut r = CdrReader::new(payload)?;
    match ty {
        TeleopType::Twist | TeleopType::TwistStamped => {
            if ty == TeleopType::TwistStamped {
                s.frame = frame_code(&header_frame(&mut r)?, robot);
            }
            s.kind = kind::TWIST;
            s.values = f64s::<6>(&mut r)?;
        }
        TeleopType::PointStamped => {
            s.frame = frame_code(&header_frame(&mut r)?, robot);
            s.kind = kind::TARGET;
            let p = f64s::<3>(&mut r)?;
            s.values[..3].copy_from_slice(&p);
        }
        TeleopType::JointJog => {
            s.frame = frame_code(&header_frame(&mut r)?, robot);
            s.kind = kind::JOINT_JOG;
            joint_jog(&mut r, s)?;
        }
        TeleopType::End => s.kind = kind::END,
    }
    r.finish()
}

/// The sample of one payload of type `ty` for robot `robot` (at most `max_bytes` read); a
/// payload that does not decode gives an `UNDECODABLE` sample and the reason.
pub fn decode(
    ty: TeleopType,
    payload: &[u8],
    robot: &str,
    max_bytes: usize,
) -> (TeleopSample, Option<String>) {
    let mut s = TeleopSample::default();
    if payload.len() > max_bytes {
        s.kind = kind::OVERSIZE;
        return (
            s,
            Some(format!(
                "{} bytes, over the {max_bytes} read",
                payload.len()
            )),
        );
    }
    match decode_into(ty, payload, robot, &mut s) {
        Ok(()) => (s, None),
        Err(e) => {
            let bad = TeleopSample {
                kind: kind::UNDECODABLE,
                ..TeleopSample::default()
            };
            (bad, Some(format!("not a {}: {e}", ty.ros2_name())))
        }
    }
}

/// The sample of a put on the native key: its type from the encoding's schema, its lease,
/// seq and client time from the attachment, stamped with the robot's clock now. Without the
/// attachment or a known type it is a malformed sample (refused and counted by the robot).
pub fn native_sample(
    sample: &zenoh::sample::Sample,
    robot: &str,
    max_bytes: usize,
) -> TeleopSample {
    let payload = sample.payload().to_bytes();
    // "application/cdr;geometry_msgs/msg/Twist": the schema after the ';'.
    let encoding = sample.encoding().to_string();
    let schema = encoding.split_once(';').map(|(_, s)| s.to_string());
    let ty = schema.as_deref().and_then(TeleopType::of_schema);
    let attachment = sample
        .attachment()
        .map(|a| a.to_bytes())
        .and_then(|b| TeleopAttachment::parse(&b));
    let (mut s, why) = match ty {
        Some(ty) => decode(ty, &payload, robot, max_bytes),
        None => (
            TeleopSample {
                kind: kind::UNDECODABLE,
                ..TeleopSample::default()
            },
            Some(format!("encoding schema {schema:?} names no teleop type")),
        ),
    };
    match attachment {
        Some(a) => {
            s.lease = a.lease;
            s.seq = a.seq;
            s.t_client_ns = a.t_client_mono_ns;
            if let Some((t_clinic, source)) = a.relayed {
                s.t_clinic_ns = t_clinic;
                s.source = source;
            }
        }
        None => s.kind = kind::UNDECODABLE,
    }
    if let Some(why) = why {
        tracing::debug!("teleop command on {robot} not decoded: {why}");
    }
    s.t_robot_ns = crate::now_ns();
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use rehab_recording::cdr::CdrWriter;

    fn twist_bytes(v: [f64; 6]) -> Vec<u8> {
        let mut w = CdrWriter::new();
        for x in v {
            w.f64(x);
        }
        w.into_bytes()
    }

    #[test]
    fn a_twist_decodes_to_52_bytes_and_every_truncation_is_refused_not_panicked() {
        let b = twist_bytes([0.1, -0.2, 0.0, 0.0, 0.0, 0.5]);
        assert_eq!(b.len(), 52);
        let (s, e) = decode(TeleopType::Twist, &b, "robot1", 1024);
        assert_eq!((s.kind, e), (kind::TWIST, None));
        assert_eq!(s.values, [0.1, -0.2, 0.0, 0.0, 0.0, 0.5]);
        for n in 0..b.len() {
            let (s, e) = decode(TeleopType::Twist, &b[..n], "robot1", 1024);
            assert_eq!(s.kind, kind::UNDECODABLE, "{n} bytes");
            assert!(e.unwrap().contains("geometry_msgs/msg/Twist"));
        }
        let (s, _) = decode(TeleopType::Twist, &vec![0; 2000], "robot1", 1024);
        assert_eq!(s.kind, kind::OVERSIZE);
    }

    #[test]
    fn stamped_frames_joint_names_and_points_are_read_as_the_robot_names_them() {
        let mut w = CdrWriter::new();
        w.i32(5);
        w.u32(6);
        w.string("robot1/base_link");
        for x in [0.3, 0.2, 0.0] {
            w.f64(x);
        }
        let (s, _) = decode(TeleopType::PointStamped, &w.into_bytes(), "robot1", 1024);
        assert_eq!(
            (s.kind, s.frame, s.values[..2].to_vec()),
            (kind::TARGET, frame::BASE, vec![0.3, 0.2])
        );
        let mut w = CdrWriter::new();
        w.i32(0);
        w.u32(0);
        w.string("map");
        w.u32(2);
        w.string("shoulder");
        w.string("joint1");
        w.u32(0);
        w.u32(2);
        w.f64(0.1);
        w.f64(0.2);
        w.f64(0.0);
        let (s, e) = decode(TeleopType::JointJog, &w.into_bytes(), "robot1", 1024);
        assert_eq!(e, None);
        assert_eq!(
            (s.frame, s.joints, s.joint_count),
            (frame::OTHER, [joint::SHOULDER, joint::UNKNOWN], 2)
        );
        assert_eq!(
            TeleopType::of_schema("geometry_msgs/Twist"),
            Some(TeleopType::Twist)
        );
        assert_eq!(
            TeleopType::of_schema("geometry_msgs/msg/Twist"),
            Some(TeleopType::Twist)
        );
        assert_eq!(TeleopType::of_schema("std_msgs/msg/String"), None);
        let a = TeleopAttachment {
            lease: 3,
            seq: 9,
            t_client_mono_ns: 11,
            t_client_wall_ns: 12,
            relayed: None,
        };
        assert_eq!(a.to_bytes().len(), 32);
        assert_eq!(TeleopAttachment::parse(&a.to_bytes()), Some(a));
        let relayed = TeleopAttachment {
            relayed: Some((13, rehab_wire::teleop::source::FOXGLOVE)),
            ..a
        };
        assert_eq!(relayed.to_bytes().len(), 48);
        assert_eq!(TeleopAttachment::parse(&relayed.to_bytes()), Some(relayed));
        assert_eq!(TeleopAttachment::parse(&[0; 31]), None);
        assert_eq!(TeleopAttachment::parse(&[0; 40]), None);
    }
}
