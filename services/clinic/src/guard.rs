//! What every request to the clinic service passes: its Host against the configured names (a
//! page that rebinds its DNS name to this address is refused), its Origin against the
//! service's own origins — scheme, host and port, so that a page on another port or scheme of
//! the same name (same-site, so the browser sends the SameSite cookie) is refused too — the
//! response headers that forbid framing, foreign scripts and caching of patient data, and the
//! login ([`Access`]) of every API call. Logging in and out is here too.

use std::net::SocketAddr;
use std::sync::Arc;

use axum::extract::{ConnectInfo, FromRequestParts, Request, State};
use axum::http::request::Parts;
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::Deserialize;
use serde_json::json;
use tracing::{info, warn};

use crate::accounts::{cookie_token, TICKET_LIFE};
pub use crate::accounts::{Accounts, Attempt};
use crate::auth::COOKIE;
use crate::config::ClinicConfig;
use crate::state::Clinic;
use crate::users::User;

/// A refusal: the status, and `{"accepted": false, "reason": …}` as JSON.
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

/// Why a request's Host or Origin is refused, if it is. The service's own origin is
/// `<scheme>://<Host>` — `https` when it is reached over HTTPS (`secure`), `http` otherwise —
/// once the Host is one of `server_names`; `extra_origins` are the others allowed.
pub fn check_names(config: &ClinicConfig, headers: &HeaderMap, secure: bool) -> Option<String> {
    let known = |h: &str| {
        config
            .server_names
            .iter()
            .any(|n| n.eq_ignore_ascii_case(h))
    };
    let host = headers.get(header::HOST).and_then(|v| v.to_str().ok());
    let host = match host {
        None => return Some("the request has no Host header".into()),
        Some(h) if !known(host_part(h)) => {
            return Some(format!(
                "Host {h:?} is not a name of this clinic service (server_names)"
            ))
        }
        Some(h) => h,
    };
    let origin = headers
        .get(header::ORIGIN)
        .map(|v| v.to_str().unwrap_or("?"));
    let own = format!("{}://{host}", if secure { "https" } else { "http" });
    match origin {
        None => None,
        Some(o) if o.eq_ignore_ascii_case(&own) => None,
        Some(o) if config.extra_origins.iter().any(|x| x == o) => None,
        Some(o) => Some(format!(
            "Origin {:?} is not this clinic service ({own})",
            crate::store::excerpt(o, 100)
        )),
    }
}

/// The middleware of every route: names checked, security headers added.
pub async fn guard(State(c): State<Arc<Clinic>>, req: Request, next: Next) -> Response {
    let api = req.uri().path().starts_with("/api/");
    let mut response =
        match check_names(&c.accounts.config, req.headers(), c.accounts.secure_cookies) {
            Some(why) => {
                warn!("refused {} {}: {why}", req.method(), req.uri().path());
                refuse(StatusCode::FORBIDDEN, why)
            }
            None => next.run(req).await,
        };
    let h = response.headers_mut();
    if api {
        // Patient data and logins: never kept by a browser or a proxy.
        h.insert(header::CACHE_CONTROL, HeaderValue::from_static("no-store"));
    }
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
            crate::users::Role::Admin => Ok(()),
            crate::users::Role::Viewer | crate::users::Role::Therapist => {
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

/// The login's form (JSON).
#[derive(Deserialize)]
pub struct LoginForm {
    user: String,
    password: String,
}

/// `POST /api/login` `{"user", "password"}`: sets the login cookie. The limiter decides
/// before the password is checked, and the check waits for a place in the bounded pool.
pub async fn login(
    State(c): State<Arc<Clinic>>,
    ConnectInfo(peer): ConnectInfo<SocketAddr>,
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
    let remote = SocketAddr::new(c.accounts.client_address(peer.ip(), &headers), peer.port());
    let name: String = form.user.chars().take(64).collect();
    let attempt = match c.accounts.begin_attempt(remote.ip(), &name) {
        Ok(a) => a,
        Err(wait) => return rate_limited(&c, &name, remote, wait),
    };
    let checked = c
        .accounts
        .passwords
        .check(name.clone(), form.password)
        .await;
    match checked {
        Some(true) => c.accounts.attempt_succeeded(attempt),
        Some(false) => {
            c.audit_login(&name, remote, "failed");
            warn!("failed login as {name:?} from {remote}");
            return refuse(StatusCode::UNAUTHORIZED, "wrong user name or password");
        }
        None => {
            warn!("login as {name:?} from {remote} refused: the password checks are all busy");
            let mut r = refuse(
                StatusCode::SERVICE_UNAVAILABLE,
                "too many logins at once: try again in a few seconds",
            );
            r.headers_mut()
                .insert(header::RETRY_AFTER, HeaderValue::from_static("5"));
            return r;
        }
    }
    let Some(token) = c.accounts.open_login(&name) else {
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

/// A 429 for a login the limiter refused; audited coalesced ([`RefusedLogins`]).
fn rate_limited(c: &Clinic, name: &str, remote: SocketAddr, wait: std::time::Duration) -> Response {
    let (write_now, full) = match c.accounts.refused.lock() {
        Ok(mut r) => (r.refused(name, remote.ip()), r.full()),
        Err(_) => (true, false),
    };
    if write_now {
        c.audit_login(name, remote, "rate_limited");
    }
    if full {
        c.flush_refused_logins();
    }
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

/// `POST /api/logout` (JSON, as every state-changing call: a cross-site form cannot send it):
/// the login ends; the cookie is cleared.
pub async fn logout(State(c): State<Arc<Clinic>>, headers: HeaderMap) -> Response {
    if let Err(r) = require_json(&headers) {
        return r;
    }
    if let Some(t) = cookie_token(&headers) {
        c.accounts.close_login(&t);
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
    use crate::accounts::MAX_TICKETS_PER_USER;

    fn config() -> ClinicConfig {
        ClinicConfig {
            users_file: "u".into(),
            data_dir: ".".into(),
            database_url: None,
            database_ca_file: None,
            server_names: vec!["localhost".into(), "127.0.0.1".into(), "::1".into()],
            extra_origins: vec!["https://app.foxglove.dev".into()],
            login_failures_per_minute: 5,
            login_idle_timeout_s: 60.0,
            login_max_age_s: 600.0,
            secure_cookies: false,
            tls_cert_file: None,
            tls_key_file: None,
            trusted_proxies: vec!["10.9.9.9".parse().unwrap()],
            max_connections: 512,
            header_read_timeout_s: 10.0,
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
            headers(Some("localhost:8080"), Some("http://LOCALHOST:8080")),
        ] {
            assert_eq!(check_names(&c, &ok, false), None, "{ok:?}");
        }
        let why = |h| check_names(&c, &h, false).unwrap();
        // Same name, another port or scheme: same-site for the browser, not this service.
        for (host, origin) in [
            ("127.0.0.1:8095", "http://127.0.0.1:9999"),
            ("127.0.0.1:8095", "http://127.0.0.1"),
            ("127.0.0.1:8095", "https://127.0.0.1:8095"),
            ("localhost:8095", "http://127.0.0.1:8095"),
        ] {
            assert!(
                why(headers(Some(host), Some(origin))).contains("Origin"),
                "{origin}"
            );
        }
        assert_eq!(
            check_names(
                &c,
                &headers(Some("localhost:443"), Some("https://localhost:443")),
                true
            ),
            None
        );
        assert!(check_names(
            &c,
            &headers(Some("localhost:80"), Some("http://localhost:80")),
            true
        )
        .unwrap()
        .contains("https://localhost:80"));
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
    fn a_forwarded_address_is_believed_from_a_trusted_proxy_only() {
        let a = Accounts::new(config(), false).unwrap();
        let proxy: std::net::IpAddr = "10.9.9.9".parse().unwrap();
        let client: std::net::IpAddr = "192.0.2.7".parse().unwrap();
        let mut h = HeaderMap::new();
        h.insert(
            "x-forwarded-for",
            HeaderValue::from_static("203.0.113.5, 192.0.2.7"),
        );
        assert_eq!(
            a.client_address(proxy, &h),
            client,
            "the nearest untrusted hop"
        );
        let stranger: std::net::IpAddr = "198.51.100.1".parse().unwrap();
        assert_eq!(
            a.client_address(stranger, &h),
            stranger,
            "not from a trusted proxy"
        );
        h.insert(
            "x-forwarded-for",
            HeaderValue::from_static("not an address"),
        );
        assert_eq!(
            a.client_address(proxy, &h),
            proxy,
            "unparseable: the proxy's own"
        );
        assert_eq!(a.client_address(proxy, &HeaderMap::new()), proxy);
        h.insert(
            "x-forwarded-for",
            HeaderValue::from_static("192.0.2.7, 10.9.9.9"),
        );
        assert_eq!(a.client_address(proxy, &h), client, "trusted hops skipped");
    }

    #[test]
    fn tickets_are_bounded_per_user() {
        let a = Accounts::new(config(), false).unwrap();
        let mine: Vec<String> = (0..MAX_TICKETS_PER_USER)
            .map(|_| a.issue_ticket("ana").unwrap())
            .collect();
        assert!(a.issue_ticket("ana").is_none());
        assert!(
            a.issue_ticket("bo").is_some(),
            "another user's are their own"
        );
        a.tickets.lock().unwrap().remove(&mine[0]);
        assert!(
            a.issue_ticket("ana").is_some(),
            "a used ticket frees its place"
        );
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
