//! `rehab serve`: the robot's session daemon. It stays online over Zenoh (liveliness, info,
//! commands) and runs sessions when a clinician starts them, one at a time, each through the
//! process group ([`crate::run_session`]) on the same telemetry link. Commands are answered by
//! the decision table of `rehab_common::commands`, as the supervisor answers them.
//!
//! Between sessions no stage process runs and the motors are unpowered. Commands while idle:
//! `start` (one of the session configs the daemon loaded at start-up, by name), and
//! `select_controller` (the next session's controller); pause, resume and stop are rejected
//! (nothing runs); a protective stop is accepted (the arm is already unpowered). While a
//! session runs, the supervisor answers commands against that session's state.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{anyhow, Context};
use rehab_common::commands::{CheckPlan, CommandContext, Effect};
use rehab_common::config::{validate_identifier_str, SessionConfig};
use rehab_common::session::SessionState;
use rehab_ipc::Termination;
use rehab_telemetry::wire::RobotInfo;
use rehab_telemetry::TelemetryLink;
use tracing::{error, info};

use crate::commands::judge;
use crate::plan::{DaemonState, LaunchOptions};
use crate::report::{launch_summary, CommandCounts, Outcome};
use crate::session::run_session;

/// `rehab serve`'s options: the sessions offered, the launch template, the output root.
#[derive(Debug, Clone)]
pub struct ServeOptions {
    /// Session configs the robot offers (every `*.toml` in it, loaded and validated up front).
    pub sessions_dir: PathBuf,
    /// Template of every launch (prefix, mode, duration, robot id, Zenoh endpoints); its
    /// `session` and `controller` are set per start.
    pub launch: LaunchOptions,
    /// Output root: each session writes `<out>/<session id>/`.
    pub out: PathBuf,
}

/// The offered sessions, by name, each validated.
pub fn load_sessions(dir: &std::path::Path) -> anyhow::Result<Vec<(String, PathBuf)>> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("cannot read the sessions directory {}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "toml"))
        .collect();
    files.sort();
    let mut sessions: Vec<(String, PathBuf)> = Vec::new();
    for f in files {
        let cfg = SessionConfig::load(&f)?;
        cfg.validate()?;
        if let Some((_, other)) = sessions.iter().find(|(n, _)| *n == cfg.name) {
            anyhow::bail!(
                "{}: session name `{}` is also the name of {}",
                f.display(),
                cfg.name,
                other.display()
            );
        }
        sessions.push((cfg.name.clone(), f));
    }
    if sessions.is_empty() {
        anyhow::bail!("{}: no session config (*.toml) in it", dir.display());
    }
    Ok(sessions)
}

/// Runs the robot's session daemon: offers the sessions, answers the clinician's commands,
/// runs each start as a session, until interrupted.
pub fn serve(opts: &ServeOptions) -> anyhow::Result<()> {
    let sessions = load_sessions(&opts.sessions_dir)?;
    let names: Vec<String> = sessions.iter().map(|(n, _)| n.clone()).collect();
    let (link, robot_id) = open_link(opts, &sessions, &names)?;
    let termination = Termination::install()?;
    let mut daemon = DaemonState::default();
    let mut counts = CommandCounts::default();
    info!(
        "robot `{robot_id}` online; sessions {}; waiting for clinician commands on rehab/{robot_id}/cmd (Ctrl-C ends)",
        names.join(", ")
    );
    let mut run = 0usize;
    while !termination.requested() {
        let Some(q) = link.wait_command(Duration::from_millis(100)) else {
            continue;
        };
        let ctx = CommandContext {
            running: None,
            offered: &names,
            daemon: true,
        };
        let decision = judge(&q.command, &q.text, &ctx, &mut counts);
        q.reply(&decision.reply(SessionState::Idle));
        let start = match decision.effect {
            Some(Effect::Start { session, plan }) => sessions
                .iter()
                .find(|(n, _)| *n == session)
                .map(|(_, p)| (p, plan)),
            Some(Effect::SelectController { controller }) => {
                daemon.next_controller = Some(controller);
                link.update_info(|i| i.next_controller = Some(controller.into()));
                None
            }
            // Nothing runs between sessions: the motors are unpowered, and pause, resume, stop
            // and remote guidance are rejected by the table.
            Some(Effect::Nothing | Effect::Pause | Effect::Resume | Effect::Stop)
            | Some(Effect::Teleop(_))
            | Some(Effect::ProtectiveStop)
            | None => None,
        };
        let Some((path, plan)) = start else { continue };
        run += 1;
        let mut o = opts.launch.clone();
        o.session = path.clone();
        o.robot_id = Some(robot_id.clone());
        // The plan's controller, else the one the clinician selected, else the session's.
        let selected = daemon.next_controller.take();
        if let Some(c) = plan.controller_kind().or(selected) {
            o.controller = Some(c);
        }
        if plan.duration_s.is_some() {
            o.duration_s = plan.duration_s;
        }
        o.patient_id = plan.patient_id;
        link.update_info(|i| i.next_controller = None);
        o.out = Some(opts.out.join(format!("run{run}")));
        if run_one(&o, &link, &mut daemon) == Some(Outcome::Interrupted) {
            break;
        }
    }
    info!(
        "robot `{robot_id}` going offline; commands: {} accepted, {} rejected ({} malformed)",
        counts.accepted, counts.rejected, counts.malformed
    );
    link.close(Duration::from_millis(200));
    Ok(())
}

/// Runs one started session on the daemon's link; returns how it ended, if it started.
fn run_one(o: &LaunchOptions, link: &TelemetryLink, daemon: &mut DaemonState) -> Option<Outcome> {
    let outcome = match run_session(o, Some(link), Some(daemon)) {
        Ok(report) => {
            println!("{}", launch_summary(&report));
            Some(report.outcome)
        }
        Err(e) => {
            error!("the session could not start: {e:#}");
            link.update_info(|i| {
                i.state = SessionState::Idle;
                i.last_outcome = Some(format!("could not start: {e:#}"));
            });
            None
        }
    };
    // Between sessions the robot is idle again.
    link.update_info(|i| i.state = SessionState::Idle);
    outcome
}

/// The robot's link, online for as long as the daemon runs; the robot id it is online as.
fn open_link(
    opts: &ServeOptions,
    sessions: &[(String, PathBuf)],
    names: &[String],
) -> anyhow::Result<(TelemetryLink, String)> {
    let first = SessionConfig::load(&sessions[0].1)?;
    let robot_id = opts
        .launch
        .robot_id
        .clone()
        .unwrap_or_else(|| first.robot_pc.robot_id.clone());
    validate_identifier_str(&robot_id).map_err(|rule| anyhow!("--robot-id: {rule}"))?;
    let zenoh_file = opts
        .launch
        .zenoh_config
        .clone()
        .or(first.zenoh_config_path())
        .ok_or_else(|| {
            anyhow!(
                "{}: robot_pc has no zenoh_config_file; the daemon is commanded over Zenoh",
                sessions[0].1.display()
            )
        })?;
    let zc = rehab_telemetry::zenoh_config(
        Some(&zenoh_file),
        &opts.launch.zenoh_connect,
        &opts.launch.zenoh_listen,
    )?;
    let info = RobotInfo {
        robot_id: robot_id.clone(),
        daemon: true,
        state: SessionState::Idle,
        session_id: None,
        sessions: names.to_vec(),
        next_controller: None,
        last_outcome: None,
        patient_id: None,
        controllers: crate::publish::controller_choices(),
        controller: None,
    };
    let link = TelemetryLink::start(zc, info, crate::publish::link_options(&first))?;
    Ok((link, robot_id))
}
