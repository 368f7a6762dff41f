//! The session's recording (MCAP), through the real binaries: replay proves what each stage
//! did, bit for bit, for real-time and lockstep sessions and both controllers; a one-bit edit
//! is named; a SIGKILLed supervisor's file is recovered to within a second of the kill; a full
//! disk leaves the loop running and the record "incomplete" but readable; and the supervisor's
//! memory does not grow with the session's length.

use std::path::{Path, PathBuf};
use std::time::Duration;

use rehab_tests::*;

/// `rehab replay FILE --json`: (exit success, the report).
fn replay_json(file: &Path, extra: &[&str]) -> (bool, serde_json::Value, String) {
    let mut c = std::process::Command::new(release_bin("rehab"));
    c.arg("replay").arg(file).arg("--json").args(extra);
    let o = run(c);
    let text = stdout(&o);
    let v = serde_json::from_str(&text).unwrap_or(serde_json::Value::Null);
    (o.status.success(), v, format!("{text}\n{}", stderr(&o)))
}

/// Every message of a file through the mcap crate's own reader (CRCs checked), and its
/// summary section with the indexes.
fn mcap_full_read(file: &Path) -> (usize, mcap::Summary) {
    let bytes = std::fs::read(file).expect("the recording");
    let mut n = 0;
    for m in mcap::MessageStream::new(&bytes).expect("a valid MCAP file") {
        m.expect("every message reads, CRCs valid");
        n += 1;
    }
    let summary = mcap::Summary::read(&bytes)
        .expect("the summary reads")
        .expect("a summary section");
    assert!(!summary.chunk_indexes.is_empty(), "chunk indexes");
    (n, summary)
}

/// The plant's ticks in a file, in file order: (tick, timestamp).
fn joint_state_ticks(bytes: &[u8], lenient: bool) -> Vec<(u64, u64)> {
    let opts = if lenient {
        enumset::enum_set!(mcap::read::Options::IgnoreEndMagic)
    } else {
        enumset::EnumSet::empty()
    };
    let mut out = Vec::new();
    for m in mcap::MessageStream::new_with_options(bytes, opts).expect("MCAP") {
        let Ok(m) = m else { break };
        if m.channel.topic == "/joint_state" {
            let d = &m.data;
            let tick = u64::from_le_bytes(d[4..12].try_into().unwrap());
            let ts = u64::from_le_bytes(d[12..20].try_into().unwrap());
            out.push((tick, ts));
        }
    }
    out
}

/// Attempts at a session whose stop the probes blame on the machine (each retry noted).
const ATTEMPTS: usize = 3;

/// A session for replay; one whose plant stop the probes explain by a stall of the machine
/// (the hold time runs on the wall clock in lockstep too) runs again, noted, up to
/// [`ATTEMPTS`] times.
fn recorded_session(tag: &str, args: &[&str]) -> (OutDir, serde_json::Value) {
    let _one_at_a_time = realtime_lock();
    for attempt in 0..ATTEMPTS {
        let prefix = Prefix::new(&format!("{tag}{attempt}"));
        let out = OutDir::new(&format!("{tag}{attempt}"));
        let mut all = vec!["--no-telemetry"];
        all.extend_from_slice(args);
        let o = wait_output(
            spawn(launch_cmd(&session("case1"), &prefix, &out, &all)),
            Duration::from_secs(120),
        );
        let s = out.summary();
        if attempt + 1 < ATTEMPTS && !o.status.success() {
            if let Some(why) = unexpected_stop_explained(&s) {
                note_retry(&format!("recording {tag}"), &why);
                continue;
            }
        }
        assert!(o.status.success(), "{s}\n{}", stderr(&o));
        return (out, s);
    }
    unreachable!()
}

fn assert_replays_bit_identical(tag: &str, args: &[&str], controller: &str) {
    let (out, s) = recorded_session(tag, args);
    assert_eq!(s["controller"], controller, "{s}");
    let file = recording_of(&s);
    assert_eq!(s["recording"]["complete"], true, "{s}");
    let (ok, r, text) = replay_json(&file, &[]);
    assert!(ok, "{text}");
    let ticks = s["metrics"]["ticks"].as_u64().unwrap();
    for stage in ["estimator_stage", "controller_stage"] {
        let st = &r["replay"][stage];
        assert_eq!(
            st["first_difference"],
            serde_json::Value::Null,
            "{stage}: {text}"
        );
        assert_eq!(st["unmatched"], 0, "{stage}: {text}");
        assert!(
            st["compared"].as_u64().unwrap() > ticks,
            "{stage} compared every tick's output: {text}"
        );
    }
    // The metrics recomputed from the file are the session's, to the bit.
    assert_eq!(r["replay"]["metrics"], s["metrics"], "{text}");
    // The outcome measures: three 10 s movements of the exercise in 30 s, each smooth enough to
    // have a finite, negative SPARC, the robot's share of the work a fraction.
    let o = &s["outcomes"];
    assert_eq!(o["repetitions"], 3, "{o}");
    for m in o["movements"].as_array().unwrap() {
        let sparc = m["sparc"].as_f64().unwrap();
        assert!(sparc < 0.0 && sparc > -20.0, "{m}");
        let share = m["robot_work_share"].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&share), "{m}");
        assert!(m["range_of_motion_rad"][0].as_f64().unwrap() > 0.1, "{m}");
    }
    // ticks.csv came from the file: one row per tick.
    assert_eq!(out.ticks().rows.len() as u64, ticks + 1);
    let (n, summary) = mcap_full_read(&file);
    assert_eq!(summary.stats.expect("statistics").message_count as usize, n);
}

#[test]
fn a_30_s_real_time_haipc_recording_replays_bit_identical() {
    assert_replays_bit_identical(
        "rrh",
        &["--seconds", "30", "--controller", "haipc"],
        "HAIPC",
    );
}

#[test]
fn a_30_s_real_time_hipc_recording_replays_bit_identical() {
    assert_replays_bit_identical("rrp", &["--seconds", "30", "--controller", "hipc"], "HIPC");
}

#[test]
fn lockstep_recordings_of_both_controllers_replay_bit_identical() {
    for c in ["haipc", "hipc"] {
        assert_replays_bit_identical(
            &format!("rl{c}"),
            &["--seconds", "30", "--mode", "lockstep", "--controller", c],
            &c.to_uppercase(),
        );
    }
}

/// A copy of `from` with one bit of tick `tick`'s command torque τ₁ flipped.
fn flip_one_command_bit(from: &Path, to: &Path, tick: u64) {
    let bytes = std::fs::read(from).unwrap();
    let mut w =
        mcap::Writer::new(std::io::BufWriter::new(std::fs::File::create(to).unwrap())).unwrap();
    let mut flipped = false;
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        let mut data = m.data.to_vec();
        if m.channel.topic == "/torque_command"
            && u64::from_le_bytes(data[4..12].try_into().unwrap()) == tick
            && !flipped
        {
            // τ₁ is the float after tick and timestamp: bytes 20..28; flip its lowest bit.
            data[20] ^= 1;
            flipped = true;
        }
        w.write(&mcap::Message {
            data: std::borrow::Cow::Owned(data),
            ..m
        })
        .unwrap();
    }
    // The attachments (the config replay needs) come along.
    let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
    for idx in &summary.attachment_indexes {
        let a = mcap::read::attachment(&bytes, idx).unwrap();
        w.attach(&a).unwrap();
    }
    w.finish().unwrap();
    assert!(flipped);
}

#[test]
fn a_recording_edited_by_one_bit_in_a_command_makes_replay_name_that_tick() {
    let (out, s) = recorded_session("red", &["--seconds", "3", "--mode", "lockstep"]);
    // The what-if first, on the intact file: the recorded controller reproduces its commands
    // (no difference), HIPC on the same estimates commands other torques.
    let (ok, r, text) = replay_json(&recording_of(&s), &["--controller", "hipc"]);
    assert!(ok, "{text}");
    let w = r["what_if"].as_array().expect("what-if rows");
    assert_eq!(w.len(), 2, "{text}");
    assert_eq!(w[0]["label"], "recorded");
    assert_eq!(
        w[0]["rms_difference_nm"],
        serde_json::json!([0.0, 0.0]),
        "{text}"
    );
    assert_eq!(w[1]["controller"], "hipc", "{text}");
    assert!(
        w[1]["rms_difference_nm"][0].as_f64().unwrap() > 0.0,
        "{text}"
    );
    let edited = out.0.join("edited.mcap");
    flip_one_command_bit(&recording_of(&s), &edited, 1234);
    let (ok, r, text) = replay_json(&edited, &[]);
    assert!(!ok, "replay must fail on an edited recording: {text}");
    let d = &r["replay"]["controller_stage"]["first_difference"];
    assert_eq!(d["tick"], 1234, "{text}");
    assert_eq!(d["field"], "tau", "{text}");
    assert_eq!(
        r["replay"]["estimator_stage"]["first_difference"],
        serde_json::Value::Null,
        "the estimator's outputs were not edited: {text}"
    );
    // The text report names it too.
    let mut c = std::process::Command::new(release_bin("rehab"));
    c.arg("replay").arg(&edited);
    let o = run(c);
    assert!(
        stdout(&o).contains("DIFFERS at tick 1234") && stdout(&o).contains("`tau`"),
        "{}",
        stdout(&o)
    );
}

/// A 30 s session whose supervisor is SIGKILLed 10 s in: its out directory, prefix, the
/// kill's time and the `.mcap.part` left behind. `Err` when the session had ended before the
/// kill and the probes explain its stop by a stall of the machine (then it runs again).
fn supervisor_killed_at_10_s(tag: &str) -> Result<(OutDir, Prefix, u64, PathBuf), String> {
    use std::io::BufRead;
    let prefix = Prefix::new(tag);
    let out = OutDir::new(tag);
    let mut child = spawn(launch_cmd(
        &session("case1"),
        &prefix,
        &out,
        &["--seconds", "30", "--no-telemetry"],
    ));
    let err = child.stderr.take().expect("stderr");
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        for line in std::io::BufReader::new(err).lines().map_while(Result::ok) {
            if line.contains("→ Active") {
                let _ = tx.send(());
            }
        }
    });
    rx.recv_timeout(Duration::from_secs(15))
        .expect("the session active");
    // 10 s into the session (the kill's time, not a synchronisation).
    std::thread::sleep(Duration::from_secs(10));
    let ended_before_the_kill = child.try_wait().ok().flatten();
    kill(child.id() as i32, libc::SIGKILL);
    let killed_at = rehab_ipc::now_ns();
    let _ = child.wait();
    poll_until("the stages gone", Duration::from_secs(5), || {
        pids_with(&["rehab-", &prefix.0]).is_empty().then_some(())
    });
    if let Some(status) = ended_before_the_kill {
        let s = out.summary();
        return match unexpected_stop_explained(&s) {
            Some(why) => Err(why),
            None => panic!("the session ended before the kill ({status}): {s}"),
        };
    }
    let part = std::fs::read_dir(&out.0)
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .find(|p| p.to_string_lossy().ends_with(".mcap.part"))
        .expect("the crashed session's .mcap.part");
    Ok((out, prefix, killed_at, part))
}

#[test]
fn sigkill_of_the_supervisor_at_10_s_leaves_a_recording_recovered_to_within_1_s_of_the_kill() {
    let _one_at_a_time = realtime_lock();
    let mut attempt = 0;
    let (out, prefix, killed_at, part) = loop {
        match supervisor_killed_at_10_s(&format!("rsk{attempt}")) {
            Ok(killed) => break killed,
            Err(why) if attempt + 1 < ATTEMPTS => {
                note_retry("recording SIGKILL of the supervisor", &why);
                attempt += 1;
            }
            Err(why) => panic!("{ATTEMPTS} attempts, each stopped by the machine: {why}"),
        }
    };
    // `rehab record recover` on a copy…
    let copy = out.0.join("copy.mcap.part");
    std::fs::copy(&part, &copy).unwrap();
    let mut c = std::process::Command::new(release_bin("rehab"));
    c.arg("record").arg("recover").arg(&copy);
    let o = run(c);
    assert!(o.status.success(), "{}", stderr(&o));
    let recovered = out.0.join("copy.mcap");
    assert!(stdout(&o).contains("recovered"), "{}", stdout(&o));
    // …and the next launch into the same directory recovers the original by itself.
    let o2 = run(launch_cmd(
        &session("case1"),
        &prefix,
        &out,
        &["--seconds", "0.3", "--no-telemetry", "--mode", "lockstep"],
    ));
    assert!(o2.status.success(), "{}", stderr(&o2));
    let s2 = out.summary();
    let auto = PathBuf::from(
        s2["recovered"][0]["to"]
            .as_str()
            .unwrap_or_else(|| panic!("{s2}")),
    );
    assert!(!part.exists());
    for file in [&recovered, &auto] {
        let (n, _) = mcap_full_read(file);
        let ticks = joint_state_ticks(&std::fs::read(file).unwrap(), false);
        assert!(n > ticks.len() * 2);
        for (i, (t, _)) in ticks.iter().enumerate() {
            assert_eq!(*t, i as u64, "every tick, in order: {}", file.display());
        }
        let (last, at) = *ticks.last().expect("ticks");
        let before_kill = killed_at.saturating_sub(at);
        assert!(
            before_kill <= 1_000_000_000,
            "{}: the last tick recovered ({last}) is {} ms before the kill",
            file.display(),
            before_kill / 1_000_000
        );
        // The plant re-anchors its clock after the machine stalls it, so its tick trails the
        // wall clock on a noisy machine; the check above is on the wall clock.
        assert!(last >= 1_000, "10 s in, tick {last}");
    }
}

#[test]
fn a_full_disk_leaves_the_loop_running_and_the_record_incomplete_but_readable() {
    use std::os::unix::process::CommandExt;
    let _one_at_a_time = realtime_lock();
    let mut attempt = 0;
    let (o, s, _prefix, _out) = loop {
        let prefix = Prefix::new(&format!("rdf{attempt}"));
        let out = OutDir::new(&format!("rdf{attempt}"));
        let mut cmd = launch_cmd(
            &session("case1"),
            &prefix,
            &out,
            &["--seconds", "8", "--no-telemetry"],
        );
        // The disk "fills" at 1.5 MB (RLIMIT_FSIZE on the supervisor's files; writes past it
        // fail with EFBIG), about 4 s into the recording.
        // SAFETY: setrlimit is async-signal-safe.
        unsafe {
            cmd.pre_exec(|| {
                let lim = libc::rlimit {
                    rlim_cur: 1_500_000,
                    rlim_max: libc::RLIM_INFINITY,
                };
                libc::setrlimit(libc::RLIMIT_FSIZE, &lim);
                Ok(())
            });
        }
        let o = wait_output(spawn(cmd), Duration::from_secs(60));
        let s = out.summary();
        attempt += 1;
        let stall = unexpected_stop_explained(&s).filter(|_| attempt < ATTEMPTS);
        if let (false, Some(why)) = (o.status.code() == Some(5), stall) {
            // A stall stopped the loop before the disk filled: not what this test is about.
            note_retry("recording full disk", &why);
            continue;
        }
        break (o, s, prefix, out);
    };
    assert_eq!(o.status.code(), Some(5), "{s}\n{}", stderr(&o));
    assert_eq!(s["outcome"], "record_incomplete", "{s}");
    assert_eq!(s["final_state"], "finished", "the loop ran to its end: {s}");
    assert_eq!(s["metrics"]["ticks"], 8000, "{s}");
    assert!(s["metrics"]["protective_stop"].is_null(), "{s}");
    let rec = &s["recording"];
    assert_eq!(rec["complete"], false, "{s}");
    assert!(
        rec["error"].as_str().unwrap_or("").contains("too large"),
        "the error names the cause: {s}"
    );
    assert!(stderr(&o).contains("record incomplete"), "{}", stderr(&o));
    // What was written reads, in order, up to the failure.
    let file = recording_of(&s);
    assert!(file.to_string_lossy().ends_with(".mcap.part"), "{s}");
    let ticks = joint_state_ticks(&std::fs::read(&file).unwrap(), true);
    assert!(ticks.len() >= 1000, "{} ticks readable", ticks.len());
    for (i, (t, _)) in ticks.iter().enumerate() {
        assert_eq!(*t, i as u64);
    }
}

/// A small tmpfs mounted for one test (the tests run as root), unmounted when dropped.
struct Tmpfs(PathBuf);

impl Tmpfs {
    fn mount(dir: PathBuf, size: &str) -> Tmpfs {
        std::fs::create_dir_all(&dir).expect("the mount point");
        let o = run({
            let mut c = std::process::Command::new("mount");
            c.args(["-t", "tmpfs", "-o", &format!("size={size}"), "tmpfs"])
                .arg(&dir);
            c
        });
        assert!(
            o.status.success(),
            "mount a tmpfs at {}: {}",
            dir.display(),
            stderr(&o)
        );
        Tmpfs(dir)
    }
}

impl Drop for Tmpfs {
    fn drop(&mut self) {
        let _ = std::process::Command::new("umount")
            .arg("-l")
            .arg(&self.0)
            .status();
        let _ = std::fs::remove_dir(&self.0);
    }
}

/// A really full file system as `--out` (a 3 MiB tmpfs, not a file-size limit: nothing more
/// fits, small files included): the loop runs to its end, the report is printed, the exit code
/// is 5 (record incomplete), and no empty or half-written file is left — the summary and the
/// samples are whole or absent, no temporary file remains, and the recording reads in order
/// up to the failure.
#[test]
fn a_really_full_file_system_prints_the_report_exits_5_and_leaves_no_half_written_file() {
    // Its hold time and heartbeats run on the wall clock: not beside a real-time group.
    let _one_at_a_time = realtime_lock();
    let disk = Tmpfs::mount(
        std::env::temp_dir().join(format!("rehab-it-{}-tmpfs", std::process::id())),
        "3m",
    );
    let out = OutDir(disk.0.join("s"));
    let prefix = Prefix::new("rtmpfs");
    // Lockstep: what the disk does is the point, not the machine's timing.
    let o = run(launch_cmd(
        &session("case1"),
        &prefix,
        &out,
        &["--seconds", "30", "--no-telemetry", "--mode", "lockstep"],
    ));
    let (text, log) = (stdout(&o), stderr(&o));
    let ctx = format!("{text}\n{log}");
    assert_eq!(o.status.code(), Some(5), "{ctx}");
    assert!(
        text.contains("outcome: RecordIncomplete"),
        "the report printed: {ctx}"
    );
    assert!(
        text.contains("final state Finished"),
        "the loop ran to its end: {ctx}"
    );
    assert!(
        log.contains("No space left on device"),
        "the cause named: {ctx}"
    );
    let mut files: Vec<(String, u64)> = std::fs::read_dir(&out.0)
        .expect("the output directory")
        .map(|e| {
            let e = e.unwrap();
            (
                e.file_name().to_string_lossy().into_owned(),
                e.metadata().unwrap().len(),
            )
        })
        .collect();
    files.sort();
    for (name, len) in &files {
        assert!(*len > 0, "{name} left empty: {files:?}\n{ctx}");
        assert!(!name.ends_with(".tmp"), "{name} left behind: {files:?}");
        if name == "summary.json" {
            let s: serde_json::Value =
                serde_json::from_slice(&std::fs::read(out.0.join(name)).unwrap())
                    .unwrap_or_else(|e| panic!("summary.json half-written: {e}"));
            assert_eq!(s["outcome"], "record_incomplete", "{s}");
        }
    }
    let part = files
        .iter()
        .find(|(n, _)| n.ends_with(".mcap.part"))
        .unwrap_or_else(|| panic!("the recording up to the failure: {files:?}"));
    let ticks = joint_state_ticks(&std::fs::read(out.0.join(&part.0)).unwrap(), true);
    assert!(ticks.len() >= 1000, "{} ticks readable", ticks.len());
    for (i, (t, _)) in ticks.iter().enumerate() {
        assert_eq!(*t, i as u64);
    }
    println!(
        "full tmpfs: exit 5, files left {files:?}, {} ticks readable",
        ticks.len()
    );
}

#[test]
fn the_supervisors_memory_does_not_grow_with_the_sessions_length() {
    let _one_at_a_time = realtime_lock();
    let rss = |seconds: &str, tag: &str| {
        for attempt in 0..ATTEMPTS {
            let prefix = Prefix::new(&format!("{tag}{attempt}"));
            let out = OutDir::new(&format!("{tag}{attempt}"));
            let o = run(launch_cmd(
                &session("case1"),
                &prefix,
                &out,
                &["--seconds", seconds, "--no-telemetry", "--mode", "lockstep"],
            ));
            let s = out.summary();
            if attempt + 1 < ATTEMPTS && !o.status.success() {
                if let Some(why) = unexpected_stop_explained(&s) {
                    note_retry(&format!("recording memory {tag}"), &why);
                    continue;
                }
            }
            assert!(o.status.success(), "{s}");
            return s["supervisor_peak_rss_kib"].as_u64().expect("peak RSS");
        }
        unreachable!()
    };
    let short = rss("20", "rm1");
    // 150 s is 9 times the supervisor's window of ticks; kept whole, its ticks alone would
    // take 60 MiB more.
    let long = rss("150", "rm2");
    assert!(long < 64 * 1024, "peak resident memory {long} KiB");
    assert!(
        long < short + 8 * 1024,
        "20 s: {short} KiB, 150 s: {long} KiB — it grows with the session"
    );
}

/// An independent decoder: Python's official MCAP reader with its ROS 2 support
/// (`mcap_ros2`, installed by `scripts/test` when missing) decodes every channel by the
/// ros2msg schema in the file, as Foxglove and PlotJuggler do, to the same values.
#[test]
fn the_official_python_reader_decodes_every_channel_by_its_schema() {
    let (out, s) = recorded_session("rpy", &["--seconds", "2", "--mode", "lockstep"]);
    let script = r#"
import json, sys
from mcap_ros2.reader import read_ros2_messages
counts, first, tf = {}, {}, None
for m in read_ros2_messages(sys.argv[1]):
    t = m.channel.topic
    counts[t] = counts.get(t, 0) + 1
    if t == "/joint_state" and m.ros_msg.tick == 1000:
        first["js"] = {"theta": list(m.ros_msg.theta), "tau": list(m.ros_msg.tau_applied_prev)}
    if t == "/torque_command" and m.ros_msg.tick == 1000:
        first["cmd"] = {"tau": list(m.ros_msg.tau), "k_hat": list(m.ros_msg.k_hat)}
    if t == "/tf" and tf is None:
        tf = [[x.parent_frame_id, x.child_frame_id, x.translation.x] for x in m.ros_msg.transforms]
print(json.dumps({"counts": counts, "first": first, "tf": tf}))
"#;
    let o = run({
        let mut c = std::process::Command::new("python3");
        c.arg("-c").arg(script).arg(recording_of(&s));
        c
    });
    assert!(o.status.success(), "python3 mcap_ros2: {}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).expect("JSON from python");
    let ticks = s["metrics"]["ticks"].as_u64().unwrap();
    for topic in ["/joint_state", "/estimate", "/torque_command"] {
        assert_eq!(v["counts"][topic].as_u64(), Some(ticks + 1), "{topic}: {v}");
    }
    assert!(v["counts"]["/session/event"].as_u64().unwrap() >= 3, "{v}");
    assert_eq!(
        v["tf"],
        serde_json::json!([
            ["base", "link1", 0.0],
            ["link1", "link2", 0.3],
            ["link2", "handle", 0.25]
        ]),
        "{v}"
    );
    // The same values as ticks.csv (which comes from our own reader), to the bit.
    let t = out.ticks();
    let r = (0..t.rows.len())
        .find(|&r| t.u64(r, "tick") == 1000)
        .unwrap();
    for (json, col) in [
        (&v["first"]["js"]["theta"][0], "theta1"),
        (&v["first"]["js"]["theta"][1], "theta2"),
        (&v["first"]["js"]["tau"][0], "tau_applied_prev1"),
        (&v["first"]["cmd"]["tau"][1], "tau2"),
        (&v["first"]["cmd"]["k_hat"][0], "k_hat1"),
    ] {
        assert_eq!(
            json.as_f64().unwrap().to_bits(),
            t.f64(r, col).to_bits(),
            "{col}: python {json}, ticks.csv {}",
            t.f64(r, col)
        );
    }
}

#[test]
fn a_report_of_a_recording_and_of_its_summary_shows_the_plots_the_measures_per_movement_and_the_events(
) {
    let (out, s) = recorded_session(
        "rp",
        &[
            "--seconds",
            "25",
            "--mode",
            "lockstep",
            "--patient-id",
            "P-report",
        ],
    );
    let file = recording_of(&s);
    let page = report_page(&file, &out.0.join("from-recording.html"));
    let laps = s["outcomes"]["repetitions"].as_u64().unwrap();
    assert_eq!(laps, 2, "25 s of a 10 s ellipse: {s}");
    assert_eq!(page.matches("<tr class=\"movement\">").count(), 2);
    assert!(page.contains("<svg"), "inline plots");
    assert!(
        !page.contains("<script") && !page.contains("src=\"http"),
        "self-contained"
    );
    assert!(page.contains("P-report"), "the patient");
    // The measures recomputed from the recorded ticks are the supervisor's own.
    let sparc = format!(
        "{:.4}",
        s["outcomes"]["movements"][0]["sparc"].as_f64().unwrap()
    );
    assert!(
        page.contains(&format!("<td class=\"num\">{sparc}</td>")),
        "movement 1 SPARC {sparc}"
    );
    let transitions = s["transitions"].as_array().unwrap().len();
    assert!(page.matches("<tr class=\"event\">").count() >= transitions);
    // From the summary: the same measures, its transitions, and the recording's plots.
    let page2 = report_page(
        &out.0.join("summary.json"),
        &out.0.join("from-summary.html"),
    );
    assert!(page2.contains(&format!("<td class=\"num\">{sparc}</td>")));
    assert_eq!(page2.matches("<tr class=\"event\">").count(), transitions);
    assert!(page2.contains("<svg"));
}
