//! Logins and what each role may do.
//!
//! - Passwords are checked against argon2id hashes (the `argon2` crate's defaults, OWASP's
//!   recommended parameters); an unknown user name costs the same verification as a known one.
//! - A login is a 256-bit random token in an `HttpOnly; SameSite=Strict` cookie, kept here
//!   (in memory: a restarted clinic asks everyone to log in again), lapsing after an idle time
//!   and a maximum age.
//! - Login attempts are limited per client address and per user name over a sliding minute,
//!   decided before the password is checked ([`LoginLimiter`]); the checks run on a fixed pool
//!   of threads ([`PasswordChecks`]), so a burst of logins holds bounded memory.
//! - [`permits`] is the one table of who may send which command.

use std::collections::{HashMap, VecDeque};
use std::net::IpAddr;
use std::time::{Duration, Instant};

use argon2::password_hash::rand_core::{OsRng, RngCore};
use argon2::password_hash::{PasswordHash, PasswordHasher, PasswordVerifier, SaltString};
use argon2::Argon2;
use rehab_wire::commands::ClinicianCommand;

use crate::users::{Role, User};

/// The login cookie's name.
pub const COOKIE: &str = "rehab_login";

/// A PHC-form argon2id hash of `password` with a fresh salt.
pub fn hash_password(password: &str) -> Result<String, String> {
    let salt = SaltString::generate(&mut OsRng);
    Argon2::default()
        .hash_password(password.as_bytes(), &salt)
        .map(|h| h.to_string())
        .map_err(|e| format!("cannot hash the password: {e}"))
}

/// Whether `password` is the one of the PHC `hash`.
pub fn verify(hash: &str, password: &str) -> bool {
    PasswordHash::new(hash).is_ok_and(|h| {
        Argon2::default()
            .verify_password(password.as_bytes(), &h)
            .is_ok()
    })
}

/// Whether the hash is of any of `passwords`.
pub fn verify_any(hash: &str, passwords: &[&str]) -> bool {
    passwords.iter().any(|p| verify(hash, p))
}

/// A hash nobody's password matches, verified for unknown user names (same cost).
fn dummy_hash() -> &'static str {
    static DUMMY: std::sync::OnceLock<String> = std::sync::OnceLock::new();
    DUMMY.get_or_init(|| hash_password("no user has this password").unwrap_or_default())
}

/// The user, if the name and password match one; an unknown name costs the same check.
/// argon2's working memory is `memory` (grown to the hash's cost and kept): a checking thread
/// that owns one holds the same memory however many checks it runs.
/// (Freed and allocated again per check, glibc keeps each 19 MiB block resident once its
/// mmap threshold has risen past it: 40 checks held 640 MiB.)
pub fn authenticate_in<'a>(
    users: &'a [User],
    name: &str,
    password: &str,
    memory: &mut Vec<argon2::Block>,
) -> Option<&'a User> {
    match users.iter().find(|u| u.name == name) {
        Some(u) => verify_in(&u.password_argon2, password, memory).then_some(u),
        None => {
            let _ = verify_in(dummy_hash(), password, memory);
            None
        }
    }
}

/// Whether `password` is the one of the PHC `hash`, computed in `memory`; the comparison is
/// constant-time (`password_hash::Output`).
fn verify_in(hash: &str, password: &str, memory: &mut Vec<argon2::Block>) -> bool {
    let mut verified = || -> Option<bool> {
        let h = PasswordHash::new(hash).ok()?;
        let algorithm = argon2::Algorithm::try_from(h.algorithm).ok()?;
        let version = match h.version {
            Some(v) => argon2::Version::try_from(v).ok()?,
            None => argon2::Version::default(),
        };
        let params = argon2::Params::try_from(&h).ok()?;
        let expected = h.hash?;
        let mut salt = [0u8; 64];
        let salt = h.salt?.decode_b64(&mut salt).ok()?;
        let blocks = params.block_count();
        if memory.len() < blocks {
            memory.resize(blocks, argon2::Block::new());
        }
        let mut out = vec![0u8; expected.len()];
        Argon2::new(algorithm, version, params)
            .hash_password_into_with_memory(
                password.as_bytes(),
                salt,
                &mut out,
                &mut memory[..blocks],
            )
            .ok()?;
        Some(argon2::password_hash::Output::new(&out).ok()? == expected)
    };
    verified().unwrap_or(false)
}

/// A fresh login token: 32 random bytes, hex.
pub fn new_token() -> String {
    let mut b = [0u8; 32];
    OsRng.fill_bytes(&mut b);
    b.iter().map(|x| format!("{x:02x}")).collect()
}

/// Whether a user of this role may send this command. Viewers may only press the protective
/// stop; therapists and admins send every command, remote guidance (the teleop permission)
/// included.
pub fn permits(role: Role, cmd: &ClinicianCommand) -> bool {
    match (role, cmd) {
        (Role::Therapist | Role::Admin, _) => true,
        (Role::Viewer, ClinicianCommand::ProtectiveStop) => true,
        (
            Role::Viewer,
            ClinicianCommand::Start { .. }
            | ClinicianCommand::Pause
            | ClinicianCommand::Resume
            | ClinicianCommand::Stop
            | ClinicianCommand::SelectController { .. }
            | ClinicianCommand::TeleopAcquire { .. }
            | ClinicianCommand::TeleopRenew { .. }
            | ClinicianCommand::TeleopRelease { .. },
        ) => false,
    }
}

/// The command as the clinic forwards it, when it must be rewritten: an acquire of remote
/// guidance names the operator the clinic authenticated and their role, whatever the body
/// claimed, so the lease, its refusals and a takeover's rank follow the login. None: forward
/// the body as it came.
pub fn named_by_login(cmd: ClinicianCommand, user: &str, role: Role) -> Option<String> {
    match cmd {
        ClinicianCommand::TeleopAcquire { mode, force, .. } => {
            let named = ClinicianCommand::TeleopAcquire {
                operator: user.to_string(),
                role: role.name().to_string(),
                mode,
                force,
            };
            serde_json::to_string(&named).ok()
        }
        _ => None,
    }
}

#[derive(Debug, Clone)]
struct Login {
    user: String,
    made: Instant,
    used: Instant,
}

/// The logins in force, by token.
#[derive(Debug)]
pub struct Logins {
    idle: Duration,
    max_age: Duration,
    by_token: HashMap<String, Login>,
}

impl Logins {
    /// No logins; each lapses after `idle` unused or `max_age` in all.
    pub fn new(idle: Duration, max_age: Duration) -> Logins {
        Logins {
            idle,
            max_age,
            by_token: HashMap::new(),
        }
    }

    /// A new login for `user`; returns its token.
    pub fn open(&mut self, user: &str, now: Instant) -> String {
        self.by_token.retain(|_, l| {
            now.duration_since(l.used) < self.idle && now.duration_since(l.made) < self.max_age
        });
        let token = new_token();
        self.by_token.insert(
            token.clone(),
            Login {
                user: user.to_string(),
                made: now,
                used: now,
            },
        );
        token
    }

    /// The user name of a token in force (its idle time restarts); None when unknown or lapsed.
    pub fn user(&mut self, token: &str, now: Instant) -> Option<String> {
        let l = self.by_token.get_mut(token)?;
        if now.duration_since(l.used) >= self.idle || now.duration_since(l.made) >= self.max_age {
            self.by_token.remove(token);
            return None;
        }
        l.used = now;
        Some(l.user.clone())
    }

    /// Ends a login (logout).
    pub fn close(&mut self, token: &str) {
        self.by_token.remove(token);
    }

    /// A login the database vouched for (made here or by another service of it), `age` ago
    /// and used now: this service then honours it from memory while the database is away.
    pub fn remember(&mut self, token: &str, user: &str, age: Duration, now: Instant) {
        if self.by_token.len() >= 100_000 {
            self.by_token.retain(|_, l| {
                now.duration_since(l.used) < self.idle && now.duration_since(l.made) < self.max_age
            });
        }
        let made = now.checked_sub(age).unwrap_or(now);
        self.by_token.insert(
            token.to_string(),
            Login {
                user: user.to_string(),
                made,
                used: now,
            },
        );
    }
}

/// Login attempts over a sliding minute, per client address and per user name.
///
/// The limiter decides before any password is checked ([`LoginLimiter::begin`]), and an
/// attempt counts as a failure from that moment until it succeeds
/// ([`LoginLimiter::succeeded`]): a burst of simultaneous attempts cannot all be checked
/// before the first failure is recorded. An address has `per_minute` attempts; a user name has
/// [`NAME_WIDE_FACTOR`] times as many from all addresses together, so that one address cannot
/// lock a name out for everyone while guessing one name from many addresses stays slow.
#[derive(Debug)]
pub struct LoginLimiter {
    per_minute: u32,
    failures: HashMap<String, VecDeque<Instant>>,
}

/// A user name's attempts from all addresses, in multiples of an address's.
pub const NAME_WIDE_FACTOR: u32 = 10;

/// The limiter's sliding window.
pub const WINDOW: Duration = Duration::from_secs(60);

/// An attempt the limiter let through: counted as a failure until it succeeds.
#[must_use]
#[derive(Debug)]
pub struct Attempt {
    keys: [(String, u32); 2],
    at: Instant,
}

impl LoginLimiter {
    /// A limiter of `per_minute` attempts per address and per user name, over a sliding minute.
    pub fn new(per_minute: u32) -> LoginLimiter {
        LoginLimiter {
            per_minute,
            failures: HashMap::new(),
        }
    }

    /// The keys an attempt counts against, with their limits: its address and its name.
    pub fn keys(&self, remote: IpAddr, user: &str) -> [(String, u32); 2] {
        [
            (format!("ip:{remote}"), self.per_minute),
            (format!("user:{user}"), self.per_minute * NAME_WIDE_FACTOR),
        ]
    }

    /// An attempt from `remote` as `user`, decided before its password is checked: how long
    /// to wait when the address or the name used up its attempts; otherwise the attempt,
    /// counted as a failure from now on.
    pub fn begin(&mut self, remote: IpAddr, user: &str, now: Instant) -> Result<Attempt, Duration> {
        let keys = self.keys(remote, user);
        let mut wait: Option<Duration> = None;
        for (k, limit) in &keys {
            if let Some(q) = self.failures.get_mut(k) {
                while q.front().is_some_and(|t| now.duration_since(*t) >= WINDOW) {
                    q.pop_front();
                }
                if q.len() >= *limit as usize {
                    let w = WINDOW.saturating_sub(now.duration_since(q[0]));
                    wait = Some(wait.map_or(w, |x| x.max(w)));
                }
            }
        }
        if let Some(w) = wait {
            return Err(w);
        }
        if self.failures.len() > 100_000 {
            // Bounded memory under a flood of names: forget the quiet ones.
            self.failures
                .retain(|_, q| q.back().is_some_and(|t| now.duration_since(*t) < WINDOW));
        }
        for (k, _) in &keys {
            self.failures.entry(k.clone()).or_default().push_back(now);
        }
        Ok(Attempt { keys, at: now })
    }

    /// The attempt's password was right: it no longer counts against the address or name.
    pub fn succeeded(&mut self, attempt: Attempt) {
        for (k, _) in &attempt.keys {
            if let Some(q) = self.failures.get_mut(k) {
                if let Some(i) = q.iter().position(|t| *t == attempt.at) {
                    q.remove(i);
                }
            }
        }
    }
}

/// The password checks: a fixed number of threads, each verifying one argon2 hash at a time
/// (argon2id holds its 19 MiB of memory while it runs), fed by a bounded queue. However many
/// logins arrive at once, at most `threads` checks hold memory; a login that finds the queue
/// full is told to try again, not queued without end.
pub struct PasswordChecks {
    tx: std::sync::mpsc::SyncSender<PasswordJob>,
}

struct PasswordJob {
    name: String,
    password: String,
    answer: tokio::sync::oneshot::Sender<bool>,
}

impl PasswordChecks {
    /// `threads` checking threads over these accounts, `queue` checks waiting at most.
    pub fn start(
        users: Vec<User>,
        threads: usize,
        queue: usize,
    ) -> std::io::Result<PasswordChecks> {
        let (tx, rx) = std::sync::mpsc::sync_channel::<PasswordJob>(queue);
        let rx = std::sync::Arc::new(std::sync::Mutex::new(rx));
        let users = std::sync::Arc::new(users);
        for k in 0..threads.max(1) {
            let (rx, users) = (rx.clone(), users.clone());
            std::thread::Builder::new()
                .name(format!("clinic-password-{k}"))
                .spawn(move || {
                    // argon2's working memory, this thread's for good (see authenticate_in).
                    let mut memory = Vec::new();
                    loop {
                        let job = match rx.lock() {
                            Ok(rx) => rx.recv(),
                            Err(_) => return,
                        };
                        let Ok(job) = job else { return };
                        let ok = authenticate_in(&users, &job.name, &job.password, &mut memory)
                            .is_some();
                        let _ = job.answer.send(ok);
                    }
                })?;
        }
        Ok(PasswordChecks { tx })
    }

    /// Whether the name and password match an account; None when the queue is full (or the
    /// checks are gone).
    pub async fn check(&self, name: String, password: String) -> Option<bool> {
        let (answer, reply) = tokio::sync::oneshot::channel();
        self.tx
            .try_send(PasswordJob {
                name,
                password,
                answer,
            })
            .ok()?;
        reply.await.ok()
    }
}

/// Refused (rate-limited) logins, audited coalesced: the first refusal of a user name from an
/// address is written at once, the next ones are counted and written as one row at the next
/// [`RefusedLogins::take_pending`] (every few seconds), so a flood of refusals costs the
/// database a row per name and address per flush, and no refusal goes unaudited.
#[derive(Debug, Default)]
pub struct RefusedLogins {
    pending: HashMap<(String, IpAddr), u64>,
}

/// Names and addresses followed at most before a flush is due at once.
pub const MAX_REFUSED_KEYS: usize = 10_000;

impl RefusedLogins {
    /// A refusal; true when it is to be written now (the first since the last flush).
    pub fn refused(&mut self, user: &str, remote: IpAddr) -> bool {
        match self.pending.get_mut(&(user.to_string(), remote)) {
            Some(n) => {
                *n += 1;
                false
            }
            None => {
                self.pending.insert((user.to_string(), remote), 0);
                true
            }
        }
    }

    /// Whether so many names and addresses are followed that they must be flushed now.
    pub fn full(&self) -> bool {
        self.pending.len() >= MAX_REFUSED_KEYS
    }

    /// The refusals counted since the last flush, (user, address, count), and a fresh start.
    pub fn take_pending(&mut self) -> Vec<(String, IpAddr, u64)> {
        std::mem::take(&mut self.pending)
            .into_iter()
            .filter(|(_, n)| *n > 0)
            .map(|((u, ip), n)| (u, ip, n))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rehab_wire::commands::ControllerId;

    #[test]
    fn an_acquire_is_forwarded_naming_the_login_whatever_the_body_claimed() {
        let claimed = ClinicianCommand::parse(
            br#"{"command":"teleop_acquire","operator":"admin","role":"admin","force":true}"#,
        )
        .unwrap();
        let sent = named_by_login(claimed, "tess", Role::Therapist).expect("rewritten");
        let sent = ClinicianCommand::parse(sent.as_bytes()).unwrap();
        let ClinicianCommand::TeleopAcquire {
            operator,
            role,
            force,
            ..
        } = sent
        else {
            panic!("not an acquire: {sent:?}");
        };
        assert_eq!(
            (operator.as_str(), role.as_str(), force),
            ("tess", "therapist", true)
        );
        assert_eq!(
            named_by_login(ClinicianCommand::Pause, "tess", Role::Therapist),
            None
        );
    }

    #[test]
    fn a_password_verifies_against_its_hash_only() {
        let h = hash_password("correct horse").unwrap();
        assert!(h.starts_with("$argon2id$"));
        assert!(verify(&h, "correct horse"));
        assert!(!verify(&h, "correct horse "));
        assert!(!verify("not a hash", "x"));
        assert_ne!(h, hash_password("correct horse").unwrap(), "salted");
        let users = vec![User {
            name: "ana".into(),
            role: Role::Viewer,
            robots: vec!["*".into()],
            password_argon2: h,
        }];
        let mut memory = Vec::new();
        assert!(authenticate_in(&users, "ana", "correct horse", &mut memory).is_some());
        assert!(authenticate_in(&users, "ana", "wrong", &mut memory).is_none());
        assert!(authenticate_in(&users, "bob", "correct horse", &mut memory).is_none());
        // In one kept buffer, sized once by the hash's cost (19 MiB), over and over.
        for _ in 0..3 {
            assert!(authenticate_in(&users, "ana", "correct horse", &mut memory).is_some());
            assert!(authenticate_in(&users, "ana", "correct horse!", &mut memory).is_none());
        }
        assert_eq!(memory.len() * argon2::Block::SIZE, 19 * 1024 * 1024);
        assert!(!verify_in(
            "$argon2id$v=19$m=8,t=1,p=1$c2FsdHNhbHQ$",
            "x",
            &mut memory
        ));
    }

    #[test]
    fn viewers_may_only_press_the_protective_stop() {
        let start = ClinicianCommand::parse(br#"{"command":"start","session":"case1"}"#).unwrap();
        let select = ClinicianCommand::SelectController {
            controller: ControllerId("hipc".into()),
        };
        for c in [
            &start,
            &ClinicianCommand::Pause,
            &ClinicianCommand::Stop,
            &select,
        ] {
            assert!(!permits(Role::Viewer, c));
            assert!(permits(Role::Therapist, c));
            assert!(permits(Role::Admin, c));
        }
        assert!(permits(Role::Viewer, &ClinicianCommand::ProtectiveStop));
    }

    #[test]
    fn logins_lapse_when_idle_or_old_and_tokens_are_unguessable() {
        let t0 = Instant::now();
        let mut l = Logins::new(Duration::from_secs(10), Duration::from_secs(30));
        let a = l.open("ana", t0);
        assert_eq!(a.len(), 64);
        assert_ne!(a, l.open("ana", t0));
        assert_eq!(
            l.user(&a, t0 + Duration::from_secs(9)).as_deref(),
            Some("ana")
        );
        assert_eq!(
            l.user(&a, t0 + Duration::from_secs(18)).as_deref(),
            Some("ana")
        );
        assert_eq!(
            l.user(&a, t0 + Duration::from_secs(27)).as_deref(),
            Some("ana")
        );
        assert_eq!(l.user(&a, t0 + Duration::from_secs(31)), None, "max age");
        let b = l.open("bo", t0);
        assert_eq!(l.user(&b, t0 + Duration::from_secs(11)), None, "idle");
        let c = l.open("cy", t0);
        l.close(&c);
        assert_eq!(l.user(&c, t0), None);
        assert_eq!(l.user("forged", t0), None);
    }

    #[test]
    fn attempts_are_counted_before_their_check_and_only_a_success_withdraws_one() {
        let t0 = Instant::now();
        let ip: IpAddr = "10.0.0.1".parse().unwrap();
        let other: IpAddr = "10.0.0.2".parse().unwrap();
        let mut r = LoginLimiter::new(3);
        // Three attempts in flight at once: the fourth is refused before any is checked.
        let inflight: Vec<Attempt> = (0..3)
            .map(|k| r.begin(ip, "ana", t0 + Duration::from_secs(k)).unwrap())
            .collect();
        let w = r.begin(ip, "bo", t0 + Duration::from_secs(5)).unwrap_err();
        assert_eq!(w, Duration::from_secs(55), "the address, for any name");
        assert!(
            r.begin(other, "ana", t0 + Duration::from_secs(5)).is_ok(),
            "not the name"
        );
        // One of them succeeds: the address has one attempt again.
        let mut inflight = inflight.into_iter();
        r.succeeded(inflight.next().unwrap());
        let again = r.begin(ip, "ana", t0 + Duration::from_secs(6)).unwrap();
        assert!(r.begin(ip, "ana", t0 + Duration::from_secs(6)).is_err());
        drop((again, inflight));
        assert!(
            r.begin(ip, "ana", t0 + Duration::from_secs(62)).is_ok(),
            "a minute later"
        );
    }

    #[test]
    fn one_address_cannot_lock_a_name_out_but_many_addresses_are_limited_on_it() {
        let t0 = Instant::now();
        let mut r = LoginLimiter::new(2);
        let attacker: IpAddr = "10.0.0.66".parse().unwrap();
        while r.begin(attacker, "ana", t0).is_ok() {}
        let clinic: IpAddr = "10.0.0.7".parse().unwrap();
        assert!(
            r.begin(clinic, "ana", t0).is_ok(),
            "ana from her own address"
        );
        let mut n = 0;
        for k in 0..100u8 {
            let ip = IpAddr::from([10, 1, 0, k]);
            while r.begin(ip, "ana", t0).is_ok() {
                n += 1;
            }
        }
        assert!(
            n < (2 * NAME_WIDE_FACTOR) as usize,
            "{n} attempts on one name"
        );
    }

    #[test]
    fn refused_logins_are_written_once_then_coalesced_and_none_is_lost() {
        let ip: IpAddr = "10.0.0.1".parse().unwrap();
        let mut r = RefusedLogins::default();
        assert!(r.refused("ana", ip));
        let written_later = (0..199).filter(|_| !r.refused("ana", ip)).count();
        assert_eq!(written_later, 199);
        assert!(r.refused("bo", ip));
        assert_eq!(r.take_pending(), vec![("ana".to_string(), ip, 199)]);
        assert!(
            r.refused("ana", ip),
            "after a flush, the next one is written at once"
        );
    }

    #[tokio::test]
    async fn password_checks_answer_and_refuse_past_their_queue() {
        let users = vec![User {
            name: "ana".into(),
            role: Role::Viewer,
            robots: vec!["*".into()],
            password_argon2: hash_password("pw-ana-1").unwrap(),
        }];
        let checks = PasswordChecks::start(users, 1, 1).unwrap();
        assert_eq!(
            checks.check("ana".into(), "pw-ana-1".into()).await,
            Some(true)
        );
        assert_eq!(
            checks.check("ana".into(), "wrong".into()).await,
            Some(false)
        );
        // Many at once: one runs, one waits, the rest are refused at once.
        let all = futures_join(&checks, 8).await;
        assert!(all.iter().filter(|a| a.is_none()).count() >= 5, "{all:?}");
        assert!(all.contains(&Some(false)), "{all:?}");
    }

    async fn futures_join(checks: &PasswordChecks, n: usize) -> Vec<Option<bool>> {
        let mut set = Vec::new();
        for _ in 0..n {
            set.push(Box::pin(checks.check("ana".into(), "wrong".into())));
        }
        let mut out = Vec::new();
        // Polled together: each try_send happens at the first poll, before any answer.
        let polled = std::future::poll_fn(|cx| {
            let mut all = true;
            for (i, f) in set.iter_mut().enumerate() {
                if out.iter().any(|(j, _)| *j == i) {
                    continue;
                }
                match std::future::Future::poll(f.as_mut(), cx) {
                    std::task::Poll::Ready(v) => out.push((i, v)),
                    std::task::Poll::Pending => all = false,
                }
            }
            if all {
                std::task::Poll::Ready(())
            } else {
                std::task::Poll::Pending
            }
        });
        polled.await;
        out.into_iter().map(|(_, v)| v).collect()
    }
}
