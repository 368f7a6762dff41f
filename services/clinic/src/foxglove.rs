//! The live view in Foxglove (or Lichtblick, or PlotJuggler's Foxglove-WebSocket client): the
//! Foxglove WebSocket protocol (`foxglove.websocket.v1`) at `ws://<dashboard>/foxglove`, fed
//! from the Zenoh frames of every robot the clinic follows. Each robot's samples appear on the
//! recording's channels and schemas (`rehab_recording::schema`: ros2msg + CDR), under the
//! robot's name — `/<robot>/joint_state`, `/<robot>/estimate`, `/<robot>/torque_command`,
//! `/<robot>/session/event` — with the fields a frame carries (the others are 0 live; the
//! recording has them all).
//!
//! The clinic's Zenoh side hands each message to a broadcast queue and never waits: a client
//! that falls more than [`BACKLOG`] messages behind loses the oldest (counted, logged), and
//! never slows the clinic or the other clients.

use std::sync::{Arc, Mutex};

use axum::extract::ws::{Message, WebSocket, WebSocketUpgrade};
use axum::extract::{Query, State};
use axum::response::Response;
use rehab_common::samples::{Estimate, JointState, TorqueCommand};
use rehab_recording::cdr::CdrRecord;
use rehab_recording::schema::{self, SessionEvent};
use rehab_telemetry::wire::{Frame, TelemetrySample};
use serde_json::{json, Value};
use tokio::sync::broadcast;
use tracing::{info, warn};

pub const SUBPROTOCOL: &str = "foxglove.websocket.v1";
/// Messages a client may fall behind before it loses the oldest (about 3 s of one robot at
/// 1 kHz, three channels).
pub const BACKLOG: usize = 8192;

/// One advertised channel.
#[derive(Debug, Clone)]
pub struct Channel {
    pub id: u32,
    /// The robot whose data it carries: only users who may see that robot get it.
    pub robot: String,
    pub topic: String,
    pub schema_name: &'static str,
    pub schema: String,
}

impl Channel {
    fn advertisement(&self) -> Value {
        json!({
            "id": self.id,
            "topic": self.topic,
            "encoding": schema::MESSAGE_ENCODING,
            "schemaName": self.schema_name,
            "schema": self.schema,
            "schemaEncoding": schema::SCHEMA_ENCODING,
        })
    }
}

#[derive(Debug, Clone)]
enum Live {
    Advertise(Channel),
    Message {
        channel: u32,
        time_ns: u64,
        data: Arc<Vec<u8>>,
    },
}

/// The channels and the queue every client reads.
pub struct Hub {
    tx: broadcast::Sender<Live>,
    channels: Mutex<Vec<Channel>>,
}

fn wall_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64)
}

impl Default for Hub {
    fn default() -> Self {
        Hub {
            tx: broadcast::channel(BACKLOG).0,
            channels: Mutex::new(Vec::new()),
        }
    }
}

impl Hub {
    /// The channel of `topic`, advertised to every client the first time it is used.
    fn channel(
        &self,
        robot: &str,
        topic: String,
        schema_name: &'static str,
        schema: fn() -> String,
    ) -> u32 {
        let Ok(mut chans) = self.channels.lock() else {
            return 0;
        };
        if let Some(c) = chans.iter().find(|c| c.topic == topic) {
            return c.id;
        }
        let c = Channel {
            id: chans.len() as u32 + 1,
            robot: robot.to_string(),
            topic,
            schema_name,
            schema: schema(),
        };
        let id = c.id;
        // Sent under the lock: a client that joins now sees it in its first advertise or here.
        let _ = self.tx.send(Live::Advertise(c.clone()));
        chans.push(c);
        id
    }

    fn send<T: CdrRecord>(&self, robot: &str, name: &str, v: &T, time_ns: u64) {
        if self.tx.receiver_count() == 0 {
            return;
        }
        let id = self.channel(robot, format!("/{robot}/{name}"), T::SCHEMA_NAME, T::schema);
        let _ = self.tx.send(Live::Message {
            channel: id,
            time_ns,
            data: Arc::new(v.encode()),
        });
    }

    /// A robot's frame: each sample on the three sample channels.
    pub fn frame(&self, f: &Frame) {
        if self.tx.receiver_count() == 0 {
            return;
        }
        let now = wall_ns();
        for s in &f.samples {
            let (js, est, cmd) = samples_of(s);
            self.send(&f.robot_id, "joint_state", &js, now);
            self.send(&f.robot_id, "estimate", &est, now);
            self.send(&f.robot_id, "torque_command", &cmd, now);
        }
    }

    /// A session's event or message (JSON), on the robot's event channel.
    pub fn event(&self, robot: &str, what: &str, body: &Value) {
        let ev = SessionEvent {
            tick: body["tick"].as_u64().unwrap_or(0),
            timestamp_ns: wall_ns(),
            kind: what.to_string(),
            text: body.to_string(),
        };
        self.send(robot, "session/event", &ev, ev.timestamp_ns);
    }

    fn snapshot(&self) -> (Vec<Channel>, broadcast::Receiver<Live>) {
        // Subscribe under the lock: nothing advertised between the snapshot and the queue.
        match self.channels.lock() {
            Ok(c) => (c.clone(), self.tx.subscribe()),
            Err(_) => (Vec::new(), self.tx.subscribe()),
        }
    }
}

/// A frame's sample as the recording's three samples (the fields a frame carries).
pub fn samples_of(s: &TelemetrySample) -> (JointState, Estimate, TorqueCommand) {
    (
        JointState {
            tick: s.tick,
            theta: s.theta,
            endpoint: s.endpoint,
            tau_h_true: s.tau_h,
            truth_valid: 1,
            plant_mode: s.plant_mode,
            held_command: s.held_command,
            ..JointState::default()
        },
        Estimate {
            tick: s.tick,
            theta: s.theta,
            tau_h_hat: s.tau_h_hat,
            ..Estimate::default()
        },
        TorqueCommand {
            tick: s.tick,
            tau: s.tau,
            theta_r: s.theta_r,
            endpoint_r: s.endpoint_r,
            theta_d: s.theta_d,
            d_hat: s.d_hat,
            k_hat: s.k_hat,
            tau_i: s.tau_i,
            ..TorqueCommand::default()
        },
    )
}

#[derive(serde::Deserialize)]
pub struct TicketQuery {
    ticket: Option<String>,
}

/// `GET /foxglove`: the WebSocket, for a logged-in user (the dashboard's cookie) or the holder
/// of a one-time ticket (`GET /api/foxglove`: Foxglove's own app has no cookie of ours). The
/// client gets only the channels of robots its user may see.
pub async fn upgrade(
    State(clinic): State<Arc<crate::dashboard::Clinic>>,
    headers: axum::http::HeaderMap,
    Query(q): Query<TicketQuery>,
    ws: WebSocketUpgrade,
) -> Response {
    let user = match &q.ticket {
        Some(t) => clinic.accounts.redeem_ticket(t),
        None => clinic.accounts.logged_in(&headers),
    };
    let Some(user) = user else {
        return crate::guard::refuse(
            axum::http::StatusCode::UNAUTHORIZED,
            "log in first, or open the link the dashboard gives (its ticket is good once, for 60 s)",
        );
    };
    info!("foxglove client of user {}", user.name);
    let hub = clinic.foxglove.clone();
    ws.protocols([SUBPROTOCOL])
        .on_upgrade(move |socket| serve_client(socket, hub, user))
}

/// Subscriptions one client may hold at most.
const MAX_SUBSCRIPTIONS: usize = 4096;

/// The subscriptions of one client: subscription id → channel id.
#[derive(Default)]
struct Subscriptions(Vec<(u32, u32)>);

impl Subscriptions {
    /// A client's text message: subscribe / unsubscribe; anything else is ignored (logged). A
    /// channel not advertised to this client (`visible`) cannot be subscribed to.
    fn apply(&mut self, text: &str, visible: &[u32]) {
        let Ok(v) = serde_json::from_str::<Value>(text) else {
            warn!("foxglove client: a message that is not JSON, ignored");
            return;
        };
        match v["op"].as_str() {
            Some("subscribe") => {
                for s in v["subscriptions"].as_array().into_iter().flatten() {
                    if let (Some(id), Some(ch)) = (s["id"].as_u64(), s["channelId"].as_u64()) {
                        let (id, ch) = (id as u32, ch as u32);
                        if !visible.contains(&ch) {
                            warn!("foxglove client: channel {ch} is not this user's, ignored");
                            continue;
                        }
                        self.0.retain(|(sid, _)| *sid != id);
                        if self.0.len() < MAX_SUBSCRIPTIONS {
                            self.0.push((id, ch));
                        }
                    }
                }
            }
            Some("unsubscribe") => {
                let ids: Vec<u64> = v["subscriptionIds"]
                    .as_array()
                    .into_iter()
                    .flatten()
                    .filter_map(Value::as_u64)
                    .collect();
                self.0.retain(|(sid, _)| !ids.contains(&(*sid as u64)));
            }
            other => warn!("foxglove client: op {other:?} not supported, ignored"),
        }
    }
}

async fn serve_client(mut socket: WebSocket, hub: Arc<Hub>, user: crate::config::User) {
    let (channels, mut rx) = hub.snapshot();
    let channels: Vec<Channel> = channels
        .into_iter()
        .filter(|c| user.may_see(&c.robot))
        .collect();
    let mut visible: Vec<u32> = channels.iter().map(|c| c.id).collect();
    let hello = json!({
        "op": "serverInfo",
        "name": "rehab clinic",
        "capabilities": [],
        "supportedEncodings": [],
        "metadata": {},
        "sessionId": format!("{}", wall_ns()),
    });
    let advertise = json!({
        "op": "advertise",
        "channels": channels.iter().map(Channel::advertisement).collect::<Vec<_>>(),
    });
    for m in [hello, advertise] {
        if socket
            .send(Message::Text(m.to_string().into()))
            .await
            .is_err()
        {
            return;
        }
    }
    info!("foxglove client connected ({} channels)", channels.len());
    let mut subs = Subscriptions::default();
    let mut lost = 0u64;
    loop {
        tokio::select! {
            incoming = socket.recv() => match incoming {
                Some(Ok(Message::Text(t))) => subs.apply(t.as_str(), &visible),
                Some(Ok(Message::Close(_))) | None | Some(Err(_)) => break,
                Some(Ok(_)) => {}
            },
            live = rx.recv() => {
                let out = match live {
                    Ok(Live::Advertise(c)) if user.may_see(&c.robot) => {
                        visible.push(c.id);
                        Some(Message::Text(
                            json!({"op": "advertise", "channels": [c.advertisement()]}).to_string().into(),
                        ))
                    }
                    Ok(Live::Advertise(_)) => None,
                    Ok(Live::Message { channel, time_ns, data }) => {
                        subs.0.iter().find(|(_, ch)| *ch == channel).map(|(sid, _)| {
                            let mut b = Vec::with_capacity(13 + data.len());
                            b.push(0x01);
                            b.extend_from_slice(&sid.to_le_bytes());
                            b.extend_from_slice(&time_ns.to_le_bytes());
                            b.extend_from_slice(&data);
                            Message::Binary(b.into())
                        })
                    }
                    Err(broadcast::error::RecvError::Lagged(n)) => {
                        lost += n;
                        warn!("foxglove client too slow: {n} message(s) dropped ({lost} so far)");
                        None
                    }
                    Err(broadcast::error::RecvError::Closed) => break,
                };
                if let Some(m) = out {
                    if socket.send(m).await.is_err() {
                        break;
                    }
                }
            }
        }
    }
    info!("foxglove client gone ({lost} message(s) dropped)");
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{Role, User};

    #[test]
    fn a_client_sees_and_subscribes_to_only_the_channels_of_its_users_robots() {
        let hub = Hub::default();
        let _listener = hub.tx.subscribe();
        hub.event("robotA", "events", &json!({"tick": 1}));
        hub.event("robotB", "events", &json!({"tick": 1}));
        let user = User {
            name: "ana".into(),
            role: Role::Viewer,
            robots: vec!["robotA".into()],
            password_argon2: String::new(),
        };
        let (channels, _) = hub.snapshot();
        assert_eq!(channels.len(), 2);
        let visible: Vec<u32> = channels
            .iter()
            .filter(|c| user.may_see(&c.robot))
            .map(|c| c.id)
            .collect();
        assert_eq!(visible.len(), 1);
        let b = channels.iter().find(|c| c.robot == "robotB").unwrap().id;
        let mut subs = Subscriptions::default();
        let text = json!({"op": "subscribe", "subscriptions": [
            {"id": 1, "channelId": visible[0]}, {"id": 2, "channelId": b}]})
        .to_string();
        subs.apply(&text, &visible);
        assert_eq!(
            subs.0,
            vec![(1, visible[0])],
            "robot B's channel is refused"
        );
    }
}
