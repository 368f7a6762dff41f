//! `rehab clinic serve`: the clinic service. A Zenoh session (a client of the clinic's router
//! or of a robot, or itself the router when its config says `mode: "router"`) follows every
//! robot it may see, and an HTTP server of its own serves the browser dashboard.
//!
//! - Robots online come from liveliness (`rehab/*/alive`, with history), their description and
//!   state from `rehab/<robot>/info`, refreshed twice a second.
//! - Frames, events, metrics and summaries come from one subscriber on `rehab/*/session/**`,
//!   drained by a thread into [`ClinicState`]. Frames are checked for sequence gaps; a session
//!   first seen mid-way is completed from the robot's `…/history` queryable.
//! - The dashboard (static files embedded in the binary: nothing from a CDN) polls
//!   `GET /api/robots` and `GET /api/robots/{robot}/view?since=<version>`, which returns what
//!   changed since the browser's last poll, and sends commands with
//!   `POST /api/robots/{robot}/cmd`, forwarded as a Zenoh query on `rehab/<robot>/cmd` with the
//!   clinic session's credentials (the router's access control decides).
//! - The live view for Foxglove: `ws://<address>/foxglove` (`crate::foxglove`).
//! - Every request passes [`crate::guard`] (Host, Origin, security headers); every API call
//!   needs a login, and shows and commands only the robots the user may see. Commands are
//!   checked against the user's role and audited with the robot's answer.
//! - Each session summary is stored in the history ([`crate::history`]).

use std::net::SocketAddr;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{anyhow, Context};
use axum::extract::{Path, Query, State};
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use rehab_telemetry::wire::{command_key, info_key, session_key, Frame};
use rehab_wire::commands::ClinicianCommand;
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};
use tracing::{info, warn};

use crate::guard::{refuse, Access};
use crate::state::{parse_session_key, query_all};
pub use crate::state::{
    Clinic, ClinicState, ClinicStats, Point, RobotView, DECIMATION, MAX_EVENTS, MAX_POINTS,
};
use zenoh::handlers::FifoChannel;
use zenoh::sample::SampleKind;
use zenoh::Wait;

/// Opens the Zenoh side and starts the threads that feed the state and the history.
pub fn start(
    config: zenoh::Config,
    store: crate::store::Store,
    accounts: crate::guard::Accounts,
) -> anyhow::Result<Arc<Clinic>> {
    let store = Arc::new(Mutex::new(store));
    let accounts = accounts.with_store(store.clone());
    crate::history::keep_draining(store.clone())?;
    let session = zenoh::open(config).wait().map_err(|e| {
        anyhow!(
            "cannot open the clinic's Zenoh session: {}",
            rehab_telemetry::explain_open_error(&e)
        )
    })?;
    let state = Arc::new(Mutex::new(ClinicState::default()));
    let alive = session
        .liveliness()
        .declare_subscriber("rehab/*/alive")
        .history(true)
        .with(FifoChannel::new(1024))
        .wait()
        .map_err(|e| anyhow!("liveliness subscriber: {e}"))?;
    let data = session
        .declare_subscriber("rehab/*/session/**")
        .with(FifoChannel::new(65_536))
        .wait()
        .map_err(|e| anyhow!("session subscriber: {e}"))?;
    let (s, zs, db) = (state.clone(), session.clone(), store.clone());
    std::thread::Builder::new()
        .name("clinic-alive".into())
        .spawn(move || {
            while let Ok(sample) = alive.recv() {
                if let Some(robot) = follow_liveliness(&s, &sample) {
                    crate::history::fill_in(zs.clone(), db.clone(), s.clone(), robot);
                }
            }
        })?;
    let foxglove = Arc::new(crate::foxglove::Hub::default());
    let (s, zs, fx, db) = (
        state.clone(),
        session.clone(),
        foxglove.clone(),
        store.clone(),
    );
    std::thread::Builder::new()
        .name("clinic-data".into())
        .spawn(move || {
            while let Ok(sample) = data.recv() {
                take_session_sample(&zs, &s, &fx, &db, &sample);
            }
        })?;
    let (s, zs) = (state.clone(), session.clone());
    std::thread::Builder::new()
        .name("clinic-info".into())
        .spawn(move || refresh_info(&zs, &s))?;
    Ok(Arc::new(Clinic {
        state,
        store,
        accounts,
        session,
        command_timeout: Duration::from_secs(3),
        foxglove,
    }))
}

/// A robot came online or went away; returns the robot that came online.
fn follow_liveliness(state: &Mutex<ClinicState>, sample: &zenoh::sample::Sample) -> Option<String> {
    let key = sample.key_expr().as_str();
    let robot = key
        .strip_prefix("rehab/")
        .and_then(|k| k.split('/').next())?;
    if let Err(e) = rehab_wire::check::validate_identifier_str(robot) {
        warn!(
            "a liveliness token on {:?} ignored: its robot id {e}",
            crate::store::excerpt(key, 80)
        );
        return None;
    }
    let online = sample.kind() == SampleKind::Put;
    info!(
        "robot `{robot}` {}",
        if online { "online" } else { "offline" }
    );
    if let Ok(mut st) = state.lock() {
        st.alive(robot, online);
    }
    online.then(|| robot.to_string())
}

/// A frame or a JSON message of a session; a frame whose ids do not match its key, or that
/// does not decode, is rejected and counted.
fn take_session_sample(
    session: &zenoh::Session,
    state: &Arc<Mutex<ClinicState>>,
    foxglove: &crate::foxglove::Hub,
    store: &Mutex<crate::store::Store>,
    sample: &zenoh::sample::Sample,
) {
    let arrival_ns = rehab_telemetry::now_ns();
    let key = sample.key_expr().as_str().to_string();
    let Some((robot, sid, what)) = parse_session_key(&key) else {
        warn!(
            "a sample on {:?} ignored: not a robot's session key",
            crate::store::excerpt(&key, 120)
        );
        return;
    };
    let bytes = sample.payload().to_bytes();
    if what != "frames" {
        match serde_json::from_slice::<Value>(&bytes) {
            Ok(v) => {
                if what == "summary" && sid != "latest" {
                    let refused =
                        crate::history::store(store, robot, sid, &v, crate::store::Source::Live);
                    if refused {
                        if let Ok(mut st) = state.lock() {
                            st.robot(robot).refused_summaries += 1;
                        }
                        return;
                    }
                }
                foxglove.event(robot, what, &v);
                if let Ok(mut st) = state.lock() {
                    st.message(robot, sid, what, v);
                }
            }
            Err(e) => warn!("rejected a message on {key}: not JSON ({e})"),
        }
        return;
    }
    let rejected = match Frame::decode(&bytes) {
        Ok(f) if f.robot_id == robot && f.session_id == sid => {
            foxglove.frame(&f);
            let fetch = state
                .lock()
                .map(|mut st| st.take_frame(f, false, arrival_ns))
                .unwrap_or(false);
            if fetch {
                fetch_history(
                    session.clone(),
                    state.clone(),
                    robot.to_string(),
                    sid.to_string(),
                );
            }
            return;
        }
        Ok(_) => "its robot or session id does not match its key".to_string(),
        Err(e) => e,
    };
    warn!("rejected a frame on {key}: {rejected}");
    if let Ok(mut st) = state.lock() {
        st.robot(robot).rejected_frames += 1;
    }
}

/// Twice a second, each online robot's description, until the session closes.
fn refresh_info(session: &zenoh::Session, state: &Mutex<ClinicState>) {
    loop {
        let online: Vec<String> = match state.lock() {
            Ok(st) => st
                .robots
                .iter()
                .filter(|(_, r)| r.online)
                .map(|(id, _)| id.clone())
                .collect(),
            Err(_) => return,
        };
        for robot in online {
            if let Some(v) = crate::state::query_json(
                session,
                &info_key(&robot),
                None,
                Duration::from_millis(500),
            ) {
                if let Ok(mut st) = state.lock() {
                    st.robot(&robot).info = Some(v);
                    st.bump();
                }
            }
        }
        std::thread::sleep(Duration::from_millis(500));
        if session.is_closed() {
            return;
        }
    }
}

/// Fills in what a dashboard that joined late missed, from the robot's history queryable.
fn fetch_history(
    session: zenoh::Session,
    state: Arc<Mutex<ClinicState>>,
    robot: String,
    sid: String,
) {
    let _ = std::thread::Builder::new()
        .name("clinic-history".into())
        .spawn(move || {
            let mut n = 0;
            for (_, payload) in query_all(&session, &session_key(&robot, &sid, "history")) {
                if let Ok(f) = Frame::decode(&payload) {
                    n += 1;
                    if let Ok(mut st) = state.lock() {
                        st.take_frame(f, true, 0);
                    }
                }
            }
            info!("robot `{robot}` session {sid}: {n} earlier frames from its history");
        });
}

#[derive(Serialize)]
struct RobotSummary {
    robot_id: String,
    online: bool,
    session_id: Option<String>,
    info: Option<Value>,
    summaries_checked: Option<u64>,
}

async fn robots(State(c): State<Arc<Clinic>>, access: Access) -> Json<Vec<RobotSummary>> {
    let st = c.state.lock().map_err(|_| ()).ok();
    Json(
        st.map(|st| {
            st.robots
                .iter()
                .filter(|(id, _)| access.0.may_see(id))
                .map(|(id, r)| RobotSummary {
                    robot_id: id.clone(),
                    online: r.online,
                    session_id: r.session_id.clone(),
                    info: r
                        .info
                        .as_ref()
                        .map(|v| crate::history::for_user(v, &access.0)),
                    summaries_checked: r.summaries_checked,
                })
                .collect()
        })
        .unwrap_or_default(),
    )
}

#[derive(Deserialize)]
struct StatsQuery {
    #[serde(default)]
    reset: bool,
}

/// `GET /api/stats[?reset=true]` (admins): what the clinic took in since the last reset, and
/// how many robots are online.
async fn stats(
    State(c): State<Arc<Clinic>>,
    access: Access,
    Query(q): Query<StatsQuery>,
) -> Response {
    if let Err(r) = access.admin("the service's statistics are for admins") {
        return r;
    }
    let Ok(mut st) = c.state.lock() else {
        return refuse(StatusCode::INTERNAL_SERVER_ERROR, "state poisoned");
    };
    let mut v = st.stats.report();
    v["robots_online"] = json!(st.robots.values().filter(|r| r.online).count());
    if q.reset {
        st.stats = ClinicStats::default();
    }
    Json(v).into_response()
}

#[derive(Deserialize)]
struct Since {
    #[serde(default)]
    since: u64,
}

async fn view(
    State(c): State<Arc<Clinic>>,
    access: Access,
    Path(robot): Path<String>,
    Query(q): Query<Since>,
) -> Response {
    if let Err(r) = access.robot(&robot) {
        return r;
    }
    match crate::view::view_update(&c, &robot, q.since, &access.0) {
        Ok(u) => Json(u).into_response(),
        Err((status, why)) => (status, why).into_response(),
    }
}

/// The largest command body read (the robot reads at most 4 KiB of a command).
pub const COMMAND_BODY_LIMIT: usize = 16 * 1024;

/// The most of a command's body the audit keeps (a refused body is kept as an excerpt).
pub const AUDIT_EXCERPT_CHARS: usize = 256;

/// Forwards a command as a Zenoh query and returns the robot's answer, if the clinic can
/// parse it and the user's role may send it to this robot; audited either way (a body that is
/// not a command as an excerpt of [`AUDIT_EXCERPT_CHARS`]). No answer in time is a 504 naming
/// the likely causes (a denied query vanishes silently).
async fn command(
    State(c): State<Arc<Clinic>>,
    access: Access,
    Path(robot): Path<String>,
    headers: axum::http::HeaderMap,
    body: String,
) -> Response {
    if let Err(r) = crate::guard::require_json(&headers) {
        return r;
    }
    if rehab_wire::check::validate_identifier_str(&robot).is_err() {
        return refuse(
            StatusCode::BAD_REQUEST,
            format!("`{robot}` is not a robot id"),
        );
    }
    if let Err(r) = access.robot(&robot) {
        return r;
    }
    let user = &access.0;
    // The clinic parses with the robot's own parser: what it cannot parse, the robot would
    // refuse, and its role could not be checked. It is never forwarded.
    let parsed = ClinicianCommand::parse(body.as_bytes());
    let audited = match &parsed {
        Ok(_) => serde_json::from_str::<Value>(&body).unwrap_or(Value::Null),
        Err(_) => json!({"unparsed_excerpt": crate::store::excerpt(&body, AUDIT_EXCERPT_CHARS),
                          "bytes": body.len()}),
    };
    let audit = |accepted: bool, answer: &Value| {
        if let Ok(mut s) = c.store.lock() {
            if let Err(e) = s.audit_command(
                &user.name,
                user.role.name(),
                &robot,
                &audited,
                accepted,
                answer,
            ) {
                warn!("a command not audited: {e}");
            }
        }
    };
    // The robot judges the command against its state too; here the role is checked.
    let cmd = match parsed {
        Ok(cmd) => cmd,
        Err(e) => {
            let why = format!(
                "not a command: {}",
                crate::store::excerpt(&e.to_string(), 200)
            );
            audit(false, &json!({"reason": why}));
            return refuse(StatusCode::BAD_REQUEST, why);
        }
    };
    if !crate::auth::permits(user.role, &cmd) {
        let why = format!(
            "user {} ({}) may not send this command",
            user.name,
            user.role.name()
        );
        audit(false, &json!({"reason": why}));
        return refuse(StatusCode::FORBIDDEN, why);
    }
    let body = crate::auth::named_by_login(cmd, &user.name, user.role).unwrap_or(body);
    let session = c.session.clone();
    let timeout = c.command_timeout;
    let key = command_key(&robot);
    let answer = tokio::task::spawn_blocking(move || {
        crate::state::query_json(&session, &key, Some(body), timeout)
    })
    .await
    .ok()
    .flatten();
    match answer {
        Some(v) => {
            audit(v["accepted"].as_bool().unwrap_or(false), &v);
            Json(v).into_response()
        }
        None => {
            let why = format!("no answer from robot `{robot}` within {} s: it is offline, or this clinic is not allowed to command it", timeout.as_secs_f64());
            audit(false, &json!({"reason": why}));
            refuse(StatusCode::GATEWAY_TIMEOUT, why)
        }
    }
}

const INDEX_HTML: &str = include_str!("../assets/index.html");
const APP_JS: &str = include_str!("../assets/app.js");
const STYLE_CSS: &str = include_str!("../assets/style.css");

fn asset(kind: &'static str, body: &'static str) -> Response {
    (
        [
            (header::CONTENT_TYPE, kind),
            (header::CACHE_CONTROL, "no-cache"),
        ],
        body,
    )
        .into_response()
}

/// The routes: the dashboard's files, the API, the Foxglove live view, every request through
/// the guard.
pub fn router(clinic: Arc<Clinic>) -> Router {
    Router::new()
        .route(
            "/",
            get(|| async { asset("text/html; charset=utf-8", INDEX_HTML) }),
        )
        .route(
            "/app.js",
            get(|| async { asset("text/javascript; charset=utf-8", APP_JS) }),
        )
        .route(
            "/style.css",
            get(|| async { asset("text/css; charset=utf-8", STYLE_CSS) }),
        )
        .route("/api/login", post(crate::guard::login))
        .route("/api/logout", post(crate::guard::logout))
        .route("/api/me", get(crate::guard::me))
        .route("/api/history/status", get(crate::history::status))
        .route("/api/foxglove", get(crate::guard::foxglove_link))
        .route("/api/robots", get(robots))
        .route("/api/stats", get(stats))
        .route("/api/robots/{robot}/view", get(view))
        .route("/api/robots/{robot}/live", get(crate::live::upgrade))
        .route(
            "/api/robots/{robot}/cmd",
            post(command).layer(axum::extract::DefaultBodyLimit::max(COMMAND_BODY_LIMIT)),
        )
        .route("/api/patients", get(crate::history::patients))
        .route(
            "/api/patients/{patient}/sessions",
            get(crate::history::patient_sessions),
        )
        .route("/api/sessions/{session}", get(crate::history::session))
        .route("/api/audit/commands", get(crate::history::audit_commands))
        .route("/api/audit/logins", get(crate::history::audit_logins))
        .route("/foxglove", get(crate::foxglove::upgrade))
        .layer(axum::middleware::from_fn_with_state(
            clinic.clone(),
            crate::guard::guard,
        ))
        .with_state(clinic)
}

/// Rate-limited logins counted since the last flush are written this often.
pub const REFUSED_LOGIN_FLUSH: Duration = Duration::from_secs(5);

/// How `rehab clinic serve` runs.
pub struct ServeOptions {
    /// The service's config.
    pub clinic: crate::config::ClinicConfig,
    /// The address it listens on.
    pub http: SocketAddr,
    /// Stop after this long (tests and benchmarks); absent: until Ctrl-C.
    pub seconds: Option<f64>,
    /// Development mode: the committed example accounts are allowed, on loopback only.
    pub development: bool,
}

/// Serves the dashboard until Ctrl-C (or `seconds`); prints the address it listens on.
pub fn serve(config: zenoh::Config, o: ServeOptions) -> anyhow::Result<()> {
    let (http, seconds) = (o.http, o.seconds);
    o.clinic
        .check_exposure(http, o.development)
        .map_err(|e| anyhow!("the clinic service will not start: {e}"))?;
    if o.development {
        warn!("DEVELOPMENT MODE: example accounts allowed, on loopback only");
    }
    // HTTPS when the config names a certificate: its cookies then carry Secure.
    let tls = match (&o.clinic.tls_cert_file, &o.clinic.tls_key_file) {
        (Some(c), Some(k)) => Some(crate::tls::acceptor(c, k)?),
        _ => None,
    };
    let at = o.clinic.database();
    let store = crate::store::Store::open_at(&at)?;
    match &at {
        crate::store::Location::Sqlite(path) => info!("history in {}", path.display()),
        crate::store::Location::Postgres { url, ca_file, .. } => info!(
            "history in PostgreSQL, {}{}",
            crate::store::postgres::without_password(url),
            if ca_file.is_some() { " over TLS" } else { "" }
        ),
    }
    let secure = o.clinic.secure_cookies || tls.is_some();
    let limits = crate::http::Limits {
        max_connections: o.clinic.max_connections,
        header_read_timeout: Duration::from_secs_f64(o.clinic.header_read_timeout_s),
    };
    let accounts = crate::guard::Accounts::new(o.clinic, secure)
        .context("cannot start the password checks")?;
    let clinic = start(config, store, accounts)?;
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .context("cannot start the HTTP runtime")?;
    let termination = crate::Termination::install()?;
    let app = router(clinic.clone());
    let session = clinic.session.clone();
    let flusher = clinic.clone();
    runtime.block_on(async move {
        let listener = tokio::net::TcpListener::bind(http)
            .await
            .with_context(|| format!("cannot listen on {http}"))?;
        let addr = listener.local_addr()?;
        announce(&session, addr, tls.is_some()).await;
        // Rate-limited logins reach the audit coalesced, every few seconds.
        tokio::spawn(async move {
            let mut every = tokio::time::interval(REFUSED_LOGIN_FLUSH);
            loop {
                every.tick().await;
                flusher.flush_refused_logins();
            }
        });
        let started = Instant::now();
        let shutdown = async move {
            while !termination.requested()
                && seconds.is_none_or(|s| started.elapsed().as_secs_f64() < s)
            {
                tokio::time::sleep(Duration::from_millis(50)).await;
            }
        };
        crate::http::serve(listener, tls, app, limits, shutdown).await;
        anyhow::Ok(())
    })?;
    clinic.flush_refused_logins();
    drop(runtime);
    let _ = clinic.session.close().wait();
    Ok(())
}

/// Prints the addresses (written, not printed: a closed stdout must not end the service).
async fn announce(session: &zenoh::Session, addr: SocketAddr, tls: bool) {
    use std::io::Write;
    let locators: Vec<String> = session
        .info()
        .locators()
        .await
        .iter()
        .map(|l| l.to_string())
        .collect();
    let (http, ws) = if tls {
        ("https", "wss")
    } else {
        ("http", "ws")
    };
    let mut out = std::io::stdout();
    let _ = writeln!(out, "zenoh locators: {}", locators.join(" "));
    let _ = writeln!(out, "dashboard at {http}://{addr}/");
    let _ = writeln!(out, "foxglove live view at {ws}://{addr}/foxglove");
    let _ = out.flush();
    info!("clinic dashboard at {http}://{addr}/");
}

/// Latency bookkeeping of the benchmark: per sample, arrival − the supervisor's handover.
pub fn sample_latencies_ns(frame: &Frame, arrival_ns: u64, out: &mut Vec<u64>) {
    for s in &frame.samples {
        if s.supervisor_ns > 0 {
            out.push(arrival_ns.saturating_sub(s.supervisor_ns));
        }
    }
}
