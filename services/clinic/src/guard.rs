//! What every request to the clinic service passes: its Host and Origin against the
//! configured names (a page on another site, or one that rebinds its DNS name to this
//! address, is refused), the response headers that forbid framing and foreign scripts, and
//! the login ([`Access`]) of every API call. Logging in and out is here too.

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Instant;

use axum::extract::{ConnectInfo, FromRequestParts, Request, State};
use axum::http::request::Parts;
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::Deserialize;
use serde_json::json;
use tracing::{info, warn};

use crate::auth::{self, LoginLimiter, Logins, COOKIE};
use crate::config::{ClinicConfig, User};
use crate::dashboard::Clinic;

/// The accounts side of the service: its config, the logins in force and the limiter.
pub struct Accounts {
    pub config: ClinicConfig,
    pub logins: std::sync::Mutex<Logins>,
    pub limiter: std::sync::Mutex<LoginLimiter>,
    /// Cookies carry `Secure` (the service speaks HTTPS).
    pub secure_cookies: bool,
    /// One-time tickets for the Foxglove live view: token → (user, issued).
    pub tickets: std::sync::Mutex<std::collections::HashMap<String, (String, Instant)>>,
}

/// A Foxglove ticket is good once, for this long.
const TICKET_LIFE: std::time::Duration = std::time::Duration::from_secs(60);

impl Accounts {
    pub fn new(config: ClinicConfig, secure_cookies: bool) -> Accounts {
        Accounts {
            logins: std::sync::Mutex::new(Logins::new(
                std::time::Duration::from_secs_f64(config.login_idle_timeout_s),
                std::time::Duration::from_secs_f64(config.login_max_age_s),
            )),
            limiter: std::sync::Mutex::new(LoginLimiter::new(config.login_failures_per_minute)),
            config,
            secure_cookies,
            tickets: std::sync::Mutex::new(std::collections::HashMap::new()),
        }
    }

    /// The user of a request's login cookie, if it is in force.
    pub fn logged_in(&self, headers: &HeaderMap) -> Option<User> {
        let token = cookie_token(headers)?;
        let name = self.logins.lock().ok()?.user(&token, Instant::now())?;
        self.user(&name).cloned()
    }

    /// A one-time ticket for `user` (the Foxglove link).
    pub fn issue_ticket(&self, user: &str) -> Option<String> {
        let mut t = self.tickets.lock().ok()?;
        let now = Instant::now();
        t.retain(|_, (_, at)| now.duration_since(*at) < TICKET_LIFE);
        if t.len() >= 10_000 {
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

    fn user(&self, name: &str) -> Option<&User> {
        self.config.users.iter().find(|u| u.name == name)
    }
}

pub fn refuse(status: StatusCode, reason: impl Into<String>) -> Response {
    (
        status,
        Json(json!({"accepted": false, "reason": reason.into()})),
    )
        .into_response()
}

/// The host part of a Host header or an origin's authority (`name`, `name:port`, `[v6]:port`).
pub fn host_part(authority: &str) -> &str {
    if let Some(rest) = authority.strip_prefix('[') {
        return rest.split(']').next().unwrap_or("");
    }
    match authority.rsplit_once(':') {
        Some((h, port)) if port.chars().all(|c| c.is_ascii_digit()) => h,
        _ => authority,
    }
}

/// Why a request's Host or Origin is refused, if it is.
pub fn check_names(config: &ClinicConfig, headers: &HeaderMap) -> Option<String> {
    let known = |h: &str| {
        config
            .server_names
            .iter()
            .any(|n| n.eq_ignore_ascii_case(h))
    };
    let host = headers.get(header::HOST).and_then(|v| v.to_str().ok());
    match host {
        None => return Some("the request has no Host header".into()),
        Some(h) if !known(host_part(h)) => {
            return Some(format!(
                "Host {h:?} is not a name of this clinic service (server_names)"
            ))
        }
        Some(_) => {}
    }
    let origin = headers
        .get(header::ORIGIN)
        .map(|v| v.to_str().unwrap_or("?"));
    match origin {
        None => None,
        Some(o) if config.extra_origins.iter().any(|x| x == o) => None,
        Some(o) => {
            let authority = o
                .strip_prefix("http://")
                .or_else(|| o.strip_prefix("https://"));
            match authority {
                Some(a) if known(host_part(a)) => None,
                _ => Some(format!("Origin {o:?} is not this clinic service")),
            }
        }
    }
}

/// The middleware of every route: names checked, security headers added.
pub async fn guard(State(c): State<Arc<Clinic>>, req: Request, next: Next) -> Response {
    let mut response = match check_names(&c.accounts.config, req.headers()) {
        Some(why) => {
            warn!("refused {} {}: {why}", req.method(), req.uri().path());
            refuse(StatusCode::FORBIDDEN, why)
        }
        None => next.run(req).await,
    };
    let h = response.headers_mut();
    for (k, v) in [
        (
            header::CONTENT_SECURITY_POLICY,
            "default-src 'self'; script-src 'self'; style-src 'self'; img-src 'self' data:; \
             connect-src 'self'; frame-ancestors 'none'; base-uri 'none'; form-action 'self'; \
             object-src 'none'",
        ),
        (header::X_FRAME_OPTIONS, "DENY"),
        (header::X_CONTENT_TYPE_OPTIONS, "nosniff"),
        (header::REFERRER_POLICY, "no-referrer"),
    ] {
        h.insert(k, HeaderValue::from_static(v));
    }
    if c.accounts.secure_cookies {
        h.insert(
            header::STRICT_TRANSPORT_SECURITY,
            HeaderValue::from_static("max-age=31536000"),
        );
    }
    response
}

fn cookie_token(headers: &HeaderMap) -> Option<String> {
    headers
        .get_all(header::COOKIE)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(';'))
        .filter_map(|kv| kv.trim().split_once('='))
        .find(|(k, _)| *k == COOKIE)
        .map(|(_, v)| v.to_string())
}

/// The logged-in user of a request; an API call without a login in force is a 401.
pub struct Access(pub User);

impl FromRequestParts<Arc<Clinic>> for Access {
    type Rejection = Response;

    async fn from_request_parts(parts: &mut Parts, c: &Arc<Clinic>) -> Result<Self, Response> {
        match c.accounts.logged_in(&parts.headers) {
            Some(u) => Ok(Access(u)),
            None => Err(refuse(StatusCode::UNAUTHORIZED, "log in first")),
        }
    }
}

impl Access {
    /// A 403 with `reason` unless the user is an admin.
    pub fn admin(&self, reason: &str) -> Result<(), Response> {
        match self.0.role {
            crate::config::Role::Admin => Ok(()),
            crate::config::Role::Viewer | crate::config::Role::Therapist => {
                Err(refuse(StatusCode::FORBIDDEN, reason.to_string()))
            }
        }
    }

    /// A 403 unless the user may see the robot.
    pub fn robot(&self, robot: &str) -> Result<(), Response> {
        match self.0.may_see(robot) {
            true => Ok(()),
            false => Err(refuse(
                StatusCode::FORBIDDEN,
                format!("user {} may not see robot `{robot}`", self.0.name),
            )),
        }
    }
}

/// A JSON body: anything else is refused (a cross-origin form post cannot set this type
/// without a CORS preflight, which this service never grants).
pub fn require_json(headers: &HeaderMap) -> Result<(), Response> {
    let json = headers
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.starts_with("application/json"));
    match json {
        true => Ok(()),
        false => Err(refuse(
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            "send the body as content-type application/json",
        )),
    }
}

#[derive(Deserialize)]
pub struct LoginForm {
    user: String,
    password: String,
}

/// `POST /api/login` `{"user", "password"}`: sets the login cookie.
pub async fn login(
    State(c): State<Arc<Clinic>>,
    ConnectInfo(remote): ConnectInfo<SocketAddr>,
    headers: HeaderMap,
    body: String,
) -> Response {
    if let Err(r) = require_json(&headers) {
        return r;
    }
    let Ok(form) = serde_json::from_str::<LoginForm>(&body) else {
        return refuse(
            StatusCode::BAD_REQUEST,
            "send {\"user\": …, \"password\": …}",
        );
    };
    let name: String = form.user.chars().take(64).collect();
    let blocked = c
        .accounts
        .limiter
        .lock()
        .ok()
        .and_then(|mut l| l.blocked(remote.ip(), &name, Instant::now()));
    if let Some(wait) = blocked {
        c.audit_login(&name, remote, "rate_limited");
        let mut r = refuse(
            StatusCode::TOO_MANY_REQUESTS,
            format!(
                "too many failed logins: try again in {} s",
                wait.as_secs() + 1
            ),
        );
        if let Ok(v) = HeaderValue::from_str(&(wait.as_secs() + 1).to_string()) {
            r.headers_mut().insert(header::RETRY_AFTER, v);
        }
        return r;
    }
    let cc = c.clone();
    let (n, p) = (name.clone(), form.password);
    let ok = tokio::task::spawn_blocking(move || {
        auth::authenticate(&cc.accounts.config.users, &n, &p).is_some()
    })
    .await
    .unwrap_or(false);
    if !ok {
        if let Ok(mut l) = c.accounts.limiter.lock() {
            l.failed(remote.ip(), &name, Instant::now());
        }
        c.audit_login(&name, remote, "failed");
        warn!("failed login as {name:?} from {remote}");
        return refuse(StatusCode::UNAUTHORIZED, "wrong user name or password");
    }
    let Ok(token) = c
        .accounts
        .logins
        .lock()
        .map(|mut l| l.open(&name, Instant::now()))
    else {
        return refuse(StatusCode::INTERNAL_SERVER_ERROR, "the login table failed");
    };
    c.audit_login(&name, remote, "ok");
    info!("{name} logged in from {remote}");
    let cookie = format!(
        "{COOKIE}={token}; HttpOnly; SameSite=Strict; Path=/; Max-Age={}{}",
        c.accounts.config.login_max_age_s as u64,
        if c.accounts.secure_cookies {
            "; Secure"
        } else {
            ""
        }
    );
    let me = c.accounts.user(&name).map(me_of);
    let mut r = Json(me).into_response();
    if let Ok(v) = HeaderValue::from_str(&cookie) {
        r.headers_mut().insert(header::SET_COOKIE, v);
    }
    r
}

fn me_of(u: &User) -> serde_json::Value {
    json!({"user": u.name, "role": u.role, "robots": u.robots})
}

/// `GET /api/foxglove`: a link for Foxglove's own app to the live view, good once for 60 s,
/// showing the robots this user may see.
pub async fn foxglove_link(
    State(c): State<Arc<Clinic>>,
    access: Access,
    headers: HeaderMap,
) -> Response {
    let Some(ticket) = c.accounts.issue_ticket(&access.0.name) else {
        return refuse(
            StatusCode::SERVICE_UNAVAILABLE,
            "too many open tickets: try again in a minute",
        );
    };
    // The Host was checked against the service's names by the guard.
    let host = headers
        .get(header::HOST)
        .and_then(|v| v.to_str().ok())
        .unwrap_or("localhost");
    let scheme = if c.accounts.secure_cookies {
        "wss"
    } else {
        "ws"
    };
    let url = format!("{scheme}://{host}/foxglove?ticket={ticket}");
    Json(json!({"url": url, "valid_s": TICKET_LIFE.as_secs()})).into_response()
}

/// `GET /api/me`: who is logged in.
pub async fn me(access: Access) -> Response {
    Json(me_of(&access.0)).into_response()
}

/// `POST /api/logout`: the login ends; the cookie is cleared.
pub async fn logout(State(c): State<Arc<Clinic>>, headers: HeaderMap) -> Response {
    if let (Some(t), Ok(mut l)) = (cookie_token(&headers), c.accounts.logins.lock()) {
        l.close(&t);
    }
    let mut r = Json(json!({"logged_out": true})).into_response();
    r.headers_mut().insert(
        header::SET_COOKIE,
        HeaderValue::from_static("rehab_login=; HttpOnly; SameSite=Strict; Path=/; Max-Age=0"),
    );
    r
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config() -> ClinicConfig {
        ClinicConfig {
            users_file: "u".into(),
            data_dir: ".".into(),
            server_names: vec!["localhost".into(), "127.0.0.1".into(), "::1".into()],
            extra_origins: vec!["https://app.foxglove.dev".into()],
            login_failures_per_minute: 5,
            login_idle_timeout_s: 60.0,
            login_max_age_s: 600.0,
            secure_cookies: false,
            tls_cert_file: None,
            tls_key_file: None,
            users: vec![],
        }
    }

    fn headers(host: Option<&str>, origin: Option<&str>) -> HeaderMap {
        let mut h = HeaderMap::new();
        if let Some(v) = host {
            h.insert(header::HOST, HeaderValue::from_str(v).unwrap());
        }
        if let Some(v) = origin {
            h.insert(header::ORIGIN, HeaderValue::from_str(v).unwrap());
        }
        h
    }

    #[test]
    fn hosts_and_origins_other_than_the_configured_names_are_refused() {
        let c = config();
        for ok in [
            headers(Some("localhost:8080"), None),
            headers(Some("127.0.0.1:1234"), Some("http://127.0.0.1:1234")),
            headers(Some("[::1]:80"), Some("http://[::1]:80")),
            headers(Some("LOCALHOST"), Some("https://app.foxglove.dev")),
        ] {
            assert_eq!(check_names(&c, &ok), None, "{ok:?}");
        }
        let why = |h| check_names(&c, &h).unwrap();
        assert!(why(headers(Some("evil.example:8080"), None)).contains("Host"));
        assert!(why(headers(None, None)).contains("no Host"));
        assert!(why(headers(Some("localhost"), Some("http://evil.example"))).contains("Origin"));
        assert!(why(headers(Some("localhost"), Some("null"))).contains("Origin"));
        assert!(why(headers(
            Some("localhost"),
            Some("http://localhost.evil.example")
        ))
        .contains("Origin"));
    }

    #[test]
    fn the_login_cookie_is_found_among_others() {
        let mut h = HeaderMap::new();
        h.insert(
            header::COOKIE,
            HeaderValue::from_static("a=1; rehab_login=abc; b=2"),
        );
        assert_eq!(cookie_token(&h).as_deref(), Some("abc"));
        assert_eq!(cookie_token(&HeaderMap::new()), None);
        assert_eq!(host_part("[::1]:8080"), "::1");
        assert_eq!(host_part("example.org"), "example.org");
    }
}
