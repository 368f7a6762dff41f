//! What the supervisor hands its telemetry link during a session and at its end: completed
//! ticks, transitions and safety events (typed, [`SessionEvent`]), about once a second the
//! running metrics, and the summary. Never blocks (see [`TelemetryLink::push`]).

use rehab_common::session::{SessionState, Transition};
use rehab_telemetry::events::{RunningMetrics, SessionEvent};
use rehab_telemetry::wire::TelemetrySample;
use rehab_telemetry::{now_ns, LinkOptions, Outgoing, TelemetryLink, TelemetryStats};

use crate::recorder::Recorder;
use crate::report::{LaunchReport, PlantStop};

/// What has gone out to the clinic so far.
#[derive(Debug, Default)]
pub struct Published {
    samples: u64,
    transitions: usize,
    plant_stop: bool,
    next_metrics_ns: u64,
    limit_ticks: u64,
    movements: usize,
}

impl Published {
    /// Hands the clinic what is new since the last call.
    pub fn progress(
        &mut self,
        t: &TelemetryLink,
        recorder: &Recorder,
        transitions: &[Transition],
        plant_stop: &Option<PlantStop>,
        now: u64,
        state: SessionState,
    ) {
        for tr in &transitions[self.transitions..] {
            t.push(Outgoing::Event(SessionEvent::from(tr)));
        }
        if transitions.len() > self.transitions {
            t.update_info(|i| i.state = state);
        }
        self.transitions = transitions.len();
        // Events first: a transition precedes the ticks that follow it.
        let handed_ns = now_ns();
        while self.samples < recorder.next_complete {
            // Complete ticks are handed on within a pass or two: far inside the window.
            if let Some(r) = recorder.record(self.samples) {
                let mut sample = TelemetrySample::from(r);
                sample.supervisor_ns = handed_ns;
                t.push(Outgoing::Sample(sample));
            }
            self.samples += 1;
        }
        if let (Some(stop), false) = (plant_stop, self.plant_stop) {
            self.plant_stop = true;
            t.push(Outgoing::Event(SessionEvent::ProtectiveStop {
                tick: stop.tick,
                reason: stop.reason.clone(),
            }));
        }
        // Each movement's measures once, as its lap completes.
        let done = recorder.outcomes.movements();
        for m in done.get(self.movements..).unwrap_or_default() {
            t.push(Outgoing::Event(SessionEvent::Movement {
                measures: m.clone(),
            }));
        }
        self.movements = done.len();
        if now >= self.next_metrics_ns {
            self.next_metrics_ns = now.saturating_add(1_000_000_000);
            let m = recorder.metrics.summary();
            let limited = m.controller_limited_ticks + m.plant_limited_ticks;
            if limited > self.limit_ticks {
                t.push(Outgoing::Event(SessionEvent::Limit {
                    controller_limited_ticks: m.controller_limited_ticks,
                    plant_limited_ticks: m.plant_limited_ticks,
                }));
                self.limit_ticks = limited;
            }
            t.push(Outgoing::Metrics(RunningMetrics {
                state,
                tick: recorder.tick(),
                missed_ticks: recorder.missed,
                metrics: m,
            }));
        }
    }
}

/// A session's link: its queue, its ROS 2 node if `[ros2]` is on, and the summaries' JSON
/// Schema (the launch report's).
pub fn link_options(cfg: &rehab_common::config::SessionConfig) -> LinkOptions {
    LinkOptions {
        queue: cfg.robot_pc.telemetry_queue,
        ros2: ros2_options(cfg),
        summary_schema: Some(crate::report::summary_schema()),
        teleop_max_bytes: cfg.robot_pc.teleop.max_command_bytes,
    }
}

/// Ends the session on the link: the summary out (the link adds its own statistics), the
/// robot's info updated with the outcome; returns the link's statistics.
pub fn end_session(t: &TelemetryLink, report: &LaunchReport) -> TelemetryStats {
    let summary = serde_json::to_value(report).unwrap_or_default();
    let stats = t.end_session(summary);
    t.update_info(|i| {
        i.state = report.final_state;
        i.session_id = None;
        i.patient_id = None;
        i.last_outcome = Some(match &report.failure {
            Some(f) => format!("{}: {:?}, {f}", report.session_id, report.outcome),
            None => format!("{}: {:?}", report.session_id, report.outcome),
        });
    });
    stats
}

/// A session's `[ros2]` table with its arm, if it has one: what the telemetry's ROS 2 node needs.
pub fn ros2_options(
    session: &rehab_common::config::SessionConfig,
) -> Option<rehab_telemetry::ros2::Ros2Options> {
    session
        .robot_pc
        .ros2
        .clone()
        .map(|config| rehab_telemetry::ros2::Ros2Options {
            config,
            link_lengths_m: [session.robot.link1_length_m, session.robot.link2_length_m],
        })
}

/// Every controller of the registry (`ControllerKind::all`), as the robot offers them.
pub fn controller_choices() -> Vec<rehab_telemetry::wire::ControllerChoice> {
    rehab_common::config::ControllerKind::all()
        .map(|k| rehab_telemetry::wire::ControllerChoice {
            id: k.id().into(),
            name: k.name().into(),
            summary: k.summary().into(),
            state_names: k.entry().state_names.map(String::from),
        })
        .collect()
}
