//! The accounts side of the service: its config, the logins in force, the login limiter, the
//! password checks' pool and the refused logins waiting to be audited ([`Accounts`]). The
//! checks every request passes are [`crate::guard`].

use std::sync::Arc;
use std::time::Instant;

use tracing::warn;

use axum::http::{header, HeaderMap};

use crate::auth::{self, LoginLimiter, Logins, PasswordChecks, RefusedLogins, COOKIE};
use crate::config::ClinicConfig;
use crate::users::User;

/// The accounts side of the service: its config, the logins in force and the limiter.
pub struct Accounts {
    /// The service's config (its users among it).
    pub config: ClinicConfig,
    /// The logins in force, in memory.
    pub logins: std::sync::Mutex<Logins>,
    /// The login limiter, in memory.
    pub limiter: std::sync::Mutex<LoginLimiter>,
    /// Cookies carry `Secure` (the service speaks HTTPS).
    pub secure_cookies: bool,
    /// One-time tickets for the Foxglove live view: token → (user, issued).
    pub tickets: std::sync::Mutex<std::collections::HashMap<String, (String, Instant)>>,
    /// The argon2 checks of logins: a fixed pool, a bounded queue.
    pub passwords: PasswordChecks,
    /// Rate-limited logins not yet written to the audit.
    pub refused: std::sync::Mutex<RefusedLogins>,
    /// The history's database: the logins and the login limit live there, shared by every
    /// service of it and kept across restarts. The in-memory tables above answer while it is
    /// away (and are all there is without it).
    store: Option<Arc<std::sync::Mutex<crate::store::Store>>>,
}

/// An attempt the limiter let through, counted where it was decided.
#[derive(Debug)]
pub enum Attempt {
    /// Counted in memory (the database away, or none).
    Memory(auth::Attempt),
    /// The attempt's rows in the database.
    Database(Vec<i64>),
}

/// The hash a login token is stored under (the token itself never leaves the cookie).
fn token_hash(token: &str) -> String {
    use sha2::Digest;
    sha2::Sha256::digest(token.as_bytes())
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

fn ms(d: std::time::Duration) -> i64 {
    d.as_millis().min(i64::MAX as u128) as i64
}

/// A Foxglove ticket is good once, for this long.
pub(crate) const TICKET_LIFE: std::time::Duration = std::time::Duration::from_secs(60);
/// Open tickets at most, for the whole service.
pub const MAX_TICKETS: usize = 10_000;
/// Open tickets at most for one user.
pub const MAX_TICKETS_PER_USER: usize = 8;
/// Password checks running at once (each holds argon2id's 19 MiB while it runs).
pub const PASSWORD_CHECK_THREADS: usize = 2;
/// Password checks waiting, at most.
pub const PASSWORD_CHECK_QUEUE: usize = 16;

impl Accounts {
    /// The accounts of this config: the password checks' pool started, no login yet.
    pub fn new(config: ClinicConfig, secure_cookies: bool) -> std::io::Result<Accounts> {
        let passwords = PasswordChecks::start(
            config.users.clone(),
            PASSWORD_CHECK_THREADS,
            PASSWORD_CHECK_QUEUE,
        )?;
        Ok(Accounts {
            passwords,
            refused: std::sync::Mutex::new(RefusedLogins::default()),
            logins: std::sync::Mutex::new(Logins::new(
                std::time::Duration::from_secs_f64(config.login_idle_timeout_s),
                std::time::Duration::from_secs_f64(config.login_max_age_s),
            )),
            limiter: std::sync::Mutex::new(LoginLimiter::new(config.login_failures_per_minute)),
            config,
            secure_cookies,
            tickets: std::sync::Mutex::new(std::collections::HashMap::new()),
            store: None,
        })
    }

    /// Keeps the logins and the login limit in the history's database.
    pub fn with_store(mut self, store: Arc<std::sync::Mutex<crate::store::Store>>) -> Accounts {
        self.store = Some(store);
        self
    }

    fn limits_ms(&self) -> (i64, i64) {
        (
            ms(std::time::Duration::from_secs_f64(
                self.config.login_idle_timeout_s,
            )),
            ms(std::time::Duration::from_secs_f64(
                self.config.login_max_age_s,
            )),
        )
    }

    /// A new login for `name`: its token (in memory, and in the database when there is one).
    pub fn open_login(&self, name: &str) -> Option<String> {
        let token = self.logins.lock().ok()?.open(name, Instant::now());
        if let Some(Ok(mut s)) = self.store.as_ref().map(|s| s.lock()) {
            if let Err(e) = s.open_login(&token_hash(&token), name, self.limits_ms().1) {
                warn!("the login of {name} is kept by this service only: the database: {e}");
            }
        }
        Some(token)
    }

    /// The user of a login token in force. The database decides when it answers (a logout
    /// on another service counts); while it is away, this service's memory does.
    fn login_user(&self, token: &str) -> Option<String> {
        let now = Instant::now();
        if let Some(Ok(mut s)) = self.store.as_ref().map(|s| s.lock()) {
            let (idle, max_age) = self.limits_ms();
            match s.login_user(&token_hash(token), idle, max_age) {
                Ok(Some((name, made_ms))) => {
                    let age = std::time::Duration::from_millis(
                        (crate::store::now_ms() - made_ms).max(0) as u64,
                    );
                    if let Ok(mut l) = self.logins.lock() {
                        l.remember(token, &name, age, now);
                    }
                    return Some(name);
                }
                Ok(None) => {
                    if let Ok(mut l) = self.logins.lock() {
                        l.close(token);
                    }
                    return None;
                }
                // The store said the history is unavailable (once): memory answers meanwhile.
                Err(_) => {}
            }
        }
        self.logins.lock().ok()?.user(token, now)
    }

    /// Logout: the login ends here and in the database (for every service).
    pub fn close_login(&self, token: &str) {
        if let Ok(mut l) = self.logins.lock() {
            l.close(token);
        }
        if let Some(Ok(mut s)) = self.store.as_ref().map(|s| s.lock()) {
            if let Err(e) = s.close_login(&token_hash(token)) {
                warn!("a logout reached this service only: the database: {e}");
            }
        }
    }

    /// A login attempt, decided before its password is checked: counted in the database when
    /// it answers (every service's attempts together), else in memory; how long to wait when
    /// the address or the name used up its attempts.
    pub fn begin_attempt(
        &self,
        remote: std::net::IpAddr,
        name: &str,
    ) -> Result<Attempt, std::time::Duration> {
        let mut limiter = self
            .limiter
            .lock()
            .map_err(|_| std::time::Duration::from_secs(1))?;
        if let Some(Ok(mut s)) = self.store.as_ref().map(|s| s.lock()) {
            match s.begin_attempt(&limiter.keys(remote, name), ms(auth::WINDOW)) {
                Ok(Ok(ids)) => return Ok(Attempt::Database(ids)),
                Ok(Err(wait_ms)) => return Err(std::time::Duration::from_millis(wait_ms as u64)),
                Err(e) => warn!("the login limit counted in memory: the database: {e}"),
            }
        }
        limiter
            .begin(remote, name, Instant::now())
            .map(Attempt::Memory)
    }

    /// The attempt's password was right: it no longer counts.
    pub fn attempt_succeeded(&self, attempt: Attempt) {
        match attempt {
            Attempt::Memory(a) => {
                if let Ok(mut l) = self.limiter.lock() {
                    l.succeeded(a);
                }
            }
            Attempt::Database(ids) => {
                if let Some(Ok(mut s)) = self.store.as_ref().map(|s| s.lock()) {
                    if let Err(e) = s.attempt_succeeded(&ids) {
                        warn!("a successful login still counts against its limit: {e}");
                    }
                }
            }
        }
    }

    /// The address a request came from: the peer's, or — when the peer is one of the
    /// configured `trusted_proxies` — the nearest address in `X-Forwarded-For` that is not a
    /// trusted proxy. A forwarded address from anyone else is ignored.
    pub fn client_address(&self, peer: std::net::IpAddr, headers: &HeaderMap) -> std::net::IpAddr {
        let trusted = |ip: &std::net::IpAddr| self.config.trusted_proxies.contains(ip);
        if !trusted(&peer) {
            return peer;
        }
        let forwarded: Vec<std::net::IpAddr> = headers
            .get_all("x-forwarded-for")
            .iter()
            .filter_map(|v| v.to_str().ok())
            .flat_map(|v| v.split(','))
            .map(|a| a.trim().parse::<std::net::IpAddr>())
            .collect::<Result<_, _>>()
            .unwrap_or_default();
        forwarded
            .into_iter()
            .rev()
            .find(|ip| !trusted(ip))
            .unwrap_or(peer)
    }

    /// The user of a request's login cookie, if it is in force.
    pub fn logged_in(&self, headers: &HeaderMap) -> Option<User> {
        let token = cookie_token(headers)?;
        let name = self.login_user(&token)?;
        self.user(&name).cloned()
    }

    /// A one-time ticket for `user` (the Foxglove link).
    pub fn issue_ticket(&self, user: &str) -> Option<String> {
        let mut t = self.tickets.lock().ok()?;
        let now = Instant::now();
        t.retain(|_, (_, at)| now.duration_since(*at) < TICKET_LIFE);
        let users = t.values().filter(|(u, _)| u == user).count();
        if t.len() >= MAX_TICKETS || users >= MAX_TICKETS_PER_USER {
            return None;
        }
        let token = auth::new_token();
        t.insert(token.clone(), (user.to_string(), now));
        Some(token)
    }

    /// The user of a ticket, used up; None when unknown, used or lapsed.
    pub fn redeem_ticket(&self, token: &str) -> Option<User> {
        let (name, at) = self.tickets.lock().ok()?.remove(token)?;
        (at.elapsed() < TICKET_LIFE)
            .then(|| self.user(&name).cloned())
            .flatten()
    }

    pub(crate) fn user(&self, name: &str) -> Option<&User> {
        self.config.users.iter().find(|u| u.name == name)
    }
}

/// The login token in a request's cookie, if any.
pub(crate) fn cookie_token(headers: &HeaderMap) -> Option<String> {
    headers
        .get_all(header::COOKIE)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(';'))
        .filter_map(|kv| kv.trim().split_once('='))
        .find(|(k, _)| *k == COOKIE)
        .map(|(_, v)| v.to_string())
}
