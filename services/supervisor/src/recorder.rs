//! The supervisor's view of the session: the last few seconds of ticks (a window of
//! [`WINDOW_TICKS`], whatever the session's length — the whole session goes to the recording,
//! `rehab_recording`, as it arrives), drained from shared memory every few milliseconds (never
//! woken per sample). It feeds the complete ticks, in order, to the same metrics as the
//! in-process simulation, and tells which stage is behind the plant and for how long (the
//! watch's overdue and hung checks).

use rehab_common::config::SessionConfig;
use rehab_common::metrics::MetricsAccumulator;
use rehab_common::outcomes::OutcomeAccumulator;
use rehab_common::robot::RobotModel;
use rehab_common::samples::{Estimate, JointState, Stage, TickRecord, TorqueCommand};
use rehab_recording::Recording;

use crate::report::LatencyHistogram;

/// How often the supervisor drains its recorder and checks the stages (5 ms: well inside the
/// stage timeout, and 5 ticks of samples per drain at 1 kHz).
pub const RECORDER_PERIOD_NS: u64 = 5_000_000;

/// Ticks the supervisor keeps (16 s at 1 kHz, about 7 MiB): a tick further behind the newest
/// than this is complete (and handed on) or never will be.
pub const WINDOW_TICKS: usize = 16_384;

const EMPTY: u64 = u64::MAX;

/// One tick's place in the window.
#[derive(Debug, Clone, Copy)]
struct Slot {
    tick: u64,
    record: TickRecord,
    /// Which samples of the tick arrived: 1 joint state, 2 estimate, 4 command.
    parts: u8,
    js_arrival_ns: u64,
    est_arrival_ns: u64,
}

impl Slot {
    fn empty(tick: u64) -> Slot {
        Slot {
            tick,
            record: TickRecord::default(),
            parts: 0,
            js_arrival_ns: 0,
            est_arrival_ns: 0,
        }
    }
}

/// The window of recent ticks, and what the whole session added up to.
pub struct Recorder {
    window: Vec<Slot>,
    /// The session's ticks: 0..=`last_tick` (tick N, the last, has no command of the session).
    last_tick: u64,
    /// Sensor-to-command latency of every tick whose command came in time.
    pub latencies: LatencyHistogram,
    /// The session's metrics over the complete ticks, in order.
    pub metrics: MetricsAccumulator,
    /// The outcome measures, per movement, over the same complete ticks.
    pub outcomes: OutcomeAccumulator,
    /// The first tick not yet complete (every tick before it has all three samples).
    pub next_complete: u64,
    /// The last JointState drained.
    pub last_js: Option<JointState>,
    last_est_tick: Option<u64>,
    last_cmd_tick: Option<u64>,
    /// When the last JointState was drained (the supervisor's clock).
    pub last_js_ns: u64,
    /// Ticks whose command came late (the plant held the last one), and periods the plant's
    /// own loop lost to overruns (it re-anchored its clock: no command could be in time).
    pub missed: u64,
    /// Periods the plant's own loop lost to overruns (part of `missed`).
    pub plant_overrun_ticks: u64,
    /// Where every sample goes as it arrives (none in unit tests).
    pub recording: Option<Recording>,
    /// Remote guidance over the same complete ticks.
    pub teleop: rehab_common::teleop::tally::TeleopTally,
}

impl Recorder {
    /// A recorder for the session's ticks, its window empty.
    pub fn new(cfg: &SessionConfig) -> Recorder {
        Recorder {
            window: vec![Slot::empty(EMPTY); WINDOW_TICKS],
            last_tick: cfg.ticks(),
            latencies: LatencyHistogram::new(),
            metrics: MetricsAccumulator::new(RobotModel::new(&cfg.robot), cfg.control_period_s),
            outcomes: OutcomeAccumulator::from_session(cfg),
            next_complete: 0,
            last_js: None,
            last_est_tick: None,
            last_cmd_tick: None,
            last_js_ns: 0,
            missed: 0,
            plant_overrun_ticks: 0,
            recording: None,
            teleop: Default::default(),
        }
    }

    /// The slot holding `tick`, if the window still does.
    fn slot(&self, tick: u64) -> Option<&Slot> {
        let s = &self.window[(tick % WINDOW_TICKS as u64) as usize];
        (s.tick == tick).then_some(s)
    }

    /// The slot for a sample of `tick`: a session tick not older than what its place in the
    /// window holds (a newer tick evicts an older one).
    fn slot_for(&mut self, tick: u64) -> Option<&mut Slot> {
        if tick > self.last_tick {
            return None;
        }
        let s = &mut self.window[(tick % WINDOW_TICKS as u64) as usize];
        match s.tick {
            t if t == tick => Some(s),
            t if t == EMPTY || t < tick => {
                *s = Slot::empty(tick);
                Some(s)
            }
            _ => None,
        }
    }

    /// A complete tick still in the window.
    pub fn record(&self, tick: u64) -> Option<&TickRecord> {
        self.slot(tick).filter(|s| s.parts == 7).map(|s| &s.record)
    }

    /// Takes the plant's sample of a tick (and records it).
    pub fn joint_state(&mut self, js: JointState, now: u64) {
        if let Some(r) = &self.recording {
            r.joint_state(&js);
        }
        self.last_js_ns = now;
        // The plant's count only grows; a sample out of order adds nothing.
        let overruns = u64::from(js.overrun_ticks);
        if overruns > self.plant_overrun_ticks {
            self.missed += overruns - self.plant_overrun_ticks;
            self.plant_overrun_ticks = overruns;
        }
        if js.tick > 0 {
            if js.held_command == 1 {
                self.missed += 1;
            } else if js.command_latency_ns > 0 {
                self.latencies.record(js.command_latency_ns);
            }
        }
        self.last_js = Some(js);
        if let Some(s) = self.slot_for(js.tick).filter(|s| s.parts & 1 == 0) {
            s.record.joint_state = js;
            s.js_arrival_ns = now;
            s.parts |= 1;
        }
        self.complete();
    }

    /// The first sample of a tick is the record's; a repeat (a stage out of sequence) is not
    /// recorded over it, and the latest tick seen never goes back.
    pub fn estimate(&mut self, est: Estimate, now: u64) {
        if let Some(r) = &self.recording {
            r.estimate(&est);
        }
        self.last_est_tick = Some(self.last_est_tick.map_or(est.tick, |t| t.max(est.tick)));
        if let Some(s) = self.slot_for(est.tick).filter(|s| s.parts & 2 == 0) {
            s.record.estimate = est;
            s.est_arrival_ns = now;
            s.parts |= 2;
        }
        self.complete();
    }

    /// Takes the controller's command of a tick (and records it).
    pub fn command(&mut self, cmd: TorqueCommand) {
        if let Some(r) = &self.recording {
            r.command(&cmd);
        }
        self.last_cmd_tick = Some(self.last_cmd_tick.map_or(cmd.tick, |t| t.max(cmd.tick)));
        if let Some(s) = self.slot_for(cmd.tick).filter(|s| s.parts & 4 == 0) {
            s.record.command = cmd;
            s.parts |= 4;
        }
        self.complete();
    }

    /// Feeds complete ticks, in order, to the metrics (the last tick, N, has no command of the
    /// session and is not counted, exactly as in the simulation).
    fn complete(&mut self) {
        while self.next_complete < self.last_tick {
            let Some(r) = self.record(self.next_complete).copied() else {
                break;
            };
            self.metrics.step(&r);
            self.outcomes.step_record(&r);
            self.teleop.step(&r.command);
            self.next_complete += 1;
        }
    }

    /// The longest interval between the plant's last few JointStates, ms (its own lateness).
    pub fn recent_plant_gap_ms(&self) -> u64 {
        let Some(last) = self.last_js.map(|j| j.tick) else {
            return 0;
        };
        // A stall shows as one long gap (the plant re-anchors its clock), or, from a plant
        // that published the overdue ticks at once, up to a hold time's worth of ticks back:
        // look 64 ticks back.
        let js = |t: u64| {
            self.slot(t)
                .filter(|s| s.parts & 1 != 0)
                .map(|s| s.record.joint_state.timestamp_ns)
        };
        (last.saturating_sub(64).max(1)..=last)
            .filter_map(|t| Some(js(t)?.saturating_sub(js(t - 1)?) / 1_000_000))
            .max()
            .unwrap_or(0)
    }

    /// How many commands the plant counted stale (for a tick already past) over the last 64
    /// ticks: a controller whose every command comes late.
    pub fn recent_stale_commands(&self) -> u32 {
        let Some(last) = self.last_js else { return 0 };
        let back = self
            .slot(last.tick.saturating_sub(64))
            .filter(|s| s.parts & 1 != 0)
            .map_or(0, |s| s.record.joint_state.stale_commands);
        last.stale_commands.saturating_sub(back)
    }

    /// After a pause nothing pending is late: restart the clocks of what is awaited.
    pub fn resumed(&mut self, now: u64) {
        self.last_js_ns = now;
        if let Some(t) = self.last_js.map(|j| j.tick) {
            let i = (t % WINDOW_TICKS as u64) as usize;
            if self.window[i].tick == t {
                self.window[i].js_arrival_ns = now;
                self.window[i].est_arrival_ns = now;
            }
        }
    }

    fn js_arrival(&self, tick: u64) -> Option<u64> {
        self.slot(tick).map(|s| s.js_arrival_ns)
    }

    fn est_arrival(&self, tick: u64) -> Option<u64> {
        self.slot(tick).map(|s| s.est_arrival_ns)
    }

    /// The stage furthest behind the plant, if one is (with how long its output has been
    /// missing, ms).
    pub fn lagging(&self, now: u64) -> Option<(Stage, u64)> {
        let js_tick = self.last_js.map(|j| j.tick)?;
        let since = |arrival: Option<u64>| arrival.map_or(0, |a| now.saturating_sub(a) / 1_000_000);
        let next_est = self.last_est_tick.map_or(0, |t| t + 1);
        if next_est < js_tick {
            return Some((Stage::Estimator, since(self.js_arrival(next_est))));
        }
        let next_cmd = self.last_cmd_tick.map_or(0, |t| t + 1);
        if self.last_est_tick.is_some_and(|e| next_cmd < e) {
            return Some((Stage::Controller, since(self.est_arrival(next_cmd))));
        }
        None
    }

    /// A stage whose output is overdue, if any.
    pub fn overdue(&self, now: u64, timeout_ns: u64, plant_finished: bool) -> Option<(Stage, u64)> {
        let js_tick = self.last_js.map(|j| j.tick)?;
        let late = |since: u64| now.saturating_sub(since);
        let next_est = self.last_est_tick.map_or(0, |t| t + 1);
        if next_est <= js_tick {
            if let Some(at) = self.js_arrival(next_est) {
                if late(at) > timeout_ns {
                    return Some((Stage::Estimator, late(at) / 1_000_000));
                }
            }
        }
        let next_cmd = self.last_cmd_tick.map_or(0, |t| t + 1);
        if next_cmd <= self.last_est_tick.unwrap_or(0) && self.last_est_tick.is_some() {
            if let Some(at) = self.est_arrival(next_cmd) {
                if late(at) > timeout_ns {
                    return Some((Stage::Controller, late(at) / 1_000_000));
                }
            }
        }
        if !plant_finished && late(self.last_js_ns) > timeout_ns {
            return Some((Stage::Plant, late(self.last_js_ns) / 1_000_000));
        }
        None
    }

    /// Whether every tick of the session is complete.
    pub fn all_complete(&self) -> bool {
        self.next_complete >= self.last_tick
    }

    /// The plant's last tick seen (0 before the first).
    pub fn tick(&self) -> u64 {
        self.last_js.map_or(0, |j| j.tick)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    fn recorder(seconds: f64) -> Recorder {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../../config/session/case1.toml");
        let mut cfg = SessionConfig::load(&path).expect("case1");
        cfg.duration_s = seconds;
        Recorder::new(&cfg)
    }

    fn js(tick: u64, at_ns: u64) -> JointState {
        JointState {
            tick,
            timestamp_ns: at_ns,
            command_latency_ns: 50_000,
            ..JointState::default()
        }
    }

    fn est(tick: u64) -> Estimate {
        Estimate {
            tick,
            ..Estimate::default()
        }
    }

    fn cmd(tick: u64) -> TorqueCommand {
        TorqueCommand {
            tick,
            ..TorqueCommand::default()
        }
    }

    #[test]
    fn a_tick_is_complete_only_with_all_three_samples_in_order_whatever_their_arrival() {
        let mut r = recorder(0.01);
        r.joint_state(js(0, 0), 0);
        r.joint_state(js(1, MS), MS);
        r.command(cmd(0));
        assert_eq!(r.next_complete, 0, "tick 0 has no estimate yet");
        r.estimate(est(1), 0);
        r.command(cmd(1));
        assert_eq!(
            r.next_complete, 0,
            "tick 1 is complete, but tick 0 still is not"
        );
        r.estimate(est(0), 0);
        assert_eq!(r.next_complete, 2);
        assert_eq!(r.metrics.summary().ticks, 2);
        assert!(r.record(0).is_some() && r.record(1).is_some() && r.record(2).is_none());
        // Tick 1's command latency was recorded (tick 0 has no command before it).
        assert_eq!(r.latencies.len(), 1);
    }

    #[test]
    fn the_last_tick_and_ticks_beyond_the_session_are_not_counted() {
        let mut r = recorder(0.002);
        for k in 0..4 {
            r.joint_state(js(k, k * MS), k * MS);
            r.estimate(est(k), 0);
            r.command(cmd(k));
        }
        // 2 ticks in the session: slots 0..=2, and slot 2 (tick N) is never a metric's.
        assert_eq!(r.next_complete, 2);
        assert!(r.all_complete());
        assert_eq!(r.metrics.summary().ticks, 2);
    }

    #[test]
    fn the_stage_behind_is_named_with_how_long_its_output_is_missing() {
        let mut r = recorder(1.0);
        r.joint_state(js(0, 0), 0);
        r.estimate(est(0), 0);
        r.command(cmd(0));
        r.joint_state(js(1, MS), MS);
        r.joint_state(js(2, 2 * MS), 2 * MS);
        // The estimator never answered tick 1, which arrived at 1 ms.
        assert_eq!(r.lagging(31 * MS), Some((Stage::Estimator, 30)));
        assert_eq!(r.overdue(31 * MS, 50 * MS, false), None);
        assert_eq!(
            r.overdue(52 * MS, 50 * MS, false),
            Some((Stage::Estimator, 51))
        );
        // The estimator catches up; now the controller is behind, from the estimate's arrival.
        r.estimate(est(1), 40 * MS);
        r.estimate(est(2), 40 * MS);
        assert_eq!(r.lagging(60 * MS).map(|l| l.0), Some(Stage::Controller));
        r.command(cmd(1));
        r.command(cmd(2));
        assert_eq!(r.lagging(60 * MS), None);
        // Nothing behind, but the plant itself went silent.
        assert_eq!(r.overdue(60 * MS, 50 * MS, false), Some((Stage::Plant, 58)));
        assert_eq!(
            r.overdue(60 * MS, 50 * MS, true),
            None,
            "a finished plant is silent"
        );
    }

    #[test]
    fn a_resume_restarts_the_clocks_of_what_is_awaited() {
        let mut r = recorder(1.0);
        r.joint_state(js(0, 0), 0);
        r.resumed(500 * MS);
        assert_eq!(r.overdue(520 * MS, 50 * MS, false), None);
        assert_eq!(
            r.overdue(560 * MS, 50 * MS, false),
            Some((Stage::Estimator, 60))
        );
    }

    #[test]
    fn the_plant_gap_is_the_longest_interval_between_its_recent_ticks() {
        let mut r = recorder(1.0);
        for (k, at) in [0, 1, 2, 30, 31].iter().enumerate() {
            r.joint_state(js(k as u64, at * MS), at * MS);
        }
        assert_eq!(r.recent_plant_gap_ms(), 28);
    }
}

#[cfg(test)]
mod window {
    use super::*;

    #[test]
    fn a_session_longer_than_the_window_keeps_only_the_window_and_counts_every_tick() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../../config/session/case1.toml");
        let mut cfg = SessionConfig::load(&path).expect("case1");
        cfg.duration_s = 60.0;
        let mut r = Recorder::new(&cfg);
        let n = 3 * WINDOW_TICKS as u64;
        for k in 0..n {
            let at = k * 1_000_000;
            r.joint_state(
                JointState {
                    tick: k,
                    timestamp_ns: at,
                    ..JointState::default()
                },
                at,
            );
            r.estimate(
                Estimate {
                    tick: k,
                    ..Estimate::default()
                },
                at,
            );
            r.command(TorqueCommand {
                tick: k,
                ..TorqueCommand::default()
            });
        }
        assert_eq!(r.next_complete, n);
        assert_eq!(r.metrics.summary().ticks, n);
        assert!(r.record(n - 1).is_some());
        assert!(r.record(n - 1 - WINDOW_TICKS as u64).is_none(), "evicted");
        assert_eq!(r.window.len(), WINDOW_TICKS);
        // A stale sample for an evicted tick changes nothing.
        r.estimate(
            Estimate {
                tick: 5,
                ..Estimate::default()
            },
            0,
        );
        assert!(r.record(5).is_none());
        assert!(r.record(n - 1).is_some());
    }
}
