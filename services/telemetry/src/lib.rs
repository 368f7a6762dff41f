//! The robot's Zenoh side (ARCHITECTURE.md, "Zenoh: the session seen from the clinic"):
//!
//! - [`wire`]: the key space, the frames of tick samples (CDR with a ros2msg schema), the
//!   robot's description, gap detection — what robot and clinic agree on;
//! - [`events`]: the session's events and running metrics, typed;
//! - [`link`]: the publisher that never blocks the control loop, and the clinician-command
//!   intake (queries on `rehab/<robot>/cmd`) for the supervisor or the session daemon;
//! - [`zenoh_config`] and [`explain_open_error`]: opening a session the way the product does.
//!
//! No shared memory here: the clinic depends on this crate without iceoryx2.

// Others build on this crate: every public item says what it is.
#![deny(missing_docs)]

pub mod events;
pub mod link;
pub mod ros2;
pub mod teleop;
pub mod wire;

use anyhow::anyhow;

pub use link::{LinkOptions, Outgoing, PendingCommand, TelemetryLink, TelemetryStats};

/// CLOCK_MONOTONIC in ns: the clock the supervisor's handover stamps and the clinic's arrival
/// times share on one host.
pub fn now_ns() -> u64 {
    nix::time::clock_gettime(nix::time::ClockId::CLOCK_MONOTONIC).map_or(0, |t| {
        t.tv_sec() as u64 * 1_000_000_000 + t.tv_nsec() as u64
    })
}

/// Zenoh says "Unable to connect to any of …" for a refused password as for a router that is
/// down; say which it may be.
pub fn explain_open_error(e: &zenoh::Error) -> String {
    let text = e.to_string();
    if text.contains("Unable to connect") {
        format!(
            "{text}: no router accepted the connection. Either none is listening there, or it \
             refused this session's credentials (check transport/auth/usrpwd user and password, \
             and the TLS root certificate)"
        )
    } else {
        text
    }
}

/// A Zenoh configuration from a JSON5 file, with extra connect and listen endpoints.
pub fn zenoh_config(
    file: Option<&std::path::Path>,
    connect: &[String],
    listen: &[String],
) -> anyhow::Result<zenoh::Config> {
    let mut config = match file {
        Some(f) => zenoh::Config::from_file(f)
            .map_err(|e| anyhow!("{}: invalid Zenoh configuration: {e}", f.display()))?,
        None => zenoh::Config::default(),
    };
    if file.is_none() {
        config
            .insert_json5("scouting/multicast/enabled", "false")
            .map_err(|e| anyhow!("{e}"))?;
    }
    if !connect.is_empty() {
        let v = serde_json::to_string(connect)?;
        config
            .insert_json5("connect/endpoints", &v)
            .map_err(|e| anyhow!("connect endpoints {v}: {e}"))?;
    }
    if !listen.is_empty() {
        let v = serde_json::to_string(listen)?;
        config
            .insert_json5("listen/endpoints", &v)
            .map_err(|e| anyhow!("listen endpoints {v}: {e}"))?;
    }
    Ok(config)
}
