//! The patients' history: sessions stored as their summaries arrive, filled in from the
//! robots after the clinic was down, and the JSON API the dashboard's patient page reads.
//!
//! - `GET /api/patients`: the patients with sessions on robots the user may see.
//! - `GET /api/patients/{patient}/sessions`: their sessions, oldest first, with the plan, the
//!   outcome and the measures (per movement and for the session): the trends are these.
//! - `GET /api/sessions/{session}`: one session with the robot's whole summary; a session on a
//!   robot the user may not see is answered as one that does not exist (404).
//! - `GET /api/audit/commands`, `GET /api/audit/logins`: the audit trail (admins).
//!
//! A session belongs to the robot its Zenoh key names, and the robot PC's file paths
//! (its output directory, the recording's path) are shown to admins only ([`for_user`]).

use std::sync::{Arc, Mutex};

use axum::extract::{Path, State};
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde_json::{json, Value};
use tracing::{info, warn};

use crate::guard::{refuse, Access};
use crate::state::Clinic;
use crate::store::{Source, Store};
use crate::users::Role;

/// Stores a summary (live or filled in) of `robot`'s session `session`, as its key named
/// them; a bad one, or one whose ids are not its key's, is logged and dropped. Returns
/// whether it was refused.
pub fn store(
    store: &Mutex<Store>,
    robot: &str,
    session: &str,
    summary: &Value,
    source: Source,
) -> bool {
    let Ok(mut s) = store.lock() else { return true };
    match s.store_summary(robot, session, summary, source) {
        Ok(true) if s.availability().pending > 0 => {
            info!("session {session} of robot `{robot}` queued ({source:?}): the history is unavailable");
            false
        }
        Ok(true) => {
            info!("stored session {session} of robot `{robot}` ({source:?})");
            false
        }
        Ok(false) => false,
        Err(e) => {
            warn!("a session summary on robot `{robot}`'s key not stored: {e}");
            true
        }
    }
}

/// The keys of a summary that hold the robot PC's file paths: its output directory, the
/// recording's path, and the files a launch recovered (each a `from` and a `to` path).
const PATH_KEYS: &[&str] = &["out_dir", "path", "recovered", "summary_json"];

/// What `user` may see of a robot's summary or description: admins all of it; everyone else
/// without the robot PC's file paths (wherever they are nested).
pub fn for_user(v: &Value, user: &crate::users::User) -> Value {
    match user.role {
        Role::Admin => v.clone(),
        Role::Viewer | Role::Therapist => without_paths(v),
    }
}

fn without_paths(v: &Value) -> Value {
    match v {
        Value::Object(m) => Value::Object(
            m.iter()
                .filter(|(k, _)| !PATH_KEYS.contains(&k.as_str()))
                .map(|(k, x)| (k.clone(), without_paths(x)))
                .collect(),
        ),
        Value::Array(a) => Value::Array(a.iter().map(without_paths).collect()),
        other => other.clone(),
    }
}

/// When a robot comes online (or is online as the clinic starts), asks it for the summaries
/// of every session it ran since it started, and stores those the clinic missed.
pub fn fill_in(
    session: zenoh::Session,
    store: Arc<Mutex<Store>>,
    state: Arc<Mutex<crate::state::ClinicState>>,
    robot: String,
) {
    let _ = std::thread::Builder::new()
        .name("clinic-fill-in".into())
        .spawn(move || {
            let key = rehab_telemetry::wire::session_key(&robot, "*", "summary");
            let mut n = 0;
            for (key, payload) in crate::state::query_all(&session, &key) {
                // The reply's key names the robot and session (the router lets only that
                // robot answer under it); another robot's reply is not this robot's.
                let Some((r, sid, "summary")) = crate::state::parse_session_key(&key) else {
                    continue;
                };
                if r != robot || sid == "latest" {
                    continue;
                }
                match serde_json::from_slice::<Value>(&payload) {
                    Ok(v) => {
                        n += 1;
                        self::store(&store, r, sid, &v, Source::FilledIn);
                    }
                    Err(e) => warn!("robot `{robot}`: a summary that is not JSON ({e})"),
                }
            }
            info!("robot `{robot}`: {n} session summaries checked against the history");
            if let Ok(mut st) = state.lock() {
                st.robot(&robot).summaries_checked = Some(n);
                st.bump();
            }
        });
}

fn db_error(e: impl std::fmt::Display + std::any::Any) -> Response {
    let away = (&e as &dyn std::any::Any)
        .downcast_ref::<crate::store::sql::DbError>()
        .is_some_and(|e| e.unavailable);
    match away {
        true => refuse(
            StatusCode::SERVICE_UNAVAILABLE,
            format!("the history is unavailable: the database does not answer ({e}); the live view and commands work, and what the clinic must store waits for it"),
        ),
        false => refuse(
            StatusCode::INTERNAL_SERVER_ERROR,
            format!("the database failed: {e}"),
        ),
    }
}

/// `GET /api/history/status` (any login): whether the history answers, and the writes
/// waiting for it.
pub async fn status(State(c): State<Arc<Clinic>>, _access: Access) -> Response {
    match c.store.lock() {
        Ok(s) => Json(s.availability()).into_response(),
        Err(_) => db_error("poisoned"),
    }
}

/// While the database is away or writes wait for it: every second, ask it and write what
/// waits, in order.
pub fn keep_draining(store: Arc<Mutex<Store>>) -> std::io::Result<()> {
    std::thread::Builder::new()
        .name("history-drain".into())
        .spawn(move || loop {
            std::thread::sleep(std::time::Duration::from_secs(1));
            let Ok(mut s) = store.lock() else { return };
            let a = s.availability();
            if !a.available || a.pending > 0 {
                let now = s.probe_and_drain();
                if a.pending > 0 && now.pending == 0 {
                    info!("the local queue is drained: {} write(s) stored", a.pending);
                }
            }
        })
        .map(|_| ())
}

/// The robots a user may see among those a query returned.
fn visible(access: &Access) -> Option<Vec<String>> {
    match access.0.role == Role::Admin || access.0.robots.iter().any(|r| r == "*") {
        true => None,
        false => Some(access.0.robots.clone()),
    }
}

/// `GET /api/patients`: the patients of the robots the user may see, with their sessions'
/// count and last start.
pub async fn patients(State(c): State<Arc<Clinic>>, access: Access) -> Response {
    let Ok(mut s) = c.store.lock() else {
        return db_error("poisoned");
    };
    match s.patients(visible(&access).as_deref()) {
        Ok(list) => Json(
            list.into_iter()
                .map(
                    |(p, n, last)| json!({"patient_id": p, "sessions": n, "last_started_ms": last}),
                )
                .collect::<Vec<_>>(),
        )
        .into_response(),
        Err(e) => db_error(e),
    }
}

/// `GET /api/patients/{patient}/sessions`: a patient's sessions on the robots the user may see.
pub async fn patient_sessions(
    State(c): State<Arc<Clinic>>,
    access: Access,
    Path(patient): Path<String>,
) -> Response {
    if rehab_wire::check::validate_identifier_str(&patient).is_err() {
        return refuse(
            StatusCode::BAD_REQUEST,
            format!("{patient:?} is not a patient id"),
        );
    }
    let Ok(mut s) = c.store.lock() else {
        return db_error("poisoned");
    };
    match s.patient_sessions(&patient) {
        Ok(list) => Json(
            list.into_iter()
                .filter(|x| access.0.may_see(&x.robot_id))
                .map(|x| shown(x, &access))
                .collect::<Vec<_>>(),
        )
        .into_response(),
        Err(e) => db_error(e),
    }
}

/// A stored session as this user may see it: the recording's path for admins only.
fn shown(mut x: crate::store::StoredSession, access: &Access) -> crate::store::StoredSession {
    if access.0.role != Role::Admin {
        x.recording = None;
    }
    x
}

/// `GET /api/sessions/{session}`: one stored session, if the user may see its robot.
pub async fn session(
    State(c): State<Arc<Clinic>>,
    access: Access,
    Path(id): Path<String>,
) -> Response {
    if crate::store::validate_session_id(&id).is_err() {
        return refuse(StatusCode::BAD_REQUEST, "that is not a session id");
    }
    let Ok(mut s) = c.store.lock() else {
        return db_error("poisoned");
    };
    // Another robot's session is answered as none: a 403 would confirm that it exists.
    let row = match s.sessions_with_id(&id) {
        Ok(rows) => rows.into_iter().find(|r| access.0.may_see(&r.robot_id)),
        Err(e) => return db_error(e),
    };
    let Some(row) = row else {
        return refuse(
            StatusCode::NOT_FOUND,
            format!("no session {id:?} is stored on a robot you may see"),
        );
    };
    match s.summary(&row.robot_id, &id) {
        Ok(summary) => {
            let summary = summary.map(|v| for_user(&v, &access.0));
            Json(json!({"session": shown(row, &access), "summary": summary})).into_response()
        }
        Err(e) => db_error(e),
    }
}

/// `GET /api/audit/logins`: the login attempts (admins only).
pub async fn audit_logins(State(c): State<Arc<Clinic>>, access: Access) -> Response {
    if let Err(r) = access.admin("the audit trail is for admins") {
        return r;
    }
    let Ok(mut s) = c.store.lock() else {
        return db_error("poisoned");
    };
    match s.logins() {
        Ok(list) => Json(
            list.into_iter()
                .map(|(user, outcome)| json!({"user": user, "outcome": outcome}))
                .collect::<Vec<_>>(),
        )
        .into_response(),
        Err(e) => db_error(e),
    }
}

/// `GET /api/audit/commands`: the commands and the robots' answers (admins only).
pub async fn audit_commands(State(c): State<Arc<Clinic>>, access: Access) -> Response {
    if let Err(r) = access.admin("the audit trail is for admins") {
        return r;
    }
    let Ok(mut s) = c.store.lock() else {
        return db_error("poisoned");
    };
    match s.commands(1000) {
        Ok(list) => Json(list).into_response(),
        Err(e) => db_error(e),
    }
}
