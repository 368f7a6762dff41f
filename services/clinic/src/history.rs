//! The patients' history: sessions stored as their summaries arrive, filled in from the
//! robots after the clinic was down, and the JSON API the dashboard's patient page reads.
//!
//! - `GET /api/patients`: the patients with sessions on robots the user may see.
//! - `GET /api/patients/{patient}/sessions`: their sessions, oldest first, with the plan, the
//!   outcome and the measures (per movement and for the session): the trends are these.
//! - `GET /api/sessions/{session}`: one session with the robot's whole summary.
//! - `GET /api/audit/commands`, `GET /api/audit/logins`: the audit trail (admins).

use std::sync::{Arc, Mutex};

use axum::extract::{Path, State};
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde_json::{json, Value};
use tracing::{info, warn};

use crate::config::Role;
use crate::dashboard::Clinic;
use crate::guard::{refuse, Access};
use crate::store::{Source, Store};

/// Stores a summary (live or filled in); a bad one is logged and dropped.
pub fn store(store: &Mutex<Store>, summary: &Value, source: Source) {
    let Ok(s) = store.lock() else { return };
    match s.store_summary(summary, source) {
        Ok(true) => info!(
            "stored session {} of robot `{}` ({source:?})",
            summary["session_id"].as_str().unwrap_or("?"),
            summary["robot_id"].as_str().unwrap_or("?")
        ),
        Ok(false) => {}
        Err(e) => warn!("a session summary not stored: {e}"),
    }
}

/// When a robot comes online (or is online as the clinic starts), asks it for the summaries
/// of every session it ran since it started, and stores those the clinic missed.
pub fn fill_in(
    session: zenoh::Session,
    store: Arc<Mutex<Store>>,
    state: Arc<Mutex<crate::dashboard::ClinicState>>,
    robot: String,
) {
    let _ = std::thread::Builder::new()
        .name("clinic-fill-in".into())
        .spawn(move || {
            let key = rehab_telemetry::wire::session_key(&robot, "*", "summary");
            let mut n = 0;
            for (key, payload) in crate::dashboard::query_all(&session, &key) {
                if key.ends_with("/latest/summary") {
                    continue;
                }
                match serde_json::from_slice::<Value>(&payload) {
                    Ok(v) => {
                        n += 1;
                        self::store(&store, &v, Source::FilledIn);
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

fn db_error(e: impl std::fmt::Display) -> Response {
    refuse(
        StatusCode::INTERNAL_SERVER_ERROR,
        format!("the database failed: {e}"),
    )
}

/// The robots a user may see among those a query returned.
fn visible(access: &Access) -> Option<Vec<String>> {
    match access.0.role == Role::Admin || access.0.robots.iter().any(|r| r == "*") {
        true => None,
        false => Some(access.0.robots.clone()),
    }
}

pub async fn patients(State(c): State<Arc<Clinic>>, access: Access) -> Response {
    let Ok(s) = c.store.lock() else {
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

pub async fn patient_sessions(
    State(c): State<Arc<Clinic>>,
    access: Access,
    Path(patient): Path<String>,
) -> Response {
    if rehab_common::config::validate_identifier_str(&patient).is_err() {
        return refuse(
            StatusCode::BAD_REQUEST,
            format!("{patient:?} is not a patient id"),
        );
    }
    let Ok(s) = c.store.lock() else {
        return db_error("poisoned");
    };
    match s.patient_sessions(&patient) {
        Ok(list) => Json(
            list.into_iter()
                .filter(|x| access.0.may_see(&x.robot_id))
                .collect::<Vec<_>>(),
        )
        .into_response(),
        Err(e) => db_error(e),
    }
}

pub async fn session(
    State(c): State<Arc<Clinic>>,
    access: Access,
    Path(id): Path<String>,
) -> Response {
    let Ok(s) = c.store.lock() else {
        return db_error("poisoned");
    };
    match (s.session(&id), s.summary(&id)) {
        (Ok(Some(row)), Ok(summary)) => match access.robot(&row.robot_id) {
            Ok(()) => Json(json!({"session": row, "summary": summary})).into_response(),
            Err(r) => r,
        },
        (Ok(None), _) => refuse(
            StatusCode::NOT_FOUND,
            format!("no session {id:?} is stored"),
        ),
        (Err(e), _) | (_, Err(e)) => db_error(e),
    }
}

pub async fn audit_logins(State(c): State<Arc<Clinic>>, access: Access) -> Response {
    if let Err(r) = access.admin("the audit trail is for admins") {
        return r;
    }
    let Ok(s) = c.store.lock() else {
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

pub async fn audit_commands(State(c): State<Arc<Clinic>>, access: Access) -> Response {
    if let Err(r) = access.admin("the audit trail is for admins") {
        return r;
    }
    let Ok(s) = c.store.lock() else {
        return db_error("poisoned");
    };
    match s.commands(1000) {
        Ok(list) => Json(list).into_response(),
        Err(e) => db_error(e),
    }
}
