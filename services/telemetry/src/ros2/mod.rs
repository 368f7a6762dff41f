//! ROS 2 over rmw_zenoh (`[ros2]` in `robot_pc.toml`, opt-in): the supervisor's telemetry
//! thread also publishes the arm as a ROS 2 node, on the same Zenoh session as the clinic's
//! streams, so that a ROS 2 system running rmw_zenoh sees it with no bridge and no package of
//! ours — `ros2 topic list`, `ros2 topic echo`, rviz2's TF display.
//!
//! Why here and not a process of its own: this thread already holds every tick the clinic
//! gets, in order, and a Zenoh session; another process would need a second iceoryx2
//! subscriber and a second session for the same data. It never touches the control loop:
//! like the clinic's frames, it runs on the telemetry thread, after the loop's non-blocking
//! hand-over, and its publishers drop rather than wait under congestion.
//!
//! - [`types`]: the messages' Jazzy definitions and RIHS01 type hashes;
//! - [`names`]: rmw_zenoh's data keys, liveliness tokens, GIDs and attachments;
//! - [`messages`]: a tick as `JointState` and `TFMessage`, in CDR.

pub mod messages;
pub mod names;
pub mod types;

use std::time::{SystemTime, UNIX_EPOCH};

use zenoh::qos::CongestionControl;
use zenoh::Wait;

use rehab_wire::ros2::Ros2Config;

use crate::teleop::{Intake, TeleopType};
use crate::wire::TelemetrySample;
use messages::Stamp;
use names::{Endpoint, NodeName, TopicName};
use rehab_wire::teleop::{kind, source};

/// What the robot tells the bridge: its `[ros2]` table and the arm's link lengths (for the
/// frames).
#[derive(Debug, Clone)]
pub struct Ros2Options {
    /// The `[ros2]` table.
    pub config: Ros2Config,
    /// The arm's link lengths l1, l2, m (the TF frames).
    pub link_lengths_m: [f64; 2],
}

/// The topics, relative to the node's namespace unless absolute: (name, type, history depth).
/// The depths are rclcpp's customary ones (10 for states, 100 for `/tf`, as tf2's
/// broadcaster).
const TOPICS: [(&str, &types::MessageType, u32); 4] = [
    ("joint_states", &types::JOINT_STATE, 10),
    ("patient_torque", &types::JOINT_STATE, 10),
    ("/tf", &types::TF_MESSAGE, 100),
    ("servo_node/status", &types::INT8, 10),
];

/// Remote guidance's subscriptions (TELEOP.md T6), as MoveIt Servo and rviz2 name them:
/// (name, type, what it decodes to).
const SUBSCRIPTIONS: [(&str, &types::MessageType, TeleopType); 4] = [
    ("cmd_vel", &types::TWIST, TeleopType::Twist),
    (
        "servo_node/delta_twist_cmds",
        &types::TWIST_STAMPED,
        TeleopType::TwistStamped,
    ),
    (
        "servo_node/delta_joint_cmds",
        &types::JOINT_JOG,
        TeleopType::JointJog,
    ),
    (
        "clicked_point",
        &types::POINT_STAMPED,
        TeleopType::PointStamped,
    ),
];

/// One publisher: its Zenoh publisher, its token (held: dropping it undeclares the topic),
/// its GID and its sequence number.
struct Topic<'a> {
    publisher: zenoh::pubsub::Publisher<'a>,
    _token: zenoh::liveliness::LivelinessToken,
    gid: [u8; 16],
    sequence: i64,
}

/// One subscription: its Zenoh subscriber and its token (held: dropping them undeclares it).
type Subscription = (
    zenoh::pubsub::Subscriber<()>,
    zenoh::liveliness::LivelinessToken,
);

/// The node, its publishers and remote guidance's subscriptions, for as long as the telemetry
/// session lives.
pub struct Ros2Bridge<'a> {
    _node_token: zenoh::liveliness::LivelinessToken,
    _subscriptions: Vec<Subscription>,
    /// In [`TOPICS`]' order.
    topics: Vec<Topic<'a>>,
    frame_names: [String; 4],
    link_lengths_m: [f64; 2],
    config: Ros2Config,
    /// Publish the ticks that are multiples of this.
    decimation: u64,
    /// Messages published and messages that failed, this session.
    pub published: u64,
    /// Messages that failed to publish, this session.
    pub errors: u64,
    /// The control period, ns (the stamps are k of them past the epoch).
    period_ns: i64,
    /// The session's wall-clock time of tick 0, fixed by its first published tick, ns.
    epoch_ns: Option<i64>,
}

impl<'a> Ros2Bridge<'a> {
    /// Declares the node's token, then each publisher and subscription with its token; the
    /// subscriptions' commands go to `intake`.
    pub(crate) fn declare(
        session: &'a zenoh::Session,
        robot_id: &str,
        options: &Ros2Options,
        intake: Intake,
    ) -> zenoh::Result<Ros2Bridge<'a>> {
        let c = &options.config;
        let node = NodeName {
            domain_id: c.domain_id,
            zid: session.zid().to_string(),
            nid: 0,
            namespace: c.namespace_for(robot_id),
            name: c.node_name.clone(),
        };
        let node_token = session
            .liveliness()
            .declare_token(node.node_token())
            .wait()?;
        let mut topics = Vec::with_capacity(TOPICS.len());
        for (id, (topic, ty, depth)) in (1..).zip(TOPICS) {
            let name = TopicName {
                endpoint: Endpoint::Publisher,
                node: &node,
                id,
                topic: node.resolve(topic),
                ty,
                depth,
            };
            let publisher = session
                .declare_publisher(name.data_key())
                .congestion_control(CongestionControl::Drop)
                .wait()?;
            let token = session.liveliness().declare_token(name.token()).wait()?;
            topics.push(Topic {
                publisher,
                _token: token,
                gid: name.gid(),
                sequence: 0,
            });
        }
        let first_id = TOPICS.len() as u32 + 1;
        let subscriptions = (first_id..)
            .zip(SUBSCRIPTIONS)
            .map(|(id, sub)| subscribe(session, &node, id, sub, robot_id, intake.clone()))
            .collect::<zenoh::Result<Vec<_>>>()?;
        tracing::info!(
            "ROS 2: node {}/{} on domain {}, topics {}",
            node.namespace.trim_end_matches('/'),
            node.name,
            node.domain_id,
            TOPICS.map(|(t, _, _)| node.resolve(t)).join(", ")
        );
        Ok(Ros2Bridge {
            _node_token: node_token,
            _subscriptions: subscriptions,
            topics,
            frame_names: messages::frame_names(robot_id),
            link_lengths_m: options.link_lengths_m,
            decimation: 1,
            config: c.clone(),
            published: 0,
            errors: 0,
            period_ns: 1_000_000,
            epoch_ns: None,
        })
    }

    /// A session begins: its control period sets how many ticks to skip; the counts start
    /// again.
    pub fn begin(&mut self, period_s: f64) {
        self.decimation = self.config.decimation(period_s);
        self.period_ns = (period_s * 1e9).round() as i64;
        self.epoch_ns = None;
        self.published = 0;
        self.errors = 0;
    }

    /// Publishes the tick's messages when its turn has come.
    pub fn on_sample(&mut self, s: &TelemetrySample) {
        if !s.tick.is_multiple_of(self.decimation) {
            return;
        }
        let now_ns = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos() as i64);
        // The header's stamp is the tick's own time: the session's wall-clock epoch (fixed by
        // its first published tick) plus k periods, so stamps are exactly a period apart
        // however late each message goes out; the attachment keeps the publish time.
        let tick_ns = s.tick as i64 * self.period_ns;
        let epoch = *self.epoch_ns.get_or_insert(now_ns - tick_ns);
        let stamp = Stamp::from_ns(epoch + tick_ns);
        for k in 0..self.topics.len() {
            // Zenoh takes the buffer: one per message, as for the clinic's frames.
            let buf = Vec::with_capacity(256);
            let bytes = match k {
                0 => messages::joints(buf, stamp, s),
                1 => messages::patient_torque(buf, stamp, s),
                2 => messages::frames(buf, stamp, s, &self.frame_names, self.link_lengths_m),
                _ => messages::servo_status(buf, s),
            };
            let t = &mut self.topics[k];
            t.sequence += 1;
            let attachment = names::attachment(t.sequence, now_ns, &t.gid);
            match t.publisher.put(bytes).attachment(&attachment[..]).wait() {
                Ok(()) => self.published += 1,
                Err(_) => self.errors += 1,
            }
        }
    }
}

/// One subscription of remote guidance and its token: each sample decoded on Zenoh's thread
/// into a [`crate::teleop::TeleopSample`] from the ROS 2 ingress, its seq the publisher's
/// sequence number, stamped with the robot's clock on arrival. A sample without rmw_zenoh's
/// attachment is queued as malformed (the robot counts it; rmw_zenoh itself would drop it).
fn subscribe(
    session: &zenoh::Session,
    node: &NodeName,
    id: u32,
    (topic, ty, decodes): (&str, &'static types::MessageType, TeleopType),
    robot_id: &str,
    intake: Intake,
) -> zenoh::Result<Subscription> {
    let name = TopicName {
        endpoint: Endpoint::Subscription,
        node,
        id,
        topic: node.resolve(topic),
        ty,
        depth: 10,
    };
    let robot = robot_id.to_string();
    let subscriber = session
        .declare_subscriber(name.data_key())
        .callback(move |sample| {
            let payload = sample.payload().to_bytes();
            let (mut s, why) = crate::teleop::decode(decodes, &payload, &robot, intake.max_bytes);
            let attachment = sample.attachment().map(|a| a.to_bytes());
            match attachment.as_deref().and_then(names::parse_attachment) {
                Some((seq, _source_ns)) => s.seq = seq.max(0) as u64,
                None => s.kind = kind::UNDECODABLE,
            }
            if let Some(why) = why {
                tracing::debug!("ROS 2 teleop command on {robot} not decoded: {why}");
            }
            s.source = source::ROS2;
            s.t_robot_ns = crate::now_ns();
            intake.push(s);
        })
        .wait()?;
    let token = session.liveliness().declare_token(name.token()).wait()?;
    Ok((subscriber, token))
}
