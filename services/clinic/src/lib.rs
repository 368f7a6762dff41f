//! The clinic side (ARCHITECTURE.md, "Zenoh: the session seen from the clinic"): it follows
//! robots over Zenoh and never touches the robot PC's shared memory.
//!
//! - [`state`]: what the service knows and holds ([`state::Clinic`]), apart from the routes;
//! - [`dashboard`]: `rehab clinic serve`, the clinic service with the browser dashboard (axum,
//!   assets embedded) and the command forwarding;
//! - [`foxglove`]: the live view for Foxglove, Lichtblick and PlotJuggler over the Foxglove
//!   WebSocket protocol, on the recording's channels and schemas;
//! - [`watch`]: `rehab clinic watch`, the same sessions in a terminal;
//! - [`users`], [`config`], [`auth`], [`accounts`], [`guard`]: the accounts and roles, the
//!   service's settings, the logins, the logins in force and the checks every request passes;
//! - [`store`], [`history`]: the sessions and the audit trail in SQLite, and their API;
//! - [`http`]: the listener, with its connection cap and header-read timeout.

// Others build on this crate: every public item says what it is.
#![deny(missing_docs)]

pub mod accounts;
pub mod auth;
pub mod config;
pub mod dashboard;
pub mod foxglove;
pub mod guard;
pub mod history;
pub mod http;
pub mod live;
pub mod state;
pub mod store;
pub mod tls;
pub mod users;
pub mod view;
pub mod watch;

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

/// Set by SIGINT/SIGTERM; the clinic's loops poll it.
#[derive(Clone)]
pub struct Termination(Arc<AtomicBool>);

impl Termination {
    /// Installs the flag for SIGINT and SIGTERM.
    pub fn install() -> anyhow::Result<Termination> {
        let flag = Arc::new(AtomicBool::new(false));
        for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
            signal_hook::flag::register(sig, flag.clone())?;
        }
        Ok(Termination(flag))
    }
    /// Whether a signal came.
    pub fn requested(&self) -> bool {
        self.0.load(Ordering::Relaxed)
    }
}
