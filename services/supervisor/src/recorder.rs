//! The supervisor's record of the session: every tick's three samples, indexed by tick,
//! drained from shared memory every few milliseconds (never woken per sample). It feeds the
//! complete ticks, in order, to the same metrics as the in-process simulation, and tells which
//! stage is behind the plant and for how long (the watch's overdue and hung checks).

use rehab_common::config::SessionConfig;
use rehab_common::metrics::MetricsAccumulator;
use rehab_common::robot::RobotModel;
use rehab_common::samples::{Estimate, JointState, Stage, TickRecord, TorqueCommand};

use crate::report::LatencyHistogram;

/// How often the supervisor drains its recorder and checks the stages (5 ms: well inside the
/// stage timeout, and 5 ticks of samples per drain at 1 kHz).
pub const RECORDER_PERIOD_NS: u64 = 5_000_000;

/// Prepared samples of the session, indexed by tick.
pub struct Recorder {
    pub records: Vec<TickRecord>,
    /// Which samples of each tick arrived: 1 joint state, 2 estimate, 4 command.
    pub parts: Vec<u8>,
    js_arrival_ns: Vec<u64>,
    est_arrival_ns: Vec<u64>,
    /// Sensor-to-command latency of every tick whose command came in time.
    pub latencies: LatencyHistogram,
    pub metrics: MetricsAccumulator,
    /// The first tick not yet complete (every tick before it has all three samples).
    pub next_complete: u64,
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
}

impl Recorder {
    pub fn new(cfg: &SessionConfig) -> Recorder {
        let n = cfg.ticks() as usize + 1;
        Recorder {
            records: vec![TickRecord::default(); n],
            parts: vec![0; n],
            js_arrival_ns: vec![0; n],
            est_arrival_ns: vec![0; n],
            latencies: LatencyHistogram::new(),
            metrics: MetricsAccumulator::new(RobotModel::new(&cfg.robot), cfg.control_period_s),
            next_complete: 0,
            last_js: None,
            last_est_tick: None,
            last_cmd_tick: None,
            last_js_ns: 0,
            missed: 0,
            plant_overrun_ticks: 0,
        }
    }

    fn slot(&self, tick: u64) -> Option<usize> {
        let i = tick as usize;
        (i < self.records.len()).then_some(i)
    }

    pub fn joint_state(&mut self, js: JointState, now: u64) {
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
        if let Some(i) = self.slot(js.tick) {
            self.records[i].joint_state = js;
            self.js_arrival_ns[i] = now;
            self.parts[i] |= 1;
        }
        self.complete();
    }

    /// The first sample of a tick is the record's; a repeat (a stage out of sequence) is not
    /// recorded over it, and the latest tick seen never goes back.
    pub fn estimate(&mut self, est: Estimate, now: u64) {
        self.last_est_tick = Some(self.last_est_tick.map_or(est.tick, |t| t.max(est.tick)));
        if let Some(i) = self.slot(est.tick).filter(|&i| self.parts[i] & 2 == 0) {
            self.records[i].estimate = est;
            self.est_arrival_ns[i] = now;
            self.parts[i] |= 2;
        }
        self.complete();
    }

    pub fn command(&mut self, cmd: TorqueCommand) {
        self.last_cmd_tick = Some(self.last_cmd_tick.map_or(cmd.tick, |t| t.max(cmd.tick)));
        if let Some(i) = self.slot(cmd.tick).filter(|&i| self.parts[i] & 4 == 0) {
            self.records[i].command = cmd;
            self.parts[i] |= 4;
        }
        self.complete();
    }

    /// Feeds complete ticks, in order, to the metrics (the last slot, tick N, has no command
    /// of the session and is not counted, exactly as in the simulation).
    fn complete(&mut self) {
        while (self.next_complete as usize) + 1 < self.records.len()
            && self.parts[self.next_complete as usize] == 7
        {
            self.metrics
                .step(&self.records[self.next_complete as usize]);
            self.next_complete += 1;
        }
    }

    /// The longest interval between the plant's last few JointStates, ms (its own lateness).
    pub fn recent_plant_gap_ms(&self) -> u64 {
        let Some(last) = self.last_js.map(|j| j.tick as usize) else {
            return 0;
        };
        // After a stall the plant publishes the overdue ticks at once (each a miss), so the
        // gap lies up to a hold time's worth of ticks back: look 64 ticks back.
        (last.saturating_sub(64).max(1)..=last.min(self.records.len().saturating_sub(1)))
            .map(|i| {
                let (a, b) = (
                    &self.records[i - 1].joint_state,
                    &self.records[i].joint_state,
                );
                b.timestamp_ns.saturating_sub(a.timestamp_ns) / 1_000_000
            })
            .max()
            .unwrap_or(0)
    }

    /// How many commands the plant counted stale (for a tick already past) over the last 64
    /// ticks: a controller whose every command comes late.
    pub fn recent_stale_commands(&self) -> u32 {
        let Some(last) = self.last_js else { return 0 };
        let back = self
            .slot(last.tick.saturating_sub(64))
            .map_or(0, |i| self.records[i].joint_state.stale_commands);
        last.stale_commands.saturating_sub(back)
    }

    /// After a pause nothing pending is late: restart the clocks of what is awaited.
    pub fn resumed(&mut self, now: u64) {
        self.last_js_ns = now;
        if let Some(i) = self.last_js.and_then(|j| self.slot(j.tick)) {
            self.js_arrival_ns[i] = now;
            self.est_arrival_ns[i] = now;
        }
    }

    /// The stage furthest behind the plant, if one is (with how long its output has been
    /// missing, ms).
    pub fn lagging(&self, now: u64) -> Option<(Stage, u64)> {
        let js_tick = self.last_js.map(|j| j.tick)?;
        let since = |arrival: &[u64], tick: u64| {
            self.slot(tick)
                .map_or(0, |i| now.saturating_sub(arrival[i]) / 1_000_000)
        };
        let next_est = self.last_est_tick.map_or(0, |t| t + 1);
        if next_est < js_tick {
            return Some((Stage::Estimator, since(&self.js_arrival_ns, next_est)));
        }
        let next_cmd = self.last_cmd_tick.map_or(0, |t| t + 1);
        if self.last_est_tick.is_some_and(|e| next_cmd < e) {
            return Some((Stage::Controller, since(&self.est_arrival_ns, next_cmd)));
        }
        None
    }

    /// A stage whose output is overdue, if any.
    pub fn overdue(&self, now: u64, timeout_ns: u64, plant_finished: bool) -> Option<(Stage, u64)> {
        let js_tick = self.last_js.map(|j| j.tick)?;
        let late = |since: u64| now.saturating_sub(since);
        let next_est = self.last_est_tick.map_or(0, |t| t + 1);
        if next_est <= js_tick {
            if let Some(i) = self.slot(next_est) {
                if late(self.js_arrival_ns[i]) > timeout_ns {
                    return Some((Stage::Estimator, late(self.js_arrival_ns[i]) / 1_000_000));
                }
            }
        }
        let next_cmd = self.last_cmd_tick.map_or(0, |t| t + 1);
        if next_cmd <= self.last_est_tick.unwrap_or(0) && self.last_est_tick.is_some() {
            if let Some(i) = self.slot(next_cmd) {
                if late(self.est_arrival_ns[i]) > timeout_ns {
                    return Some((Stage::Controller, late(self.est_arrival_ns[i]) / 1_000_000));
                }
            }
        }
        if !plant_finished && late(self.last_js_ns) > timeout_ns {
            return Some((Stage::Plant, late(self.last_js_ns) / 1_000_000));
        }
        None
    }

    /// After a failure the incomplete tail matters too: every tick whose JointState arrived.
    pub fn partial_len(&self) -> usize {
        self.parts
            .iter()
            .rposition(|&p| p & 1 != 0)
            .map_or(0, |i| i + 1)
            .min(self.records.len())
    }

    /// Whether every tick of the session is complete.
    pub fn all_complete(&self) -> bool {
        self.next_complete + 1 >= self.records.len() as u64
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
        assert_eq!(&r.parts[..3], &[7, 7, 0]);
        assert_eq!(r.partial_len(), 2);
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
