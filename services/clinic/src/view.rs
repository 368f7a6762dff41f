//! A robot's view as the dashboard receives it: what changed after a version, redacted for the
//! user (`GET /api/robots/<robot>/view?since=`, and the live link's `view` message,
//! [`crate::live`]).

use axum::http::StatusCode;
use serde::Serialize;
use serde_json::Value;

use crate::state::{Clinic, Point};

/// What changed of one robot's view.
#[derive(Serialize)]
pub(crate) struct ViewUpdate {
    robot_id: String,
    /// The clinic state's version it is complete to.
    pub(crate) version: u64,
    online: bool,
    info: Option<Value>,
    session_id: Option<String>,
    /// New points since the browser's version, by tick.
    points: Vec<Point>,
    events: Vec<Value>,
    metrics: Option<Value>,
    summary: Option<Value>,
    frames_received: u64,
    frames_missing: u64,
    frames_from_history: u64,
    frames_rejected: u64,
    summaries_refused: u64,
    samples_received: u64,
}

/// What changed of a robot's view after version `since`, redacted for `user` (who may see the
/// robot: the caller checked): the answer of `…/view` and the live link's `view` message.
pub(crate) fn view_update(
    c: &Clinic,
    robot: &str,
    since: u64,
    user: &crate::users::User,
) -> Result<ViewUpdate, (StatusCode, String)> {
    let Ok(st) = c.state.lock() else {
        return Err((StatusCode::INTERNAL_SERVER_ERROR, "state poisoned".into()));
    };
    let Some(r) = st.robots.get(robot) else {
        return Err((
            StatusCode::NOT_FOUND,
            format!("no robot `{robot}` has been seen"),
        ));
    };
    let redact = |v: &Option<Value>| v.as_ref().map(|v| crate::history::for_user(v, user));
    Ok(ViewUpdate {
        robot_id: robot.to_string(),
        version: st.version,
        online: r.online,
        info: redact(&r.info),
        session_id: r.session_id.clone(),
        points: r
            .points
            .values()
            .filter(|(v, _)| *v > since)
            .map(|(_, p)| *p)
            .collect(),
        events: r
            .events
            .iter()
            .filter(|(v, _)| *v > since)
            .map(|(_, e)| e.clone())
            .collect(),
        metrics: r.metrics.clone(),
        summary: redact(&r.summary),
        frames_received: r.gaps.received,
        frames_missing: r.gaps.missing,
        frames_from_history: r.history_frames,
        frames_rejected: r.rejected_frames,
        summaries_refused: r.refused_summaries,
        samples_received: r.samples,
    })
}
