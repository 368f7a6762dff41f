//! Every remote-guidance input the controller judged (TELEOP.md T10): each becomes a record of
//! the recording's `/teleop/command` channel, and the session's ledger counts them — applied,
//! noted, refused by reason — and times each hop of the way (the client's send, the robot's
//! receipt, the controller's verdict; all CLOCK_MONOTONIC of this host, so a client elsewhere
//! gives no client hop).

use std::collections::BTreeMap;

use rehab_common::teleop::sample::{kind, verdict, TeleopVerdict};
use rehab_common::teleop::{Rejection, Source};
use rehab_recording::schema::TeleopCommandRecord;
use serde::Serialize;

/// At most this many latencies are kept per hop (the first of a session; 8 MB).
const MAX_LATENCIES: usize = 1 << 20;

/// The name of an input's kind.
pub fn kind_name(code: u8) -> &'static str {
    match code {
        kind::TARGET => "target",
        kind::TWIST => "twist",
        kind::JOINT_JOG => "joint_jog",
        kind::END => "end",
        kind::OVERSIZE => "oversize",
        kind::UNDECODABLE => "undecodable",
        kind::GRANT => "grant",
        kind::LEASE_ENDED => "lease_ended",
        kind::HAND_BACK => "hand_back",
        _ => "unknown",
    }
}

/// The name of a verdict code: `applied`, `noted`, or the refusal's reason.
pub fn verdict_name(code: u8) -> &'static str {
    match code {
        verdict::APPLIED => "applied",
        verdict::NOTED => "noted",
        c => Rejection::ALL
            .get(c.saturating_sub(verdict::REJECTED) as usize)
            .map_or("unknown", |r| r.name()),
    }
}

/// The reason a command was refused, if it was one (lease events and hand-backs are not).
pub fn refusal(v: &TeleopVerdict) -> Option<&'static str> {
    let is_command = matches!(v.input.kind, kind::TARGET..=kind::UNDECODABLE);
    (is_command && v.verdict >= verdict::REJECTED).then(|| verdict_name(v.verdict))
}

/// One hop's latency over the session, ms.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, schemars::JsonSchema)]
pub struct HopLatency {
    /// Inputs timed.
    pub n: u64,
    /// Median, ms.
    pub p50_ms: f64,
    /// 99th percentile, ms.
    pub p99_ms: f64,
    /// 99.9th percentile, ms.
    pub p999_ms: f64,
    /// Maximum, ms.
    pub max_ms: f64,
}

/// The percentiles of latencies in ns (`rehab bench teleop`'s floor, measured as the hops are).
pub fn latency_of(ns: Vec<u64>) -> HopLatency {
    HopLatency::of(ns)
}

impl HopLatency {
    fn of(mut ns: Vec<u64>) -> HopLatency {
        ns.sort_unstable();
        let at = |q: f64| {
            let i = ((ns.len() as f64 * q).ceil() as usize).clamp(1, ns.len()) - 1;
            ns[i] as f64 / 1e6
        };
        match ns.len() {
            0 => HopLatency::default(),
            n => HopLatency {
                n: n as u64,
                p50_ms: at(0.5),
                p99_ms: at(0.99),
                p999_ms: at(0.999),
                max_ms: ns[n - 1] as f64 / 1e6,
            },
        }
    }
}

/// What the session's verdicts came to, for `summary.json`.
#[derive(Debug, Clone, Default, Serialize, schemars::JsonSchema)]
pub struct VerdictCounts {
    /// Commands applied.
    pub applied: u64,
    /// Lease events and hand-backs taken.
    pub noted: u64,
    /// Commands refused, by reason (every reason listed, zeros included).
    pub refused_by_reason: BTreeMap<String, u64>,
    /// Latency per hop: `client_to_robot` (a client on this host), `robot_to_applied` (the
    /// link's receipt to the controller's verdict), `client_to_applied`, `clinic_to_applied`
    /// (a command the clinic relayed, from its receipt there, on this host).
    pub latency: BTreeMap<String, HopLatency>,
}

/// The session's verdicts so far.
#[derive(Debug, Default)]
pub struct Ledger {
    applied: u64,
    noted: u64,
    refused: [u64; Rejection::ALL.len()],
    client_to_robot: Vec<u64>,
    robot_to_applied: Vec<u64>,
    client_to_applied: Vec<u64>,
    clinic_to_applied: Vec<u64>,
}

fn keep(v: &mut Vec<u64>, from: u64, to: u64) {
    if from != 0 && to >= from && v.len() < MAX_LATENCIES {
        v.push(to - from);
    }
}

impl Ledger {
    /// Counts one verdict; its record for the recording.
    pub fn take(&mut self, v: &TeleopVerdict) -> TeleopCommandRecord {
        let s = &v.input;
        match v.verdict {
            verdict::APPLIED => self.applied += 1,
            verdict::NOTED => self.noted += 1,
            c => {
                let i = c.saturating_sub(verdict::REJECTED) as usize;
                if let Some(n) = self.refused.get_mut(i) {
                    *n += 1;
                }
            }
        }
        let is_command = matches!(s.kind, kind::TARGET..=kind::UNDECODABLE);
        if is_command {
            keep(&mut self.client_to_robot, s.t_client_ns, s.t_robot_ns);
            keep(&mut self.robot_to_applied, s.t_robot_ns, v.t_applied_ns);
            keep(&mut self.client_to_applied, s.t_client_ns, v.t_applied_ns);
            keep(&mut self.clinic_to_applied, s.t_clinic_ns, v.t_applied_ns);
        }
        TeleopCommandRecord {
            tick: v.tick,
            lease: s.lease,
            seq: s.seq,
            source: Source::from_code(s.source)
                .map_or("unknown", Source::name)
                .to_string(),
            kind: kind_name(s.kind).to_string(),
            verdict: verdict_name(v.verdict).to_string(),
            t_client_ns: s.t_client_ns,
            t_clinic_ns: s.t_clinic_ns,
            t_robot_ns: s.t_robot_ns,
            t_applied_ns: v.t_applied_ns,
            values: s.values,
        }
    }

    /// The counts and latencies.
    pub fn counts(&self) -> VerdictCounts {
        VerdictCounts {
            applied: self.applied,
            noted: self.noted,
            refused_by_reason: Rejection::ALL
                .iter()
                .zip(self.refused)
                .map(|(r, n)| (r.name().to_string(), n))
                .collect(),
            latency: [
                ("client_to_robot", &self.client_to_robot),
                ("robot_to_applied", &self.robot_to_applied),
                ("client_to_applied", &self.client_to_applied),
                ("clinic_to_applied", &self.clinic_to_applied),
            ]
            .into_iter()
            .map(|(k, v)| (k.to_string(), HopLatency::of(v.clone())))
            .collect(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rehab_common::teleop::sample::TeleopSample;

    fn judged(kind: u8, verdict: u8, t: [u64; 3]) -> TeleopVerdict {
        TeleopVerdict {
            input: TeleopSample {
                kind,
                t_client_ns: t[0],
                t_robot_ns: t[1],
                ..TeleopSample::default()
            },
            t_applied_ns: t[2],
            verdict,
            ..TeleopVerdict::default()
        }
    }

    #[test]
    fn verdicts_are_counted_by_reason_and_timed_per_hop() {
        let mut l = Ledger::default();
        for k in 0..100u64 {
            l.take(&judged(
                kind::TWIST,
                verdict::APPLIED,
                [1_000, 1_000 + 1_000_000, 1_000 + 1_000_000 + k * 1_000],
            ));
        }
        let refused = verdict::REJECTED + 1;
        let r = l.take(&judged(kind::TARGET, refused, [0, 5, 6]));
        assert_eq!(r.verdict, Rejection::ALL[1].name());
        assert_eq!((r.kind.as_str(), r.source.as_str()), ("target", "native"));
        l.take(&judged(kind::GRANT, verdict::NOTED, [0, 1, 2]));
        let c = l.counts();
        assert_eq!((c.applied, c.noted), (100, 1));
        assert_eq!(c.refused_by_reason[Rejection::ALL[1].name()], 1);
        assert_eq!(c.refused_by_reason.len(), Rejection::ALL.len());
        assert_eq!(c.refused_by_reason.values().sum::<u64>(), 1);
        let hop = c.latency["client_to_robot"];
        assert_eq!((hop.n, hop.p50_ms, hop.max_ms), (100, 1.0, 1.0));
        let applied = c.latency["robot_to_applied"];
        assert_eq!(applied.n, 101, "the refused target is timed too");
        assert_eq!(applied.max_ms, 0.099);
        assert_eq!(verdict_name(250), "unknown");
        // Only a refused command is published as a refusal.
        assert_eq!(
            refusal(&judged(kind::TARGET, refused, [0, 5, 6])),
            Some(Rejection::ALL[1].name())
        );
        assert_eq!(
            refusal(&judged(kind::TWIST, verdict::APPLIED, [0, 1, 2])),
            None
        );
        assert_eq!(
            refusal(&judged(kind::GRANT, verdict::NOTED, [0, 1, 2])),
            None
        );
    }
}
