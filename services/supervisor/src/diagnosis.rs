//! The supervisor's diagnoses, pure: what the facts of a stopped loop say stopped it — a hung
//! stage, a spinning one, the machine (a stage starved of CPU at its real-time priority, or
//! the plant's own tick late with no stage behind), or a controller answering for ticks
//! already past. `watch` gathers the facts (the recorder's view of the samples, `/proc`'s
//! CPU and run-queue times) and acts on the verdict. The verdicts gate every test's retry
//! (`machine_stall` in the report), so each rule is tested here on scripted facts.

use rehab_common::samples::Stage;

/// A stage using this share of a core over the spin window is spinning (the loop's stages
/// use a few per cent at 1 kHz).
pub const SPIN_SHARE: f64 = 0.7;
/// A stage runnable but not run this long within ~80 ms was starved by the machine (at 1 kHz
/// a stage runs well under a millisecond per tick).
pub const STARVED_NS: u64 = 5_000_000;

/// What the supervisor knows when the plant stopped on missing commands (CommandTimeout).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TimeoutFacts {
    /// The stage whose output stopped longest ago, and how long ago (ms), if any is behind.
    pub lagging: Option<(Stage, u64)>,
    /// The longest gap between the plant's own recent JointStates, ms.
    pub plant_gap_ms: u64,
    /// Of the last 64 ticks' commands, how many came for a tick already past.
    pub stale_commands: u32,
    /// The hold time, ns, and in ticks.
    pub hold_ns: f64,
    /// The hold time in ticks.
    pub hold_ticks: f64,
    /// The recorder's pass: it sees a stage's output up to one pass late.
    pub recorder_period_ns: u64,
}

/// Who stopped the loop, by [`command_timeout`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TimeoutVerdict {
    /// A stage's output stopped for about the hold time: that stage is hung (unless a
    /// spinning one starved it: [`spinning`]).
    StageHung {
        /// The stage.
        stage: Stage,
        /// How long its output had stopped, ms.
        late_ms: u64,
    },
    /// No stage was behind, and the plant's own tick came half the hold time late: the whole
    /// machine stalled.
    MachineStalled {
        /// The plant's own longest gap, ms.
        gap_ms: u64,
    },
    /// Half the hold time's ticks had commands for ticks already past: the controller.
    StaleController {
        /// Of the last 64 ticks' commands, those for a tick already past.
        stale: u32,
    },
    /// None of these: the stop stands as the plant's (ask [`starved`] whether the machine
    /// starved a stage).
    PlantStop,
}

/// The plant stopped on missing commands: whose were they? In order: a stage whose output
/// stopped for the hold time (allowing two recorder passes); else the plant's own silence for
/// half the hold time; else a controller sending stale commands for half the hold's ticks.
pub fn command_timeout(f: &TimeoutFacts) -> TimeoutVerdict {
    let slack_ns = 2.0 * f.recorder_period_ns as f64;
    match f.lagging {
        Some((stage, late_ms)) if late_ms as f64 * 1e6 + slack_ns >= f.hold_ns => {
            TimeoutVerdict::StageHung { stage, late_ms }
        }
        _ if f.plant_gap_ms as f64 * 1e6 >= 0.5 * f.hold_ns => TimeoutVerdict::MachineStalled {
            gap_ms: f.plant_gap_ms,
        },
        _ if f.stale_commands as f64 >= 0.5 * f.hold_ticks => TimeoutVerdict::StaleController {
            stale: f.stale_commands,
        },
        _ => TimeoutVerdict::PlantStop,
    }
}

/// The stage the machine starved: of the stages' recent run-queue waits (ns), the longest at
/// least [`STARVED_NS`].
pub fn starved(waits: impl IntoIterator<Item = (Stage, u64)>) -> Option<(Stage, u64)> {
    waits
        .into_iter()
        .filter(|&(_, w)| w >= STARVED_NS)
        .max_by_key(|&(_, w)| w)
}

/// The supervisor starved: its own thread was runnable but not run for at least half the
/// plant's supervisor timeout since its last sample, so the heartbeats the plant missed were
/// the machine's to give (a supervisor blocked in a system call is not runnable and gets no
/// such verdict).
pub fn supervisor_starved(waited_ns: u64, supervisor_timeout_ns: u64) -> bool {
    waited_ns.saturating_mul(2) >= supervisor_timeout_ns
}

/// The first stage spinning: of the stages' shares of a core over the spin window, one at
/// least [`SPIN_SHARE`], with its share in per cent.
pub fn spinning(shares: impl IntoIterator<Item = (Stage, f64)>) -> Option<(Stage, u32)> {
    shares
        .into_iter()
        .find(|&(_, share)| share >= SPIN_SHARE)
        .map(|(stage, share)| (stage, (share * 100.0).round() as u32))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The shipped loop: 20 ms hold at 1 kHz, the recorder's 5 ms pass.
    fn facts() -> TimeoutFacts {
        TimeoutFacts {
            lagging: None,
            plant_gap_ms: 1,
            stale_commands: 0,
            hold_ns: 20e6,
            hold_ticks: 20.0,
            recorder_period_ns: crate::recorder::RECORDER_PERIOD_NS,
        }
    }

    #[test]
    fn a_stage_silent_for_the_hold_time_is_hung_and_one_just_behind_is_not() {
        let hung = TimeoutFacts {
            lagging: Some((Stage::Estimator, 10)),
            ..facts()
        };
        assert_eq!(
            command_timeout(&hung),
            TimeoutVerdict::StageHung {
                stage: Stage::Estimator,
                late_ms: 10
            },
            "10 ms + two 5 ms passes reach the 20 ms hold"
        );
        let behind = TimeoutFacts {
            lagging: Some((Stage::Estimator, 9)),
            ..facts()
        };
        assert_eq!(command_timeout(&behind), TimeoutVerdict::PlantStop);
    }

    #[test]
    fn the_plants_own_silence_for_half_the_hold_is_the_machine_and_less_is_not() {
        let stalled = TimeoutFacts {
            plant_gap_ms: 10,
            ..facts()
        };
        assert_eq!(
            command_timeout(&stalled),
            TimeoutVerdict::MachineStalled { gap_ms: 10 }
        );
        let short = TimeoutFacts {
            plant_gap_ms: 9,
            ..facts()
        };
        assert_eq!(command_timeout(&short), TimeoutVerdict::PlantStop);
        // A hung stage is named first, whatever the plant's gap.
        let both = TimeoutFacts {
            lagging: Some((Stage::Controller, 30)),
            plant_gap_ms: 30,
            ..facts()
        };
        assert!(matches!(
            command_timeout(&both),
            TimeoutVerdict::StageHung {
                stage: Stage::Controller,
                ..
            }
        ));
    }

    #[test]
    fn stale_commands_for_half_the_holds_ticks_name_the_controller() {
        let stale = TimeoutFacts {
            stale_commands: 10,
            ..facts()
        };
        assert_eq!(
            command_timeout(&stale),
            TimeoutVerdict::StaleController { stale: 10 }
        );
        let few = TimeoutFacts {
            stale_commands: 9,
            ..facts()
        };
        assert_eq!(command_timeout(&few), TimeoutVerdict::PlantStop);
    }

    #[test]
    fn the_longest_run_queue_wait_of_at_least_5_ms_is_the_starved_stage() {
        let waits = [
            (Stage::Plant, 6_000_000),
            (Stage::Estimator, 9_000_000),
            (Stage::Controller, 1_000_000),
        ];
        assert_eq!(starved(waits), Some((Stage::Estimator, 9_000_000)));
        assert_eq!(starved([(Stage::Plant, STARVED_NS - 1)]), None);
        assert_eq!(starved([]), None);
    }

    #[test]
    fn a_supervisor_runnable_half_its_timeout_was_starved_and_one_that_ran_was_not() {
        assert!(supervisor_starved(50_000_000, 100_000_000));
        assert!(supervisor_starved(90_000_000, 100_000_000));
        assert!(!supervisor_starved(49_999_999, 100_000_000));
        assert!(!supervisor_starved(0, 100_000_000));
    }

    #[test]
    fn a_stage_at_70_percent_of_a_core_is_spinning_and_the_loops_few_percent_are_not() {
        let shares = [
            (Stage::Plant, 0.05),
            (Stage::Estimator, 0.03),
            (Stage::Controller, 0.994),
        ];
        assert_eq!(spinning(shares), Some((Stage::Controller, 99)));
        assert_eq!(spinning([(Stage::Plant, 0.69)]), None);
        assert_eq!(spinning([(Stage::Plant, 0.70)]), Some((Stage::Plant, 70)));
    }
}
