//! A seeded network in process (TELEOP.md §6, T13): each message is delayed by a constant
//! plus uniform jitter and lost by Bernoulli or Gilbert–Elliott draws; jitter larger than the
//! sending interval reorders. Deterministic for a seed (A13.2), so lockstep tests of delay and
//! loss are bit-identical run to run. Fixed capacity, no allocation.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// How messages are lost.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Loss {
    /// None are.
    None,
    /// Each independently with this probability.
    Bernoulli(f64),
    /// Gilbert–Elliott: a good and a bad state, each message lost with its state's
    /// probability; the state changes between messages.
    GilbertElliott {
        /// P(good → bad) per message.
        p_good_to_bad: f64,
        /// P(bad → good) per message (the mean burst is 1/this).
        p_bad_to_good: f64,
        /// Loss probability in the good state.
        loss_good: f64,
        /// Loss probability in the bad state.
        loss_bad: f64,
    },
}

impl Loss {
    /// Draws whether the next message is lost; `bad` is the Gilbert–Elliott state, carried
    /// from message to message.
    pub fn draw(&self, rng: &mut ChaCha8Rng, bad: &mut bool) -> bool {
        match *self {
            Loss::None => false,
            Loss::Bernoulli(p) => rng.gen::<f64>() < p,
            Loss::GilbertElliott {
                p_good_to_bad,
                p_bad_to_good,
                loss_good,
                loss_bad,
            } => {
                let flip = rng.gen::<f64>();
                *bad = if *bad {
                    flip >= p_bad_to_good
                } else {
                    flip < p_good_to_bad
                };
                let p = if *bad { loss_bad } else { loss_good };
                rng.gen::<f64>() < p
            }
        }
    }

    /// The long-run loss rate.
    pub fn mean_rate(&self) -> f64 {
        match *self {
            Loss::None => 0.0,
            Loss::Bernoulli(p) => p,
            Loss::GilbertElliott {
                p_good_to_bad,
                p_bad_to_good,
                loss_good,
                loss_bad,
            } => {
                let bad = p_good_to_bad / (p_good_to_bad + p_bad_to_good);
                bad * loss_bad + (1.0 - bad) * loss_good
            }
        }
    }
}

/// The line's settings, in ticks.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Impairment {
    /// The constant one-way delay, ticks.
    pub delay_ticks: u64,
    /// Uniform jitter, ± this many ticks.
    pub jitter_ticks: u64,
    /// The loss model.
    pub loss: Loss,
    /// The seed of every draw.
    pub seed: u64,
}

/// What the line did.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct DelayStats {
    /// Messages sent in.
    pub sent: u64,
    /// Lost by the loss model.
    pub lost: u64,
    /// Dropped because the line was full.
    pub overflow: u64,
    /// Delivered.
    pub delivered: u64,
    /// Delivered after a message sent later.
    pub reordered: u64,
}

#[derive(Debug, Clone, Copy)]
struct InFlight<T> {
    due: u64,
    order: u64,
    item: T,
}

/// A delay line holding up to `N` messages in flight.
#[derive(Debug, Clone)]
pub struct DelayLine<T: Copy, const N: usize> {
    slots: [Option<InFlight<T>>; N],
    rng: ChaCha8Rng,
    settings: Impairment,
    bad: bool,
    next_order: u64,
    last_delivered_order: Option<u64>,
    /// What it did so far.
    pub stats: DelayStats,
}

impl<T: Copy, const N: usize> DelayLine<T, N> {
    /// An empty line.
    pub fn new(settings: Impairment) -> DelayLine<T, N> {
        DelayLine {
            slots: [None; N],
            rng: ChaCha8Rng::seed_from_u64(settings.seed),
            settings,
            bad: false,
            next_order: 0,
            last_delivered_order: None,
            stats: DelayStats::default(),
        }
    }

    fn lost(&mut self) -> bool {
        self.settings.loss.draw(&mut self.rng, &mut self.bad)
    }

    /// Sends a message at tick `now`; false if it was lost (or the line was full).
    pub fn send(&mut self, item: T, now: u64) -> bool {
        self.stats.sent += 1;
        let order = self.next_order;
        self.next_order += 1;
        if self.lost() {
            self.stats.lost += 1;
            return false;
        }
        let j = self.settings.jitter_ticks;
        let jitter = if j == 0 {
            0
        } else {
            self.rng.gen_range(0..=2 * j) as i64 - j as i64
        };
        let due = now
            .saturating_add(self.settings.delay_ticks)
            .saturating_add_signed(jitter)
            .max(now);
        match self.slots.iter_mut().find(|s| s.is_none()) {
            Some(slot) => {
                *slot = Some(InFlight { due, order, item });
                true
            }
            None => {
                self.stats.overflow += 1;
                false
            }
        }
    }

    /// The next message due by tick `now` (earliest due first, then in sending order).
    pub fn receive(&mut self, now: u64) -> Option<T> {
        let (i, _) = self
            .slots
            .iter()
            .enumerate()
            .filter_map(|(i, s)| s.map(|f| (i, f)))
            .filter(|(_, f)| f.due <= now)
            .min_by_key(|(_, f)| (f.due, f.order))?;
        let f = self.slots[i].take()?;
        self.stats.delivered += 1;
        if self.last_delivered_order.is_some_and(|last| f.order < last) {
            self.stats.reordered += 1;
        }
        self.last_delivered_order = Some(
            self.last_delivered_order
                .map_or(f.order, |l| l.max(f.order)),
        );
        Some(f.item)
    }

    /// Messages in flight.
    pub fn in_flight(&self) -> usize {
        self.slots.iter().filter(|s| s.is_some()).count()
    }
}
