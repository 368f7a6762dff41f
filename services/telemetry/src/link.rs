//! The supervisor's Zenoh side: publishes the robot and its sessions to the clinic without
//! ever blocking the control loop.
//!
//! The supervisor hands items to [`TelemetryLink::push`], a `try_send` into a bounded queue;
//! when the queue is full the item is dropped and counted (reported in the summary). One
//! thread owns the Zenoh session and does the rest:
//! - it holds the robot's liveliness token `rehab/<robot>/alive` for as long as the link lives
//!   (one `rehab launch`, or every session of a `rehab serve` daemon);
//! - it answers `rehab/<robot>/info` ([`RobotInfo`]); it parses `rehab/<robot>/cmd` queries
//!   (at most 4 KiB read) and queues them for the supervisor, which owns the session state and
//!   only decides; answers go out on a thread of their own;
//! - per session ([`TelemetryLink::begin`]) it batches tick samples into frames, sequence-
//!   numbered from 0, encoded in CDR with their schema and its version in the Zenoh encoding, and
//!   published reliably with congestion control "block" (it may wait, the loop never does). A
//!   frame goes out once the thread has caught up with the supervisor's latest burst (no new
//!   item for 0.3 ms), or at [`TICKS_PER_FRAME`] ticks: no tick waits for a batch to fill;
//! - it publishes events and running metrics (JSON);
//! - it keeps the session's recent frames and answers `…/session/<id>/history` queries (a
//!   dashboard that joins late gets them: one reply per frame on the same key, so query with
//!   `ConsolidationMode::None`), and `…/session/<id>/summary` for every session of this run,
//!   plus `…/session/latest/summary`.

use std::collections::{BTreeMap, VecDeque};
use std::os::unix::net::UnixDatagram;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, RecvTimeoutError, SyncSender, TrySendError};

use rehab_wire::teleop::TeleopSample;
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use anyhow::anyhow;
use rehab_wire::commands::{ClinicianCommand, CommandReply, MAX_COMMAND_BYTES};

use crate::events::{RunningMetrics, SessionEvent};
use crate::ros2::{Ros2Bridge, Ros2Options};
use crate::wire::{
    alive_key, command_key, frame_encoding_schema, info_key, json_encoding_schema, schema_key,
    schemas, session_key, Frame, RobotInfo, TelemetrySample, EVENT_SCHEMA_NAME, FRAME_ENCODING,
    FRAME_SCHEMA_VERSION, METRICS_SCHEMA_NAME, SUMMARY_SCHEMA_NAME, TICKS_PER_FRAME,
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

/// How often a link that could not open its Zenoh session tries again.
const RETRY_OPEN: Duration = Duration::from_secs(1);

/// How often the publishing thread looks whether any router or peer is still connected.
const CONNECTION_CHECK: Duration = Duration::from_millis(250);

/// Connection notes kept for the supervisor to record (older ones are dropped, counted).
const MAX_NOTES: usize = 32;

/// What the telemetry thread has to say about its connection (lost, back, opened at last),
/// for the supervisor to record in the session, locally: a bounded queue it polls without
/// ever waiting.
#[derive(Default)]
struct Notes {
    pending: VecDeque<String>,
    dropped: u64,
}

fn note(notes: &Mutex<Notes>, text: String) {
    tracing::warn!("{text}");
    if let Ok(mut n) = notes.lock() {
        if n.pending.len() == MAX_NOTES {
            n.pending.pop_front();
            n.dropped += 1;
        }
        n.pending.push_back(text);
    }
}

/// What the loop hands the link's thread, in order (never waiting: a full queue drops and counts).
pub enum Outgoing {
    /// Opens a session's streams: publishers on `…/session/<id>/…`, sequence from 0.
    Begin {
        /// The session's id.
        session_id: String,
        /// Its control period, s.
        period_s: f64,
    },
    /// One tick, for the frames.
    Sample(TelemetrySample),
    /// A session event.
    Event(SessionEvent),
    /// The running metrics.
    Metrics(RunningMetrics),
    /// A remote-guidance command the robot refused, on `rehab/<robot>/teleop/refused`.
    TeleopRefusal {
        /// The lease it claimed.
        lease: u64,
        /// Its seq.
        seq: u64,
        /// The refusal's name (`rehab_common::teleop::Rejection::name`).
        reason: &'static str,
    },
    /// The final summary; ends the session's stream (remaining samples are flushed first).
    /// The session's telemetry statistics come back on `stats`.
    Summary {
        /// The summary (`summary.json`'s content).
        body: serde_json::Value,
        /// Items the loop dropped during the session.
        dropped: u64,
        /// Where the session's telemetry statistics go back.
        stats: SyncSender<TelemetryStats>,
    },
}

/// What the telemetry side did for one session, for its summary.
#[derive(Debug, Clone, Default, Serialize, schemars::JsonSchema)]
pub struct TelemetryStats {
    /// Frames published.
    pub frames_published: u64,
    /// Ticks published in them.
    pub samples_published: u64,
    /// Events published.
    pub events_published: u64,
    /// Running-metrics messages published.
    pub metrics_published: u64,
    /// Items the loop could not hand over because the queue was full.
    pub dropped_items: u64,
    /// Publications Zenoh refused.
    pub publish_errors: u64,
    /// ROS 2 messages published (`[ros2]`; each of its publish ticks sends four).
    pub ros2_messages_published: u64,
}

/// How a link queues, and what it publishes beyond the clinic's streams.
#[derive(Debug, Clone, Default)]
pub struct LinkOptions {
    /// Items the queue holds before the loop drops (and counts) them.
    pub queue: usize,
    /// The ROS 2 node (`[ros2]`), if on.
    pub ros2: Option<Ros2Options>,
    /// The JSON Schema of the session summaries, answered on
    /// `rehab/<robot>/schema/rehab_msgs/json/SessionSummary` and named in their encoding.
    pub summary_schema: Option<String>,
    /// A remote operator's payload longer than this is dropped unread (robot_pc `[teleop]`).
    pub teleop_max_bytes: usize,
}

impl LinkOptions {
    /// The summaries' encoding: JSON, with their schema's name when there is one.
    fn summary_encoding(&self) -> Encoding {
        match self.summary_schema {
            Some(_) => {
                Encoding::APPLICATION_JSON.with_schema(json_encoding_schema(SUMMARY_SCHEMA_NAME))
            }
            None => Encoding::APPLICATION_JSON,
        }
    }
}

/// The robot's Zenoh side: the link's thread publishing what the loop hands it, the
/// `info` and `cmd` queryables, the liveliness token, the command intake.
pub struct TelemetryLink {
    tx: Option<SyncSender<Outgoing>>,
    /// Clinician commands (queries on `rehab/<robot>/cmd`), parsed on Zenoh's thread, for
    /// the supervisor to decide and answer.
    commands: Receiver<ReceivedCommand>,
    /// Remote guidance (puts on `rehab/<robot>/teleop/cmd`), decoded on Zenoh's thread.
    teleop: Receiver<TeleopSample>,
    teleop_dropped: Arc<AtomicU64>,
    /// Readable when remote guidance is queued ([`TelemetryLink::teleop_wake_fd`]).
    teleop_wake: UnixDatagram,
    /// Answers on their way out, sent by a thread of their own: the supervisor's watch loop
    /// never waits on the network to reply.
    replies: SyncSender<(zenoh::query::Query, String)>,
    dropped: Arc<AtomicU64>,
    info: Arc<Mutex<RobotInfo>>,
    notes: Arc<Mutex<Notes>>,
    thread: Option<JoinHandle<()>>,
    /// The robot's id (the key space `rehab/<robot_id>/…`).
    pub robot_id: String,
}

/// Why a Zenoh session did not open, in words.
fn open_error(e: &zenoh::Error) -> String {
    format!(
        "cannot open the Zenoh session: {}",
        crate::explain_open_error(e)
    )
}

/// How the publishing thread gets its Zenoh session.
enum Opening {
    Open(zenoh::Session),
    /// It could not open (port taken, router unreachable, credentials refused): it tries
    /// again every [`RETRY_OPEN`], dropping what the loop hands it meanwhile. (Boxed: a
    /// config is twenty times a session's handle.)
    Retry(Box<zenoh::Config>),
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
        options: LinkOptions,
    ) -> anyhow::Result<TelemetryLink> {
        let session = zenoh::open(config)
            .wait()
            .map_err(|e| anyhow!(open_error(&e)))?;
        Self::spawn(Opening::Open(session), info, options, Arc::default())
    }

    /// As [`start`](Self::start), but a Zenoh that cannot open is no error: the link comes
    /// up without a session, says why (returned, and as its first note), and its thread
    /// tries again every second until it opens. A session's loop never depends on telemetry.
    pub fn start_or_retry(
        config: zenoh::Config,
        info: RobotInfo,
        options: LinkOptions,
    ) -> anyhow::Result<(TelemetryLink, Option<String>)> {
        match zenoh::open(config.clone()).wait() {
            Ok(session) => Ok((
                Self::spawn(Opening::Open(session), info, options, Arc::default())?,
                None,
            )),
            Err(e) => {
                let why = open_error(&e);
                let notes = Arc::new(Mutex::new(Notes::default()));
                note(
                    &notes,
                    format!("telemetry is offline: {why}; the session runs and is recorded here; trying again every {} s", RETRY_OPEN.as_secs()),
                );
                let link = Self::spawn(Opening::Retry(Box::new(config)), info, options, notes)?;
                Ok((link, Some(why)))
            }
        }
    }

    fn spawn(
        opening: Opening,
        info: RobotInfo,
        options: LinkOptions,
        notes: Arc<Mutex<Notes>>,
    ) -> anyhow::Result<TelemetryLink> {
        let (tx, rx) = sync_channel(options.queue);
        let (cmd_tx, commands) = sync_channel(64);
        // A second of commands at 200 Hz: a stalled supervisor drops (and counts) the rest.
        let (teleop_tx, teleop) = sync_channel(crate::teleop::QUEUE);
        let teleop_dropped = Arc::new(AtomicU64::new(0));
        let (wake, teleop_wake) = UnixDatagram::pair()?;
        wake.set_nonblocking(true)?;
        teleop_wake.set_nonblocking(true)?;
        let intake = crate::teleop::Intake {
            tx: teleop_tx,
            dropped: teleop_dropped.clone(),
            max_bytes: options.teleop_max_bytes,
            wake: Arc::new(wake),
        };
        let dropped = Arc::new(AtomicU64::new(0));
        let robot = info.robot_id.clone();
        let info = Arc::new(Mutex::new(info));
        let (r, i, n) = (robot.clone(), info.clone(), notes.clone());
        let thread = std::thread::Builder::new()
            .name("telemetry".into())
            .spawn(move || publish_loop(opening, &r, rx, (cmd_tx, intake), i, options, &n))
            .map_err(|e| anyhow!("cannot start the telemetry thread: {e}"))?;
        let (replies, pending) = sync_channel::<(zenoh::query::Query, String)>(64);
        std::thread::Builder::new()
            .name("telemetry-replies".into())
            .spawn(move || {
                while let Ok((q, body)) = pending.recv() {
                    let _ = q.reply(q.key_expr().clone(), body).wait();
                }
            })
            .map_err(|e| anyhow!("cannot start the reply thread: {e}"))?;
        Ok(TelemetryLink {
            commands,
            teleop,
            teleop_dropped,
            teleop_wake,
            replies,
            tx: Some(tx),
            dropped,
            info,
            notes,
            thread: Some(thread),
            robot_id: robot,
        })
    }

    /// The next thing the telemetry thread noted about its connection (never waits: a note
    /// the thread is writing comes on the next call).
    pub fn next_note(&self) -> Option<String> {
        self.notes.try_lock().ok()?.pending.pop_front()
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
    pub fn next_command(&self) -> Option<PendingCommand> {
        self.commands
            .try_recv()
            .ok()
            .map(|c| PendingCommand::new(c, self.replies.clone()))
    }

    /// The next remote-guidance sample, if any (never blocks).
    pub fn next_teleop(&self) -> Option<TeleopSample> {
        self.teleop.try_recv().ok()
    }

    /// Clears the wake-ups: call before draining the queue, so that a sample queued after the
    /// drain wakes the next wait.
    pub fn clear_teleop_wake(&self) {
        let mut b = [0u8; 64];
        while self.teleop_wake.recv(&mut b).is_ok() {}
    }

    /// A descriptor readable while remote guidance waits in the queue: the supervisor polls it
    /// beside its stages' statuses, so a command is passed on as it arrives.
    pub fn teleop_wake_fd(&self) -> std::os::fd::RawFd {
        std::os::fd::AsRawFd::as_raw_fd(&self.teleop_wake)
    }

    /// Remote-guidance samples dropped because the supervisor did not take them in time.
    pub fn teleop_dropped(&self) -> u64 {
        self.teleop_dropped.load(Ordering::Relaxed)
    }

    /// Waits up to `timeout` for a clinician command.
    pub fn wait_command(&self, timeout: Duration) -> Option<PendingCommand> {
        self.commands
            .recv_timeout(timeout)
            .ok()
            .map(|c| PendingCommand::new(c, self.replies.clone()))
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

    /// Items the loop could not hand over (the queue full), since the start.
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

/// A command as Zenoh's thread hands it over: the query, the command parsed (or why not),
/// and its text for the log.
struct ReceivedCommand {
    query: zenoh::query::Query,
    command: Result<ClinicianCommand, String>,
    text: String,
}

/// The payload text kept for the log and the recorded event, in characters.
const LOGGED_COMMAND_CHARS: usize = 256;

impl ReceivedCommand {
    /// Parses the query's payload, here, on Zenoh's thread: the supervisor's watch loop never
    /// parses. A payload over [`MAX_COMMAND_BYTES`] is not even copied: it is rejected as it
    /// stands (the supervisor counts it with the malformed ones).
    fn of(query: zenoh::query::Query) -> ReceivedCommand {
        let payload = query.payload();
        let len = payload.map_or(0, |p| p.len());
        let (command, text) = match payload {
            Some(_) if len > MAX_COMMAND_BYTES => (
                Err(format!(
                    "the command is {len} bytes; at most {MAX_COMMAND_BYTES} are read"
                )),
                format!("({len} bytes, not read)"),
            ),
            Some(p) => {
                let bytes = p.to_bytes();
                let text: String = String::from_utf8_lossy(&bytes)
                    .chars()
                    .take(LOGGED_COMMAND_CHARS)
                    .collect();
                (ClinicianCommand::parse(&bytes), text)
            }
            None => (ClinicianCommand::parse(&[]), String::new()),
        };
        ReceivedCommand {
            query,
            command,
            text,
        }
    }
}

/// A clinician's command (a query on `rehab/<robot>/cmd`), parsed, waiting for its answer.
pub struct PendingCommand {
    query: zenoh::query::Query,
    replies: SyncSender<(zenoh::query::Query, String)>,
    /// The command, or why it is not one (malformed, too long, not UTF-8).
    pub command: Result<ClinicianCommand, String>,
    /// The payload as text, at most 256 characters, for the log and the recorded event.
    pub text: String,
}

impl PendingCommand {
    fn new(c: ReceivedCommand, replies: SyncSender<(zenoh::query::Query, String)>) -> Self {
        PendingCommand {
            query: c.query,
            replies,
            command: c.command,
            text: c.text,
        }
    }

    /// Answers the command: handed to the reply thread, never waiting (a full queue of 64
    /// answers drops this one; the clinic's query then times out).
    pub fn reply(self, reply: &CommandReply) {
        let body = serde_json::to_string(reply).unwrap_or_default();
        let _ = self.replies.try_send((self.query, body));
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
    opening: Opening,
    robot: &str,
    rx: Receiver<Outgoing>,
    (commands, teleop): (SyncSender<ReceivedCommand>, crate::teleop::Intake),
    info: Arc<Mutex<RobotInfo>>,
    options: LinkOptions,
    notes: &Mutex<Notes>,
) {
    let shared = Arc::new(Mutex::new(Shared {
        session_id: String::new(),
        history: VecDeque::with_capacity(HISTORY_FRAMES),
        summaries: BTreeMap::new(),
        latest: None,
    }));
    let (session, running) = match opening {
        Opening::Open(session) => (session, None),
        Opening::Retry(config) => match open_when_possible(*config, &rx, &shared, notes) {
            Some(opened) => opened,
            None => return,
        },
    };
    let summary_encoding = options.summary_encoding();
    let ros2_intake = teleop.clone();
    let presence = Presence {
        robot,
        commands,
        teleop,
        info,
        shared: &shared,
        summary_schema: options.summary_schema.as_deref(),
        summary_encoding: summary_encoding.clone(),
    };
    let result = RobotPresence::declare(&session, presence).and_then(|_presence| {
        let ros2 = match &options.ros2 {
            Some(o) => Some(Ros2Bridge::declare(&session, robot, o, ros2_intake)?),
            None => None,
        };
        let mut publisher = Publisher {
            ros2,
            summary_encoding,
            session: &session,
            robot,
            shared: &shared,
            encoding: Encoding::from(FRAME_ENCODING).with_schema(frame_encoding_schema()),
            streams: None,
            connection: ConnectionWatch::new(notes),
        };
        if let Some((session_id, period_s)) = running {
            publisher.begin(session_id, period_s)?;
        }
        publisher.run(&rx)
    });
    if let Err(e) = result {
        tracing::error!("telemetry stopped: {e}");
    }
    let _ = session.close().wait();
}

/// Offline: tries to open the session every [`RETRY_OPEN`]; meanwhile takes what the loop
/// hands over (nobody to send it to), remembering the running session and keeping finished
/// sessions' summaries for the `…/summary` queryable once online. Returns the session and the
/// running session's id and period, or `None` when the link closes first.
fn open_when_possible(
    config: zenoh::Config,
    rx: &Receiver<Outgoing>,
    shared: &Mutex<Shared>,
    notes: &Mutex<Notes>,
) -> Option<(zenoh::Session, Option<(String, f64)>)> {
    let mut running = None;
    for attempt in 2u64.. {
        let until = Instant::now() + RETRY_OPEN;
        while let Some(left) = until.checked_duration_since(Instant::now()) {
            match rx.recv_timeout(left) {
                Ok(Outgoing::Begin {
                    session_id,
                    period_s,
                }) => running = Some((session_id, period_s)),
                Ok(Outgoing::Summary {
                    mut body,
                    dropped,
                    stats,
                }) => {
                    let st = TelemetryStats {
                        dropped_items: dropped,
                        ..TelemetryStats::default()
                    };
                    body["telemetry"] = serde_json::to_value(&st).unwrap_or_default();
                    if let Some((sid, _)) = running.take() {
                        keep_summary(shared, &sid, body.to_string().into_bytes());
                    }
                    let _ = stats.send(st);
                }
                Ok(
                    Outgoing::Sample(_)
                    | Outgoing::Event(_)
                    | Outgoing::Metrics(_)
                    | Outgoing::TeleopRefusal { .. },
                ) => {}
                Err(RecvTimeoutError::Timeout) => break,
                Err(RecvTimeoutError::Disconnected) => return None,
            }
        }
        if let Ok(session) = zenoh::open(config.clone()).wait() {
            note(
                notes,
                format!("telemetry is online: its Zenoh session opened on attempt {attempt}"),
            );
            return Some((session, running));
        }
    }
    None
}

/// A finished session's summary, for the `…/summary` queryable (and `latest`).
fn keep_summary(shared: &Mutex<Shared>, session_id: &str, bytes: Vec<u8>) {
    if let Ok(mut sh) = shared.lock() {
        sh.summaries.insert(session_id.to_string(), bytes.clone());
        sh.latest = Some(bytes);
    }
}

/// Whether any router or peer is connected, looked at every [`CONNECTION_CHECK`]: losing the
/// last one, and getting one back after that, are noted for the session's record.
struct ConnectionWatch<'n> {
    notes: &'n Mutex<Notes>,
    connected: bool,
    lost: bool,
    next_check: Instant,
}

impl<'n> ConnectionWatch<'n> {
    fn new(notes: &'n Mutex<Notes>) -> Self {
        ConnectionWatch {
            notes,
            connected: false,
            lost: false,
            next_check: Instant::now(),
        }
    }

    fn check(&mut self, session: &zenoh::Session) {
        if Instant::now() < self.next_check {
            return;
        }
        self.next_check = Instant::now() + CONNECTION_CHECK;
        let info = session.info();
        let routers = info.routers_zid().wait().count();
        let peers = info.peers_zid().wait().count();
        let (text, lost) = connection_change(self.connected, self.lost, routers, peers);
        if let Some(text) = text {
            note(self.notes, text);
        }
        self.lost = lost;
        self.connected = routers + peers > 0;
    }
}

/// What a look at the connection says, given the last look (`was_connected`, and whether it
/// was ever lost): losing the last router or peer is noted, and so is getting one back after
/// a loss (not the first connection: that is the normal start). Returns the note, if any, and
/// whether the connection has been lost.
fn connection_change(
    was_connected: bool,
    was_lost: bool,
    routers: usize,
    peers: usize,
) -> (Option<String>, bool) {
    match (was_connected, routers + peers > 0) {
        (true, false) => (
            Some("telemetry lost its connection: no router or peer is connected; the session goes on and is recorded here; Zenoh reconnects when it can".to_string()),
            true,
        ),
        (false, true) if was_lost => (
            Some(format!(
                "telemetry reconnected: {routers} router(s), {peers} peer(s)"
            )),
            was_lost,
        ),
        _ => (None, was_lost),
    }
}

/// What the robot holds while its link lives: the liveliness token and the queryables of
/// `cmd`, `info`, `…/history` and `…/summary`. Each callback only copies out or queues.
struct RobotPresence {
    _token: zenoh::liveliness::LivelinessToken,
    _queryables: [zenoh::query::Queryable<()>; 5],
    _teleop: zenoh::pubsub::Subscriber<()>,
}

/// What the robot's presence answers with.
struct Presence<'s> {
    robot: &'s str,
    commands: SyncSender<ReceivedCommand>,
    teleop: crate::teleop::Intake,
    info: Arc<Mutex<RobotInfo>>,
    shared: &'s Arc<Mutex<Shared>>,
    summary_schema: Option<&'s str>,
    summary_encoding: Encoding,
}

impl RobotPresence {
    fn declare(session: &zenoh::Session, p: Presence<'_>) -> zenoh::Result<RobotPresence> {
        let robot = p.robot;
        let token = session
            .liveliness()
            .declare_token(alive_key(robot))
            .wait()?;
        Ok(RobotPresence {
            _token: token,
            _queryables: [
                command_queryable(session, robot, p.commands)?,
                info_queryable(session, robot, p.info)?,
                history_queryable(session, robot, p.shared.clone())?,
                summary_queryable(session, robot, p.shared.clone(), p.summary_encoding)?,
                schema_queryable(session, robot, p.summary_schema)?,
            ],
            _teleop: teleop_subscriber(session, robot, p.teleop)?,
        })
    }
}

/// `rehab/<robot>/teleop/cmd`: a CDR message (its type the encoding's schema) with the
/// 32-byte attachment. Decoded here, stamped with the robot's clock on arrival, queued; a
/// payload that does not decode is queued too, as a malformed sample the robot counts.
fn teleop_subscriber(
    session: &zenoh::Session,
    robot: &str,
    intake: crate::teleop::Intake,
) -> zenoh::Result<zenoh::pubsub::Subscriber<()>> {
    let robot_id = robot.to_string();
    session
        .declare_subscriber(crate::wire::teleop_cmd_key(robot))
        .callback(move |sample| {
            let s = crate::teleop::native_sample(&sample, &robot_id, intake.max_bytes);
            intake.push(s);
        })
        .wait()
}

/// Commands go to the supervisor, which owns the session state; the callback only queues them
/// (a full queue answers "busy" at once).
fn command_queryable(
    session: &zenoh::Session,
    robot: &str,
    commands: SyncSender<ReceivedCommand>,
) -> zenoh::Result<zenoh::query::Queryable<()>> {
    session
        .declare_queryable(command_key(robot))
        .callback(move |q| {
            if let Err(TrySendError::Full(c)) = commands.try_send(ReceivedCommand::of(q)) {
                let _ = c
                    .query
                    .reply_err(r#"{"accepted":false,"reason":"busy: too many pending commands"}"#)
                    .wait();
            }
        })
        .wait()
}

fn info_queryable(
    session: &zenoh::Session,
    robot: &str,
    info: Arc<Mutex<RobotInfo>>,
) -> zenoh::Result<zenoh::query::Queryable<()>> {
    session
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
        .wait()
}

/// Each schema's text on its own key (`rehab/<robot>/schema/<name>`), for any query that
/// meets it (`rehab/<robot>/schema/**` gets them all).
fn schema_queryable(
    session: &zenoh::Session,
    robot: &str,
    summary_schema: Option<&str>,
) -> zenoh::Result<zenoh::query::Queryable<()>> {
    let summary = summary_schema.map(|text| {
        (
            SUMMARY_SCHEMA_NAME,
            text.to_string(),
            "application/schema+json",
        )
    });
    let answers: Vec<(KeyExpr<'static>, String, Encoding)> = schemas()
        .into_iter()
        .chain(summary)
        .filter_map(|(name, text, encoding)| {
            let key = KeyExpr::try_from(schema_key(robot, name)).ok()?;
            Some((key, text, Encoding::from(encoding)))
        })
        .collect();
    session
        .declare_queryable(schema_key(robot, "**"))
        .callback(move |q| {
            for (key, text, encoding) in &answers {
                if q.key_expr().intersects(key) {
                    let _ = q
                        .reply(key.clone(), text.clone())
                        .encoding(encoding.clone())
                        .wait();
                }
            }
        })
        .wait()
}

/// The current session's recent frames, one reply per frame on the same key.
fn history_queryable(
    session: &zenoh::Session,
    robot: &str,
    shared: Arc<Mutex<Shared>>,
) -> zenoh::Result<zenoh::query::Queryable<()>> {
    let robot = robot.to_string();
    session
        .declare_queryable(session_key(&robot, "*", "history"))
        .callback(move |q| {
            let (sid, frames) = match shared.lock() {
                Ok(s) => (
                    s.session_id.clone(),
                    s.history.iter().cloned().collect::<Vec<_>>(),
                ),
                Err(_) => return,
            };
            if sid.is_empty() {
                return;
            }
            let Ok(key) = KeyExpr::try_from(session_key(&robot, &sid, "history")) else {
                return;
            };
            if q.key_expr().intersects(&key) {
                for f in frames {
                    let _ = q.reply(key.clone(), f).wait();
                }
            }
        })
        .wait()
}

/// The summary of every session of this run, and `latest`.
fn summary_queryable(
    session: &zenoh::Session,
    robot: &str,
    shared: Arc<Mutex<Shared>>,
    encoding: Encoding,
) -> zenoh::Result<zenoh::query::Queryable<()>> {
    let robot = robot.to_string();
    session
        .declare_queryable(session_key(&robot, "*", "summary"))
        .callback(move |q| {
            let Ok(s) = shared.lock() else { return };
            let latest = s.latest.iter().map(|b| ("latest".to_string(), b));
            let mut answered = false;
            for (sid, body) in s
                .summaries
                .iter()
                .map(|(k, v)| (k.clone(), v))
                .chain(latest)
            {
                let Ok(key) = KeyExpr::try_from(session_key(&robot, &sid, "summary")) else {
                    continue;
                };
                if q.key_expr().intersects(&key) {
                    answered = true;
                    let _ = q.reply(key, body.clone()).encoding(encoding.clone()).wait();
                }
            }
            if !answered {
                let _ = q
                    .reply_err("no finished session of this robot matches the query")
                    .wait();
            }
        })
        .wait()
}

/// The publishing side of the thread: turns the supervisor's items into frames and messages.
struct Publisher<'a> {
    session: &'a zenoh::Session,
    robot: &'a str,
    shared: &'a Mutex<Shared>,
    encoding: Encoding,
    streams: Option<Streams<'a>>,
    connection: ConnectionWatch<'a>,
    /// The ROS 2 node (`[ros2]`), if on.
    ros2: Option<Ros2Bridge<'a>>,
    summary_encoding: Encoding,
}

impl<'a> Publisher<'a> {
    /// Until the link closes: take the supervisor's burst (it hands over what it drained every
    /// 5 ms, item by item), then out with the frame once caught up. The 0.3 ms gap bounds the
    /// latency it adds and keeps frames at about one burst each.
    fn run(&mut self, rx: &Receiver<Outgoing>) -> zenoh::Result<()> {
        loop {
            self.connection.check(self.session);
            let first = match rx.recv_timeout(Duration::from_millis(100)) {
                Ok(item) => item,
                Err(RecvTimeoutError::Timeout) => continue,
                Err(RecvTimeoutError::Disconnected) => return Ok(()),
            };
            self.handle(first)?;
            while let Ok(item) = rx.recv_timeout(BURST_GAP) {
                self.handle(item)?;
            }
            self.flush();
        }
    }

    fn handle(&mut self, item: Outgoing) -> zenoh::Result<()> {
        match item {
            Outgoing::Begin {
                session_id,
                period_s,
            } => self.begin(session_id, period_s)?,
            Outgoing::Sample(sample) => {
                if let Some(r) = self.ros2.as_mut() {
                    r.on_sample(&sample);
                }
                if let Some(st) = self.streams.as_mut() {
                    st.batch.push(sample);
                    if st.batch.len() == TICKS_PER_FRAME {
                        self.flush();
                    }
                }
            }
            Outgoing::Event(e) => {
                // A frame's ticks precede the event that follows them.
                self.flush();
                if let Some(st) = self.streams.as_mut() {
                    put_json(&st.events, &e, &mut st.stats, |s| &mut s.events_published);
                }
            }
            Outgoing::Metrics(m) => {
                if let Some(st) = self.streams.as_mut() {
                    put_json(&st.metrics, &m, &mut st.stats, |s| &mut s.metrics_published);
                }
            }
            Outgoing::TeleopRefusal { lease, seq, reason } => {
                let body = serde_json::json!({"lease": lease, "seq": seq, "reason": reason});
                let _ = self
                    .session
                    .put(
                        crate::wire::teleop_refused_key(self.robot),
                        body.to_string(),
                    )
                    .encoding(Encoding::APPLICATION_JSON)
                    .congestion_control(zenoh::qos::CongestionControl::Drop)
                    .wait();
            }
            Outgoing::Summary {
                body,
                dropped,
                stats,
            } => self.summary(body, dropped, stats),
        }
        Ok(())
    }

    /// Opens a session's streams: publishers on `…/session/<id>/…`, sequence from 0.
    fn begin(&mut self, session_id: String, period_s: f64) -> zenoh::Result<()> {
        let key = |what| session_key(self.robot, &session_id, what);
        if let Some(r) = self.ros2.as_mut() {
            r.begin(period_s);
        }
        let json = Encoding::APPLICATION_JSON;
        self.streams = Some(Streams {
            frames: self
                .session
                .declare_publisher(key("frames"))
                .encoding(self.encoding.clone())
                .congestion_control(CongestionControl::Block)
                .wait()?,
            events: self
                .session
                .declare_publisher(key("events"))
                .encoding(
                    json.clone()
                        .with_schema(json_encoding_schema(EVENT_SCHEMA_NAME)),
                )
                .congestion_control(CongestionControl::Block)
                .wait()?,
            metrics: self
                .session
                .declare_publisher(key("metrics"))
                .encoding(json.with_schema(json_encoding_schema(METRICS_SCHEMA_NAME)))
                .wait()?,
            session_id: session_id.clone(),
            period_s,
            batch: Vec::with_capacity(TICKS_PER_FRAME),
            seq: 0,
            stats: TelemetryStats::default(),
        });
        if let Ok(mut s) = self.shared.lock() {
            s.session_id = session_id;
            s.history.clear();
        }
        Ok(())
    }

    /// Publishes the batch as one frame and keeps it for late joiners.
    fn flush(&mut self) {
        let Some(st) = self.streams.as_mut() else {
            return;
        };
        if st.batch.is_empty() {
            return;
        }
        let frame = Frame {
            schema_version: FRAME_SCHEMA_VERSION,
            robot_id: self.robot.into(),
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
        if let Ok(mut s) = self.shared.lock() {
            if s.history.len() == HISTORY_FRAMES {
                s.history.pop_front();
            }
            s.history.push_back(bytes);
        }
    }

    /// Ends the session's stream: what is left goes out, then the summary (put, and kept for
    /// the summary queryable); the statistics go back to the supervisor.
    fn summary(
        &mut self,
        mut body: serde_json::Value,
        dropped: u64,
        stats: SyncSender<TelemetryStats>,
    ) {
        self.flush();
        let Some(mut st) = self.streams.take() else {
            let _ = stats.send(TelemetryStats::default());
            return;
        };
        st.stats.dropped_items = dropped;
        if let Some(r) = &self.ros2 {
            st.stats.ros2_messages_published = r.published;
            st.stats.publish_errors += r.errors;
        }
        body["telemetry"] = serde_json::to_value(&st.stats).unwrap_or_default();
        let bytes = body.to_string().into_bytes();
        keep_summary(self.shared, &st.session_id, bytes.clone());
        let _ = self
            .session
            .put(session_key(self.robot, &st.session_id, "summary"), bytes)
            .encoding(self.summary_encoding.clone())
            .wait();
        let _ = stats.send(st.stats.clone());
    }
}

/// Puts a JSON message, counting it (or the error) in the session's statistics.
fn put_json(
    publisher: &zenoh::pubsub::Publisher<'_>,
    message: &impl Serialize,
    stats: &mut TelemetryStats,
    counter: fn(&mut TelemetryStats) -> &mut u64,
) {
    let body = serde_json::to_string(message).unwrap_or_default();
    match publisher.put(body).wait() {
        Ok(()) => *counter(stats) += 1,
        Err(_) => stats.publish_errors += 1,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_notes_keep_the_newest_32_and_count_the_ones_dropped() {
        let notes = Mutex::new(Notes::default());
        for i in 0..40 {
            note(&notes, format!("note {i}"));
        }
        let n = notes.lock().unwrap();
        assert_eq!(n.pending.len(), MAX_NOTES);
        assert_eq!(n.dropped, 8);
        assert_eq!(n.pending.front().map(String::as_str), Some("note 8"));
        assert_eq!(n.pending.back().map(String::as_str), Some("note 39"));
    }

    #[test]
    fn a_lost_connection_is_noted_and_so_is_its_return_but_not_the_first_connection() {
        // The start: connected for the first time, nothing to say.
        assert_eq!(connection_change(false, false, 1, 0), (None, false));
        // Connected and still: nothing.
        assert_eq!(connection_change(true, false, 1, 0), (None, false));
        // The last router gone.
        let (text, lost) = connection_change(true, false, 0, 0);
        assert!(text.unwrap().contains("lost its connection"));
        assert!(lost);
        // Still gone: said once, not every look.
        assert_eq!(connection_change(false, true, 0, 0), (None, true));
        // Back, through a peer.
        let (text, lost) = connection_change(false, true, 0, 2);
        assert_eq!(
            text.as_deref(),
            Some("telemetry reconnected: 0 router(s), 2 peer(s)")
        );
        assert!(
            lost,
            "the session's connection was lost once: a later loss is noted again"
        );
        // Never connected, never lost: the offline start is noted elsewhere (start_or_retry).
        assert_eq!(connection_change(false, false, 0, 0), (None, false));
    }
}
