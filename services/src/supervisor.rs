//! The supervisor: launches the process group, owns the session state, watches every stage,
//! records every tick and ends with the same metrics as the in-process simulation.
//!
//! 1. Load and validate the whole config (nothing starts on an error).
//! 2. Clean what crashed processes of this prefix left behind; create every iceoryx2 service
//!    with explicit QoS (the stages only open them).
//! 3. Start plant, estimator and controller with the same config, placement and overrides.
//! 4. Idle → Ready when all report ready → Active on Start. While active it watches child exits
//!    (waitpid), iceoryx2 dead-node detection, and overdue outputs (a stage whose output is
//!    more than `stage_timeout_s` late), and heartbeats the plant. Any failure: a protective
//!    stop is commanded and the stage is named with the reason. Ctrl-C stops safely.
//! 5. Shutdown, collect each child's CPU time (wait4), write `ticks.csv` (every sample, floats
//!    printed so that they parse back bit-identical) and `summary.json`, print the report.

use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::Duration;

use anyhow::{anyhow, Context};
use rehab_common::config::{
    validate_identifier_str, ControllerKind, LoopMode, PlacementConfig, SessionConfig,
};
use rehab_common::metrics::{MetricsAccumulator, SessionMetrics};
use rehab_common::robot::RobotModel;
use rehab_common::safety::StopReason;
use rehab_common::samples::{
    Estimate, JointState, Stage, StageState, StageStatus, SupervisorCommand, SupervisorOrder,
    TickRecord, TorqueCommand,
};
use rehab_common::session::{
    SessionMachine, SessionState, StageFailure, Transition, TransitionReason,
};
use serde::Serialize;
use tracing::{error, info, warn};

use crate::ipc::{self, now_ns, GroupServices, Inbox, Termination, Topic};
use crate::stage::{controller_arg, load_session, mode_arg};
use crate::telemetry::{Outgoing, TelemetryLink, TelemetryStats};
use rehab_common::telemetry::{ClinicianCommand, CommandReply, RobotInfo, TelemetrySample};
use zenoh::Wait;

#[derive(Debug, Clone, Default)]
pub struct LaunchOptions {
    pub session: PathBuf,
    pub prefix: Option<String>,
    pub mode: Option<LoopMode>,
    pub out: Option<PathBuf>,
    /// Stages that do no work (the transport's floor).
    pub null: bool,
    pub placement: Option<PlacementConfig>,
    pub duration_s: Option<f64>,
    pub period_s: Option<f64>,
    /// Overrides robot_pc's deadline_spin_s.
    pub deadline_spin_s: Option<f64>,
    pub controller: Option<ControllerKind>,
    /// Overrides the robot id (the Zenoh key space).
    pub robot_id: Option<String>,
    /// Replaces the robot_pc file's Zenoh configuration (e.g. a client of the clinic's router
    /// over TLS, with this robot's credentials).
    pub zenoh_config: Option<PathBuf>,
    /// Extra Zenoh endpoints to connect to (e.g. the clinic's router).
    pub zenoh_connect: Vec<String>,
    /// Replaces the Zenoh listen endpoints.
    pub zenoh_listen: Vec<String>,
    pub no_telemetry: bool,
}

/// How the launch ended, as an exit code: 0 finished; 3 a stage failed; 4 protective stop;
/// 130 interrupted.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Outcome {
    Finished,
    StageFailed,
    ProtectiveStop,
    Interrupted,
}

impl Outcome {
    pub fn exit_code(self) -> u8 {
        match self {
            Outcome::Finished => 0,
            Outcome::StageFailed => 3,
            Outcome::ProtectiveStop => 4,
            Outcome::Interrupted => 130,
        }
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct Percentiles {
    pub count: usize,
    pub p50_us: f64,
    pub p99_us: f64,
    pub p999_us: f64,
    pub max_us: f64,
}

impl Percentiles {
    pub fn of(mut ns: Vec<u64>) -> Percentiles {
        ns.sort_unstable();
        let at = |q: f64| -> f64 {
            if ns.is_empty() {
                return 0.0;
            }
            let i = ((ns.len() as f64 - 1.0) * q).round() as usize;
            ns[i] as f64 / 1e3
        };
        Percentiles {
            count: ns.len(),
            p50_us: at(0.5),
            p99_us: at(0.99),
            p999_us: at(0.999),
            max_us: at(1.0),
        }
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct LoopTiming {
    pub mode: LoopMode,
    pub rate_hz: f64,
    /// Sensor-to-command latency: plant publishes JointState k → plant receives TorqueCommand k.
    pub latency: Percentiles,
    pub ticks: u64,
    pub missed_ticks: u64,
    pub missed_fraction: f64,
    /// Ticks the recorder did not see complete (its buffer overflowed or the run ended early).
    pub unrecorded_ticks: u64,
}

#[derive(Debug, Clone, Serialize)]
pub struct PlantStop {
    pub tick: u64,
    /// CLOCK_MONOTONIC, ns.
    pub timestamp_ns: u64,
    pub reason: String,
}

#[derive(Debug, Clone, Default, Serialize)]
pub struct CommandCounts {
    pub accepted: u64,
    pub rejected: u64,
    /// Rejected because they were not a command at all.
    pub malformed: u64,
}

impl PlantStop {
    fn from_status(s: &StageStatus) -> PlantStop {
        PlantStop {
            tick: s.tick,
            timestamp_ns: s.timestamp_ns,
            reason: StopReason::decode(s.detail_code, s.detail)
                .map(|r| r.to_string())
                .unwrap_or_default(),
        }
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct ProcessCpu {
    pub process: String,
    pub pid: u32,
    pub cpu_s: f64,
    /// CPU time over the wall time of the session, % of one core.
    pub cpu_percent_of_one_core: f64,
    pub exit: String,
}

#[derive(Debug, Clone, Serialize)]
pub struct LaunchReport {
    pub session: String,
    pub controller: String,
    pub prefix: String,
    pub placement: PlacementConfig,
    pub null_stages: bool,
    pub outcome: Outcome,
    pub final_state: SessionState,
    pub transitions: Vec<Transition>,
    pub failure: Option<String>,
    /// Clinician commands answered.
    pub commands: CommandCounts,
    /// When and why the plant entered protective stop, as it reported it.
    pub plant_stop: Option<PlantStop>,
    pub stale_nodes_cleaned: usize,
    pub robot_id: String,
    pub session_id: String,
    pub metrics: SessionMetrics,
    pub timing: LoopTiming,
    pub processes: Vec<ProcessCpu>,
    pub wall_s: f64,
    pub out_dir: PathBuf,
    /// What the Zenoh side published (None: telemetry off).
    pub telemetry: Option<TelemetryStats>,
}

struct Child {
    stage: Stage,
    pid: libc::pid_t,
    exited: Option<(String, f64)>,
}

fn describe_status(status: libc::c_int) -> String {
    if libc::WIFEXITED(status) {
        format!("exit code {}", libc::WEXITSTATUS(status))
    } else if libc::WIFSIGNALED(status) {
        let sig = libc::WTERMSIG(status);
        let name = match sig {
            libc::SIGKILL => " (SIGKILL)",
            libc::SIGTERM => " (SIGTERM)",
            libc::SIGSEGV => " (SIGSEGV)",
            libc::SIGABRT => " (SIGABRT)",
            libc::SIGINT => " (SIGINT)",
            _ => "",
        };
        format!("killed by signal {sig}{name}")
    } else {
        format!("status {status}")
    }
}

impl Child {
    /// Reaps the child if it has exited; returns its status in words and CPU seconds.
    fn poll(&mut self, block: bool) -> Option<(String, f64)> {
        if self.exited.is_none() {
            let mut status: libc::c_int = 0;
            // SAFETY: rusage is a plain out-struct.
            let mut usage: libc::rusage = unsafe { std::mem::zeroed() };
            let flags = if block { 0 } else { libc::WNOHANG };
            // SAFETY: waits on our own child; pointers are valid.
            let r = unsafe { libc::wait4(self.pid, &mut status, flags, &mut usage) };
            if r == self.pid {
                let cpu = usage.ru_utime.tv_sec as f64
                    + usage.ru_utime.tv_usec as f64 * 1e-6
                    + usage.ru_stime.tv_sec as f64
                    + usage.ru_stime.tv_usec as f64 * 1e-6;
                self.exited = Some((describe_status(status), cpu));
            }
        }
        self.exited.clone()
    }

    fn signal(&self, sig: libc::c_int) {
        if self.exited.is_none() {
            // SAFETY: signalling our own, not yet reaped, child.
            unsafe { libc::kill(self.pid, sig) };
        }
    }
}

fn stage_binary(stage: Stage) -> anyhow::Result<PathBuf> {
    let exe = std::env::current_exe().context("cannot find the running executable")?;
    let dir = exe
        .parent()
        .ok_or_else(|| anyhow!("executable without a directory"))?;
    let path = dir.join(format!("rehab-{}", stage.name()));
    if !path.exists() {
        anyhow::bail!(
            "stage binary {} not found (build the workspace: cargo build --release)",
            path.display()
        );
    }
    Ok(path)
}

/// How often the supervisor drains its recorder and checks the stages (5 ms: well inside the
/// stage timeout, and 5 ticks of samples per drain at 1 kHz).
const RECORDER_PERIOD_NS: u64 = 5_000_000;

/// Prepared samples of the session, indexed by tick.
struct Recorder {
    records: Vec<TickRecord>,
    parts: Vec<u8>,
    js_arrival_ns: Vec<u64>,
    est_arrival_ns: Vec<u64>,
    latencies_ns: Vec<u64>,
    metrics: MetricsAccumulator,
    next_complete: u64,
    last_js: Option<JointState>,
    last_est_tick: Option<u64>,
    last_cmd_tick: Option<u64>,
    last_js_ns: u64,
    missed: u64,
}

impl Recorder {
    fn new(cfg: &SessionConfig) -> Recorder {
        let n = cfg.ticks() as usize + 1;
        Recorder {
            records: vec![TickRecord::default(); n],
            parts: vec![0; n],
            js_arrival_ns: vec![0; n],
            est_arrival_ns: vec![0; n],
            latencies_ns: Vec::with_capacity(n),
            metrics: MetricsAccumulator::new(RobotModel::new(&cfg.robot), cfg.control_period_s),
            next_complete: 0,
            last_js: None,
            last_est_tick: None,
            last_cmd_tick: None,
            last_js_ns: 0,
            missed: 0,
        }
    }

    fn slot(&self, tick: u64) -> Option<usize> {
        let i = tick as usize;
        (i < self.records.len()).then_some(i)
    }

    fn joint_state(&mut self, js: JointState, now: u64) {
        self.last_js_ns = now;
        if js.tick > 0 {
            if js.held_command == 1 {
                self.missed += 1;
            } else if js.command_latency_ns > 0 {
                self.latencies_ns.push(js.command_latency_ns);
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

    fn estimate(&mut self, est: Estimate, now: u64) {
        self.last_est_tick = Some(est.tick);
        if let Some(i) = self.slot(est.tick) {
            self.records[i].estimate = est;
            self.est_arrival_ns[i] = now;
            self.parts[i] |= 2;
        }
        self.complete();
    }

    fn command(&mut self, cmd: TorqueCommand) {
        self.last_cmd_tick = Some(cmd.tick);
        if let Some(i) = self.slot(cmd.tick) {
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
    fn recent_plant_gap_ms(&self) -> u64 {
        let Some(last) = self.last_js.map(|j| j.tick as usize) else {
            return 0;
        };
        (last.saturating_sub(8).max(1)..=last.min(self.records.len().saturating_sub(1)))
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

    /// After a pause nothing pending is late: restart the clocks of what is awaited.
    fn resumed(&mut self, now: u64) {
        self.last_js_ns = now;
        if let Some(i) = self.last_js.and_then(|j| self.slot(j.tick)) {
            self.js_arrival_ns[i] = now;
            self.est_arrival_ns[i] = now;
        }
    }

    /// The stage furthest behind the plant, if one is (with how long its output has been
    /// missing, ms).
    fn lagging(&self, now: u64) -> Option<(Stage, u64)> {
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
    fn overdue(&self, now: u64, timeout_ns: u64, plant_finished: bool) -> Option<(Stage, u64)> {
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
}

/// The session's state, its transitions (each logged), and how it ends.
struct Tracker {
    machine: SessionMachine,
    transitions: Vec<Transition>,
    outcome: Outcome,
    failure: Option<String>,
}

impl Default for Tracker {
    fn default() -> Self {
        Tracker {
            machine: SessionMachine::default(),
            transitions: Vec::new(),
            outcome: Outcome::Finished,
            failure: None,
        }
    }
}

impl Tracker {
    fn state(&self) -> SessionState {
        self.machine.state()
    }

    /// A transition; an illegal one is refused and logged, never applied.
    fn go(&mut self, to: SessionState, reason: TransitionReason, tick: u64) {
        match self.machine.transition(to, reason, tick) {
            Ok(t) => {
                match to {
                    SessionState::Fault | SessionState::ProtectiveStop => {
                        error!("session {:?} → {:?}: {}", t.from, t.to, t.reason)
                    }
                    _ => info!("session {:?} → {:?}: {}", t.from, t.to, t.reason),
                }
                self.transitions.push(t);
            }
            Err(e) => warn!("{e}"),
        }
    }

    /// A transition that ends the session other than by finishing: how, and why in words.
    fn end(
        &mut self,
        to: SessionState,
        reason: TransitionReason,
        tick: u64,
        outcome: Outcome,
        failure: String,
    ) {
        self.outcome = outcome;
        self.failure = Some(failure);
        self.go(to, reason, tick);
    }

    /// A stage died or hung: Fault, naming it.
    fn stage_failed(&mut self, stage: Stage, failure: StageFailure, tick: u64, words: String) {
        self.end(
            SessionState::Fault,
            TransitionReason::StageFailed { stage, failure },
            tick,
            Outcome::StageFailed,
            words,
        );
    }

    /// The plant entered protective stop (on its own or on command).
    fn plant_stopped(&mut self, reason: StopReason, tick: u64) {
        let words = format!("plant in protective stop: {reason}");
        self.end(
            SessionState::ProtectiveStop,
            TransitionReason::PlantStopped { stop: reason },
            tick,
            Outcome::ProtectiveStop,
            words,
        );
    }
}

/// What a session daemon (`rehab serve`) shares with the session it runs: the clinician may
/// choose the next session's controller while one runs.
#[derive(Debug, Clone, Default)]
pub struct DaemonState {
    pub next_controller: Option<ControllerKind>,
}

/// Runs one session through the process group, with its own telemetry link (if configured).
/// Errors before the start (config, services) return `Err` and start nothing.
pub fn launch(opts: &LaunchOptions) -> anyhow::Result<LaunchReport> {
    run_session(opts, None, None)
}

/// Runs one session through the process group. With `link`, the session is published on that
/// (robot-level) link; otherwise on a link of its own, opened here and closed at the end.
/// With `daemon`, `select_controller` commands are accepted for the next session.
pub fn run_session(
    opts: &LaunchOptions,
    link: Option<&TelemetryLink>,
    mut daemon: Option<&mut DaemonState>,
) -> anyhow::Result<LaunchReport> {
    let mut cfg = load_session(&opts.session, opts.duration_s, opts.period_s)?;
    if let Some(s) = opts.deadline_spin_s {
        cfg.robot_pc.deadline_spin_s = s;
        cfg.validate()?;
    }
    if let Some(p) = &opts.placement {
        cfg.robot_pc.placement = p.clone();
    }
    if let Some(m) = opts.mode {
        cfg.robot_pc.mode = m;
    }
    if let Some(k) = opts.controller {
        cfg.controller = k;
    }
    let mode = cfg.robot_pc.mode;
    let prefix = opts
        .prefix
        .clone()
        .unwrap_or_else(|| cfg.robot_pc.service_prefix.clone());
    validate_identifier_str(&prefix).map_err(|rule| anyhow!("--prefix: {rule}"))?;
    let binaries: Vec<(Stage, PathBuf)> = Stage::ALL
        .iter()
        .map(|&s| stage_binary(s).map(|p| (s, p)))
        .collect::<anyhow::Result<_>>()?;
    let out_dir = opts
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from("out").join(format!("launch-{}", cfg.name)));
    std::fs::create_dir_all(&out_dir)
        .with_context(|| format!("cannot create {}", out_dir.display()))?;
    let termination = Termination::install()?;
    // Before any thread or child exists: they inherit it (the stages then set their own).
    if cfg.robot_pc.mode == LoopMode::Realtime {
        if let Some(cpu) = cfg.robot_pc.placement.supervisor_cpu {
            ipc::apply_placement(Some(cpu), 0, cfg.robot_pc.placement.require_rt)?;
        }
    }
    if let Some(r) = &opts.robot_id {
        validate_identifier_str(r).map_err(|rule| anyhow!("--robot-id: {rule}"))?;
        cfg.robot_pc.robot_id = r.clone();
    }
    if let Some(l) = link {
        cfg.robot_pc.robot_id = l.robot_id.clone();
    }
    let robot_id = cfg.robot_pc.robot_id.clone();
    let unix_ms = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_millis());
    let session_id = format!("{}-{unix_ms}", cfg.name);
    // Telemetry opens before anything starts: a bad Zenoh config is an error up front.
    let zenoh_file = opts.zenoh_config.clone().or(cfg.zenoh_config_path());
    let own_link = match (link, opts.no_telemetry, zenoh_file) {
        (None, false, Some(path)) => {
            let zc = crate::telemetry::zenoh_config(
                Some(&path),
                &opts.zenoh_connect,
                &opts.zenoh_listen,
            )?;
            let info = RobotInfo {
                robot_id: robot_id.clone(),
                daemon: false,
                state: SessionState::Idle,
                session_id: Some(session_id.clone()),
                sessions: vec![cfg.name.clone()],
                next_controller: None,
                last_outcome: None,
            };
            Some(TelemetryLink::start(
                zc,
                info,
                cfg.robot_pc.telemetry_queue,
            )?)
        }
        _ => None,
    };
    let telemetry: Option<&TelemetryLink> = link.or(own_link.as_ref());
    if let Some(t) = telemetry {
        t.begin(&session_id, cfg.control_period_s);
        t.update_info(|i| {
            i.state = SessionState::Active;
            i.session_id = Some(session_id.clone());
        });
    }

    let config = ipc::group_config(&prefix)?;
    let (stale, cleaned) = ipc::clean_stale(&config)?;
    if stale > 0 {
        info!("cleaned the resources of {cleaned} of {stale} dead iceoryx2 nodes left by an earlier crash");
    }
    let node = ipc::node(&config, "supervisor")?;
    let services = GroupServices::create(&node)?;
    let orders: Topic<SupervisorCommand> = Topic::open(&node, ipc::SUPERVISOR)?;
    // The recorder is not on the control path: it drains every few ms and is never woken per
    // sample (on a 2-vCPU machine every wake-up competes with the loop).
    let js_in: Inbox<JointState> =
        Inbox::open_unwoken(&node, ipc::JOINT_STATE, ipc::RECORDER_BUFFER)?;
    let est_in: Inbox<Estimate> = Inbox::open_unwoken(&node, ipc::ESTIMATE, ipc::RECORDER_BUFFER)?;
    let cmd_in: Inbox<TorqueCommand> =
        Inbox::open_unwoken(&node, ipc::TORQUE_COMMAND, ipc::RECORDER_BUFFER)?;
    let status_in: Inbox<StageStatus> = Inbox::open(&node, ipc::STATUS, 64)?;

    // Placement is for real time. Lockstep is an offline mode (it runs as fast as the chain
    // allows): at real-time priority it would monopolise its core, so it keeps the default
    // scheduler.
    let placement = match mode {
        LoopMode::Realtime => cfg.robot_pc.placement.clone(),
        LoopMode::Lockstep => PlacementConfig::default(),
    };
    let mut children = Vec::new();
    for (stage, path) in &binaries {
        let mut cmd = Command::new(path);
        cmd.arg("--session")
            .arg(&opts.session)
            .arg("--prefix")
            .arg(&prefix)
            .arg("--mode")
            .arg(mode_arg(mode));
        let cpu = match stage {
            Stage::Plant => placement.plant_cpu,
            Stage::Estimator => placement.estimator_cpu,
            Stage::Controller => placement.controller_cpu,
        };
        if let Some(cpu) = cpu {
            cmd.arg("--cpu").arg(cpu.to_string());
        }
        cmd.arg("--rt-priority")
            .arg(placement.rt_priority.to_string());
        if placement.require_rt {
            cmd.arg("--require-rt");
        }
        if opts.null {
            cmd.arg("--null");
        }
        if let Some(d) = opts.duration_s {
            cmd.arg("--duration-s").arg(d.to_string());
        }
        if let Some(p) = opts.period_s {
            cmd.arg("--period-s").arg(p.to_string());
        }
        if let Some(s) = opts.deadline_spin_s {
            cmd.arg("--deadline-spin-s").arg(s.to_string());
        }
        cmd.arg("--controller").arg(controller_arg(cfg.controller));
        cmd.stdin(Stdio::null());
        let child = cmd
            .spawn()
            .with_context(|| format!("cannot start {}", path.display()))?;
        children.push(Child {
            stage: *stage,
            pid: child.id() as libc::pid_t,
            exited: None,
        });
        // The std handle is dropped: we reap with wait4 to read each child's CPU time.
        drop(child);
    }
    info!(
        "launched plant, estimator, controller ({}, {} mode, prefix {prefix})",
        cfg.controller.name(),
        mode_arg(mode)
    );

    let mut session = Tracker::default();
    let mut recorder = Recorder::new(&cfg);
    let mut seq = 0u64;
    let send = |order: SupervisorOrder, seq: &mut u64| {
        *seq += 1;
        let _ = orders.send(SupervisorCommand {
            seq: *seq,
            timestamp_ns: now_ns(),
            order: order as u8,
            _reserved: [0; 7],
        });
    };
    let heartbeat_ns = (cfg.robot_pc.supervisor_heartbeat_s * 1e9) as u64;
    let stage_timeout_ns = (cfg.robot_pc.stage_timeout_s * 1e9) as u64;
    let mut next_heartbeat = now_ns();
    let mut next_node_check = now_ns();
    let launched_at = now_ns();
    let mut active_since = 0u64;
    let mut ready = [false; 3];
    let mut plant_finished = false;
    let mut plant_stop: Option<PlantStop> = None;
    let mut published = Published::default();
    let mut command_counts = CommandCounts::default();
    let mut stop_commanded = false;
    let mut ctrl_c = false;

    while !session.state().is_terminal() {
        let now = now_ns();
        let timeout = Duration::from_nanos(
            next_heartbeat
                .saturating_sub(now)
                .clamp(100_000, RECORDER_PERIOD_NS),
        );
        ipc::wait_readable(&[status_in.fd()], Some(timeout))?;
        let now = now_ns();
        js_in.drain(|js| recorder.joint_state(js, now))?;
        est_in.drain(|e| recorder.estimate(e, now))?;
        cmd_in.drain(|c| recorder.command(c))?;
        let mut statuses = Vec::new();
        status_in.drain(|s| statuses.push(s))?;
        let tick = recorder.last_js.map_or(0, |j| j.tick);
        for s in statuses {
            match (Stage::from_code(s.stage), StageState::from_code(s.state)) {
                (Some(stage), Some(StageState::Ready)) => ready[stage as usize - 1] = true,
                (Some(Stage::Plant), Some(StageState::Finished)) => plant_finished = true,
                (Some(Stage::Plant), Some(StageState::ProtectiveStop)) => {
                    plant_stop = plant_stop.take().or(Some(PlantStop::from_status(&s)))
                }
                (Some(_), Some(_)) => {}
                _ => warn!(
                    "ignoring a malformed stage status: stage {} state {}",
                    s.stage, s.state
                ),
            }
        }
        if now >= next_heartbeat {
            send(SupervisorOrder::Heartbeat, &mut seq);
            next_heartbeat = now + heartbeat_ns;
        }
        // Clinician commands, answered against the session state.
        while let Some(q) = telemetry.and_then(|t| t.next_command()) {
            let payload = q
                .payload()
                .map(|p| p.to_bytes().to_vec())
                .unwrap_or_default();
            let state = session.state();
            let (accepted, reason) = match ClinicianCommand::parse(&payload) {
                Err(e) => {
                    command_counts.malformed += 1;
                    warn!("rejected a malformed clinician command: {e}");
                    (false, e)
                }
                Ok(cmd) => match (&cmd, state) {
                    (_, s) if s.is_terminal() => (false, format!("the session is over ({s:?})")),
                    (ClinicianCommand::Pause, SessionState::Active) => {
                        send(SupervisorOrder::Pause, &mut seq);
                        session.go(SessionState::Paused, TransitionReason::PauseCommanded, tick);
                        (true, "paused".into())
                    }
                    (ClinicianCommand::Pause, SessionState::Paused) => (false, "already paused".into()),
                    (ClinicianCommand::Pause, s) => (false, format!("only an active session can pause ({s:?})")),
                    (ClinicianCommand::Resume, SessionState::Paused) => {
                        send(SupervisorOrder::Resume, &mut seq);
                        recorder.resumed(now_ns());
                        session.go(SessionState::Active, TransitionReason::ResumeCommanded, tick);
                        (true, "resumed".into())
                    }
                    (ClinicianCommand::Resume, s) => (false, format!("not paused ({s:?})")),
                    (ClinicianCommand::Stop, SessionState::Active | SessionState::Paused) => {
                        stop_commanded = true;
                        session.go(SessionState::Finished, TransitionReason::StopCommanded, tick);
                        (true, "stopping: the arm is brought to rest and the session ends".into())
                    }
                    (ClinicianCommand::Stop, s) => (false, format!("no session is running ({s:?})")),
                    (ClinicianCommand::ProtectiveStop, _) => {
                        send(SupervisorOrder::ProtectiveStop, &mut seq);
                        let why = TransitionReason::ProtectiveStopCommanded;
                        let words = "protective stop commanded by a clinician".to_string();
                        session.end(SessionState::ProtectiveStop, why, tick, Outcome::ProtectiveStop, words);
                        (true, "protective stop".into())
                    }
                    (ClinicianCommand::Start { .. }, s) => (
                        false,
                        format!("session `{}` is running ({s:?}): stop it before starting another", cfg.name),
                    ),
                    (ClinicianCommand::SelectController { controller }, _) => match daemon.as_deref_mut() {
                        Some(d) => {
                            d.next_controller = Some(*controller);
                            if let Some(t) = telemetry {
                                t.update_info(|i| i.next_controller = Some(*controller));
                            }
                            (true, format!("{} will run the next session", controller.name()))
                        }
                        None => (
                            false,
                            "this robot runs the one session it was launched with (`rehab launch`); \
                             choosing the next controller needs its session daemon (`rehab serve`)"
                                .into(),
                        ),
                    },
                },
            };
            if accepted {
                command_counts.accepted += 1;
            } else {
                command_counts.rejected += 1;
            }
            let verdict = if accepted { "accepted" } else { "rejected" };
            info!(
                "clinician command {}: {verdict} ({reason})",
                String::from_utf8_lossy(&payload)
            );
            let body = serde_json::to_string(&CommandReply {
                accepted,
                reason,
                state: session.state(),
            })
            .unwrap_or_default();
            let _ = q.reply(q.key_expr().clone(), body).wait();
        }
        if let Some(t) = telemetry {
            publish_progress(
                t,
                &recorder,
                &session.transitions,
                &plant_stop,
                &mut published,
                now,
                session.state(),
            );
        }
        if session.state().is_terminal() {
            break;
        }
        // A child that exited is a failure at any point before the session ends.
        for child in children.iter_mut() {
            if let Some((status, _)) = child.poll(false) {
                let words = format!(
                    "stage `{}` (pid {}) died: {status}",
                    child.stage.name(),
                    child.pid
                );
                session.stage_failed(child.stage, StageFailure::Exited { status }, tick, words);
                break;
            }
        }
        if session.state().is_terminal() {
            break;
        }
        if now >= next_node_check {
            // Listing nodes reads the file system: every 20 ms is "within a few periods" of
            // the 50 ms stage timeout without competing with the loop (waitpid runs every 5 ms).
            next_node_check = now + 20_000_000;
            if let Some(name) = ipc::dead_nodes(&config).into_iter().next() {
                let stage = Stage::ALL
                    .into_iter()
                    .find(|s| s.name() == name)
                    .unwrap_or(Stage::Plant);
                // The process is gone too (iceoryx2 saw it first): say how it died.
                let reaped = children
                    .iter_mut()
                    .find(|c| c.stage == stage)
                    .and_then(|c| {
                        let pid = c.pid;
                        (0..20)
                            .find_map(|_| {
                                c.poll(false).or_else(|| {
                                    std::thread::sleep(Duration::from_micros(100));
                                    None
                                })
                            })
                            .map(|(status, _)| (pid, status))
                    });
                match reaped {
                    Some((pid, status)) => {
                        let words = format!(
                            "stage `{name}` (pid {pid}) died: {status}; iceoryx2 reports its node dead"
                        );
                        session.stage_failed(stage, StageFailure::Exited { status }, tick, words);
                    }
                    None => {
                        let words = format!("stage `{name}`: iceoryx2 reports its node dead");
                        session.stage_failed(stage, StageFailure::NodeDead, tick, words);
                    }
                }
                break;
            }
        }
        if termination.requested() {
            ctrl_c = true;
            session.outcome = Outcome::Interrupted;
            send(SupervisorOrder::ProtectiveStop, &mut seq);
            session.go(
                SessionState::ProtectiveStop,
                TransitionReason::Interrupted,
                tick,
            );
            break;
        }
        match session.state() {
            SessionState::Idle => {
                if ready.iter().all(|&r| r) {
                    session.go(SessionState::Ready, TransitionReason::StagesReady, 0);
                    send(SupervisorOrder::Start, &mut seq);
                    active_since = now_ns();
                    session.go(SessionState::Active, TransitionReason::StartCommanded, 0);
                } else if now - launched_at > (cfg.robot_pc.startup_timeout_s * 1e9) as u64 {
                    let stage = Stage::ALL[ready.iter().position(|r| !r).unwrap_or(0)];
                    let words = format!(
                        "stage `{}` did not report ready within {} s",
                        stage.name(),
                        cfg.robot_pc.startup_timeout_s
                    );
                    session.stage_failed(stage, StageFailure::NotReady, 0, words);
                }
            }
            SessionState::Paused => {
                // Time stands still: nothing is overdue. A stop is still seen.
                if let Some(reason) = recorder.last_js.and_then(|j| j.stop_reason()) {
                    session.plant_stopped(reason, tick);
                }
            }
            SessionState::Active => {
                if let Some(reason) = recorder.last_js.and_then(|j| j.stop_reason()) {
                    // Commands stopped coming: the plant's deadline policy acted before the
                    // stage timeout; name the stage whose output stopped.
                    match (reason, recorder.lagging(now)) {
                        // A stage whose output stopped for about the hold time is hung (the
                        // recorder sees inputs up to one drain late, so allow two drains). One
                        // whose input arrived just now is not: then the whole group froze (the
                        // plant's own tick came late too), and the stop stands as the plant's.
                        (StopReason::CommandTimeout, Some((stage, late_ms)))
                            if late_ms as f64 * 1e6 + 2.0 * RECORDER_PERIOD_NS as f64
                                >= 1e9 * cfg.limits.command_hold_time_s =>
                        {
                            let words = format!(
                                "stage `{}` is hung: its output stopped {late_ms} ms ago, and the plant stopped on the missing commands",
                                stage.name()
                            );
                            session.stage_failed(
                                stage,
                                StageFailure::Hung { late_ms },
                                tick,
                                words,
                            );
                        }
                        (StopReason::CommandTimeout, _) => {
                            let gap = recorder.recent_plant_gap_ms();
                            session.plant_stopped(reason, tick);
                            if gap as f64 >= 1e3 * cfg.limits.command_hold_time_s {
                                session.failure = Some(format!(
                                    "plant in protective stop: {reason}; no stage was behind, and the plant's own tick came {gap} ms late: the whole machine stalled"
                                ));
                            }
                        }
                        _ => session.plant_stopped(reason, tick),
                    }
                } else if plant_finished
                    && recorder.next_complete + 1 >= recorder.records.len() as u64
                {
                    session.go(
                        SessionState::Finished,
                        TransitionReason::SessionComplete,
                        tick,
                    );
                } else if plant_finished && now - recorder.last_js_ns > stage_timeout_ns {
                    // The last samples never arrived complete; end anyway, counting the gap.
                    session.go(
                        SessionState::Finished,
                        TransitionReason::SessionComplete,
                        tick,
                    );
                } else if let Some((stage, late_ms)) =
                    recorder.overdue(now, stage_timeout_ns, plant_finished)
                {
                    let words = format!(
                        "stage `{}` is hung: its output is {late_ms} ms overdue",
                        stage.name()
                    );
                    session.stage_failed(stage, StageFailure::Hung { late_ms }, tick, words);
                }
            }
            _ => {}
        }
    }
    let session_end = now_ns();

    // Make the robot safe first, then record what the plant did.
    if session.state() != SessionState::Finished || stop_commanded {
        send(SupervisorOrder::ProtectiveStop, &mut seq);
        let until = now_ns() + 100_000_000;
        while now_ns() < until {
            ipc::wait_readable(&[status_in.fd()], Some(Duration::from_millis(5)))?;
            let now = now_ns();
            js_in.drain(|js| recorder.joint_state(js, now))?;
            est_in.drain(|e| recorder.estimate(e, now))?;
            cmd_in.drain(|c| recorder.command(c))?;
            status_in.drain(|st| {
                if Stage::from_code(st.stage) == Some(Stage::Plant)
                    && StageState::from_code(st.state) == Some(StageState::ProtectiveStop)
                    && plant_stop.is_none()
                {
                    plant_stop = Some(PlantStop::from_status(&st));
                }
            })?;
            if let Some(reason) = recorder.last_js.and_then(|j| j.stop_reason()) {
                if session.state() == SessionState::Fault || ctrl_c {
                    info!("plant confirms protective stop: {reason}");
                }
                break;
            }
        }
    }
    send(SupervisorOrder::Shutdown, &mut seq);
    let deadline = now_ns() + 2_000_000_000;
    while children.iter_mut().any(|c| c.poll(false).is_none()) && now_ns() < deadline {
        send(SupervisorOrder::Shutdown, &mut seq);
        std::thread::sleep(Duration::from_millis(5));
    }
    for c in children.iter_mut() {
        if c.poll(false).is_none() {
            warn!("stage `{}` did not exit; killing it", c.stage.name());
            c.signal(libc::SIGKILL);
            c.poll(true);
        }
    }
    drop((js_in, est_in, cmd_in, status_in, orders));
    drop(services);
    drop(node);
    ipc::remove_prefix_files(&prefix);

    let wall_s = (session_end.saturating_sub(active_since.max(launched_at))) as f64 * 1e-9;
    let processes = children
        .iter()
        .map(|c| {
            let (exit, cpu) = c.exited.clone().unwrap_or_else(|| ("unknown".into(), 0.0));
            ProcessCpu {
                process: c.stage.name().into(),
                pid: c.pid as u32,
                cpu_s: cpu,
                cpu_percent_of_one_core: if wall_s > 0.0 {
                    100.0 * cpu / wall_s
                } else {
                    0.0
                },
                exit,
            }
        })
        .collect();
    let metrics = recorder.metrics.summary();
    let ticks_seen = recorder.last_js.map_or(0, |j| j.tick);
    let timing = LoopTiming {
        mode,
        rate_hz: 1.0 / cfg.control_period_s,
        latency: Percentiles::of(recorder.latencies_ns.clone()),
        ticks: ticks_seen,
        missed_ticks: recorder.missed,
        missed_fraction: if ticks_seen > 0 {
            recorder.missed as f64 / ticks_seen as f64
        } else {
            0.0
        },
        unrecorded_ticks: cfg.ticks().saturating_sub(recorder.next_complete),
    };
    let report = LaunchReport {
        session: cfg.name.clone(),
        controller: cfg.controller.name().into(),
        prefix,
        placement,
        null_stages: opts.null,
        outcome: session.outcome,
        final_state: session.state(),
        transitions: session.transitions.clone(),
        failure: session.failure.clone(),
        commands: command_counts,
        plant_stop,
        stale_nodes_cleaned: cleaned,
        robot_id,
        session_id,
        metrics,
        timing,
        processes,
        wall_s,
        out_dir: out_dir.clone(),
        telemetry: None,
    };
    let mut report = report;
    if let Some(t) = telemetry {
        publish_progress(
            t,
            &recorder,
            &report.transitions,
            &report.plant_stop,
            &mut published,
            u64::MAX,
            report.final_state,
        );
        let summary = serde_json::to_value(&report).unwrap_or_default();
        report.telemetry = Some(t.end_session(summary));
        t.update_info(|i| {
            i.state = report.final_state;
            i.session_id = None;
            i.last_outcome = Some(match &report.failure {
                Some(f) => format!("{}: {:?}, {f}", report.session_id, report.outcome),
                None => format!("{}: {:?}", report.session_id, report.outcome),
            });
        });
    }
    if let Some(l) = own_link {
        l.close(Duration::from_millis(300));
    }
    let rows = partial_len(&recorder);
    crate::report::write_samples_csv(
        &out_dir.join("ticks.csv"),
        &recorder.records[..rows],
        &recorder.parts[..rows],
    )?;
    std::fs::write(
        out_dir.join("summary.json"),
        serde_json::to_string_pretty(&report)?,
    )?;
    Ok(report)
}

/// After a failure the incomplete tail matters too: keep every tick whose JointState arrived.
fn partial_len(r: &Recorder) -> usize {
    r.parts
        .iter()
        .rposition(|&p| p & 1 != 0)
        .map_or(0, |i| i + 1)
        .min(r.records.len())
}

/// What has gone out to the clinic so far.
#[derive(Default)]
struct Published {
    samples: u64,
    transitions: usize,
    plant_stop: bool,
    next_metrics_ns: u64,
    limit_ticks: u64,
}

/// Hands the clinic what is new: completed ticks, transitions and safety events, and about
/// once a second the running metrics. Never blocks (see [`TelemetryLink::push`]).
fn publish_progress(
    t: &TelemetryLink,
    recorder: &Recorder,
    transitions: &[Transition],
    plant_stop: &Option<PlantStop>,
    p: &mut Published,
    now: u64,
    state: SessionState,
) {
    for tr in &transitions[p.transitions..] {
        t.push(Outgoing::Event(serde_json::json!({
            "type": "transition", "from": tr.from, "to": tr.to, "reason": tr.reason, "text": tr.reason.to_string(), "tick": tr.tick,
        })));
    }
    if transitions.len() > p.transitions {
        t.update_info(|i| i.state = state);
    }
    p.transitions = transitions.len();
    // Events first: a transition precedes the ticks that follow it.
    let handed_ns = now_ns();
    while p.samples < recorder.next_complete {
        let mut sample = TelemetrySample::from(&recorder.records[p.samples as usize]);
        sample.supervisor_ns = handed_ns;
        t.push(Outgoing::Sample(sample));
        p.samples += 1;
    }
    if let (Some(stop), false) = (plant_stop, p.plant_stop) {
        p.plant_stop = true;
        t.push(Outgoing::Event(serde_json::json!({ "type": "protective_stop", "tick": stop.tick, "reason": stop.reason })));
    }
    if now >= p.next_metrics_ns {
        p.next_metrics_ns = now.saturating_add(1_000_000_000);
        let m = recorder.metrics.summary();
        let limited = m.controller_limited_ticks + m.plant_limited_ticks;
        if limited > p.limit_ticks {
            t.push(Outgoing::Event(serde_json::json!({
                "type": "limit", "controller_limited_ticks": m.controller_limited_ticks, "plant_limited_ticks": m.plant_limited_ticks,
            })));
            p.limit_ticks = limited;
        }
        t.push(Outgoing::Metrics(serde_json::json!({
            "state": state, "tick": recorder.last_js.map_or(0, |j| j.tick), "missed_ticks": recorder.missed, "metrics": m,
        })));
    }
}
