//! The session's recording as the supervisor runs it (`rehab_recording`): started before any
//! stage, fed every sample as the recorder drains it, finished with the summary once the
//! stages are down; `ticks.csv` is then exported from the file (one source of truth).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::Context;
use rehab_recording::recover::{recover_dir, Recovered};
use rehab_recording::CONFIG_ATTACHMENT;
use rehab_recording::{RecordOutcome, Recording, RecordingStart};
use tracing::{info, warn};

use crate::plan::SessionPlan;
use crate::report::{LaunchReport, Outcome};

/// The session's file in its output directory.
pub fn recording_path(plan: &SessionPlan) -> PathBuf {
    plan.out_dir.join(format!("{}.mcap", plan.session_id))
}

/// Recovers what a crashed session left in the output directory (a `.mcap.part`).
pub fn recover_leftovers(out_dir: &Path) -> Vec<Recovered> {
    recover_dir(out_dir)
        .into_iter()
        .filter_map(|r| match r {
            Ok(r) => {
                info!(
                    "recovered {} from a crashed session: {} messages, up to tick {:?}",
                    r.to.display(),
                    r.messages,
                    r.last_tick
                );
                Some(r)
            }
            Err(e) => {
                warn!("could not recover a crashed session's recording: {e:#}");
                None
            }
        })
        .collect()
}

/// Opens the session's recording: the config attached (exact, and as text), the session's
/// identity as metadata.
pub fn start(plan: &SessionPlan, null_stages: bool) -> anyhow::Result<Recording> {
    let cfg = &plan.cfg;
    let mut attachments = vec![
        (
            CONFIG_ATTACHMENT.to_string(),
            "application/octet-stream".to_string(),
            postcard::to_allocvec(cfg).context("encoding the session config")?,
        ),
        (
            "session_config.json".to_string(),
            "application/json".to_string(),
            serde_json::to_vec_pretty(cfg)?,
        ),
    ];
    let s = &cfg.sources;
    for path in [&s.session, &s.robot, &s.controllers, &s.limits, &s.robot_pc] {
        if let Ok(bytes) = std::fs::read(path) {
            let name = path
                .file_name()
                .map_or("config.toml".into(), |n| n.to_string_lossy().into_owned());
            attachments.push((name, "application/toml".to_string(), bytes));
        }
    }
    let metadata = BTreeMap::from([
        ("robot_id".to_string(), plan.robot_id.clone()),
        ("session_id".to_string(), plan.session_id.clone()),
        ("session".to_string(), cfg.name.clone()),
        (
            "patient_id".to_string(),
            plan.patient_id.clone().unwrap_or_default(),
        ),
        ("controller".to_string(), cfg.controller.name().to_string()),
        ("controller_id".to_string(), cfg.controller.id().to_string()),
        // What the command's two state fields hold for this controller (its registry entry).
        (
            "torque_command.d_hat".to_string(),
            cfg.controller.entry().state_names[0].to_string(),
        ),
        (
            "torque_command.k_hat".to_string(),
            cfg.controller.entry().state_names[1].to_string(),
        ),
        (
            "mode".to_string(),
            rehab_ipc::stage::mode_arg(plan.mode).to_string(),
        ),
        (
            "control_period_s".to_string(),
            cfg.control_period_s.to_string(),
        ),
        ("null_stages".to_string(), null_stages.to_string()),
        (
            "injected_fault".to_string(),
            plan.injected_fault.clone().unwrap_or_default(),
        ),
    ]);
    let path = recording_path(plan);
    Recording::create(RecordingStart {
        path: path.clone(),
        attachments,
        metadata,
        link_lengths_m: [cfg.robot.link1_length_m, cfg.robot.link2_length_m],
        tf_every_ticks: ((0.02 / cfg.control_period_s).round() as u64).max(1),
        // 4 s of samples at 1 kHz: a disk that stalls that long makes the record incomplete.
        queue_len: 1 << 14,
        flush_every: Duration::from_millis(500),
    })
    .with_context(|| format!("cannot start the session's recording {}", path.display()))
}

/// Finishes the recording with the report as its summary, writes `ticks.csv` from it, and
/// makes an otherwise finished session "record incomplete" when samples were lost.
pub fn finish(recording: Recording, report: &mut LaunchReport) {
    let summary = BTreeMap::from([(
        "summary_json".to_string(),
        serde_json::to_string(&*report).unwrap_or_default(),
    )]);
    let outcome: RecordOutcome = recording.finish(summary);
    if !outcome.complete {
        let why = format!(
            "record incomplete: {} message(s) dropped{}; the file is readable up to the failure",
            outcome.messages_dropped,
            outcome
                .error
                .as_ref()
                .map_or(String::new(), |e| format!(", {e}"))
        );
        warn!("{why}");
        if report.outcome == Outcome::Finished {
            report.outcome = Outcome::RecordIncomplete;
            report.failure = Some(why);
        }
    }
    let csv = report.out_dir.join("ticks.csv");
    let exported = rehab_recording::RecordingFile::open(&outcome.path)
        .and_then(|f| rehab_recording::export::write_ticks_csv(&f, &csv));
    if let Err(e) = exported {
        let why = format!(
            "ticks.csv not written from {}: {e:#}",
            outcome.path.display()
        );
        warn!("{why}");
        if report.outcome == Outcome::Finished {
            report.outcome = Outcome::RecordIncomplete;
            report.failure = Some(why);
        }
    }
    report.recording = Some(outcome);
}
