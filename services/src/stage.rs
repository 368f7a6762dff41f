//! What every stage process of the loop shares: its arguments (given by the supervisor), the
//! config it loads itself, its iceoryx2 node, placement, termination and status reports.

use std::path::PathBuf;

use anyhow::Context;
use clap::Parser;
use rehab_common::config::{ControllerKind, LoopMode, SessionConfig};
use rehab_common::samples::{Stage, StageState, StageStatus, SupervisorCommand, SupervisorOrder};

use crate::ipc::{self, Inbox, Svc, Termination, Topic};

#[derive(Parser, Debug, Clone)]
pub struct StageArgs {
    /// Session file (the same the supervisor loaded).
    #[arg(long)]
    pub session: PathBuf,
    /// iceoryx2 service prefix of this group.
    #[arg(long)]
    pub prefix: String,
    #[arg(long, value_parser = parse_mode)]
    pub mode: LoopMode,
    /// Pin to this CPU.
    #[arg(long)]
    pub cpu: Option<usize>,
    /// SCHED_FIFO priority (0: default scheduler).
    #[arg(long, default_value_t = 0)]
    pub rt_priority: u8,
    #[arg(long)]
    pub require_rt: bool,
    /// Do no work (the transport's floor, for `rehab bench loop`).
    #[arg(long)]
    pub null: bool,
    /// Overrides the session's duration (the supervisor passes its own overrides on).
    #[arg(long)]
    pub duration_s: Option<f64>,
    /// Overrides the session's control period.
    #[arg(long)]
    pub period_s: Option<f64>,
    /// Overrides the session's controller.
    #[arg(long, value_parser = parse_controller)]
    pub controller: Option<ControllerKind>,
}

fn parse_controller(s: &str) -> Result<ControllerKind, String> {
    match s {
        "hipc" => Ok(ControllerKind::Hipc),
        "haipc" => Ok(ControllerKind::Haipc),
        _ => Err(format!("controller must be hipc or haipc, got {s:?}")),
    }
}

pub fn controller_arg(k: ControllerKind) -> &'static str {
    match k {
        ControllerKind::Hipc => "hipc",
        ControllerKind::Haipc => "haipc",
    }
}

/// Loads the session file and applies the launch's overrides, validating again.
pub fn load_session(
    path: &std::path::Path,
    duration_s: Option<f64>,
    period_s: Option<f64>,
) -> anyhow::Result<SessionConfig> {
    let mut cfg = SessionConfig::load(path)?;
    if let Some(d) = duration_s {
        cfg.duration_s = d;
    }
    if let Some(p) = period_s {
        cfg.control_period_s = p;
    }
    cfg.validate()?;
    Ok(cfg)
}

fn parse_mode(s: &str) -> Result<LoopMode, String> {
    match s {
        "realtime" => Ok(LoopMode::Realtime),
        "lockstep" => Ok(LoopMode::Lockstep),
        _ => Err(format!("mode must be realtime or lockstep, got {s:?}")),
    }
}

pub fn mode_arg(m: LoopMode) -> &'static str {
    match m {
        LoopMode::Realtime => "realtime",
        LoopMode::Lockstep => "lockstep",
    }
}

pub struct StageContext {
    pub stage: Stage,
    pub args: StageArgs,
    pub cfg: SessionConfig,
    pub node: iceoryx2::node::Node<Svc>,
    pub termination: Termination,
    pub status: Topic<StageStatus>,
    pub supervisor: Inbox<SupervisorCommand>,
}

pub fn init_logging() {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_target(false)
        .with_writer(std::io::stderr)
        .init();
}

impl StageContext {
    pub fn open(stage: Stage) -> anyhow::Result<StageContext> {
        let args = StageArgs::parse();
        let termination = Termination::install()?;
        let mut cfg = load_session(&args.session, args.duration_s, args.period_s)?;
        if let Some(k) = args.controller {
            cfg.controller = k;
        }
        ipc::apply_placement(args.cpu, args.rt_priority, args.require_rt)?;
        ipc::precise_timers();
        let config = ipc::group_config(&args.prefix)?;
        let node = ipc::node(&config, stage.name())?;
        let status = Topic::open(&node, ipc::STATUS)?;
        // Orders are read on the stage's own schedule (every tick, or every wait timeout):
        // the supervisor's heartbeats wake no one.
        let supervisor = Inbox::open_unwoken(&node, ipc::SUPERVISOR, 64)?;
        Ok(StageContext {
            stage,
            args,
            cfg,
            node,
            termination,
            status,
            supervisor,
        })
    }

    pub fn report(&self, state: StageState, tick: u64, detail: (u8, u8)) -> anyhow::Result<()> {
        self.status
            .send(StageStatus {
                timestamp_ns: ipc::now_ns(),
                tick,
                pid: std::process::id(),
                stage: self.stage as u8,
                state: state as u8,
                detail_code: detail.0,
                detail: detail.1,
            })
            .context("status report")
    }

    /// Drains the supervisor's orders; returns the last non-heartbeat order seen, and whether
    /// anything (a heartbeat included) arrived.
    pub fn supervisor_orders(
        &self,
        mut on_order: impl FnMut(SupervisorOrder),
    ) -> anyhow::Result<bool> {
        let mut any = false;
        self.supervisor.drain(|c| {
            any = true;
            match SupervisorOrder::from_code(c.order) {
                Some(o) => on_order(o),
                None => tracing::warn!(
                    "ignoring a supervisor command with unknown order code {}",
                    c.order
                ),
            }
        })?;
        Ok(any)
    }
}

/// Runs a stage's main and turns an error into a message and exit code 2.
pub fn exit_on_error(stage: Stage, r: anyhow::Result<()>) -> std::process::ExitCode {
    match r {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("rehab-{}: error: {e:#}", stage.name());
            std::process::ExitCode::from(2)
        }
    }
}
