//! What the clinic service knows and holds, apart from its routes: every robot it follows
//! ([`ClinicState`]: its view, frames, events and figures, fed from Zenoh by
//! [`crate::dashboard`]'s threads), and [`Clinic`], what every route and handler is given (the
//! state, the history's store, the accounts, the Zenoh session, the live view's hub).

use std::collections::{BTreeMap, VecDeque};
use std::net::SocketAddr;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use rehab_telemetry::events::SessionEvent;
use rehab_telemetry::wire::{Frame, GapDetector, TelemetrySample};
use serde::Serialize;
use serde_json::{json, Value};
use tracing::warn;
use zenoh::query::ConsolidationMode;
use zenoh::Wait;

/// One tick in every `DECIMATION` is kept for the plots (100 points/s at 1 kHz).
pub const DECIMATION: u64 = 10;
/// Points kept per robot: 60 s at 100 points/s.
pub const MAX_POINTS: usize = 6000;
/// Events kept per robot.
pub const MAX_EVENTS: usize = 500;

/// What the dashboard plots of one tick: the robot's sample, with its time in seconds.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Point {
    /// The tick's time, s from the session's start.
    pub t: f64,
    /// The sample.
    #[serde(flatten)]
    pub sample: TelemetrySample,
}

impl Point {
    pub(crate) fn of(s: &TelemetrySample, period_s: f64) -> Point {
        Point {
            t: s.tick as f64 * period_s,
            sample: *s,
        }
    }
}

/// One robot as the clinic sees it. `version` numbers every change, so that a browser asks
/// only for what is new.
#[derive(Debug, Default)]
pub struct RobotView {
    /// Whether its liveliness token is up.
    pub online: bool,
    /// When that last changed.
    pub online_changed: Option<Instant>,
    /// Its `info` (JSON), as last refreshed.
    pub info: Option<Value>,
    /// The session shown, if any.
    pub session_id: Option<String>,
    /// By tick: (version added, point).
    pub points: BTreeMap<u64, (u64, Point)>,
    /// Its events: (version added, event).
    pub events: VecDeque<(u64, Value)>,
    /// Its running metrics, last received.
    pub metrics: Option<Value>,
    /// Its session's summary, once it ended.
    pub summary: Option<Value>,
    /// The frames' sequence check.
    pub gaps: GapDetector,
    /// Ticks received this session.
    pub samples: u64,
    /// Frames refused (malformed, ids not the key's).
    pub rejected_frames: u64,
    /// Summaries on this robot's key that were refused (ids not the key's, malformed).
    pub refused_summaries: u64,
    /// Frames filled in from the robot's history.
    pub history_frames: u64,
    /// Sessions of this robot whose history was asked for.
    history_asked: Vec<String>,
    /// Summaries the robot gave when last asked for the sessions it ran (checked against the
    /// history, missing ones filled in); None until it answered.
    pub summaries_checked: Option<u64>,
}

impl RobotView {
    /// A new session of this robot: what was shown of the last one goes.
    pub(crate) fn new_session(&mut self, session_id: &str) {
        self.session_id = Some(session_id.to_string());
        self.points.clear();
        self.events.clear();
        self.metrics = None;
        self.summary = None;
        self.gaps = GapDetector::default();
        self.samples = 0;
    }
}

/// Every robot the clinic follows, and the version that numbers every change.
#[derive(Debug, Default)]
pub struct ClinicState {
    /// The robots, by id.
    pub robots: BTreeMap<String, RobotView>,
    /// The last change's number.
    pub version: u64,
    /// Every robot's frames since the last `GET /api/stats?reset=true`.
    pub stats: ClinicStats,
}

/// What the clinic took in: frames, samples, losses, and each frame's end-to-end latency (its
/// first sample's handover on the robot to the clinic's state, same-host clocks only).
#[derive(Debug)]
pub struct ClinicStats {
    /// Frames taken in.
    pub frames: u64,
    /// Ticks in them.
    pub samples: u64,
    /// Frames missing (sequence gaps).
    pub missing: u64,
    /// Each frame's end-to-end latency, µs.
    pub latency_us: hdrhistogram::Histogram<u64>,
}

impl Default for ClinicStats {
    fn default() -> Self {
        ClinicStats {
            frames: 0,
            samples: 0,
            missing: 0,
            // 1 µs to 100 s, 3 significant figures.
            latency_us: hdrhistogram::Histogram::new_with_bounds(1, 100_000_000, 3)
                .expect("valid histogram bounds"),
        }
    }
}

impl ClinicStats {
    pub(crate) fn frame(&mut self, f: &Frame, missing: u64, arrival_ns: u64) {
        self.frames += 1;
        self.samples += f.samples.len() as u64;
        self.missing += missing;
        if let Some(s) = f.samples.first().filter(|s| s.supervisor_ns > 0) {
            let us = arrival_ns.saturating_sub(s.supervisor_ns) / 1000;
            let _ = self.latency_us.record(us.clamp(1, 100_000_000));
        }
    }

    /// The figures as JSON (`GET /api/stats`).
    pub fn report(&self) -> Value {
        let h = &self.latency_us;
        json!({
            "frames": self.frames, "samples": self.samples, "frames_missing": self.missing,
            "latency_us": {"count": h.len(), "p50": h.value_at_quantile(0.5),
                "p99": h.value_at_quantile(0.99), "max": h.max()},
        })
    }
}

impl ClinicState {
    pub(crate) fn robot(&mut self, id: &str) -> &mut RobotView {
        self.robots.entry(id.to_string()).or_default()
    }

    pub(crate) fn bump(&mut self) -> u64 {
        self.version += 1;
        self.version
    }

    /// A frame, live (`history` false) or from the history queryable. Returns true when
    /// the session was first seen mid-way and its history should be fetched.
    pub fn take_frame(&mut self, f: Frame, history: bool, arrival_ns: u64) -> bool {
        let v = self.bump();
        let mut lost = 0;
        let r = self.robot(&f.robot_id);
        if r.session_id.as_deref() != Some(&f.session_id) {
            if history {
                return false; // an older session's history: not shown
            }
            r.new_session(&f.session_id);
        }
        let mut fetch = false;
        if history {
            r.history_frames += 1;
        } else {
            if r.gaps.received == 0 && f.seq > 0 && !r.history_asked.contains(&f.session_id) {
                r.history_asked.push(f.session_id.clone());
                fetch = true;
            }
            let missing = r.gaps.observe(f.seq);
            lost = missing;
            if missing > 0 {
                warn!(
                    "robot `{}` session {}: {missing} frame(s) lost before frame {}",
                    f.robot_id, f.session_id, f.seq
                );
                let text = format!("{missing} frame(s) lost before frame {}", f.seq);
                r.events.push_back((
                    v,
                    serde_json::to_value(SessionEvent::Gap { text }).unwrap_or_default(),
                ));
            }
            r.samples += f.samples.len() as u64;
        }
        for s in &f.samples {
            if s.tick % DECIMATION == 0 || s.plant_mode != 0 {
                r.points.insert(s.tick, (v, Point::of(s, f.period_s)));
            }
        }
        while r.points.len() > MAX_POINTS {
            r.points.pop_first();
        }
        if !history {
            self.stats.frame(&f, lost, arrival_ns);
        }
        fetch
    }

    pub(crate) fn message(&mut self, robot: &str, session: &str, what: &str, body: Value) {
        let v = self.bump();
        let r = self.robot(robot);
        if r.session_id.as_deref() != Some(session) && what != "summary" {
            // Events of a session whose frames have not come yet (its first transition).
            r.new_session(session);
        }
        match what {
            "events" => {
                r.events.push_back((v, body));
                while r.events.len() > MAX_EVENTS {
                    r.events.pop_front();
                }
            }
            "metrics" => r.metrics = Some(body),
            "summary" if r.session_id.as_deref() == Some(session) => r.summary = Some(body),
            _ => {}
        }
    }

    pub(crate) fn alive(&mut self, robot: &str, online: bool) {
        self.bump();
        let r = self.robot(robot);
        r.online = online;
        r.online_changed = Some(Instant::now());
    }
}

/// `rehab/<robot>/session/<id>/<what>` → (robot, id, what), the robot a valid robot id and the
/// session a valid session id (or `latest`); anything else is None. The ids from the network
/// are checked here, where they enter.
pub(crate) fn parse_session_key(key: &str) -> Option<(&str, &str, &str)> {
    let (robot, id, what) = split_session_key(key)?;
    rehab_wire::check::validate_identifier_str(robot).ok()?;
    crate::store::validate_session_id(id).ok()?;
    Some((robot, id, what))
}

fn split_session_key(key: &str) -> Option<(&str, &str, &str)> {
    let mut parts = key.split('/');
    match (
        parts.next(),
        parts.next(),
        parts.next(),
        parts.next(),
        parts.next(),
        parts.next(),
    ) {
        (Some("rehab"), Some(robot), Some("session"), Some(id), Some(what), None) => {
            Some((robot, id, what))
        }
        _ => None,
    }
}

/// What every route and handler is given.
pub struct Clinic {
    /// What the clinic knows of every robot.
    pub state: Arc<Mutex<ClinicState>>,
    /// The history.
    pub store: Arc<Mutex<crate::store::Store>>,
    /// The accounts and logins.
    pub accounts: crate::accounts::Accounts,
    /// The clinic's Zenoh session.
    pub session: zenoh::Session,
    /// Time a command waits for the robot's answer.
    pub command_timeout: Duration,
    /// The live view for Foxglove (`/foxglove`).
    pub foxglove: Arc<crate::foxglove::hub::Hub>,
}

impl Clinic {
    /// Writes the rate-limited logins counted since the last flush, one row per user name
    /// and address (`rate_limited xN`), in one transaction.
    pub fn flush_refused_logins(&self) {
        let pending = match self.accounts.refused.lock() {
            Ok(mut r) => r.take_pending(),
            Err(_) => return,
        };
        if pending.is_empty() {
            return;
        }
        let rows: Vec<(String, String, String)> = pending
            .into_iter()
            .map(|(u, ip, n)| (u, ip.to_string(), format!("rate_limited x{n}")))
            .collect();
        if let Ok(mut s) = self.store.lock() {
            if let Err(e) = s.audit_logins(&rows) {
                warn!("{} refused login(s) not audited: {e}", rows.len());
            }
        }
    }

    /// A login attempt in the audit trail.
    pub fn audit_login(&self, user: &str, remote: SocketAddr, outcome: &str) {
        if let Ok(mut s) = self.store.lock() {
            if let Err(e) = s.audit_login(user, &remote.ip().to_string(), outcome) {
                warn!("a login not audited: {e}");
            }
        }
    }
}

/// Every successful reply to a query on `key` (all of them, unconsolidated), as (key, payload);
/// none when the query cannot be sent. Waits up to 3 s.
pub(crate) fn query_all(session: &zenoh::Session, key: &str) -> Vec<(String, Vec<u8>)> {
    let Ok(replies) = session
        .get(key)
        .consolidation(ConsolidationMode::None)
        .timeout(Duration::from_secs(3))
        .wait()
    else {
        return Vec::new();
    };
    let mut out = Vec::new();
    while let Ok(reply) = replies.recv() {
        if let Ok(s) = reply.result() {
            out.push((
                s.key_expr().as_str().to_string(),
                s.payload().to_bytes().to_vec(),
            ));
        }
    }
    out
}

/// The first JSON reply to a query, if any.
pub(crate) fn query_json(
    session: &zenoh::Session,
    key: &str,
    payload: Option<String>,
    timeout: Duration,
) -> Option<Value> {
    let mut get = session.get(key).timeout(timeout);
    if let Some(p) = payload {
        get = get.payload(p);
    }
    let replies = get.wait().ok()?;
    let reply = replies.recv().ok()?;
    match reply.result() {
        Ok(s) => serde_json::from_slice(&s.payload().to_bytes()).ok(),
        Err(e) => serde_json::from_slice(&e.payload().to_bytes()).ok(),
    }
}
