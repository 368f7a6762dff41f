//! What a session publishes to the clinic (ARCHITECTURE.md, "Zenoh: the session seen from the
//! clinic"): batched frames of tick samples (sequence-numbered, postcard, the schema version
//! in the Zenoh encoding), events, running metrics and the final summary (JSON).
//!
//! Key space, robot id second so that access rules can match `rehab/*/…`:
//! `rehab/<robot>/alive`, `rehab/<robot>/session/<id>/{frames,events,metrics,summary}`,
//! `rehab/<robot>/cmd`.
//!
//! The types are plain data; [`crate::link`] is the Zenoh side. The clinician commands and
//! their decision table are in `rehab_common::commands` (pure).

use serde::{Deserialize, Serialize};

use rehab_common::samples::TickRecord;

/// Version of the frame layout; carried in the Zenoh encoding as its schema.
pub const FRAME_SCHEMA_VERSION: u32 = 2;
/// The Zenoh encoding of frames (with `;<version>` as the schema).
pub const FRAME_ENCODING: &str = "application/postcard";
/// At most this many ticks per frame. A frame goes out as soon as the publisher has caught up
/// with what the supervisor handed over (the supervisor drains its recorder every 5 ms, so at
/// 1 kHz a frame holds about 5 ticks and no tick waits for a batch to fill).
pub const TICKS_PER_FRAME: usize = 20;

pub fn alive_key(robot: &str) -> String {
    format!("rehab/{robot}/alive")
}

pub fn session_key(robot: &str, session_id: &str, what: &str) -> String {
    format!("rehab/{robot}/session/{session_id}/{what}")
}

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
    pub robot_id: String,
    /// True when the robot runs a session daemon (`rehab serve`): it accepts `start` and
    /// `select_controller`. A single `rehab launch` runs the one session it was started with.
    pub daemon: bool,
    pub state: rehab_common::session::SessionState,
    /// The running session's id, if any.
    pub session_id: Option<String>,
    /// Session configs the robot can start, by name.
    pub sessions: Vec<String>,
    /// The controller of the next session (None: each session file's own).
    pub next_controller: Option<rehab_common::commands::ControllerId>,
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
    pub id: String,
    pub name: String,
    pub summary: String,
    /// What the frames' `d_hat` and `k_hat` hold under it (its named states).
    pub state_names: [String; 2],
}

/// Every controller of the registry (`ControllerKind::all`), as the robot offers them.
pub fn controller_choices() -> Vec<ControllerChoice> {
    rehab_common::config::ControllerKind::all()
        .map(|k| ControllerChoice {
            id: k.id().into(),
            name: k.name().into(),
            summary: k.summary().into(),
            state_names: k.entry().state_names.map(String::from),
        })
        .collect()
}

/// One tick as the clinic sees it: what the dashboard plots.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TelemetrySample {
    pub tick: u64,
    pub theta_r: [f64; 2],
    pub theta_d: [f64; 2],
    pub theta: [f64; 2],
    pub endpoint: [f64; 2],
    pub endpoint_r: [f64; 2],
    pub tau: [f64; 2],
    pub tau_h: [f64; 2],
    pub tau_h_hat: [f64; 2],
    pub d_hat: [f64; 2],
    pub k_hat: [f64; 2],
    pub tau_i: [f64; 2],
    /// 0 running, 1 protective stop.
    pub plant_mode: u8,
    pub held_command: u8,
    /// CLOCK_MONOTONIC (ns) when the supervisor handed the tick to telemetry: the start of the
    /// end-to-end latency a clinic service on the same host can measure.
    pub supervisor_ns: u64,
}

impl From<&TickRecord> for TelemetrySample {
    fn from(r: &TickRecord) -> Self {
        let (j, e, c) = (&r.joint_state, &r.estimate, &r.command);
        TelemetrySample {
            tick: j.tick,
            theta_r: c.theta_r,
            theta_d: c.theta_d,
            theta: j.theta,
            endpoint: j.endpoint,
            endpoint_r: c.endpoint_r,
            tau: c.tau,
            tau_h: j.tau_h_true,
            tau_h_hat: e.tau_h_hat,
            d_hat: c.d_hat,
            k_hat: c.k_hat,
            tau_i: c.tau_i,
            plant_mode: j.plant_mode,
            held_command: j.held_command,
            supervisor_ns: 0,
        }
    }
}

/// A batch of consecutive ticks. `seq` counts frames from 0 within a session; a gap in `seq`
/// is a lost frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Frame {
    pub schema_version: u32,
    pub robot_id: String,
    pub session_id: String,
    pub seq: u64,
    /// The session's control period (ticks to seconds).
    pub period_s: f64,
    pub samples: Vec<TelemetrySample>,
}

impl Frame {
    pub fn encode(&self) -> Vec<u8> {
        postcard::to_allocvec(self).unwrap_or_default()
    }

    /// Decodes a frame, rejecting another schema version with a reason.
    pub fn decode(bytes: &[u8]) -> Result<Frame, String> {
        let f: Frame = postcard::from_bytes(bytes).map_err(|e| format!("not a frame: {e}"))?;
        if f.schema_version != FRAME_SCHEMA_VERSION {
            return Err(format!(
                "frame schema {} is not the supported {}",
                f.schema_version, FRAME_SCHEMA_VERSION
            ));
        }
        Ok(f)
    }
}

/// Detects gaps in a stream of frame sequence numbers.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct GapDetector {
    next: Option<u64>,
    pub received: u64,
    pub missing: u64,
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
    fn gaps_and_duplicates_are_counted() {
        let mut d = GapDetector::default();
        for s in [0, 1, 2, 5, 5, 6] {
            d.observe(s);
        }
        assert_eq!((d.received, d.missing, d.duplicates), (6, 2, 1));
    }
}
