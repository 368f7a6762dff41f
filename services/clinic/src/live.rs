//! The dashboard's live link (TELEOP.md T6): a WebSocket per robot page,
//! `GET /api/robots/<robot>/live`, for a logged-in user who may see the robot. The clinic
//! pushes the robot's view ([`crate::view::ViewUpdate`], what `…/view?since=` answers)
//! every [`PUSH_PERIOD`] whether or not anything changed — its silence is how the page knows
//! the link is down — and answers pings for the round trip. A user who may guide the arm
//! acquires a lease, drags targets, ends the stream and releases over the same socket; the
//! clinic relays them to the robot as [`crate::foxglove::relay`] does for Foxglove (the
//! dashboard ingress in the attachment). A closed socket ends the stream and releases the
//! lease: the robot holds, then hands back.

use std::sync::Arc;
use std::time::Duration;

use axum::extract::ws::{Message, WebSocket, WebSocketUpgrade};
use axum::extract::{Path, State};
use axum::response::Response;
use rehab_telemetry::teleop::{json, TeleopType};
use rehab_wire::teleop::source;
use serde_json::{json as value, Value};

use crate::foxglove::publish::{may_teleoperate, Relay, Status};
use crate::foxglove::relay::Relayer;
use crate::guard::Access;
use crate::state::Clinic;
use crate::users::User;

/// The view is pushed this often (30 Hz).
pub const PUSH_PERIOD: Duration = Duration::from_millis(33);
/// A client message longer than this is refused by the socket.
pub const MAX_LIVE_MESSAGE_BYTES: usize = 1024;

/// `GET /api/robots/<robot>/live`: the upgrade, for a user who may see the robot.
pub async fn upgrade(
    State(clinic): State<Arc<Clinic>>,
    access: Access,
    Path(robot): Path<String>,
    ws: WebSocketUpgrade,
) -> Response {
    if let Err(r) = access.robot(&robot) {
        return r;
    }
    let user = access.0.clone();
    ws.max_message_size(MAX_LIVE_MESSAGE_BYTES)
        .max_frame_size(MAX_LIVE_MESSAGE_BYTES)
        .on_upgrade(move |socket| serve(socket, clinic, robot, user))
}

/// One page's guidance: the robot, its relayer, whether this page holds the lease.
struct Guide {
    robot: String,
    user: User,
    relayer: Relayer,
    leased: bool,
}

impl Guide {
    /// A client's message; the replies to send.
    async fn on_text(&mut self, text: &str) -> Vec<Value> {
        let Ok(m) = serde_json::from_str::<Value>(text) else {
            return vec![Status::error("not JSON".into()).to_json()];
        };
        let op = m["op"].as_str().unwrap_or("");
        if op == "ping" {
            return vec![value!({"op": "pong", "t": m["t"]})];
        }
        if !may_teleoperate(&self.user) {
            let why = format!(
                "user {} ({}) may not guide a robot",
                self.user.name,
                self.user.role.name()
            );
            return vec![Status::error(why).to_json()];
        }
        let statuses = match op {
            "acquire" => self.acquire(&m).await,
            "target" => self.target(&m).await,
            "end" => {
                self.relayer
                    .end(std::slice::from_ref(&self.robot), &[])
                    .await;
                Vec::new()
            }
            "release" => self.release().await,
            _ => vec![Status::error(format!(
                "op {:?} is not ping, acquire, target, end or release",
                crate::store::excerpt(op, 40)
            ))],
        };
        statuses.iter().map(Status::to_json).collect()
    }

    async fn acquire(&mut self, m: &Value) -> Vec<Status> {
        let mode = match m["mode"].as_str() {
            Some("overlay") => "overlay",
            _ => "replace",
        };
        let statuses = self
            .relayer
            .take_leases_in(std::slice::from_ref(&self.robot), mode)
            .await;
        self.leased = self.relayer.holds(&self.robot);
        statuses
    }

    async fn target(&mut self, m: &Value) -> Vec<Status> {
        let (Some(x), Some(y)) = (m["x"].as_f64(), m["y"].as_f64()) else {
            return vec![Status::error("a target needs numbers x and y (m)".into())];
        };
        let point = value!({"header": {"frame_id": format!("{}/base_link", self.robot)}, "point": {"x": x, "y": y}});
        let cdr = match json::to_cdr(TeleopType::PointStamped, &point) {
            Ok(c) => c,
            Err(e) => return vec![Status::error(e)],
        };
        let relay = Relay {
            robot: self.robot.clone(),
            ty: TeleopType::PointStamped,
            cdr,
        };
        self.relayer
            .send(&relay, rehab_telemetry::now_ns())
            .await
            .into_iter()
            .collect()
    }

    async fn release(&mut self) -> Vec<Status> {
        let robot = std::slice::from_ref(&self.robot);
        self.relayer.end(robot, robot).await;
        let was = std::mem::take(&mut self.leased);
        vec![Status::info(if was {
            format!("released the lease on {}", self.robot)
        } else {
            "no lease to release".into()
        })]
    }
}

/// The robot's view since `since`, as the page's `view` message; the new version.
fn view_message(clinic: &Clinic, robot: &str, since: u64, user: &User) -> Option<(Message, u64)> {
    let u = crate::view::view_update(clinic, robot, since, user).ok()?;
    let version = u.version;
    let mut v = serde_json::to_value(&u).ok()?;
    v["op"] = value!("view");
    Some((Message::Text(v.to_string().into()), version))
}

async fn serve(mut socket: WebSocket, clinic: Arc<Clinic>, robot: String, user: User) {
    let relayer = Relayer::new(
        clinic.session.clone(),
        clinic.command_timeout,
        user.clone(),
        source::DASHBOARD,
    );
    let mut guide = Guide {
        robot,
        user,
        relayer,
        leased: false,
    };
    let mut push = tokio::time::interval(PUSH_PERIOD);
    push.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let mut renew = tokio::time::interval(Duration::from_millis(400));
    let mut since = 0;
    let mut refusals = guide.relayer.take_refusals();
    loop {
        let replies = tokio::select! {
            Some(refused) = refusals.recv() => vec![Message::Text(refused.to_json().to_string().into())],
            _ = push.tick() => match view_message(&clinic, &guide.robot, since, &guide.user) {
                Some((m, version)) => {
                    since = version;
                    vec![m]
                }
                None => Vec::new(),
            },
            _ = renew.tick() => {
                guide.relayer.renew();
                Vec::new()
            }
            incoming = socket.recv() => match incoming {
                Some(Ok(Message::Text(t))) => guide.on_text(t.as_str()).await.into_iter().map(|v| Message::Text(v.to_string().into())).collect(),
                Some(Ok(Message::Close(_))) | None | Some(Err(_)) => break,
                Some(Ok(_)) => Vec::new(),
            },
        };
        let mut gone = false;
        for m in replies {
            gone = gone || socket.send(m).await.is_err();
        }
        if gone {
            break;
        }
    }
    // The page is gone: its stream ends and its lease goes (the robot holds, then hands back).
    let robot = std::slice::from_ref(&guide.robot);
    guide.relayer.end(robot, robot).await;
}
