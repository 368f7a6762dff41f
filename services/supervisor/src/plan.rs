//! The session plan: everything decided before the first process or service exists — the
//! launch's options, the whole config with its overrides validated again, the stage binaries,
//! the output directory, the fault test's injection — and the supervisor's side of the group's
//! shared memory ([`Group`]). The orchestration that runs a plan is [`crate::session`].

use std::path::PathBuf;

use anyhow::{anyhow, bail, Context};
use rehab_common::config::{
    validate_identifier_str, ControllerKind, LoopMode, PlacementConfig, SessionConfig,
};
use rehab_common::faults::FaultPlan;
use rehab_common::samples::{
    Estimate, JointState, Stage, StageStatus, SupervisorCommand, TorqueCommand,
};
use rehab_common::session::SessionState;
use rehab_common::teleop::log::TeleopLog;
use rehab_common::teleop::sample::{TeleopSample, TeleopVerdict};
use rehab_ipc::placement::apply_placement;
use rehab_ipc::stage::load_session;
use rehab_ipc::{self as ipc, GroupServices, Inbox, Termination, Topic};
use rehab_telemetry::wire::RobotInfo;
use rehab_telemetry::TelemetryLink;
use tracing::{info, warn};

use crate::child::{stage_binaries, StageLaunch};

/// What `rehab launch` (or the session daemon) asks of one session: the session file and the
/// overrides of its config, where its output goes, and the test-only switches.
#[derive(Debug, Clone, Default)]
pub struct LaunchOptions {
    /// The session file.
    pub session: PathBuf,
    /// Replaces the robot_pc file's iceoryx2 prefix.
    pub prefix: Option<String>,
    /// Replaces the robot_pc file's mode (real time or lockstep).
    pub mode: Option<LoopMode>,
    /// The output directory (default `out/launch-<name>`).
    pub out: Option<PathBuf>,
    /// Stages that do no work (the transport's floor).
    pub null: bool,
    /// Replaces the robot_pc file's placement.
    pub placement: Option<PlacementConfig>,
    /// Replaces the session's length, s.
    pub duration_s: Option<f64>,
    /// Replaces the control period, s.
    pub period_s: Option<f64>,
    /// Overrides robot_pc's deadline_spin_s.
    pub deadline_spin_s: Option<f64>,
    /// Replaces the session's controller.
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
    /// No telemetry, whatever the robot_pc file says.
    pub no_telemetry: bool,
    /// No recording (benchmarks of the recorder's cost only): no MCAP file, no ticks.csv.
    pub no_record: bool,
    /// No stall probes (benchmarks against their cost only).
    pub no_stall_probes: bool,
    /// Fault tests only: `STAGE=KIND[:FIELD]@TICK` (`rehab_common::faults`).
    pub inject_fault: Option<String>,
    /// The pseudonymous patient the session is for (the clinician's start), if any.
    pub patient_id: Option<String>,
    /// Replaces the session's robot_pc file (the same session through another driver).
    pub robot_pc: Option<PathBuf>,
    /// Fault tests only: arguments for the drive simulator (`--drive-fault`, `--bus-fault`).
    pub drive_sim_args: Vec<String>,
    /// Adds (or replaces) robot_pc's `[ros2]` table: the session also published to ROS 2.
    pub ros2: Option<rehab_common::config::Ros2Config>,
    /// A remote operator's command log to replay (lockstep).
    pub teleop_log: Option<PathBuf>,
}

/// What a session daemon (`rehab serve`) shares with the session it runs: the clinician may
/// choose the next session's controller while one runs.
#[derive(Debug, Clone, Default)]
pub struct DaemonState {
    /// The controller the next session runs, if a clinician chose one.
    pub next_controller: Option<ControllerKind>,
}

/// Everything decided before the first process or service exists.
pub struct SessionPlan {
    /// The whole config, the launch's overrides applied and validated again.
    pub cfg: SessionConfig,
    /// Real time or lockstep.
    pub mode: LoopMode,
    /// The iceoryx2 prefix of the group's services.
    pub prefix: String,
    /// The stages' placement: the config's in real time; lockstep is an offline mode (it runs
    /// as fast as the chain allows) and at real-time priority it would monopolise its core.
    pub placement: PlacementConfig,
    /// Each stage's binary.
    pub binaries: Vec<(Stage, PathBuf)>,
    /// Where the recording, `ticks.csv` and `summary.json` go (created).
    pub out_dir: PathBuf,
    /// The robot's id.
    pub robot_id: String,
    /// The session's id (`<name>-<start ms>`).
    pub session_id: String,
    /// The pseudonymous patient it is for, if any.
    pub patient_id: Option<String>,
    /// Wall-clock start, ms since the Unix epoch (the clinic's history orders by it).
    pub started_unix_ms: u64,
    /// SIGINT, SIGTERM and SIGHUP, installed before any thread or child (they become a
    /// controlled stop).
    pub termination: Termination,
    /// A fault test's injection: the stage and its plan (checked against the stage's output).
    pub injected_fault: Option<String>,
    fault_stage: Option<(Stage, String)>,
    /// A remote operator's command log, handed to the controller whole before the start
    /// (lockstep only: each input waits there for its tick).
    pub teleop_log: Option<TeleopLog>,
}

/// `STAGE=KIND[:FIELD]@TICK`, the plan checked against the fields of that stage's output.
fn parse_injection(text: &str) -> anyhow::Result<(Stage, String)> {
    let (stage, plan) = text
        .split_once('=')
        .ok_or_else(|| anyhow!("--inject-fault: STAGE=KIND[:FIELD]@TICK, got {text:?}"))?;
    let stage = Stage::ALL
        .into_iter()
        .find(|s| s.name() == stage)
        .ok_or_else(|| {
            anyhow!("--inject-fault: unknown stage {stage:?} (plant, estimator, controller)")
        })?;
    let checked = match stage {
        Stage::Plant => FaultPlan::parse::<JointState>(plan).map(|_| ()),
        Stage::Estimator => FaultPlan::parse::<Estimate>(plan).map(|_| ()),
        Stage::Controller => FaultPlan::parse::<TorqueCommand>(plan).map(|_| ()),
    };
    checked.map_err(|e| anyhow!("--inject-fault: {e}"))?;
    Ok((stage, plan.to_string()))
}

impl SessionPlan {
    /// Decides everything before anything starts: the config with the overrides, the prefix and
    /// patient checked, the fault plan parsed, the binaries found, the output directory made,
    /// the supervisor placed. An error starts nothing.
    pub fn prepare(opts: &LaunchOptions, link: Option<&TelemetryLink>) -> anyhow::Result<Self> {
        let cfg = configure(opts, link)?;
        let mode = cfg.robot_pc.mode;
        let prefix = opts
            .prefix
            .clone()
            .unwrap_or_else(|| cfg.robot_pc.service_prefix.clone());
        validate_identifier_str(&prefix).map_err(|rule| anyhow!("--prefix: {rule}"))?;
        if let Some(p) = &opts.patient_id {
            validate_identifier_str(p).map_err(|rule| anyhow!("--patient-id: {rule}"))?;
        }
        let fault_stage = opts
            .inject_fault
            .as_deref()
            .map(parse_injection)
            .transpose()?;
        if let Some((stage, plan)) = &fault_stage {
            warn!("FAULT TEST: stage `{}` will inject {plan}", stage.name());
        }
        let teleop_log = match &opts.teleop_log {
            None => None,
            Some(_) if mode != LoopMode::Lockstep => {
                bail!("--teleop-log: a command log replays in lockstep only (--mode lockstep)")
            }
            Some(path) => Some(TeleopLog::load(path).map_err(|e| anyhow!("--teleop-log: {e}"))?),
        };
        let binaries = stage_binaries()?;
        let out_dir = opts
            .out
            .clone()
            .unwrap_or_else(|| PathBuf::from("out").join(format!("launch-{}", cfg.name)));
        std::fs::create_dir_all(&out_dir)
            .with_context(|| format!("cannot create {}", out_dir.display()))?;
        let termination = Termination::install()?;
        // Before any thread or child exists: they inherit it (the stages then set their own).
        if mode == LoopMode::Realtime {
            if let Some(cpu) = cfg.robot_pc.placement.supervisor_cpu {
                apply_placement(Some(cpu), 0, cfg.robot_pc.placement.require_rt)?;
            }
        }
        let unix_ms = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_millis());
        Ok(SessionPlan {
            placement: match mode {
                LoopMode::Realtime => cfg.robot_pc.placement.clone(),
                LoopMode::Lockstep => PlacementConfig::default(),
            },
            mode,
            prefix,
            binaries,
            out_dir,
            robot_id: cfg.robot_pc.robot_id.clone(),
            session_id: format!("{}-{unix_ms}", cfg.name),
            patient_id: opts.patient_id.clone(),
            started_unix_ms: unix_ms as u64,
            termination,
            injected_fault: opts.inject_fault.clone(),
            fault_stage,
            teleop_log,
            cfg,
        })
    }

    /// The session's own telemetry link, unless it is off or the robot_pc file has none; or,
    /// when Zenoh cannot open, none and why.
    pub(crate) fn open_link(
        &self,
        opts: &LaunchOptions,
    ) -> anyhow::Result<(Option<TelemetryLink>, Option<String>)> {
        let file = opts.zenoh_config.clone().or(self.cfg.zenoh_config_path());
        let (false, Some(path)) = (opts.no_telemetry, file) else {
            return Ok((None, None));
        };
        let zc =
            rehab_telemetry::zenoh_config(Some(&path), &opts.zenoh_connect, &opts.zenoh_listen)?;
        let info = RobotInfo {
            robot_id: self.robot_id.clone(),
            daemon: false,
            state: SessionState::Idle,
            session_id: Some(self.session_id.clone()),
            sessions: vec![self.cfg.name.clone()],
            next_controller: None,
            last_outcome: None,
            patient_id: self.patient_id.clone(),
            controllers: crate::publish::controller_choices(),
            controller: Some(self.cfg.controller.id().to_string()),
        };
        let (link, why) =
            TelemetryLink::start_or_retry(zc, info, crate::publish::link_options(&self.cfg))?;
        Ok((Some(link), why))
    }

    pub(crate) fn stage_launch<'a>(&'a self, opts: &'a LaunchOptions) -> StageLaunch<'a> {
        StageLaunch {
            session: &opts.session,
            prefix: &self.prefix,
            mode: self.mode,
            placement: &self.placement,
            null: opts.null,
            duration_s: opts.duration_s,
            period_s: opts.period_s,
            deadline_spin_s: opts.deadline_spin_s,
            controller: self.cfg.controller,
            inject_fault: self.fault_stage.as_ref().map(|(s, p)| (*s, p.as_str())),
            robot_pc: opts.robot_pc.as_deref(),
            can_bus: None,
        }
    }
}

/// The session file with the launch's overrides, validated again.
fn configure(opts: &LaunchOptions, link: Option<&TelemetryLink>) -> anyhow::Result<SessionConfig> {
    let mut cfg = load_session(
        &opts.session,
        opts.duration_s,
        opts.period_s,
        opts.robot_pc.as_deref(),
    )?;
    if let Some(s) = opts.deadline_spin_s {
        cfg.robot_pc.deadline_spin_s = s;
        cfg.validate()?;
    }
    if let Some(p) = &opts.placement {
        cfg.robot_pc.placement = p.clone();
        cfg.validate()?;
    }
    if let Some(r) = &opts.ros2 {
        cfg.robot_pc.ros2 = Some(r.clone());
        cfg.validate()?;
    }
    if let Some(m) = opts.mode {
        cfg.robot_pc.mode = m;
    }
    if let Some(k) = opts.controller {
        cfg.controller = k;
    }
    if let Some(r) = &opts.robot_id {
        validate_identifier_str(r).map_err(|rule| anyhow!("--robot-id: {rule}"))?;
        cfg.robot_pc.robot_id = r.clone();
    }
    if let Some(l) = link {
        cfg.robot_pc.robot_id = l.robot_id.clone();
    }
    Ok(cfg)
}

/// The supervisor's side of the group's shared memory: its node, every service (kept alive for
/// the session), the orders it sends and what it records.
pub struct Group {
    /// Dead nodes of an earlier crash whose resources were cleaned.
    pub stale_cleaned: usize,
    /// The orders to the plant (and its heartbeat).
    pub orders: Topic<SupervisorCommand>,
    // The recorder is not on the control path: it drains every few ms and is never woken per
    // sample (on a 2-vCPU machine every wake-up competes with the loop).
    /// Every JointState, for the recorder.
    pub js_in: Inbox<JointState>,
    /// Every Estimate, for the recorder.
    pub est_in: Inbox<Estimate>,
    /// Every TorqueCommand, for the recorder.
    pub cmd_in: Inbox<TorqueCommand>,
    /// Every stage's status.
    pub status_in: Inbox<StageStatus>,
    /// Remote guidance to the controller.
    pub teleop: Topic<TeleopSample>,
    /// The controller's verdict on each input, for the recording and the summary.
    pub verdicts_in: Inbox<TeleopVerdict>,
    /// The group's iceoryx2 configuration (its prefix).
    pub config: ipc::GroupConfig,
    _services: GroupServices,
    _node: ipc::GroupNode,
}

impl Group {
    /// Opens the group of this prefix: cleans what dead nodes of an earlier crash left, then
    /// creates every service with explicit QoS (the stages only open them).
    pub fn open(prefix: &str) -> anyhow::Result<Group> {
        let config = ipc::group_config(prefix)?;
        let (stale, cleaned) = ipc::clean_stale(&config)?;
        if stale > 0 {
            info!("cleaned the resources of {cleaned} of {stale} dead iceoryx2 nodes left by an earlier crash");
        }
        let node = ipc::node(&config, "supervisor")?;
        let services = GroupServices::create(&node)?;
        let buffer = ipc::RECORDER_BUFFER;
        Ok(Group {
            stale_cleaned: cleaned,
            orders: Topic::open(&node, ipc::SUPERVISOR)?,
            js_in: Inbox::open_unwoken(&node, ipc::JOINT_STATE, buffer)?,
            est_in: Inbox::open_unwoken(&node, ipc::ESTIMATE, buffer)?,
            cmd_in: Inbox::open_unwoken(&node, ipc::TORQUE_COMMAND, buffer)?,
            status_in: Inbox::open(&node, ipc::STATUS, 64)?,
            teleop: Topic::open(&node, ipc::TELEOP)?,
            verdicts_in: Inbox::open_unwoken(&node, ipc::TELEOP_VERDICT, ipc::VERDICT_BUFFER)?,
            config,
            _services: services,
            _node: node,
        })
    }
}
