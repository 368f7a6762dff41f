//! The supervisor's watch over a running session, one pass every few milliseconds
//! ([`RECORDER_PERIOD_NS`]): drain the record and the stages' statuses, heartbeat the plant,
//! answer clinician commands (the decision table of `rehab_common::commands`), hand the clinic
//! what is new, then check for a dead stage (waitpid, iceoryx2 dead nodes), a termination
//! signal, and advance the session by its state. Any failure: a protective stop is commanded
//! and the stage is named with the reason.

use std::time::Duration;

use rehab_common::commands::{CommandContext, CommandReply, Effect, TeleopRequest};
use rehab_common::plant::PlantMode;
use rehab_common::safety::StopReason;
use rehab_common::samples::{Stage, StageState, StageStatus, SupervisorCommand, SupervisorOrder};
use rehab_common::session::{SessionState, StageFailure, TransitionReason};
use rehab_common::teleop::sample::{to_sample, TeleopSample};
use rehab_ipc::{self as ipc, now_ns};
use rehab_telemetry::TelemetryLink;
use tracing::{info, warn};

use crate::child::{cpu_share, own_run_wait_ns, Child};
use crate::commands::judge;
use crate::diagnosis::{self, TimeoutFacts, TimeoutVerdict};
use crate::guidance::Guidance;
use crate::plan::{DaemonState, Group, SessionPlan};
use crate::publish::Published;
use crate::recorder::{Recorder, RECORDER_PERIOD_NS};
use crate::report::{
    CommandCounts, LaunchReport, LoopTiming, Outcome, PlantStop, ProcessCpu, SequenceCounts,
    TeleopSummary,
};
use crate::tracker::Tracker;

/// How long teardown waits for the plant to confirm its protective stop.
const STOP_CONFIRM_NS: u64 = 100_000_000;
/// How long a controlled stop may take to settle beyond its ramp (max torque / rate limit)
/// before the supervisor makes it a protective stop.
const CONTROLLED_STOP_MARGIN_NS: u64 = 100_000_000;
/// The window a hung stage's neighbours' CPU shares are measured over
/// ([`diagnosis::spinning`]).
const SPIN_WINDOW_NS: u64 = 40_000_000;
/// How long teardown waits for the stages to exit after the shutdown order, and again after a
/// SIGKILL: teardown never waits longer for any child, whatever state it is in.
const SHUTDOWN_WAIT_NS: u64 = 1_000_000_000;
/// Telemetry connection notes kept for the report (all of them go to the recording).
const MAX_TELEMETRY_NOTES: usize = 32;

/// The watch loop of one session: the group, its stage processes, the telemetry link, the
/// recorder, the clinician's commands, until the session ends.
pub struct Watch<'a> {
    plan: &'a SessionPlan,
    group: &'a Group,
    children: Vec<Child>,
    telemetry: Option<&'a TelemetryLink>,
    daemon: Option<&'a mut DaemonState>,
    session: Tracker,
    recorder: Recorder,
    seq: u64,
    heartbeat_ns: u64,
    stage_timeout_ns: u64,
    next_heartbeat: u64,
    next_node_check: u64,
    launched_at: u64,
    active_since: u64,
    ready: [bool; 3],
    plant_finished: bool,
    plant_stop: Option<PlantStop>,
    published: Published,
    command_counts: CommandCounts,
    /// A controlled stop under way: since when, and why (the transition once settled).
    stopping: Option<(u64, TransitionReason)>,
    interrupted: bool,
    /// What went to the recording besides the samples.
    recorded: RecordedSoFar,
    /// What the telemetry link noted about its connection, in order.
    telemetry_notes: Vec<String>,
    /// The plant's CPU's steal time at launch (CLOCK_MONOTONIC ns, steal ns).
    steal_at_launch: Option<(u64, u64)>,
    /// The supervisor's own run-queue wait at its last node checks, oldest first (ns): the
    /// pass that finds the plant's stop may have taken one already.
    own_run_wait_ns: [Option<u64>; 4],
    /// Remote guidance: the lease and the operator's commands on their way to the controller.
    guidance: Guidance,
    /// The controller's verdict on every input, recorded and counted.
    ledger: crate::verdicts::Ledger,
}

/// The events and timing handed to the recording so far.
#[derive(Debug, Default)]
struct RecordedSoFar {
    transitions: usize,
    plant_stop: bool,
    next_timing_ns: u64,
}

impl<'a> Watch<'a> {
    /// A watch over a launched group, the recorder ready (no recording until [`Watch::record_to`]).
    pub fn new(
        plan: &'a SessionPlan,
        group: &'a Group,
        children: Vec<Child>,
        telemetry: Option<&'a TelemetryLink>,
        daemon: Option<&'a mut DaemonState>,
    ) -> Watch<'a> {
        let pc = &plan.cfg.robot_pc;
        let now = now_ns();
        Watch {
            plan,
            group,
            children,
            telemetry,
            daemon,
            session: Tracker::default(),
            recorder: Recorder::new(&plan.cfg),
            seq: 0,
            heartbeat_ns: (pc.supervisor_heartbeat_s * 1e9) as u64,
            stage_timeout_ns: (pc.stage_timeout_s * 1e9) as u64,
            next_heartbeat: now,
            next_node_check: now,
            launched_at: now,
            active_since: 0,
            ready: [false; 3],
            plant_finished: false,
            plant_stop: None,
            published: Published::default(),
            command_counts: CommandCounts::default(),
            stopping: None,
            interrupted: false,
            recorded: RecordedSoFar::default(),
            telemetry_notes: Vec::new(),
            steal_at_launch: plan
                .placement
                .plant_cpu
                .and_then(rehab_ipc::placement::cpu_steal_ns)
                .map(|steal| (now, steal)),
            // Sampled from the first node check on, by the thread that runs the watch.
            own_run_wait_ns: [None; 4],
            guidance: Guidance::new(&pc.teleop, plan.started_unix_ms.max(1)),
            ledger: crate::verdicts::Ledger::default(),
        }
    }

    /// Every sample the recorder drains goes on to `recording` too.
    pub fn record_to(&mut self, recording: rehab_recording::Recording) {
        self.recorder.recording = Some(recording);
    }

    fn record_event(&self, kind: &str, text: String) {
        if let Some(r) = &self.recorder.recording {
            let tick = self.recorder.tick();
            r.event(rehab_recording::schema::SessionEvent {
                tick,
                timestamp_ns: self
                    .recorder
                    .last_js
                    .map_or_else(now_ns, |j| j.timestamp_ns),
                kind: kind.to_string(),
                text,
            });
        }
    }

    /// Hands the recording the transitions and the plant's stop as they happen, and the loop's
    /// timing once a second.
    fn record_progress(&mut self, now: u64) {
        let Some(r) = &self.recorder.recording else {
            return;
        };
        let new: Vec<String> = self.session.transitions[self.recorded.transitions..]
            .iter()
            .map(|t| format!("{:?} → {:?}: {}", t.from, t.to, t.reason))
            .collect();
        self.recorded.transitions = self.session.transitions.len();
        for text in new {
            self.record_event("transition", text);
        }
        if let (Some(stop), false) = (&self.plant_stop, self.recorded.plant_stop) {
            self.recorded.plant_stop = true;
            let text = format!("protective stop at tick {}: {}", stop.tick, stop.reason);
            self.record_event("protective_stop", text);
        }
        if now >= self.recorded.next_timing_ns {
            self.recorded.next_timing_ns = now + 1_000_000_000;
            let p = self.recorder.latencies.percentiles();
            r.timing(rehab_recording::schema::LoopTimingSample {
                tick: self.recorder.tick(),
                timestamp_ns: self.recorder.last_js.map_or(now, |j| j.timestamp_ns),
                latency_p50_us: p.p50_us,
                latency_p99_us: p.p99_us,
                latency_max_us: p.max_us,
                missed_ticks: self.recorder.missed,
                plant_overrun_ticks: self.recorder.plant_overrun_ticks,
            });
        }
    }

    fn send(&mut self, order: SupervisorOrder) {
        self.seq += 1;
        let _ = self.group.orders.send(SupervisorCommand {
            seq: self.seq,
            timestamp_ns: now_ns(),
            order: order as u8,
            _reserved: [0; 7],
        });
    }

    /// A lockstep command log, whole, before the start: every stage has its ports open, and the
    /// controller's inbox holds it all; each input waits there for its tick.
    fn send_teleop_log(&mut self) {
        let Some(log) = &self.plan.teleop_log else {
            return;
        };
        let now = now_ns();
        for (tick, input) in &log.entries {
            let mut s = to_sample(input);
            s.apply_tick = *tick;
            s.t_robot_ns = now;
            if let Err(e) = self.group.teleop.send(s) {
                warn!("the command log's input for tick {tick} was not sent: {e:#}");
            }
        }
        info!(
            "sent a command log of {} inputs to the controller",
            log.entries.len()
        );
    }

    /// Passes until the session ends.
    pub fn run(&mut self) -> anyhow::Result<()> {
        while !self.session.state().is_terminal() {
            let now = self.drain()?;
            if now >= self.next_heartbeat {
                self.send(SupervisorOrder::Heartbeat);
                self.next_heartbeat = now + self.heartbeat_ns;
            }
            // The operator's commands before the clinicians': a stream's last commands (its
            // end) sent before its release are forwarded before the release ends the lease (a
            // client awaits its acquire's answer before it commands, so no command overtakes
            // its grant).
            self.pass_teleop(now);
            self.answer_commands();
            self.record_telemetry_notes();
            self.publish(now);
            if self.session.state().is_terminal() || self.stage_died() {
                continue;
            }
            if now >= self.next_node_check {
                // Listing nodes reads the file system: every 20 ms is "within a few periods" of
                // the 50 ms stage timeout without competing with the loop (waitpid: every 5 ms).
                self.next_node_check = now + 20_000_000;
                for c in self.children.iter_mut() {
                    c.sample_cpu(now);
                }
                if let Some(w) = own_run_wait_ns() {
                    self.own_run_wait_ns.rotate_left(1);
                    self.own_run_wait_ns[3] = Some(w);
                }
                if self.node_dead() {
                    continue;
                }
            }
            if self.plan.termination.requested() && !self.interrupted {
                // Ctrl-C, SIGTERM, SIGHUP: a controlled stop, as a clinician's Stop.
                self.interrupted = true;
                self.session.outcome = Outcome::Interrupted;
                match self.session.state() {
                    SessionState::Active | SessionState::Paused => self.begin_controlled_stop(
                        SupervisorOrder::InterruptedStop,
                        TransitionReason::Interrupted,
                    ),
                    // Not started yet, or already stopping: nothing to ramp down.
                    _ => self.session.go(
                        SessionState::ProtectiveStop,
                        TransitionReason::Interrupted,
                        self.recorder.tick(),
                    ),
                }
                continue;
            }
            self.advance(now);
        }
        Ok(())
    }

    /// Waits up to the next heartbeat or recorder period (a status wakes it), drains the record
    /// and the statuses; returns the time of the drain.
    fn drain(&mut self) -> anyhow::Result<u64> {
        let now = now_ns();
        let timeout = Duration::from_nanos(
            self.next_heartbeat
                .saturating_sub(now)
                .clamp(100_000, RECORDER_PERIOD_NS),
        );
        // A status, or remote guidance arriving, wakes it early.
        let teleop = self.telemetry.map_or(-1, |t| t.teleop_wake_fd());
        ipc::wait_readable(&[self.group.status_in.fd(), teleop], Some(timeout))?;
        let now = now_ns();
        // Statuses first, then the samples: whatever a stage published before a status it
        // sent (the plant's last JointState before its Finished) is then drained in this
        // same pass, however long the supervisor was descheduled between the two drains.
        let mut statuses = Vec::new();
        self.group.status_in.drain(|s| statuses.push(s))?;
        self.drain_record(now)?;
        for s in statuses {
            self.status(&s);
        }
        Ok(now)
    }

    fn drain_record(&mut self, now: u64) -> anyhow::Result<()> {
        let (g, r) = (self.group, &mut self.recorder);
        g.js_in.drain(|js| r.joint_state(js, now))?;
        g.est_in.drain(|e| r.estimate(e, now))?;
        g.cmd_in.drain(|c| r.command(c))?;
        Ok(())
    }

    fn status(&mut self, s: &StageStatus) {
        match (Stage::from_code(s.stage), StageState::from_code(s.state)) {
            (Some(stage), Some(StageState::Ready)) => self.ready[stage as usize - 1] = true,
            (Some(Stage::Plant), Some(StageState::Finished)) => self.plant_finished = true,
            (Some(Stage::Plant), Some(StageState::ProtectiveStop)) => {
                self.plant_stop
                    .get_or_insert_with(|| PlantStop::from_status(s));
            }
            (Some(_), Some(_)) => {}
            _ => warn!(
                "ignoring a malformed stage status: stage {} state {}",
                s.stage, s.state
            ),
        }
    }

    /// The share of the plant's CPU the hypervisor took since launch (`None`: not pinned, or
    /// no steal reported).
    fn steal_fraction(&self, plan: &SessionPlan) -> Option<f64> {
        let (t0, s0) = self.steal_at_launch?;
        let s1 = rehab_ipc::placement::cpu_steal_ns(plan.placement.plant_cpu?)?;
        let wall = now_ns().checked_sub(t0).filter(|&w| w > 0)?;
        Some(s1.saturating_sub(s0) as f64 / wall as f64)
    }

    /// What the telemetry link noted about its connection (offline, lost, back): recorded here,
    /// on the robot, as events, and kept for the report.
    fn record_telemetry_notes(&mut self) {
        while let Some(note) = self.telemetry.and_then(|t| t.next_note()) {
            self.record_event("telemetry", note.clone());
            if self.telemetry_notes.len() < MAX_TELEMETRY_NOTES {
                self.telemetry_notes.push(note);
            }
        }
    }

    /// Clinician commands, answered against the session state.
    fn answer_commands(&mut self) {
        while let Some(q) = self.telemetry.and_then(|t| t.next_command()) {
            let ctx = CommandContext {
                running: Some((self.plan.cfg.name.as_str(), self.session.state())),
                offered: &[],
                daemon: self.daemon.is_some(),
            };
            let decision = judge(&q.command, &q.text, &ctx, &mut self.command_counts);
            let mut reply = decision.reply(self.session.state());
            match &decision.effect {
                Some(Effect::Teleop(req)) => self.lease_request(req, &mut reply),
                Some(effect) => self.carry_out(effect),
                None => {}
            }
            self.record_event(
                "clinician_command",
                format!(
                    "{} → {}",
                    q.text,
                    serde_json::to_string(&reply).unwrap_or_default()
                ),
            );
            q.reply(&reply);
        }
    }

    /// A lease request, answered by the lease table; the controller told what it decided.
    fn lease_request(&mut self, req: &TeleopRequest, reply: &mut CommandReply) {
        let answer = self.guidance.request(req, now_ns());
        reply.accepted = answer.accepted;
        reply.reason = answer.reason;
        reply.lease = answer.lease;
        for input in &answer.inputs {
            self.send_to_controller(to_sample(input));
        }
        if !answer.audit.is_empty() {
            self.record_event("teleop", answer.audit);
        }
    }

    fn send_to_controller(&mut self, s: TeleopSample) {
        if let Err(e) = self.group.teleop.send(s) {
            warn!("a teleop input did not reach the controller: {e:#}");
        }
    }

    /// The operator's commands on to the controller; the lease's expiry (the robot holds,
    /// and per `lost_action` the session pauses).
    /// The controller's verdicts: each recorded on `/teleop/command` and counted.
    fn take_verdicts(&mut self) {
        let mut judged = Vec::new();
        if let Err(e) = self.group.verdicts_in.drain(|v| judged.push(v)) {
            warn!("teleop verdicts: {e:#}");
        }
        for v in &judged {
            let record = self.ledger.take(v);
            if let (Some(t), Some(reason)) = (self.telemetry, crate::verdicts::refusal(v)) {
                let (lease, seq) = (v.input.lease, v.input.seq);
                t.push(rehab_telemetry::link::Outgoing::TeleopRefusal { lease, seq, reason });
            }
            if let Some(r) = &self.recorder.recording {
                r.teleop_command(record);
            }
        }
    }

    fn pass_teleop(&mut self, now: u64) {
        self.take_verdicts();
        if let Some(t) = self.telemetry {
            t.clear_teleop_wake();
        }
        while let Some(s) = self.telemetry.and_then(|t| t.next_teleop()) {
            let s = self.guidance.command(s, now);
            self.send_to_controller(s);
        }
        if let Some((audit, s, pause)) = self.guidance.expire(now) {
            self.send_to_controller(s);
            self.record_event("teleop", audit);
            if pause && self.session.state() == SessionState::Active {
                self.send(SupervisorOrder::Pause);
                let tick = self.recorder.tick();
                let why = TransitionReason::RemoteGuidanceLost;
                self.session.go(SessionState::Paused, why, tick);
            }
        }
    }

    fn carry_out(&mut self, effect: &Effect) {
        let tick = self.recorder.tick();
        if matches!(effect, Effect::Stop | Effect::ProtectiveStop) {
            if let Some((audit, s)) = self.guidance.stopped() {
                self.send_to_controller(s);
                self.record_event("teleop", audit);
            }
        }
        if *effect == Effect::Resume {
            if let Some(s) = self.guidance.resumed() {
                self.send_to_controller(s);
            }
        }
        match effect {
            Effect::Pause => {
                self.send(SupervisorOrder::Pause);
                let why = TransitionReason::PauseCommanded;
                self.session.go(SessionState::Paused, why, tick);
            }
            Effect::Resume => {
                self.send(SupervisorOrder::Resume);
                self.recorder.resumed(now_ns());
                let why = TransitionReason::ResumeCommanded;
                self.session.go(SessionState::Active, why, tick);
            }
            Effect::Stop => {
                if self.stopping.is_none() {
                    let why = TransitionReason::StopCommanded;
                    self.begin_controlled_stop(SupervisorOrder::ControlledStop, why);
                }
            }
            Effect::ProtectiveStop => {
                self.send(SupervisorOrder::ProtectiveStop);
                let why = TransitionReason::ProtectiveStopCommanded;
                let words = "protective stop commanded by a clinician".to_string();
                let (to, outcome) = (SessionState::ProtectiveStop, Outcome::ProtectiveStop);
                self.session.end(to, why, tick, outcome, words);
            }
            Effect::SelectController { controller } => {
                if let Some(d) = self.daemon.as_deref_mut() {
                    d.next_controller = Some(*controller);
                }
                if let Some(t) = self.telemetry {
                    t.update_info(|i| i.next_controller = Some((*controller).into()));
                }
            }
            // The table never starts a session, or does nothing, while one runs; a lease
            // request is answered by `lease_request`.
            Effect::Start { .. } | Effect::Nothing | Effect::Teleop(_) => {}
        }
    }

    fn publish(&mut self, now: u64) {
        self.record_progress(now);
        if let Some(t) = self.telemetry {
            self.published.progress(
                t,
                &self.recorder,
                &self.session.transitions,
                &self.plant_stop,
                now,
                self.session.state(),
            );
        }
    }

    /// A child that exited is a failure at any point before the session ends.
    fn stage_died(&mut self) -> bool {
        let tick = self.recorder.tick();
        for child in self.children.iter_mut() {
            if let Some((status, _)) = child.poll() {
                let words = format!(
                    "stage `{}` (pid {}) died: {status}",
                    child.stage.name(),
                    child.pid
                );
                let failure = StageFailure::Exited { status };
                self.session.stage_failed(child.stage, failure, tick, words);
                return true;
            }
        }
        false
    }

    /// A stage whose iceoryx2 node is dead. The process is gone too (iceoryx2 saw it first):
    /// reap it to say how it died.
    fn node_dead(&mut self) -> bool {
        let Some(name) = ipc::dead_nodes(&self.group.config).into_iter().next() else {
            return false;
        };
        let stage = Stage::ALL
            .into_iter()
            .find(|s| s.name() == name)
            .unwrap_or(Stage::Plant);
        let tick = self.recorder.tick();
        let reaped = self
            .children
            .iter_mut()
            .find(|c| c.stage == stage)
            .and_then(|c| Some(c.pid).zip(c.reap_within(Duration::from_millis(2))));
        match reaped {
            Some((pid, (status, _))) => {
                let words = format!(
                    "stage `{name}` (pid {pid}) died: {status}; iceoryx2 reports its node dead"
                );
                let failure = StageFailure::Exited { status };
                self.session.stage_failed(stage, failure, tick, words);
            }
            None => {
                let words = format!("stage `{name}`: iceoryx2 reports its node dead");
                self.session
                    .stage_failed(stage, StageFailure::NodeDead, tick, words);
            }
        }
        true
    }

    /// Orders a controlled stop (the plant ramps the torque down, then holds); the session is
    /// Stopping until the plant reports it settled.
    fn begin_controlled_stop(&mut self, order: SupervisorOrder, why: TransitionReason) {
        self.send(order);
        self.stopping = Some((now_ns(), why.clone()));
        self.session
            .go(SessionState::Stopping, why, self.recorder.tick());
    }

    /// While stopping: settled → Finished (for the reason the stop was asked); a protective
    /// stop meanwhile is the plant's; one that does not settle in time is made protective.
    fn watch_stopping(&mut self, now: u64) {
        let tick = self.recorder.tick();
        let Some((since, why)) = self.stopping.clone() else {
            return;
        };
        let js = self.recorder.last_js;
        let limits = &self.plan.cfg.limits;
        let peak = limits.torque_limit_nm[0].max(limits.torque_limit_nm[1]);
        let ramp_ns = (peak / limits.torque_rate_limit_nm_per_s * 1e9) as u64;
        match js.and_then(|j| j.mode()) {
            Some(PlantMode::ControlledStop { settled: true, .. }) => {
                info!("controlled stop settled at tick {tick}");
                self.session.go(SessionState::Finished, why, tick);
            }
            Some(PlantMode::ProtectiveStop(reason)) => self.session.plant_stopped(reason, tick),
            _ if now.saturating_sub(since) > ramp_ns + CONTROLLED_STOP_MARGIN_NS => {
                self.send(SupervisorOrder::ProtectiveStop);
                let words = format!(
                    "the controlled stop did not settle within {} ms: protective stop",
                    (ramp_ns + CONTROLLED_STOP_MARGIN_NS) / 1_000_000
                );
                let outcome = Outcome::ProtectiveStop;
                let to = SessionState::ProtectiveStop;
                let reason = TransitionReason::ProtectiveStopCommanded;
                self.session.end(to, reason, tick, outcome, words);
            }
            _ => {}
        }
    }

    /// The session's next step by its state.
    fn advance(&mut self, now: u64) {
        let tick = self.recorder.tick();
        match self.session.state() {
            SessionState::Idle => self.start_when_ready(now),
            SessionState::Paused => {
                // Time stands still: nothing is overdue. A stop is still seen.
                if let Some(reason) = self.recorder.last_js.and_then(|j| j.stop_reason()) {
                    self.session.plant_stopped(reason, tick);
                }
            }
            SessionState::Active => self.watch_active(now),
            SessionState::Stopping => self.watch_stopping(now),
            SessionState::Ready
            | SessionState::Finished
            | SessionState::ProtectiveStop
            | SessionState::Fault => {}
        }
    }

    fn start_when_ready(&mut self, now: u64) {
        let startup_timeout_s = self.plan.cfg.robot_pc.startup_timeout_s;
        if self.ready.iter().all(|&r| r) {
            // Every stage has placed itself by now: what the kernel runs each at, for the
            // record (a refused SCHED_FIFO shows here, not only as a warning in its log).
            for c in &mut self.children {
                c.scheduling = crate::child::Scheduling::of(c.pid);
            }
            self.session
                .go(SessionState::Ready, TransitionReason::StagesReady, 0);
            self.send_teleop_log();
            if let Some((audit, grant)) = self.guidance.start() {
                self.send_to_controller(grant);
                self.record_event("teleop", audit);
            }
            self.send(SupervisorOrder::Start);
            self.active_since = now_ns();
            self.session
                .go(SessionState::Active, TransitionReason::StartCommanded, 0);
        } else if now - self.launched_at > (startup_timeout_s * 1e9) as u64 {
            let stage = Stage::ALL[self.ready.iter().position(|r| !r).unwrap_or(0)];
            let words = format!(
                "stage `{}` did not report ready within {startup_timeout_s} s",
                stage.name(),
            );
            self.session
                .stage_failed(stage, StageFailure::NotReady, 0, words);
        }
    }

    /// While active: the plant's own stop (naming the stage whose output stopped), the end of
    /// the session, or an overdue stage.
    fn watch_active(&mut self, now: u64) {
        let tick = self.recorder.tick();
        let r = &self.recorder;
        if let Some(reason) = r.last_js.and_then(|j| j.stop_reason()) {
            self.plant_stopped(reason, now);
        } else if self.plant_finished
            && (r.all_complete() || now - r.last_js_ns > self.stage_timeout_ns)
        {
            // Every tick recorded — or the last samples never arrived complete: end anyway,
            // counting the gap.
            self.session.go(
                SessionState::Finished,
                TransitionReason::SessionComplete,
                tick,
            );
        } else if let Some((stage, late_ms)) =
            r.overdue(now, self.stage_timeout_ns, self.plant_finished)
        {
            let words = format!(
                "stage `{}` is hung: its output is {late_ms} ms overdue",
                stage.name()
            );
            self.hung(stage, late_ms, words, now);
        }
    }

    /// A stage whose main thread uses nearly a whole core, measured now over
    /// [`SPIN_WINDOW_NS`]: a stage stuck in a loop (at real-time priority it starves the others
    /// on its core, so the first stage that stopped answering need not be the one at fault).
    /// Called once, when a stage is found hung: the plant has stopped already.
    fn spinning(&self) -> Option<(Stage, u32)> {
        let before: Vec<_> = self
            .children
            .iter()
            .map(|c| (now_ns(), c.cpu_ns()))
            .collect();
        std::thread::sleep(Duration::from_nanos(SPIN_WINDOW_NS));
        diagnosis::spinning(
            self.children
                .iter()
                .zip(before)
                .filter_map(|(c, (t0, cpu0))| {
                    Some((c.stage, cpu_share((t0, cpu0?), (now_ns(), c.cpu_ns()?), 1)?))
                }),
        )
    }

    /// A stage of the loop that was runnable but waited at least
    /// [`diagnosis::STARVED_NS`] for a CPU in the last ~80 ms: the machine (hypervisor,
    /// kernel) starved it, at its real-time priority.
    fn starved(&self, now: u64) -> Option<(Stage, u64)> {
        diagnosis::starved(
            self.children
                .iter()
                .filter_map(|c| Some((c.stage, c.recent_run_wait_ns(now)?))),
        )
    }

    /// Adds the starvation diagnosis to the failure, if the machine starved a stage.
    fn diagnose_starvation(&mut self, now: u64) {
        if let Some((stage, waited)) = self.starved(now) {
            self.session.machine_stall = true;
            let words = format!(
                "; stage `{}` was runnable but waited {} ms for a CPU: the machine starved the loop",
                stage.name(),
                waited / 1_000_000
            );
            if let Some(f) = self.session.failure.as_mut() {
                f.push_str(&words);
            }
            warn!("machine stall diagnosed{words}");
        }
    }

    /// The plant lost the heartbeats: if this thread was runnable but not run for half the
    /// supervisor timeout since its oldest recent node check (≤ 80 ms before the silence), the
    /// machine starved it, and the failure says so.
    fn diagnose_own_starvation(&mut self) {
        let timeout_ns = (self.plan.cfg.robot_pc.supervisor_timeout_s * 1e9) as u64;
        let before = self.own_run_wait_ns.iter().flatten().next().copied();
        let (Some(before), Some(now)) = (before, own_run_wait_ns()) else {
            return;
        };
        let waited = now.saturating_sub(before);
        if diagnosis::supervisor_starved(waited, timeout_ns) {
            self.session.machine_stall = true;
            let words = format!(
                "; the supervisor was runnable but waited {} ms for a CPU: the machine starved it",
                waited / 1_000_000
            );
            if let Some(f) = self.session.failure.as_mut() {
                f.push_str(&words);
            }
            warn!("machine stall diagnosed{words}");
        }
    }

    /// A hung stage's failure: the spinning one if any (it starved the one that stopped), else
    /// the one whose output stopped.
    fn hung(&mut self, stage: Stage, late_ms: u64, words: String, now: u64) {
        let tick = self.recorder.tick();
        match self.spinning() {
            Some((spinner, percent)) => {
                let words = format!(
                    "stage `{}` is spinning: {percent} % of a core over the last {} ms (stage `{}`'s output stopped {late_ms} ms ago)",
                    spinner.name(),
                    SPIN_WINDOW_NS / 1_000_000,
                    stage.name()
                );
                let failure = StageFailure::Hung { late_ms };
                self.session.stage_failed(spinner, failure, tick, words);
            }
            None => {
                let failure = StageFailure::Hung { late_ms };
                self.session.stage_failed(stage, failure, tick, words);
                self.diagnose_starvation(now);
            }
        }
    }

    /// Commands stopped coming and the plant's deadline policy acted before the stage timeout:
    /// name the stage whose output stopped for about the hold time (the recorder sees inputs up
    /// to one drain late, so allow two drains). One whose input arrived just now is not hung:
    /// then the whole group froze (the plant's own tick came late too), and the stop stands as
    /// the plant's.
    fn plant_stopped(&mut self, reason: StopReason, now: u64) {
        let tick = self.recorder.tick();
        if reason == StopReason::SupervisorLost {
            self.session.plant_stopped(reason, tick);
            return self.diagnose_own_starvation();
        }
        if reason != StopReason::CommandTimeout {
            return self.session.plant_stopped(reason, tick);
        }
        let hold_ns = 1e9 * self.plan.cfg.limits.command_hold_time_s;
        let facts = TimeoutFacts {
            lagging: self.recorder.lagging(now),
            plant_gap_ms: self.recorder.recent_plant_gap_ms(),
            stale_commands: self.recorder.recent_stale_commands(),
            hold_ns,
            hold_ticks: hold_ns * 1e-9 / self.plan.cfg.control_period_s,
            recorder_period_ns: RECORDER_PERIOD_NS,
        };
        let verdict = diagnosis::command_timeout(&facts);
        if !matches!(verdict, TimeoutVerdict::StageHung { .. }) {
            self.session.plant_stopped(reason, tick);
        }
        match verdict {
            TimeoutVerdict::StageHung { stage, late_ms } => {
                let words = format!(
                    "stage `{}` is hung: its output stopped {late_ms} ms ago, and the plant stopped on the missing commands",
                    stage.name()
                );
                self.hung(stage, late_ms, words, now);
            }
            TimeoutVerdict::MachineStalled { gap_ms } => {
                self.session.machine_stall = true;
                self.session.failure = Some(format!(
                    "plant in protective stop: {reason}; no stage was behind, and the plant's own tick came {gap_ms} ms late: the whole machine stalled"
                ));
                // With the kernel's account, when it has one: which process waited runnable.
                self.diagnose_starvation(now);
            }
            TimeoutVerdict::StaleController { stale } => {
                let words = format!(
                    "stage `controller` sends stale commands: {stale} of the last 64 were for ticks already past, and the plant stopped on the missing ones"
                );
                let failure = StageFailure::Hung {
                    late_ms: facts.plant_gap_ms,
                };
                self.session
                    .stage_failed(Stage::Controller, failure, tick, words);
            }
            TimeoutVerdict::PlantStop => self.diagnose_starvation(now),
        }
    }

    /// Makes the robot safe first (unless the session finished on its own), then records what
    /// the plant did; shuts the stages down and reaps them, killing any that overstays.
    pub fn teardown(&mut self) -> anyhow::Result<()> {
        // A hung stage (spinning, stopped, deadlocked) will not obey a shutdown: kill it now,
        // so that teardown does not wait for it, and a spinner frees its core for the plant.
        let hung = self
            .session
            .transitions
            .last()
            .and_then(|t| match &t.reason {
                TransitionReason::StageFailed {
                    stage,
                    failure: StageFailure::Hung { .. },
                } => Some(*stage),
                _ => None,
            });
        for c in self.children.iter_mut().filter(|c| Some(c.stage) == hung) {
            warn!("killing hung stage `{}` (pid {})", c.stage.name(), c.pid);
            c.signal(nix::sys::signal::Signal::SIGKILL);
        }
        // Finished: every tick done, or a controlled stop settled and holding.
        if self.session.state() != SessionState::Finished {
            self.send(SupervisorOrder::ProtectiveStop);
            self.await_stop_confirmed()?;
        }
        self.send(SupervisorOrder::Shutdown);
        let deadline = now_ns() + SHUTDOWN_WAIT_NS;
        while self.children.iter_mut().any(|c| c.poll().is_none()) && now_ns() < deadline {
            self.send(SupervisorOrder::Shutdown);
            std::thread::sleep(Duration::from_millis(5));
        }
        for c in self.children.iter_mut() {
            if c.poll().is_none() {
                warn!("stage `{}` did not exit; killing it", c.stage.name());
                c.signal(nix::sys::signal::Signal::SIGKILL);
            }
        }
        let deadline = now_ns() + SHUTDOWN_WAIT_NS;
        for c in self.children.iter_mut() {
            let left = Duration::from_nanos(deadline.saturating_sub(now_ns()));
            if c.exited.is_none() && c.reap_within(left).is_none() {
                warn!(
                    "gave up on stage `{}` (pid {}): killed, it still has not exited (starved of CPU?)",
                    c.stage.name(),
                    c.pid
                );
            }
        }
        // The controller's last verdicts, for the recording and the summary.
        self.take_verdicts();
        Ok(())
    }

    fn await_stop_confirmed(&mut self) -> anyhow::Result<()> {
        let until = now_ns() + STOP_CONFIRM_NS;
        while now_ns() < until {
            ipc::wait_readable(&[self.group.status_in.fd()], Some(Duration::from_millis(5)))?;
            self.drain_record(now_ns())?;
            let plant_stop = &mut self.plant_stop;
            self.group.status_in.drain(|st| {
                if Stage::from_code(st.stage) == Some(Stage::Plant)
                    && StageState::from_code(st.state) == Some(StageState::ProtectiveStop)
                {
                    plant_stop.get_or_insert_with(|| PlantStop::from_status(&st));
                }
            })?;
            if let Some(reason) = self.recorder.last_js.and_then(|j| j.stop_reason()) {
                if self.session.state() == SessionState::Fault || self.interrupted {
                    info!("plant confirms protective stop: {reason}");
                }
                break;
            }
        }
        Ok(())
    }

    /// The session's report (telemetry statistics are added by the caller).
    pub fn report(
        &self,
        plan: &SessionPlan,
        null: bool,
        stale_cleaned: usize,
        session_end: u64,
    ) -> LaunchReport {
        let r = &self.recorder;
        let start = self.active_since.max(self.launched_at);
        let wall_s = session_end.saturating_sub(start) as f64 * 1e-9;
        let ticks_seen = r.tick();
        LaunchReport {
            drive_bus: None,
            machine_stalls: None,
            session: plan.cfg.name.clone(),
            controller: plan.cfg.controller.name().into(),
            prefix: plan.prefix.clone(),
            placement: plan.placement.clone(),
            null_stages: null,
            outcome: self.session.outcome,
            final_state: self.session.state(),
            transitions: self.session.transitions.clone(),
            failure: self.session.failure.clone(),
            commands: self.command_counts.clone(),
            plant_stop: self.plant_stop.clone(),
            stale_nodes_cleaned: stale_cleaned,
            robot_id: plan.robot_id.clone(),
            session_id: plan.session_id.clone(),
            patient_id: plan.patient_id.clone(),
            started_unix_ms: plan.started_unix_ms,
            ended_unix_ms: 0,
            duration_s: plan.cfg.duration_s,
            metrics: r.metrics.summary(),
            timing: LoopTiming {
                mode: plan.mode,
                rate_hz: 1.0 / plan.cfg.control_period_s,
                latency: r.latencies.percentiles(),
                ticks: ticks_seen,
                missed_ticks: r.missed,
                plant_overrun_ticks: r.plant_overrun_ticks,
                // Of the periods the session spanned: its ticks and the periods the plant
                // lost to overruns (those were never ticks).
                missed_fraction: match ticks_seen + r.plant_overrun_ticks {
                    0 => 0.0,
                    periods => r.missed as f64 / periods as f64,
                },
                unrecorded_ticks: plan.cfg.ticks().saturating_sub(r.next_complete),
                loop_cpu_steal_fraction: self.steal_fraction(plan),
            },
            processes: self
                .children
                .iter()
                .map(|c| ProcessCpu::of(c, wall_s))
                .collect(),
            wall_s,
            out_dir: plan.out_dir.clone(),
            telemetry: None,
            telemetry_error: None,
            telemetry_notes: self.telemetry_notes.clone(),
            culprit: self.session.culprit,
            machine_stall: self.session.machine_stall,
            commands_out_of_sequence: r.last_js.map_or(SequenceCounts::default(), |j| {
                SequenceCounts {
                    stale: j.stale_commands,
                    duplicate: j.duplicate_commands,
                    future: j.future_commands,
                }
            }),
            injected_fault: plan.injected_fault.clone(),
            recording: None,
            recovered: Vec::new(),
            supervisor_peak_rss_kib: 0,
            outcomes: r.outcomes.summary(),
            teleop: TeleopSummary {
                remote_guidance_allowed: self.guidance.allowed(),
                ticks: r.teleop,
                leases_granted: self.guidance.granted,
                leases_expired: self.guidance.expired,
                leases_refused: self.guidance.refused,
                commands_forwarded: self.guidance.forwarded,
                commands_dropped_at_link: self.telemetry.map_or(0, |t| t.teleop_dropped()),
                verdicts: self.ledger.counts(),
            },
        }
    }

    /// The final progress to the clinic is published by the caller; this hands over the record.
    pub fn into_records(mut self) -> Recorder {
        // The last transitions (the session's end) go to the recording too.
        self.record_progress(now_ns());
        if let Some(t) = self.telemetry {
            let mut published = self.published;
            published.progress(
                t,
                &self.recorder,
                &self.session.transitions,
                &self.plant_stop,
                u64::MAX,
                self.session.state(),
            );
        }
        self.recorder
    }
}
