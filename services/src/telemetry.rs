//! The supervisor's Zenoh side: publishes the session to the clinic without ever blocking the
//! control loop.
//!
//! The supervisor hands items to [`TelemetryLink::push`], a `try_send` into a bounded queue;
//! when the queue is full the item is dropped and counted (reported in the summary). One
//! thread owns the Zenoh session and does the rest:
//! - it holds the robot's liveliness token `rehab/<robot>/alive`;
//! - it batches tick samples into frames of [`TICKS_PER_FRAME`], sequence-numbered, encoded
//!   with postcard and the schema version in the Zenoh encoding, and published reliably with
//!   congestion control "block" (it may wait, the loop never does);
//! - it publishes events and running metrics (JSON);
//! - it keeps the session's recent frames and answers `…/history` queries (a dashboard that
//!   joins late gets them: one reply per frame on the same key, so query with
//!   `ConsolidationMode::None`), and answers `…/summary` queries (this session, and `latest`).

use std::collections::VecDeque;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, RecvTimeoutError, SyncSender, TrySendError};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;

use anyhow::anyhow;
use rehab_common::telemetry::{
    alive_key, command_key, session_key, Frame, TelemetrySample, FRAME_ENCODING,
    FRAME_SCHEMA_VERSION, TICKS_PER_FRAME,
};
use serde::Serialize;
use zenoh::bytes::Encoding;
use zenoh::qos::CongestionControl;
use zenoh::Wait;

/// Frames kept for late joiners: 10 s at 1 kHz.
pub const HISTORY_FRAMES: usize = 500;

pub enum Outgoing {
    Sample(TelemetrySample),
    Event(serde_json::Value),
    Metrics(serde_json::Value),
    /// The final summary; ends the session's stream (remaining samples are flushed first).
    Summary(serde_json::Value),
}

/// What the telemetry side did, for the summary.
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
    thread: Option<JoinHandle<TelemetryStats>>,
    pub robot_id: String,
    pub session_id: String,
}

struct Shared {
    history: VecDeque<Vec<u8>>,
    summary: Option<Vec<u8>>,
}

impl TelemetryLink {
    /// Opens the Zenoh session (on this thread, so a bad config or an unreachable router is
    /// an error before the session starts) and starts the publishing thread.
    pub fn start(
        config: zenoh::Config,
        robot_id: &str,
        session_id: &str,
        queue: usize,
    ) -> anyhow::Result<TelemetryLink> {
        let session = zenoh::open(config)
            .wait()
            .map_err(|e| anyhow!("cannot open the Zenoh session: {e}"))?;
        let (tx, rx) = sync_channel(queue);
        let (cmd_tx, commands) = sync_channel(64);
        let dropped = Arc::new(AtomicU64::new(0));
        let (robot, sid) = (robot_id.to_string(), session_id.to_string());
        let thread = std::thread::Builder::new()
            .name("telemetry".into())
            .spawn(move || publish_loop(session, &robot, &sid, rx, cmd_tx))
            .map_err(|e| anyhow!("cannot start the telemetry thread: {e}"))?;
        Ok(TelemetryLink {
            commands,
            tx: Some(tx),
            dropped,
            thread: Some(thread),
            robot_id: robot_id.into(),
            session_id: session_id.into(),
        })
    }

    /// The next pending clinician command, if any (never blocks).
    pub fn next_command(&self) -> Option<zenoh::query::Query> {
        self.commands.try_recv().ok()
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

    /// Sends the summary (blocking: the loop is over), closes the session and returns the stats.
    pub fn finish(mut self, summary: serde_json::Value, linger: Duration) -> TelemetryStats {
        if let Some(tx) = self.tx.take() {
            let _ = tx.send(Outgoing::Summary(summary));
            drop(tx);
        }
        std::thread::sleep(linger);
        let mut stats = self
            .thread
            .take()
            .and_then(|t| t.join().ok())
            .unwrap_or_default();
        stats.dropped_items = self.dropped();
        stats
    }
}

fn publish_loop(
    session: zenoh::Session,
    robot: &str,
    sid: &str,
    rx: Receiver<Outgoing>,
    commands: SyncSender<zenoh::query::Query>,
) -> TelemetryStats {
    let mut stats = TelemetryStats::default();
    let shared = Arc::new(Mutex::new(Shared {
        history: VecDeque::with_capacity(HISTORY_FRAMES),
        summary: None,
    }));
    let result = (|| -> zenoh::Result<()> {
        let _token = session
            .liveliness()
            .declare_token(alive_key(robot))
            .wait()?;
        let encoding = Encoding::from(FRAME_ENCODING).with_schema(FRAME_SCHEMA_VERSION.to_string());
        let frames = session
            .declare_publisher(session_key(robot, sid, "frames"))
            .encoding(encoding)
            .congestion_control(CongestionControl::Block)
            .wait()?;
        let events = session
            .declare_publisher(session_key(robot, sid, "events"))
            .encoding(Encoding::APPLICATION_JSON)
            .congestion_control(CongestionControl::Block)
            .wait()?;
        let metrics = session
            .declare_publisher(session_key(robot, sid, "metrics"))
            .encoding(Encoding::APPLICATION_JSON)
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
        let history_shared = shared.clone();
        let _history = session
            .declare_queryable(session_key(robot, sid, "history"))
            .callback(move |q| {
                let frames: Vec<Vec<u8>> = history_shared
                    .lock()
                    .map(|s| s.history.iter().cloned().collect())
                    .unwrap_or_default();
                for f in frames {
                    let _ = q.reply(q.key_expr().clone(), f).wait();
                }
            })
            .wait()?;
        let summary_shared = shared.clone();
        let (this_summary, latest_summary) = (
            session_key(robot, sid, "summary"),
            session_key(robot, "latest", "summary"),
        );
        let _summaries = [this_summary.clone(), latest_summary]
            .into_iter()
            .map(|key| {
                let s = summary_shared.clone();
                session
                    .declare_queryable(key)
                    .callback(move |q| {
                        let body = s.lock().ok().and_then(|s| s.summary.clone());
                        match body {
                            Some(b) => {
                                let _ = q
                                    .reply(q.key_expr().clone(), b)
                                    .encoding(Encoding::APPLICATION_JSON)
                                    .wait();
                            }
                            None => {
                                let _ = q.reply_err("the session has not finished yet").wait();
                            }
                        }
                    })
                    .wait()
            })
            .collect::<zenoh::Result<Vec<_>>>()?;

        let mut batch: Vec<TelemetrySample> = Vec::with_capacity(TICKS_PER_FRAME);
        let mut seq = 0u64;
        let mut flush = |batch: &mut Vec<TelemetrySample>, stats: &mut TelemetryStats| {
            if batch.is_empty() {
                return;
            }
            let frame = Frame {
                schema_version: FRAME_SCHEMA_VERSION,
                robot_id: robot.into(),
                session_id: sid.into(),
                seq,
                samples: std::mem::take(batch),
            };
            seq += 1;
            let bytes = frame.encode();
            match frames.put(bytes.clone()).wait() {
                Ok(()) => {
                    stats.frames_published += 1;
                    stats.samples_published += frame.samples.len() as u64;
                }
                Err(_) => stats.publish_errors += 1,
            }
            if let Ok(mut s) = shared.lock() {
                if s.history.len() == HISTORY_FRAMES {
                    s.history.pop_front();
                }
                s.history.push_back(bytes);
            }
        };
        loop {
            match rx.recv_timeout(Duration::from_millis(100)) {
                Ok(Outgoing::Sample(s)) => {
                    batch.push(s);
                    if batch.len() == TICKS_PER_FRAME {
                        flush(&mut batch, &mut stats);
                    }
                }
                Ok(Outgoing::Event(e)) => {
                    flush(&mut batch, &mut stats);
                    match events.put(e.to_string()).wait() {
                        Ok(()) => stats.events_published += 1,
                        Err(_) => stats.publish_errors += 1,
                    }
                }
                Ok(Outgoing::Metrics(m)) => match metrics.put(m.to_string()).wait() {
                    Ok(()) => stats.metrics_published += 1,
                    Err(_) => stats.publish_errors += 1,
                },
                Ok(Outgoing::Summary(mut s)) => {
                    flush(&mut batch, &mut stats);
                    s["telemetry"] = serde_json::to_value(&stats).unwrap_or_default();
                    let body = s.to_string().into_bytes();
                    if let Ok(mut sh) = shared.lock() {
                        sh.summary = Some(body.clone());
                    }
                    let _ = session
                        .put(this_summary.clone(), body)
                        .encoding(Encoding::APPLICATION_JSON)
                        .wait();
                }
                Err(RecvTimeoutError::Timeout) => {}
                Err(RecvTimeoutError::Disconnected) => break,
            }
        }
        Ok(())
    })();
    if let Err(e) = result {
        tracing::error!("telemetry stopped: {e}");
        stats.publish_errors += 1;
    }
    let _ = session.close().wait();
    stats
}

/// A Zenoh configuration from a JSON5 file, with extra connect endpoints.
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
