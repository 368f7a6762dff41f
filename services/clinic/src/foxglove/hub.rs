//! The live view's hub: the channels advertised for every robot the clinic follows, and the
//! broadcast queue the clinic's Zenoh side hands each message to without waiting (a client
//! that falls more than [`BACKLOG`] behind loses the oldest). The WebSocket server that feeds
//! clients from it is [`super`].

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};

use rehab_recording::cdr::CdrRecord;
use rehab_recording::schema::{self, SessionEvent};
use rehab_telemetry::wire::{Frame, TelemetrySample};
use rehab_wire::samples::{Estimate, JointState, TorqueCommand};
use serde_json::{json, Value};
use tokio::sync::broadcast;

/// Messages a client may fall behind before it loses the oldest (about 3 s of one robot at
/// 1 kHz, three channels).
pub const BACKLOG: usize = 8192;
/// The largest message a client may send (a subscribe of ~2,500 channels fits).
pub const MAX_CLIENT_MESSAGE_BYTES: usize = 64 * 1024;
/// Live-view clients at once, for the whole service.
pub const MAX_CLIENTS: usize = 64;

/// One advertised channel.
#[derive(Debug, Clone)]
pub struct Channel {
    /// The channel id the clients subscribe by.
    pub id: u32,
    /// The robot whose data it carries: only users who may see that robot get it.
    pub robot: String,
    /// The topic, `/<robot>/<channel>`.
    pub topic: String,
    /// The schema's name (`rehab_msgs/msg/JointState`, …).
    pub schema_name: &'static str,
    /// The schema (ros2msg text).
    pub schema: String,
}

impl Channel {
    pub(crate) fn advertisement(&self) -> Value {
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
pub(crate) enum Live {
    Advertise(Channel),
    Message {
        channel: u32,
        time_ns: u64,
        data: Arc<Vec<u8>>,
    },
}

/// The channels and the queue every client reads.
pub struct Hub {
    pub(crate) tx: broadcast::Sender<Live>,
    channels: Mutex<Vec<Channel>>,
    clients: Arc<AtomicUsize>,
}

/// A client's place among the [`MAX_CLIENTS`]; given back when dropped.
pub struct ClientSlot(Arc<AtomicUsize>);

impl Drop for ClientSlot {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::AcqRel);
    }
}

pub(crate) fn wall_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64)
}

impl Default for Hub {
    fn default() -> Self {
        Hub {
            tx: broadcast::channel(BACKLOG).0,
            channels: Mutex::new(Vec::new()),
            clients: Arc::new(AtomicUsize::new(0)),
        }
    }
}

impl Hub {
    /// A place for one more client, unless [`MAX_CLIENTS`] are connected.
    pub fn admit(&self) -> Option<ClientSlot> {
        let n = self.clients.fetch_add(1, Ordering::AcqRel);
        let slot = ClientSlot(self.clients.clone());
        (n < MAX_CLIENTS).then_some(slot)
    }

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

    pub(crate) fn snapshot(&self) -> (Vec<Channel>, broadcast::Receiver<Live>) {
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
            teleop_state: s.teleop_state,
            teleop_status: s.teleop_status,
            teleop_flags: s.teleop_flags,
            ..TorqueCommand::default()
        },
    )
}
