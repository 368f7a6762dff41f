//! The plant's loop as named phases: awaiting the start, ticking, paused, finished — then
//! exit (or, with the supervisor lost, leaving after holding the stop). Each phase is one
//! method that returns the next phase. The deadline decision inside a tick is the control
//! core's (`rehab_common::safety::deadline`); this module reads the clock, the ports and the
//! signals through [`LoopPorts`] and hands the times in, so that its tests
//! (`plant_loop::tests`) script commands, orders and the clock in microseconds.

use std::time::Duration;

use anyhow::Context;

use rehab_common::config::{LoopMode, SessionConfig};
use rehab_common::faults::FaultPlan;
use rehab_common::plant::{ControlledStopCause, Driver, Enforced, PlantMode};
use rehab_common::safety::deadline::{
    anchored_t0, clock_stop, next_wait, overrun, Overrun, TickTimes, TickWait,
};
use rehab_common::safety::{SequenceFault, StopReason};
use rehab_common::samples::{JointState, StageState, SupervisorOrder, TorqueCommand};

use crate::ports::{LoopPorts, WakeOn};

#[cfg(test)]
mod tests;

/// Where the plant is in its session.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Phase {
    /// Ports open and ready reported: waiting for the supervisor's Start.
    AwaitingStart,
    /// Publishing ticks, each ended by its command or by the deadline policy.
    Ticking,
    /// The supervisor paused the session: simulated time stands still (a hardware driver
    /// would hold the posture), the supervisor's heartbeat is still watched.
    Paused,
    /// The session's last tick is done: waiting for the supervisor's shutdown (or its loss).
    Finished,
    /// Leaving cleanly: the supervisor is told.
    Exit,
    /// The supervisor is lost and the stop was held for `orphan_hold_s`: leaving.
    Orphaned,
}

/// The supervisor's orders seen in one drain.
#[derive(Debug, Clone, Copy, Default)]
struct Orders {
    heard: bool,
    start: bool,
    stop: bool,
    pause: bool,
    resume: bool,
    shutdown: bool,
    controlled_stop: Option<ControlledStopCause>,
}

/// Commands out of sequence, counted since the start (published in every JointState).
#[derive(Debug, Clone, Copy, Default)]
struct SequenceCounts {
    stale: u32,
    duplicate: u32,
    future: u32,
}

/// The plant's own overruns: periods its loop lost waking late, since the start.
#[derive(Debug, Clone, Copy, Default)]
struct Overruns {
    /// Times the tick clock was re-anchored.
    count: u32,
    /// Periods lost in all.
    periods: u32,
    /// The longest lateness, ns.
    worst_ns: u64,
}

/// The longest a waiting tick sleeps before the driver keeps its drives alive.
const KEEP_ALIVE_NS: u64 = 2_000_000;

fn secs_ns(s: f64) -> u64 {
    (s * 1e9).round() as u64
}

/// The loop's times, from the session config, in ns.
#[derive(Debug, Clone, Copy)]
pub struct Timing {
    pub mode: LoopMode,
    pub period_ns: u64,
    pub hold_ns: u64,
    pub spin_ns: u64,
    pub supervisor_timeout_ns: u64,
    pub orphan_hold_ns: u64,
    pub startup_timeout_ns: u64,
    pub ticks: u64,
}

impl Timing {
    pub fn of(cfg: &SessionConfig, mode: LoopMode) -> Timing {
        let pc = &cfg.robot_pc;
        Timing {
            mode,
            period_ns: secs_ns(cfg.control_period_s),
            hold_ns: secs_ns(cfg.limits.command_hold_time_s),
            spin_ns: secs_ns(pc.deadline_spin_s),
            supervisor_timeout_ns: secs_ns(pc.supervisor_timeout_s),
            orphan_hold_ns: secs_ns(pc.orphan_hold_s),
            startup_timeout_ns: secs_ns(pc.startup_timeout_s),
            ticks: cfg.ticks(),
        }
    }
}

/// The loop borrows its ports: the process keeps them, and a test reads its script after.
pub struct PlantLoop<'p, P: LoopPorts> {
    ports: &'p mut P,
    plant: Enforced<Box<dyn Driver>>,
    fault_plan: Option<FaultPlan>,
    /// The driver's config file, named when the driver does not activate.
    driver_source: String,
    counts: SequenceCounts,
    overruns: Overruns,
    timing: Timing,
    /// The tick clock's origin: tick k's deadline is t0 + (k+1)·Δt.
    t0: u64,
    /// The sample of the current tick, as published.
    js: JointState,
    published_at: u64,
    last_heard: u64,
    last_command_at: u64,
    /// The current tick's command and when it arrived.
    pending: Option<(TorqueCommand, u64)>,
    lost_since: Option<u64>,
    reported_stop: bool,
    shutdown: bool,
    heard_once: bool,
    deactivated: bool,
}

impl<'p, P: LoopPorts> PlantLoop<'p, P> {
    pub fn new(
        ports: &'p mut P,
        plant: Enforced<Box<dyn Driver>>,
        timing: Timing,
        fault_plan: Option<FaultPlan>,
        driver_source: String,
    ) -> PlantLoop<'p, P> {
        PlantLoop {
            ports,
            js: plant.sample(),
            plant,
            fault_plan,
            driver_source,
            counts: SequenceCounts::default(),
            overruns: Overruns::default(),
            timing,
            t0: 0,
            published_at: 0,
            last_heard: 0,
            last_command_at: 0,
            pending: None,
            lost_since: None,
            reported_stop: false,
            shutdown: false,
            heard_once: false,
            deactivated: false,
        }
    }

    /// Runs the phases to the end.
    pub fn run(mut self) -> anyhow::Result<()> {
        self.ports.enter_realtime()?;
        // Last before ready: from here on the drives' watchdogs are fed every period.
        let file = &self.driver_source;
        self.plant.activate().with_context(|| {
            format!("the driver of {file} did not activate; the session does not start")
        })?;
        self.ports.report(StageState::Ready, 0, (0, 0, 0))?;
        self.last_heard = self.ports.now_ns();
        let mut phase = Phase::AwaitingStart;
        loop {
            phase = match phase {
                Phase::AwaitingStart => self.await_start()?,
                Phase::Ticking => self.tick()?,
                Phase::Paused => self.paused()?,
                Phase::Finished => self.finished()?,
                Phase::Exit => {
                    self.deactivate();
                    self.ports.leave_realtime();
                    return self
                        .ports
                        .report(StageState::Exiting, self.js.tick, (0, 0, 0));
                }
                Phase::Orphaned => {
                    self.deactivate();
                    tracing::error!(
                        "supervisor lost; held the protective stop for {} s, exiting",
                        self.timing.orphan_hold_ns as f64 / 1e9
                    );
                    self.ports.leave_realtime();
                    return Ok(());
                }
            };
        }
    }

    fn orders(&mut self) -> anyhow::Result<Orders> {
        let mut o = Orders::default();
        o.heard = self.ports.drain_orders(&mut |order| match order {
            SupervisorOrder::Start => o.start = true,
            SupervisorOrder::ProtectiveStop => o.stop = true,
            SupervisorOrder::Pause => o.pause = true,
            SupervisorOrder::Resume => o.resume = true,
            SupervisorOrder::Shutdown => o.shutdown = true,
            SupervisorOrder::ControlledStop => {
                o.controlled_stop = Some(ControlledStopCause::Commanded)
            }
            SupervisorOrder::InterruptedStop => {
                o.controlled_stop = Some(ControlledStopCause::Interrupted)
            }
            SupervisorOrder::Heartbeat => {}
        })?;
        if o.heard {
            self.last_heard = self.ports.now_ns();
            self.heard_once = true;
        }
        Ok(o)
    }

    /// The hardware e-stop circuit, where the driver has one: open → a protective stop at
    /// once, whatever the phase. Returns whether the plant is stopped.
    fn poll_estop(&mut self) -> anyhow::Result<bool> {
        let stopped = self.plant.poll_estop();
        self.report_stop(self.js.tick)?;
        Ok(stopped)
    }

    /// The driver's drives disabled, once (the end of the session, or leaving).
    fn deactivate(&mut self) {
        if std::mem::replace(&mut self.deactivated, true) {
            return;
        }
        if let Err(e) = self.plant.deactivate() {
            tracing::error!("the driver did not deactivate cleanly: {e}");
        }
        let c = self.plant.driver_counts();
        if c.lost_feedback > 0 || c.bad_frames > 0 {
            tracing::warn!(
                "driver: {} feedback frame(s) lost (the last reading held), {} bad frame(s) counted",
                c.lost_feedback,
                c.bad_frames
            );
        }
    }

    /// The wait of one pass while the tick clock stands still: a period (the driver holds
    /// once a period, feeding a drive's watchdogs), at most `max`.
    fn hold_pass(&self, max: Duration) -> Duration {
        Duration::from_nanos(self.timing.period_ns).min(max)
    }

    fn await_start(&mut self) -> anyhow::Result<Phase> {
        let wait = self.hold_pass(Duration::from_millis(10));
        self.ports.wait(WakeOn::Order, wait)?;
        self.plant.hold();
        self.poll_estop()?;
        let o = self.orders()?;
        if o.shutdown || self.ports.termination_requested() {
            return Ok(Phase::Exit);
        }
        if o.start {
            // A stop that came with the start (in the same drain) still counts.
            if o.stop {
                self.plant.protective_stop(StopReason::Commanded);
            }
            if let Some(cause) = o.controlled_stop {
                self.plant.controlled_stop(cause);
            }
            self.t0 = self.ports.now_ns();
            self.js = self.plant.sample();
            self.publish(self.t0)?;
            self.last_heard = self.t0;
            self.last_command_at = self.t0;
            return Ok(Phase::Ticking);
        }
        // Once heard, a supervisor silent for its timeout plus the orphan hold is gone.
        let gone_ns = self.timing.supervisor_timeout_ns + self.timing.orphan_hold_ns;
        let silent_ns = self.ports.now_ns().saturating_sub(self.last_heard);
        if self.heard_once && silent_ns > gone_ns {
            anyhow::bail!("the supervisor went silent before the start; exiting");
        }
        if silent_ns > self.timing.startup_timeout_ns {
            anyhow::bail!(
                "no word from the supervisor for {} s before the start; exiting",
                self.timing.startup_timeout_ns as f64 / 1e9
            );
        }
        Ok(Phase::AwaitingStart)
    }

    fn publish(&mut self, at: u64) -> anyhow::Result<()> {
        self.published_at = at;
        self.js.timestamp_ns = at;
        // A fault test's plant that never reports its controlled stop settled.
        if self
            .fault_plan
            .is_some_and(|p| p.hides_settling(self.js.tick))
            && self.js.plant_mode == rehab_common::samples::PLANT_HOLDING
        {
            self.js.plant_mode = rehab_common::samples::PLANT_CONTROLLED_STOP;
        }
        self.ports.publish(&self.js)
    }

    /// Reports a protective stop the moment it is first seen.
    fn report_stop(&mut self, tick: u64) -> anyhow::Result<()> {
        if let (PlantMode::ProtectiveStop(reason), false) = (self.plant.mode(), self.reported_stop)
        {
            self.reported_stop = true;
            tracing::warn!("protective stop at tick {tick}: {reason}");
            self.ports
                .report(StageState::ProtectiveStop, tick, reason.encode())?;
        }
        Ok(())
    }

    /// One tick: wait for its command under the deadline policy, then advance the driver and
    /// publish the next tick.
    fn tick(&mut self) -> anyhow::Result<Phase> {
        if self.js.tick >= self.timing.ticks {
            self.ramp_down();
            return Ok(Phase::Finished);
        }
        if let Some(f) = self.fault_plan.and_then(|p| p.process_fault(self.js.tick)) {
            self.ports.carry_out(f);
        }
        loop {
            match self.wait_step()? {
                Some(Phase::Ticking) => break,
                Some(next) => return Ok(next),
                None => {}
            }
        }
        let command = self.pending.take();
        let latency = command.map_or(0, |(_, at)| at.saturating_sub(self.published_at));
        self.js = self.plant.advance(command.as_ref().map(|(c, _)| c));
        self.js.command_latency_ns = latency;
        self.js.stale_commands = self.counts.stale;
        self.js.duplicate_commands = self.counts.duplicate;
        self.js.future_commands = self.counts.future;
        self.js.overrun_ticks = self.overruns.periods;
        let now = self.ports.now_ns();
        self.publish(now)?;
        self.re_anchor_after_overrun(command.is_some());
        self.report_stop(self.js.tick)?;
        if let Some(since) = self.lost_since {
            if self.published_at.saturating_sub(since) > self.timing.orphan_hold_ns {
                return Ok(Phase::Orphaned);
            }
        }
        Ok(Phase::Ticking)
    }

    /// One pass of a tick's wait: `Some(Ticking)` when the tick is over, another phase to
    /// leave it, `None` to look again.
    fn wait_step(&mut self) -> anyhow::Result<Option<Phase>> {
        let k = self.js.tick;
        let pending = &mut self.pending;
        let last_command_at = &mut self.last_command_at;
        let counts = &mut self.counts;
        let plant = &self.plant;
        let running = plant.mode().is_running();
        let mut stop = None;
        // A command's arrival is when this pass drains it.
        let now = self.ports.now_ns();
        self.ports.drain_commands(&mut |c| {
            // A fault code or a corrupt command: stop, whatever tick it came for (a stopping
            // plant applies no command, and its ramp goes on).
            if let (true, Err(reason)) = (running, plant.check(&c)) {
                stop.get_or_insert(reason);
            }
            let fault = match (c.tick.cmp(&k), pending.is_some()) {
                (std::cmp::Ordering::Equal, false) => {
                    *pending = Some((c, now));
                    *last_command_at = now;
                    return;
                }
                (std::cmp::Ordering::Less, _) => {
                    // Late for a tick already past (real time): dropped, counted.
                    counts.stale = counts.stale.saturating_add(1);
                    return;
                }
                (std::cmp::Ordering::Equal, true) => {
                    counts.duplicate = counts.duplicate.saturating_add(1);
                    SequenceFault::Duplicate
                }
                (std::cmp::Ordering::Greater, _) => {
                    counts.future = counts.future.saturating_add(1);
                    SequenceFault::Future
                }
            };
            stop.get_or_insert(StopReason::CommandSequence { fault });
        })?;
        if let Some(reason) = stop {
            self.plant.protective_stop(reason);
        }
        let o = self.orders()?;
        if o.pause && !o.stop && !o.shutdown {
            return Ok(Some(Phase::Paused));
        }
        let now = self.apply_stops(o)?;
        if self.shutdown {
            return Ok(Some(Phase::Exit));
        }
        let t = &self.timing;
        let times = TickTimes {
            now,
            deadline: self.deadline(k),
            expiry: self.last_command_at + t.hold_ns,
            published_at: self.published_at,
            period_ns: t.period_ns,
        };
        // Stopping or stopped: nothing waits for commands.
        let stopped = !self.plant.mode().is_running();
        match next_wait(t.mode, &times, self.pending.is_some(), stopped, t.spin_ns) {
            TickWait::Advance => return Ok(Some(Phase::Ticking)),
            TickWait::Recheck => {}
            TickWait::Spin => self.ports.spin(),
            // A command or an order wakes the plant earlier; a long wait (lockstep's, up to
            // the hold time) wakes every KEEP_ALIVE_NS to feed the drives' watchdogs.
            TickWait::Sleep { ns } => {
                let wait = Duration::from_nanos(ns.min(KEEP_ALIVE_NS));
                self.ports.wait(WakeOn::CommandOrOrder, wait)?;
                self.plant.keep_alive();
            }
        }
        Ok(None)
    }

    /// An overrun of the plant's own loop: the tick just published is already past its
    /// deadline (the plant woke a whole period or more late — the machine stalled it). The
    /// overdue ticks are not published in a burst, each one too soon for any command and so
    /// held: the tick clock re-anchors, and this tick gets its full period (ros2_control's
    /// loop does the same on an overrun). The lost periods are counted in every JointState
    /// (`overrun_ticks`) and in the session's missed ticks. When the tick just ended had its
    /// command, the hold time starts again now: the stall was the plant's, not the
    /// controller's (a controller already silent before it stays timed from its last command).
    /// Real time only: in lockstep the commands pace the ticks.
    fn re_anchor_after_overrun(&mut self, had_command: bool) {
        let k = self.js.tick;
        if self.timing.mode != LoopMode::Realtime {
            return;
        }
        let Some(Overrun { late_ns, lost }) =
            overrun(self.published_at, self.deadline(k), self.timing.period_ns)
        else {
            return;
        };
        let o = &mut self.overruns;
        o.count = o.count.saturating_add(1);
        o.periods = o.periods.saturating_add(lost.min(u32::MAX as u64) as u32);
        o.worst_ns = o.worst_ns.max(late_ns + self.timing.period_ns);
        if o.count.is_power_of_two() {
            tracing::warn!(
                "plant overrun at tick {k}: woke {:.1} ms late, {lost} period(s) lost; the tick clock re-anchors ({} overrun(s), {} period(s), worst {:.1} ms so far)",
                (late_ns + self.timing.period_ns) as f64 / 1e6,
                o.count,
                o.periods,
                o.worst_ns as f64 / 1e6
            );
        }
        self.anchor_tick_at(self.published_at);
        if had_command {
            self.last_command_at = self.published_at;
        }
    }

    /// Re-anchors the tick clock: the current tick's window starts at `now`.
    fn anchor_tick_at(&mut self, now: u64) {
        self.t0 = anchored_t0(now, self.js.tick, self.timing.period_ns);
    }

    fn deadline(&self, k: u64) -> u64 {
        self.t0
            .saturating_add((k + 1).saturating_mul(self.timing.period_ns))
    }

    /// The stops of this pass, in order (the first one latches): commanded, the e-stop
    /// circuit, termination, then the clock's (supervisor lost, command timeout). Returns the
    /// time they were judged at.
    fn apply_stops(&mut self, o: Orders) -> anyhow::Result<u64> {
        if o.stop {
            self.plant.protective_stop(StopReason::Commanded);
        }
        if let Some(cause) = o.controlled_stop {
            self.plant.controlled_stop(cause);
        }
        if o.shutdown {
            self.shutdown = true;
        }
        self.poll_estop()?;
        let now = self.ports.now_ns();
        if self.ports.termination_requested() {
            self.plant.protective_stop(StopReason::Terminated);
            self.shutdown = true;
        }
        let t = &self.timing;
        let expiry = self.last_command_at + t.hold_ns;
        // A stopping plant needs no commands: only a running one can time out.
        let has_command = self.pending.is_some() || !self.plant.mode().is_running();
        // A lost supervisor is noted even when the plant already stopped for another reason.
        if now.saturating_sub(self.last_heard) > t.supervisor_timeout_ns {
            self.lost_since.get_or_insert(now);
        }
        if let Some(reason) = clock_stop(
            now,
            self.last_heard,
            t.supervisor_timeout_ns,
            has_command,
            expiry,
        ) {
            self.plant.protective_stop(reason);
        }
        self.report_stop(self.js.tick)?;
        Ok(now)
    }

    /// Holds still until resumed (or stopped, shut down, terminated, or the supervisor is
    /// lost), then re-anchors the tick clock: the paused tick's window starts now.
    fn paused(&mut self) -> anyhow::Result<Phase> {
        let k = self.js.tick;
        tracing::info!("paused at tick {k}");
        let wait = self.hold_pass(Duration::from_millis(5));
        loop {
            self.plant.hold();
            self.ports.wait(WakeOn::Timeout, wait)?;
            let o = self.orders()?;
            if o.stop {
                self.plant.protective_stop(StopReason::Commanded);
            }
            // A controlled stop ends the pause: the plant ticks on to ramp the torque down.
            if let Some(cause) = o.controlled_stop {
                self.plant.controlled_stop(cause);
            }
            self.shutdown |= o.shutdown;
            let silent_ns = self.ports.now_ns().saturating_sub(self.last_heard);
            let lost = silent_ns > self.timing.supervisor_timeout_ns;
            // An e-stop while paused ends the pause: the plant ticks on, stopped, so that the
            // supervisor sees it.
            let estop = self.poll_estop()?;
            let stopping = o.controlled_stop.is_some();
            if o.resume
                || o.stop
                || stopping
                || o.shutdown
                || lost
                || estop
                || self.ports.termination_requested()
            {
                break;
            }
        }
        let now = self.ports.now_ns();
        self.anchor_tick_at(now);
        self.last_command_at = now;
        self.published_at = now;
        if let Some((_, at)) = self.pending.as_mut() {
            // A command that came before the pause counts as arriving now.
            *at = now;
        }
        tracing::info!("resumed at tick {k}");
        Ok(Phase::Ticking)
    }

    /// The end of the session is a controlled stop: the torque ramps to zero within the rate
    /// limit (at most 10 ticks from the 10 N·m limit at 1 N·m per ms), then the drive holds.
    /// The ramp's ticks go to the driver, paced at the period, not to the chain: the session's
    /// record ends at its last tick.
    fn ramp_down(&mut self) {
        if !self.plant.mode().is_running() {
            return;
        }
        self.plant.controlled_stop(ControlledStopCause::SessionEnd);
        let from = self.plant.applied();
        let period = Duration::from_nanos(self.timing.period_ns);
        let mut ticks = 0;
        while matches!(
            self.plant.mode(),
            PlantMode::ControlledStop { settled: false, .. }
        ) && ticks < 1000
        {
            self.ports.sleep(period);
            self.plant.advance(None);
            ticks += 1;
        }
        tracing::info!(
            "end of session: the torque ramped from [{:.3}, {:.3}] N·m to zero in {ticks} ticks; the drives are disabled",
            from[0],
            from[1]
        );
        self.deactivate();
    }

    /// The session is over; wait for the supervisor's shutdown (or its loss).
    fn finished(&mut self) -> anyhow::Result<Phase> {
        self.ports
            .report(StageState::Finished, self.js.tick, (0, 0, 0))?;
        let t = &self.timing;
        let give_up_ns = t.supervisor_timeout_ns + t.orphan_hold_ns;
        let mut last = self.ports.now_ns();
        while !self.shutdown && !self.ports.termination_requested() {
            self.ports.wait(WakeOn::Order, Duration::from_millis(10))?;
            self.poll_estop()?;
            let o = self.orders()?;
            self.shutdown |= o.shutdown;
            let now = self.ports.now_ns();
            if o.heard {
                last = now;
            }
            if now.saturating_sub(last) > give_up_ns {
                break;
            }
        }
        Ok(Phase::Exit)
    }
}
