//! Remote guidance on the robot PC's shared memory: one decoded operator input (a command or
//! a lease event) as the supervisor hands it to the controller ([`services::TELEOP`]), with the
//! stamps of every hop for the record (TELEOP.md T7, T10). Fixed layout (`#[repr(C)]`), like
//! the tick's samples. The teleop stage's own types and the conversion are
//! `rehab_common::teleop::sample`.

/// What a [`TeleopSample`] carries (its `kind`).
pub mod kind {
    /// Go to a point: `values[0..3]` = x, y, z (m).
    pub const TARGET: u8 = 1;
    /// A Cartesian twist: `values` = linear x, y, z, angular x, y, z.
    pub const TWIST: u8 = 2;
    /// A joint jog: `values[0..2]` = velocities of `joints[0..joint_count]`.
    pub const JOINT_JOG: u8 = 3;
    /// The operator ended the stream.
    pub const END: u8 = 4;
    /// A payload over the size bound, dropped unread.
    pub const OVERSIZE: u8 = 5;
    /// A payload that did not decode.
    pub const UNDECODABLE: u8 = 6;
    /// The supervisor granted lease `lease` (`code`: the guidance mode).
    pub const GRANT: u8 = 10;
    /// The lease ended (`code`: why).
    pub const LEASE_ENDED: u8 = 11;
    /// The session resumed after a lost lease paused it: hand back.
    pub const HAND_BACK: u8 = 12;
}

/// Where a command came in (`source`); `rehab_common::teleop::Source` names them.
pub mod source {
    /// The native Zenoh key `rehab/<robot>/teleop/cmd`.
    pub const NATIVE: u8 = 0;
    /// ROS 2 over rmw_zenoh.
    pub const ROS2: u8 = 1;
    /// Foxglove's WebSocket client publish.
    pub const FOXGLOVE: u8 = 2;
    /// The clinic's dashboard.
    pub const DASHBOARD: u8 = 3;
    /// A gamepad client.
    pub const GAMEPAD: u8 = 4;
    /// A recorded command log.
    pub const LOG: u8 = 5;
}

/// Joint names of a jog (`joints`).
pub mod joint {
    /// An unused slot.
    pub const NONE: u8 = 0;
    /// `shoulder`.
    pub const SHOULDER: u8 = 1;
    /// `elbow`.
    pub const ELBOW: u8 = 2;
    /// A name this arm has no joint for.
    pub const UNKNOWN: u8 = 3;
}

/// Frames a command names (`frame`).
pub mod frame {
    /// None given, or "".
    pub const UNSTATED: u8 = 0;
    /// `<robot>/base_link`.
    pub const BASE: u8 = 1;
    /// Any other.
    pub const OTHER: u8 = 2;
}

/// One operator input with its stamps, supervisor → controller.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct TeleopSample {
    /// Apply before stepping this tick (a recorded log in lockstep); 0: on arrival.
    pub apply_tick: u64,
    /// The lease the command claims, or the lease granted.
    pub lease: u64,
    /// The command's seq under its lease.
    pub seq: u64,
    /// The client's CLOCK_MONOTONIC at sending, ns (0: unknown).
    pub t_client_ns: u64,
    /// When the clinic received it, ns (0: it did not pass the clinic).
    pub t_clinic_ns: u64,
    /// When the robot's supervisor received it, ns.
    pub t_robot_ns: u64,
    /// The command's numbers (see [`kind`]).
    pub values: [f64; 6],
    /// A [`kind`] code.
    pub kind: u8,
    /// The ingress (`rehab_common::teleop::Source` code).
    pub source: u8,
    /// A [`frame`] code.
    pub frame: u8,
    /// A grant's mode, or a lease end's reason.
    pub code: u8,
    /// A jog's joint names ([`joint`] codes).
    pub joints: [u8; 2],
    /// How many names the jog carried.
    pub joint_count: u8,
    /// 1 when the jog carried displacements.
    pub displacements: u8,
}

/// What became of an input (`TeleopVerdict::verdict`): applied, noted, or refused for the
/// `rehab_common::teleop::Rejection` at index `code − REJECTED` of its `ALL`.
pub mod verdict {
    /// A command, applied from the tick.
    pub const APPLIED: u8 = 0;
    /// A lease event or a hand-back, taken.
    pub const NOTED: u8 = 1;
    /// The first refusal code.
    pub const REJECTED: u8 = 16;
}

/// One input as the controller's teleop stage judged it, controller → supervisor, for the
/// recording's command channel and the summary (TELEOP.md T10).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct TeleopVerdict {
    /// The input, as it arrived with its stamps.
    pub input: TeleopSample,
    /// The tick it was judged before (applied from).
    pub tick: u64,
    /// CLOCK_MONOTONIC when the controller judged it, ns.
    pub t_applied_ns: u64,
    /// A [`verdict`] code.
    pub verdict: u8,
    /// Zero.
    pub _reserved: [u8; 7],
}
