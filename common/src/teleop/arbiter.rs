//! The arbiter (TELEOP.md T1): every remote command is checked before it can move anything —
//! readable, allowed on this robot, the session running, finite and plausible numbers, the
//! base frame, this arm's joints, then the lease held and a seq above the last applied
//! (IEC 62745's freshness). A command is applied or refused for exactly one reason, counted.

use rehab_wire::samples::PLAUSIBLE_MAGNITUDE;

use super::command::{
    Frame, JointName, Malformed, Motion, Rejection, RejectionCounts, TeleopCommand,
};

/// How a lease's commands act on the exercise.
#[repr(u8)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum GuidanceMode {
    /// The exercise is suspended; the operator's reference replaces it.
    #[default]
    Replace = 0,
    /// An offset of at most `overlay_offset_max_m` on the running exercise.
    Overlay = 1,
}

impl GuidanceMode {
    /// The mode of a wire code, if any.
    pub fn from_code(c: u8) -> Option<GuidanceMode> {
        [GuidanceMode::Replace, GuidanceMode::Overlay]
            .into_iter()
            .find(|m| *m as u8 == c)
    }
    /// Its name in config, commands and records.
    pub fn name(self) -> &'static str {
        match self {
            GuidanceMode::Replace => "replace",
            GuidanceMode::Overlay => "overlay",
        }
    }
}

/// The lease the supervisor granted, as the stage holds it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Grant {
    /// Its id (never 0).
    pub lease: u64,
    /// How its commands act.
    pub mode: GuidanceMode,
}

/// An accepted command's notes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Accepted {
    /// It carried components a planar arm ignores (linear z, angular, a target's z).
    pub ignored_components: bool,
}

/// The arbiter's memory: the lease held, the last seq applied under it, the counts.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Arbiter {
    allowed: bool,
    grant: Option<Grant>,
    last_seq: u64,
    /// Commands accepted.
    pub accepted: u64,
    /// Commands refused, by reason.
    pub rejections: RejectionCounts,
    /// Accepted commands that carried ignored components.
    pub ignored_components: u64,
}

fn numbers(m: &Motion) -> ([f64; 6], usize) {
    match *m {
        Motion::Target { point, z } => ([point[0], point[1], z, 0.0, 0.0, 0.0], 3),
        Motion::Twist { linear, angular } => (
            [
                linear[0], linear[1], linear[2], angular[0], angular[1], angular[2],
            ],
            6,
        ),
        Motion::JointJog { velocities, .. } => {
            ([velocities[0], velocities[1], 0.0, 0.0, 0.0, 0.0], 2)
        }
        Motion::End | Motion::Malformed(_) => ([0.0; 6], 0),
    }
}

/// The command's own content: finite and plausible numbers, the base frame, this arm's
/// joints, no displacements.
fn content(c: &TeleopCommand) -> Result<(), Rejection> {
    let (values, n) = numbers(&c.motion);
    if values[..n].iter().any(|v| !v.is_finite()) {
        return Err(Rejection::NonFinite);
    }
    if values[..n].iter().any(|v| v.abs() > PLAUSIBLE_MAGNITUDE) {
        return Err(Rejection::Implausible);
    }
    if c.frame == Frame::Other {
        return Err(Rejection::WrongFrame);
    }
    if let Motion::JointJog {
        names,
        count,
        displacements,
        ..
    } = c.motion
    {
        let named = &names[..(count as usize).min(2)];
        let unknown = count > 2
            || named
                .iter()
                .any(|n| matches!(n, JointName::Unknown | JointName::None))
            || (count == 2 && names[0] == names[1]);
        if unknown {
            return Err(Rejection::UnknownJoint);
        }
        if displacements {
            return Err(Rejection::Displacement);
        }
    }
    Ok(())
}

impl Arbiter {
    /// An arbiter on a robot that allows remote guidance or not.
    pub fn new(remote_guidance_allowed: bool) -> Arbiter {
        Arbiter {
            allowed: remote_guidance_allowed,
            ..Arbiter::default()
        }
    }

    /// The lease held, if any.
    pub fn grant(&self) -> Option<Grant> {
        self.grant
    }

    /// The last seq applied under the lease.
    pub fn last_seq(&self) -> u64 {
        self.last_seq
    }

    /// A new lease: its seq starts again.
    pub fn on_grant(&mut self, g: Grant) {
        self.grant = Some(g);
        self.last_seq = 0;
    }

    /// The lease is gone (released, expired, revoked): every later command is refused.
    pub fn on_revoke(&mut self) {
        self.grant = None;
    }

    /// Applies the checks in order; an accepted command's seq becomes the last.
    pub fn judge(&mut self, c: &TeleopCommand, running: bool) -> Result<Accepted, Rejection> {
        let verdict = self.check(c, running);
        match verdict {
            Ok(a) => {
                self.accepted += 1;
                self.ignored_components += a.ignored_components as u64;
                self.last_seq = c.seq;
            }
            Err(r) => self.rejections.add(r),
        }
        verdict
    }

    fn check(&self, c: &TeleopCommand, running: bool) -> Result<Accepted, Rejection> {
        match c.motion {
            Motion::Malformed(Malformed::Oversize) => return Err(Rejection::Oversize),
            Motion::Malformed(Malformed::Undecodable) => return Err(Rejection::Malformed),
            _ => {}
        }
        if !self.allowed {
            return Err(Rejection::RemoteGuidanceNotAllowed);
        }
        if !running {
            return Err(Rejection::NotRunning);
        }
        content(c)?;
        let Some(grant) = self.grant else {
            return Err(Rejection::NoLease);
        };
        if c.lease != grant.lease {
            return Err(Rejection::WrongLease);
        }
        if c.seq <= self.last_seq {
            return Err(Rejection::OldSeq);
        }
        let ignored = match c.motion {
            Motion::Target { z, .. } => z != 0.0,
            Motion::Twist { linear, angular } => {
                linear[2] != 0.0 || angular.iter().any(|v| *v != 0.0)
            }
            _ => false,
        };
        Ok(Accepted {
            ignored_components: ignored,
        })
    }
}
