//! Session publishing over real Zenoh sessions on loopback (random ports, per-test robot ids).

use std::collections::BTreeMap;
use std::process::Output;
use std::time::{Duration, Instant};

use rehab_telemetry::wire::{Frame, GapDetector};
use rehab_tests::*;
use zenoh::handlers::FifoChannel;
use zenoh::sample::SampleKind;
use zenoh::Wait;

/// A clinic-side peer listening on a random loopback port; returns it and its locator.
fn clinic_peer() -> (zenoh::Session, String) {
    let mut c = zenoh::Config::default();
    c.insert_json5("mode", r#""peer""#).unwrap();
    c.insert_json5("scouting/multicast/enabled", "false")
        .unwrap();
    c.insert_json5("listen/endpoints", r#"["tcp/127.0.0.1:0"]"#)
        .unwrap();
    let s = zenoh::open(c).wait().expect("zenoh peer");
    let loc = s
        .info()
        .locators()
        .wait()
        .first()
        .expect("a locator")
        .to_string();
    (s, loc)
}

fn robot_id(tag: &str) -> String {
    format!("r{tag}{}", std::process::id())
}

fn frames_of(samples: &[Vec<u8>]) -> BTreeMap<u64, Frame> {
    samples
        .iter()
        .map(|b| Frame::decode(b).expect("frame"))
        .map(|f| (f.seq, f))
        .collect()
}

/// A real-time session whose plant stop the probes explain by a stall of the machine (it
/// starved the loop: the plant stopped protectively, as it must) is not what these tests check:
/// such an attempt is noted where the test command's output shows it, and run again, at most
/// three attempts in all.
fn with_retries(name: &str, f: fn(&str) -> Result<(), String>) {
    let _one_at_a_time = realtime_lock();
    let last = with_attempts(name, 3, |n| f(&(n + 1).to_string()), |r| r.clone().err());
    if let Err(e) = last {
        panic!("attempt 3: {e}");
    }
}

fn stopped_by_a_freeze(out: &OutDir) -> Result<(), String> {
    match unexpected_stop_explained(&out.summary()) {
        Some(why) => Err(why),
        None => Ok(()),
    }
}

#[test]
fn a_subscriber_started_before_the_session_gets_every_frame_and_the_summary() {
    with_retries("every_frame_and_the_summary", every_frame_and_the_summary);
}

fn every_frame_and_the_summary(attempt: &str) -> Result<(), String> {
    let (clinic, loc) = clinic_peer();
    let robot = robot_id(&format!("a{attempt}"));
    let frames = clinic
        .declare_subscriber(format!("rehab/{robot}/session/*/frames"))
        .with(FifoChannel::new(100_000))
        .wait()
        .unwrap();
    let summaries = clinic
        .declare_subscriber(format!("rehab/{robot}/session/*/summary"))
        .with(FifoChannel::new(16))
        .wait()
        .unwrap();
    let events = clinic
        .declare_subscriber(format!("rehab/{robot}/session/*/events"))
        .with(FifoChannel::new(1000))
        .wait()
        .unwrap();
    let prefix = Prefix::new(&format!("za{attempt}"));
    let out = OutDir::new(&format!("za{attempt}"));
    let o = run(launch_cmd(
        &session("case1"),
        &prefix,
        &out,
        &telemetry_args("5", &robot, &loc),
    ));
    stopped_by_a_freeze(&out)?;
    assert!(o.status.success(), "{}\n{}", out.summary(), stderr(&o));

    let mut raw = Vec::new();
    let deadline = Instant::now() + Duration::from_secs(3);
    while Instant::now() < deadline {
        match frames.recv_timeout(Duration::from_millis(100)) {
            Ok(Some(s)) => {
                assert_eq!(
                    s.encoding().to_string(),
                    format!(
                        "application/cdr;{}",
                        rehab_telemetry::wire::frame_encoding_schema()
                    ),
                    "the schema and its version in the encoding"
                );
                raw.push(s.payload().to_bytes().to_vec());
            }
            _ if !raw.is_empty() => break,
            _ => {}
        }
    }
    let mut gaps = GapDetector::default();
    let mut ticks = Vec::new();
    for b in &raw {
        let f = Frame::decode(b).unwrap();
        gaps.observe(f.seq);
        ticks.extend(f.samples.iter().map(|s| s.tick));
    }
    let own = out.summary();
    let published = own["telemetry"]["frames_published"].as_u64().unwrap();
    // Frames hold at most 20 ticks (about 5: one supervisor drain), so there are at least 250.
    assert!(published >= 250, "{published} frames published");
    assert_eq!(raw.len() as u64, published, "every published frame arrived");
    assert_eq!((gaps.missing, gaps.duplicates), (0, 0), "sequence gaps");
    assert_eq!(
        ticks,
        (0..5000).collect::<Vec<u64>>(),
        "every tick, in order"
    );

    let summary = summaries
        .recv_timeout(Duration::from_secs(2))
        .ok()
        .flatten()
        .expect("the final summary");
    let published: serde_json::Value =
        serde_json::from_slice(&summary.payload().to_bytes()).unwrap();
    assert_eq!(
        published["metrics"], own["metrics"],
        "the published summary must equal the supervisor's own"
    );
    assert_eq!(published["session_id"], own["session_id"]);
    assert_eq!(own["telemetry"]["dropped_items"], 0);

    let mut kinds = Vec::new();
    while let Ok(Some(e)) = events.try_recv() {
        let v: serde_json::Value = serde_json::from_slice(&e.payload().to_bytes()).unwrap();
        kinds.push(format!(
            "{}→{}",
            v["from"].as_str().unwrap_or(""),
            v["to"].as_str().unwrap_or("")
        ));
    }
    assert_eq!(
        kinds,
        ["idle→ready", "ready→active", "active→finished"],
        "state transitions as events"
    );
    clinic.close().wait().unwrap();
    Ok(())
}

#[test]
fn a_subscriber_that_joins_mid_session_receives_the_history() {
    with_retries("history_then_live", history_then_live);
}

fn history_then_live(attempt: &str) -> Result<(), String> {
    let (clinic, loc) = clinic_peer();
    let robot = robot_id(&format!("b{attempt}"));
    let prefix = Prefix::new(&format!("zb{attempt}"));
    let out = OutDir::new(&format!("zb{attempt}"));
    let running = Running::start(launch_cmd(
        &session("case1"),
        &prefix,
        &out,
        &telemetry_args("5", &robot, &loc),
    ));
    running.wait_active();
    // The subscriber joins 1.5 s into the session (the late join's time, not a
    // synchronisation).
    std::thread::sleep(Duration::from_millis(1500));
    let live = clinic
        .declare_subscriber(format!("rehab/{robot}/session/*/frames"))
        .with(FifoChannel::new(100_000))
        .wait()
        .unwrap();
    let history: Vec<Vec<u8>> = clinic
        .get(format!("rehab/{robot}/session/*/history"))
        // Every frame is a reply on the same key: ask for all of them, not the latest.
        .consolidation(zenoh::query::ConsolidationMode::None)
        .timeout(Duration::from_secs(2))
        .wait()
        .unwrap()
        .iter()
        .filter_map(|r| r.result().ok().map(|s| s.payload().to_bytes().to_vec()))
        .collect();
    let (code, log) = running.finish(Duration::from_secs(20));
    stopped_by_a_freeze(&out)?;
    assert_eq!(code, Some(0), "{log}");
    let mut later = Vec::new();
    while let Ok(Some(s)) = live.recv_timeout(Duration::from_millis(300)) {
        later.push(s.payload().to_bytes().to_vec());
    }
    let old = frames_of(&history);
    assert!(old.len() > 50, "history of {} frames", old.len());
    assert_eq!(
        old.keys().next(),
        Some(&0),
        "history starts at the session's first frame"
    );
    let mut all = old.clone();
    all.extend(frames_of(&later));
    let seqs: Vec<u64> = all.keys().copied().collect();
    let published = out.summary()["telemetry"]["frames_published"]
        .as_u64()
        .unwrap();
    assert_eq!(
        seqs,
        (0..published).collect::<Vec<u64>>(),
        "history and live frames together leave no gap"
    );
    let ticks: Vec<u64> = all
        .values()
        .flat_map(|f| f.samples.iter().map(|s| s.tick))
        .collect();
    assert_eq!(
        ticks,
        (0..5000).collect::<Vec<u64>>(),
        "every tick once, in order"
    );
    clinic.close().wait().unwrap();
    Ok(())
}

#[test]
fn a_robot_appears_and_disappears_within_100_ms_of_a_sigkill() {
    let _one_at_a_time = realtime_lock();
    let (clinic, loc) = clinic_peer();
    let robot = robot_id("c");
    let alive = clinic
        .liveliness()
        .declare_subscriber(format!("rehab/{robot}/alive"))
        .history(true)
        .with(FifoChannel::new(64))
        .wait()
        .unwrap();
    let prefix = Prefix::new("zc");
    let out = OutDir::new("zc");
    let mut child = spawn(launch_cmd(
        &session("case1"),
        &prefix,
        &out,
        &telemetry_args("20", &robot, &loc),
    ));
    let appeared = alive
        .recv_timeout(Duration::from_secs(10))
        .ok()
        .flatten()
        .expect("the robot never appeared");
    assert_eq!(appeared.kind(), SampleKind::Put);
    assert_eq!(appeared.key_expr().as_str(), format!("rehab/{robot}/alive"));
    // The kill half a second after it appeared (the fault's time, not a synchronisation).
    std::thread::sleep(Duration::from_millis(500));
    kill(child.id() as i32, libc::SIGKILL);
    let killed = Instant::now();
    let gone = alive
        .recv_timeout(Duration::from_secs(5))
        .ok()
        .flatten()
        .expect("the robot never disappeared");
    let after = killed.elapsed();
    assert_eq!(gone.kind(), SampleKind::Delete);
    assert!(
        after <= Duration::from_millis(100),
        "disappeared {after:?} after the SIGKILL"
    );
    let _ = child.wait();
    clinic.close().wait().unwrap();
}

fn command(clinic: &zenoh::Session, robot: &str, payload: &str) -> serde_json::Value {
    let replies = clinic
        .get(format!("rehab/{robot}/cmd"))
        .payload(payload.to_string())
        .timeout(Duration::from_secs(3))
        .wait()
        .unwrap();
    let reply = replies
        .recv_timeout(Duration::from_secs(3))
        .ok()
        .flatten()
        .expect("a reply to the command");
    let bytes = match reply.result() {
        Ok(s) => s.payload().to_bytes().to_vec(),
        Err(e) => e.payload().to_bytes().to_vec(),
    };
    serde_json::from_slice(&bytes).expect("a JSON reply")
}

#[test]
fn commands_are_accepted_or_rejected_by_session_state_and_malformed_ones_never_crash() {
    let _one_at_a_time = realtime_lock();
    let (clinic, loc) = clinic_peer();
    let robot = robot_id("d");
    let prefix = Prefix::new("zd");
    let out = OutDir::new("zd");
    let child = spawn(launch_cmd(
        &session("case1"),
        &prefix,
        &out,
        &telemetry_args("30", &robot, &loc),
    ));
    // Wait until the session is active (its frames flow).
    let frames = clinic
        .declare_subscriber(format!("rehab/{robot}/session/*/frames"))
        .with(FifoChannel::new(10_000))
        .wait()
        .unwrap();
    frames
        .recv_timeout(Duration::from_secs(10))
        .ok()
        .flatten()
        .expect("the session never started");

    let r = command(&clinic, &robot, r#"{"command":"pause"}"#);
    assert_eq!(
        (r["accepted"].as_bool(), r["state"].as_str()),
        (Some(true), Some("paused")),
        "{r}"
    );
    // While paused, time stands still: no new frames beyond what was in flight. An absence
    // is seen only over a window: drain what was in flight for 300 ms, then watch 500 ms.
    std::thread::sleep(Duration::from_millis(300));
    while frames.try_recv().ok().flatten().is_some() {}
    std::thread::sleep(Duration::from_millis(500));
    assert!(
        frames.try_recv().ok().flatten().is_none(),
        "frames kept coming while paused"
    );

    let r = command(&clinic, &robot, r#"{"command":"pause"}"#);
    assert_eq!(r["accepted"], false);
    assert!(
        r["reason"].as_str().unwrap().contains("already paused"),
        "{r}"
    );
    let r = command(&clinic, &robot, "{nope");
    assert_eq!(r["accepted"], false);
    assert!(r["reason"].as_str().unwrap().contains("malformed"), "{r}");
    // A megabyte of command is not read: rejected as it stands, counted with the malformed.
    let huge = format!(r#"{{"command":"pause","x":"{}"}}"#, "a".repeat(1 << 20));
    let r = command(&clinic, &robot, &huge);
    assert_eq!(r["accepted"], false);
    assert!(
        r["reason"]
            .as_str()
            .unwrap()
            .contains("at most 4096 are read"),
        "{r}"
    );
    let r = command(&clinic, &robot, r#"{"command":"start","session":"case2"}"#);
    assert_eq!(r["accepted"], false);
    assert!(!r["reason"].as_str().unwrap().is_empty());

    let r = command(&clinic, &robot, r#"{"command":"resume"}"#);
    assert_eq!(
        (r["accepted"].as_bool(), r["state"].as_str()),
        (Some(true), Some("active")),
        "{r}"
    );
    frames
        .recv_timeout(Duration::from_secs(2))
        .ok()
        .flatten()
        .expect("frames resume after resume");
    let r = command(&clinic, &robot, r#"{"command":"resume"}"#);
    assert_eq!(r["accepted"], false, "resume while active: {r}");

    // Stop is a controlled stop: the session is Stopping until the torque has ramped down.
    let r = command(&clinic, &robot, r#"{"command":"stop"}"#);
    assert_eq!(
        (r["accepted"].as_bool(), r["state"].as_str()),
        (Some(true), Some("stopping")),
        "{r}"
    );
    let o = wait_output(child, Duration::from_secs(20));
    assert!(
        o.status.success(),
        "a stopped session ends cleanly: {}",
        stderr(&o)
    );
    let s = out.summary();
    assert_eq!(s["final_state"], "finished");
    assert_eq!(
        (
            s["commands"]["accepted"].as_u64(),
            s["commands"]["rejected"].as_u64(),
            s["commands"]["malformed"].as_u64()
        ),
        (Some(3), Some(5), Some(2))
    );
    // The pause did not trip any watchdog, and the session ended well before its 30 s.
    // The stop was a controlled one: no protective stop at all, the plant holding at the end.
    let stop = &s["metrics"]["protective_stop"];
    assert!(stop.is_null(), "{stop}");
    let states = states_entered(&s);
    assert!(states.ends_with(&["stopping", "finished"]), "{states:?}");
    assert_eq!(s["outcome"], "finished");
    assert!(s["metrics"]["ticks"].as_u64().unwrap() < 30_000);
    clinic.close().wait().unwrap();
}

#[test]
fn a_router_killed_mid_session_leaves_the_session_to_finish_as_if_it_had_no_telemetry() {
    let _one_at_a_time = realtime_lock();
    // Once more (at most three sessions) only when the plant stopped and the probes caught the
    // machine stalling a CPU just before, or the kernel a stage starved in the window: a
    // killed router takes no CPU from the loop.
    let (o, out, since_kill, _prefix) = with_attempts(
        "telemetry router killed",
        3,
        session_with_its_router_killed,
        |(o, out, _, _)| machine_stopped(o, out),
    );
    assert!(o.status.success(), "{}\n{}", out.summary(), stderr(&o));
    let summary = out.summary();
    assert_eq!(summary["final_state"], "finished", "{summary}");
    assert!(
        summary["timing"]["ticks"].as_u64() == Some(60_000),
        "{summary}"
    );
    assert!(
        since_kill > Duration::from_millis(500),
        "the router died {since_kill:?} before the session ended"
    );
    // The loop never depended on the router: the metrics are the simulation's, bit for bit.
    assert_metrics_are_the_simulations(&summary, "case1", 60.0);
    // What went out before the kill is counted; nothing blocked.
    assert!(
        summary["telemetry"]["frames_published"]
            .as_u64()
            .unwrap_or(0)
            > 0,
        "{summary}"
    );
}

/// A 60 s lockstep session streaming to the clinic's router (the clinic service in router
/// mode), the router SIGKILLed once it has 100 frames: how `rehab launch` ended, its outputs,
/// and how long before its exit the router died.
fn session_with_its_router_killed(attempt: usize) -> (Output, OutDir, Duration, Prefix) {
    let plain = config_dir().join("zenoh/clinic-router-plain.json5");
    let router = ClinicService::start(&[
        "--zenoh-config",
        plain.to_str().unwrap(),
        "--listen",
        "tcp/127.0.0.1:0",
    ]);
    let tag = format!("rk{attempt}");
    let robot = robot_id(&tag);
    let (prefix, out) = (Prefix::new(&tag), OutDir::new(&tag));
    let mut args = telemetry_args("60", &robot, &router.locators[0]);
    args.extend(["--mode".to_string(), "lockstep".to_string()]);
    let child = spawn(launch_cmd(&session("case1"), &prefix, &out, &args));
    router.wait_for(
        "the robot's frames at the router",
        Duration::from_secs(15),
        |c| {
            let v = c.get_status(&format!("/api/robots/{robot}/view"), &[]).1;
            (v["samples_received"].as_u64().unwrap_or(0) > 100).then_some(())
        },
    );
    kill(router.child.id() as i32, libc::SIGKILL);
    let killed_at = Instant::now();
    let o = wait_output(child, Duration::from_secs(120));
    drop(router);
    (o, out, killed_at.elapsed(), prefix)
}

#[test]
fn a_subscriber_too_slow_for_the_stream_slows_nothing_on_the_robot() {
    let _one_at_a_time = realtime_lock();
    let (clinic, locator) = clinic_peer();
    // Once more (at most three sessions) only for the machine caught stopping the session.
    let (o, out, got, _prefix) = with_attempts(
        "telemetry slow subscriber",
        3,
        |n| session_with_a_slow_subscriber(&clinic, &locator, n),
        |(o, out, _, _)| machine_stopped(o, out),
    );
    assert!(o.status.success(), "{}\n{}", out.summary(), stderr(&o));
    let summary = out.summary();
    assert_eq!(summary["final_state"], "finished", "{summary}");
    assert_metrics_are_the_simulations(&summary, "case1", 30.0);
    let published = summary["telemetry"]["frames_published"]
        .as_u64()
        .unwrap_or(0);
    assert!(
        published > 0 && got < published,
        "published {published}, the slow one took {got}"
    );
    // The lockstep session ran at its own pace: far faster than the subscriber could follow.
    let wall = summary["wall_s"].as_f64().unwrap();
    assert!(
        wall < published as f64 * 0.020,
        "{wall} s of wall time for {published} frames"
    );
}

/// A 30 s lockstep session streaming to `locator` while a subscriber there takes 20 ms per
/// frame (a twentieth of what a 1 kHz robot sends): how it ended, its outputs, and how many
/// frames the slow subscriber took.
fn session_with_a_slow_subscriber(
    clinic: &zenoh::Session,
    locator: &str,
    attempt: usize,
) -> (Output, OutDir, u64, Prefix) {
    let tag = format!("sl{attempt}");
    let robot = robot_id(&tag);
    let taken = std::sync::Arc::new(std::sync::atomic::AtomicU64::new(0));
    let t = taken.clone();
    let slow = clinic
        .declare_subscriber(format!("rehab/{robot}/session/*/frames"))
        .callback(move |_| {
            std::thread::sleep(Duration::from_millis(20));
            t.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        })
        .wait()
        .unwrap();
    let (prefix, out) = (Prefix::new(&tag), OutDir::new(&tag));
    let mut args = telemetry_args("30", &robot, locator);
    args.extend(["--mode".to_string(), "lockstep".to_string()]);
    let o = wait_output(
        spawn(launch_cmd(&session("case1"), &prefix, &out, &args)),
        Duration::from_secs(120),
    );
    let got = taken.load(std::sync::atomic::Ordering::Relaxed);
    drop(slow);
    (o, out, got, prefix)
}

/// A loopback port free at this moment, for a service that must come back on the same one.
fn free_port() -> u16 {
    let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    l.local_addr().unwrap().port()
}

/// The notes of a summary's telemetry link, in order.
fn telemetry_notes(summary: &serde_json::Value) -> Vec<String> {
    summary["telemetry_notes"]
        .as_array()
        .map(|a| {
            a.iter()
                .filter_map(|n| n.as_str().map(String::from))
                .collect()
        })
        .unwrap_or_default()
}

#[test]
fn a_robot_whose_zenoh_port_frees_up_mid_session_goes_online_and_streams_the_rest() {
    with_retries("port_frees_up", port_frees_up);
}

fn port_frees_up(attempt: &str) -> Result<(), String> {
    let taken = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let endpoint = format!("tcp/{}", taken.local_addr().unwrap());
    let robot = robot_id(&format!("pf{attempt}"));
    let (clinic, loc) = clinic_peer();
    let frames = clinic
        .declare_subscriber(format!("rehab/{robot}/session/*/frames"))
        .with(FifoChannel::new(10_000))
        .wait()
        .unwrap();
    let (prefix, out) = (Prefix::new("pf"), OutDir::new(&format!("pf{attempt}")));
    let mut args = telemetry_args("10", &robot, &loc);
    args.extend(["--mode", "realtime", "--zenoh-listen", &endpoint].map(String::from));
    let running = Running::start(launch_cmd(&session("case1"), &prefix, &out, &args));
    running.wait_active();
    // The fault: the port the robot listens on is still held for the session's first second
    // (a duration the fault lasts: no state to wait on).
    std::thread::sleep(Duration::from_secs(1));
    drop(taken);
    let first = frames
        .recv_timeout(Duration::from_secs(8))
        .ok()
        .flatten()
        .map(|s| Frame::decode(&s.payload().to_bytes()).expect("a frame"));
    let (code, log) = running.finish(Duration::from_secs(30));
    stopped_by_a_freeze(&out)?;
    assert_eq!(code, Some(0), "{log}");
    let summary = out.summary();
    assert_eq!(summary["outcome"], "finished", "{summary}");
    let first = first.expect("no frame reached the clinic after the port was let go");
    // It went online mid-session: its first frame is from after the held second (1000 ticks
    // at 1 kHz; half of that allows for periods lost to overruns, which the bound on missed
    // ticks below limits).
    let first_tick = first.samples[0].tick;
    assert!(first_tick > 500, "first frame at tick {first_tick}");
    let notes = telemetry_notes(&summary);
    assert!(
        notes.first().is_some_and(|n| n.contains("offline"))
            && notes.iter().any(|n| n.contains("telemetry is online")),
        "{notes:?}"
    );
    assert!(
        summary["telemetry_error"]
            .as_str()
            .is_some_and(|e| e.contains("Zenoh")),
        "{summary}"
    );
    assert!(
        summary["telemetry"]["frames_published"]
            .as_u64()
            .is_some_and(|n| n > 0),
        "{summary}"
    );
    assert!(summary["metrics"]["protective_stop"].is_null(), "{summary}");
    missed_within_noise(&out, &summary)
        .map(|_| ())
        .map_err(|e| panic!("{e}"))
}

#[test]
fn a_router_killed_at_5_s_of_a_real_time_session_comes_back_and_the_robot_reconnects() {
    with_retries("router_comes_back", router_comes_back);
}

fn router_comes_back(attempt: &str) -> Result<(), String> {
    let plain = config_dir().join("zenoh/clinic-router-plain.json5");
    let listen = format!("tcp/127.0.0.1:{}", free_port());
    let args = [
        "--zenoh-config",
        plain.to_str().unwrap(),
        "--listen",
        &listen,
    ];
    let router = ClinicService::start(&args);
    let robot = robot_id(&format!("rb{attempt}"));
    let (prefix, out) = (Prefix::new("rb"), OutDir::new(&format!("rb{attempt}")));
    let mut launch = telemetry_args("15", &robot, &router.locators[0]);
    launch.extend(["--mode".to_string(), "realtime".to_string()]);
    let mut child = spawn(launch_cmd(&session("case1"), &prefix, &out, &launch));
    let received = |c: &ClinicService| {
        let v = c.get_status(&format!("/api/robots/{robot}/view"), &[]).1;
        v["samples_received"].as_u64().unwrap_or(0)
    };
    // The fault: the router is killed 5 s into the session, and started again on its port.
    // A session that ended before (a protective stop) is judged by its own diagnosis.
    let ended_early = router.wait_for(
        "5 s of the session",
        Duration::from_secs(20),
        |c| match child.try_wait().expect("try_wait") {
            Some(_) => Some(true),
            None => (received(c) >= 5000).then_some(false),
        },
    );
    if ended_early {
        stopped_by_a_freeze(&out)?;
        panic!("the session ended before 5 s: {}", out.summary());
    }
    kill(router.child.id() as i32, libc::SIGKILL);
    drop(router);
    let router = ClinicService::start(&args);
    router.wait_for(
        "the robot's frames at the restarted router",
        Duration::from_secs(8),
        |c| (received(c) > 0).then_some(()),
    );
    let o = wait_output(child, Duration::from_secs(40));
    assert!(o.status.success(), "{}", stderr(&o));
    stopped_by_a_freeze(&out)?;
    let summary = out.summary();
    assert_eq!(summary["outcome"], "finished", "{summary}");
    assert_eq!(summary["timing"]["ticks"], 15_000, "{summary}");
    assert!(summary["metrics"]["protective_stop"].is_null(), "{summary}");
    let notes = telemetry_notes(&summary);
    let lost = notes.iter().position(|n| n.contains("lost its connection"));
    let back = notes.iter().position(|n| n.contains("reconnected"));
    assert!(lost.is_some() && back.is_some() && lost < back, "{notes:?}");
    // The events are in the session's own recording too (its report lists them).
    let page = report_page(&recording_of(&summary), &out.0.join("report.html"));
    assert!(
        page.contains("telemetry lost its connection") && page.contains("telemetry reconnected"),
        "the recording's events"
    );
    missed_within_noise(&out, &summary)
        .map(|_| ())
        .map_err(|e| panic!("{e}"))
}

/// A client with no code of ours (`tests/python/live_frames.py`: the `eclipse-zenoh` package,
/// `mcap-ros2-support`'s decoder and `jsonschema`), given only the robot id, finds the live
/// session, fetches the schemas from the robot and decodes every frame; its values are the
/// recording's, tick for tick, to the bit, and every event, running metrics and the summary is
/// valid against its JSON Schema.
#[test]
fn a_python_client_with_no_code_of_ours_decodes_every_live_frame_to_the_recordings_values() {
    with_retries("python_client_decodes_live_frames", python_client_decodes);
}

fn python_client_decodes(attempt: &str) -> Result<(), String> {
    let robot = robot_id(&format!("py{attempt}"));
    let listen = format!("tcp/127.0.0.1:{}", free_port());
    let client = PythonClient::start("live_frames.py", &[&robot, &listen, "30"]);
    let prefix = Prefix::new(&format!("zpy{attempt}"));
    let dir = OutDir::new(&format!("zpy{attempt}"));
    let o = run(launch_cmd(
        &session("case1"),
        &prefix,
        &dir,
        &telemetry_args("3", &robot, &listen),
    ));
    stopped_by_a_freeze(&dir)?;
    assert!(o.status.success(), "{}", stderr(&o));
    let got = client.answer();

    let own = dir.summary();
    assert_eq!(got["session_id"], own["session_id"], "the session it found");
    assert_eq!(got["media"], "application/cdr");
    assert_eq!(got["schema"], rehab_telemetry::wire::FRAME_SCHEMA_NAME);
    assert_eq!(got["version"], rehab_telemetry::wire::FRAME_SCHEMA_VERSION);
    // Every schema fetched; every event, running metrics and the summary valid against its own.
    assert_eq!(
        got["schema_keys"],
        serde_json::json!(rehab_telemetry::wire::schemas()
            .iter()
            .map(|(n, _, _)| *n)
            .chain([rehab_telemetry::wire::SUMMARY_SCHEMA_NAME])
            .map(|n| format!("rehab/{robot}/schema/{n}"))
            .collect::<std::collections::BTreeSet<_>>()),
    );
    assert_eq!(got["invalid"], serde_json::json!([]), "{}", got["invalid"]);
    assert!(
        got["validated"]["events"].as_u64().unwrap_or(0) >= 3,
        "{}",
        got["validated"]
    );
    assert!(
        got["validated"]["metrics"].as_u64().unwrap_or(0) >= 2,
        "{}",
        got["validated"]
    );
    assert_eq!(
        got["validated"]["summary"], 1,
        "the summary, against its schema"
    );
    let frames = own["telemetry"]["frames_published"].as_u64().unwrap();
    assert_eq!(
        got["seqs"].as_array().unwrap().len() as u64,
        frames,
        "every frame"
    );
    // The frames carry the session's ticks; the recording has one reading more, the plant's
    // after the last command.
    let ticks = own["metrics"]["ticks"].as_u64().unwrap() as usize;
    let recorded = recorded_samples(&recording_of(&own));
    assert_eq!(recorded.len(), ticks + 1);
    let samples = got["samples"].as_array().unwrap();
    assert_eq!(samples.len(), ticks, "every tick");
    for (py, rec) in samples.iter().zip(&recorded) {
        same_sample(py, rec);
    }
    Ok(())
}

/// A Python client of `tests/python` that prints `ready` once subscribed, then one JSON
/// answer (it gives up on its own after the timeout it is given).
struct PythonClient {
    child: KillOnDrop,
    out: std::io::BufReader<std::process::ChildStdout>,
}

impl PythonClient {
    fn start(script: &str, args: &[&str]) -> PythonClient {
        use std::io::BufRead;
        let script = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("python")
            .join(script);
        let mut client = std::process::Command::new("python3");
        client
            .arg(&script)
            .args(args)
            .env_remove("RUST_LOG")
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped());
        let mut child = KillOnDrop(Some(spawn(client)));
        let mut out = std::io::BufReader::new(child.0.as_mut().unwrap().stdout.take().unwrap());
        let mut line = String::new();
        out.read_line(&mut line).expect("the client's first line");
        assert_eq!(line.trim(), "ready", "{script:?} did not start");
        PythonClient { child, out }
    }

    /// Its answer, within a fixed ceiling of 60 s; it must exit with success.
    fn answer(self) -> serde_json::Value {
        let PythonClient { child, mut out } = self;
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            let mut rest = String::new();
            let _ = std::io::Read::read_to_string(&mut out, &mut rest);
            let _ = tx.send(rest);
        });
        let rest = rx
            .recv_timeout(Duration::from_secs(60))
            .expect("the Python client answered within 60 s");
        let o = wait_output(child.take(), Duration::from_secs(10));
        assert!(o.status.success(), "python client: {}", stderr(&o));
        serde_json::from_str(rest.trim()).expect("the client's JSON")
    }
}

/// The recording's ticks as the live frames carry them.
fn recorded_samples(file: &std::path::Path) -> Vec<rehab_telemetry::wire::TelemetrySample> {
    let file = rehab_recording::read::RecordingFile::open(file).unwrap();
    let mut samples = Vec::new();
    rehab_recording::export::ticks(&file, |_, r| {
        samples.push(rehab_telemetry::wire::TelemetrySample::from(r));
        Ok(())
    })
    .unwrap();
    samples
}

/// Every field the Python client decoded equals the recorded one, bit for bit (the
/// supervisor's hand-over time is the live stream's own).
fn same_sample(py: &serde_json::Value, rec: &rehab_telemetry::wire::TelemetrySample) {
    // The client sends a float as its 64 bits; ours are numbers, floats or integers.
    fn bits(v: &serde_json::Value, ours: bool) -> Vec<u64> {
        let one = |x: &serde_json::Value| match (x.as_u64(), ours) {
            (Some(n), _) => n,
            (None, true) => x.as_f64().map_or(u64::MAX, f64::to_bits),
            (None, false) => u64::MAX,
        };
        match v {
            serde_json::Value::Array(a) => a.iter().map(one).collect(),
            x => vec![one(x)],
        }
    }
    let ours = serde_json::to_value(rec).unwrap();
    let fields = ours.as_object().unwrap();
    assert_eq!(py.as_object().unwrap().len(), fields.len(), "{py}");
    for (name, want) in fields {
        if name == "supervisor_ns" {
            continue;
        }
        let got = &py[name];
        assert_eq!(
            bits(got, false),
            bits(want, true),
            "tick {}: {name}: {got} ≠ {want}",
            rec.tick
        );
    }
}

/// A ROS 2 subscriber that is not ours (`tests/python/ros2_peer.py`: rmw_zenoh's formats
/// implemented from its source, rosidl's type hash, mcap-ros2-support's CDR decoder) finds the
/// robot's node and topics by their liveliness tokens alone, subscribes under the keys its own
/// type hashes give, and decodes `JointState` and `TFMessage` from a live session of the
/// shipped configuration with `[ros2]` added: every message carries rmw_zenoh's attachment,
/// and its values are the recording's at that tick, to the bit; the frames' chain ends at the
/// recorded handle position.
#[test]
fn a_ros2_subscriber_not_ours_discovers_the_arm_by_its_tokens_and_decodes_its_messages() {
    with_retries("ros2_subscriber_decodes_the_arm", ros2_subscriber_decodes);
}

/// The ROS 2 domain of the test (not the default 0: the token and key must carry it).
const ROS2_DOMAIN: u32 = 17;

/// The shipped robot_pc.toml with a `[ros2]` table, in `dir` (its Zenoh file made absolute).
fn robot_pc_with_ros2(dir: &OutDir) -> std::path::PathBuf {
    let shipped = config_dir().join("robot_pc.toml");
    let text = std::fs::read_to_string(&shipped).unwrap();
    let zenoh_line = "zenoh_config_file = \"zenoh/robot-peer.json5\"";
    assert!(text.contains(zenoh_line), "{}", shipped.display());
    let zenoh_file = config_dir().join("zenoh/robot-peer.json5");
    let text = text.replace(
        zenoh_line,
        &format!("zenoh_config_file = {:?}", zenoh_file.display().to_string()),
    ) + &format!("\n[ros2]\ndomain_id = {ROS2_DOMAIN}\npublish_rate_hz = 100.0\n");
    let path = dir.0.join("robot_pc.ros2.toml");
    std::fs::create_dir_all(&dir.0).unwrap();
    std::fs::write(&path, text).unwrap();
    path
}

/// A ROS 2 operator that is not ours (`tests/python/ros2_teleop.py`: an rmw_zenoh node from
/// rmw_zenoh's formats, mcap-ros2-support's CDR encoder) finds the robot's four servo
/// subscriptions and its `servo_node/status` by their tokens, each type hash its own, and
/// guides the hand to a target with `clicked_point` under the standing lease
/// (`ros2_standing_lease = true`); a jog of an unknown joint and a sample without rmw_zenoh's
/// attachment are refused and counted by reason.
#[test]
fn a_ros2_operator_not_ours_guides_the_arm_through_clicked_point_under_the_standing_lease() {
    with_retries("ros2_operator", ros2_operator);
}

fn ros2_operator(attempt: &str) -> Result<(), String> {
    let robot = robot_id(&format!("rt{attempt}"));
    let listen = format!("tcp/127.0.0.1:{}", free_port());
    let domain = ROS2_DOMAIN.to_string();
    let (x, y) = (0.20, 0.27);
    let client = PythonClient::start(
        "ros2_teleop.py",
        &[&listen, &robot, &domain, "40", "0.20", "0.27"],
    );
    let prefix = Prefix::new(&format!("zrt{attempt}"));
    let dir = OutDir::new(&format!("zrt{attempt}"));
    let robot_pc = robot_pc_with_ros2(&dir);
    let text = std::fs::read_to_string(&robot_pc).unwrap();
    let standing = "ros2_standing_lease = false";
    assert!(text.contains(standing), "the shipped [teleop] names it");
    std::fs::write(
        &robot_pc,
        text.replace(standing, "ros2_standing_lease = true"),
    )
    .unwrap();
    let mut args = telemetry_args("8", &robot, &listen);
    args.extend(["--robot-pc".into(), robot_pc.display().to_string()]);
    let o = run(launch_cmd(&session("case1"), &prefix, &dir, &args));
    stopped_by_a_freeze(&dir)?;
    assert!(o.status.success(), "{}", stderr(&o));
    let got = client.answer();
    let ns = format!("/{robot}");
    let subs = &got["discovered"]["subscriptions"];
    for t in [
        "cmd_vel",
        "clicked_point",
        "servo_node/delta_joint_cmds",
        "servo_node/delta_twist_cmds",
    ] {
        assert!(
            subs.as_array()
                .unwrap()
                .contains(&serde_json::json!(format!("{ns}/{t}"))),
            "{t}: {got}"
        );
    }
    // MoveIt Servo's codes: 0 (no warning) at least; nothing outside its table.
    let statuses: Vec<i64> = got["statuses"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_i64().unwrap())
        .collect();
    assert!(statuses.contains(&0), "{got}");
    assert!(statuses.iter().all(|s| (-1..=6).contains(s)), "{got}");

    let csv = dir.ticks();
    let n = csv.rows.len();
    let nearest = csv.closest_reference(x, y);
    assert!(
        nearest < 0.001,
        "the reference came only within {nearest} m of the target"
    );
    let far = (0..n)
        .map(|k| csv.f64(k, "endpoint_r_x") + csv.f64(k, "endpoint_r_y"))
        .fold(0.0, f64::max);
    assert!(
        far < 0.8,
        "the target sent without an attachment was applied"
    );
    assert!(
        (0..n).all(|k| csv.u64(k, "plant_mode") != 1),
        "no protective stop"
    );
    let t = &dir.summary()["teleop"];
    let refused = &t["refused_by_reason"];
    assert_eq!(refused["unknown_joint"].as_u64(), Some(1), "{t}");
    assert_eq!(refused["malformed"].as_u64(), Some(1), "{t}");
    assert!(t["applied"].as_u64().unwrap_or(0) >= 40, "{t}");
    Ok(())
}

fn ros2_subscriber_decodes(attempt: &str) -> Result<(), String> {
    let robot = robot_id(&format!("ros{attempt}"));
    let listen = format!("tcp/127.0.0.1:{}", free_port());
    let domain = ROS2_DOMAIN.to_string();
    let client = PythonClient::start("ros2_peer.py", &[&listen, &domain, "30"]);
    let prefix = Prefix::new(&format!("zros{attempt}"));
    let dir = OutDir::new(&format!("zros{attempt}"));
    let robot_pc = robot_pc_with_ros2(&dir);
    let mut args = telemetry_args("3", &robot, &listen);
    args.extend(["--robot-pc".into(), robot_pc.display().to_string()]);
    let started_ns = wall_ns();
    let o = run(launch_cmd(&session("case1"), &prefix, &dir, &args));
    stopped_by_a_freeze(&dir)?;
    assert!(o.status.success(), "{}", stderr(&o));
    let got = client.answer();
    let own = dir.summary();

    let ns = format!("/{robot}");
    assert_eq!(
        got["discovered"]["nodes"],
        serde_json::json!([format!("{ns}/rehab_arm")])
    );
    assert_eq!(
        got["discovered"]["topics"],
        serde_json::json!([
            [format!("{ns}/joint_states"), "sensor_msgs/msg/JointState"],
            [format!("{ns}/patient_torque"), "sensor_msgs/msg/JointState"],
            ["/tf", "tf2_msgs/msg/TFMessage"],
        ])
    );
    assert_eq!(got["token_errors"], serde_json::json!([]));
    let recorded = recorded_samples(&recording_of(&own));
    let published = own["telemetry"]["ros2_messages_published"]
        .as_u64()
        .unwrap();
    let per_topic = published / 4;
    assert_eq!(
        per_topic,
        (recorded.len() as u64 - 1).div_ceil(10),
        "one per 10 ticks"
    );
    for (topic, check) in [
        (
            format!("{ns}/joint_states"),
            joint_state_is_the_tick as MessageCheck,
        ),
        (format!("{ns}/patient_torque"), patient_torque_is_the_tick),
        ("/tf".to_string(), frames_are_the_tick),
    ] {
        let t = &got["topics"][&topic];
        assert_eq!(t["problems"], serde_json::json!([]), "{topic}");
        let messages = t["messages"].as_array().unwrap();
        let seqs: Vec<u64> = messages
            .iter()
            .map(|m| m["seq"].as_u64().unwrap())
            .collect();
        assert_eq!(
            seqs.last().copied(),
            Some(per_topic),
            "{topic}: up to the last"
        );
        assert!(
            seqs.windows(2).all(|w| w[1] == w[0] + 1) && seqs.len() as u64 * 10 >= per_topic * 9,
            "{topic}: consecutive, at least 90 % of {per_topic}: {seqs:?}"
        );
        // Every stamp a tick's own time: exactly 10 ms apart per 10 ticks, however the
        // messages went out (the wall clock at publish drifted 0.05–37 ms per 10 ticks).
        let header = |m: &serde_json::Value| {
            if topic == "/tf" {
                m["transforms"][0]["header"].clone()
            } else {
                m["header"].clone()
            }
        };
        let first = &messages[0];
        let (t0, s0) = (
            (first["seq"].as_u64().unwrap() - 1) * 10,
            stamp_ns(&header(first)),
        );
        for m in messages {
            let tick = (m["seq"].as_u64().unwrap() - 1) * 10;
            assert_eq!(
                stamp_ns(&header(m)) - s0,
                (tick - t0) * 1_000_000,
                "{topic}: tick {tick}'s stamp"
            );
        }
        for m in messages {
            let tick = (m["seq"].as_u64().unwrap() - 1) * 10;
            let source_ns = m["source_ns"].as_u64().unwrap();
            assert!(
                source_ns > started_ns && source_ns < wall_ns(),
                "{topic}: source time"
            );
            check(m, &recorded[tick as usize], &robot, source_ns);
        }
    }
    Ok(())
}

type MessageCheck = fn(&serde_json::Value, &rehab_telemetry::wire::TelemetrySample, &str, u64);

fn wall_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_nanos() as u64
}

/// The header's stamp is the tick's own time (the session's epoch, fixed by its first
/// published tick, plus k periods): within 100 ms of its publish time, the attachment's.
fn stamp_is(header: &serde_json::Value, source_ns: u64) {
    let ns = stamp_ns(header);
    assert!(
        ns.abs_diff(source_ns) < 100_000_000,
        "the stamp {ns} against the publish time {source_ns}"
    );
}

fn stamp_ns(header: &serde_json::Value) -> u64 {
    header["stamp"]["sec"].as_u64().unwrap() * 1_000_000_000
        + header["stamp"]["nanosec"].as_u64().unwrap()
}

fn f64_bits(v: &[f64]) -> serde_json::Value {
    serde_json::json!(v.iter().map(|x| x.to_bits()).collect::<Vec<_>>())
}

fn joint_state_is_the_tick(
    m: &serde_json::Value,
    s: &rehab_telemetry::wire::TelemetrySample,
    _: &str,
    source_ns: u64,
) {
    stamp_is(&m["header"], source_ns);
    assert_eq!(m["name"], serde_json::json!(["shoulder", "elbow"]));
    assert_eq!(m["position"], f64_bits(&s.theta), "tick {}", s.tick);
    assert_eq!(m["velocity"], f64_bits(&s.theta_dot), "tick {}", s.tick);
    assert_eq!(m["effort"], f64_bits(&s.tau_applied), "tick {}", s.tick);
}

fn patient_torque_is_the_tick(
    m: &serde_json::Value,
    s: &rehab_telemetry::wire::TelemetrySample,
    _: &str,
    source_ns: u64,
) {
    stamp_is(&m["header"], source_ns);
    assert_eq!(m["position"], serde_json::json!([]));
    assert_eq!(m["effort"], f64_bits(&s.tau_h_hat), "tick {}", s.tick);
}

/// base_link → upper_arm → forearm → handle, composed in the plane, ends at the handle.
fn frames_are_the_tick(
    m: &serde_json::Value,
    s: &rehab_telemetry::wire::TelemetrySample,
    robot: &str,
    source_ns: u64,
) {
    let transforms = m["transforms"].as_array().unwrap();
    let names = ["base_link", "upper_arm", "forearm", "handle"];
    let (mut x, mut y, mut heading) = (0.0f64, 0.0f64, 0.0f64);
    assert_eq!(transforms.len(), 3);
    for (k, t) in transforms.iter().enumerate() {
        stamp_is(&t["header"], source_ns);
        assert_eq!(t["header"]["frame_id"], format!("{robot}/{}", names[k]));
        assert_eq!(t["child_frame_id"], format!("{robot}/{}", names[k + 1]));
        let f = |v: &serde_json::Value| f64::from_bits(v.as_u64().unwrap());
        let (tr, q) = (&t["transform"]["translation"], &t["transform"]["rotation"]);
        let (tx, ty) = (f(&tr["x"]), f(&tr["y"]));
        x += heading.cos() * tx - heading.sin() * ty;
        y += heading.sin() * tx + heading.cos() * ty;
        heading += 2.0 * f(&q["z"]).atan2(f(&q["w"]));
    }
    let e = s.endpoint;
    assert!(
        (x - e[0]).abs() < 1e-9 && (y - e[1]).abs() < 1e-9,
        "tick {}: the chain ends at ({x}, {y}), the handle is at {e:?}",
        s.tick
    );
}

/// A remote operator that is not ours (`tests/python/teleop_native.py`: the `eclipse-zenoh`
/// package, CDR by `struct`) takes the lease, guides the hand to a target over the native key
/// `rehab/<robot>/teleop/cmd`, and releases it (TELEOP.md T7, T10): the hand reaches the
/// target, a second operator is refused by name, a stranger's commands and one without its
/// attachment are never applied, the release hands back to the exercise, and nothing stops.
#[test]
fn a_python_operator_guides_the_arm_over_the_native_teleop_key() {
    with_retries("native_teleop", native_teleop);
}

/// The recording's `/teleop/command` channel as Python's `mcap` (with `mcap_ros2`) decodes it
/// by the schema in the file.
fn teleop_channel(recording: &std::path::Path) -> Vec<serde_json::Value> {
    let script = r#"
import json, sys
from mcap_ros2.reader import read_ros2_messages
out = []
for m in read_ros2_messages(sys.argv[1], topics=["/teleop/command"]):
    r = m.ros_msg
    out.append({k: getattr(r, k) for k in ("tick", "lease", "seq", "source", "kind", "verdict",
        "t_client_ns", "t_clinic_ns", "t_robot_ns", "t_applied_ns")} | {"values": list(r.values)})
print(json.dumps(out))
"#;
    let o = run({
        let mut c = std::process::Command::new("python3");
        c.arg("-c").arg(script).arg(recording);
        c
    });
    assert!(o.status.success(), "python3 mcap_ros2: {}", stderr(&o));
    serde_json::from_str(&stdout(&o)).expect("JSON from python")
}

fn native_teleop(attempt: &str) -> Result<(), String> {
    let robot = robot_id(&format!("tn{attempt}"));
    let listen = format!("tcp/127.0.0.1:{}", free_port());
    let (x, y) = (0.20, 0.27);
    let client = PythonClient::start("teleop_native.py", &[&robot, &listen, "20", "0.20", "0.27"]);
    let prefix = Prefix::new(&format!("ztn{attempt}"));
    let dir = OutDir::new(&format!("ztn{attempt}"));
    let o = run(launch_cmd(
        &session("case1"),
        &prefix,
        &dir,
        &telemetry_args("10", &robot, &listen),
    ));
    stopped_by_a_freeze(&dir)?;
    assert!(o.status.success(), "{}", stderr(&o));
    let got = client.answer();
    assert_eq!(got["grant"]["accepted"], true, "{got}");
    assert!(got["grant"]["lease"].as_u64().unwrap_or(0) > 0, "{got}");
    assert_eq!(got["refused"]["accepted"], false, "{got}");
    assert!(
        got["refused"]["reason"]
            .as_str()
            .unwrap_or("")
            .contains("held by ana"),
        "{got}"
    );
    assert_eq!(got["release"]["accepted"], true, "{got}");

    // The recording's command channel, read by Python's official MCAP reader: every command
    // with its verdict, as the summary counts them.
    let summary = dir.summary();
    let commands = teleop_channel(&recording_of(&summary));
    let t = &summary["teleop"];
    let verdicts = |v: &str| commands.iter().filter(|c| c["verdict"] == v).count() as u64;
    assert_eq!(verdicts("applied"), t["applied"].as_u64().unwrap(), "{t}");
    assert_eq!(
        verdicts("applied"),
        got["sent"].as_u64().unwrap(),
        "every one of Ana's applied"
    );
    assert_eq!(verdicts("wrong_lease"), 10, "{t}");
    assert_eq!(verdicts("malformed"), 10, "{t}");
    for reason in ["wrong_lease", "malformed"] {
        assert_eq!(
            t["refused_by_reason"][reason].as_u64(),
            Some(verdicts(reason)),
            "{t}"
        );
    }
    let lease = got["grant"]["lease"].as_u64().unwrap();
    let applied: Vec<&serde_json::Value> = commands
        .iter()
        .filter(|c| c["verdict"] == "applied")
        .collect();
    assert!(applied
        .iter()
        .all(|c| c["lease"] == lease && c["source"] == "native" && c["kind"] == "target"));
    let seqs: Vec<u64> = applied.iter().map(|c| c["seq"].as_u64().unwrap()).collect();
    assert_eq!(
        seqs,
        (1..=seqs.len() as u64).collect::<Vec<_>>(),
        "applied in order"
    );
    assert!(applied.iter().all(|c| c["t_client_ns"].as_u64() > Some(0)
        && c["t_applied_ns"].as_u64() >= c["t_robot_ns"].as_u64()));
    assert!(
        t["latency"]["client_to_applied"]["n"].as_u64() >= Some(100),
        "{t}"
    );

    let csv = dir.ticks();
    let n = csv.rows.len();
    let states: Vec<u64> = (0..n).map(|k| csv.u64(k, "teleop_state")).collect();
    use rehab_common::teleop::TeleopState as S;
    for s in [S::Leased, S::Active, S::HandingBack] {
        assert!(states.contains(&(s as u64)), "never {s:?}");
    }
    assert_eq!(
        states[n - 1],
        S::Idle as u64,
        "handed back to the exercise by the end"
    );
    let nearest = csv.closest_reference(x, y);
    assert!(
        nearest < 0.001,
        "the reference came only within {nearest} m of the target"
    );
    // The stranger's target (0.5, 0.5) was never approached.
    let far = (0..n)
        .map(|k| csv.f64(k, "endpoint_r_x") + csv.f64(k, "endpoint_r_y"))
        .fold(0.0, f64::max);
    assert!(far < 0.8, "the reference moved toward a stranger's target");
    assert!(
        (0..n).all(|k| csv.u64(k, "plant_mode") != 1),
        "no protective stop"
    );
    // The summary's account: one lease, one refusal, every command passed on to be judged.
    let t = &dir.summary()["teleop"];
    assert_eq!(
        (t["leases_granted"].as_u64(), t["leases_refused"].as_u64()),
        (Some(1), Some(1)),
        "{t}"
    );
    assert_eq!(
        t["commands_forwarded"].as_u64(),
        Some(120),
        "100 targets, 10 a stranger's, 10 bare: {t}"
    );
    assert_eq!(t["hand_backs"].as_u64(), Some(1), "{t}");
    assert!(t["guided_ticks"].as_u64().unwrap_or(0) > 1500, "{t}");
    Ok(())
}

/// The operator's client killed mid-jog (SIGKILL: no end, no release; TELEOP.md A2.5): the
/// robot judges the stream by arrival on its own clock, not by Zenoh's link lease. The
/// reference comes to rest within |v|/a_max + 2 ticks of going stale, the lease expires, the
/// session pauses (the shipped `lost_action`), a resume hands back to the exercise, and nothing
/// takes a protective stop.
#[test]
fn an_operator_killed_mid_jog_leaves_the_arm_holding_and_the_lost_lease_pauses_the_session() {
    with_retries("killed_operator", killed_operator);
}

fn killed_operator(attempt: &str) -> Result<(), String> {
    use std::io::BufRead;
    let (clinic, loc) = clinic_peer();
    let robot = robot_id(&format!("tk{attempt}"));
    let prefix = Prefix::new(&format!("ztk{attempt}"));
    let dir = OutDir::new(&format!("ztk{attempt}"));
    let launched = spawn(launch_cmd(
        &session("case1"),
        &prefix,
        &dir,
        &telemetry_args("10", &robot, &loc),
    ));
    let mut client = PythonClient::start(
        "teleop_native.py",
        &["--jog-until-killed", &robot, &loc, "20"],
    );
    let mut line = String::new();
    client
        .out
        .read_line(&mut line)
        .expect("the client's second line");
    assert_eq!(line.trim(), "jogging", "the client did not take the lease");
    std::thread::sleep(Duration::from_millis(800));
    if let Some(c) = client.child.0.as_mut() {
        let _ = c.kill();
    }
    // The lease (1 s) lapses and pauses the session; a resume hands back; the rest runs out.
    let paused = Instant::now();
    let mut resumed = serde_json::Value::Null;
    while paused.elapsed() < Duration::from_secs(5) {
        std::thread::sleep(Duration::from_millis(200));
        resumed = command(&clinic, &robot, r#"{"command":"resume"}"#);
        if resumed["accepted"] == true {
            break;
        }
    }
    let o = wait_output(launched, Duration::from_secs(60));
    stopped_by_a_freeze(&dir)?;
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(
        resumed["accepted"], true,
        "the lost lease paused the session: {resumed}"
    );

    let csv = dir.ticks();
    let n = csv.rows.len();
    let state = |k: usize| csv.u64(k, "teleop_state");
    use rehab_common::teleop::TeleopState as S;
    let holding = (0..n)
        .find(|&k| state(k) == S::Holding as u64)
        .expect("the stream went stale");
    assert_eq!(
        state(holding - 1),
        S::Active as u64,
        "stale from a moving stream"
    );
    let p = |k: usize| (csv.f64(k, "endpoint_r_x"), csv.f64(k, "endpoint_r_y"));
    let speed = |k: usize| {
        let ((x1, y1), (x0, y0)) = (p(k), p(k - 1));
        ((x1 - x0).powi(2) + (y1 - y0).powi(2)).sqrt() / 0.001
    };
    assert!(
        speed(holding - 1) > 0.04,
        "jogging at {} m/s when it went stale",
        speed(holding - 1)
    );
    let rest = (holding..n)
        .find(|&k| speed(k) == 0.0)
        .expect("the reference came to rest");
    assert!(
        rest - holding <= 50 + 2,
        "at rest {} ticks after going stale (bound 52)",
        rest - holding
    );
    for s in [S::Lost, S::HandingBack] {
        assert!((0..n).any(|k| state(k) == s as u64), "never {s:?}");
    }
    assert_eq!(state(n - 1), S::Idle as u64, "handed back by the end");
    assert!(
        (0..n).all(|k| csv.u64(k, "plant_mode") != 1),
        "no protective stop"
    );
    let summary = dir.summary();
    let t = &summary["teleop"];
    assert_eq!(t["leases_expired"].as_u64(), Some(1), "{t}");
    let pauses: Vec<&serde_json::Value> = summary["transitions"]
        .as_array()
        .expect("transitions")
        .iter()
        .filter(|tr| tr["to"] == "paused")
        .collect();
    assert_eq!(pauses.len(), 1, "{pauses:?}");
    assert_eq!(
        pauses[0]["reason"]["reason"], "remote_guidance_lost",
        "the pause is named for the lost lease: {pauses:?}"
    );
    Ok(())
}

/// Remote guidance through the impairment proxy (`rehab-impair`, user space: this kernel has no
/// netem) between a Python operator streaming a moving target at 50 Hz and the robot, one-way
/// delay each way and loss per chunk (on TCP a lost segment arrives a retransmission timeout
/// late and holds what follows). Each cell: no protective stop, target-mode tracking within
/// its bound (RMS of the reference against the latest applied target, once it first came
/// within 2 mm),
/// and at a steady 200 ms with no loss no false halt (the stream never went stale). The full
/// 0/50/200 ms × 0/1/5/10 % matrix runs in process, seeded (`common/tests/teleop.rs`).
#[test]
fn guidance_through_the_impairment_proxy_tracks_with_no_false_halt_and_no_protective_stop() {
    with_retries("impaired_guidance", impaired_guidance);
}

/// One cell: (one-way delay ms, loss per chunk, RMS bound mm).
fn impaired_cell(attempt: &str, (delay_ms, loss, bound_mm): (f64, f64, f64)) -> Result<(), String> {
    use std::io::BufRead;
    let tag = format!("ti{attempt}{}{}", delay_ms as u64, (loss * 100.0) as u64);
    let robot = robot_id(&tag);
    let client_port = free_port();
    let client = PythonClient::start(
        "teleop_native.py",
        &[
            "--track",
            &robot,
            &format!("tcp/127.0.0.1:{client_port}"),
            "30",
        ],
    );
    let dir = OutDir::new(&format!("z{tag}"));
    std::fs::create_dir_all(&dir.0).unwrap();
    let stats_path = dir.0.join("proxy.json");
    let jitter = if delay_ms > 0.0 { "5" } else { "0" };
    let mut proxy = std::process::Command::new(release_bin("rehab-impair"));
    proxy
        .args([
            "--listen",
            "127.0.0.1:0",
            "--upstream",
            &format!("127.0.0.1:{client_port}"),
        ])
        .args(["--delay-ms", &delay_ms.to_string(), "--jitter-ms", jitter])
        .args(["--loss", &loss.to_string(), "--seed", "3", "--stats"])
        .arg(&stats_path)
        .stdout(std::process::Stdio::piped());
    let mut proxy = KillOnDrop(Some(spawn(proxy)));
    let mut line = String::new();
    std::io::BufReader::new(proxy.0.as_mut().unwrap().stdout.take().unwrap())
        .read_line(&mut line)
        .expect("the proxy's address");
    let addr = line
        .trim()
        .strip_prefix("listening on ")
        .expect("listening on ADDR")
        .to_string();
    let prefix = Prefix::new(&format!("z{tag}"));
    let o = run(launch_cmd(
        &session("case1"),
        &prefix,
        &dir,
        &telemetry_args("10", &robot, &format!("tcp/{addr}")),
    ));
    stopped_by_a_freeze(&dir)?;
    assert!(o.status.success(), "{}", stderr(&o));
    let got = client.answer();
    assert_eq!(got["release"]["accepted"], true, "{got}");
    kill(proxy.0.as_ref().unwrap().id() as i32, libc::SIGTERM);
    let _ = wait_output(proxy.take(), Duration::from_secs(10));
    let stats: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&stats_path).unwrap()).unwrap();
    let up = &stats["upstream"];
    assert!(up["chunks"].as_u64().unwrap() > 0, "{stats}");
    let mean_ms = up["delay_sum_us"].as_f64().unwrap() / up["chunks"].as_f64().unwrap() / 1000.0;
    assert!(
        mean_ms >= delay_ms - 5.0,
        "the proxy delayed {mean_ms} ms on average: {stats}"
    );
    if loss > 0.0 {
        assert!(
            up["lost"].as_u64().unwrap() + stats["downstream"]["lost"].as_u64().unwrap() > 0,
            "{stats}"
        );
    }

    let csv = dir.ticks();
    let commands = teleop_channel(&recording_of(&dir.summary()));
    let applied: Vec<(u64, f64, f64)> = commands
        .iter()
        .filter(|c| c["verdict"] == "applied" && c["kind"] == "target")
        .map(|c| {
            (
                c["tick"].as_u64().unwrap(),
                c["values"][0].as_f64().unwrap(),
                c["values"][1].as_f64().unwrap(),
            )
        })
        .collect();
    assert!(
        applied.len() as u64 * 10 >= got["sent"].as_u64().unwrap() * 8,
        "{} of {got} applied",
        applied.len()
    );
    let (first, last) = (applied[0].0, applied[applied.len() - 1].0);
    // The error at each tick against the latest applied target; tracked from the tick the
    // reference first came within 2 mm (it starts on the exercise, ~0.15 m away: an approach
    // at v_max).
    let mut i = 0;
    let errors: Vec<(u64, f64)> = (first..=last)
        .map(|k| {
            while i + 1 < applied.len() && applied[i + 1].0 <= k {
                i += 1;
            }
            let (_, tx, ty) = applied[i];
            let row = k as usize;
            let e = ((csv.f64(row, "endpoint_r_x") - tx).powi(2)
                + (csv.f64(row, "endpoint_r_y") - ty).powi(2))
            .sqrt();
            (k, e)
        })
        .collect();
    let acquired = errors
        .iter()
        .position(|(_, e)| *e < 0.002)
        .expect("the reference reached the target");
    let tracked = &errors[acquired..];
    assert!(
        tracked.len() >= 2000,
        "tracked for only {} ticks",
        tracked.len()
    );
    let (sum, n) = (
        tracked.iter().map(|(_, e)| e * e).sum::<f64>(),
        tracked.len(),
    );
    let rms_mm = 1000.0 * (sum / n as f64).sqrt();
    eprintln!(
        "impaired guidance {delay_ms} ms, {} % loss: tracking RMS {rms_mm:.2} mm",
        loss * 100.0
    );
    assert!(
        rms_mm <= bound_mm,
        "{delay_ms} ms, {loss} loss: tracking RMS {rms_mm:.2} mm (bound {bound_mm})"
    );
    assert!(
        (0..csv.rows.len()).all(|k| csv.u64(k, "plant_mode") != 1),
        "no protective stop"
    );
    if loss == 0.0 {
        use rehab_common::teleop::TeleopState as S;
        let held = (first as usize..=last as usize)
            .filter(|&k| csv.u64(k, "teleop_state") == S::Holding as u64)
            .count();
        assert_eq!(
            held, 0,
            "{delay_ms} ms steady: a false halt of {held} ticks"
        );
    }
    Ok(())
}

fn impaired_guidance(attempt: &str) -> Result<(), String> {
    for cell in [(200.0, 0.0, 2.0), (50.0, 0.05, 4.0), (200.0, 0.10, 4.0)] {
        impaired_cell(attempt, cell)?;
    }
    Ok(())
}
