//! `rehab serve`: the robot's session daemon. It stays online over Zenoh (liveliness, info,
//! commands) and runs sessions when a clinician starts them, one at a time, each through the
//! process group ([`supervisor::run_session`]) on the same telemetry link.
//!
//! Between sessions no stage process runs and the motors are unpowered. Commands while idle:
//! `start` (one of the session configs the daemon loaded at start-up, by name), and
//! `select_controller` (the next session's controller); pause, resume and stop are rejected
//! (nothing runs); a protective stop is accepted (the arm is already unpowered). While a
//! session runs, the supervisor answers commands against that session's state.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{anyhow, Context};
use rehab_common::config::{validate_identifier_str, SessionConfig};
use rehab_common::session::SessionState;
use rehab_common::telemetry::{ClinicianCommand, CommandReply, RobotInfo};
use tracing::{error, info, warn};
use zenoh::Wait;

use crate::ipc::Termination;
use crate::supervisor::{self, CommandCounts, DaemonState, LaunchOptions, Outcome};
use crate::telemetry::TelemetryLink;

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

pub fn serve(opts: &ServeOptions) -> anyhow::Result<()> {
    let sessions = load_sessions(&opts.sessions_dir)?;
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
    let zc = crate::telemetry::zenoh_config(
        Some(&zenoh_file),
        &opts.launch.zenoh_connect,
        &opts.launch.zenoh_listen,
    )?;
    let names: Vec<String> = sessions.iter().map(|(n, _)| n.clone()).collect();
    let link = TelemetryLink::start(
        zc,
        RobotInfo {
            robot_id: robot_id.clone(),
            daemon: true,
            state: SessionState::Idle,
            session_id: None,
            sessions: names.clone(),
            next_controller: None,
            last_outcome: None,
        },
        first.robot_pc.telemetry_queue,
    )?;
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
        let payload = q
            .payload()
            .map(|p| p.to_bytes().to_vec())
            .unwrap_or_default();
        let mut start = None;
        let (accepted, reason, state) = match ClinicianCommand::parse(&payload) {
            Err(e) => {
                counts.malformed += 1;
                warn!("rejected a malformed clinician command: {e}");
                (false, e, SessionState::Idle)
            }
            Ok(ClinicianCommand::Start { session }) => {
                match sessions.iter().find(|(n, _)| *n == session) {
                    Some((_, path)) => {
                        start = Some(path.clone());
                        (
                            true,
                            format!("starting session `{session}`"),
                            SessionState::Ready,
                        )
                    }
                    None => (
                        false,
                        format!(
                            "unknown session `{session}`; this robot offers: {}",
                            names.join(", ")
                        ),
                        SessionState::Idle,
                    ),
                }
            }
            Ok(ClinicianCommand::SelectController { controller }) => {
                daemon.next_controller = Some(controller);
                link.update_info(|i| i.next_controller = Some(controller));
                (
                    true,
                    format!("{} will run the next session", controller.name()),
                    SessionState::Idle,
                )
            }
            Ok(ClinicianCommand::Pause | ClinicianCommand::Resume | ClinicianCommand::Stop) => (
                false,
                "no session is running (Idle)".to_string(),
                SessionState::Idle,
            ),
            Ok(ClinicianCommand::ProtectiveStop) => (
                true,
                "no session is running: the motors are unpowered".to_string(),
                SessionState::Idle,
            ),
        };
        if accepted {
            counts.accepted += 1;
        } else {
            counts.rejected += 1;
        }
        info!(
            "clinician command {}: {} ({reason})",
            String::from_utf8_lossy(&payload),
            if accepted { "accepted" } else { "rejected" }
        );
        let body = serde_json::to_string(&CommandReply {
            accepted,
            reason,
            state,
        })
        .unwrap_or_default();
        let _ = q.reply(q.key_expr().clone(), body).wait();
        drop(q);

        let Some(path) = start else { continue };
        run += 1;
        let mut o = opts.launch.clone();
        o.session = path;
        o.robot_id = Some(robot_id.clone());
        if let Some(c) = daemon.next_controller.take() {
            o.controller = Some(c);
        }
        link.update_info(|i| i.next_controller = None);
        o.out = Some(opts.out.join(format!("run{run}")));
        match supervisor::run_session(&o, Some(&link), Some(&mut daemon)) {
            Ok(report) => {
                println!("{}", crate::report::launch_summary(&report));
                if report.outcome == Outcome::Interrupted {
                    break;
                }
            }
            Err(e) => {
                error!("the session could not start: {e:#}");
                link.update_info(|i| {
                    i.state = SessionState::Idle;
                    i.last_outcome = Some(format!("could not start: {e:#}"));
                });
            }
        }
        // Between sessions the robot is idle again.
        link.update_info(|i| i.state = SessionState::Idle);
    }
    info!(
        "robot `{robot_id}` going offline; commands: {} accepted, {} rejected ({} malformed)",
        counts.accepted, counts.rejected, counts.malformed
    );
    link.close(Duration::from_millis(200));
    Ok(())
}
