//! `rehab bench teleop` (TELEOP.md T11): remote guidance's latency on loopback, operator →
//! applied tick, for the native key — the operator's CLOCK_MONOTONIC in the attachment to the
//! controller's verdict, as the session's summary times it (p50/p99/p99.9/max), with the
//! commands lost and out of order — against the floor measured in the same run: a bare Zenoh
//! put → subscriber between two sessions on the same loopback. Then the loop's own timing
//! (missed ticks, sensor-to-command p99) with the 50 Hz operator against a run with none.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::anyhow;
use rehab_common::config::LoopMode;
use rehab_supervisor::verdicts::HopLatency;
use rehab_supervisor::{self as supervisor, LaunchOptions, LaunchReport};
use rehab_telemetry::teleop::{json, TeleopAttachment, TeleopType};
use zenoh::Wait;

use crate::cli::TeleopBenchArgs;

/// A peer listening on a free loopback port: the session and its locator.
fn listening_peer() -> anyhow::Result<(zenoh::Session, String)> {
    let mut c = zenoh::Config::default();
    for (k, v) in [
        ("mode", r#""peer""#),
        ("scouting/multicast/enabled", "false"),
        ("listen/endpoints", r#"["tcp/127.0.0.1:0"]"#),
    ] {
        c.insert_json5(k, v).map_err(|e| anyhow!("{k}: {e}"))?;
    }
    let s = zenoh::open(c).wait().map_err(|e| anyhow!("{e}"))?;
    let locator = s
        .info()
        .locators()
        .wait()
        .first()
        .map(|l| l.to_string())
        .ok_or_else(|| anyhow!("no locator"))?;
    Ok((s, locator))
}

fn connecting_peer(to: &str) -> anyhow::Result<zenoh::Session> {
    let mut c = zenoh::Config::default();
    c.insert_json5("mode", r#""peer""#)
        .map_err(|e| anyhow!("{e}"))?;
    c.insert_json5("scouting/multicast/enabled", "false")
        .map_err(|e| anyhow!("{e}"))?;
    c.insert_json5("connect/endpoints", &serde_json::json!([to]).to_string())
        .map_err(|e| anyhow!("{e}"))?;
    zenoh::open(c).wait().map_err(|e| anyhow!("{e}"))
}

/// The floor: `n` puts at `rate_hz` from one peer to a subscriber on another, one way, ns.
fn bare_zenoh(n: usize, rate_hz: f64) -> anyhow::Result<HopLatency> {
    let (a, locator) = listening_peer()?;
    let b = connecting_peer(&locator)?;
    let seen = Arc::new(Mutex::new(Vec::with_capacity(n)));
    let s = seen.clone();
    let _sub = b
        .declare_subscriber("bench/teleop/bare")
        .callback(move |sample| {
            let now = rehab_telemetry::now_ns();
            let bytes = sample.payload().to_bytes();
            if let (Ok(mut v), Ok(sent)) = (s.lock(), <[u8; 8]>::try_from(&bytes[..])) {
                v.push(now.saturating_sub(u64::from_le_bytes(sent)));
            }
        })
        .wait()
        .map_err(|e| anyhow!("{e}"))?;
    std::thread::sleep(Duration::from_millis(500));
    let publisher = a
        .declare_publisher("bench/teleop/bare")
        .express(true)
        .wait()
        .map_err(|e| anyhow!("{e}"))?;
    for _ in 0..n {
        publisher
            .put(rehab_telemetry::now_ns().to_le_bytes().to_vec())
            .wait()
            .map_err(|e| anyhow!("{e}"))?;
        std::thread::sleep(Duration::from_secs_f64(1.0 / rate_hz));
    }
    std::thread::sleep(Duration::from_millis(200));
    let v = seen.lock().map_err(|_| anyhow!("poisoned"))?.clone();
    Ok(supervisor::verdicts::latency_of(v))
}

/// The operator: takes the lease as soon as the session runs, then streams targets on the
/// native key at `rate_hz` for `stream_s` (ending before the session does, so that every
/// command sent is due an answer) or until told to stop; the commands it sent.
fn operate(
    session: zenoh::Session,
    robot: String,
    (rate_hz, stream_s): (f64, f64),
    stop: Arc<AtomicBool>,
    sent: Arc<AtomicU64>,
) {
    let cmd = format!("rehab/{robot}/cmd");
    let acquire = r#"{"command":"teleop_acquire","operator":"bench","role":"therapist"}"#;
    let lease = loop {
        if stop.load(Ordering::Relaxed) {
            return;
        }
        let answer = session
            .get(&cmd)
            .payload(acquire)
            .timeout(Duration::from_secs(1))
            .wait()
            .ok()
            .and_then(|r| r.recv().ok());
        let lease = answer
            .and_then(|r| r.result().ok().map(|s| s.payload().to_bytes().to_vec()))
            .and_then(|b| serde_json::from_slice::<serde_json::Value>(&b).ok())
            .and_then(|v| v["lease"].as_u64());
        if let Some(l) = lease {
            break l;
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    let Ok(publisher) = session
        .declare_publisher(format!("rehab/{robot}/teleop/cmd"))
        .encoding(
            zenoh::bytes::Encoding::APPLICATION_CDR.with_schema("geometry_msgs/msg/PointStamped"),
        )
        .express(true)
        .wait()
    else {
        return;
    };
    let start = Instant::now();
    let mut seq = 0;
    while !stop.load(Ordering::Relaxed) && start.elapsed().as_secs_f64() < stream_s {
        let t = start.elapsed().as_secs_f64();
        let (x, y) = (
            0.20 + 0.015 * (t * 1.57).cos(),
            0.27 + 0.015 * (t * 1.57).sin(),
        );
        let point = serde_json::json!({"header": {"frame_id": format!("{robot}/base_link")}, "point": {"x": x, "y": y}});
        let Ok(cdr) = json::to_cdr(TeleopType::PointStamped, &point) else {
            return;
        };
        seq += 1;
        let a = TeleopAttachment {
            lease,
            seq,
            t_client_mono_ns: rehab_telemetry::now_ns(),
            t_client_wall_ns: 0,
            relayed: None,
        };
        if publisher.put(cdr).attachment(a.to_bytes()).wait().is_ok() {
            sent.fetch_add(1, Ordering::Relaxed);
        }
        std::thread::sleep(Duration::from_secs_f64(1.0 / rate_hz));
    }
}

fn launch(
    a: &TeleopBenchArgs,
    tag: &str,
    robot: &str,
    connect: Vec<String>,
) -> anyhow::Result<LaunchReport> {
    supervisor::launch(&LaunchOptions {
        session: a.session.clone(),
        prefix: Some(format!("rehab_opbench_{}_{tag}_", std::process::id())),
        mode: Some(LoopMode::Realtime),
        out: Some(std::path::PathBuf::from(format!("out/bench-teleop-{tag}"))),
        duration_s: Some(a.seconds),
        robot_id: Some(robot.to_string()),
        zenoh_connect: connect,
        zenoh_listen: vec!["tcp/127.0.0.1:0".into()],
        ..Default::default()
    })
}

/// The guided run: the session with the operator streaming; the report and the commands sent.
fn guided(a: &TeleopBenchArgs, robot: &str) -> anyhow::Result<(LaunchReport, u64)> {
    let (session, locator) = listening_peer()?;
    let (stop, sent) = (
        Arc::new(AtomicBool::new(false)),
        Arc::new(AtomicU64::new(0)),
    );
    let operator = {
        let (s, r, st, se, rate) = (
            session.clone(),
            robot.to_string(),
            stop.clone(),
            sent.clone(),
            (a.rate_hz, a.seconds - 1.5),
        );
        std::thread::spawn(move || operate(s, r, rate, st, se))
    };
    let report = launch(a, "guided", robot, vec![locator]);
    stop.store(true, Ordering::Relaxed);
    let _ = operator.join();
    let _ = session.close().wait();
    Ok((report?, sent.load(Ordering::Relaxed)))
}

fn ms(h: &HopLatency) -> String {
    format!(
        "{:>8.3} {:>8.3} {:>8.3} {:>8.3}",
        h.p50_ms, h.p99_ms, h.p999_ms, h.max_ms
    )
}

/// `rehab bench teleop`.
pub fn run(a: &TeleopBenchArgs) -> anyhow::Result<()> {
    if !((2.0..=600.0).contains(&a.seconds) && (1.0..=500.0).contains(&a.rate_hz)) {
        anyhow::bail!("--seconds must be 2 to 600 and --rate-hz 1 to 500");
    }
    let robot = format!("opbench{}", std::process::id());
    println!(
        "rehab bench teleop: a {} Hz operator on the native key for {} s, on loopback",
        a.rate_hz, a.seconds
    );
    let floor = bare_zenoh((a.rate_hz * a.seconds) as usize, a.rate_hz)?;
    let unguided = launch(a, "unguided", &robot, Vec::new())?;
    let (guided, sent) = guided(a, &robot)?;
    let v = &guided.teleop.verdicts;
    let path = v
        .latency
        .get("client_to_applied")
        .copied()
        .unwrap_or_default();
    let applied = v.applied;
    let out_of_order = v.refused_by_reason.get("old_seq").copied().unwrap_or(0);
    println!("\n  path                               p50 ms   p99 ms p99.9 ms   max ms        n");
    println!(
        "  bare Zenoh put → subscriber      {} {:>8}",
        ms(&floor),
        floor.n
    );
    println!(
        "  native: operator → applied tick  {} {:>8}",
        ms(&path),
        path.n
    );
    println!(
        "  commands sent {sent}, applied {applied}, lost {}, out of order {out_of_order}",
        sent.saturating_sub(applied + out_of_order)
    );
    let (u, g) = (&unguided.timing, &guided.timing);
    println!("\n  the loop                   missed ticks   sensor→command p99 µs");
    println!(
        "  no operator                {:>12}   {:>10.1}",
        u.missed_ticks, u.latency.p99_us
    );
    println!(
        "  {:>3} Hz operator            {:>12}   {:>10.1}",
        a.rate_hz, g.missed_ticks, g.latency.p99_us
    );
    println!(
        "\n  target: p99 ≤ 3 ms (native) — {:.3} ms, {:.1}× the floor's p99; the loop's p99 within 1.1× — {:.2}×",
        path.p99_ms,
        path.p99_ms / floor.p99_ms.max(1e-9),
        g.latency.p99_us / u.latency.p99_us.max(1e-9)
    );
    if guided.outcome != supervisor::Outcome::Finished
        || unguided.outcome != supervisor::Outcome::Finished
    {
        anyhow::bail!(
            "a run did not finish: unguided {:?}, guided {:?}",
            unguided.outcome,
            guided.outcome
        );
    }
    Ok(())
}
