//! Remote guidance on the supervisor's side (TELEOP.md T2, T10): the lease table, the
//! operator's commands passed on to the controller (a command under the lease held renews
//! it), and what a lost lease leads to. The supervisor's clock judges the lease; the
//! controller's teleop stage is told every grant and end, and judges every command again.

use rehab_common::commands::{TeleopMode, TeleopRequest};
use rehab_common::teleop::lease::{Acquire, LeaseTable};
use rehab_common::teleop::sample::kind;
use rehab_common::teleop::sample::source;
use rehab_common::teleop::sample::{to_sample, TeleopSample};
use rehab_common::teleop::stage::LeaseEnd;
use rehab_common::teleop::{Grant, GuidanceMode, LostAction, TeleopConfig, TeleopInput};

/// A role's rank for takeovers: an admin outranks a therapist.
pub fn rank_of(role: &str) -> Option<u8> {
    match role {
        "therapist" => Some(1),
        "admin" => Some(2),
        _ => None,
    }
}

/// Who the ROS 2 ingress's standing lease names as its holder.
pub const STANDING_HOLDER: &str = "ros2";

/// What a lease request came to.
#[derive(Debug, Clone, PartialEq)]
pub struct Answer {
    /// Granted (or renewed, released).
    pub accepted: bool,
    /// Why, in words.
    pub reason: String,
    /// The lease granted.
    pub lease: Option<u64>,
    /// Inputs for the controller's stage.
    pub inputs: Vec<TeleopInput>,
    /// The audit line, for the session's events.
    pub audit: String,
}

/// What the supervisor keeps of remote guidance.
#[derive(Debug)]
pub struct Guidance {
    table: LeaseTable,
    allowed: bool,
    lost_action: LostAction,
    /// A lost lease paused the session: its resume hands back.
    paused_by_loss: bool,
    /// `[teleop] ros2_standing_lease`: the ROS 2 ingress (which knows no lease) is granted one
    /// at the start.
    standing_wanted: bool,
    /// That standing lease while it stands: any operator's acquire or a stop revokes it.
    standing: Option<u64>,
    /// Commands passed on, and dropped here (no lease held, a wrong one).
    pub forwarded: u64,
    /// Leases lost by expiry.
    pub expired: u64,
    /// Leases granted (takeovers included).
    pub granted: u64,
    /// Lease requests refused.
    pub refused: u64,
}

fn mode_of(m: TeleopMode) -> GuidanceMode {
    match m {
        TeleopMode::Replace => GuidanceMode::Replace,
        TeleopMode::Overlay => GuidanceMode::Overlay,
    }
}

impl Guidance {
    /// The guidance of a robot's `[teleop]` table; lease ids start from `first_id`.
    pub fn new(cfg: &TeleopConfig, first_id: u64) -> Guidance {
        Guidance {
            table: LeaseTable::new(cfg.lease_ttl_s, first_id),
            allowed: cfg.remote_guidance_allowed,
            lost_action: cfg.lost_action,
            paused_by_loss: false,
            standing_wanted: cfg.ros2_standing_lease,
            standing: None,
            forwarded: 0,
            expired: 0,
            granted: 0,
            refused: 0,
        }
    }

    /// The holder's name, if a lease is held.
    pub fn holder(&self) -> Option<&str> {
        match self.standing {
            Some(_) => Some(STANDING_HOLDER),
            None => self.table.holder().map(|h| h.operator.as_str()),
        }
    }

    /// The session starts: with `ros2_standing_lease` (and remote guidance allowed), the ROS 2
    /// ingress is granted its standing lease (replace mode); the audit line and the grant.
    pub fn start(&mut self) -> Option<(String, TeleopSample)> {
        if !(self.standing_wanted && self.allowed) {
            return None;
        }
        let lease = self.table.reserve_id();
        self.standing = Some(lease);
        self.granted += 1;
        let grant = Grant {
            lease,
            mode: GuidanceMode::Replace,
        };
        Some((
            format!("lease {lease} granted to {STANDING_HOLDER} (ros2_standing_lease)"),
            to_sample(&TeleopInput::Grant(grant)),
        ))
    }

    /// Ends the standing lease, if it stands: its audit line.
    fn revoke_standing(&mut self, by: &str) -> Option<String> {
        let lease = self.standing.take()?;
        Some(format!(
            "lease {lease} of {STANDING_HOLDER} revoked by {by}"
        ))
    }

    /// Answers a lease request at `now_ns`.
    pub fn request(&mut self, req: &TeleopRequest, now_ns: u64) -> Answer {
        let a = self.answer(req, now_ns);
        self.refused += !a.accepted as u64;
        self.granted += a.inputs.iter().any(|i| matches!(i, TeleopInput::Grant(_))) as u64;
        a
    }

    /// Whether the robot allows remote guidance.
    pub fn allowed(&self) -> bool {
        self.allowed
    }

    fn answer(&mut self, req: &TeleopRequest, now_ns: u64) -> Answer {
        let refuse = |reason: String| Answer {
            accepted: false,
            audit: format!("refused: {reason}"),
            reason,
            lease: None,
            inputs: Vec::new(),
        };
        match req {
            _ if !self.allowed => refuse("this robot does not allow remote guidance (robot_pc.toml [teleop] remote_guidance_allowed)".into()),
            TeleopRequest::Acquire { operator, role, mode, force } => {
                let Some(rank) = rank_of(role) else {
                    return refuse(format!("role `{role}` may not guide the arm"));
                };
                let acquire = Acquire { operator: operator.clone(), rank, mode: mode_of(*mode), force: *force };
                let revoked = self.revoke_standing(&format!("{operator}'s acquire"));
                match self.table.acquire(&acquire, now_ns) {
                    Err(e) => refuse(e.to_string()),
                    Ok(g) => {
                        let mut inputs = Vec::new();
                        let mut audit = format!("lease {} granted to {operator} ({role}, {})", g.lease, acquire.mode.name());
                        if let Some(revoked) = revoked {
                            inputs.push(TeleopInput::LeaseEnded(LeaseEnd::Revoked));
                            audit = format!("{revoked}; {audit}");
                        }
                        if let Some(from) = &g.taken_from {
                            inputs.push(TeleopInput::LeaseEnded(LeaseEnd::Revoked));
                            audit = format!("{audit}: taken over from {} (lease {})", from.operator, from.lease);
                        }
                        if !g.renewed {
                            inputs.push(TeleopInput::Grant(Grant { lease: g.lease, mode: acquire.mode }));
                        }
                        Answer { accepted: true, reason: audit.clone(), lease: Some(g.lease), inputs, audit }
                    }
                }
            }
            TeleopRequest::Renew(lease) => match self.table.renew(*lease, now_ns) {
                true => Answer { accepted: true, reason: format!("lease {lease} renewed"), lease: Some(*lease), inputs: Vec::new(), audit: String::new() },
                false => refuse(format!("lease {lease} is not held")),
            },
            TeleopRequest::Release(lease) => match self.table.release(*lease) {
                Some(h) => Answer {
                    accepted: true,
                    reason: format!("lease {lease} released"),
                    lease: None,
                    inputs: vec![TeleopInput::LeaseEnded(LeaseEnd::Released)],
                    audit: format!("lease {lease} released by {}", h.operator),
                },
                None => refuse(format!("lease {lease} is not held")),
            },
        }
    }

    /// An operator's command, passed on to the controller (which judges it whole); one under
    /// the lease held renews it.
    pub fn command(&mut self, mut s: TeleopSample, now_ns: u64) -> TeleopSample {
        if s.source == source::ROS2 {
            // ROS 2 knows no lease: its commands claim the standing one, or none.
            s.lease = self.standing.unwrap_or(0);
        }
        let is_command = matches!(s.kind, kind::TARGET..=kind::UNDECODABLE);
        if is_command {
            self.table.renew(s.lease, now_ns);
        }
        self.forwarded += 1;
        s.apply_tick = 0;
        s
    }

    /// The lease lapsed by `now_ns`: the stage is told, and whether the session pauses.
    pub fn expire(&mut self, now_ns: u64) -> Option<(String, TeleopSample, bool)> {
        let h = self.table.expire(now_ns)?;
        self.expired += 1;
        let pause = self.lost_action == LostAction::Pause;
        self.paused_by_loss = pause;
        let audit = format!(
            "lease {} of {} expired: robot holding{}",
            h.lease,
            h.operator,
            if pause {
                ", session paused"
            } else {
                ", handing back"
            }
        );
        Some((
            audit,
            to_sample(&TeleopInput::LeaseEnded(LeaseEnd::Expired)),
            pause,
        ))
    }

    /// A Stop or protective stop: the lease ends (its holder's later commands are refused).
    pub fn stopped(&mut self) -> Option<(String, TeleopSample)> {
        let audit = match self.revoke_standing("the stop") {
            Some(audit) => audit,
            None => {
                let h = self.table.revoke()?;
                format!("lease {} of {} revoked by the stop", h.lease, h.operator)
            }
        };
        Some((
            audit,
            to_sample(&TeleopInput::LeaseEnded(LeaseEnd::Stopped)),
        ))
    }

    /// The session resumed: after a lost lease paused it, the reference hands back.
    pub fn resumed(&mut self) -> Option<TeleopSample> {
        std::mem::take(&mut self.paused_by_loss).then(|| to_sample(&TeleopInput::HandBack))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn acquire(name: &str, role: &str, force: bool) -> TeleopRequest {
        TeleopRequest::Acquire {
            operator: name.into(),
            role: role.into(),
            mode: TeleopMode::Replace,
            force,
        }
    }

    #[test]
    fn the_lease_is_granted_refused_taken_over_expired_and_handed_back_as_the_stage_is_told() {
        let cfg = TeleopConfig {
            remote_guidance_allowed: true,
            ..TeleopConfig::default()
        };
        let mut g = Guidance::new(&cfg, 100);
        let a = g.request(&acquire("ana", "therapist", false), 0);
        assert_eq!((a.accepted, a.lease), (true, Some(100)));
        assert_eq!(
            a.inputs,
            vec![TeleopInput::Grant(Grant {
                lease: 100,
                mode: GuidanceMode::Replace
            })]
        );
        let b = g.request(&acquire("ben", "therapist", false), 1);
        assert!(
            !b.accepted && b.reason.contains("held by ana"),
            "{}",
            b.reason
        );
        assert!(!g.request(&acquire("eve", "viewer", false), 1).accepted);
        // An admin takes over with force: the old lease ends, the new one is granted, audited.
        let c = g.request(&acquire("root", "admin", true), 2);
        assert!(
            c.accepted && c.audit.contains("taken over from ana"),
            "{}",
            c.audit
        );
        assert_eq!(c.inputs[0], TeleopInput::LeaseEnded(LeaseEnd::Revoked));
        // A command under the lease renews it; its silence lets it expire: the session pauses,
        // and its resume hands back.
        let mut s = to_sample(&TeleopInput::HandBack);
        s.kind = kind::TWIST;
        s.lease = 101;
        g.command(s, 900_000_000);
        assert!(g.expire(1_800_000_000).is_none());
        let (audit, ended, pause) = g.expire(1_900_000_001).unwrap();
        assert!(pause && audit.contains("expired"), "{audit}");
        assert_eq!(ended.kind, kind::LEASE_ENDED);
        assert_eq!(g.resumed().map(|s| s.kind), Some(kind::HAND_BACK));
        assert_eq!(g.resumed(), None);
        // Where the robot does not allow it, nothing is granted.
        let mut off = Guidance::new(&TeleopConfig::default(), 1);
        assert!(!off.request(&acquire("ana", "therapist", false), 0).accepted);
    }

    #[test]
    fn the_standing_ros2_lease_claims_ros2_commands_until_an_acquire_or_a_stop_revokes_it() {
        let cfg = TeleopConfig {
            remote_guidance_allowed: true,
            ros2_standing_lease: true,
            ..TeleopConfig::default()
        };
        let ros2 = |lease: u64| TeleopSample {
            kind: kind::TWIST,
            source: source::ROS2,
            lease,
            ..TeleopSample::default()
        };
        let mut g = Guidance::new(&cfg, 50);
        let (audit, grant) = g.start().expect("granted at the start");
        assert!(audit.contains("lease 50 granted to ros2"), "{audit}");
        assert_eq!((grant.kind, grant.lease), (kind::GRANT, 50));
        assert_eq!(g.holder(), Some(STANDING_HOLDER));
        // Whatever lease a ROS 2 sample carried, it claims the standing one; it never expires.
        assert_eq!(g.command(ros2(7), 0).lease, 50);
        assert!(g.expire(u64::MAX / 2).is_none());
        // A therapist's acquire revokes it first, audited; ROS 2 then claims none.
        let a = g.request(&acquire("ana", "therapist", false), 1);
        assert!(a.accepted, "{}", a.reason);
        assert!(
            a.audit
                .contains("lease 50 of ros2 revoked by ana's acquire"),
            "{}",
            a.audit
        );
        assert_eq!(a.inputs[0], TeleopInput::LeaseEnded(LeaseEnd::Revoked));
        assert_eq!(a.lease, Some(51));
        assert_eq!(g.command(ros2(50), 2).lease, 0);
        // A stop revokes a standing lease too.
        let mut h = Guidance::new(&cfg, 1);
        h.start();
        let (audit, ended) = h.stopped().unwrap();
        assert!(audit.contains("of ros2 revoked by the stop"), "{audit}");
        assert_eq!(ended.kind, kind::LEASE_ENDED);
        assert_eq!(h.holder(), None);
        // Off by default: no standing lease.
        let mut off = Guidance::new(
            &TeleopConfig {
                remote_guidance_allowed: true,
                ..TeleopConfig::default()
            },
            1,
        );
        assert!(off.start().is_none());
    }
}
