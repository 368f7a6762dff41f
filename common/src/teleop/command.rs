//! A remote operator's input as the robot's teleop stage reads it, already decoded from its
//! wire form (ROS 2 CDR, Foxglove JSON, the native key): what it asks (a target, a Cartesian
//! twist, a joint jog, an explicit end), under which lease and seq, from which ingress — and
//! the reasons the robot refuses one, each counted (TELEOP.md T1, A1.1).

use crate::robot::Vec2;
use rehab_wire::teleop::source;

/// Where a command came in.
#[repr(u8)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Source {
    /// The native Zenoh key `rehab/<robot>/teleop/cmd`.
    #[default]
    Native = source::NATIVE,
    /// ROS 2 over rmw_zenoh.
    Ros2 = source::ROS2,
    /// Foxglove's WebSocket client publish.
    Foxglove = source::FOXGLOVE,
    /// The clinic's dashboard.
    Dashboard = source::DASHBOARD,
    /// A gamepad client.
    Gamepad = source::GAMEPAD,
    /// A recorded command log (lockstep tests, replay).
    Log = source::LOG,
}

impl Source {
    /// The source of a wire code, if any.
    pub fn from_code(c: u8) -> Option<Source> {
        use Source::*;
        [Native, Ros2, Foxglove, Dashboard, Gamepad, Log]
            .into_iter()
            .find(|s| *s as u8 == c)
    }
    /// Its name in records and reports.
    pub fn name(self) -> &'static str {
        match self {
            Source::Native => "native",
            Source::Ros2 => "ros2",
            Source::Foxglove => "foxglove",
            Source::Dashboard => "dashboard",
            Source::Gamepad => "gamepad",
            Source::Log => "log",
        }
    }
}

/// The frame a stamped command names.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Frame {
    /// No frame given (an unstamped Twist) or the empty string: the base frame.
    #[default]
    Unstated,
    /// `<robot>/base_link`.
    Base,
    /// Any other frame (there is no TF on the robot: refused).
    Other,
}

/// A joint a jog names.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum JointName {
    /// Not named (an unused slot).
    #[default]
    None,
    /// `shoulder` (joint 1).
    Shoulder,
    /// `elbow` (joint 2).
    Elbow,
    /// A name this arm has no joint for.
    Unknown,
}

/// What a command asks.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Motion {
    /// Take the hand to this point of the base frame, m (PointStamped, a click, a drag).
    Target {
        /// The point (x, y), m.
        point: Vec2,
        /// Its z, which a planar arm ignores (a warning if not 0).
        z: f64,
    },
    /// Move at this Cartesian velocity (Twist, TwistStamped).
    Twist {
        /// linear x, y, z (m/s or unitless; z is ignored with a warning).
        linear: [f64; 3],
        /// angular x, y, z (ignored with a warning).
        angular: [f64; 3],
    },
    /// Turn the named joints at these velocities (JointJog).
    JointJog {
        /// Up to two names.
        names: [JointName; 2],
        /// Their velocities (rad/s or unitless).
        velocities: [f64; 2],
        /// How many of the slots the message filled (more than two: refused).
        count: u8,
        /// Whether it carried displacements (no displacement mode: refused).
        displacements: bool,
    },
    /// The operator ended the stream (pointer up, unadvertise, WebSocket closed, deadman
    /// released): hold now, without waiting for the stream to go stale.
    End,
    /// A payload that could not be decoded, or was too long to read.
    Malformed(Malformed),
}

/// Why a payload did not decode.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Malformed {
    /// Longer than `max_command_bytes`: dropped unread.
    Oversize,
    /// Not a message of the advertised type.
    Undecodable,
}

/// A decoded command with its lease, seq and times.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TeleopCommand {
    /// The lease it claims (0: none).
    pub lease: u64,
    /// Its sequence number under that lease, from 1.
    pub seq: u64,
    /// Where it came in.
    pub source: Source,
    /// The frame it names.
    pub frame: Frame,
    /// What it asks.
    pub motion: Motion,
}

/// Why the robot refused a command. Every input is either applied or refused for exactly one
/// of these.
#[repr(u8)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Rejection {
    /// This robot's config does not allow remote guidance.
    RemoteGuidanceNotAllowed = 1,
    /// No lease is held.
    NoLease = 2,
    /// A lease other than the one held.
    WrongLease = 3,
    /// A seq not above the last applied under the lease (old, repeated, reordered).
    OldSeq = 4,
    /// A NaN or infinite number.
    NonFinite = 5,
    /// A number beyond any plausible magnitude (|x| > 1e9).
    Implausible = 6,
    /// A frame other than the base frame.
    WrongFrame = 7,
    /// A joint this arm does not have, one named twice, or more than two.
    UnknownJoint = 8,
    /// A JointJog with displacements (no displacement mode).
    Displacement = 9,
    /// A payload over `max_command_bytes`.
    Oversize = 10,
    /// A payload that did not decode.
    Malformed = 11,
    /// The session is not in a state that takes guidance (stopping, stopped).
    NotRunning = 12,
}

/// How many kinds of [`Rejection`] there are.
pub const REJECTION_KINDS: usize = 12;

impl Rejection {
    /// Every rejection, in code order.
    pub const ALL: [Rejection; REJECTION_KINDS] = [
        Rejection::RemoteGuidanceNotAllowed,
        Rejection::NoLease,
        Rejection::WrongLease,
        Rejection::OldSeq,
        Rejection::NonFinite,
        Rejection::Implausible,
        Rejection::WrongFrame,
        Rejection::UnknownJoint,
        Rejection::Displacement,
        Rejection::Oversize,
        Rejection::Malformed,
        Rejection::NotRunning,
    ];

    /// The rejection of a wire code, if any.
    pub fn from_code(c: u8) -> Option<Rejection> {
        Rejection::ALL.into_iter().find(|r| *r as u8 == c)
    }

    /// Its name in records, reports and status messages.
    pub fn name(self) -> &'static str {
        match self {
            Rejection::RemoteGuidanceNotAllowed => "remote_guidance_not_allowed",
            Rejection::NoLease => "no_lease",
            Rejection::WrongLease => "wrong_lease",
            Rejection::OldSeq => "old_seq",
            Rejection::NonFinite => "non_finite",
            Rejection::Implausible => "implausible",
            Rejection::WrongFrame => "wrong_frame",
            Rejection::UnknownJoint => "unknown_joint",
            Rejection::Displacement => "displacement",
            Rejection::Oversize => "oversize",
            Rejection::Malformed => "malformed",
            Rejection::NotRunning => "not_running",
        }
    }
}

/// Inputs refused, by reason.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct RejectionCounts(pub [u64; REJECTION_KINDS]);

impl RejectionCounts {
    /// Counts one.
    pub fn add(&mut self, r: Rejection) {
        self.0[r as usize - 1] += 1;
    }
    /// How many of this reason.
    pub fn of(&self, r: Rejection) -> u64 {
        self.0[r as usize - 1]
    }
    /// How many in all.
    pub fn total(&self) -> u64 {
        self.0.iter().sum()
    }
}
