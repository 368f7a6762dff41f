//! One session through the process group, as named phases:
//!
//! 1. **prepare** ([`SessionPlan::prepare`], in [`crate::plan`]): load and validate the whole config with the
//!    launch's overrides, find the stage binaries, create the output directory, place the
//!    supervisor off the loop's core — nothing starts on an error;
//! 2. **telemetry**: open the Zenoh link (or use the daemon's) and announce the session;
//! 3. **group** ([`Group::open`]): clean what crashed processes of this prefix left, create
//!    every iceoryx2 service with explicit QoS (the stages only open them);
//! 4. **spawn**: plant, estimator and controller with the same config, placement, overrides;
//! 5. **watch** ([`Watch::run`]): until the session ends;
//! 6. **teardown** ([`Watch::teardown`]): make the robot safe, shut the stages down, reap them;
//! 7. **report**: the metrics, the loop's timing, each process's CPU time; the recording
//!    finished (`crate::record`), `ticks.csv` exported from it, and `summary.json`; the summary
//!    to the clinic.

use std::time::Duration;

use rehab_common::session::SessionState;
use rehab_ipc as ipc;
use rehab_telemetry::TelemetryLink;
use tracing::{info, warn};

pub use crate::plan::{DaemonState, Group, LaunchOptions, SessionPlan};
use crate::report::{LaunchReport, Outcome};
use crate::watch::Watch;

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
    daemon: Option<&mut DaemonState>,
) -> anyhow::Result<LaunchReport> {
    let plan = SessionPlan::prepare(opts, link)?;
    // A file-size limit (RLIMIT_FSIZE) or a full disk fails the recording's writes (EFBIG,
    // ENOSPC) and makes the record incomplete; it must not kill the supervisor (SIGXFSZ).
    // SAFETY: setting a signal's disposition to "ignore" has no handler to be unsafe.
    unsafe { libc::signal(libc::SIGXFSZ, libc::SIG_IGN) };
    let recovered = crate::record::recover_leftovers(&plan.out_dir);
    let recording = match opts.no_record {
        false => Some(crate::record::start(&plan, opts.null)?),
        true => None,
    };
    // A bad Zenoh config is an error up front; a Zenoh that cannot open (its port taken, the
    // router unreachable, credentials refused) is not: the loop never depends on telemetry,
    // so the session runs and is recorded here, the report says why, and the link keeps
    // trying to open (what it notes is recorded as the session's events).
    let (own_link, telemetry_error) = match link {
        None => plan.open_link(opts)?,
        Some(_) => (None, None),
    };
    let telemetry = link.or(own_link.as_ref());
    if let Some(t) = telemetry {
        t.begin(&plan.session_id, plan.cfg.control_period_s);
        t.update_info(|i| {
            i.state = SessionState::Active;
            i.session_id = Some(plan.session_id.clone());
            i.patient_id = plan.patient_id.clone();
            i.controller = Some(plan.cfg.controller.id().to_string());
        });
    }
    // The machine's stalls, measured over the whole session on every CPU: the evidence a
    // stall diagnosis (and a test's retry) may cite for a window.
    let probes = (!opts.no_stall_probes).then(crate::stall_probe::StallProbes::start_on_every_cpu);
    let group = Group::open(&plan.prefix)?;
    let bench = match crate::drive_bench::needed(&plan.cfg) {
        true => Some(crate::drive_bench::DriveBench::start(
            &plan.cfg,
            opts,
            &plan.out_dir,
        )?),
        false => None,
    };
    let mut stages = plan.stage_launch(opts);
    stages.can_bus = bench.as_ref().map(|b| b.addr);
    let children = stages.spawn_all(&plan.binaries)?;
    info!(
        "launched plant, estimator, controller ({}, {} mode, prefix {})",
        plan.cfg.controller.name(),
        ipc::stage::mode_arg(plan.mode),
        plan.prefix
    );
    let mut watch = Watch::new(&plan, &group, children, telemetry, daemon);
    if let Some(r) = recording {
        watch.record_to(r);
    }
    watch.run()?;
    let session_end = ipc::now_ns();
    watch.teardown()?;
    let mut report = watch.report(&plan, opts.null, group.stale_cleaned, session_end);
    report.drive_bus = bench.and_then(|b| b.stop());
    report.machine_stalls = probes.map(|p| p.stop());
    report.telemetry_error = telemetry_error;
    report.recovered = recovered;
    report.ended_unix_ms = crate::report::unix_ms();
    let mut records = watch.into_records();
    drop(group);
    ipc::remove_prefix_files(&plan.prefix);
    if let Some(recording) = records.recording.take() {
        crate::record::finish(recording, &mut report);
    }
    // Before the summary goes out: the clinic stores exactly what summary.json holds.
    report.supervisor_peak_rss_kib = crate::report::peak_rss_kib();
    if let Some(t) = telemetry {
        report.telemetry = Some(crate::publish::end_session(t, &report));
    }
    if let Some(l) = own_link {
        l.close(Duration::from_millis(300));
    }
    write_summary(&mut report, &plan.out_dir.join("summary.json"));
    Ok(report)
}

/// `summary.json`, whole or not at all. A disk that cannot take it (full) does not lose the
/// report: it is printed and was published; a session that finished is then "record
/// incomplete" (exit code 5), and the reason is in the report.
fn write_summary(report: &mut LaunchReport, path: &std::path::Path) {
    let text = serde_json::to_string_pretty(&*report).unwrap_or_default();
    if let Err(e) = rehab_recording::export::write_whole(path, text.as_bytes()) {
        let why = format!("the session's summary was not stored: {e:#}");
        warn!("{why}");
        if report.outcome == Outcome::Finished {
            report.outcome = Outcome::RecordIncomplete;
            report.failure = Some(why);
        }
    }
}
