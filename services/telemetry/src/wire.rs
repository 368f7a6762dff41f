//! What a session publishes to the clinic (ARCHITECTURE.md, "Zenoh: the session seen from the
//! clinic"): batched frames of tick samples, events, running metrics and the final summary
//! (JSON).
//!
//! A frame is CDR with a ros2msg schema, the recording's encoding (`rehab_recording::cdr`, one
//! definition: [`TelemetrySample`]'s `cdr_record!` list), so any ros2msg/CDR decoder reads the
//! live stream as it reads a recording. Its Zenoh encoding is `application/cdr` with the schema
//! `rehab_msgs/msg/TelemetryFrame@<version>`; the robot answers `rehab/<robot>/schema/<name>`
//! with each schema's text ([`schema_key`], [`schemas`]).
//!
//! Key space, robot id second so that access rules can match `rehab/*/…`:
//! `rehab/<robot>/alive`, `rehab/<robot>/session/<id>/{frames,events,metrics,summary}`,
//! `rehab/<robot>/cmd`.
//!
//! The types are plain data; [`crate::link`] is the Zenoh side. The clinician commands and
//! their decision table are in `rehab_wire::commands` (pure).

use serde::{Deserialize, Serialize};

use rehab_recording::cdr::{CdrError, CdrReader, CdrRecord, CdrWriter};
use rehab_recording::cdr_record;
use rehab_wire::samples::TickRecord;

/// Version of the frame layout: the frame's first field, and in the Zenoh encoding's schema.
pub const FRAME_SCHEMA_VERSION: u32 = 5;
/// The frames' ros2msg type.
pub const FRAME_SCHEMA_NAME: &str = "rehab_msgs/msg/TelemetryFrame";
/// The Zenoh encoding of frames (its schema: [`frame_encoding_schema`]).
pub const FRAME_ENCODING: &str = "application/cdr";

/// The schema the frames' Zenoh encoding carries: `rehab_msgs/msg/TelemetryFrame@4`.
pub fn frame_encoding_schema() -> String {
    format!("{FRAME_SCHEMA_NAME}@{FRAME_SCHEMA_VERSION}")
}

/// The key a schema's text is answered on: `rehab/<robot>/schema/rehab_msgs/msg/TelemetryFrame`.
pub fn schema_key(robot: &str, name: &str) -> String {
    format!("rehab/{robot}/schema/{name}")
}

/// The events' JSON Schema's name ([`crate::events::SessionEvent`]).
pub const EVENT_SCHEMA_NAME: &str = "rehab_msgs/json/SessionEvent";
/// The running metrics' JSON Schema's name ([`crate::events::RunningMetrics`]).
pub const METRICS_SCHEMA_NAME: &str = "rehab_msgs/json/RunningMetrics";
/// The session summaries' JSON Schema's name (the supervisor's launch report; the link
/// serves the schema it is given).
pub const SUMMARY_SCHEMA_NAME: &str = "rehab_msgs/json/SessionSummary";
/// The version of the JSON payloads' layout, in their encoding's schema.
pub const JSON_SCHEMA_VERSION: u32 = 1;

/// The schema a JSON payload's Zenoh encoding carries: `rehab_msgs/json/SessionEvent@1`.
pub fn json_encoding_schema(name: &str) -> String {
    format!("{name}@{JSON_SCHEMA_VERSION}")
}

/// Every schema the robot answers: (name, text, its Zenoh encoding). The frames' ros2msg;
/// the events' and running metrics' JSON Schemas, generated from their types.
pub fn schemas() -> Vec<(&'static str, String, &'static str)> {
    let json = |s: schemars::Schema| serde_json::to_string_pretty(&s).unwrap_or_default();
    vec![
        (FRAME_SCHEMA_NAME, frame_schema(), "text/x-ros2msg"),
        (
            EVENT_SCHEMA_NAME,
            json(schemars::schema_for!(crate::events::SessionEvent)),
            "application/schema+json",
        ),
        (
            METRICS_SCHEMA_NAME,
            json(schemars::schema_for!(crate::events::RunningMetrics)),
            "application/schema+json",
        ),
    ]
}

/// The frame's ros2msg text, with the sample type it uses (the MCAP `ros2msg` form).
pub fn frame_schema() -> String {
    format!(
        "uint32 schema_version\nstring robot_id\nstring session_id\nuint64 seq\nfloat64 period_s\n\
         rehab_msgs/TelemetrySample[] samples\n\
         ================================================================================\n\
         MSG: rehab_msgs/TelemetrySample\n{}",
        TelemetrySample::schema()
    )
}
/// At most this many ticks per frame. A frame goes out as soon as the publisher has caught up
/// with what the supervisor handed over (the supervisor drains its recorder every 5 ms, so at
/// 1 kHz a frame holds about 5 ticks and no tick waits for a batch to fill).
pub const TICKS_PER_FRAME: usize = 20;

/// `rehab/<robot>/alive`: the robot's liveliness token.
pub fn alive_key(robot: &str) -> String {
    format!("rehab/{robot}/alive")
}

/// `rehab/<robot>/session/<id>/<what>`: a session's frames, events, metrics, summary, history.
pub fn session_key(robot: &str, session_id: &str, what: &str) -> String {
    format!("rehab/{robot}/session/{session_id}/{what}")
}

/// `rehab/<robot>/teleop/cmd`: a remote operator's commands (puts; TELEOP.md T7).
pub fn teleop_cmd_key(robot: &str) -> String {
    format!("rehab/{robot}/teleop/cmd")
}

/// `rehab/<robot>/teleop/refused`: each remote-guidance command the robot refused, as JSON
/// `{"lease", "seq", "reason"}`, for the relays (the clinic) to tell their clients.
pub fn teleop_refused_key(robot: &str) -> String {
    format!("rehab/{robot}/teleop/refused")
}

/// `rehab/<robot>/cmd`: the queryable that takes clinician commands.
pub fn command_key(robot: &str) -> String {
    format!("rehab/{robot}/cmd")
}

/// The robot's description (a queryable): its state, the sessions it can start, the controller
/// chosen for the next session.
pub fn info_key(robot: &str) -> String {
    format!("rehab/{robot}/info")
}

/// What `rehab/<robot>/info` answers (JSON).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RobotInfo {
    /// The robot's id.
    pub robot_id: String,
    /// True when the robot runs a session daemon (`rehab serve`): it accepts `start` and
    /// `select_controller`. A single `rehab launch` runs the one session it was started with.
    pub daemon: bool,
    /// The session's state (`idle` between sessions).
    pub state: rehab_wire::session::SessionState,
    /// The running session's id, if any.
    pub session_id: Option<String>,
    /// Session configs the robot can start, by name.
    pub sessions: Vec<String>,
    /// The controller of the next session (None: each session file's own).
    pub next_controller: Option<rehab_wire::commands::ControllerId>,
    /// How the last session ended, in words.
    pub last_outcome: Option<String>,
    /// The pseudonymous patient of the running session, if it was started for one.
    #[serde(default)]
    pub patient_id: Option<String>,
    /// The controllers this robot runs, for the dashboard's choices.
    #[serde(default)]
    pub controllers: Vec<ControllerChoice>,
    /// The running (or last) session's controller, by id.
    #[serde(default)]
    pub controller: Option<String>,
}

/// A controller the robot offers: its id (what commands name), its name and what it is.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ControllerChoice {
    /// Its id, as commands name it.
    pub id: String,
    /// Its name in tables and figures.
    pub name: String,
    /// What it is, in one line.
    pub summary: String,
    /// What the frames' `d_hat` and `k_hat` hold under it (its named states).
    pub state_names: [String; 2],
}

/// One tick as the clinic sees it: what the dashboard plots.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct TelemetrySample {
    /// The tick k.
    pub tick: u64,
    /// The exercise's reference θ_r, rad.
    pub theta_r: [f64; 2],
    /// The admittance's desired motion θ_d, rad.
    pub theta_d: [f64; 2],
    /// The measured joint angles θ, rad.
    pub theta: [f64; 2],
    /// The joints' velocities as the driver knows them (ROS 2's `JointState.velocity`).
    pub theta_dot: [f64; 2],
    /// The end point p(θ), m.
    pub endpoint: [f64; 2],
    /// The reference's end point p(θ_r), m.
    pub endpoint_r: [f64; 2],
    /// The commanded torque τ, N·m.
    pub tau: [f64; 2],
    /// The torque the drives applied over the last period, after the plant's limits (ROS 2's
    /// `JointState.effort`).
    pub tau_applied: [f64; 2],
    /// The patient's true torque τ_h where known (the simulation), N·m.
    pub tau_h: [f64; 2],
    /// The ESO's estimate τ̂_h, N·m.
    pub tau_h_hat: [f64; 2],
    /// The law's first named state (HAIPC's D̂; its `state_names`).
    pub d_hat: [f64; 2],
    /// The law's second named state (HAIPC's K̂).
    pub k_hat: [f64; 2],
    /// The law's own torque term τ_i, N·m.
    pub tau_i: [f64; 2],
    /// 0 running, 1 protective stop.
    pub plant_mode: u8,
    /// 1 when the plant applied a held (late) command this tick.
    pub held_command: u8,
    /// Remote guidance's state this tick (`rehab_common::teleop::TeleopState` code).
    pub teleop_state: u8,
    /// MoveIt Servo's status code of the shaped reference (`servo_node/status`).
    pub teleop_status: i8,
    /// Remote guidance's flags this tick (`rehab_common::teleop::flags`: clamped, scaled…).
    pub teleop_flags: u8,
    /// CLOCK_MONOTONIC (ns) when the supervisor handed the tick to telemetry: the start of the
    /// end-to-end latency a clinic service on the same host can measure.
    pub supervisor_ns: u64,
}

cdr_record!(
    TelemetrySample,
    "rehab_msgs/msg/TelemetrySample",
    [
        tick,
        theta_r,
        theta_d,
        theta,
        theta_dot,
        endpoint,
        endpoint_r,
        tau,
        tau_applied,
        tau_h,
        tau_h_hat,
        d_hat,
        k_hat,
        tau_i,
        plant_mode,
        held_command,
        teleop_state,
        teleop_status,
        teleop_flags,
        supervisor_ns,
    ]
);

impl From<&TickRecord> for TelemetrySample {
    fn from(r: &TickRecord) -> Self {
        let (j, e, c) = (&r.joint_state, &r.estimate, &r.command);
        TelemetrySample {
            tick: j.tick,
            theta_r: c.theta_r,
            theta_d: c.theta_d,
            theta: j.theta,
            theta_dot: j.theta_dot,
            endpoint: j.endpoint,
            endpoint_r: c.endpoint_r,
            tau: c.tau,
            tau_applied: j.tau_applied_prev,
            tau_h: j.tau_h_true,
            tau_h_hat: e.tau_h_hat,
            d_hat: c.d_hat,
            k_hat: c.k_hat,
            tau_i: c.tau_i,
            plant_mode: j.plant_mode,
            held_command: j.held_command,
            teleop_state: c.teleop_state,
            teleop_status: c.teleop_status,
            teleop_flags: c.teleop_flags,
            supervisor_ns: 0,
        }
    }
}

/// A batch of consecutive ticks. `seq` counts frames from 0 within a session; a gap in `seq`
/// is a lost frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Frame {
    /// The frames' CDR layout version ([`FRAME_SCHEMA_VERSION`]).
    pub schema_version: u32,
    /// The robot's id.
    pub robot_id: String,
    /// The session's id.
    pub session_id: String,
    /// The frame's number within the session, from 0.
    pub seq: u64,
    /// The session's control period (ticks to seconds).
    pub period_s: f64,
    /// The ticks, in order.
    pub samples: Vec<TelemetrySample>,
}

/// The most samples a frame may say it holds (a longer one is refused before anything is
/// allocated for it).
pub const MAX_SAMPLES_PER_FRAME: u32 = 10_000;

impl Frame {
    /// The frame in CDR ([`frame_schema`]).
    pub fn encode(&self) -> Vec<u8> {
        let mut w = CdrWriter::with_buffer(Vec::with_capacity(64 + 256 * self.samples.len()));
        w.u32(self.schema_version);
        w.string(&self.robot_id);
        w.string(&self.session_id);
        w.u64(self.seq);
        w.f64(self.period_s);
        w.u32(self.samples.len() as u32);
        for s in &self.samples {
            s.encode_into(&mut w);
        }
        w.into_bytes()
    }

    /// Decodes a frame, rejecting another schema version with a reason.
    pub fn decode(bytes: &[u8]) -> Result<Frame, String> {
        let mut r = CdrReader::new(bytes).map_err(|e| format!("not a frame: {e}"))?;
        let schema_version = r.u32().map_err(|e| format!("not a frame: {e}"))?;
        if schema_version != FRAME_SCHEMA_VERSION {
            return Err(format!(
                "frame schema {schema_version} is not the supported {FRAME_SCHEMA_VERSION}"
            ));
        }
        Frame::decode_rest(&mut r, schema_version).map_err(|e| format!("not a frame: {e}"))
    }

    fn decode_rest(r: &mut CdrReader, schema_version: u32) -> Result<Frame, CdrError> {
        let robot_id = r.string()?;
        let session_id = r.string()?;
        let seq = r.u64()?;
        let period_s = r.f64()?;
        let at = r.position();
        let n = r.u32()?;
        if n > MAX_SAMPLES_PER_FRAME {
            return Err(CdrError {
                what: format!("at most {MAX_SAMPLES_PER_FRAME} samples, not {n}"),
                offset: at,
            });
        }
        let samples = (0..n)
            .map(|_| TelemetrySample::decode_from(r))
            .collect::<Result<Vec<_>, _>>()?;
        r.finish()?;
        Ok(Frame {
            schema_version,
            robot_id,
            session_id,
            seq,
            period_s,
            samples,
        })
    }
}

/// Detects gaps in a stream of frame sequence numbers.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct GapDetector {
    next: Option<u64>,
    /// Frames received.
    pub received: u64,
    /// Frames missing (a gap in `seq`).
    pub missing: u64,
    /// Frames received twice or out of order.
    pub duplicates: u64,
}

impl GapDetector {
    /// Returns the number of frames missing before this one (0 when in order).
    pub fn observe(&mut self, seq: u64) -> u64 {
        self.received += 1;
        match self.next {
            Some(n) if seq < n => {
                self.duplicates += 1;
                0
            }
            Some(n) => {
                let gap = seq - n;
                self.missing = self.missing.saturating_add(gap);
                self.next = Some(seq.saturating_add(1));
                gap
            }
            None => {
                self.next = Some(seq.saturating_add(1));
                0
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_round_trip_and_reject_other_schemas() {
        let f = Frame {
            schema_version: FRAME_SCHEMA_VERSION,
            robot_id: "robot1".into(),
            session_id: "s1".into(),
            seq: 7,
            period_s: 0.001,
            samples: vec![TelemetrySample::from(&TickRecord::default()); 3],
        };
        assert_eq!(Frame::decode(&f.encode()).unwrap(), f);
        let mut g = f.clone();
        g.schema_version = 99;
        assert!(Frame::decode(&g.encode())
            .unwrap_err()
            .contains("schema 99"));
        assert!(Frame::decode(b"garbage").is_err());
    }

    #[test]
    fn the_frame_schema_lists_the_encoded_fields_and_a_frame_claiming_too_many_is_refused() {
        let text = frame_schema();
        assert!(
            text.starts_with("uint32 schema_version\nstring robot_id\n"),
            "{text}"
        );
        assert!(
            text.contains("rehab_msgs/TelemetrySample[] samples\n=")
                && text
                    .contains("MSG: rehab_msgs/TelemetrySample\nuint64 tick\nfloat64[2] theta_r\n")
                && text.contains("uint8 held_command\nuint8 teleop_state\nint8 teleop_status\n")
                && text.ends_with("uint64 supervisor_ns\n"),
            "{text}"
        );
        assert_eq!(frame_encoding_schema(), "rehab_msgs/msg/TelemetryFrame@5");
        let mut w = CdrWriter::new();
        w.u32(FRAME_SCHEMA_VERSION);
        w.string("robot1");
        w.string("s1");
        w.u64(0);
        w.f64(0.001);
        w.u32(u32::MAX);
        let e = Frame::decode(&w.into_bytes()).unwrap_err();
        assert!(e.contains("at most 10000 samples, not 4294967295"), "{e}");
    }

    #[test]
    fn the_json_schemas_come_from_the_types_with_their_tags_and_required_fields() {
        let all = schemas();
        let names: Vec<&str> = all.iter().map(|(n, _, _)| *n).collect();
        assert_eq!(
            names,
            [FRAME_SCHEMA_NAME, EVENT_SCHEMA_NAME, METRICS_SCHEMA_NAME]
        );
        let json = |name| -> serde_json::Value {
            let text = &all.iter().find(|(n, _, _)| *n == name).unwrap().1;
            serde_json::from_str(text).unwrap()
        };
        let events = json(EVENT_SCHEMA_NAME).to_string();
        for tag in ["transition", "protective_stop", "limit", "movement", "gap"] {
            assert!(
                events.contains(&format!("\"const\":\"{tag}\"")),
                "{tag}: {events}"
            );
        }
        let metrics = json(METRICS_SCHEMA_NAME);
        let required = metrics["required"].as_array().unwrap();
        for field in ["state", "tick", "missed_ticks", "metrics"] {
            assert!(required.contains(&serde_json::json!(field)), "{metrics}");
        }
        assert_eq!(
            json_encoding_schema(EVENT_SCHEMA_NAME),
            "rehab_msgs/json/SessionEvent@1"
        );
    }

    #[test]
    fn gaps_and_duplicates_are_counted() {
        let mut d = GapDetector::default();
        for s in [0, 1, 2, 5, 5, 6] {
            d.observe(s);
        }
        assert_eq!((d.received, d.missing, d.duplicates), (6, 2, 1));
    }
}
