//! `rehab-gamepad --robot ID --connect ENDPOINT [--operator NAME] [--deadzone F]
//! [--full-scale-m-per-s F]`: the crate doc says what it does.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use anyhow::{anyhow, Context};
use clap::Parser;
use rehab_gamepad::{attachment, input_of, twist_cdr, PadCommand, PadConfig, PadMapper};
use zenoh::Wait;

#[derive(Parser)]
#[command(
    about = "A gamepad as the robot's remote operator: hold the left bumper and steer with the left stick"
)]
struct Args {
    /// The robot's id.
    #[arg(long)]
    robot: String,
    /// The Zenoh endpoint to connect to (the robot's or the clinic's router).
    #[arg(long)]
    connect: String,
    /// The operator's name on the lease.
    #[arg(long, default_value = "gamepad")]
    operator: String,
    /// The stick's rest deadzone, 0–0.9.
    #[arg(long, default_value_t = PadConfig::default().deadzone)]
    deadzone: f64,
    /// The hand's speed at full deflection, m/s.
    #[arg(long, default_value_t = PadConfig::default().full_scale_m_per_s)]
    full_scale_m_per_s: f64,
}

fn mono_ns() -> u64 {
    nix::time::clock_gettime(nix::time::ClockId::CLOCK_MONOTONIC).map_or(0, |t| {
        t.tv_sec() as u64 * 1_000_000_000 + t.tv_nsec() as u64
    })
}

fn wall_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64)
}

/// A command query on `rehab/<robot>/cmd`: the robot's JSON answer.
fn query(
    session: &zenoh::Session,
    robot: &str,
    body: serde_json::Value,
) -> anyhow::Result<serde_json::Value> {
    let replies = session
        .get(format!("rehab/{robot}/cmd"))
        .payload(body.to_string())
        .timeout(Duration::from_secs(3))
        .wait()
        .map_err(|e| anyhow!("query: {e}"))?;
    let reply = replies
        .recv()
        .map_err(|_| anyhow!("no answer from robot `{robot}`"))?;
    let bytes = match reply.result() {
        Ok(s) => s.payload().to_bytes().to_vec(),
        Err(e) => e.payload().to_bytes().to_vec(),
    };
    serde_json::from_slice(&bytes).context("the robot's answer is not JSON")
}

fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .init();
    let args = Args::parse();
    let config = PadConfig {
        deadzone: args.deadzone,
        full_scale_m_per_s: args.full_scale_m_per_s,
    };
    config.validate().map_err(|e| anyhow!(e))?;
    let mut pad = gilrs::Gilrs::new().map_err(|e| anyhow!("no gamepad support here: {e}"))?;
    let mut zc = zenoh::Config::default();
    zc.insert_json5(
        "connect/endpoints",
        &serde_json::json!([args.connect]).to_string(),
    )
    .map_err(|e| anyhow!("--connect {}: {e}", args.connect))?;
    let session = zenoh::open(zc).wait().map_err(|e| anyhow!("zenoh: {e}"))?;
    let grant = query(
        &session,
        &args.robot,
        serde_json::json!({
        "command": "teleop_acquire", "operator": args.operator, "role": "therapist"}),
    )?;
    let lease = grant["lease"]
        .as_u64()
        .ok_or_else(|| anyhow!("the lease was refused: {grant}"))?;
    tracing::info!(
        "lease {lease} on {}: hold the left bumper and steer with the left stick",
        args.robot
    );
    let publisher = session
        .declare_publisher(format!("rehab/{}/teleop/cmd", args.robot))
        .encoding(zenoh::bytes::Encoding::APPLICATION_CDR.with_schema("geometry_msgs/msg/Twist"))
        .congestion_control(zenoh::qos::CongestionControl::Drop)
        .wait()
        .map_err(|e| anyhow!("publisher: {e}"))?;
    let stop = Arc::new(AtomicBool::new(false));
    signal_hook::flag::register(signal_hook::consts::SIGINT, stop.clone())?;
    signal_hook::flag::register(signal_hook::consts::SIGTERM, stop.clone())?;
    let mut mapper = PadMapper::new(config);
    let (mut seq, mut renewed) = (0u64, Instant::now());
    while !stop.load(Ordering::Relaxed) {
        while let Some(ev) = pad.next_event() {
            if let Some(i) = input_of(&ev.event) {
                mapper.input(i);
            }
        }
        if let Some(PadCommand::Twist(v)) = mapper.tick() {
            seq += 1;
            let a = attachment(lease, seq, mono_ns(), wall_ns());
            if let Err(e) = publisher.put(twist_cdr(v)).attachment(&a[..]).wait() {
                tracing::warn!("a command not sent: {e}");
            }
            renewed = Instant::now();
        } else if renewed.elapsed() > Duration::from_millis(400) {
            // The deadman is up: the lease is kept by renewals, not commands.
            query(
                &session,
                &args.robot,
                serde_json::json!({"command": "teleop_renew", "lease": lease}),
            )?;
            renewed = Instant::now();
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    query(
        &session,
        &args.robot,
        serde_json::json!({"command": "teleop_release", "lease": lease}),
    )?;
    tracing::info!("lease {lease} released");
    Ok(())
}
