//! The lease (TELEOP.md T10, IEC 60204-1 §9.2.7's one control station at a time): one remote
//! operator guides at a time. Acquired, renewed (by any accepted command or a renew) and
//! released by commands on `rehab/<robot>/cmd`; a second operator is refused with the holder's
//! name and since when; a takeover needs a higher role and `force`. It expires once not
//! renewed within its time to live. Pure: the supervisor gives it its clock and carries out
//! what it decides (the controller's teleop stage is told every grant and end).

use super::arbiter::GuidanceMode;

/// Who holds a lease.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Holder {
    /// The lease id (never 0).
    pub lease: u64,
    /// The operator's user name (as the clinic authenticated it).
    pub operator: String,
    /// Their role's rank (a takeover needs a higher one).
    pub rank: u8,
    /// How their commands act.
    pub mode: GuidanceMode,
    /// When it was granted, CLOCK_MONOTONIC ns.
    pub since_ns: u64,
    /// When it lapses unless renewed, ns.
    pub expires_ns: u64,
}

/// An operator's acquire.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Acquire {
    /// Their user name.
    pub operator: String,
    /// Their role's rank.
    pub rank: u8,
    /// The mode asked for.
    pub mode: GuidanceMode,
    /// Take over from a holder of a lower rank.
    pub force: bool,
}

/// An acquire granted.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Granted {
    /// The lease now held.
    pub lease: u64,
    /// The holder it was taken from, if this was a takeover (audited).
    pub taken_from: Option<Holder>,
    /// The holder's own lease again (an operator acquiring twice keeps theirs).
    pub renewed: bool,
}

/// An acquire refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Refusal {
    /// Someone else holds it.
    #[error("remote guidance is held by {holder} since {since_s:.1} s ago")]
    Held {
        /// Their name.
        holder: String,
        /// How long ago they acquired it, s.
        since_s: f64,
    },
    /// Someone of the same or a higher role holds it (a takeover needs a higher one).
    #[error("remote guidance is held by {holder}, whose role is not below yours: no takeover")]
    NotOutranked {
        /// Their name.
        holder: String,
    },
}

/// The robot's one lease.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LeaseTable {
    holder: Option<Holder>,
    next: u64,
    ttl_ns: u64,
}

impl LeaseTable {
    /// No holder; leases live `ttl_s` from their last renewal; ids count from `first_id`.
    pub fn new(ttl_s: f64, first_id: u64) -> LeaseTable {
        LeaseTable {
            holder: None,
            next: first_id.max(1),
            ttl_ns: (ttl_s * 1e9) as u64,
        }
    }

    /// A fresh id no lease of the table will take, for a lease held outside it (the ROS 2
    /// ingress's standing lease, which never expires).
    pub fn reserve_id(&mut self) -> u64 {
        let id = self.next;
        self.next += 1;
        id
    }

    /// Who holds it.
    pub fn holder(&self) -> Option<&Holder> {
        self.holder.as_ref()
    }

    /// Grants, renews (the same operator), takes over (a higher rank with `force`) or refuses.
    pub fn acquire(&mut self, req: &Acquire, now_ns: u64) -> Result<Granted, Refusal> {
        if let Some(h) = &mut self.holder {
            if h.operator == req.operator && h.mode == req.mode {
                h.expires_ns = now_ns + self.ttl_ns;
                return Ok(Granted {
                    lease: h.lease,
                    taken_from: None,
                    renewed: true,
                });
            }
            let forced = req.force && req.rank > h.rank;
            if !forced {
                return Err(match req.force {
                    true => Refusal::NotOutranked {
                        holder: h.operator.clone(),
                    },
                    false => Refusal::Held {
                        holder: h.operator.clone(),
                        since_s: now_ns.saturating_sub(h.since_ns) as f64 / 1e9,
                    },
                });
            }
        }
        let lease = self.next;
        self.next += 1;
        let taken_from = self.holder.replace(Holder {
            lease,
            operator: req.operator.clone(),
            rank: req.rank,
            mode: req.mode,
            since_ns: now_ns,
            expires_ns: now_ns + self.ttl_ns,
        });
        Ok(Granted {
            lease,
            taken_from,
            renewed: false,
        })
    }

    /// Renews lease `lease` (false: not the lease held).
    pub fn renew(&mut self, lease: u64, now_ns: u64) -> bool {
        match &mut self.holder {
            Some(h) if h.lease == lease => {
                h.expires_ns = now_ns + self.ttl_ns;
                true
            }
            _ => false,
        }
    }

    /// Its holder gives lease `lease` back.
    pub fn release(&mut self, lease: u64) -> Option<Holder> {
        match &self.holder {
            Some(h) if h.lease == lease => self.holder.take(),
            _ => None,
        }
    }

    /// The holder whose lease lapsed by `now_ns`, if any (it is no longer held).
    pub fn expire(&mut self, now_ns: u64) -> Option<Holder> {
        match &self.holder {
            Some(h) if now_ns >= h.expires_ns => self.holder.take(),
            _ => None,
        }
    }

    /// Ends the lease whatever its state (a Stop, the session's end).
    pub fn revoke(&mut self) -> Option<Holder> {
        self.holder.take()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn req(name: &str, rank: u8, force: bool) -> Acquire {
        Acquire {
            operator: name.into(),
            rank,
            mode: GuidanceMode::Replace,
            force,
        }
    }

    #[test]
    fn one_holder_at_a_time_a_takeover_only_from_above_and_expiry_on_its_clock() {
        let mut t = LeaseTable::new(1.0, 40);
        let s = 1_000_000_000;
        let a = t.acquire(&req("ana", 1, false), s).unwrap();
        assert_eq!((a.lease, a.renewed), (40, false));
        // A second operator: refused, naming the holder and since when.
        let e = t
            .acquire(&req("ben", 1, false), s + 500_000_000)
            .unwrap_err();
        assert_eq!(
            e.to_string(),
            "remote guidance is held by ana since 0.5 s ago"
        );
        // Force from the same rank: still refused.
        assert!(matches!(
            t.acquire(&req("ben", 1, true), s),
            Err(Refusal::NotOutranked { .. })
        ));
        // Ana again: the same lease, renewed.
        assert_eq!(
            t.acquire(&req("ana", 1, false), s + 600_000_000)
                .unwrap()
                .lease,
            40
        );
        assert!(t.expire(s + 1_599_999_999).is_none());
        assert!(t.renew(40, s + 1_500_000_000) && !t.renew(41, s));
        assert_eq!(
            t.expire(s + 2_500_000_000).map(|h| h.operator),
            Some("ana".into())
        );
        // Taken over by a higher role with force: audited with the holder it replaced.
        t.acquire(&req("ana", 1, false), 10 * s).unwrap();
        let g = t.acquire(&req("root", 2, true), 10 * s).unwrap();
        assert_eq!(g.taken_from.map(|h| h.operator), Some("ana".into()));
        assert_eq!(t.holder().unwrap().lease, g.lease);
        assert!(t.release(40).is_none());
        assert_eq!(t.release(g.lease).map(|h| h.operator), Some("root".into()));
        assert!(t.holder().is_none());
    }
}
