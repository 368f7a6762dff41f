//! `rehab clinic watch`: follows sessions in a terminal, as a Zenoh client of the robot (or of
//! the clinic's router): robots online (liveliness), frames with gap detection, events,
//! running metrics and the final summary.

use std::collections::HashMap;
use std::time::{Duration, Instant};

use anyhow::anyhow;
use rehab_telemetry::wire::{Frame, GapDetector};

use crate::Termination;
use zenoh::handlers::RingChannel;
use zenoh::sample::SampleKind;
use zenoh::Wait;

/// The clinic side's Zenoh configuration: the file's (plus endpoints), or by default a peer
/// that connects to `connect` (tcp/127.0.0.1:7447, the robot's embedded default) with
/// scouting off. A peer keeps retrying: the dashboard may start before the robot's session,
/// and follows the next one after it ends.
pub fn zenoh_config(
    file: Option<&std::path::Path>,
    connect: &[String],
    listen: &[String],
) -> anyhow::Result<zenoh::Config> {
    if file.is_some() {
        return rehab_telemetry::zenoh_config(file, connect, listen);
    }
    let default = ["tcp/127.0.0.1:7447".to_string()];
    let connect = if connect.is_empty() {
        &default[..]
    } else {
        connect
    };
    let mut config = rehab_telemetry::zenoh_config(None, connect, listen)?;
    config
        .insert_json5("mode", r#""peer""#)
        .map_err(|e| anyhow!("{e}"))?;
    if listen.is_empty() {
        config
            .insert_json5("listen/endpoints", r#"["tcp/127.0.0.1:0"]"#)
            .map_err(|e| anyhow!("{e}"))?;
    }
    Ok(config)
}

/// `rehab clinic watch`: follows a robot's sessions in the terminal, over Zenoh (for
/// `seconds`, or until Ctrl-C).
pub fn watch(connect: &[String], robot: &str, seconds: Option<f64>) -> anyhow::Result<()> {
    let config = zenoh_config(None, connect, &[])?;
    let session = zenoh::open(config).wait().map_err(|e| {
        anyhow!(
            "cannot reach {connect:?}: {}",
            rehab_telemetry::explain_open_error(&e)
        )
    })?;
    let alive = session
        .liveliness()
        .declare_subscriber(format!("rehab/{robot}/alive"))
        .history(true)
        .with(RingChannel::new(64))
        .wait()
        .map_err(|e| anyhow!("{e}"))?;
    let data = session
        .declare_subscriber(format!("rehab/{robot}/session/**"))
        .with(RingChannel::new(4096))
        .wait()
        .map_err(|e| anyhow!("{e}"))?;
    let termination = Termination::install()?;
    let started = Instant::now();
    let mut gaps: HashMap<String, GapDetector> = HashMap::new();
    let mut last_print = Instant::now();
    println!("watching rehab/{robot}/… via {connect:?} (Ctrl-C to stop)");
    while !termination.requested() && seconds.is_none_or(|s| started.elapsed().as_secs_f64() < s) {
        while let Ok(Some(s)) = alive.try_recv() {
            match s.kind() {
                SampleKind::Put => println!("robot online: {}", s.key_expr()),
                SampleKind::Delete => println!("robot gone:   {}", s.key_expr()),
            }
        }
        if let Ok(Some(s)) = data.recv_timeout(Duration::from_millis(100)) {
            let key = s.key_expr().as_str().to_string();
            let bytes = s.payload().to_bytes();
            if key.ends_with("/frames") {
                match Frame::decode(&bytes) {
                    Ok(f) => {
                        let g = gaps.entry(f.session_id.clone()).or_default();
                        let missing = g.observe(f.seq);
                        if missing > 0 {
                            println!(
                                "GAP: {missing} frame(s) lost before frame {} of {}",
                                f.seq, f.session_id
                            );
                        }
                        if last_print.elapsed() > Duration::from_secs(1) {
                            last_print = Instant::now();
                            if let Some(last) = f.samples.last() {
                                println!(
                                    "{} tick {:>6}: θ = ({:+.3}, {:+.3}) rad, τ = ({:+.3}, {:+.3}) N·m, τ̂_h = ({:+.3}, {:+.3}) N·m; frames {} missing {}",
                                    f.session_id, last.tick, last.theta[0], last.theta[1], last.tau[0], last.tau[1],
                                    last.tau_h_hat[0], last.tau_h_hat[1], g.received, g.missing
                                );
                            }
                        }
                    }
                    Err(e) => println!("rejected a frame on {key}: {e}"),
                }
            } else {
                let text = String::from_utf8_lossy(&bytes);
                let what = key.rsplit('/').next().unwrap_or("");
                match what {
                    "metrics" => {}
                    _ => println!("{what}: {text}"),
                }
            }
        }
    }
    for (sid, g) in &gaps {
        println!(
            "{sid}: {} frames, {} missing, {} duplicates",
            g.received, g.missing, g.duplicates
        );
    }
    session.close().wait().map_err(|e| anyhow!("{e}"))?;
    Ok(())
}
