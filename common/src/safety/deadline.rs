//! The plant's deadline decision within one tick (ARCHITECTURE.md, "Safety": the deadline
//! policy; libfranka's written contract), as pure functions of the times the plant hands in.
//! The plant process reads its clock, asks these what to do, and does it; nothing here reads a
//! clock or waits.
//!
//! - **Real time**: the tick ends at its deadline t0 + (k+1)·Δt. Until its command arrives the
//!   plant also wakes at the last command's arrival plus the hold time (`expiry`), so that a
//!   protective stop for missing commands comes within the hold time of the wall clock, not at
//!   the end of a tick. Once the command is in (or the plant is stopped) nothing is awaited
//!   but the deadline: the plant sleeps until `spin_ns` before it and spins the rest (robot_pc's
//!   `deadline_spin_s`, default 0).
//! - **Lockstep**: the tick ends when its command arrives (bit-identical to the in-process
//!   simulation), at most at `expiry`; after a stop nothing waits for commands and the safe
//!   state is held at the rate.

use crate::safety::StopReason;
use serde::{Deserialize, Serialize};

/// How the plant paces the loop.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum LoopMode {
    /// A monotonic timer at the control rate; a late command is handled by the deadline policy.
    Realtime,
    /// Advance only when the command for the current tick has arrived (bit-identical to the
    /// in-process simulation).
    Lockstep,
}

/// What the plant does next within a tick.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TickWait {
    /// The tick is over: apply the command (or the deadline policy) and publish the next tick.
    Advance,
    /// A wake-up time has passed that is not the end of the tick (the hold time ran out):
    /// look at the inputs and the stops again now.
    Recheck,
    /// Nothing to sleep for: spin once and look again.
    Spin,
    /// Sleep at most this long (a command or an order wakes the plant earlier).
    Sleep {
        /// How long, ns.
        ns: u64,
    },
}

/// The times of one pass through a tick's wait, CLOCK_MONOTONIC ns.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TickTimes {
    /// Now.
    pub now: u64,
    /// The tick's end in real time: t0 + (k+1)·Δt.
    pub deadline: u64,
    /// The last command's arrival plus the hold time.
    pub expiry: u64,
    /// When this tick's JointState went out.
    pub published_at: u64,
    /// The control period Δt, ns.
    pub period_ns: u64,
}

/// The next step of the tick's wait: `has_command` — this tick's command is in; `stopped` —
/// the plant is in protective stop.
pub fn next_wait(
    mode: LoopMode,
    t: &TickTimes,
    has_command: bool,
    stopped: bool,
    spin_ns: u64,
) -> TickWait {
    let wait_until = match (mode, stopped) {
        (LoopMode::Realtime, true) => t.deadline,
        (LoopMode::Realtime, false) if has_command => t.deadline,
        (LoopMode::Realtime, false) => t.deadline.min(t.expiry),
        // After a stop nothing waits for commands: hold the safe state at the rate.
        (LoopMode::Lockstep, true) => t.published_at.saturating_add(t.period_ns),
        (LoopMode::Lockstep, false) if has_command => return TickWait::Advance,
        (LoopMode::Lockstep, false) => t.expiry,
    };
    if t.now >= wait_until {
        return match mode {
            LoopMode::Lockstep => TickWait::Advance,
            LoopMode::Realtime if t.now >= t.deadline => TickWait::Advance,
            LoopMode::Realtime => TickWait::Recheck,
        };
    }
    let left = wait_until - t.now;
    let sleep_ns = match (mode, has_command || stopped) {
        // Nothing left to wait for but the deadline: sleep short of it, then spin.
        (LoopMode::Realtime, true) => left.saturating_sub(spin_ns),
        _ => left,
    };
    match sleep_ns {
        0 => TickWait::Spin,
        ns => TickWait::Sleep { ns },
    }
}

/// The stops the clock decides: the supervisor's heartbeat silent for longer than its timeout,
/// or this tick's command missing while the last one has been in force for the hold time.
/// The heartbeat comes first (a lost supervisor is the cause when both hold).
pub fn clock_stop(
    now: u64,
    last_heard: u64,
    supervisor_timeout_ns: u64,
    has_command: bool,
    expiry: u64,
) -> Option<StopReason> {
    if now.saturating_sub(last_heard) > supervisor_timeout_ns {
        Some(StopReason::SupervisorLost)
    } else if !has_command && now >= expiry {
        Some(StopReason::CommandTimeout)
    } else {
        None
    }
}

/// An overrun of the plant's loop (real time): the tick just published at `published_at` is
/// already past its `deadline`, by `late_ns`, and that cost `lost` whole periods (the one it
/// missed and every one it slept through). `None`: in time.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Overrun {
    /// How far past its deadline the tick was published, ns.
    pub late_ns: u64,
    /// Whole periods lost (at least 1).
    pub lost: u64,
}

/// Whether publishing at `published_at` overran the tick's `deadline`, and by how much.
pub fn overrun(published_at: u64, deadline: u64, period_ns: u64) -> Option<Overrun> {
    let late_ns = published_at.checked_sub(deadline)?;
    Some(Overrun {
        late_ns,
        lost: late_ns / period_ns.max(1) + 1,
    })
}

/// The tick clock re-anchored at `now` for tick `k`: the `t0` that puts tick `k`'s deadline
/// (t0 + (k+1)·Δt) one full period after `now`.
pub fn anchored_t0(now: u64, k: u64, period_ns: u64) -> u64 {
    (now + period_ns).saturating_sub((k + 1).saturating_mul(period_ns))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_overrun_counts_the_periods_it_lost_and_one_in_time_is_none() {
        const P: u64 = 1_000_000;
        assert_eq!(overrun(999_999, 1_000_000, P), None);
        assert_eq!(
            overrun(1_000_000, 1_000_000, P),
            Some(Overrun {
                late_ns: 0,
                lost: 1
            })
        );
        assert_eq!(
            overrun(1_500_000, 1_000_000, P),
            Some(Overrun {
                late_ns: 500_000,
                lost: 1
            })
        );
        assert_eq!(
            overrun(3_500_000, 1_000_000, P),
            Some(Overrun {
                late_ns: 2_500_000,
                lost: 3
            })
        );
    }

    #[test]
    fn the_re_anchored_clock_gives_the_tick_a_full_period_from_now() {
        const P: u64 = 1_000_000;
        for (now, k) in [(5_300_000, 4), (123_456_789, 100), (2_000_000, 0)] {
            let t0 = anchored_t0(now, k, P);
            assert_eq!(t0 + (k + 1) * P, now + P, "now {now}, tick {k}");
        }
        // A tick number beyond the clock's origin saturates rather than wrapping.
        assert_eq!(anchored_t0(1_000, 10, P), 0);
    }

    const MS: u64 = 1_000_000;

    fn times(now: u64) -> TickTimes {
        // Tick published at 100 ms; deadline 101 ms; the last command came at 95 ms and the
        // hold time is 20 ms, so it expires at 115 ms.
        TickTimes {
            now,
            deadline: 101 * MS,
            expiry: 115 * MS,
            published_at: 100 * MS,
            period_ns: MS,
        }
    }

    #[test]
    fn real_time_waits_for_the_deadline_and_advances_at_it() {
        let rt = LoopMode::Realtime;
        assert_eq!(
            next_wait(rt, &times(100 * MS), false, false, 0),
            TickWait::Sleep { ns: MS }
        );
        // The command is in: still the deadline, never earlier.
        assert_eq!(
            next_wait(rt, &times(100 * MS + 400_000), true, false, 0),
            TickWait::Sleep { ns: 600_000 }
        );
        assert_eq!(
            next_wait(rt, &times(101 * MS), true, false, 0),
            TickWait::Advance
        );
        // A late wake-up advances at once: a missed tick, the policy holds the command.
        assert_eq!(
            next_wait(rt, &times(103 * MS), false, false, 0),
            TickWait::Advance
        );
    }

    #[test]
    fn the_deadline_spin_sleeps_short_of_the_deadline_only_once_nothing_else_is_awaited() {
        let rt = LoopMode::Realtime;
        let spin = 250_000;
        assert_eq!(
            next_wait(rt, &times(100 * MS), true, false, spin),
            TickWait::Sleep { ns: 750_000 }
        );
        assert_eq!(
            next_wait(rt, &times(101 * MS - 100_000), true, false, spin),
            TickWait::Spin
        );
        // Still waiting for the command: the whole way, a command wakes the plant.
        assert_eq!(
            next_wait(rt, &times(100 * MS), false, false, spin),
            TickWait::Sleep { ns: MS }
        );
    }

    #[test]
    fn the_hold_time_wakes_the_plant_before_the_deadline_when_it_runs_out_first() {
        let mut t = times(100 * MS);
        t.expiry = 100 * MS + 300_000;
        let rt = LoopMode::Realtime;
        assert_eq!(
            next_wait(rt, &t, false, false, 0),
            TickWait::Sleep { ns: 300_000 }
        );
        t.now = t.expiry;
        assert_eq!(next_wait(rt, &t, false, false, 0), TickWait::Recheck);
        assert_eq!(
            clock_stop(t.now, t.now, 100 * MS, false, t.expiry),
            Some(StopReason::CommandTimeout)
        );
        // Stopped: only the deadline is left.
        assert_eq!(
            next_wait(rt, &t, false, true, 0),
            TickWait::Sleep { ns: 700_000 }
        );
    }

    #[test]
    fn lockstep_advances_on_the_command_and_holds_the_stop_at_the_rate() {
        let ls = LoopMode::Lockstep;
        assert_eq!(
            next_wait(ls, &times(100 * MS), true, false, 0),
            TickWait::Advance
        );
        assert_eq!(
            next_wait(ls, &times(100 * MS), false, false, 0),
            TickWait::Sleep { ns: 15 * MS }
        );
        assert_eq!(
            next_wait(ls, &times(115 * MS), false, false, 0),
            TickWait::Advance
        );
        assert_eq!(
            next_wait(ls, &times(100 * MS), false, true, 0),
            TickWait::Sleep { ns: MS }
        );
    }

    #[test]
    fn the_clock_stops_name_the_lost_supervisor_first() {
        assert_eq!(
            clock_stop(200 * MS, 50 * MS, 100 * MS, false, 115 * MS),
            Some(StopReason::SupervisorLost)
        );
        assert_eq!(
            clock_stop(110 * MS, 100 * MS, 100 * MS, false, 115 * MS),
            None
        );
        assert_eq!(
            clock_stop(120 * MS, 100 * MS, 100 * MS, true, 115 * MS),
            None
        );
        assert_eq!(
            clock_stop(120 * MS, 100 * MS, 100 * MS, false, 115 * MS),
            Some(StopReason::CommandTimeout)
        );
    }
}
