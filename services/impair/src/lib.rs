//! `rehab-impair`: a network impairment proxy in user space (TELEOP.md T13; the kernel here has
//! no netem). It listens where a client connects, connects on to the upstream, and carries the
//! bytes both ways through [`Pipe`]s: each chunk is held for a constant delay plus uniform
//! jitter, and the loss model (Bernoulli or Gilbert–Elliott, the delay line's,
//! [`rehab_common::teleop::delay_line::Loss`]) drops chunks as a lossy link drops segments — on
//! TCP a dropped segment is sent again one retransmission timeout later, and the bytes behind
//! it wait (TCP delivers in order), so a lost chunk is delivered `rto` late and holds the rest.
//! Seeded: the same seed and traffic give the same draws. Its statistics are JSON.

// Others build on this crate: every public item says what it is.
#![deny(missing_docs)]

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rehab_common::teleop::delay_line::Loss;
use serde::Serialize;

/// What the proxy does to each direction.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Settings {
    /// The constant one-way delay, µs.
    pub delay_us: u64,
    /// Uniform jitter, ± this many µs.
    pub jitter_us: u64,
    /// The loss model, per chunk.
    pub loss: Loss,
    /// The retransmission timeout a lost chunk costs, µs.
    pub rto_us: u64,
    /// The seed of every draw (each direction of each connection its own stream of it).
    pub seed: u64,
}

/// What one direction did.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
pub struct PipeStats {
    /// Chunks carried.
    pub chunks: u64,
    /// Bytes carried.
    pub bytes: u64,
    /// Chunks the loss model dropped (delivered one retransmission timeout late).
    pub lost: u64,
    /// Chunks held behind an earlier one (head-of-line blocking).
    pub held_in_order: u64,
    /// The largest delay given, µs.
    pub max_delay_us: u64,
    /// The sum of the delays given, µs (the mean is this over `chunks`).
    pub delay_sum_us: u64,
}

/// One direction of one connection: the due time of each chunk, in order.
#[derive(Debug, Clone)]
pub struct Pipe {
    settings: Settings,
    rng: ChaCha8Rng,
    bad: bool,
    last_due_us: u64,
    /// What it did so far.
    pub stats: PipeStats,
}

impl Pipe {
    /// A pipe whose draws come from `settings.seed` and `stream` (the connection and its
    /// direction).
    pub fn new(settings: Settings, stream: u64) -> Pipe {
        let mut rng = ChaCha8Rng::seed_from_u64(settings.seed);
        rng.set_stream(stream);
        Pipe {
            settings,
            rng,
            bad: false,
            last_due_us: 0,
            stats: PipeStats::default(),
        }
    }

    /// When a chunk of `bytes` that arrived at `now_us` is to be delivered: never before an
    /// earlier chunk.
    pub fn due(&mut self, now_us: u64, bytes: usize) -> u64 {
        let s = self.settings;
        let jitter = if s.jitter_us == 0 {
            0
        } else {
            self.rng.gen_range(0..=2 * s.jitter_us) as i64 - s.jitter_us as i64
        };
        let mut due = now_us
            .saturating_add(s.delay_us)
            .saturating_add_signed(jitter)
            .max(now_us);
        if s.loss.draw(&mut self.rng, &mut self.bad) {
            self.stats.lost += 1;
            due = due.saturating_add(s.rto_us);
        }
        if due < self.last_due_us {
            self.stats.held_in_order += 1;
            due = self.last_due_us;
        }
        self.last_due_us = due;
        let delay = due - now_us;
        self.stats.chunks += 1;
        self.stats.bytes += bytes as u64;
        self.stats.max_delay_us = self.stats.max_delay_us.max(delay);
        self.stats.delay_sum_us += delay;
        due
    }
}

/// The proxy's statistics: the settings and both directions summed over its connections.
#[derive(Debug, Clone, Default, Serialize)]
pub struct ProxyStats {
    /// Connections accepted.
    pub connections: u64,
    /// The one-way delay set, ms.
    pub delay_ms: f64,
    /// The jitter set, ± ms.
    pub jitter_ms: f64,
    /// The loss model's long-run rate.
    pub loss_rate: f64,
    /// Client → upstream.
    pub upstream: PipeStats,
    /// Upstream → client.
    pub downstream: PipeStats,
}

impl ProxyStats {
    /// Adds a direction's counts.
    pub fn add(into: &mut PipeStats, s: &PipeStats) {
        into.chunks += s.chunks;
        into.bytes += s.bytes;
        into.lost += s.lost;
        into.held_in_order += s.held_in_order;
        into.max_delay_us = into.max_delay_us.max(s.max_delay_us);
        into.delay_sum_us += s.delay_sum_us;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn settings(loss: Loss) -> Settings {
        Settings {
            delay_us: 50_000,
            jitter_us: 10_000,
            loss,
            rto_us: 200_000,
            seed: 7,
        }
    }

    #[test]
    fn chunks_keep_their_order_their_delay_and_the_loss_rate_and_repeat_for_a_seed() {
        let run = |loss| {
            let mut p = Pipe::new(settings(loss), 1);
            let dues: Vec<u64> = (0..100_000u64).map(|k| p.due(k * 1_000, 100)).collect();
            (dues, p.stats)
        };
        let (a, stats) = run(Loss::Bernoulli(0.05));
        assert_eq!(run(Loss::Bernoulli(0.05)).0, a, "the seed repeats");
        assert!(a.windows(2).all(|w| w[1] >= w[0]), "in order");
        let rate = stats.lost as f64 / stats.chunks as f64;
        assert!((rate - 0.05).abs() < 0.003, "loss {rate}");
        // Every chunk at least the delay less the jitter; a lost one an RTO more.
        assert!(a
            .iter()
            .enumerate()
            .all(|(k, d)| d - k as u64 * 1_000 >= 40_000));
        assert!(stats.max_delay_us >= 240_000, "{stats:?}");
        let (clean, s) = run(Loss::None);
        let mean = s.delay_sum_us as f64 / s.chunks as f64;
        // In order, a chunk waits for the latest due of those before it: the mean lies
        // between the delay and the delay plus the jitter.
        assert!((50_000.0..=60_000.0).contains(&mean), "mean {mean} µs");
        assert_eq!((s.lost, clean.len()), (0, 100_000));
        // Another stream of the same seed draws differently.
        let mut other = Pipe::new(settings(Loss::Bernoulli(0.05)), 2);
        let b: Vec<u64> = (0..1000u64).map(|k| other.due(k * 1_000, 100)).collect();
        assert_ne!(b, a[..1000]);
    }
}
