//! The robot PC's process group, started as real binaries over real iceoryx2 shared memory.
//! Each test has its own service prefix, so they run in parallel without meeting.

use std::time::{Duration, Instant};

use rehab_common::config::{ControllerKind, SessionConfig};
use rehab_common::safety::StopReason;
use rehab_common::samples::{JointState, TickRecord, TickRow};
use rehab_common::sim::Simulation;
use rehab_ipc::Inbox;
use rehab_tests::*;

fn lockstep_is_bit_identical_to_the_in_process_simulation(kind: ControllerKind, tag: &str) {
    lockstep_matches_the_simulation_for(kind, tag, 5)
}

fn lockstep_matches_the_simulation_for(kind: ControllerKind, tag: &str, seconds: u32) {
    let _one_at_a_time = realtime_lock();
    let prefix = Prefix::new(tag);
    let out = OutDir::new(tag);
    let name = kind.id();
    let seconds_arg = seconds.to_string();
    let o = run(launch_cmd(
        &session("case1"),
        &prefix,
        &out,
        &[
            "--mode",
            "lockstep",
            "--seconds",
            &seconds_arg,
            "--controller",
            name,
        ],
    ));
    assert!(
        o.status.success(),
        "launch failed: {}\n{}",
        stdout(&o),
        stderr(&o)
    );
    // The recording names the controller and what its two state fields hold (its entry).
    let file = rehab_recording::read::RecordingFile::open(&recording_of(&out.summary())).unwrap();
    let contents = file.walk(|_, _, _| Ok(())).unwrap();
    let session_meta = &contents.metadata["session"];
    assert_eq!(session_meta["controller_id"], kind.id());
    assert_eq!(
        [
            session_meta["torque_command.d_hat"].as_str(),
            session_meta["torque_command.k_hat"].as_str()
        ],
        kind.entry().state_names
    );

    let mut cfg = SessionConfig::load(&session("case1")).unwrap();
    cfg.duration_s = f64::from(seconds);
    cfg.validate().unwrap();
    let ticks = seconds as usize * 1000;
    let mut records: Vec<TickRecord> = Vec::new();
    Simulation::new(&cfg, kind)
        .unwrap()
        .run(|r| records.push(*r));
    assert_eq!(records.len(), ticks);

    assert_ticks_match(&out, &records, name);
    // The arm really moved along the exercise: the comparison is not of constants.
    let swing = records
        .iter()
        .map(|r| (r.joint_state.theta[0] - records[0].joint_state.theta[0]).abs())
        .fold(0.0, f64::max);
    assert!(swing > 0.1, "joint 1 moved only {swing} rad");
    assert!(
        records
            .iter()
            .all(|r| r.command.tau.iter().all(|t| t.is_finite()))
            && records.iter().any(|r| r.command.tau[0] != 0.0)
    );
    // An AAN controller's learned assistance acted: the comparison is not of the PD alone.
    // (The paper's impedance terms are near zero before case I's first push at 6 s.)
    if matches!(
        kind,
        ControllerKind::AAN_EMKEN | ControllerKind::AAN_WOLBRECHT
    ) {
        assert!(
            records.iter().any(|r| r.command.tau_i[0].abs() > 1e-3),
            "{name}: τ_i stayed zero"
        );
    }
}

/// Every field of every tick of the process group's record (but the clocks') equals the
/// in-process simulation's, to the bit.
fn assert_ticks_match(out: &OutDir, records: &[TickRecord], name: &str) {
    let ticks = records.len();
    let csv = out.ticks();
    assert!(csv.rows.len() >= ticks, "{} rows", csv.rows.len());
    let mut compared = 0usize;
    for (k, rec) in records.iter().enumerate() {
        assert_eq!(csv.u64(k, "parts"), 7, "tick {k} incomplete in the record");
        for (field, value) in row_fields(&TickRow::new(7, rec)) {
            if TickRow::is_timing_field(&field) {
                continue;
            }
            let got = &csv.rows[k][csv.col(&field)];
            let same = match (got.parse::<f64>(), value.parse::<f64>()) {
                (Ok(a), Ok(b)) => a.to_bits() == b.to_bits(),
                _ => got == &value,
            };
            assert!(
                same,
                "{name}: tick {k} field {field}: process group {got} vs simulation {value}"
            );
            compared += 1;
        }
    }
    assert!(compared >= ticks * 40, "{compared} values compared");
}

#[test]
fn lockstep_haipc_is_bit_identical() {
    lockstep_is_bit_identical_to_the_in_process_simulation(ControllerKind::HAIPC, "lsa");
}

#[test]
fn lockstep_hipc_is_bit_identical() {
    lockstep_is_bit_identical_to_the_in_process_simulation(ControllerKind::HIPC, "lsh");
}

/// The assist-as-needed controllers through the process group: AAN-E over 12 s, so that the
/// second movement applies what the first taught it; AAN-W adapts from the first tick.
#[test]
fn lockstep_aan_controllers_are_bit_identical() {
    lockstep_matches_the_simulation_for(ControllerKind::AAN_EMKEN, "lse", 12);
    lockstep_matches_the_simulation_for(ControllerKind::AAN_WOLBRECHT, "lsw", 5);
}

#[test]
fn sigkill_of_the_controller_stops_the_plant_within_the_hold_time_and_is_named() {
    let _one_at_a_time = realtime_lock();
    let prefix = Prefix::new("kc");
    let out = OutDir::new("kc");
    // The session must still be running at the kill. On this VM a freeze of the whole machine
    // longer than the 20 ms hold time now and then stops a session protectively before that
    // (as it must); an attempt whose stop the probes blame on the machine is noted and run
    // again, once.
    let mut attempt = 1;
    let running = loop {
        let running = Running::start(launch_cmd(
            &session("case1"),
            &prefix,
            &out,
            &["--seconds", "20"],
        ));
        let pid = wait_for_process(&["rehab-controller", &prefix.0], Duration::from_secs(10));
        running.wait_active();
        // The kill half a second into the session (its time, not a synchronisation), if the
        // session is still active by the supervisor's log (not by the process's exit, which
        // comes only after the record is written).
        std::thread::sleep(Duration::from_millis(500));
        if !running.log().contains("session Active →") || attempt == 2 {
            kill(pid, libc::SIGKILL);
            break running;
        }
        let (_, log) = running.finish(Duration::from_secs(5));
        let summary = out.summary();
        let why = unexpected_stop_explained(&summary).unwrap_or_else(|| {
            panic!("the session ended before the kill, unexplained by the probes: {summary}\n{log}")
        });
        note_retry(
            "sigkill_of_the_controller",
            &format!("the session ended before the kill: {why}"),
        );
        attempt += 1;
    };
    let (code, err) = running.finish(Duration::from_secs(20));
    assert_eq!(code, Some(3), "exit code; stderr:\n{err}");
    assert!(
        err.contains("controller") && err.contains("SIGKILL"),
        "the supervisor must name the stage and why:\n{err}"
    );

    let summary = out.summary();
    let stop = &summary["plant_stop"];
    // Either the supervisor saw the death first and commanded the stop, or the plant's own
    // deadline policy stopped it: both must happen within the hold time.
    let reason = stop["reason"].as_str().unwrap();
    assert!(
        reason.contains("no torque command") || reason.contains("commanded"),
        "{stop}"
    );
    let stop_ns = stop["timestamp_ns"].as_u64().unwrap();
    // The last command the plant received: row r's latency belongs to tick r−1's command.
    let csv = out.ticks();
    let r = (1..csv.rows.len())
        .rev()
        .find(|&r| csv.u64(r, "command_latency_ns") > 0)
        .expect("a received command");
    let received_ns = csv.u64(r - 1, "js_timestamp_ns") + csv.u64(r, "command_latency_ns");
    let after_ms = (stop_ns as f64 - received_ns as f64) / 1e6;
    // 20 ms hold; the plant wakes by a timer at exactly that instant, so allow its wake-up
    // latency on this VM (≤ 1 ms) on top.
    assert!(
        after_ms > 0.0 && after_ms <= 21.0,
        "protective stop {after_ms:.3} ms after the last command ({reason})"
    );
    // From the stop on, the motors apply only the stop damping (zero torque at rest).
    let first_stopped = (0..csv.rows.len())
        .find(|&i| csv.u64(i, "plant_mode") == 1)
        .expect("a stopped tick");
    for i in first_stopped + 1..csv.rows.len() {
        for j in [1, 2] {
            let tau = csv.f64(i, &format!("tau_applied_prev{j}"));
            let w = csv.f64(i - 1, &format!("theta_dot{j}"));
            assert!(
                tau.abs() <= 0.5 * w.abs() + 1e-9,
                "tick {i}: τ{j} = {tau} in protective stop (θ̇ = {w})"
            );
        }
    }
    // The next launch with the same prefix finds nothing stale in its way.
    let out2 = OutDir::new("kc2");
    let o2 = run(launch_cmd(
        &session("case1"),
        &prefix,
        &out2,
        &["--mode", "lockstep", "--seconds", "0.5"],
    ));
    assert!(o2.status.success(), "relaunch: {}", stderr(&o2));
    assert!(
        prefix.shm_files().is_empty(),
        "left behind: {:?}",
        prefix.shm_files()
    );
}

#[test]
fn sigkill_of_the_supervisor_leaves_the_plant_to_stop_on_its_own() {
    let _one_at_a_time = realtime_lock();
    let prefix = Prefix::new("ks");
    let out = OutDir::new("ks");
    let mut running = Running::start(launch_cmd(
        &session("case1"),
        &prefix,
        &out,
        &["--seconds", "20"],
    ));
    let plant = wait_for_process(&["rehab-plant", &prefix.0], Duration::from_secs(10));
    // Watch the plant from outside, over the group's own shared memory.
    let config = rehab_ipc::group_config(&prefix.0).unwrap();
    let node = rehab_ipc::node(&config, "observer").unwrap();
    let sub: Inbox<JointState> = poll_until(
        "the joint-state service opens",
        Duration::from_secs(10),
        || Inbox::open_unwoken(&node, rehab_ipc::JOINT_STATE, 2048).ok(),
    );
    running.wait_active();
    sub.drain(|_| {}).unwrap();
    kill(running.child.id() as i32, libc::SIGKILL);
    let killed = Instant::now();
    let _ = running.child.wait();
    let mut stopped: Option<(JointState, Duration)> = None;
    let mut after_stop = Vec::new();
    while killed.elapsed() < Duration::from_secs(3) {
        sub.drain(|js| match stopped {
            None if js.stop_reason().is_some() => stopped = Some((js, killed.elapsed())),
            Some(_) => after_stop.push(js),
            None => {}
        })
        .unwrap();
        if stopped.is_some() && after_stop.len() > 50 {
            break;
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    let (js, when) =
        stopped.expect("the plant never reported a protective stop after the supervisor died");
    let reason = js.stop_reason().unwrap();
    assert!(
        matches!(
            reason,
            StopReason::CommandTimeout | StopReason::SupervisorLost
        ),
        "{reason:?}"
    );
    assert!(
        when < Duration::from_millis(500),
        "stopped only after {when:?}"
    );
    for j in &after_stop {
        for i in 0..2 {
            assert!(j.tau_applied_prev[i].abs() <= 0.5 * 3.0 + 1e-9);
        }
        assert!(j.stop_reason().is_some(), "a protective stop is latched");
    }
    // The orphaned plant holds the stop for orphan_hold_s (1 s), then exits.
    let what = format!("the orphaned plant (pid {plant}) exits");
    poll_until(&what, Duration::from_secs(5), || {
        pids_with(&["rehab-plant", &prefix.0])
            .is_empty()
            .then_some(())
    });
    drop(sub);
    drop(node);
    // The dead supervisor's node is cleaned by the next launch.
    let out2 = OutDir::new("ks2");
    let o2 = run(launch_cmd(
        &session("case1"),
        &prefix,
        &out2,
        &["--mode", "lockstep", "--seconds", "0.5"],
    ));
    assert!(
        o2.status.success(),
        "relaunch after the crash: {}",
        stderr(&o2)
    );
}

#[test]
fn a_launch_after_everything_was_sigkilled_cleans_the_stale_shared_memory() {
    let _one_at_a_time = realtime_lock();
    let prefix = Prefix::new("ka");
    let out = OutDir::new("ka");
    let mut running = Running::start(launch_cmd(
        &session("case1"),
        &prefix,
        &out,
        &["--seconds", "20"],
    ));
    running.wait_active();
    let mut pids = pids_with(&["rehab-", &prefix.0]);
    pids.push(running.child.id() as i32);
    for p in &pids {
        kill(*p, libc::SIGKILL);
    }
    let _ = running.child.wait();
    let start = Instant::now();
    while !pids_with(&["rehab-", &prefix.0]).is_empty() {
        assert!(start.elapsed() < Duration::from_secs(5));
        std::thread::sleep(Duration::from_millis(20));
    }
    assert!(
        !prefix.shm_files().is_empty(),
        "a SIGKILLed group should leave shared memory behind"
    );
    let out2 = OutDir::new("ka2");
    let o = run(launch_cmd(
        &session("case1"),
        &prefix,
        &out2,
        &["--mode", "lockstep", "--seconds", "1"],
    ));
    assert!(o.status.success(), "relaunch: {}", stderr(&o));
    assert!(
        stderr(&o).contains("dead iceoryx2 nodes"),
        "the relaunch should report the cleanup:\n{}",
        stderr(&o)
    );
    assert_eq!(out2.summary()["outcome"], "finished");
}

#[test]
fn a_bad_config_is_named_and_starts_no_process() {
    let _one_at_a_time = realtime_lock();
    let dir = std::env::temp_dir().join(format!("rehab-badcfg-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(dir.join("session")).unwrap();
    for f in [
        "robot.toml",
        "controllers.toml",
        "limits.toml",
        "robot_pc.toml",
        "session/case1.toml",
    ] {
        std::fs::copy(config_dir().join(f), dir.join(f)).unwrap();
    }
    let robot = std::fs::read_to_string(dir.join("robot.toml"))
        .unwrap()
        .replace("elbow_mass_kg = 0.8", "elbow_mass_kg = -0.8");
    std::fs::write(dir.join("robot.toml"), robot).unwrap();
    let prefix = Prefix::new("bc");
    let out = OutDir::new("bc");
    let o = run(launch_cmd(
        &dir.join("session/case1.toml"),
        &prefix,
        &out,
        &[] as &[&str],
    ));
    let err = stderr(&o);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains("robot.toml") && err.contains("elbow_mass_kg") && err.contains("-0.8"),
        "{err}"
    );
    assert!(pids_with(&[&prefix.0]).is_empty(), "a process was started");
    assert!(prefix.shm_files().is_empty(), "shared memory was created");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn two_groups_on_one_host_never_see_each_other() {
    let _one_at_a_time = realtime_lock();
    let (pa, pb) = (Prefix::new("ga"), Prefix::new("gb"));
    let (oa, ob) = (OutDir::new("ga"), OutDir::new("gb"));
    let a = spawn(launch_cmd(
        &session("case1"),
        &pa,
        &oa,
        &[
            "--mode",
            "lockstep",
            "--seconds",
            "3",
            "--controller",
            "haipc",
        ],
    ));
    let b = spawn(launch_cmd(
        &session("case2"),
        &pb,
        &ob,
        &[
            "--mode",
            "lockstep",
            "--seconds",
            "3",
            "--controller",
            "hipc",
        ],
    ));
    let (a, b) = (
        wait_output(a, Duration::from_secs(60)),
        wait_output(b, Duration::from_secs(60)),
    );
    assert!(
        a.status.success() && b.status.success(),
        "{}\n{}",
        stderr(&a),
        stderr(&b)
    );
    let (sa, sb) = (oa.summary(), ob.summary());
    assert_eq!(
        (sa["session"].as_str(), sa["controller"].as_str()),
        (Some("case1"), Some("HAIPC"))
    );
    assert_eq!(
        (sb["session"].as_str(), sb["controller"].as_str()),
        (Some("case2"), Some("HIPC"))
    );
    // Each recorded only its own ticks, all of them.
    assert_eq!(sa["metrics"]["ticks"], 3000);
    assert_eq!(sb["metrics"]["ticks"], 3000);
}

#[test]
fn a_stalled_estimator_is_named_and_the_plant_stops() {
    let _one_at_a_time = realtime_lock();
    let prefix = Prefix::new("st");
    let out = OutDir::new("st");
    let running = Running::start(launch_cmd(
        &session("case1"),
        &prefix,
        &out,
        &["--seconds", "20"],
    ));
    let pid = wait_for_process(&["rehab-estimator", &prefix.0], Duration::from_secs(10));
    running.wait_active();
    // Stall it (it stays alive): only the data flow shows the failure.
    kill(pid, libc::SIGSTOP);
    let (code, err) = running.finish(Duration::from_secs(20));
    assert_eq!(code, Some(3), "{err}");
    assert!(
        err.contains("estimator") && err.contains("hung"),
        "the supervisor must name the stalled stage:\n{err}"
    );
    let s = out.summary();
    assert_eq!(s["final_state"], "fault");
    assert!(
        s["plant_stop"].is_object(),
        "the plant must be in protective stop: {}",
        s["plant_stop"]
    );
    // The stalled process was not left behind (its zombie reaped within a moment).
    poll_until("the estimator gone", Duration::from_secs(2), || {
        pids_with(&["rehab-estimator", &prefix.0])
            .is_empty()
            .then_some(())
    });
}

#[test]
fn an_open_emergency_stop_circuit_stops_the_plant_at_once_and_is_reported() {
    let _one_at_a_time = realtime_lock();
    let prefix = Prefix::new("es");
    let out = OutDir::new("es");
    let running = Running::start(launch_cmd(
        &session("case1"),
        &prefix,
        &out,
        &["--seconds", "20"],
    ));
    let plant = wait_for_process(&["rehab-plant", &prefix.0], Duration::from_secs(10));
    running.wait_active();
    // Press the simulated robot's e-stop button: its circuit opens.
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: ts is a valid out-pointer.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    let pressed_ns = ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64;
    kill(plant, libc::SIGUSR1);
    let (code, err) = running.finish(Duration::from_secs(20));
    assert_eq!(
        code,
        Some(4),
        "exit code of a protective stop; stderr:\n{err}"
    );
    assert!(err.contains("hardware emergency stop open"), "{err}");
    let summary = out.summary();
    let stop = &summary["plant_stop"];
    assert!(
        stop["reason"]
            .as_str()
            .unwrap()
            .contains("hardware emergency stop"),
        "{stop}"
    );
    let after_ms = (stop["timestamp_ns"].as_u64().unwrap() as i64 - pressed_ns as i64) as f64 / 1e6;
    assert!(
        (0.0..20.0).contains(&after_ms),
        "the plant stopped {after_ms} ms after the circuit opened"
    );
    // From the stop on, every tick the plant published is in protective stop.
    let csv = out.ticks();
    let stop_tick = stop["tick"].as_u64().unwrap() as usize;
    let later: Vec<usize> = (stop_tick + 1..csv.rows.len()).collect();
    assert!(!later.is_empty(), "no tick recorded after the stop");
    assert!(
        later.iter().all(|&r| csv.u64(r, "plant_mode") == 1),
        "a tick after the stop was running"
    );
    assert!(summary["timing"]["ticks"].as_u64().unwrap() < 10_000);
}

#[test]
fn a_session_whose_zenoh_port_is_taken_runs_to_its_end_and_says_why_nothing_went_out() {
    let _one_at_a_time = realtime_lock();
    let prefix = Prefix::new("zt");
    let out = OutDir::new("zt");
    // Something else holds the port the robot's Zenoh peer would listen on.
    let taken = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let endpoint = format!("tcp/{}", taken.local_addr().unwrap());
    let o = run(launch_cmd(
        &session("case1"),
        &prefix,
        &out,
        &[
            "--mode",
            "lockstep",
            "--seconds",
            "2",
            "--zenoh-listen",
            &endpoint,
        ],
    ));
    assert!(o.status.success(), "{}\n{}", stdout(&o), stderr(&o));
    let summary = out.summary();
    let why = summary["telemetry_error"].as_str().unwrap_or_default();
    assert!(why.contains("Zenoh"), "{summary}");
    // Nothing went out, and the session's record says so: the link's first note.
    assert_eq!(summary["telemetry"]["frames_published"], 0, "{summary}");
    let first_note = summary["telemetry_notes"][0].as_str().unwrap_or_default();
    assert!(
        first_note.contains("telemetry is offline") && first_note.contains("trying again"),
        "{summary}"
    );
    assert!(stdout(&o).contains("telemetry: offline at the start"));
    assert_eq!(summary["outcome"], "finished");
    // The session is the in-process simulation's, bit for bit.
    assert_metrics_are_the_simulations(&summary, "case1", 2.0);
    assert!(out.ticks().rows.len() >= 2000);
    drop(taken);
}

/// A therapist's guidance as a command log (TELEOP.md A1.4): a lease in replace mode, a
/// target stream at 50 Hz, a refused duplicate and a refused stranger, a jog, an explicit end,
/// the lease lost (the shipped `lost_action` pauses: the session's resume hands back).
fn guidance_log() -> String {
    let mut lines = vec![r#"{"input":"grant","tick":500,"lease":7,"mode":"replace"}"#.to_string()];
    let mut seq = 0;
    for k in (520..2500).step_by(20) {
        seq += 1;
        let s = (k - 520) as f64 / 1980.0;
        let (x, y) = (0.33 - 0.10 * s, 0.30 - 0.05 * s);
        lines.push(format!(
            r#"{{"input":"target","tick":{k},"lease":7,"seq":{seq},"point":[{x},{y}]}}"#
        ));
        if k == 1000 {
            lines.push(format!(
                r#"{{"input":"target","tick":{k},"lease":7,"seq":{seq},"point":[0.5,0.5]}}"#
            ));
            lines.push(format!(
                r#"{{"input":"target","tick":{k},"lease":8,"seq":{},"point":[0.5,0.5]}}"#,
                seq + 1
            ));
        }
    }
    for k in (2600..3200).step_by(20) {
        seq += 1;
        lines.push(format!(
            r#"{{"input":"twist","tick":{k},"lease":7,"seq":{seq},"linear":[0.0,0.03,0.0]}}"#
        ));
    }
    seq += 1;
    lines.push(format!(
        r#"{{"input":"end","tick":3200,"lease":7,"seq":{seq}}}"#
    ));
    lines.push(r#"{"input":"lease_ended","tick":3400,"reason":"expired"}"#.into());
    lines.push(r#"{"input":"hand_back","tick":3600}"#.into());
    lines.join("\n")
}

#[test]
fn a_command_log_guides_the_process_group_bit_identically_to_the_simulation() {
    let _one_at_a_time = realtime_lock();
    let prefix = Prefix::new("tlg");
    let out = OutDir::new("tlg");
    let log_path = out.0.join("guidance.jsonl");
    std::fs::create_dir_all(&out.0).unwrap();
    std::fs::write(&log_path, guidance_log()).unwrap();
    let o = run(launch_cmd(
        &session("case1"),
        &prefix,
        &out,
        &[
            "--mode".as_ref(),
            "lockstep".as_ref(),
            "--seconds".as_ref(),
            "8".as_ref(),
            "--teleop-log".as_ref(),
            log_path.as_os_str(),
        ],
    ));
    assert!(
        o.status.success(),
        "launch failed: {}\n{}",
        stdout(&o),
        stderr(&o)
    );

    let mut cfg = SessionConfig::load(&session("case1")).unwrap();
    cfg.duration_s = 8.0;
    cfg.validate().unwrap();
    let log = rehab_common::teleop::log::TeleopLog::parse(&guidance_log()).unwrap();
    let mut sim = Simulation::with_teleop_log(&cfg, cfg.controller, log).unwrap();
    let mut records: Vec<TickRecord> = Vec::new();
    sim.run(|r| records.push(*r));
    assert_ticks_match(&out, &records, "guided");

    // The guidance acted: every state of the stream was passed, the hand was taken off the
    // exercise by centimetres, and given back.
    use rehab_common::teleop::TeleopState as S;
    let states: Vec<u8> = records.iter().map(|r| r.command.teleop_state).collect();
    for s in [
        S::Idle,
        S::Leased,
        S::Active,
        S::Holding,
        S::Lost,
        S::HandingBack,
    ] {
        assert!(states.contains(&(s as u8)), "never {s:?}");
    }
    assert_eq!(
        *states.last().unwrap(),
        S::Idle as u8,
        "handed back by the end"
    );
    let plan = rehab_common::assembly::exercise_plan(&cfg);
    let off = records
        .iter()
        .map(|r| {
            let p = r.command.endpoint_r;
            let e = plan.at(r.command.tick).endpoint;
            ((p[0] - e[0]).powi(2) + (p[1] - e[1]).powi(2)).sqrt()
        })
        .fold(0.0, f64::max);
    assert!(
        off > 0.02,
        "the reference left the exercise by only {off} m"
    );
    let t = sim.controller().teleop().unwrap();
    use rehab_common::teleop::Rejection as R;
    assert_eq!(
        (
            t.arbiter().rejections.of(R::OldSeq),
            t.arbiter().rejections.of(R::WrongLease)
        ),
        (1, 1)
    );
    // No protective stop from any of it.
    assert!(records
        .iter()
        .all(|r| r.joint_state.plant_mode != rehab_common::samples::PLANT_PROTECTIVE_STOP));
}
