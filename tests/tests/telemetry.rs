//! Session publishing over real Zenoh sessions on loopback (random ports, per-test robot ids).

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use rehab_common::telemetry::{Frame, GapDetector};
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

#[test]
fn a_subscriber_started_before_the_session_gets_every_frame_and_the_summary() {
    let (clinic, loc) = clinic_peer();
    let robot = robot_id("a");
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
    let prefix = Prefix::new("za");
    let out = OutDir::new("za");
    let o = run(launch_cmd(
        &session("case1"),
        &prefix,
        &out,
        &[
            "--seconds",
            "5",
            "--robot-id",
            &robot,
            "--zenoh-connect",
            &loc,
        ],
    ));
    assert!(o.status.success(), "{}", stderr(&o));

    let mut raw = Vec::new();
    let deadline = Instant::now() + Duration::from_secs(3);
    while Instant::now() < deadline {
        match frames.recv_timeout(Duration::from_millis(100)) {
            Ok(Some(s)) => {
                assert_eq!(
                    s.encoding().to_string(),
                    "application/postcard;1",
                    "schema version in the encoding"
                );
                raw.push(s.payload().to_bytes().to_vec());
            }
            _ if raw.len() >= 250 => break,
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
    assert_eq!(raw.len(), 250, "5000 ticks in frames of 20");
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
    let own = out.summary();
    assert_eq!(
        published["metrics"], own["metrics"],
        "the published summary must equal the supervisor's own"
    );
    assert_eq!(published["session_id"], own["session_id"]);
    assert_eq!(own["telemetry"]["dropped_items"], 0);
    assert_eq!(own["telemetry"]["frames_published"], 250);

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
}

#[test]
fn a_subscriber_that_joins_mid_session_receives_the_history() {
    let (clinic, loc) = clinic_peer();
    let robot = robot_id("b");
    let prefix = Prefix::new("zb");
    let out = OutDir::new("zb");
    let child = spawn(launch_cmd(
        &session("case1"),
        &prefix,
        &out,
        &[
            "--seconds",
            "5",
            "--robot-id",
            &robot,
            "--zenoh-connect",
            &loc,
        ],
    ));
    std::thread::sleep(Duration::from_millis(2500));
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
    let o = wait_output(child, Duration::from_secs(20));
    assert!(o.status.success(), "{}", stderr(&o));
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
    assert_eq!(
        seqs,
        (0..250).collect::<Vec<u64>>(),
        "history and live frames together leave no gap"
    );
    clinic.close().wait().unwrap();
}

#[test]
fn a_robot_appears_and_disappears_within_100_ms_of_a_sigkill() {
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
        &[
            "--seconds",
            "20",
            "--robot-id",
            &robot,
            "--zenoh-connect",
            &loc,
        ],
    ));
    let appeared = alive
        .recv_timeout(Duration::from_secs(10))
        .ok()
        .flatten()
        .expect("the robot never appeared");
    assert_eq!(appeared.kind(), SampleKind::Put);
    assert_eq!(appeared.key_expr().as_str(), format!("rehab/{robot}/alive"));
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
