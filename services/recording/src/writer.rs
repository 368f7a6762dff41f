//! The session's recorder: one MCAP file per session, written while it runs, by a thread of its
//! own. The supervisor hands it each sample with a non-blocking send into a bounded queue: a
//! slow or full disk never stalls the loop — the queue fills, samples are counted as dropped,
//! and the session ends "record incomplete". The file is written as `NAME.mcap.part`, its
//! chunks closed and handed to the disk at least every `flush_every` (a crash of the process
//! loses at most that much),
//! and renamed to `NAME.mcap` once finished with its summary, indexes and CRCs. Memory is
//! bounded: the queue, one open chunk (≤ 1 MiB), and the writer's indexes (a few bytes per
//! message).

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, RecvTimeoutError, SyncSender, TrySendError};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use anyhow::Context;
use mcap::records::MessageHeader;
use rehab_wire::samples::{Estimate, JointState, TorqueCommand};

use crate::cdr::{CdrRecord, CdrWriter};
use crate::schema::{self, LoopTimingSample, SessionEvent, TeleopCommandRecord};

/// What a recording starts with.
#[derive(Debug, Clone)]
pub struct RecordingStart {
    /// The final file name (`….mcap`); it is written as `….mcap.part` until finished.
    pub path: PathBuf,
    /// Files kept in the recording: (name, media type, bytes) — the session's config.
    pub attachments: Vec<(String, String, Vec<u8>)>,
    /// Recording-level metadata (robot, session, controller, mode…).
    pub metadata: BTreeMap<String, String>,
    /// For the arm's frames on `/tf`.
    pub link_lengths_m: [f64; 2],
    /// The arm's frames are recorded every this many ticks (≈ 50 Hz).
    pub tf_every_ticks: u64,
    /// Queue depth, in messages.
    pub queue_len: usize,
    /// Chunks are closed and their writeback started at least this often.
    pub flush_every: Duration,
}

/// How the recording ended.
#[derive(Debug, Clone, PartialEq, serde::Serialize, schemars::JsonSchema)]
pub struct RecordOutcome {
    /// The file as finished (or, when it could not be finished, the `.part` left).
    pub path: PathBuf,
    /// Whether it ended with its summary, footer and magic, renamed to its final name.
    pub complete: bool,
    /// Messages written.
    pub messages_written: u64,
    /// Samples the queue had no room for (the writer fell behind).
    pub messages_dropped: u64,
    /// The first write error (disk full, file too large…), if any.
    pub error: Option<String>,
    /// The file's size, bytes.
    pub bytes: u64,
    /// CPU time of the recorder's thread, s.
    pub cpu_s: f64,
}

enum Entry {
    JointState(JointState),
    Estimate(Estimate),
    Command(TorqueCommand),
    Event(SessionEvent),
    Timing(LoopTimingSample),
    Teleop(TeleopCommandRecord),
    Finish(BTreeMap<String, String>),
}

/// The supervisor's handle on the recording.
pub struct Recording {
    tx: SyncSender<Entry>,
    dropped: Arc<AtomicU64>,
    thread: Option<JoinHandle<RecordOutcome>>,
}

/// An advisory lock on a whole file (`flock`); `try_only`: fail at once if another holds it.
pub fn lock_exclusive(file: &File, try_only: bool) -> std::io::Result<()> {
    use std::os::fd::AsRawFd;
    let op = libc::LOCK_EX | if try_only { libc::LOCK_NB } else { 0 };
    // SAFETY: a valid open descriptor.
    match unsafe { libc::flock(file.as_raw_fd(), op) } {
        0 => Ok(()),
        _ => Err(std::io::Error::last_os_error()),
    }
}

/// `NAME.mcap` → `NAME.mcap.part`.
pub fn part_path(path: &Path) -> PathBuf {
    let mut s = path.as_os_str().to_owned();
    s.push(".part");
    PathBuf::from(s)
}

/// The file under the writer: buffered, and `flush` (which the MCAP writer calls when it
/// closes a chunk) hands the bytes to the kernel and starts their writeback to the disk at
/// once (`sync_file_range`, not waiting for it). A killed process loses nothing the kernel
/// has; the writeback goes out in small pieces every flush period rather than in bursts. (On
/// this VM, lockstep sessions recorded with an fsync every 0.5 s stopped on 20–30 ms
/// machine-wide stalls; an fsync's flush of the virtual disk is the suspect, not proven.) The
/// finished file is fsynced.
struct SyncedFile {
    inner: BufWriter<File>,
}

impl Write for SyncedFile {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.inner.write(buf)
    }
    fn flush(&mut self) -> std::io::Result<()> {
        use std::os::fd::AsRawFd;
        self.inner.flush()?;
        // SAFETY: a valid descriptor; offset 0 and length 0 mean the whole file.
        let r = unsafe {
            libc::sync_file_range(
                self.inner.get_ref().as_raw_fd(),
                0,
                0,
                libc::SYNC_FILE_RANGE_WRITE,
            )
        };
        match r {
            0 => Ok(()),
            _ => Err(std::io::Error::last_os_error()),
        }
    }
}

impl Seek for SyncedFile {
    fn seek(&mut self, pos: SeekFrom) -> std::io::Result<u64> {
        self.inner.seek(pos)
    }
}

impl Recording {
    /// Creates the `.part` file, writes the header, the schemas and channels, the attachments,
    /// and starts the writer thread. An error here (the directory is not writable) is the
    /// caller's to report before the session starts.
    pub fn create(start: RecordingStart) -> anyhow::Result<Recording> {
        let part = part_path(&start.path);
        let file = File::create(&part).with_context(|| format!("creating {}", part.display()))?;
        // Held while the session records (the kernel drops it when the process dies): a
        // recovery never takes a live recording for a crashed one.
        lock_exclusive(&file, false).with_context(|| format!("locking {}", part.display()))?;
        let sink = SyncedFile {
            inner: BufWriter::with_capacity(256 * 1024, file),
        };
        let mut w = mcap::WriteOptions::new()
            .profile("")
            .library(concat!("rehab ", env!("CARGO_PKG_VERSION")))
            .create(sink)
            .with_context(|| format!("writing the header of {}", part.display()))?;
        let mut ids = Vec::new();
        for (topic, name, text) in schema::channels() {
            let sid = w.add_schema(name, schema::SCHEMA_ENCODING, text.as_bytes())?;
            ids.push(w.add_channel(sid, topic, schema::MESSAGE_ENCODING, &BTreeMap::new())?);
        }
        for (name, media_type, data) in &start.attachments {
            w.attach(&mcap::Attachment {
                log_time: 0,
                create_time: 0,
                name: name.clone(),
                media_type: media_type.clone(),
                data: std::borrow::Cow::Borrowed(data),
            })?;
        }
        w.write_metadata(&mcap::records::Metadata {
            name: "session".into(),
            metadata: start.metadata.clone(),
        })?;
        w.flush()
            .with_context(|| format!("writing {}", part.display()))?;
        let (tx, rx) = sync_channel(start.queue_len.max(16));
        let dropped = Arc::new(AtomicU64::new(0));
        let thread = {
            let dropped = dropped.clone();
            let channels: [u16; 7] = ids
                .try_into()
                .map_err(|_| anyhow::anyhow!("seven channels expected"))?;
            std::thread::Builder::new()
                .name("recorder".into())
                .spawn(move || {
                    WriterThread {
                        w: Some(w),
                        channels,
                        start,
                        part,
                        written: 0,
                        sequence: [0; 7],
                        js_times: vec![(u64::MAX, 0); 4096],
                        error: None,
                        dropped,
                    }
                    .run(rx)
                })?
        };
        Ok(Recording {
            tx,
            dropped,
            thread: Some(thread),
        })
    }

    fn send(&self, e: Entry) {
        match self.tx.try_send(e) {
            Ok(()) => {}
            Err(TrySendError::Full(_)) | Err(TrySendError::Disconnected(_)) => {
                self.dropped.fetch_add(1, Ordering::Relaxed);
            }
        }
    }

    /// Queues a joint state (never blocks; a full queue drops and counts it).
    pub fn joint_state(&self, js: &JointState) {
        self.send(Entry::JointState(*js));
    }

    /// Queues an estimate (as [`Recording::joint_state`]).
    pub fn estimate(&self, e: &Estimate) {
        self.send(Entry::Estimate(*e));
    }

    /// Queues a command (as [`Recording::joint_state`]).
    pub fn command(&self, c: &TorqueCommand) {
        self.send(Entry::Command(*c));
    }

    /// Queues an event (as [`Recording::joint_state`]).
    pub fn event(&self, e: SessionEvent) {
        self.send(Entry::Event(e));
    }

    /// Queues a remote-guidance input and its verdict (as [`Recording::joint_state`]).
    pub fn teleop_command(&self, t: TeleopCommandRecord) {
        self.send(Entry::Teleop(t));
    }

    /// Queues a timing sample (as [`Recording::joint_state`]).
    pub fn timing(&self, t: LoopTimingSample) {
        self.send(Entry::Timing(t));
    }

    /// Ends the recording: the summary as metadata, the MCAP summary section, fsync, rename.
    /// Waits for the writer to drain its queue (it blocks here, at the session's end, never in
    /// the loop).
    pub fn finish(mut self, summary: BTreeMap<String, String>) -> RecordOutcome {
        // The queue may be full: this one send waits for room.
        let _ = self.tx.send(Entry::Finish(summary));
        let outcome = self.thread.take().map(|t| t.join());
        match outcome {
            Some(Ok(mut o)) => {
                o.messages_dropped = self.dropped.load(Ordering::Relaxed);
                o.complete &= o.messages_dropped == 0;
                o
            }
            _ => RecordOutcome {
                path: PathBuf::new(),
                complete: false,
                messages_written: 0,
                messages_dropped: self.dropped.load(Ordering::Relaxed),
                error: Some("the recorder thread panicked".into()),
                bytes: 0,
                cpu_s: 0.0,
            },
        }
    }
}

struct WriterThread {
    w: Option<mcap::Writer<SyncedFile>>,
    channels: [u16; 7],
    start: RecordingStart,
    part: PathBuf,
    written: u64,
    sequence: [u32; 7],
    /// The plant's timestamp of recent ticks (tick % len → (tick, ns)): the log time of the
    /// tick's estimate and command.
    js_times: Vec<(u64, u64)>,
    error: Option<String>,
    dropped: Arc<AtomicU64>,
}

const JS: usize = 0;
const EST: usize = 1;
const CMD: usize = 2;
const EVENT: usize = 3;
const TIMING: usize = 4;
const TF: usize = 5;
const TELEOP: usize = 6;

fn thread_cpu_s() -> f64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: a valid out-pointer.
    unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    ts.tv_sec as f64 + ts.tv_nsec as f64 * 1e-9
}

impl WriterThread {
    fn run(mut self, rx: Receiver<Entry>) -> RecordOutcome {
        let mut last_flush = Instant::now();
        let mut buf = Vec::with_capacity(512);
        let summary = loop {
            let wait = self.start.flush_every.saturating_sub(last_flush.elapsed());
            match rx.recv_timeout(wait) {
                Ok(Entry::Finish(summary)) => break Some(summary),
                Ok(e) => buf = self.write(e, buf),
                Err(RecvTimeoutError::Timeout) => {}
                Err(RecvTimeoutError::Disconnected) => break None,
            }
            if last_flush.elapsed() >= self.start.flush_every {
                self.attempt(|w| w.flush(), "closing a chunk");
                last_flush = Instant::now();
            }
        };
        self.end(summary)
    }

    /// Runs one write; the first error is kept and ends writing (what is on disk stays
    /// readable up to the last closed chunk).
    fn attempt(
        &mut self,
        f: impl FnOnce(&mut mcap::Writer<SyncedFile>) -> mcap::McapResult<()>,
        what: &str,
    ) {
        let Some(w) = self.w.as_mut() else { return };
        if let Err(e) = f(w) {
            // The chain down to the system's error (EFBIG, ENOSPC…).
            let text = format!("{what}: {:#}", anyhow::Error::new(e));
            tracing::error!(
                "recording {}: {text}; the rest of the session is not recorded",
                self.part.display()
            );
            self.error = Some(text);
            // No more writes: the file stays readable up to its last closed chunk (dropping
            // the writer tries to finish it, and that fails the same way, harmlessly).
            self.w = None;
        }
    }

    fn log_time_of(&self, tick: u64, own: u64) -> u64 {
        match self.js_times[(tick % self.js_times.len() as u64) as usize] {
            (t, ns) if t == tick => ns,
            _ => own,
        }
    }

    fn put(&mut self, ch: usize, log_time: u64, publish_time: u64, data: &[u8]) {
        let header = MessageHeader {
            channel_id: self.channels[ch],
            sequence: self.sequence[ch],
            log_time,
            publish_time,
        };
        self.sequence[ch] = self.sequence[ch].wrapping_add(1);
        self.attempt(
            |w| w.write_to_known_channel(&header, data),
            "writing a message",
        );
        if self.w.is_some() {
            self.written += 1;
        }
    }

    fn write(&mut self, e: Entry, buf: Vec<u8>) -> Vec<u8> {
        if self.w.is_none() {
            self.dropped.fetch_add(1, Ordering::Relaxed);
            return buf;
        }
        let mut cdr = CdrWriter::with_buffer(buf);
        match e {
            Entry::JointState(js) => {
                let n = self.js_times.len() as u64;
                self.js_times[(js.tick % n) as usize] = (js.tick, js.timestamp_ns);
                js.encode_into(&mut cdr);
                self.put(JS, js.timestamp_ns, js.timestamp_ns, cdr.bytes());
                if js.tick % self.start.tf_every_ticks.max(1) == 0 {
                    let frames = schema::arm_frames(js.theta, self.start.link_lengths_m);
                    let tf = schema::encode_frame_transforms(js.timestamp_ns, &frames);
                    self.put(TF, js.timestamp_ns, js.timestamp_ns, &tf);
                }
            }
            Entry::Estimate(est) => {
                est.encode_into(&mut cdr);
                let t = self.log_time_of(est.tick, est.timestamp_ns);
                self.put(EST, t, est.timestamp_ns, cdr.bytes());
            }
            Entry::Command(c) => {
                c.encode_into(&mut cdr);
                let t = self.log_time_of(c.tick, c.timestamp_ns);
                self.put(CMD, t, c.timestamp_ns, cdr.bytes());
            }
            Entry::Event(ev) => {
                ev.encode_into(&mut cdr);
                self.put(EVENT, ev.timestamp_ns, ev.timestamp_ns, cdr.bytes());
            }
            Entry::Timing(t) => {
                t.encode_into(&mut cdr);
                self.put(TIMING, t.timestamp_ns, t.timestamp_ns, cdr.bytes());
            }
            Entry::Teleop(t) => {
                t.encode_into(&mut cdr);
                let at = self.log_time_of(t.tick, t.t_applied_ns);
                self.put(TELEOP, at, t.t_applied_ns, cdr.bytes());
            }
            Entry::Finish(_) => {}
        }
        cdr.into_bytes()
    }

    fn end(mut self, summary: Option<BTreeMap<String, String>>) -> RecordOutcome {
        if let Some(summary) = summary {
            self.attempt(
                |w| {
                    w.write_metadata(&mcap::records::Metadata {
                        name: "summary".into(),
                        metadata: summary,
                    })
                },
                "writing the summary",
            );
        }
        self.attempt(|w| w.finish().map(|_| ()), "finishing the file");
        let finished = self.w.take().map(|w| w.into_inner());
        let mut path = self.part.clone();
        if let Some(mut f) = finished {
            let synced = f.flush().and_then(|_| f.inner.get_ref().sync_all());
            match synced.and_then(|_| std::fs::rename(&self.part, &self.start.path)) {
                Ok(()) => {
                    path = self.start.path.clone();
                    if let Some(dir) = path.parent().and_then(|d| File::open(d).ok()) {
                        let _ = dir.sync_all();
                    }
                }
                Err(e) => {
                    self.error.get_or_insert(format!("finishing the file: {e}"));
                }
            }
        }
        let bytes = std::fs::metadata(&path).map_or(0, |m| m.len());
        RecordOutcome {
            complete: self.error.is_none(),
            path,
            messages_written: self.written,
            messages_dropped: 0,
            error: self.error,
            bytes,
            cpu_s: thread_cpu_s(),
        }
    }
}
