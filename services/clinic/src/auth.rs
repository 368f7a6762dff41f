//! Logins and what each role may do.
//!
//! - Passwords are checked against argon2id hashes (the `argon2` crate's defaults, OWASP's
//!   recommended parameters); an unknown user name costs the same verification as a known one.
//! - A login is a 256-bit random token in an `HttpOnly; SameSite=Strict` cookie, kept here
//!   (in memory: a restarted clinic asks everyone to log in again), lapsing after an idle time
//!   and a maximum age.
//! - Failed logins are limited per remote address and per user name over a sliding minute.
//! - [`permits`] is the one table of who may send which command.

use std::collections::{HashMap, VecDeque};
use std::net::IpAddr;
use std::time::{Duration, Instant};

use argon2::password_hash::rand_core::{OsRng, RngCore};
use argon2::password_hash::{PasswordHash, PasswordHasher, PasswordVerifier, SaltString};
use argon2::Argon2;
use rehab_common::commands::ClinicianCommand;

use crate::config::{Role, User};

pub const COOKIE: &str = "rehab_login";

/// A PHC-form argon2id hash of `password` with a fresh salt.
pub fn hash_password(password: &str) -> Result<String, String> {
    let salt = SaltString::generate(&mut OsRng);
    Argon2::default()
        .hash_password(password.as_bytes(), &salt)
        .map(|h| h.to_string())
        .map_err(|e| format!("cannot hash the password: {e}"))
}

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

/// The user, if the name and password match one.
pub fn authenticate<'a>(users: &'a [User], name: &str, password: &str) -> Option<&'a User> {
    match users.iter().find(|u| u.name == name) {
        Some(u) => verify(&u.password_argon2, password).then_some(u),
        None => {
            let _ = verify(dummy_hash(), password);
            None
        }
    }
}

/// A fresh login token: 32 random bytes, hex.
pub fn new_token() -> String {
    let mut b = [0u8; 32];
    OsRng.fill_bytes(&mut b);
    b.iter().map(|x| format!("{x:02x}")).collect()
}

/// Whether a user of this role may send this command. Viewers may only press the protective
/// stop; therapists and admins send every command.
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
            | ClinicianCommand::SelectController { .. },
        ) => false,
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

    pub fn close(&mut self, token: &str) {
        self.by_token.remove(token);
    }
}

/// Failed logins per remote address and per user name over the last minute.
#[derive(Debug)]
pub struct LoginLimiter {
    per_minute: u32,
    failures: HashMap<String, VecDeque<Instant>>,
}

const WINDOW: Duration = Duration::from_secs(60);

impl LoginLimiter {
    pub fn new(per_minute: u32) -> LoginLimiter {
        LoginLimiter {
            per_minute,
            failures: HashMap::new(),
        }
    }

    fn keys(remote: IpAddr, user: &str) -> [String; 2] {
        [format!("ip:{remote}"), format!("user:{user}")]
    }

    /// How long to wait before another attempt, if the address or the name used up its
    /// failures.
    pub fn blocked(&mut self, remote: IpAddr, user: &str, now: Instant) -> Option<Duration> {
        let mut wait = None;
        for k in Self::keys(remote, user) {
            if let Some(q) = self.failures.get_mut(&k) {
                while q.front().is_some_and(|t| now.duration_since(*t) >= WINDOW) {
                    q.pop_front();
                }
                if q.len() >= self.per_minute as usize {
                    let w = WINDOW.saturating_sub(now.duration_since(q[0]));
                    wait = Some(wait.map_or(w, |x: Duration| x.max(w)));
                }
            }
        }
        wait
    }

    pub fn failed(&mut self, remote: IpAddr, user: &str, now: Instant) {
        if self.failures.len() > 100_000 {
            // Bounded memory under a flood of names: forget the quiet ones.
            self.failures
                .retain(|_, q| q.back().is_some_and(|t| now.duration_since(*t) < WINDOW));
        }
        for k in Self::keys(remote, user) {
            self.failures.entry(k).or_default().push_back(now);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rehab_common::config::ControllerKind;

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
        assert!(authenticate(&users, "ana", "correct horse").is_some());
        assert!(authenticate(&users, "ana", "wrong").is_none());
        assert!(authenticate(&users, "bob", "correct horse").is_none());
    }

    #[test]
    fn viewers_may_only_press_the_protective_stop() {
        let start = ClinicianCommand::parse(br#"{"command":"start","session":"case1"}"#).unwrap();
        let select = ClinicianCommand::SelectController {
            controller: ControllerKind::Hipc,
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
    fn failed_logins_are_limited_per_address_and_per_name_for_a_minute() {
        let t0 = Instant::now();
        let ip: IpAddr = "10.0.0.1".parse().unwrap();
        let other: IpAddr = "10.0.0.2".parse().unwrap();
        let mut r = LoginLimiter::new(3);
        for k in 0..3 {
            assert_eq!(r.blocked(ip, "ana", t0), None, "attempt {k}");
            r.failed(ip, "ana", t0 + Duration::from_secs(k));
        }
        let w = r.blocked(ip, "bo", t0 + Duration::from_secs(5)).unwrap();
        assert_eq!(
            w,
            Duration::from_secs(55),
            "the address is blocked for any name"
        );
        assert!(
            r.blocked(other, "ana", t0 + Duration::from_secs(5))
                .is_some(),
            "the name from any address"
        );
        assert_eq!(r.blocked(other, "bo", t0 + Duration::from_secs(5)), None);
        assert_eq!(
            r.blocked(ip, "ana", t0 + Duration::from_secs(61)),
            None,
            "a minute later"
        );
    }
}
