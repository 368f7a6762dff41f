//! The supervisor's Zenoh side: publishes the robot and its sessions to the clinic without
//! ever blocking the control loop.
//!
//! The supervisor hands items to [`TelemetryLink::push`], a `try_send` into a bounded queue;
//! when the queue is full the item is dropped and counted (reported in the summary). One
//! thread owns the Zenoh session and does the rest:
//! - it holds the robot's liveliness token `rehab/<robot>/alive` for as long as the link lives
//!   (one `rehab launch`, or every session of a `rehab serve` daemon);
//! - it answers `rehab/<robot>/info` ([`RobotInfo`]) and queues `rehab/<robot>/cmd` queries for
//!   the supervisor, which owns the session state;
//! - per session ([`TelemetryLink::begin`]) it batches tick samples into frames, sequence-
//!   numbered from 0, encoded with postcard and the schema version in the Zenoh encoding, and
//!   published reliably with congestion control "block" (it may wait, the loop never does). A
//!   frame goes out once the thread has caught up with the supervisor's latest burst (no new
//!   item for 0.3 ms), or at [`TICKS_PER_FRAME`] ticks: no tick waits for a batch to fill;
//! - it publishes events and running metrics (JSON);
//! - it keeps the session's recent frames and answers `…/session/<id>/history` queries (a
//!   dashboard that joins late gets them: one reply per frame on the same key, so query with
//!   `ConsolidationMode::None`), and `…/session/<id>/summary` for every session of this run,
//!   plus `…/session/latest/summary`.

use std::collections::{BTreeMap, VecDeque};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, RecvTimeoutError, SyncSender, TrySendError};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;

use anyhow::anyhow;
use rehab_common::telemetry::{
    alive_key, command_key, info_key, session_key, Frame, RobotInfo, TelemetrySample,
    FRAME_ENCODING, FRAME_SCHEMA_VERSION, TICKS_PER_FRAME,
};
use serde::Serialize;
use zenoh::bytes::Encoding;
use zenoh::key_expr::KeyExpr;
use zenoh::qos::CongestionControl;
use zenoh::Wait;

/// Frames kept for late joiners: 10 s at 1 kHz and 20 ticks per frame; at least 2 s when
/// frames are small.
pub const HISTORY_FRAMES: usize = 2000;

/// A pause this long in the queue ends a burst of samples (see the publish loop).
const BURST_GAP: Duration = Duration::from_micros(300);

pub enum Outgoing {
    /// Opens a session's streams: publishers on `…/session/<id>/…`, sequence from 0.
    Begin {
        session_id: String,
        period_s: f64,
    },
    Sample(TelemetrySample),
    Event(serde_json::Value),
    Metrics(serde_json::Value),
    /// The final summary; ends the session's stream (remaining samples are flushed first).
    /// The session's telemetry statistics come back on `stats`.
    Summary {
        body: serde_json::Value,
        /// Items the loop dropped during the session.
        dropped: u64,
        stats: SyncSender<TelemetryStats>,
    },
}

/// What the telemetry side did for one session, for its summary.
#[derive(Debug, Clone, Default, Serialize)]
pub struct TelemetryStats {
    pub frames_published: u64,
    pub samples_published: u64,
    pub events_published: u64,
    pub metrics_published: u64,
    /// Items the loop could not hand over because the queue was full.
    pub dropped_items: u64,
    pub publish_errors: u64,
}

pub struct TelemetryLink {
    tx: Option<SyncSender<Outgoing>>,
    /// Clinician commands (queries on `rehab/<robot>/cmd`), for the supervisor to answer.
    commands: Receiver<zenoh::query::Query>,
    dropped: Arc<AtomicU64>,
    info: Arc<Mutex<RobotInfo>>,
    thread: Option<JoinHandle<()>>,
    pub robot_id: String,
}

struct Shared {
    /// The current (or last) session's id and recent frames.
    session_id: String,
    history: VecDeque<Vec<u8>>,
    /// Summaries of every session of this run, by id.
    summaries: BTreeMap<String, Vec<u8>>,
    latest: Option<Vec<u8>>,
}

impl TelemetryLink {
    /// Opens the Zenoh session (on this thread, so a bad config or an unreachable router is
    /// an error before anything starts) and starts the publishing thread.
    pub fn start(
        config: zenoh::Config,
        info: RobotInfo,
        queue: usize,
    ) -> anyhow::Result<TelemetryLink> {
        let session = zenoh::open(config)
            .wait()
            .map_err(|e| anyhow!("cannot open the Zenoh session: {}", explain_open_error(&e)))?;
        let (tx, rx) = sync_channel(queue);
        let (cmd_tx, commands) = sync_channel(64);
        let dropped = Arc::new(AtomicU64::new(0));
        let robot = info.robot_id.clone();
        let info = Arc::new(Mutex::new(info));
        let (r, i) = (robot.clone(), info.clone());
        let thread = std::thread::Builder::new()
            .name("telemetry".into())
            .spawn(move || publish_loop(session, &r, rx, cmd_tx, i))
            .map_err(|e| anyhow!("cannot start the telemetry thread: {e}"))?;
        Ok(TelemetryLink {
            commands,
            tx: Some(tx),
            dropped,
            info,
            thread: Some(thread),
            robot_id: robot,
        })
    }

    /// Starts a session's streams (blocking: called before the loop starts).
    pub fn begin(&self, session_id: &str, period_s: f64) {
        self.dropped.store(0, Ordering::Relaxed);
        if let Some(tx) = &self.tx {
            let _ = tx.send(Outgoing::Begin {
                session_id: session_id.into(),
                period_s,
            });
        }
    }

    /// Updates what `rehab/<robot>/info` answers.
    pub fn update_info(&self, f: impl FnOnce(&mut RobotInfo)) {
        if let Ok(mut i) = self.info.lock() {
            f(&mut i);
        }
    }

    /// The next pending clinician command, if any (never blocks).
    pub fn next_command(&self) -> Option<zenoh::query::Query> {
        self.commands.try_recv().ok()
    }

    /// Waits up to `timeout` for a clinician command.
    pub fn wait_command(&self, timeout: Duration) -> Option<zenoh::query::Query> {
        self.commands.recv_timeout(timeout).ok()
    }

    /// Never blocks: a full queue drops the item and counts it.
    pub fn push(&self, item: Outgoing) {
        if let Some(tx) = &self.tx {
            match tx.try_send(item) {
                Ok(()) => {}
                Err(TrySendError::Full(_)) | Err(TrySendError::Disconnected(_)) => {
                    self.dropped.fetch_add(1, Ordering::Relaxed);
                }
            }
        }
    }

    pub fn dropped(&self) -> u64 {
        self.dropped.load(Ordering::Relaxed)
    }

    /// Sends the session's summary (blocking: the loop is over) and returns its statistics.
    pub fn end_session(&self, summary: serde_json::Value) -> TelemetryStats {
        let (stats_tx, stats_rx) = sync_channel(1);
        let dropped = self.dropped();
        if let Some(tx) = &self.tx {
            let _ = tx.send(Outgoing::Summary {
                body: summary,
                dropped,
                stats: stats_tx,
            });
        }
        let mut stats = stats_rx
            .recv_timeout(Duration::from_secs(5))
            .unwrap_or_default();
        stats.dropped_items = dropped;
        stats
    }

    /// Lets subscribers take the last messages, then closes the Zenoh session.
    pub fn close(mut self, linger: Duration) {
        std::thread::sleep(linger);
        self.tx.take();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for TelemetryLink {
    fn drop(&mut self) {
        self.tx.take();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// Zenoh says "Unable to connect to any of …" for a refused password as for a router that is
/// down; say which it may be.
pub fn explain_open_error(e: &zenoh::Error) -> String {
    let text = e.to_string();
    if text.contains("Unable to connect") {
        format!(
            "{text}: no router accepted the connection. Either none is listening there, or it \
             refused this session's credentials (check transport/auth/usrpwd user and password, \
             and the TLS root certificate)"
        )
    } else {
        text
    }
}

/// The session-specific publishers, declared on `Begin`.
struct Streams<'a> {
    session_id: String,
    period_s: f64,
    frames: zenoh::pubsub::Publisher<'a>,
    events: zenoh::pubsub::Publisher<'a>,
    metrics: zenoh::pubsub::Publisher<'a>,
    batch: Vec<TelemetrySample>,
    seq: u64,
    stats: TelemetryStats,
}

fn publish_loop(
    session: zenoh::Session,
    robot: &str,
    rx: Receiver<Outgoing>,
    commands: SyncSender<zenoh::query::Query>,
    info: Arc<Mutex<RobotInfo>>,
) {
    let shared = Arc::new(Mutex::new(Shared {
        session_id: String::new(),
        history: VecDeque::with_capacity(HISTORY_FRAMES),
        summaries: BTreeMap::new(),
        latest: None,
    }));
    let result = (|| -> zenoh::Result<()> {
        let _token = session
            .liveliness()
            .declare_token(alive_key(robot))
            .wait()?;
        // Commands go to the supervisor, which owns the session state; the callback only
        // queues them (a full queue answers "busy" at once).
        let _commands = session
            .declare_queryable(command_key(robot))
            .callback(move |q| {
                if let Err(TrySendError::Full(q)) = commands.try_send(q) {
                    let _ = q
                        .reply_err(
                            r#"{"accepted":false,"reason":"busy: too many pending commands"}"#,
                        )
                        .wait();
                }
            })
            .wait()?;
        let _info = session
            .declare_queryable(info_key(robot))
            .callback(move |q| {
                let body = info
                    .lock()
                    .ok()
                    .and_then(|i| serde_json::to_string(&*i).ok())
                    .unwrap_or_default();
                let _ = q
                    .reply(q.key_expr().clone(), body)
                    .encoding(Encoding::APPLICATION_JSON)
                    .wait();
            })
            .wait()?;
        let history_shared = shared.clone();
        let robot_h = robot.to_string();
        let _history = session
            .declare_queryable(session_key(robot, "*", "history"))
            .callback(move |q| {
                let (sid, frames) = match history_shared.lock() {
                    Ok(s) => (
                        s.session_id.clone(),
                        s.history.iter().cloned().collect::<Vec<_>>(),
                    ),
                    Err(_) => return,
                };
                if sid.is_empty() {
                    return;
                }
                let Ok(key) = KeyExpr::try_from(session_key(&robot_h, &sid, "history")) else {
                    return;
                };
                if q.key_expr().intersects(&key) {
                    for f in frames {
                        let _ = q.reply(key.clone(), f).wait();
                    }
                }
            })
            .wait()?;
        let summary_shared = shared.clone();
        let robot_s = robot.to_string();
        let _summaries = session
            .declare_queryable(session_key(robot, "*", "summary"))
            .callback(move |q| {
                let Ok(s) = summary_shared.lock() else { return };
                let latest = s.latest.iter().map(|b| ("latest".to_string(), b));
                let mut answered = false;
                for (sid, body) in s
                    .summaries
                    .iter()
                    .map(|(k, v)| (k.clone(), v))
                    .chain(latest)
                {
                    let Ok(key) = KeyExpr::try_from(session_key(&robot_s, &sid, "summary")) else {
                        continue;
                    };
                    if q.key_expr().intersects(&key) {
                        answered = true;
                        let _ = q
                            .reply(key, body.clone())
                            .encoding(Encoding::APPLICATION_JSON)
                            .wait();
                    }
                }
                if !answered {
                    let _ = q
                        .reply_err("no finished session of this robot matches the query")
                        .wait();
                }
            })
            .wait()?;

        let encoding = Encoding::from(FRAME_ENCODING).with_schema(FRAME_SCHEMA_VERSION.to_string());
        let mut streams: Option<Streams> = None;
        let flush = |st: &mut Streams| {
            if st.batch.is_empty() {
                return;
            }
            let frame = Frame {
                schema_version: FRAME_SCHEMA_VERSION,
                robot_id: robot.into(),
                session_id: st.session_id.clone(),
                seq: st.seq,
                period_s: st.period_s,
                samples: std::mem::take(&mut st.batch),
            };
            st.seq += 1;
            let bytes = frame.encode();
            match st.frames.put(bytes.clone()).wait() {
                Ok(()) => {
                    st.stats.frames_published += 1;
                    st.stats.samples_published += frame.samples.len() as u64;
                }
                Err(_) => st.stats.publish_errors += 1,
            }
            st.batch = frame.samples;
            st.batch.clear();
            if let Ok(mut s) = shared.lock() {
                if s.history.len() == HISTORY_FRAMES {
                    s.history.pop_front();
                }
                s.history.push_back(bytes);
            }
        };
        let handle = |item: Outgoing, streams: &mut Option<Streams>| -> zenoh::Result<()> {
            match item {
                Outgoing::Begin {
                    session_id,
                    period_s,
                } => {
                    let key = |what| session_key(robot, &session_id, what);
                    *streams = Some(Streams {
                        frames: session
                            .declare_publisher(key("frames"))
                            .encoding(encoding.clone())
                            .congestion_control(CongestionControl::Block)
                            .wait()?,
                        events: session
                            .declare_publisher(key("events"))
                            .encoding(Encoding::APPLICATION_JSON)
                            .congestion_control(CongestionControl::Block)
                            .wait()?,
                        metrics: session
                            .declare_publisher(key("metrics"))
                            .encoding(Encoding::APPLICATION_JSON)
                            .wait()?,
                        session_id: session_id.clone(),
                        period_s,
                        batch: Vec::with_capacity(TICKS_PER_FRAME),
                        seq: 0,
                        stats: TelemetryStats::default(),
                    });
                    if let Ok(mut s) = shared.lock() {
                        s.session_id = session_id;
                        s.history.clear();
                    }
                }
                Outgoing::Sample(sample) => {
                    if let Some(st) = streams.as_mut() {
                        st.batch.push(sample);
                        if st.batch.len() == TICKS_PER_FRAME {
                            flush(st);
                        }
                    }
                }
                Outgoing::Event(e) => {
                    if let Some(st) = streams.as_mut() {
                        flush(st);
                        match st.events.put(e.to_string()).wait() {
                            Ok(()) => st.stats.events_published += 1,
                            Err(_) => st.stats.publish_errors += 1,
                        }
                    }
                }
                Outgoing::Metrics(m) => {
                    if let Some(st) = streams.as_mut() {
                        match st.metrics.put(m.to_string()).wait() {
                            Ok(()) => st.stats.metrics_published += 1,
                            Err(_) => st.stats.publish_errors += 1,
                        }
                    }
                }
                Outgoing::Summary {
                    mut body,
                    dropped,
                    stats,
                } => {
                    let Some(mut st) = streams.take() else {
                        let _ = stats.send(TelemetryStats::default());
                        return Ok(());
                    };
                    flush(&mut st);
                    st.stats.dropped_items = dropped;
                    body["telemetry"] = serde_json::to_value(&st.stats).unwrap_or_default();
                    let bytes = body.to_string().into_bytes();
                    if let Ok(mut sh) = shared.lock() {
                        sh.summaries.insert(st.session_id.clone(), bytes.clone());
                        sh.latest = Some(bytes.clone());
                    }
                    let _ = session
                        .put(session_key(robot, &st.session_id, "summary"), bytes)
                        .encoding(Encoding::APPLICATION_JSON)
                        .wait();
                    let _ = stats.send(st.stats.clone());
                }
            }
            Ok(())
        };
        loop {
            let first = match rx.recv_timeout(Duration::from_millis(100)) {
                Ok(item) => item,
                Err(RecvTimeoutError::Timeout) => continue,
                Err(RecvTimeoutError::Disconnected) => break,
            };
            handle(first, &mut streams)?;
            // The rest of the supervisor's burst (it hands over what it drained every 5 ms,
            // item by item), then out with the frame: caught up. The 0.3 ms wait bounds the
            // latency it adds and keeps frames at about one burst each.
            loop {
                match rx.recv_timeout(BURST_GAP) {
                    Ok(item) => handle(item, &mut streams)?,
                    Err(RecvTimeoutError::Timeout) => break,
                    Err(RecvTimeoutError::Disconnected) => break,
                }
            }
            if let Some(st) = streams.as_mut() {
                flush(st);
            }
        }
        Ok(())
    })();
    if let Err(e) = result {
        tracing::error!("telemetry stopped: {e}");
    }
    let _ = session.close().wait();
}

/// A Zenoh configuration from a JSON5 file, with extra connect and listen endpoints.
pub fn zenoh_config(
    file: Option<&std::path::Path>,
    connect: &[String],
    listen: &[String],
) -> anyhow::Result<zenoh::Config> {
    let mut config = match file {
        Some(f) => zenoh::Config::from_file(f)
            .map_err(|e| anyhow!("{}: invalid Zenoh configuration: {e}", f.display()))?,
        None => zenoh::Config::default(),
    };
    if file.is_none() {
        config
            .insert_json5("scouting/multicast/enabled", "false")
            .map_err(|e| anyhow!("{e}"))?;
    }
    if !connect.is_empty() {
        let v = serde_json::to_string(connect)?;
        config
            .insert_json5("connect/endpoints", &v)
            .map_err(|e| anyhow!("connect endpoints {v}: {e}"))?;
    }
    if !listen.is_empty() {
        let v = serde_json::to_string(listen)?;
        config
            .insert_json5("listen/endpoints", &v)
            .map_err(|e| anyhow!("listen endpoints {v}: {e}"))?;
    }
    Ok(config)
}
