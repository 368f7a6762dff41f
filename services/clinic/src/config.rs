//! The clinic service's configuration (`config/clinic/clinic.toml`) and its accounts
//! (`users_file`), one typed config validated at load: a bad file is an error naming the file
//! and the field, before the service opens anything.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};

use serde::Deserialize;

pub use crate::users::{Role, User};

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct UsersFile {
    user: Vec<User>,
}

/// The clinic service's settings.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ClinicConfig {
    /// The accounts (relative to this file).
    pub users_file: PathBuf,
    /// Where the database lives (relative to this file): `<data_dir>/clinic.sqlite3`.
    pub data_dir: PathBuf,
    /// The history in PostgreSQL instead, shared by every clinic service of the network:
    /// `postgres://user:password@host:port/database` (the file then holds a secret: keep it
    /// readable by the service only). Absent: the SQLite file in `data_dir`.
    #[serde(default)]
    pub database_url: Option<String>,
    /// With `database_url`: TLS to the server, its certificate verified against this CA (PEM,
    /// relative to this file) and its name against the URL's host. Absent: no TLS.
    #[serde(default)]
    pub database_ca_file: Option<PathBuf>,
    /// The names this service answers to: a request whose Host (or Origin) names another is
    /// refused (DNS rebinding). Host names or IP addresses, without port.
    pub server_names: Vec<String>,
    /// Other origins allowed to open the Foxglove live view (e.g. `https://app.foxglove.dev`).
    #[serde(default)]
    pub extra_origins: Vec<String>,
    /// Failed logins allowed per minute, per remote address and per user name.
    pub login_failures_per_minute: u32,
    /// A login lapses after this long without a request.
    pub login_idle_timeout_s: f64,
    /// A login lapses this long after it was made, used or not.
    pub login_max_age_s: f64,
    /// The service is reached over HTTPS (a TLS-terminating proxy in front): the login cookie
    /// carries `Secure` and responses `Strict-Transport-Security`.
    #[serde(default)]
    pub secure_cookies: bool,
    /// HTTPS served by the service itself (rustls): the certificate chain and its private key,
    /// PEM, relative to this file. Both or neither.
    #[serde(default)]
    pub tls_cert_file: Option<PathBuf>,
    /// The private key of `tls_cert_file`, PEM.
    #[serde(default)]
    pub tls_key_file: Option<PathBuf>,
    /// Reverse proxies whose `X-Forwarded-For` is believed (their own address is then not the
    /// client's, for the login limit and the audit). Anyone else's forwarded address is ignored.
    #[serde(default)]
    pub trusted_proxies: Vec<std::net::IpAddr>,
    /// Connections open at once, at most (a connection past it waits to be accepted).
    #[serde(default = "default_max_connections")]
    pub max_connections: usize,
    /// A connection that has not sent a whole request head within this long (its first, or
    /// the next on a kept-alive connection), or its TLS handshake, is closed.
    #[serde(default = "default_header_read_timeout_s")]
    pub header_read_timeout_s: f64,
    /// The accounts of `users_file`, loaded with it.
    #[serde(skip)]
    pub users: Vec<User>,
}

fn default_max_connections() -> usize {
    512
}

fn default_header_read_timeout_s() -> f64 {
    10.0
}

/// Passwords committed in the repository's example accounts: the service refuses any
/// account using one, except in development mode on loopback.
pub const EXAMPLE_PASSWORDS: &[&str] = &["admin-example", "therapist-example", "viewer-example"];

impl ClinicConfig {
    /// Loads and validates the config and its users file.
    pub fn load(path: &Path) -> anyhow::Result<ClinicConfig> {
        let text = std::fs::read_to_string(path).map_err(|e| {
            anyhow::anyhow!("cannot read the clinic config {}: {e}", path.display())
        })?;
        let mut c: ClinicConfig = toml::from_str(&text)
            .map_err(|e| anyhow::anyhow!("{}: {}", path.display(), e.message()))?;
        let base = path.parent().unwrap_or(Path::new("."));
        c.users_file = base.join(&c.users_file);
        c.data_dir = base.join(&c.data_dir);
        c.tls_cert_file = c.tls_cert_file.map(|p| base.join(p));
        c.tls_key_file = c.tls_key_file.map(|p| base.join(p));
        c.database_ca_file = c.database_ca_file.map(|p| base.join(p));
        let text = std::fs::read_to_string(&c.users_file).map_err(|e| {
            anyhow::anyhow!(
                "{}: users_file {}: {e}",
                path.display(),
                c.users_file.display()
            )
        })?;
        let users: UsersFile = toml::from_str(&text)
            .map_err(|e| anyhow::anyhow!("{}: {}", c.users_file.display(), e.message()))?;
        c.users = users.user;
        c.validate()
            .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
        Ok(c)
    }

    /// Each rule, naming the field.
    pub fn validate(&self) -> Result<(), String> {
        self.validate_database()?;
        if self.server_names.is_empty() {
            return Err("server_names: name at least one (e.g. \"localhost\")".into());
        }
        if let Some(n) = self
            .server_names
            .iter()
            .find(|n| n.is_empty() || n.contains(['/', ':']) && !n.contains("::"))
        {
            return Err(format!(
                "server_names: {n:?} is not a host name or address (no scheme, no port)"
            ));
        }
        if let Some(o) = self
            .extra_origins
            .iter()
            .find(|o| !(o.starts_with("http://") || o.starts_with("https://")))
        {
            return Err(format!(
                "extra_origins: {o:?} is not an origin (scheme://host[:port])"
            ));
        }
        if !(1..=1000).contains(&self.login_failures_per_minute) {
            return Err(format!(
                "login_failures_per_minute must be 1 to 1000, got {}",
                self.login_failures_per_minute
            ));
        }
        for (field, v) in [
            ("login_idle_timeout_s", self.login_idle_timeout_s),
            ("login_max_age_s", self.login_max_age_s),
        ] {
            if !(v.is_finite() && (10.0..=7.0 * 86400.0).contains(&v)) {
                return Err(format!("{field} must be 10 s to 7 days, got {v}"));
            }
        }
        if !(8..=65_536).contains(&self.max_connections) {
            return Err(format!(
                "max_connections must be 8 to 65536, got {}",
                self.max_connections
            ));
        }
        let t = self.header_read_timeout_s;
        if !(t.is_finite() && (0.5..=300.0).contains(&t)) {
            return Err(format!(
                "header_read_timeout_s must be 0.5 to 300 s, got {t}"
            ));
        }
        if self.tls_cert_file.is_some() != self.tls_key_file.is_some() {
            return Err("tls_cert_file and tls_key_file: give both or neither".into());
        }
        if self.users.is_empty() {
            return Err(format!("{}: no [[user]]", self.users_file.display()));
        }
        for (i, u) in self.users.iter().enumerate() {
            let at = format!(
                "{}: user {} ({:?})",
                self.users_file.display(),
                i + 1,
                u.name
            );
            rehab_wire::check::validate_identifier_str(&u.name)
                .map_err(|e| format!("{at}: name {e}"))?;
            if self.users[..i].iter().any(|o| o.name == u.name) {
                return Err(format!("{at}: the name is taken by an earlier user"));
            }
            if u.robots.is_empty() {
                return Err(format!("{at}: robots is empty (list robot ids, or \"*\")"));
            }
            if let Some(r) = u
                .robots
                .iter()
                .find(|r| *r != "*" && rehab_wire::check::validate_identifier_str(r).is_err())
            {
                return Err(format!("{at}: robots: {r:?} is not a robot id"));
            }
            argon2::PasswordHash::new(&u.password_argon2).map_err(|e| {
                format!("{at}: password_argon2 is not an argon2 PHC hash ({e}); `rehab clinic hash-password` makes one")
            })?;
        }
        Ok(())
    }

    /// The SQLite file in `data_dir`.
    pub fn database_path(&self) -> PathBuf {
        self.data_dir.join("clinic.sqlite3")
    }

    /// Where the history is: PostgreSQL when `database_url` is set, else the SQLite file.
    pub fn database(&self) -> crate::store::Location {
        match &self.database_url {
            Some(url) => crate::store::Location::Postgres {
                url: url.clone(),
                ca_file: self.database_ca_file.clone(),
                queue_file: Some(self.data_dir.join("pending.sqlite3")),
            },
            None => crate::store::Location::Sqlite(self.database_path()),
        }
    }

    fn validate_database(&self) -> Result<(), String> {
        match (&self.database_url, &self.database_ca_file) {
            (None, Some(_)) => Err("database_ca_file: only with database_url".into()),
            (None, None) => Ok(()),
            (Some(url), _) => {
                let shown = crate::store::postgres::without_password(url);
                if !(url.starts_with("postgres://") || url.starts_with("postgresql://")) {
                    return Err(format!("database_url: {shown:?} is not a postgres:// URL"));
                }
                url.parse::<tokio_postgres::Config>()
                    .map(|_| ())
                    .map_err(|e| format!("database_url: {shown:?}: {e}"))
            }
        }
    }

    /// Whether `addr` may serve these accounts: an account with a committed example password
    /// only in development mode and on loopback. The error names the account.
    pub fn check_exposure(&self, addr: SocketAddr, development: bool) -> Result<(), String> {
        let Some(u) = self
            .users
            .iter()
            .find(|u| crate::auth::verify_any(&u.password_argon2, EXAMPLE_PASSWORDS))
        else {
            return Ok(());
        };
        match (development, addr.ip().is_loopback()) {
            (true, true) => Ok(()),
            (false, _) => Err(format!(
                "user {:?} in {} has a committed example password: give every account its own \
                 (`rehab clinic hash-password`), or run with --dev on a loopback address",
                u.name,
                self.users_file.display()
            )),
            (true, false) => Err(format!(
                "user {:?} in {} has a committed example password and {addr} is not a loopback \
                 address: development mode serves only 127.0.0.1 or ::1",
                u.name,
                self.users_file.display()
            )),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config(users: Vec<User>) -> ClinicConfig {
        ClinicConfig {
            users_file: "users.toml".into(),
            data_dir: ".".into(),
            database_url: None,
            database_ca_file: None,
            server_names: vec!["localhost".into()],
            extra_origins: vec![],
            login_failures_per_minute: 5,
            login_idle_timeout_s: 600.0,
            login_max_age_s: 3600.0,
            secure_cookies: false,
            tls_cert_file: None,
            tls_key_file: None,
            trusted_proxies: vec![],
            max_connections: 512,
            header_read_timeout_s: 10.0,
            users,
        }
    }

    fn user(name: &str, password: &str) -> User {
        User {
            name: name.into(),
            role: Role::Therapist,
            robots: vec!["robot1".into()],
            password_argon2: crate::auth::hash_password(password).unwrap(),
        }
    }

    #[test]
    fn the_committed_config_loads() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/clinic/clinic.toml");
        let c = ClinicConfig::load(&dir).unwrap();
        assert!(c.users.iter().any(|u| u.role == Role::Admin));
        assert!(c.users.iter().any(|u| u.role == Role::Viewer));
    }

    #[test]
    fn example_passwords_serve_only_in_development_on_loopback() {
        let c = config(vec![
            user("ana", "a-real-secret-1"),
            user("bo", "therapist-example"),
        ]);
        let lo: SocketAddr = "127.0.0.1:8080".parse().unwrap();
        let lan: SocketAddr = "192.168.1.20:8080".parse().unwrap();
        assert!(c.check_exposure(lo, true).is_ok());
        let e = c.check_exposure(lo, false).unwrap_err();
        assert!(
            e.contains("\"bo\"") && e.contains("example password"),
            "{e}"
        );
        assert!(c
            .check_exposure(lan, true)
            .unwrap_err()
            .contains("loopback"));
        let c = config(vec![user("ana", "a-real-secret-1")]);
        assert!(c.check_exposure(lan, false).is_ok());
    }

    #[test]
    fn bad_fields_are_named() {
        let mut c = config(vec![user("ana", "x-secret-123")]);
        c.login_failures_per_minute = 0;
        assert!(c
            .validate()
            .unwrap_err()
            .contains("login_failures_per_minute"));
        let mut c = config(vec![
            user("ana", "x-secret-123"),
            user("ana", "y-secret-123"),
        ]);
        assert!(c.validate().unwrap_err().contains("taken"));
        c.users.pop();
        c.users[0].password_argon2 = "hunter2".into();
        assert!(c.validate().unwrap_err().contains("password_argon2"));
        let mut c = config(vec![user("ana", "x-secret-123")]);
        c.users[0].robots = vec!["robot 1".into()];
        assert!(c.validate().unwrap_err().contains("robots"));
        let mut c = config(vec![user("ana", "x-secret-123")]);
        c.server_names = vec!["http://evil".into()];
        assert!(c.validate().unwrap_err().contains("server_names"));
        let mut c = config(vec![user("ana", "x-secret-123")]);
        c.header_read_timeout_s = f64::NAN;
        assert!(c.validate().unwrap_err().contains("header_read_timeout_s"));
        c.header_read_timeout_s = 10.0;
        c.max_connections = 1;
        assert!(c.validate().unwrap_err().contains("max_connections"));
    }
}
