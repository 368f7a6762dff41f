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
use axum::extract::State;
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
    fn channel(&self, topic: String, schema_name: &'static str, schema: fn() -> String) -> u32 {
        let Ok(mut chans) = self.channels.lock() else {
            return 0;
        };
        if let Some(c) = chans.iter().find(|c| c.topic == topic) {
            return c.id;
        }
        let c = Channel {
            id: chans.len() as u32 + 1,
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
        let id = self.channel(format!("/{robot}/{name}"), T::SCHEMA_NAME, T::schema);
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

pub async fn upgrade(
    State(clinic): State<Arc<crate::dashboard::Clinic>>,
    access: crate::guard::Access,
    ws: WebSocketUpgrade,
) -> Response {
    tracing::info!("foxglove client of user {}", access.0.name);
    let hub = clinic.foxglove.clone();
    ws.protocols([SUBPROTOCOL])
        .on_upgrade(move |socket| serve_client(socket, hub))
}

/// The subscriptions of one client: subscription id → channel id.
#[derive(Default)]
struct Subscriptions(Vec<(u32, u32)>);

impl Subscriptions {
    /// A client's text message: subscribe / unsubscribe; anything else is ignored (logged).
    fn apply(&mut self, text: &str) {
        let Ok(v) = serde_json::from_str::<Value>(text) else {
            warn!("foxglove client: a message that is not JSON, ignored");
            return;
        };
        match v["op"].as_str() {
            Some("subscribe") => {
                for s in v["subscriptions"].as_array().into_iter().flatten() {
                    if let (Some(id), Some(ch)) = (s["id"].as_u64(), s["channelId"].as_u64()) {
                        self.0.retain(|(sid, _)| *sid != id as u32);
                        self.0.push((id as u32, ch as u32));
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

async fn serve_client(mut socket: WebSocket, hub: Arc<Hub>) {
    let (channels, mut rx) = hub.snapshot();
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
                Some(Ok(Message::Text(t))) => subs.apply(t.as_str()),
                Some(Ok(Message::Close(_))) | None | Some(Err(_)) => break,
                Some(Ok(_)) => {}
            },
            live = rx.recv() => {
                let out = match live {
                    Ok(Live::Advertise(c)) => Some(Message::Text(
                        json!({"op": "advertise", "channels": [c.advertisement()]}).to_string().into(),
                    )),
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
