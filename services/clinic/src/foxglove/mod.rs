//! The live view in Foxglove (or Lichtblick, or PlotJuggler's Foxglove-WebSocket client): the
//! Foxglove WebSocket protocol at `ws://<dashboard>/foxglove`, under either of its names
//! ([`SUBPROTOCOLS`]: `foxglove.sdk.v1`, what Foxglove's SDK and bridge 3.x speak, preferred;
//! the deprecated `foxglove.websocket.v1`, what PlotJuggler offers). The messages are the
//! same under both; `foxglove.sdk.v1.1`'s schema table is not offered. It is fed
//! from the Zenoh frames of every robot the clinic follows. Each robot's samples appear on the
//! recording's channels and schemas (`rehab_recording::schema`: ros2msg + CDR), under the
//! robot's name — `/<robot>/joint_state`, `/<robot>/estimate`, `/<robot>/torque_command`,
//! `/<robot>/session/event` — with the fields a frame carries (the others are 0 live; the
//! recording has them all).
//!
//! The clinic's Zenoh side hands each message to a broadcast queue and never waits: a client
//! that falls more than [`BACKLOG`] messages behind loses the oldest (counted, logged), and
//! never slows the clinic or the other clients.
//!
//! What a client sends is bounded too: a message of at most [`MAX_CLIENT_MESSAGE_BYTES`],
//! at most [`MAX_SUBSCRIPTIONS`] held, each entry applied in constant time (hash maps), and
//! the parsing and applying done on the blocking pool, never on the HTTP runtime's two
//! worker threads; at most [`MAX_CLIENTS`] clients at once. A client sending the largest
//! subscribe messages it may cannot delay the dashboard's requests.

use std::collections::{BTreeSet, HashMap, HashSet};
use std::sync::Arc;

use axum::extract::ws::{Message, WebSocket, WebSocketUpgrade};
use axum::extract::{Query, State};
use axum::response::Response;
use serde_json::{json, Value};
use tokio::sync::broadcast;
use tracing::{info, warn};

pub mod hub;
pub mod publish;
pub mod relay;

pub use hub::{
    samples_of, Channel, ClientSlot, Hub, BACKLOG, MAX_CLIENTS, MAX_CLIENT_MESSAGE_BYTES,
};
use hub::{wall_ns, Live};

/// The subprotocols the live view speaks, in the order it prefers them when a client offers
/// both.
pub const SUBPROTOCOLS: [&str; 2] = ["foxglove.sdk.v1", "foxglove.websocket.v1"];

/// `GET /foxglove?ticket=…`: the one-time ticket of a client without the login cookie.
#[derive(serde::Deserialize)]
pub struct TicketQuery {
    ticket: Option<String>,
}

/// `GET /foxglove`: the WebSocket, for a logged-in user (the dashboard's cookie) or the holder
/// of a one-time ticket (`GET /api/foxglove`: Foxglove's own app has no cookie of ours). The
/// client gets only the channels of robots its user may see.
pub async fn upgrade(
    State(clinic): State<Arc<crate::state::Clinic>>,
    headers: axum::http::HeaderMap,
    Query(q): Query<TicketQuery>,
    ws: WebSocketUpgrade,
) -> Response {
    // Before the login: a client that speaks neither name must not use up its ticket.
    let ws = ws.protocols(SUBPROTOCOLS);
    if ws.selected_protocol().is_none() {
        return crate::guard::refuse(
            axum::http::StatusCode::BAD_REQUEST,
            format!(
                "offer the WebSocket subprotocol {} or {}",
                SUBPROTOCOLS[0], SUBPROTOCOLS[1]
            ),
        );
    }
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
    let Some(slot) = clinic.foxglove.admit() else {
        return crate::guard::refuse(
            axum::http::StatusCode::SERVICE_UNAVAILABLE,
            format!("{MAX_CLIENTS} live-view clients are connected: try again later"),
        );
    };
    info!("foxglove client of user {}", user.name);
    let hub = clinic.foxglove.clone();
    let relaying = Relaying {
        session: clinic.session.clone(),
        timeout: clinic.command_timeout,
    };
    ws.max_message_size(MAX_CLIENT_MESSAGE_BYTES)
        .max_frame_size(MAX_CLIENT_MESSAGE_BYTES)
        .on_upgrade(move |socket| async move {
            serve_client(socket, hub, user, relaying).await;
            drop(slot);
        })
}

/// Subscriptions one client may hold at most.
pub const MAX_SUBSCRIPTIONS: usize = 4096;

/// The subscriptions of one client, both ways: subscription id → channel, and channel → its
/// subscriptions (a message goes to the lowest). Every entry of a message costs O(log n).
#[derive(Default)]
struct Subscriptions {
    by_id: HashMap<u32, u32>,
    by_channel: HashMap<u32, BTreeSet<u32>>,
}

impl Subscriptions {
    /// The subscription a message on `channel` goes out under, if any.
    fn of_channel(&self, channel: u32) -> Option<u32> {
        self.by_channel.get(&channel)?.first().copied()
    }

    fn remove(&mut self, id: u32) {
        if let Some(ch) = self.by_id.remove(&id) {
            if let Some(set) = self.by_channel.get_mut(&ch) {
                set.remove(&id);
                if set.is_empty() {
                    self.by_channel.remove(&ch);
                }
            }
        }
    }

    fn add(&mut self, id: u32, channel: u32) {
        self.remove(id);
        if self.by_id.len() < MAX_SUBSCRIPTIONS {
            self.by_id.insert(id, channel);
            self.by_channel.entry(channel).or_default().insert(id);
        }
    }

    /// A client's text message: subscribe / unsubscribe; anything else is ignored (logged). A
    /// channel not advertised to this client (`visible`) cannot be subscribed to.
    #[cfg(test)]
    fn apply(&mut self, text: &str, visible: &HashSet<u32>) {
        if let Ok(v) = serde_json::from_str::<Value>(text) {
            self.apply_value(&v, visible);
        }
    }

    /// A client's message, parsed: as [`Subscriptions::apply`].
    fn apply_value(&mut self, v: &Value, visible: &HashSet<u32>) {
        match v["op"].as_str() {
            Some("subscribe") => {
                let mut foreign = 0;
                for s in v["subscriptions"].as_array().into_iter().flatten() {
                    let (Some(id), Some(ch)) = (s["id"].as_u64(), s["channelId"].as_u64()) else {
                        continue;
                    };
                    match (u32::try_from(id), u32::try_from(ch)) {
                        (Ok(id), Ok(ch)) if visible.contains(&ch) => self.add(id, ch),
                        _ => foreign += 1,
                    }
                }
                if foreign > 0 {
                    warn!("foxglove client: {foreign} channel(s) not this user's, ignored");
                }
            }
            Some("unsubscribe") => {
                for id in v["subscriptionIds"].as_array().into_iter().flatten() {
                    if let Some(id) = id.as_u64().and_then(|i| u32::try_from(i).ok()) {
                        self.remove(id);
                    }
                }
            }
            other => warn!(
                "foxglove client: op {:?} not supported, ignored",
                other.map(|o| crate::store::excerpt(o, 40))
            ),
        }
    }
}

/// Applies a client's message on the blocking pool (off the HTTP runtime's workers); None
/// when the pool is gone. An `advertise` or `unadvertise` (client publish) comes back parsed,
/// for the loop to act on.
async fn apply_off_runtime(
    subs: Subscriptions,
    visible: HashSet<u32>,
    text: axum::extract::ws::Utf8Bytes,
) -> Option<(Subscriptions, HashSet<u32>, Option<Value>)> {
    tokio::task::spawn_blocking(move || {
        let mut subs = subs;
        let Ok(v) = serde_json::from_str::<Value>(text.as_str()) else {
            warn!("foxglove client: a message that is not JSON, ignored");
            return (subs, visible, None);
        };
        if matches!(v["op"].as_str(), Some("advertise" | "unadvertise")) {
            return (subs, visible, Some(v));
        }
        subs.apply_value(&v, &visible);
        (subs, visible, None)
    })
    .await
    .ok()
}

/// One client's publishing: its channels and the leases relayed under.
struct Operator {
    channels: publish::Publishing,
    relayer: relay::Relayer,
    user: crate::users::User,
}

impl Operator {
    /// An advertise or unadvertise; the statuses to answer.
    async fn on_control(&mut self, v: &Value) -> Vec<publish::Status> {
        if v["op"] == "advertise" {
            let (mut statuses, robots) = self.channels.advertise(v, &self.user);
            statuses.extend(self.relayer.take_leases(&robots).await);
            statuses
        } else {
            let (ended, released) = self.channels.unadvertise(v);
            self.relayer.end(&ended, &released).await;
            Vec::new()
        }
    }

    /// A binary client message (opcode 1: channel id, payload); the statuses to answer.
    async fn on_binary(&mut self, b: &[u8]) -> Vec<publish::Status> {
        let arrived = rehab_telemetry::now_ns();
        if b.len() < 5 || b[0] != 0x01 {
            return vec![publish::Status::error(
                "a binary message that is not a client message (opcode 1)".into(),
            )];
        }
        let channel = u32::from_le_bytes([b[1], b[2], b[3], b[4]]);
        match self
            .channels
            .message(channel, &b[5..], std::time::Instant::now())
        {
            Err(s) => vec![s],
            Ok((relay, warning)) => {
                let sent = self.relayer.send(&relay, arrived).await;
                warning.into_iter().chain(sent).collect()
            }
        }
    }
}

async fn send_statuses(socket: &mut WebSocket, statuses: Vec<publish::Status>) -> bool {
    for s in statuses {
        if socket
            .send(Message::Text(s.to_json().to_string().into()))
            .await
            .is_err()
        {
            return false;
        }
    }
    true
}

/// The server's hello and its first advertisement: false when the client is gone.
async fn greet(socket: &mut WebSocket, channels: &[Channel], user: &crate::users::User) -> bool {
    // Client publish (remote guidance) only for those who may guide a robot.
    let publishes = publish::may_teleoperate(user);
    let hello = json!({
        "op": "serverInfo",
        "name": "rehab clinic",
        "capabilities": if publishes { vec!["clientPublish"] } else { vec![] },
        "supportedEncodings": if publishes { vec!["json", "cdr"] } else { vec![] },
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
            return false;
        }
    }
    true
}

/// What the clinic relays from Foxglove clients: its Zenoh session and command timeout.
#[derive(Clone)]
pub struct Relaying {
    /// The clinic's Zenoh session.
    pub session: zenoh::Session,
    /// Time a lease request waits for the robot's answer.
    pub timeout: std::time::Duration,
}

/// One live message (or advertisement) for this client, if it is to have it.
fn outgoing(
    live: Live,
    user: &crate::users::User,
    subs: &Subscriptions,
    visible: &mut HashSet<u32>,
) -> Option<Message> {
    match live {
        Live::Advertise(c) if user.may_see(&c.robot) => {
            visible.insert(c.id);
            Some(Message::Text(
                json!({"op": "advertise", "channels": [c.advertisement()]})
                    .to_string()
                    .into(),
            ))
        }
        Live::Advertise(_) => None,
        Live::Message {
            channel,
            time_ns,
            data,
        } => subs.of_channel(channel).map(|sid| {
            let mut b = Vec::with_capacity(13 + data.len());
            b.push(0x01);
            b.extend_from_slice(&sid.to_le_bytes());
            b.extend_from_slice(&time_ns.to_le_bytes());
            b.extend_from_slice(&data);
            Message::Binary(b.into())
        }),
    }
}

async fn serve_client(
    mut socket: WebSocket,
    hub: Arc<Hub>,
    user: crate::users::User,
    relaying: Relaying,
) {
    let (channels, mut rx) = hub.snapshot();
    let channels: Vec<Channel> = channels
        .into_iter()
        .filter(|c| user.may_see(&c.robot))
        .collect();
    let mut visible: HashSet<u32> = channels.iter().map(|c| c.id).collect();
    if !greet(&mut socket, &channels, &user).await {
        return;
    }
    info!("foxglove client connected ({} channels)", channels.len());
    let mut op = Operator {
        channels: publish::Publishing::default(),
        relayer: relay::Relayer::new(
            relaying.session,
            relaying.timeout,
            user.clone(),
            rehab_wire::teleop::source::FOXGLOVE,
        ),
        user: user.clone(),
    };
    let mut renew = tokio::time::interval(std::time::Duration::from_millis(400));
    let mut refusals = op.relayer.take_refusals();
    let (mut subs, mut lost) = (Subscriptions::default(), 0u64);
    loop {
        let statuses = tokio::select! {
            Some(refused) = refusals.recv() => vec![refused],
            incoming = socket.recv() => match incoming {
                Some(Ok(Message::Text(t))) => {
                    let taken = (std::mem::take(&mut subs), std::mem::take(&mut visible));
                    let Some((s, v, control)) = apply_off_runtime(taken.0, taken.1, t).await else { break };
                    (subs, visible) = (s, v);
                    match control {
                        Some(c) => op.on_control(&c).await,
                        None => Vec::new(),
                    }
                }
                Some(Ok(Message::Binary(b))) => op.on_binary(&b).await,
                Some(Ok(Message::Close(_))) | None | Some(Err(_)) => break,
                Some(Ok(_)) => Vec::new(),
            },
            _ = renew.tick() => {
                op.relayer.renew();
                Vec::new()
            }
            live = rx.recv() => {
                let out = match live {
                    Ok(l) => outgoing(l, &user, &subs, &mut visible),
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
                Vec::new()
            }
        };
        if !send_statuses(&mut socket, statuses).await {
            break;
        }
    }
    // The client is gone (closed, or the connection lost): its streams end, its leases go.
    let (ended, released) = op.channels.close();
    op.relayer.end(&ended, &released).await;
    info!("foxglove client gone ({lost} message(s) dropped)");
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::users::{Role, User};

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
        let visible: HashSet<u32> = channels
            .iter()
            .filter(|c| user.may_see(&c.robot))
            .map(|c| c.id)
            .collect();
        assert_eq!(visible.len(), 1);
        let a = *visible.iter().next().unwrap();
        let b = channels.iter().find(|c| c.robot == "robotB").unwrap().id;
        let mut subs = Subscriptions::default();
        let text = json!({"op": "subscribe", "subscriptions": [
            {"id": 1, "channelId": a}, {"id": 2, "channelId": b}]})
        .to_string();
        subs.apply(&text, &visible);
        assert_eq!(
            subs.by_id,
            HashMap::from([(1, a)]),
            "robot B's channel is refused"
        );
        assert_eq!((subs.of_channel(a), subs.of_channel(b)), (Some(1), None));
    }

    #[test]
    fn subscriptions_are_bounded_and_a_large_message_applies_in_linear_time() {
        let visible: HashSet<u32> = [7].into();
        let mut subs = Subscriptions::default();
        // The largest subscribe a client may send, many times over the cap in entries.
        let mut entries = Vec::new();
        let mut text = String::new();
        for id in 0u32.. {
            entries.push(json!({"id": id, "channelId": 7}));
            text = json!({"op": "subscribe", "subscriptions": entries}).to_string();
            if text.len() > MAX_CLIENT_MESSAGE_BYTES - 40 {
                break;
            }
        }
        let started = std::time::Instant::now();
        for _ in 0..20 {
            subs.apply(&text, &visible);
        }
        let per_message = started.elapsed() / 20;
        assert_eq!(subs.by_id.len(), entries.len().min(MAX_SUBSCRIPTIONS));
        assert_eq!(subs.of_channel(7), Some(0));
        // Generous: a quadratic scan of these ~2,500 entries took seconds.
        assert!(
            per_message < std::time::Duration::from_millis(50),
            "{per_message:?}"
        );
        let ids: Vec<u32> = (0..entries.len() as u32).collect();
        subs.apply(
            &json!({"op": "unsubscribe", "subscriptionIds": ids}).to_string(),
            &visible,
        );
        assert!(subs.by_id.is_empty() && subs.by_channel.is_empty());
        let many: Vec<Value> = (0..(MAX_SUBSCRIPTIONS as u32 + 100))
            .map(|id| json!({"id": id, "channelId": 7}))
            .collect();
        subs.apply(
            &json!({"op": "subscribe", "subscriptions": many}).to_string(),
            &visible,
        );
        assert_eq!(subs.by_id.len(), MAX_SUBSCRIPTIONS);
    }

    #[test]
    fn clients_past_the_cap_are_refused_and_a_gone_client_frees_its_place() {
        let hub = Hub::default();
        let slots: Vec<ClientSlot> = (0..MAX_CLIENTS).map(|_| hub.admit().unwrap()).collect();
        assert!(hub.admit().is_none());
        drop(slots);
        assert!(hub.admit().is_some());
    }
}
