//! What a launch reports: how it ended ([`Outcome`], the exit code), the session's metrics,
//! the loop's timing, each process's CPU time; printed ([`launch_summary`]) and written as
//! `summary.json`, beside every tick in `ticks.csv`.

use std::fmt::Write as _;
use std::path::PathBuf;

use hdrhistogram::Histogram;
use rehab_common::commands::Decision;
use rehab_common::config::{LoopMode, PlacementConfig};
use rehab_common::metrics::SessionMetrics;
use rehab_common::safety::StopReason;
use rehab_common::samples::{Stage, StageStatus};
use rehab_common::session::{SessionState, Transition};
use rehab_telemetry::TelemetryStats;
use serde::Serialize;

use crate::child::Child;

/// How the launch ended, as an exit code: 0 finished; 3 a stage failed; 4 protective stop;
/// 130 interrupted.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum Outcome {
    /// The session ran to its end (exit code 0).
    Finished,
    /// A stage died or hung (exit code 3).
    StageFailed,
    /// The plant entered protective stop (exit code 4).
    ProtectiveStop,
    /// The supervisor was interrupted (Ctrl-C, SIGTERM, SIGHUP; exit code 130).
    Interrupted,
    /// The session ran to its end, but its recording lost samples (the disk full or too
    /// slow): what was written stays readable.
    RecordIncomplete,
}

impl Outcome {
    /// The launch's exit code (0, 3, 4, 5 or 130).
    pub fn exit_code(self) -> u8 {
        match self {
            Outcome::Finished => 0,
            Outcome::StageFailed => 3,
            Outcome::ProtectiveStop => 4,
            Outcome::Interrupted => 130,
            Outcome::RecordIncomplete => 5,
        }
    }
}

/// Latency percentiles, µs (from an HDR histogram: 3 significant digits).
#[derive(Debug, Clone, Serialize, schemars::JsonSchema)]
pub struct Percentiles {
    /// Latencies counted.
    pub count: usize,
    /// The median, µs.
    pub p50_us: f64,
    /// The 99th percentile, µs.
    pub p99_us: f64,
    /// The 99.9th percentile, µs.
    pub p999_us: f64,
    /// The largest, µs.
    pub max_us: f64,
}

/// Latencies in ns, 1 ns to 100 s at 3 significant digits, in fixed memory whatever the
/// session's length.
#[derive(Debug, Clone)]
pub struct LatencyHistogram(Histogram<u64>);

impl Default for LatencyHistogram {
    fn default() -> Self {
        LatencyHistogram::new()
    }
}

impl LatencyHistogram {
    /// An empty histogram.
    pub fn new() -> LatencyHistogram {
        LatencyHistogram(
            Histogram::new_with_bounds(1, 100_000_000_000, 3).expect("valid histogram bounds"),
        )
    }

    /// Records one latency (clamped into the histogram's range).
    pub fn record(&mut self, ns: u64) {
        self.0.saturating_record(ns.max(1));
    }

    /// Latencies recorded.
    pub fn len(&self) -> u64 {
        self.0.len()
    }

    /// Whether none was recorded.
    pub fn is_empty(&self) -> bool {
        self.0.is_empty()
    }

    /// The percentiles of what was recorded.
    pub fn percentiles(&self) -> Percentiles {
        let h = &self.0;
        let us = |ns: u64| ns as f64 / 1e3;
        let at = |q: f64| {
            if h.is_empty() {
                0.0
            } else {
                us(h.value_at_quantile(q))
            }
        };
        Percentiles {
            count: h.len() as usize,
            p50_us: at(0.5),
            p99_us: at(0.99),
            p999_us: at(0.999),
            max_us: if h.is_empty() { 0.0 } else { us(h.max()) },
        }
    }
}

impl Percentiles {
    /// The percentiles of a set of latencies in ns.
    pub fn of(ns: impl IntoIterator<Item = u64>) -> Percentiles {
        let mut h = LatencyHistogram::new();
        for v in ns {
            h.record(v);
        }
        h.percentiles()
    }
}

/// How the loop kept time over the session.
#[derive(Debug, Clone, Serialize, schemars::JsonSchema)]
pub struct LoopTiming {
    /// Real time or lockstep.
    pub mode: LoopMode,
    /// The control rate 1/Δt, Hz.
    pub rate_hz: f64,
    /// Sensor-to-command latency: plant publishes JointState k → plant receives TorqueCommand k.
    pub latency: Percentiles,
    /// Ticks the recorder saw.
    pub ticks: u64,
    /// Ticks whose command was held, or periods the plant lost to an overrun.
    pub missed_ticks: u64,
    /// Missed ticks of the periods the session spanned (its ticks and the periods the plant
    /// lost to overruns).
    pub missed_fraction: f64,
    /// Periods the plant's own loop lost waking late (counted in `missed_ticks`): the machine
    /// stalled the plant, which re-anchored its tick clock.
    pub plant_overrun_ticks: u64,
    /// Ticks the recorder did not see complete (its buffer overflowed or the run ended early).
    pub unrecorded_ticks: u64,
    /// The share of the plant's CPU the hypervisor ran something else on during the session
    /// (steal time, `/proc/stat`): no process of ours, at any priority, gets that time back.
    /// At or above [`NOISY_PLATFORM_STEAL`] the report names the platform as the cause of
    /// missed ticks. `None`: the plant not pinned, or no steal reported.
    pub loop_cpu_steal_fraction: Option<f64>,
}

/// Steal on the loop's CPU from which the report says the platform cannot hold real-time
/// deadlines: 1 % of the CPU taken in slices of milliseconds misses ticks whatever we do.
pub const NOISY_PLATFORM_STEAL: f64 = 0.01;

impl LoopTiming {
    /// The platform's own diagnosis: the hypervisor took at least [`NOISY_PLATFORM_STEAL`] of
    /// the loop's CPU.
    pub fn noisy_platform(&self) -> bool {
        self.loop_cpu_steal_fraction
            .is_some_and(|f| f >= NOISY_PLATFORM_STEAL)
    }
}

/// When and why the plant entered protective stop, as it reported it.
#[derive(Debug, Clone, Serialize, schemars::JsonSchema)]
pub struct PlantStop {
    /// The tick.
    pub tick: u64,
    /// CLOCK_MONOTONIC, ns.
    pub timestamp_ns: u64,
    /// Why, in words (the stop reason's).
    pub reason: String,
}

/// Clinician commands the session answered.
#[derive(Debug, Clone, Default, Serialize, schemars::JsonSchema)]
pub struct CommandCounts {
    /// Commands taken.
    pub accepted: u64,
    /// Commands refused (the malformed among them).
    pub rejected: u64,
    /// Rejected because they were not a command at all.
    pub malformed: u64,
}

impl CommandCounts {
    /// Counts an answer (malformed ones are counted where they are parsed).
    pub fn count(&mut self, d: &Decision) {
        if d.accepted() {
            self.accepted += 1;
        } else {
            self.rejected += 1;
        }
    }
}

impl PlantStop {
    /// The stop a plant's status reports.
    pub fn from_status(s: &StageStatus) -> PlantStop {
        PlantStop {
            tick: s.tick,
            timestamp_ns: s.timestamp_ns,
            reason: StopReason::decode(s.detail_code, s.detail, s.detail_word)
                .map(|r| r.to_string())
                .unwrap_or_default(),
        }
    }
}

impl ProcessCpu {
    /// A stage process's account at its end: its CPU time over the session's wall time `wall_s`.
    pub fn of(c: &Child, wall_s: f64) -> ProcessCpu {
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
            scheduling: c.scheduling.clone(),
        }
    }
}

/// A stage process's account.
#[derive(Debug, Clone, Serialize, schemars::JsonSchema)]
pub struct ProcessCpu {
    /// The stage (`plant`, `estimator`, `controller`).
    pub process: String,
    /// Its process id.
    pub pid: u32,
    /// Its CPU time, user and system, s.
    pub cpu_s: f64,
    /// CPU time over the wall time of the session, % of one core.
    pub cpu_percent_of_one_core: f64,
    /// How it exited (`exit code 0`, `killed by signal …`, or `unknown`).
    pub exit: String,
    /// What the kernel ran it at once the session started (`/proc`), not what was asked.
    pub scheduling: Option<crate::child::Scheduling>,
}

/// What a launch reports and writes as `summary.json` (its JSON Schema is the robot's
/// `SessionSummary` schema).
#[derive(Debug, Clone, Serialize, schemars::JsonSchema)]
pub struct LaunchReport {
    /// The drive simulator's account of the bus, where the session ran through it
    /// (`drive-sim.json`: frames, bits, load, injected faults).
    pub drive_bus: Option<serde_json::Value>,
    /// The machine's own stalls over the session, by the probes at SCHED_FIFO 99 on every CPU
    /// (`crate::stall_probe`): each wake-up 300 µs or more late, with its time.
    pub machine_stalls: Option<crate::stall_probe::StallReport>,
    /// The session config's name.
    pub session: String,
    /// The controller's name.
    pub controller: String,
    /// The iceoryx2 prefix of the group's services.
    pub prefix: String,
    /// Where the processes ran (CPUs, priorities).
    pub placement: PlacementConfig,
    /// Stages that did no work (the transport's floor, `rehab bench loop`).
    pub null_stages: bool,
    /// How it ended.
    pub outcome: Outcome,
    /// The session's last state.
    pub final_state: SessionState,
    /// Every transition of the session's state, in order.
    pub transitions: Vec<Transition>,
    /// Why it failed, in words, if it did.
    pub failure: Option<String>,
    /// Clinician commands answered.
    pub commands: CommandCounts,
    /// When and why the plant entered protective stop, as it reported it.
    pub plant_stop: Option<PlantStop>,
    /// Dead iceoryx2 nodes of an earlier crash whose resources were cleaned at the start.
    pub stale_nodes_cleaned: usize,
    /// The robot's id.
    pub robot_id: String,
    /// The session's id (`<name>-<start ms>`).
    pub session_id: String,
    /// The pseudonymous patient the session was for, if any.
    pub patient_id: Option<String>,
    /// Wall-clock start and end, ms since the Unix epoch.
    pub started_unix_ms: u64,
    /// The end, ms since the Unix epoch.
    pub ended_unix_ms: u64,
    /// The session's planned length (its config's, or the plan's).
    pub duration_s: f64,
    /// The session's metrics, as the in-process simulation computes them.
    pub metrics: SessionMetrics,
    /// How the loop kept time.
    pub timing: LoopTiming,
    /// Each stage process's CPU time and exit.
    pub processes: Vec<ProcessCpu>,
    /// The session's wall time, s.
    pub wall_s: f64,
    /// Where its recording, `ticks.csv` and `summary.json` went.
    pub out_dir: PathBuf,
    /// What the Zenoh side published (None: telemetry off).
    pub telemetry: Option<TelemetryStats>,
    /// Why the session had no telemetry although it was configured (Zenoh could not open).
    pub telemetry_error: Option<String>,
    /// What the telemetry link noted about its connection during the session (offline at
    /// the start, lost, reconnected), in order; also events in the recording.
    pub telemetry_notes: Vec<String>,
    /// The stage at fault, where the supervisor or the plant's stop reason names one.
    pub culprit: Option<Stage>,
    /// The supervisor diagnosed the machine, not a stage, as what stopped the loop (a stage
    /// starved of CPU at its real-time priority, or the plant's own tick late). Tests retry
    /// such a session once, visibly; nothing else.
    pub machine_stall: bool,
    /// Commands the plant received out of sequence (its counts in its last JointState).
    pub commands_out_of_sequence: SequenceCounts,
    /// A fault test's injection (`--inject-fault`), if any: never in a therapy session.
    pub injected_fault: Option<String>,
    /// The session's MCAP file: where, whether complete, its size (None before it ended).
    pub recording: Option<rehab_recording::RecordOutcome>,
    /// A recording a crashed earlier session left in this directory, recovered at launch.
    pub recovered: Vec<rehab_recording::recover::Recovered>,
    /// The supervisor's peak resident memory (VmHWM) when the session's files were written,
    /// KiB: bounded whatever the session's length.
    pub supervisor_peak_rss_kib: u64,
    /// The outcome measures therapists report, per movement and for the session.
    pub outcomes: rehab_common::outcomes::OutcomeSummary,
    /// Remote guidance over the session (TELEOP.md T10).
    pub teleop: TeleopSummary,
}

/// The `teleop` section: what the recorded commands show, and the supervisor's own counts.
#[derive(Debug, Clone, Default, Serialize, schemars::JsonSchema)]
pub struct TeleopSummary {
    /// Whether this robot allowed remote guidance.
    pub remote_guidance_allowed: bool,
    /// From the controller's commands, tick by tick.
    #[serde(flatten)]
    pub ticks: rehab_common::teleop::tally::TeleopTally,
    /// Leases granted (takeovers included).
    pub leases_granted: u64,
    /// Leases lost by expiry.
    pub leases_expired: u64,
    /// Lease requests refused.
    pub leases_refused: u64,
    /// Operator commands the supervisor passed to the controller (which judged each).
    pub commands_forwarded: u64,
    /// Operator commands dropped at the link (the supervisor did not take them in time).
    pub commands_dropped_at_link: u64,
    /// The controller's verdicts: applied, noted, refused by reason, latency per hop.
    #[serde(flatten)]
    pub verdicts: crate::verdicts::VerdictCounts,
}

/// The recording, the outcome measures, the supervisor's memory and any recovery, in lines.
fn recording_lines(r: &LaunchReport) -> String {
    let mut s = String::new();
    match &r.recording {
        Some(rec) => {
            let _ = writeln!(
                s,
                "  recording: {} ({}, {:.1} MiB, {} messages{}{})",
                rec.path.display(),
                if rec.complete {
                    "complete"
                } else {
                    "INCOMPLETE"
                },
                rec.bytes as f64 / (1024.0 * 1024.0),
                rec.messages_written,
                match rec.messages_dropped {
                    0 => String::new(),
                    n => format!(", {n} dropped"),
                },
                rec.error
                    .as_ref()
                    .map_or(String::new(), |e| format!(": {e}"))
            );
        }
        None => {
            let _ = writeln!(s, "  recording: none");
        }
    }
    s.push_str(&outcome_lines(&r.outcomes));
    let _ = writeln!(
        s,
        "  supervisor peak resident memory {:.1} MiB",
        r.supervisor_peak_rss_kib as f64 / 1024.0
    );
    for rec in &r.recovered {
        let _ = writeln!(
            s,
            "  recovered an earlier session's recording: {} ({} messages)",
            rec.to.display(),
            rec.messages
        );
    }
    s
}

/// The outcome measures in a few lines: the session's, then each movement's smoothness and
/// assistance.
pub fn outcome_lines(o: &rehab_common::outcomes::OutcomeSummary) -> String {
    let mut s = String::new();
    let Some(m) = &o.session else {
        return s;
    };
    let _ = writeln!(
        s,
        "  outcome: {} movement(s), active {:.1} s; ROM {:.1}° / {:.1}°, workspace {:.1} cm², path ratio {:.3}, tracking error {:.1} mm (RMS {:.1}); robot's share of the positive work {:.0} % ({:.3} J robot, {:.3} J patient; the robot braked {:.3} J)",
        o.repetitions,
        o.active_time_s,
        m.range_of_motion_rad[0].to_degrees(),
        m.range_of_motion_rad[1].to_degrees(),
        m.workspace_area_m2 * 1e4,
        m.path_length_ratio,
        m.tracking_error_mean_m * 1e3,
        m.tracking_error_rms_m * 1e3,
        100.0 * m.robot_work_share,
        m.robot_positive_work_j,
        m.patient_positive_work_j,
        m.robot_braking_work_j
    );
    for mv in &o.movements {
        let _ = writeln!(
            s,
            "    movement {}: {:.1} s, SPARC {:.3}, LDLJ {:.2}, {} speed peak(s), peak {:.3} m/s, robot share {:.0} %",
            mv.index + 1,
            mv.movement_time_s,
            mv.sparc,
            mv.ldlj,
            mv.speed_peaks,
            mv.peak_speed_m_per_s,
            100.0 * mv.robot_work_share
        );
    }
    s
}

/// The wall clock, ms since the Unix epoch.
pub fn unix_ms() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as u64)
}

/// This process's peak resident set (VmHWM), KiB (0 where /proc does not say).
pub fn peak_rss_kib() -> u64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find_map(|l| l.strip_prefix("VmHWM:"))
                .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        })
        .unwrap_or(0)
}

/// Commands out of sequence, as the plant counted them.
#[derive(Debug, Clone, Copy, Default, Serialize, schemars::JsonSchema)]
pub struct SequenceCounts {
    /// Late (for a tick already past): dropped.
    pub stale: u32,
    /// A second one for the tick: protective stop.
    pub duplicate: u32,
    /// For a tick not yet published: protective stop.
    pub future: u32,
}

/// The loop's timing, the platform's noise and the placement, for the closing report.
fn timing_lines(r: &LaunchReport) -> String {
    let t = &r.timing;
    let mut s = String::new();
    let _ = writeln!(s, "  loop at {:.0} Hz: sensor-to-command latency p50 {:.1} µs, p99 {:.1} µs, p99.9 {:.1} µs, max {:.1} µs ({} samples)",
        t.rate_hz, t.latency.p50_us, t.latency.p99_us, t.latency.p999_us, t.latency.max_us, t.latency.count);
    let _ = writeln!(
        s,
        "  missed ticks {} of {} ({:.3} %; {} of them periods the plant itself lost to overruns), unrecorded {}",
        t.missed_ticks,
        t.ticks,
        100.0 * t.missed_fraction,
        t.plant_overrun_ticks,
        t.unrecorded_ticks
    );
    if let (Some(f), Some(cpu)) = (t.loop_cpu_steal_fraction, r.placement.plant_cpu) {
        let verdict = match t.noisy_platform() {
            true => ": this platform cannot hold real-time deadlines (a virtual machine's host is busy), missed ticks are its",
            false => "",
        };
        let _ = writeln!(
            s,
            "  the hypervisor took {:.2} % of CPU {cpu} (steal time){verdict}",
            100.0 * f
        );
    }
    if let Some(m) = &r.machine_stalls {
        let per_cpu: Vec<String> = m
            .cpus
            .iter()
            .zip(m.count.iter().zip(&m.worst_us))
            .map(|(cpu, (n, w))| format!("CPU {cpu} {n} (worst {:.1} ms)", w / 1e3))
            .collect();
        let cost_ms: f64 = m.cpu_s.iter().sum::<f64>() * 1e3;
        let probe = match m.realtime {
            true => "",
            false => " — the probes did not get SCHED_FIFO 99: not evidence",
        };
        let _ = writeln!(
            s,
            "  the machine stalled the probes {:.0} µs or more: {}{probe} (the probes' CPU: {cost_ms:.1} ms in all)",
            m.threshold_us,
            per_cpu.join(", ")
        );
    }
    let p = &r.placement;
    let _ = writeln!(s, "  placement: plant CPU {:?}, estimator CPU {:?}, controller CPU {:?}, SCHED_FIFO priority {}",
        p.plant_cpu, p.estimator_cpu, p.controller_cpu, p.rt_priority);
    let _ = writeln!(
        s,
        "  the plant at SCHED_FIFO priority {}, above the other stages",
        p.plant_rt_priority
    );
    s
}

/// The supervisor's closing report: the session's metrics (as `rehab sim` computes them),
/// the loop's timing and each process's CPU time.
/// The JSON Schema of a session's summary (the report as published, with the link's
/// statistics), generated from its types.
pub fn summary_schema() -> String {
    serde_json::to_string_pretty(&schemars::schema_for!(LaunchReport)).unwrap_or_default()
}

/// The report in words, as `rehab launch` prints it.
pub fn launch_summary(r: &LaunchReport) -> String {
    let m = &r.metrics;
    let t = &r.timing;
    let mut s = String::new();
    let _ = writeln!(
        s,
        "Session `{}` with {} through the process group (prefix {}, {:?} mode{})",
        r.session,
        r.controller,
        r.prefix,
        t.mode,
        if r.null_stages { ", null stages" } else { "" }
    );
    if let Some(p) = &r.patient_id {
        let _ = writeln!(s, "  for patient {p}");
    }
    let _ = writeln!(
        s,
        "  outcome: {:?} — final state {:?}{}",
        r.outcome,
        r.final_state,
        r.failure
            .as_ref()
            .map(|f| format!(": {f}"))
            .unwrap_or_default()
    );
    for tr in &r.transitions {
        let _ = writeln!(
            s,
            "    tick {:>6}: {:?} → {:?} ({})",
            tr.tick, tr.from, tr.to, tr.reason
        );
    }
    let _ = writeln!(s, "  metrics over {} ticks: control τ SAE {:.4} N·m·s, contact-τ error SAE {:.4} N·m·s, end-point error SAE {:.5} m·s (vs θ_d), {:.5} m·s (vs θ_r)",
        m.ticks, m.control_torque.sae, m.contact_torque_error.sae, m.endpoint_error_desired.sae, m.endpoint_error_reference.sae);
    let _ = writeln!(
        s,
        "  peak |τ| {:.3} / {:.3} N·m, work {:.4} J; {}",
        m.peak_torque_nm[0],
        m.peak_torque_nm[1],
        m.mechanical_work_j,
        m.limits_line()
    );
    s.push_str(&timing_lines(r));
    for c in &r.processes {
        let _ = writeln!(
            s,
            "  {:<10} pid {:>7}: CPU {:.3} s ({:.1} % of one core), {}",
            c.process, c.pid, c.cpu_s, c.cpu_percent_of_one_core, c.exit
        );
    }
    if let Some(e) = &r.telemetry_error {
        let _ = writeln!(
            s,
            "  telemetry: offline at the start (the session ran regardless): {e}"
        );
    }
    for n in &r.telemetry_notes {
        let _ = writeln!(s, "  {n}");
    }
    s.push_str(&recording_lines(r));
    let _ = writeln!(
        s,
        "  samples: {}/ticks.csv, report: {}/summary.json",
        r.out_dir.display(),
        r.out_dir.display()
    );
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_of_a_known_distribution() {
        // 1..=1000 µs: p50 500, p99 990, p99.9 999, max 1000 (within the histogram's 0.1 %).
        let p = Percentiles::of((1..=1000u64).map(|us| us * 1000));
        assert_eq!(p.count, 1000);
        for (got, want) in [
            (p.p50_us, 500.0),
            (p.p99_us, 990.0),
            (p.p999_us, 999.0),
            (p.max_us, 1000.0),
        ] {
            assert!((got - want).abs() <= want * 1e-3, "{got} vs {want}");
        }
        let empty = Percentiles::of([]);
        assert_eq!((empty.count, empty.p99_us, empty.max_us), (0, 0.0, 0.0));
        // One outlier shows in the maximum, not in the median.
        let p = Percentiles::of((0..999).map(|_| 40_000).chain([5_000_000]));
        assert!((p.p50_us - 40.0).abs() < 0.1 && (p.max_us - 5000.0).abs() < 5.0);
    }

    /// The summary's schema is the report's: every field it serializes is a property, the
    /// ones always present are required, and the nested types are defined, not left open.
    #[test]
    fn the_summary_schema_describes_the_report_field_by_field() {
        let schema: serde_json::Value = serde_json::from_str(&summary_schema()).unwrap();
        let props = schema["properties"].as_object().unwrap();
        for field in [
            "session_id",
            "outcome",
            "timing",
            "metrics",
            "telemetry",
            "outcomes",
        ] {
            assert!(props.contains_key(field), "{field} in {props:?}");
        }
        let required: Vec<&str> = schema["required"]
            .as_array()
            .unwrap()
            .iter()
            .filter_map(|v| v.as_str())
            .collect();
        assert!(required.contains(&"session_id") && !required.contains(&"telemetry"));
        let defs = schema["$defs"].as_object().unwrap();
        for ty in [
            "LoopTiming",
            "Percentiles",
            "TelemetryStats",
            "Outcome",
            "SessionState",
        ] {
            assert!(defs.contains_key(ty), "{ty} defined");
        }
        assert!(defs["TelemetryStats"]["properties"]
            .as_object()
            .unwrap()
            .contains_key("ros2_messages_published"));
    }
}
