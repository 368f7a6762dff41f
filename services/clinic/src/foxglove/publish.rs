//! Foxglove's client publish (the ws-protocol's `clientPublish`; TELEOP.md T6): a Foxglove
//! user with the teleoperation permission advertises a channel on one of the robot's servo
//! topics and sends messages on it, which the clinic relays to the robot's native key under a
//! lease it holds for that user (the robot judges every command again).
//!
//! - Topics, as the ROS 2 ingress names them: `/<robot>/cmd_vel` (Twist),
//!   `/<robot>/servo_node/delta_twist_cmds` (TwistStamped),
//!   `/<robot>/servo_node/delta_joint_cmds` (JointJog), `/<robot>/clicked_point` (PointStamped).
//! - Encodings `json` and `cdr`; the schema name in ROS 2 (`geometry_msgs/msg/Twist`) or ROS 1
//!   (`geometry_msgs/Twist`) form, and it must be the topic's type.
//! - A status message answers every refusal (a channel not accepted, a message that does not
//!   decode, no lease), and a warning a stream under `min_stream_rate_hz` (the robot holds
//!   after 100 ms without a command, so a 5 Hz stream stutters: Foxglove's Teleop panel
//!   publishes at 1 Hz by default).
//!
//! This module keeps the channels and judges messages; the WebSocket loop ([`super`]) does the
//! Zenoh side (the lease, the puts).

use std::collections::{HashMap, VecDeque};
use std::time::{Duration, Instant};

use rehab_telemetry::teleop::{json, TeleopType};
use serde_json::{json, Value};

use crate::users::{Role, User};

/// The streams the robot needs at least this rate from (its `[teleop] min_stream_rate_hz`
/// default: twice per `incoming_command_timeout_s`).
pub const MIN_STREAM_RATE_HZ: f64 = 20.0;
/// Channels one client may advertise.
pub const MAX_CLIENT_CHANNELS: usize = 16;

/// A status message's level (the ws-protocol's).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Level {
    /// Information.
    Info = 0,
    /// A warning.
    Warning = 1,
    /// An error.
    Error = 2,
}

/// A status message for the client.
#[derive(Debug, Clone, PartialEq)]
pub struct Status {
    /// Its level.
    pub level: Level,
    /// Its words.
    pub message: String,
}

impl Status {
    /// An error.
    pub fn error(message: String) -> Status {
        Status {
            level: Level::Error,
            message,
        }
    }

    /// Information.
    pub fn info(message: String) -> Status {
        Status {
            level: Level::Info,
            message,
        }
    }

    /// The ws-protocol's `status` message.
    pub fn to_json(&self) -> Value {
        json!({"op": "status", "level": self.level as u8, "message": self.message})
    }
}

/// How a channel's messages are written.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Encoding {
    /// JSON (the ROS 2 message's fields by name).
    Json,
    /// CDR (as ROS 2 sends it).
    Cdr,
}

/// The robot and message type of a servo topic.
pub fn topic_type(topic: &str) -> Option<(&str, TeleopType)> {
    let (robot, name) = topic.strip_prefix('/')?.split_once('/')?;
    let ty = match name {
        "cmd_vel" => TeleopType::Twist,
        "servo_node/delta_twist_cmds" => TeleopType::TwistStamped,
        "servo_node/delta_joint_cmds" => TeleopType::JointJog,
        "clicked_point" => TeleopType::PointStamped,
        _ => return None,
    };
    rehab_wire::check::validate_identifier_str(robot).ok()?;
    Some((robot, ty))
}

/// One advertised channel.
#[derive(Debug, Clone)]
pub struct Advertised {
    /// The robot it guides.
    pub robot: String,
    /// Its message type.
    pub ty: TeleopType,
    encoding: Encoding,
    /// Recent arrivals (the last second), for the rate warning.
    arrivals: VecDeque<Instant>,
    warned: bool,
}

/// A message judged fit to relay: to which robot, of which type, in CDR.
#[derive(Debug, Clone, PartialEq)]
pub struct Relay {
    /// The robot.
    pub robot: String,
    /// The message type.
    pub ty: TeleopType,
    /// Its CDR.
    pub cdr: Vec<u8>,
}

/// The channels one client advertised.
#[derive(Debug, Default)]
pub struct Publishing {
    channels: HashMap<u32, Advertised>,
}

/// Whether a user may guide robots remotely.
pub fn may_teleoperate(user: &User) -> bool {
    matches!(user.role, Role::Therapist | Role::Admin)
}

impl Publishing {
    /// A client's `advertise`: each channel accepted, or refused with a status. Returns the
    /// statuses and the robots newly guided (their lease is to be taken).
    pub fn advertise(&mut self, v: &Value, user: &User) -> (Vec<Status>, Vec<String>) {
        let (mut statuses, mut robots) = (Vec::new(), Vec::new());
        for c in v["channels"].as_array().into_iter().flatten() {
            match self.accept(c, user) {
                Ok(Some(robot)) => robots.push(robot),
                Ok(None) => {}
                Err(why) => statuses.push(Status::error(why)),
            }
        }
        (statuses, robots)
    }

    fn accept(&mut self, c: &Value, user: &User) -> Result<Option<String>, String> {
        let topic = c["topic"].as_str().unwrap_or("");
        let shown = crate::store::excerpt(topic, 80);
        if !may_teleoperate(user) {
            return Err(format!(
                "user {} ({}) may not guide a robot: `{shown}` refused",
                user.name,
                user.role.name()
            ));
        }
        let id = c["id"]
            .as_u64()
            .and_then(|i| u32::try_from(i).ok())
            .ok_or(format!("`{shown}`: no channel id"))?;
        let (robot, ty) = topic_type(topic).ok_or(format!(
            "`{shown}` is not a servo topic: /<robot>/cmd_vel, /<robot>/servo_node/delta_twist_cmds, /<robot>/servo_node/delta_joint_cmds or /<robot>/clicked_point"
        ))?;
        if !user.may_see(robot) {
            return Err(format!("user {} may not guide robot `{robot}`", user.name));
        }
        let schema = c["schemaName"].as_str().unwrap_or("");
        if TeleopType::of_schema(schema) != Some(ty) {
            return Err(format!(
                "`{shown}` takes {}, not `{}`",
                ty.ros2_name(),
                crate::store::excerpt(schema, 80)
            ));
        }
        let encoding = match c["encoding"].as_str() {
            Some("json") => Encoding::Json,
            Some("cdr") => Encoding::Cdr,
            other => return Err(format!("`{shown}`: encoding {other:?} is not json or cdr")),
        };
        if self.channels.len() >= MAX_CLIENT_CHANNELS && !self.channels.contains_key(&id) {
            return Err(format!("at most {MAX_CLIENT_CHANNELS} channels per client"));
        }
        let new_robot = !self.channels.values().any(|a| a.robot == robot);
        self.channels.insert(
            id,
            Advertised {
                robot: robot.to_string(),
                ty,
                encoding,
                arrivals: VecDeque::new(),
                warned: false,
            },
        );
        Ok(new_robot.then(|| robot.to_string()))
    }

    /// A client's `unadvertise`: the robots whose streams ended (an end is due), and of those
    /// the ones no channel guides any more (their lease is to be released).
    pub fn unadvertise(&mut self, v: &Value) -> (Vec<String>, Vec<String>) {
        let ids: Vec<u32> = v["channelIds"]
            .as_array()
            .into_iter()
            .flatten()
            .filter_map(|i| i.as_u64().and_then(|i| u32::try_from(i).ok()))
            .collect();
        self.remove(&ids)
    }

    /// Every channel, as the client went away.
    pub fn close(&mut self) -> (Vec<String>, Vec<String>) {
        let ids: Vec<u32> = self.channels.keys().copied().collect();
        self.remove(&ids)
    }

    fn remove(&mut self, ids: &[u32]) -> (Vec<String>, Vec<String>) {
        let mut ended: Vec<String> = ids
            .iter()
            .filter_map(|i| self.channels.remove(i))
            .map(|a| a.robot)
            .collect();
        ended.sort();
        ended.dedup();
        let released = ended
            .iter()
            .filter(|r| !self.channels.values().any(|a| &a.robot == *r))
            .cloned()
            .collect();
        (ended, released)
    }

    /// The robots some channel guides.
    pub fn robots(&self) -> Vec<String> {
        let mut r: Vec<String> = self.channels.values().map(|a| a.robot.clone()).collect();
        r.sort();
        r.dedup();
        r
    }

    /// A client's message on `channel`, arrived at `now`: what to relay, and a warning when
    /// the channel streams under the robot's rate; or the status refusing it.
    pub fn message(
        &mut self,
        channel: u32,
        payload: &[u8],
        now: Instant,
    ) -> Result<(Relay, Option<Status>), Status> {
        let a = self
            .channels
            .get_mut(&channel)
            .ok_or_else(|| Status::error(format!("channel {channel} is not advertised")))?;
        let cdr = match a.encoding {
            Encoding::Cdr => payload.to_vec(),
            Encoding::Json => {
                let v: Value = serde_json::from_slice(payload).map_err(|e| {
                    Status::error(format!(
                        "not JSON: {}",
                        crate::store::excerpt(&e.to_string(), 120)
                    ))
                })?;
                json::to_cdr(a.ty, &v)
                    .map_err(|e| Status::error(format!("not a {}: {e}", a.ty.ros2_name())))?
            }
        };
        if let Err(e) = rehab_recording::cdr::CdrReader::new(&cdr) {
            return Err(Status::error(format!("not a {}: {e}", a.ty.ros2_name())));
        }
        let (_, why) = rehab_telemetry::teleop::decode(a.ty, &cdr, &a.robot, usize::MAX);
        if let Some(why) = why {
            return Err(Status::error(why));
        }
        let warning = rate_warning(a, now);
        Ok((
            Relay {
                robot: a.robot.clone(),
                ty: a.ty,
                cdr,
            },
            warning,
        ))
    }
}

/// A warning once a channel's last second of arrivals (at least 3) is under the robot's
/// rate; again only after the stream has come up to rate.
fn rate_warning(a: &mut Advertised, now: Instant) -> Option<Status> {
    a.arrivals.push_back(now);
    while a
        .arrivals
        .front()
        .is_some_and(|t| now.duration_since(*t) > Duration::from_secs(1))
    {
        a.arrivals.pop_front();
    }
    let (Some(first), n) = (a.arrivals.front(), a.arrivals.len()) else {
        return None;
    };
    let span = now.duration_since(*first).as_secs_f64();
    if n < 3 || span <= 0.0 {
        return None;
    }
    let rate = (n - 1) as f64 / span;
    if rate >= MIN_STREAM_RATE_HZ {
        a.warned = false;
        return None;
    }
    if a.warned {
        return None;
    }
    a.warned = true;
    Some(Status {
        level: Level::Warning,
        message: format!(
            "streaming {} at {rate:.1} Hz, under the {MIN_STREAM_RATE_HZ} Hz the robot needs (it holds after 100 ms without a command): raise the publish rate",
            a.ty.ros2_name()
        ),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn user(role: Role) -> User {
        User {
            name: "tess".into(),
            role,
            robots: vec!["r1".into()],
            password_argon2: String::new(),
        }
    }

    fn channel(id: u32, topic: &str, encoding: &str, schema: &str) -> Value {
        json!({"op": "advertise", "channels": [{"id": id, "topic": topic, "encoding": encoding, "schemaName": schema}]})
    }

    #[test]
    fn channels_are_accepted_only_on_servo_topics_of_the_users_robots_with_their_type() {
        let mut p = Publishing::default();
        let t = user(Role::Therapist);
        let (s, robots) = p.advertise(
            &channel(1, "/r1/cmd_vel", "json", "geometry_msgs/Twist"),
            &t,
        );
        assert_eq!((s, robots), (vec![], vec!["r1".to_string()]));
        let (_, robots) = p.advertise(
            &channel(
                2,
                "/r1/clicked_point",
                "cdr",
                "geometry_msgs/msg/PointStamped",
            ),
            &t,
        );
        assert!(robots.is_empty(), "the lease is taken once per robot");
        for (c, why) in [
            (
                channel(3, "/r2/cmd_vel", "json", "geometry_msgs/msg/Twist"),
                "may not guide robot `r2`",
            ),
            (
                channel(3, "/r1/joint_states", "json", "geometry_msgs/msg/Twist"),
                "not a servo topic",
            ),
            (
                channel(3, "/r1/cmd_vel", "json", "geometry_msgs/msg/PointStamped"),
                "takes geometry_msgs/msg/Twist",
            ),
            (
                channel(3, "/r1/cmd_vel", "protobuf", "geometry_msgs/msg/Twist"),
                "not json or cdr",
            ),
        ] {
            let (s, _) = p.advertise(&c, &t);
            assert!(s.len() == 1 && s[0].message.contains(why), "{s:?}");
        }
        let (s, _) = p.advertise(
            &channel(4, "/r1/cmd_vel", "json", "geometry_msgs/msg/Twist"),
            &user(Role::Viewer),
        );
        assert!(s[0].message.contains("may not guide a robot"), "{s:?}");
        assert_eq!(
            p.unadvertise(&json!({"channelIds": [1]})),
            (vec!["r1".into()], vec![])
        );
        assert_eq!(p.close(), (vec!["r1".into()], vec!["r1".into()]));
    }

    #[test]
    fn messages_are_decoded_or_refused_with_a_status_and_a_slow_stream_is_warned_once() {
        let mut p = Publishing::default();
        p.advertise(
            &channel(
                1,
                "/r1/clicked_point",
                "json",
                "geometry_msgs/msg/PointStamped",
            ),
            &user(Role::Admin),
        );
        let t0 = Instant::now();
        let msg = br#"{"header": {"frame_id": "r1/base_link"}, "point": {"x": 0.2, "y": 0.3}}"#;
        let (relay, warn) = p.message(1, msg, t0).unwrap();
        assert_eq!(
            (relay.robot.as_str(), relay.ty, warn),
            ("r1", TeleopType::PointStamped, None)
        );
        assert!(p
            .message(1, b"{not json", t0)
            .unwrap_err()
            .message
            .contains("not JSON"));
        assert!(p
            .message(1, br#"{"point": {"x": "far"}}"#, t0)
            .unwrap_err()
            .message
            .contains("`point.x`"));
        assert!(p
            .message(9, msg, t0)
            .unwrap_err()
            .message
            .contains("not advertised"));
        // 5 Hz: warned once; at 50 Hz the warning re-arms.
        let warnings: Vec<Status> = (1..8)
            .filter_map(|k| {
                p.message(1, msg, t0 + Duration::from_millis(200 * k))
                    .unwrap()
                    .1
            })
            .collect();
        assert_eq!(warnings.len(), 1, "{warnings:?}");
        assert_eq!(warnings[0].level, Level::Warning);
        assert!(warnings[0].message.contains("5.0 Hz"), "{:?}", warnings[0]);
        let fast = t0 + Duration::from_secs(3);
        let w: Vec<Status> = (0..60)
            .filter_map(|k| {
                p.message(1, msg, fast + Duration::from_millis(20 * k))
                    .unwrap()
                    .1
            })
            .collect();
        assert!(w.is_empty(), "{w:?}");
    }
}
