//! The plant loop's decisions under a scripted clock: a virtual CLOCK_MONOTONIC that moves
//! only when the loop waits, a scripted controller (its latency, its silence), a scripted
//! supervisor (its orders, its heartbeat, its silence) and scripted stalls of the machine.
//! Each test runs a whole session through [`PlantLoop::run`] in microseconds and checks the
//! times the loop chose: the deadline of every tick, the hold and its protective stop, the
//! re-anchor after an overrun, the ramp-down at the end, pause, a lost supervisor, lockstep.

use std::collections::VecDeque;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};

use rehab_common::faults::ProcessFault;
use rehab_common::plant::{DriverError, Reading, SimulatedArm};
use rehab_common::robot::Vec2;
use rehab_common::samples::PLANT_PROTECTIVE_STOP;

use super::*;

const MS: u64 = 1_000_000;
const US: u64 = 1_000;

/// The shipped session (case I, the shipped robot PC and limits), `ticks` long.
fn config(ticks: u64) -> SessionConfig {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../config/session/case1.toml");
    let mut cfg = SessionConfig::load(&path).expect("the shipped session config");
    cfg.duration_s = ticks as f64 * cfg.control_period_s;
    cfg.validate().expect("valid");
    cfg
}

/// The simulated arm, with every torque applied to it logged.
struct LoggedArm {
    arm: SimulatedArm,
    applied: Arc<Mutex<Vec<Vec2>>>,
}

impl Driver for LoggedArm {
    fn read(&mut self) -> Result<Reading, DriverError> {
        Ok(self.arm.reading())
    }
    fn apply(&mut self, tau: &Vec2) -> Result<(), DriverError> {
        self.applied.lock().unwrap().push(*tau);
        self.arm.step(tau);
        Ok(())
    }
    fn estop_open(&self) -> Option<bool> {
        None
    }
}

/// A status report as the supervisor got it: (when, what, at which tick, its detail).
type Report = (u64, StageState, u64, (u8, u8, u16));

/// The plant's world, scripted.
struct Script {
    now: u64,
    /// The controller answers tick k this long after its JointState ...
    latency_ns: u64,
    /// ... except from this tick on (it went silent).
    silent_from_tick: Option<u64>,
    /// The torque the controller commands (the plant rate-limits it).
    tau: [f64; 2],
    in_flight: VecDeque<(u64, TorqueCommand)>,
    /// The supervisor's orders: (when, what), in time order.
    orders: VecDeque<(u64, SupervisorOrder)>,
    heartbeat_ns: u64,
    next_heartbeat: u64,
    supervisor_silent_from: Option<u64>,
    /// The machine stalls the plant: (from when, how long): the first wait that ends at or
    /// after `from` returns that much later.
    stalls: VecDeque<(u64, u64)>,
    published: Vec<JointState>,
    reports: Vec<Report>,
    sleeps: Vec<(u64, u64)>,
}

impl Script {
    fn new() -> Script {
        Script {
            now: 1_000 * MS,
            latency_ns: 200 * US,
            silent_from_tick: None,
            tau: [0.0, 0.0],
            in_flight: VecDeque::new(),
            orders: VecDeque::from([(1_001 * MS, SupervisorOrder::Start)]),
            heartbeat_ns: 10 * MS,
            next_heartbeat: 1_000 * MS,
            supervisor_silent_from: None,
            stalls: VecDeque::new(),
            published: Vec::new(),
            reports: Vec::new(),
            sleeps: Vec::new(),
        }
    }

    fn at(mut self, t_ns: u64, order: SupervisorOrder) -> Script {
        self.orders.push_back((t_ns, order));
        self.orders.make_contiguous().sort_by_key(|o| o.0);
        self
    }

    fn heartbeat_due(&self) -> Option<u64> {
        let silent = self.supervisor_silent_from;
        (silent.is_none_or(|s| self.next_heartbeat < s)).then_some(self.next_heartbeat)
    }

    fn stops(&self) -> Vec<(u64, u64, (u8, u8, u16))> {
        self.reports
            .iter()
            .filter(|r| r.1 == StageState::ProtectiveStop)
            .map(|r| (r.0, r.2, r.3))
            .collect()
    }

    /// The arrival of the command of the last tick before `tick` that had one.
    fn last_command_before(&self, tick: u64) -> u64 {
        let k = (0..tick)
            .rev()
            .find(|&k| self.silent_from_tick.is_none_or(|s| k < s))
            .expect("a command before");
        self.published[k as usize].timestamp_ns + self.latency_ns
    }
}

impl LoopPorts for Script {
    fn now_ns(&mut self) -> u64 {
        self.now
    }

    fn drain_commands(&mut self, on: &mut dyn FnMut(TorqueCommand)) -> anyhow::Result<()> {
        while self.in_flight.front().is_some_and(|c| c.0 <= self.now) {
            on(self.in_flight.pop_front().unwrap().1);
        }
        Ok(())
    }

    fn drain_orders(&mut self, on: &mut dyn FnMut(SupervisorOrder)) -> anyhow::Result<bool> {
        let mut heard = false;
        while self.heartbeat_due().is_some_and(|t| t <= self.now) {
            self.next_heartbeat += self.heartbeat_ns;
            heard = true;
        }
        while self.orders.front().is_some_and(|o| o.0 <= self.now) {
            on(self.orders.pop_front().unwrap().1);
            heard = true;
        }
        Ok(heard)
    }

    fn publish(&mut self, js: &JointState) -> anyhow::Result<()> {
        assert_eq!(
            js.timestamp_ns, self.now,
            "a JointState stamped when it is sent"
        );
        self.published.push(*js);
        if self.silent_from_tick.is_none_or(|s| js.tick < s) {
            let c = TorqueCommand {
                tick: js.tick,
                timestamp_ns: self.now + self.latency_ns,
                tau: self.tau,
                ..Default::default()
            };
            self.in_flight.push_back((self.now + self.latency_ns, c));
        }
        Ok(())
    }

    fn report(
        &mut self,
        state: StageState,
        tick: u64,
        detail: (u8, u8, u16),
    ) -> anyhow::Result<()> {
        self.reports.push((self.now, state, tick, detail));
        if state == StageState::Finished {
            let at = self.now + MS;
            self.orders.push_back((at, SupervisorOrder::Shutdown));
        }
        Ok(())
    }

    fn wait(&mut self, wake_on: WakeOn, timeout: Duration) -> anyhow::Result<()> {
        let mut until = self.now + timeout.as_nanos() as u64;
        let command = self.in_flight.front().map(|c| c.0);
        let order = self.orders.front().map(|o| o.0);
        let wakers = match wake_on {
            WakeOn::CommandOrOrder => [command, order, self.heartbeat_due()],
            WakeOn::Order => [None, order, self.heartbeat_due()],
            WakeOn::Timeout => [None; 3],
        };
        for t in wakers.into_iter().flatten() {
            until = until.min(t.max(self.now));
        }
        self.now = until;
        if self.stalls.front().is_some_and(|s| s.0 <= self.now) {
            self.now += self.stalls.pop_front().unwrap().1;
        }
        Ok(())
    }

    fn spin(&mut self) {
        self.now += US;
    }

    fn sleep(&mut self, d: Duration) {
        self.sleeps.push((self.now, d.as_nanos() as u64));
        self.now += d.as_nanos() as u64;
    }

    fn termination_requested(&self) -> bool {
        false
    }

    fn enter_realtime(&mut self) -> anyhow::Result<()> {
        Ok(())
    }

    fn leave_realtime(&mut self) {}

    fn carry_out(&mut self, fault: ProcessFault) {
        panic!("no process fault is planned here: {fault:?}");
    }
}

/// Runs a whole session of `ticks` in `mode` through the loop; the torques the arm got.
fn run(script: &mut Script, ticks: u64, mode: LoopMode) -> (anyhow::Result<()>, Vec<Vec2>) {
    let cfg = config(ticks);
    let applied = Arc::new(Mutex::new(Vec::new()));
    let arm = LoggedArm {
        arm: rehab_common::assembly::simulated_arm(&cfg).unwrap(),
        applied: applied.clone(),
    };
    let plant = rehab_common::assembly::enforced(Box::new(arm) as Box<dyn Driver>, &cfg);
    let timing = Timing::of(&cfg, mode);
    let r = PlantLoop::new(&mut *script, plant, timing, None, "test".into()).run();
    let applied = applied.lock().unwrap().clone();
    (r, applied)
}

fn t0(s: &Script) -> u64 {
    s.published[0].timestamp_ns
}

#[test]
fn real_time_ticks_on_their_deadlines_and_the_session_ends_cleanly() {
    let mut s = Script::new();
    let (r, applied) = run(&mut s, 200, LoopMode::Realtime);
    r.unwrap();
    assert_eq!(s.published.len(), 201, "ticks 0 to 200, each once");
    for (k, js) in s.published.iter().enumerate() {
        assert_eq!(js.tick, k as u64);
        assert_eq!(
            js.timestamp_ns,
            t0(&s) + k as u64 * MS,
            "tick {k} on its deadline"
        );
        assert_eq!((js.held_command, js.overrun_ticks), (0, 0), "tick {k}");
    }
    assert!(s.stops().is_empty(), "{:?}", s.stops());
    let states: Vec<StageState> = s.reports.iter().map(|r| r.1).collect();
    assert_eq!(
        states,
        [StageState::Ready, StageState::Finished, StageState::Exiting]
    );
    assert!(applied.len() >= 200);
}

#[test]
fn a_silent_controller_is_held_for_the_hold_time_then_stopped_at_its_expiry() {
    let mut s = Script::new();
    s.silent_from_tick = Some(100);
    let (r, _) = run(&mut s, 300, LoopMode::Realtime);
    r.unwrap();
    let last = s.last_command_before(100);
    let stops = s.stops();
    assert_eq!(stops.len(), 1, "{stops:?}");
    let (at, _, detail) = stops[0];
    assert_eq!(detail, StopReason::CommandTimeout.encode());
    // Stopped at the last command's arrival plus the hold time, not at a tick's end.
    assert!(
        (last + 20 * MS..=last + 20 * MS + 10 * US).contains(&at),
        "stopped {} µs after the last command",
        (at - last) / US
    );
    // The ticks in between repeated the last command, flagged as held.
    let held: Vec<u64> = s
        .published
        .iter()
        .filter(|j| j.held_command == 1)
        .map(|j| j.tick)
        .collect();
    assert_eq!(held.first(), Some(&101), "{held:?}");
    assert!(
        held.len() >= 18 && held.len() <= 20,
        "{} held ticks",
        held.len()
    );
    assert!(s
        .published
        .iter()
        .skip_while(|j| j.timestamp_ns < at)
        .skip(1)
        .all(|j| j.plant_mode == PLANT_PROTECTIVE_STOP));
}

#[test]
fn an_overrun_re_anchors_the_tick_clock_counts_the_periods_and_publishes_no_burst() {
    let mut s = Script::new();
    // The machine takes 3.5 ms from the plant 50.3 ms into the session.
    s.stalls
        .push_back((1_001 * MS + 50 * MS + 300 * US, 3_500 * US));
    let (r, _) = run(&mut s, 200, LoopMode::Realtime);
    r.unwrap();
    assert!(s.stops().is_empty(), "{:?}", s.stops());
    let p = &s.published;
    let late = (1..p.len())
        .find(|&k| p[k].timestamp_ns - p[k - 1].timestamp_ns > MS)
        .expect("the stalled tick");
    // Tick 51 waited from 50.2 ms for its 51 ms deadline and woke at 54.5 ms: 2.5 ms past
    // it, three periods lost (the one missed and two slept through). The late JointState is
    // sent first; the count is in every one after it.
    assert_eq!(p[late].timestamp_ns - t0(&s), 54_500 * US);
    assert_eq!(p[late].overrun_ticks, 0);
    assert_eq!(
        p[late + 1].overrun_ticks,
        3,
        "2.5 ms late: three periods lost"
    );
    for k in late + 1..p.len() {
        assert_eq!(
            p[k].timestamp_ns - p[k - 1].timestamp_ns,
            MS,
            "tick {k}: a full period after the re-anchor, no burst"
        );
        assert_eq!(p[k].overrun_ticks, 3);
        assert_eq!(p[k].held_command, 0, "tick {k}: its own command");
    }
}

#[test]
fn the_session_end_ramps_the_torque_to_zero_within_the_rate_limit_one_period_apart() {
    let mut s = Script::new();
    s.tau = [2.5, -1.5];
    let (r, applied) = run(&mut s, 10, LoopMode::Realtime);
    r.unwrap();
    assert!(s.stops().is_empty(), "{:?}", s.stops());
    let at_end = applied[9];
    assert_eq!(
        (at_end[0], at_end[1]),
        (2.5, -1.5),
        "rate-limited up to the command"
    );
    let ramp = &applied[10..];
    // 1 N·m per tick (torque_rate_limit_nm_per_s = 1000 at 1 kHz): three ticks to zero.
    let mut prev = at_end;
    for (i, tau) in ramp.iter().enumerate() {
        for j in 0..2 {
            assert!(
                (tau[j] - prev[j]).abs() <= 1.0 + 1e-12,
                "ramp tick {i}: {prev:?} → {tau:?}"
            );
        }
        prev = *tau;
    }
    let zero = ramp.iter().position(|t| t[0] == 0.0 && t[1] == 0.0);
    assert_eq!(zero, Some(2), "zero on the third ramp tick: {ramp:?}");
    assert!(
        s.sleeps.iter().all(|&(_, d)| d == MS),
        "paced at the period"
    );
    assert_eq!(s.published.len(), 11, "the ramp's ticks are not published");
}

#[test]
fn pause_stands_the_tick_clock_still_and_resumes_without_a_timeout() {
    let start = 1_001 * MS;
    let mut s = Script::new()
        .at(start + 30 * MS + 500 * US, SupervisorOrder::Pause)
        .at(start + 1_030 * MS, SupervisorOrder::Resume);
    let (r, _) = run(&mut s, 100, LoopMode::Realtime);
    r.unwrap();
    assert!(
        s.stops().is_empty(),
        "a second paused is no timeout: {:?}",
        s.stops()
    );
    assert_eq!(s.published.len(), 101);
    let p = &s.published;
    let gap = (1..p.len())
        .find(|&k| p[k].timestamp_ns - p[k - 1].timestamp_ns > MS)
        .expect("the pause");
    let resumed = p[gap].timestamp_ns - MS;
    assert!(
        (start + 1_030 * MS..start + 1_031 * MS).contains(&resumed),
        "the paused tick's window starts at the resume"
    );
    assert!(p[gap..]
        .windows(2)
        .all(|w| w[1].timestamp_ns - w[0].timestamp_ns == MS));
    assert!(p
        .iter()
        .all(|j| j.held_command == 0 && j.overrun_ticks == 0));
}

#[test]
fn a_lost_supervisor_stops_the_plant_then_it_leaves_after_the_orphan_hold() {
    let mut s = Script::new();
    let silent = 1_001 * MS + 200 * MS;
    s.supervisor_silent_from = Some(silent);
    let (r, _) = run(&mut s, 5_000, LoopMode::Realtime);
    r.unwrap();
    let last_heard = (0..)
        .map(|i| 1_000 * MS + i * 10 * MS)
        .take_while(|&t| t < silent)
        .last()
        .unwrap();
    let stops = s.stops();
    assert_eq!(stops.len(), 1, "{stops:?}");
    assert_eq!(stops[0].2, StopReason::SupervisorLost.encode());
    let after = stops[0].0 - last_heard;
    assert!(
        (100 * MS..=101 * MS).contains(&after),
        "stopped {} µs after the last heartbeat (timeout 100 ms)",
        after / US
    );
    // Held stopped for the orphan hold (1 s), then gone: no Exiting report, nobody to tell.
    let last = s.published.last().unwrap().timestamp_ns;
    let held = last - stops[0].0;
    assert!(
        (1_000 * MS..=1_002 * MS).contains(&held),
        "{} ms",
        held / MS
    );
    assert!(!s.reports.iter().any(|r| r.1 == StageState::Exiting));
}

#[test]
fn lockstep_waits_for_each_command_however_slow_within_the_hold_and_no_longer() {
    let mut slow = Script::new();
    slow.latency_ns = 15 * MS;
    let (r, _) = run(&mut slow, 50, LoopMode::Lockstep);
    r.unwrap();
    assert!(slow.stops().is_empty(), "{:?}", slow.stops());
    let p = &slow.published;
    assert_eq!(p.len(), 51);
    assert!(
        p.windows(2)
            .all(|w| w[1].timestamp_ns - w[0].timestamp_ns == 15 * MS),
        "each tick the moment its command came"
    );

    let mut too_slow = Script::new();
    too_slow.latency_ns = 25 * MS;
    let (r, _) = run(&mut too_slow, 50, LoopMode::Lockstep);
    r.unwrap();
    let stops = too_slow.stops();
    assert_eq!(stops.len(), 1);
    assert_eq!(
        (stops[0].1, stops[0].2),
        (0, StopReason::CommandTimeout.encode())
    );
    assert_eq!(stops[0].0 - too_slow.published[0].timestamp_ns, 20 * MS);
}
