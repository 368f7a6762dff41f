//! Helpers for the multi-process integration tests in `tests/tests/`: where the release
//! binaries are, isolated service prefixes (tests run in parallel), launching the group,
//! reading what it wrote, and finding a stage's process.

// Others build on this crate: every public item says what it is.
#![deny(missing_docs)]

pub mod postgres;

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

/// Every test of a binary that launches a group takes this lock. Real-time runs on the one
/// real-time core would disturb each other; and on this 2-vCPU VM a lockstep group finishing
/// beside a real-time one was seen to stall the whole core for over 20 ms (the running group
/// then stops protectively, as it must).
pub static REALTIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// Takes [`REALTIME`] (a test that panicked holding it does not poison it for the others).
pub fn realtime_lock() -> std::sync::MutexGuard<'static, ()> {
    REALTIME.lock().unwrap_or_else(|e| e.into_inner())
}

/// The machine's stalls the session's probes saw (SCHED_FIFO 99 on every CPU, each wake-up
/// 300 µs or more late) that overlap `[from_ns, to_ns]` (monotonic ns, the samples' clock):
/// `(cpu, when, how late in µs)`. Empty when the probes did not get their priority: then
/// nothing they saw is evidence.
pub fn machine_stalls_within(
    summary: &serde_json::Value,
    from_ns: u64,
    to_ns: u64,
) -> Vec<(u64, u64, f64)> {
    let m = &summary["machine_stalls"];
    if m["realtime"] != true {
        return Vec::new();
    }
    m["stalls"]
        .as_array()
        .map(|a| {
            a.iter()
                .filter_map(|s| {
                    Some((
                        s["cpu"].as_u64()?,
                        s["at_ns"].as_u64()?,
                        s["late_us"].as_f64()?,
                    ))
                })
                .filter(|(_, at, late)| *at <= to_ns && at + (late * 1e3) as u64 >= from_ns)
                .collect()
        })
        .unwrap_or_default()
}

/// A real-time session's missed ticks, told apart: those the machine is caught causing and the
/// product's own. A missed tick (its command held, or periods the plant lost to an overrun) is
/// the machine's when the session's probes saw the loop's CPU stall (each 300 µs or more, at
/// SCHED_FIFO 99 above every stage) in the periods before its sample went out; every other one
/// is the product's.
#[derive(Debug, Clone, Copy)]
pub struct MissedTicks {
    /// Periods the session ran (ticks, with those an overrun lost).
    pub periods: u64,
    /// Periods whose command was held or lost.
    pub missed: u64,
    /// Of those, the ones a stall of the machine explains.
    pub by_the_machine: u64,
}

impl MissedTicks {
    /// The missed ticks of a session's `ticks.csv` in `out`, against the stalls in its summary.
    pub fn of(out: &OutDir, summary: &serde_json::Value) -> MissedTicks {
        const PERIOD_NS: u64 = 1_000_000;
        let cpu = summary["placement"]["plant_cpu"].as_u64();
        let stalls: Vec<(u64, u64)> = machine_stalls_within(summary, 0, u64::MAX)
            .into_iter()
            .filter(|(c, _, _)| cpu.is_none_or(|cpu| *c == cpu))
            .map(|(_, at, late_us)| (at, at + (late_us * 1e3) as u64))
            .collect();
        let caught = |from: u64, to: u64| stalls.iter().any(|&(a, b)| a <= to && b >= from);
        let t = out.ticks();
        let (mut m, mut overruns) = (
            MissedTicks {
                periods: 0,
                missed: 0,
                by_the_machine: 0,
            },
            0,
        );
        for r in (0..t.rows.len()).filter(|&r| t.u64(r, "parts") & 1 != 0) {
            let ts = t.u64(r, "js_timestamp_ns");
            let lost = t.u64(r, "overrun_ticks").saturating_sub(overruns);
            overruns = overruns.max(t.u64(r, "overrun_ticks"));
            let held = u64::from(t.u64(r, "tick") > 0 && t.u64(r, "held_command") == 1);
            m.periods += 1 + lost;
            if lost + held > 0 {
                m.missed += lost + held;
                if caught(ts.saturating_sub((lost + 2) * PERIOD_NS), ts) {
                    m.by_the_machine += lost + held;
                }
            }
        }
        m
    }

    /// The missed ticks, as a fraction of the periods.
    pub fn fraction(&self) -> f64 {
        self.missed as f64 / self.periods.max(1) as f64
    }

    /// The product's own missed ticks, as a fraction of the periods.
    pub fn own_fraction(&self) -> f64 {
        (self.missed - self.by_the_machine) as f64 / self.periods.max(1) as f64
    }
}

/// The product's own missed ticks (those no stall of the machine explains) at most 2 % of the
/// periods, and all of them at most 25 %, whatever the machine did: fixed ceilings, nothing
/// the same run measured can raise them.
pub fn missed_within_noise(
    out: &OutDir,
    summary: &serde_json::Value,
) -> Result<MissedTicks, String> {
    let m = MissedTicks::of(out, summary);
    match (m.own_fraction() <= 0.02, m.fraction() <= 0.25) {
        (true, true) => Ok(m),
        _ => Err(format!(
            "missed {} of {} periods ({:.2} %, ceiling 25 %), {} of them not explained by a stall of the machine ({:.2} %, ceiling 2 %)",
            m.missed,
            m.periods,
            100.0 * m.fraction(),
            m.missed - m.by_the_machine,
            100.0 * m.own_fraction()
        )),
    }
}

/// The recording a session's summary names.
pub fn recording_of(summary: &serde_json::Value) -> PathBuf {
    PathBuf::from(
        summary["recording"]["path"]
            .as_str()
            .unwrap_or_else(|| panic!("no recording in {summary}")),
    )
}

/// `rehab report FILE --out PAGE`: the page's text.
pub fn report_page(file: &Path, page: &Path) -> String {
    let mut c = Command::new(release_bin("rehab"));
    c.arg("report").arg(file).arg("--out").arg(page);
    let o = run(c);
    assert!(
        o.status.success(),
        "rehab report {}: {}",
        file.display(),
        stderr(&o)
    );
    std::fs::read_to_string(page).expect("the page")
}

/// The session states a summary's transitions entered, in order.
pub fn states_entered(summary: &serde_json::Value) -> Vec<&str> {
    summary["transitions"]
        .as_array()
        .map(|ts| ts.iter().filter_map(|t| t["to"].as_str()).collect())
        .unwrap_or_default()
}

/// The shipped hold time: a plant whose commands stop coming stops protectively after it.
pub const HOLD_NS: u64 = 20_000_000;

/// The most stall time one CPU accumulated among `stalls` (`(cpu, at, µs)`), in µs.
pub fn worst_cpu_stall_us(stalls: &[(u64, u64, f64)]) -> f64 {
    let mut per_cpu: std::collections::BTreeMap<u64, f64> = Default::default();
    for &(cpu, _, late_us) in stalls {
        *per_cpu.entry(cpu).or_default() += late_us;
    }
    per_cpu.into_values().fold(0.0, f64::max)
}

/// A session that should have finished but the plant stopped, explained by the machine: the
/// probes caught one CPU stalled for at least half the hold time within the hold time (and two
/// periods) before the stop. A stage that stalls the loop by itself on a calm machine is a
/// regression and gets no excuse, and neither does the supervisor's own diagnosis alone
/// (`machine_stall`: a stage waiting behind a slow plant could earn it). `Some(why)` to retry.
pub fn unexpected_stop_explained(summary: &serde_json::Value) -> Option<String> {
    let stop_ns = summary["plant_stop"]["timestamp_ns"].as_u64()?;
    let from = stop_ns.saturating_sub(HOLD_NS + 2_000_000);
    let stalls = machine_stalls_within(summary, from, stop_ns);
    let worst_cpu_us = worst_cpu_stall_us(&stalls);
    (worst_cpu_us >= HOLD_NS as f64 / 2e3).then(|| {
        format!(
            "the plant stopped ({}) while the probes caught a CPU stalled {worst_cpu_us:.0} µs in the {:.0} ms before: {stalls:?} (cpu, at, µs)",
            summary["plant_stop"]["reason"],
            (stop_ns - from) as f64 / 1e6
        )
    })
}

/// A lockstep session the plant stopped while a stage was runnable but not run for half the
/// hold time or more, by the kernel's own account (the supervisor's `/proc/<pid>/schedstat`
/// reading over the window before the stop). In lockstep the stages run unpinned at normal
/// priority, where the test command's other processes on two CPUs can starve them, and the
/// probes, which see only what preempts SCHED_FIFO 99, cannot. Real-time sessions get no such
/// excuse (their stages run above everything but the plant, which can starve them itself).
pub fn lockstep_stage_starved(summary: &serde_json::Value) -> Option<String> {
    if summary["timing"]["mode"] != "lockstep" || summary["plant_stop"].is_null() {
        return None;
    }
    let failure = summary["failure"].as_str()?;
    let (_, after) = failure.split_once("was runnable but waited ")?;
    let waited_ms: u64 = after.split_once(" ms")?.0.parse().ok()?;
    (waited_ms as f64 * 1e6 >= HOLD_NS as f64 / 2.0)
        .then(|| format!("lockstep stopped, the kernel measured: {failure}"))
}

/// A session the machine stopped, by its summary: the probes' account
/// ([`unexpected_stop_explained`]) or, lockstep, the kernel's ([`lockstep_stage_starved`]).
pub fn stopped_by_the_machine(summary: &serde_json::Value) -> Option<String> {
    unexpected_stop_explained(summary).or_else(|| lockstep_stage_starved(summary))
}

/// A `rehab launch` that failed, its session stopped by the machine ([`stopped_by_the_machine`]).
pub fn machine_stopped(o: &Output, out: &OutDir) -> Option<String> {
    if o.status.success() {
        return None;
    }
    stopped_by_the_machine(&out.summary())
}

/// Says that a test runs again and why, where the test command's output shows it (straight
/// to fd 2: the harness captures `println!` of passing tests), and appends it to
/// `$REHAB_RETRY_LOG`, which `scripts/test` counts at the end.
pub fn note_retry(test: &str, why: &str) {
    let line = format!("RETRY {test}: {}\n", why.replace('\n', " "));
    // SAFETY: writes a valid buffer to fd 2.
    unsafe { libc::write(2, line.as_ptr().cast(), line.len()) };
    if let Ok(path) = std::env::var("REHAB_RETRY_LOG") {
        use std::io::Write;
        if let Ok(mut f) = std::fs::OpenOptions::new()
            .append(true)
            .create(true)
            .open(path)
        {
            let _ = f.write_all(line.as_bytes());
        }
    }
}

/// Runs `attempt` (numbered from 0) until `excuse` finds nothing to excuse in what it gave, at
/// most `attempts` times: each run again is noted ([`note_retry`]) with the excuse, which must
/// be a cause the product measured over the window that failed (the probes saw the machine
/// stall), never what the fault under test causes. The last attempt is returned as it is.
pub fn with_attempts<T>(
    test: &str,
    attempts: usize,
    mut attempt: impl FnMut(usize) -> T,
    mut excuse: impl FnMut(&T) -> Option<String>,
) -> T {
    let mut n = 0;
    loop {
        let got = attempt(n);
        match excuse(&got) {
            Some(why) if n + 1 < attempts => note_retry(test, &why),
            _ => return got,
        }
        n += 1;
    }
}

/// `target/release/<name>`, next to the test executable's `deps/` directory.
pub fn release_bin(name: &str) -> PathBuf {
    let exe = std::env::current_exe().expect("test executable");
    let dir = exe.parent().and_then(Path::parent).expect("target/release");
    let path = dir.join(name);
    assert!(
        path.exists(),
        "{} is missing: build the workspace first (scripts/test does)",
        path.display()
    );
    path
}

/// The repository's `config/` directory.
pub fn config_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../config")
}

/// The committed session file `config/session/<name>.toml`.
pub fn session(name: &str) -> PathBuf {
    config_dir().join(format!("session/{name}.toml"))
}

/// A service prefix no other test or group uses; its /dev/shm files go when dropped.
pub struct Prefix(pub String);

impl Prefix {
    /// A prefix of this test's own (tag and process id), its leftover files removed.
    pub fn new(tag: &str) -> Prefix {
        let p = Prefix(format!("t{}{}_", tag, std::process::id()));
        p.remove_files();
        p
    }
    /// The files under `/dev/shm` that carry this prefix.
    pub fn shm_files(&self) -> Vec<String> {
        std::fs::read_dir("/dev/shm")
            .map(|d| {
                d.flatten()
                    .map(|e| e.file_name().to_string_lossy().to_string())
                    .filter(|n| n.starts_with(&self.0))
                    .collect()
            })
            .unwrap_or_default()
    }
    fn remove_files(&self) {
        for f in self.shm_files() {
            let _ = std::fs::remove_file(Path::new("/dev/shm").join(f));
        }
    }
}

impl Drop for Prefix {
    fn drop(&mut self) {
        self.remove_files();
    }
}

/// A scratch output directory, removed when dropped.
pub struct OutDir(pub PathBuf);

impl OutDir {
    /// An empty directory of this test's own under the temporary directory.
    pub fn new(tag: &str) -> OutDir {
        let d = std::env::temp_dir().join(format!("rehab-it-{}-{tag}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        OutDir(d)
    }
    /// The last plant tick a crash now would leave readable: the highest `/joint_state` tick
    /// in the session's `.mcap.part` up to its last whole chunk (`None`: no such file yet, or
    /// nothing readable in it).
    pub fn readable_tick_in_part(&self) -> Option<u64> {
        use rehab_recording::read::{Recorded, RecordingFile};
        let part = std::fs::read_dir(&self.0)
            .ok()?
            .filter_map(Result::ok)
            .map(|e| e.path())
            .find(|p| p.to_string_lossy().ends_with(".mcap.part"))?;
        let mut last = None;
        RecordingFile::open(&part)
            .ok()?
            .walk(|m, _, _| {
                if let Recorded::JointState(js) = m {
                    last = last.max(Some(js.tick));
                }
                Ok(())
            })
            .ok()?;
        last
    }
    /// The session's `summary.json`, parsed.
    pub fn summary(&self) -> serde_json::Value {
        let text = std::fs::read_to_string(self.0.join("summary.json")).expect("summary.json");
        serde_json::from_str(&text).expect("summary.json parses")
    }
    /// The session's `ticks.csv`.
    pub fn ticks(&self) -> Csv {
        Csv::read(&self.0.join("ticks.csv"))
    }
}

impl Drop for OutDir {
    fn drop(&mut self) {
        // REHAB_KEEP_OUT=1 keeps the directory to look at after a failure.
        if std::env::var_os("REHAB_KEEP_OUT").is_none() {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }
}

/// A CSV file read whole: its header and its rows, as text.
pub struct Csv {
    /// The column names.
    pub header: Vec<String>,
    /// Every row, a cell per column.
    pub rows: Vec<Vec<String>>,
}

impl Csv {
    /// The closest the reference's end point (`endpoint_r_x`, `endpoint_r_y`) came to (x, y), m:
    /// how near remote guidance brought the hand to a target.
    pub fn closest_reference(&self, x: f64, y: f64) -> f64 {
        (0..self.rows.len())
            .map(|k| (self.f64(k, "endpoint_r_x") - x).hypot(self.f64(k, "endpoint_r_y") - y))
            .fold(f64::INFINITY, f64::min)
    }

    /// Reads the file (a test fails on a missing or empty one).
    pub fn read(path: &Path) -> Csv {
        let text =
            std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        let mut lines = text.lines();
        // A session without a tick leaves no header (the csv writer writes it with the first
        // row): no columns, no rows.
        let header = lines
            .next()
            .unwrap_or_default()
            .split(',')
            .filter(|h| !h.is_empty())
            .map(String::from)
            .collect();
        let rows = lines
            .map(|l| l.split(',').map(String::from).collect())
            .collect();
        Csv { header, rows }
    }
    /// The index of a column (a test fails on a missing one).
    pub fn col(&self, name: &str) -> usize {
        self.header
            .iter()
            .position(|h| h == name)
            .unwrap_or_else(|| panic!("no column {name}"))
    }
    /// A cell as a float.
    pub fn f64(&self, row: usize, name: &str) -> f64 {
        self.rows[row][self.col(name)].parse().expect("float")
    }
    /// A cell as an integer.
    pub fn u64(&self, row: usize, name: &str) -> u64 {
        self.rows[row][self.col(name)].parse().expect("integer")
    }
}

/// Polls `f` every 5 ms until it returns Some, or panics naming `what`: the one way the tests
/// wait for a state.
pub fn poll_until<T>(what: &str, timeout: Duration, f: impl FnMut() -> Option<T>) -> T {
    poll_every(Duration::from_millis(5), what, timeout, f)
}

/// [`poll_until`] at another interval (a poll that is costly itself).
pub fn poll_every<T>(
    interval: Duration,
    what: &str,
    timeout: Duration,
    mut f: impl FnMut() -> Option<T>,
) -> T {
    let start = Instant::now();
    loop {
        if let Some(v) = f() {
            return v;
        }
        assert!(start.elapsed() < timeout, "{what}: not within {timeout:?}");
        std::thread::sleep(interval);
    }
}

/// Every column of a tick row as (name, value), as `ticks.csv` writes it (through the `csv`
/// crate, like the supervisor).
pub fn row_fields(row: &rehab_common::samples::TickRow) -> Vec<(String, String)> {
    let mut w = csv::Writer::from_writer(Vec::new());
    w.serialize(row).expect("a tick row serialises");
    let text = String::from_utf8(w.into_inner().expect("in memory")).expect("UTF-8");
    let mut lines = text.lines();
    let (header, values) = (lines.next().unwrap_or(""), lines.next().unwrap_or(""));
    header
        .split(',')
        .map(String::from)
        .zip(values.split(',').map(String::from))
        .collect()
}

/// A `rehab launch` (or any child) whose stderr, the supervisor's log, is read as it comes: a
/// test waits on the session's state in it rather than sleeping.
pub struct Running {
    /// The process.
    pub child: Child,
    log: std::sync::Arc<std::sync::Mutex<String>>,
    reader: Option<std::thread::JoinHandle<()>>,
}

impl Running {
    /// Spawns the command, its stderr read into the log as it comes.
    pub fn start(cmd: Command) -> Running {
        use std::io::BufRead;
        let mut child = spawn(cmd);
        let err = child.stderr.take().expect("stderr piped");
        let log = std::sync::Arc::new(std::sync::Mutex::new(String::new()));
        let sink = log.clone();
        let reader = std::thread::spawn(move || {
            for line in std::io::BufReader::new(err).lines().map_while(Result::ok) {
                let mut l = sink.lock().unwrap_or_else(|e| e.into_inner());
                l.push_str(&line);
                l.push('\n');
            }
        });
        Running {
            child,
            log,
            reader: Some(reader),
        }
    }

    /// The log so far.
    pub fn log(&self) -> String {
        self.log.lock().unwrap_or_else(|e| e.into_inner()).clone()
    }

    /// Waits until the log holds `needle` (at most `timeout`).
    pub fn wait_for_log(&self, what: &str, needle: &str, timeout: Duration) {
        poll_until(what, timeout, || self.log().contains(needle).then_some(()));
    }

    /// Waits until the supervisor logged the session active.
    pub fn wait_active(&self) {
        self.wait_for_log("the session active", "→ Active", Duration::from_secs(15));
    }

    /// Waits for the exit, at most `timeout`; the exit code.
    pub fn wait(&mut self, timeout: Duration) -> Option<i32> {
        let start = Instant::now();
        loop {
            if let Some(status) = self.child.try_wait().expect("try_wait") {
                return status.code();
            }
            if start.elapsed() > timeout {
                let _ = self.child.kill();
                panic!("no exit within {timeout:?}:\n{}", self.log());
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }

    /// Waits for the exit and for the whole log: (exit code, log).
    pub fn finish(mut self, timeout: Duration) -> (Option<i32>, String) {
        let code = self.wait(timeout);
        if let Some(r) = self.reader.take() {
            let _ = r.join();
        }
        (code, self.log())
    }
}

/// The arguments of a session that publishes to a clinic: its length, the robot's id and the
/// Zenoh endpoint it connects to.
pub fn telemetry_args(seconds: &str, robot: &str, connect: &str) -> Vec<String> {
    [
        "--seconds",
        seconds,
        "--robot-id",
        robot,
        "--zenoh-connect",
        connect,
    ]
    .map(String::from)
    .to_vec()
}

/// `rehab launch SESSION --prefix P --out D ARGS…` as a child process.
pub fn launch_cmd<S: AsRef<std::ffi::OsStr>>(
    session: &Path,
    prefix: &Prefix,
    out: &OutDir,
    args: &[S],
) -> Command {
    let mut c = Command::new(release_bin("rehab"));
    c.arg("launch")
        .arg(session)
        .arg("--prefix")
        .arg(&prefix.0)
        .arg("--out")
        .arg(&out.0);
    // Parallel tests must not share the default Zenoh port: listen on a random one.
    if !args.iter().any(|a| a.as_ref() == "--zenoh-listen") {
        c.arg("--zenoh-listen").arg("tcp/127.0.0.1:0");
    }
    c.args(args);
    c.env("RUST_LOG", "info").stdin(Stdio::null());
    c
}

/// `BIN serve SESSIONS --prefix P --out OUT ARGS…` (a session daemon) as a command, logging at
/// info, with no standard input.
pub fn serve_cmd<S: AsRef<std::ffi::OsStr>>(
    bin: &str,
    sessions: &Path,
    prefix: &Prefix,
    out: &Path,
    args: &[S],
) -> Command {
    let mut c = Command::new(release_bin(bin));
    c.arg("serve")
        .arg(sessions)
        .arg("--prefix")
        .arg(&prefix.0)
        .arg("--out")
        .arg(out)
        .args(args)
        .env("RUST_LOG", "info")
        .stdin(Stdio::null());
    c
}

/// Runs the command to its end, with its output.
pub fn run(mut cmd: Command) -> Output {
    cmd.output().expect("run")
}

/// Spawns the command, stdout and stderr piped.
pub fn spawn(mut cmd: Command) -> Child {
    cmd.stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn")
}

/// Waits for a child with a timeout; kills it if it overstays.
pub fn wait_output(mut child: Child, timeout: Duration) -> Output {
    let start = Instant::now();
    loop {
        if child.try_wait().expect("try_wait").is_some() {
            return child.wait_with_output().expect("output");
        }
        if start.elapsed() > timeout {
            let _ = child.kill();
            let out = child.wait_with_output().expect("output");
            panic!(
                "timed out after {timeout:?}; stderr:\n{}",
                String::from_utf8_lossy(&out.stderr)
            );
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Pids of running processes whose command line holds every one of `needles`.
pub fn pids_with(needles: &[&str]) -> Vec<i32> {
    let mut pids = Vec::new();
    if let Ok(dir) = std::fs::read_dir("/proc") {
        for e in dir.flatten() {
            let Ok(pid) = e.file_name().to_string_lossy().parse::<i32>() else {
                continue;
            };
            let Ok(cmd) = std::fs::read(e.path().join("cmdline")) else {
                continue;
            };
            let cmd = String::from_utf8_lossy(&cmd).replace('\0', " ");
            if needles.iter().all(|n| cmd.contains(n)) && !is_zombie(pid) {
                pids.push(pid);
            }
        }
    }
    pids
}

fn is_zombie(pid: i32) -> bool {
    std::fs::read_to_string(format!("/proc/{pid}/stat"))
        .map(|s| s.contains(") Z "))
        .unwrap_or(true)
}

/// Waits until a process matching `needles` exists; returns its pid.
pub fn wait_for_process(needles: &[&str], timeout: Duration) -> i32 {
    let what = format!("a process with {needles:?}");
    poll_until(&what, timeout, || pids_with(needles).first().copied())
}

/// Sends the signal `sig` to the process `pid`.
pub fn kill(pid: i32, sig: i32) {
    // SAFETY: sending a signal to a pid.
    unsafe { libc::kill(pid, sig) };
}

/// The output's stderr, as text.
pub fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).to_string()
}

/// The output's stdout, as text.
pub fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).to_string()
}

/// A running `rehab clinic serve`, with the addresses it printed.
pub struct ClinicService {
    /// The service's process.
    pub child: Child,
    /// `http://127.0.0.1:<port>`
    pub http: String,
    /// Its Zenoh locators (a peer's or a router's listen endpoints).
    pub locators: Vec<String>,
    /// Its stdout's lines, as they come.
    pub lines: std::sync::mpsc::Receiver<String>,
    /// The login cookie (`rehab_login=…`) its API calls carry.
    pub cookie: Option<String>,
    /// Its data directory (the history database), removed when dropped unless kept.
    pub data: std::sync::Arc<OutDir>,
}

/// The committed example accounts' passwords (`config/clinic/users.example.toml`).
pub fn example_password(user: &str) -> String {
    format!("{user}-example")
}

impl ClinicService {
    /// Starts `rehab clinic serve --http 127.0.0.1:0 ARGS…` with the committed clinic config
    /// in development mode (its example accounts) and a data directory of its own, waits for
    /// its addresses, and logs in as the example admin.
    pub fn start(args: &[&str]) -> ClinicService {
        let data = std::sync::Arc::new(OutDir::new(&format!("clinic-data-{}", free_port())));
        let config = config_dir().join("clinic/clinic.toml");
        let mut c = ClinicService::spawn(&config, &data, &[args, &["--dev"]].concat());
        let status = c.login("admin", &example_password("admin"));
        assert_eq!(status, 200, "the example admin logs in");
        c
    }

    /// Starts it in peer mode on a random loopback port (`config/zenoh/clinic-peer.json5`),
    /// with this config and data directory, not logged in.
    pub fn peer(config: &Path, data: &std::sync::Arc<OutDir>) -> ClinicService {
        let peer = config_dir().join("zenoh/clinic-peer.json5");
        let peer = peer.to_str().expect("a UTF-8 path");
        ClinicService::spawn(
            config,
            data,
            &["--zenoh-config", peer, "--listen", "tcp/127.0.0.1:0"],
        )
    }

    /// Starts it with this config and data directory (kept across restarts), not logged in.
    pub fn spawn(config: &Path, data: &std::sync::Arc<OutDir>, args: &[&str]) -> ClinicService {
        let mut c = Command::new(release_bin("rehab"));
        c.args(["clinic", "serve", "--http", "127.0.0.1:0"])
            .arg("--config")
            .arg(config)
            .arg("--data-dir")
            .arg(&data.0)
            .args(args)
            .env("RUST_LOG", "info")
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit());
        let mut child = c.spawn().expect("spawn the clinic service");
        let out = child.stdout.take().expect("stdout");
        let (tx, lines) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            use std::io::BufRead;
            for l in std::io::BufReader::new(out).lines().map_while(Result::ok) {
                if tx.send(l).is_err() {
                    break;
                }
            }
        });
        let (mut http, mut locators) = (None, None);
        let start = Instant::now();
        while http.is_none() || locators.is_none() {
            let left = Duration::from_secs(20).saturating_sub(start.elapsed());
            let line = lines
                .recv_timeout(left)
                .expect("the clinic service printed no addresses within 20 s");
            if let Some(l) = line.strip_prefix("zenoh locators: ") {
                locators = Some(l.split_whitespace().map(String::from).collect());
            } else if let Some(u) = line.strip_prefix("dashboard at ") {
                http = Some(u.trim_end_matches('/').to_string());
            }
        }
        ClinicService {
            child,
            http: http.unwrap_or_default(),
            locators: locators.unwrap_or_default(),
            lines,
            cookie: None,
            data: data.clone(),
        }
    }

    /// Logs in through the API; keeps the cookie on success. Returns the HTTP status.
    pub fn login(&mut self, user: &str, password: &str) -> u16 {
        let body = serde_json::json!({"user": user, "password": password}).to_string();
        let r = ureq::post(format!("{}/api/login", self.http))
            .config()
            .http_status_as_error(false)
            .build()
            .header("content-type", "application/json")
            .send(&body)
            .expect("POST /api/login");
        if r.status() == 200 {
            let set = r
                .headers()
                .get("set-cookie")
                .and_then(|v| v.to_str().ok())
                .expect("a login sets its cookie");
            self.cookie = set.split(';').next().map(String::from);
        }
        r.status().as_u16()
    }

    /// GET with the login cookie; returns (HTTP status, body as JSON or as a JSON string).
    pub fn get_status(&self, path: &str, headers: &[(&str, &str)]) -> (u16, serde_json::Value) {
        let mut req = ureq::get(format!("{}{path}", self.http))
            .config()
            .http_status_as_error(false)
            .build();
        if let Some(c) = &self.cookie {
            req = req.header("cookie", c);
        }
        for (k, v) in headers {
            req = req.header(*k, *v);
        }
        let mut r = req.call().unwrap_or_else(|e| panic!("GET {path}: {e}"));
        let status = r.status().as_u16();
        let text = r.body_mut().read_to_string().unwrap_or_default();
        let body = serde_json::from_str(&text).unwrap_or(serde_json::Value::String(text));
        (status, body)
    }

    /// `GET` an API path, which must answer 200; its JSON body.
    pub fn get(&self, path: &str) -> serde_json::Value {
        let (status, body) = self.get_status(path, &[]);
        assert_eq!(status, 200, "GET {path}: {body}");
        body
    }

    /// The dashboard's view of one robot (None before the robot is seen).
    pub fn robot(&self, robot: &str) -> Option<serde_json::Value> {
        self.get("/api/robots")
            .as_array()?
            .iter()
            .find(|r| r["robot_id"] == robot)
            .cloned()
    }

    /// POSTs a command through the dashboard's API; returns (HTTP status, reply).
    pub fn command(&self, robot: &str, body: &str) -> (u16, serde_json::Value) {
        let mut req = ureq::post(format!("{}/api/robots/{robot}/cmd", self.http))
            .config()
            .http_status_as_error(false)
            .build()
            .header("content-type", "application/json");
        if let Some(c) = &self.cookie {
            req = req.header("cookie", c);
        }
        let r = req.send(body);
        let mut r = r.expect("POST cmd");
        let status = r.status().as_u16();
        (status, r.body_mut().read_json().expect("a JSON reply"))
    }

    /// Polls `f` until it returns Some ([`poll_until`]), or panics naming `what`.
    pub fn wait_for<T>(
        &self,
        what: &str,
        timeout: Duration,
        mut f: impl FnMut(&Self) -> Option<T>,
    ) -> T {
        poll_until(what, timeout, || f(self))
    }
}

impl Drop for ClinicService {
    fn drop(&mut self) {
        kill(self.child.id() as i32, libc::SIGTERM);
        let start = Instant::now();
        while start.elapsed() < Duration::from_secs(3) {
            if let Ok(Some(_)) = self.child.try_wait() {
                return;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// A TCP port free right now on loopback.
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("a free port")
}

/// A Zenoh client session from JSON5 config text.
pub fn zenoh_session(json5: &str) -> zenoh::Result<zenoh::Session> {
    use zenoh::Wait;
    let c = zenoh::Config::from_json5(json5)?;
    zenoh::open(c).wait()
}

/// A child that is killed when dropped (a failing test must not leave a daemon running).
pub struct KillOnDrop(pub Option<Child>);

impl KillOnDrop {
    /// The child's process id (0 once handed over).
    pub fn id(&self) -> u32 {
        self.0.as_ref().map_or(0, |c| c.id())
    }
    /// Hands the child over (it is then the caller's to end).
    pub fn take(mut self) -> Child {
        self.0.take().expect("child")
    }
}

impl Drop for KillOnDrop {
    fn drop(&mut self) {
        if let Some(mut c) = self.0.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// A clinic config in `dir` with these accounts (name, role, robots), each with the password
/// `<name>-pw-for-tests`, answering to 127.0.0.1 only, plus `extra` lines; returns the
/// config's path. The history goes to `dir/data`.
pub fn clinic_config_with_users(
    dir: &OutDir,
    users: &[(&str, &str, &[&str])],
    extra: &str,
) -> PathBuf {
    use std::io::Write;
    std::fs::create_dir_all(&dir.0).expect("config dir");
    let mut text = String::new();
    for (name, role, robots) in users {
        let mut c = Command::new(release_bin("rehab"))
            .args(["clinic", "hash-password"])
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .spawn()
            .expect("rehab clinic hash-password");
        writeln!(c.stdin.take().expect("stdin"), "{}", test_password(name)).expect("password");
        let out = c.wait_with_output().expect("hash");
        assert!(out.status.success(), "hash-password failed");
        let hash = String::from_utf8_lossy(&out.stdout).trim().to_string();
        let robots: Vec<String> = robots.iter().map(|r| format!("{r:?}")).collect();
        text += &format!(
            "[[user]]\nname = {name:?}\nrole = {role:?}\nrobots = [{}]\npassword_argon2 = {hash:?}\n\n",
            robots.join(", ")
        );
    }
    std::fs::write(dir.0.join("users.toml"), text).expect("users.toml");
    let config = dir.0.join("clinic.toml");
    std::fs::write(
        &config,
        format!(
            "users_file = \"users.toml\"\ndata_dir = \"data\"\nserver_names = [\"127.0.0.1\"]\n\
             login_failures_per_minute = 5\nlogin_idle_timeout_s = 600.0\nlogin_max_age_s = 3600.0\n{extra}\n"
        ),
    )
    .expect("clinic.toml");
    config
}

/// The password a test gives the account `user` (hashed into the test's own users file).
pub fn test_password(user: &str) -> String {
    format!("{user}-pw-for-tests")
}

/// One raw HTTP/1.1 request to `http://host:port` (headers exactly as given, e.g. a foreign
/// Host); returns the status and the response's head and body as text.
pub fn raw_http(http: &str, request: &str) -> (u16, String) {
    use std::io::{Read, Write};
    let addr = http.trim_start_matches("http://");
    let mut s = std::net::TcpStream::connect(addr).expect("connect");
    s.set_read_timeout(Some(Duration::from_secs(10))).ok();
    s.write_all(request.as_bytes()).expect("send");
    let mut text = String::new();
    let _ = s.read_to_string(&mut text);
    let status = text
        .split_whitespace()
        .nth(1)
        .and_then(|c| c.parse().ok())
        .unwrap_or(0);
    (status, text)
}

/// A test CA and a certificate for `localhost` signed by it, in `dir`: `ca.pem`, `router.pem`,
/// `router-key.pem` (PEM).
pub fn write_certs(dir: &Path) {
    use rcgen::{BasicConstraints, CertificateParams, DnType, IsCa, KeyPair};
    let ca_key = KeyPair::generate().unwrap();
    let mut ca = CertificateParams::new(Vec::<String>::new()).unwrap();
    ca.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    ca.distinguished_name
        .push(DnType::CommonName, "rehab test CA");
    let ca_cert = ca.self_signed(&ca_key).unwrap();
    let key = KeyPair::generate().unwrap();
    let mut params = CertificateParams::new(vec!["localhost".to_string()]).unwrap();
    params
        .distinguished_name
        .push(DnType::CommonName, "localhost");
    let cert = params.signed_by(&key, &ca_cert, &ca_key).unwrap();
    std::fs::write(dir.join("ca.pem"), ca_cert.pem()).unwrap();
    std::fs::write(dir.join("router.pem"), cert.pem()).unwrap();
    std::fs::write(dir.join("router-key.pem"), key.serialize_pem()).unwrap();
}

/// A session's control-torque SAE is, bit for bit, the in-process simulation's of the same
/// session config cut to `duration_s` (its loop never depended on what was around it).
pub fn assert_metrics_are_the_simulations(
    summary: &serde_json::Value,
    session_name: &str,
    duration_s: f64,
) {
    let mut cfg = rehab_common::config::SessionConfig::load(&session(session_name)).unwrap();
    cfg.duration_s = duration_s;
    cfg.validate().unwrap();
    let m = rehab_common::sim::Simulation::new(&cfg, cfg.controller)
        .unwrap()
        .run(|_| {});
    let sae = summary["metrics"]["control_torque"]["sae"]
        .as_f64()
        .unwrap_or_else(|| panic!("no control-torque SAE in {summary}"));
    assert_eq!(
        sae.to_bits(),
        m.control_torque.sae.to_bits(),
        "{sae} vs the simulation's {}",
        m.control_torque.sae
    );
}

/// Pins the calling thread to `cpu` at SCHED_FIFO `priority` and spins for `spin`.
pub fn spin_at_fifo(cpu: usize, priority: i32, spin: Duration) -> Result<(), String> {
    // SAFETY: a zeroed cpu_set_t is empty; CPU_SET with an index below CPU_SETSIZE; the
    // calls act on this thread only (pid 0).
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        libc::CPU_SET(cpu, &mut set);
        if libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) != 0 {
            return Err(format!(
                "cannot pin to CPU {cpu}: {}",
                std::io::Error::last_os_error()
            ));
        }
        let p = libc::sched_param {
            sched_priority: priority,
        };
        if libc::sched_setscheduler(0, libc::SCHED_FIFO, &p) != 0 {
            return Err(format!(
                "SCHED_FIFO {priority}: {}",
                std::io::Error::last_os_error()
            ));
        }
    }
    // What the kernel says this thread runs at: policy 1 (SCHED_FIFO) at `priority`
    // (/proc's stat fields 40 and 41).
    let stat = std::fs::read_to_string("/proc/thread-self/stat").map_err(|e| e.to_string())?;
    let after = stat.rsplit_once(')').map_or("", |(_, a)| a);
    let fields: Vec<&str> = after.split_whitespace().collect();
    let (rt, policy) = (fields.get(37).copied(), fields.get(38).copied());
    if (rt, policy) != (Some(&priority.to_string()[..]), Some("1")) {
        return Err(format!("/proc says rt_priority {rt:?}, policy {policy:?}"));
    }
    let start = std::time::Instant::now();
    while start.elapsed() < spin {
        std::hint::spin_loop();
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A summary as the supervisor writes it: `cpus` lists the probed CPUs, each stall names
    /// its own.
    fn summary_with_stalls(stop_ns: u64, stalls: &[(u64, u64, f64)]) -> serde_json::Value {
        let stalls: Vec<serde_json::Value> = stalls
            .iter()
            .map(|&(cpu, at_ns, late_us)| {
                serde_json::json!({"cpu": cpu, "at_ns": at_ns, "late_us": late_us})
            })
            .collect();
        serde_json::json!({
            "plant_stop": {"reason": "no torque command within the hold time", "tick": 1,
                           "timestamp_ns": stop_ns},
            "machine_stalls": {"realtime": true, "cpus": [0, 1], "stalls": stalls},
        })
    }

    #[test]
    fn a_stop_after_one_cpu_stalled_half_the_hold_time_is_the_machines() {
        let stop = 1_000_000_000;
        // CPU 1 late 1.2 ms in every 2 ms of the 22 ms before the stop: 13.2 ms in all.
        let stalls: Vec<_> = (0..11)
            .map(|i| (1, stop - 21_000_000 + i * 2_000_000, 1200.0))
            .collect();
        let why = unexpected_stop_explained(&summary_with_stalls(stop, &stalls));
        assert!(why.is_some_and(|w| w.contains("13200 µs")));
    }

    #[test]
    fn a_lockstep_stop_with_a_stage_starved_half_the_hold_time_is_the_machines() {
        let mut s = summary_with_stalls(1_000_000_000, &[]);
        s["timing"] = serde_json::json!({"mode": "lockstep"});
        s["failure"] = "the plant stopped; stage `controller` was runnable but waited 12 ms for a CPU: the machine starved the loop".into();
        assert!(lockstep_stage_starved(&s).is_some_and(|w| w.contains("12 ms")));
        s["failure"] = "stage `controller` was runnable but waited 9 ms for a CPU".into();
        assert_eq!(
            lockstep_stage_starved(&s),
            None,
            "less than half the hold time"
        );
        s["failure"] = "stage `controller` was runnable but waited 25 ms for a CPU".into();
        s["timing"]["mode"] = "realtime".into();
        assert_eq!(
            lockstep_stage_starved(&s),
            None,
            "real time gets no such excuse"
        );
    }

    #[test]
    fn the_supervisors_diagnosis_alone_explains_nothing() {
        let mut s = summary_with_stalls(1_000_000_000, &[]);
        s["machine_stall"] = true.into();
        s["failure"] = "stage `controller` was runnable but waited 25 ms for a CPU".into();
        assert_eq!(unexpected_stop_explained(&s), None);
    }

    #[test]
    fn a_stop_with_the_stall_split_across_cpus_or_before_the_window_is_not() {
        let stop = 1_000_000_000;
        // 6 ms on each CPU: neither reaches half the hold time.
        let split: Vec<_> = (0..6)
            .flat_map(|i| {
                [
                    (0, stop - 20_000_000 + i * 3_000_000, 1000.0),
                    (1, stop - 19_000_000 + i * 3_000_000, 1000.0),
                ]
            })
            .collect();
        assert_eq!(
            unexpected_stop_explained(&summary_with_stalls(stop, &split)),
            None
        );
        // 30 ms of stall, all of it ended before the window.
        let early = [(1, stop - 80_000_000, 30_000.0)];
        assert_eq!(
            unexpected_stop_explained(&summary_with_stalls(stop, &early)),
            None
        );
    }
}
