//! The Zenoh side of Foxglove's client publish ([`super::publish`]): the lease the clinic holds
//! for the user on each robot they guide (acquired naming the user and role it authenticated,
//! renewed while their channels stay advertised, released when the last goes), and each
//! message relayed to `rehab/<robot>/teleop/cmd` with the 48-byte relayed attachment (lease,
//! seq, no client clock, the clinic's receipt time, the ingress: Foxglove, or the dashboard's
//! live link, [`crate::live`], which relays the same way).

use std::collections::HashMap;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use rehab_telemetry::teleop::{TeleopAttachment, TeleopType};
use rehab_telemetry::wire::{command_key, teleop_cmd_key, teleop_refused_key};
use serde_json::json;
use zenoh::bytes::Encoding;
use zenoh::qos::CongestionControl;
use zenoh::Wait;

use super::publish::{Relay, Status};
use crate::users::User;

/// One Foxglove client's leases and its seq counter.
pub struct Relayer {
    session: zenoh::Session,
    timeout: Duration,
    user: User,
    leases: HashMap<String, u64>,
    /// Why a robot's lease was refused (answered to each message meanwhile).
    refused: HashMap<String, String>,
    seq: u64,
    /// The ingress the robot records (`rehab_wire::teleop::source`).
    source: u8,
    /// Per robot guided: the subscriber of its refusals under this client's lease.
    refusal_subs: HashMap<String, zenoh::pubsub::Subscriber<()>>,
    /// Where those refusals go, as statuses for the client.
    refusals: tokio::sync::mpsc::UnboundedSender<Status>,
    refusals_rx: Option<tokio::sync::mpsc::UnboundedReceiver<Status>>,
}

fn wall_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64)
}

impl Relayer {
    /// No lease yet; commands relayed as from `source`.
    pub fn new(session: zenoh::Session, timeout: Duration, user: User, source: u8) -> Relayer {
        let (tx, rx) = tokio::sync::mpsc::unbounded_channel();
        Relayer {
            session,
            timeout,
            user,
            leases: HashMap::new(),
            refused: HashMap::new(),
            seq: 0,
            source,
            refusal_subs: HashMap::new(),
            refusals: tx,
            refusals_rx: Some(rx),
        }
    }

    /// The statuses of the commands the robots refused (once: the loop owns the receiver).
    pub fn take_refusals(&mut self) -> tokio::sync::mpsc::UnboundedReceiver<Status> {
        self.refusals_rx
            .take()
            .unwrap_or_else(|| tokio::sync::mpsc::unbounded_channel().1)
    }

    /// Follows the robot's refusals of commands under `lease` (each becomes a status).
    fn follow_refusals(&mut self, robot: &str, lease: u64) {
        let (tx, name) = (self.refusals.clone(), robot.to_string());
        let sub = self
            .session
            .declare_subscriber(teleop_refused_key(robot))
            .callback(move |sample| {
                let Ok(v) =
                    serde_json::from_slice::<serde_json::Value>(&sample.payload().to_bytes())
                else {
                    return;
                };
                if v["lease"].as_u64() == Some(lease) {
                    let why = format!(
                        "{name} refused command {}: {}",
                        v["seq"],
                        v["reason"].as_str().unwrap_or("?")
                    );
                    let _ = tx.send(Status::error(why));
                }
            })
            .wait();
        match sub {
            Ok(sub) => {
                self.refusal_subs.insert(robot.to_string(), sub);
            }
            Err(e) => tracing::warn!("the refusals of {robot} are not followed: {e}"),
        }
    }

    /// Whether it holds a lease on `robot`.
    pub fn holds(&self, robot: &str) -> bool {
        self.leases.contains_key(robot)
    }

    /// A command query to `robot` on the blocking pool (never on the HTTP runtime's workers).
    fn query(
        &self,
        robot: &str,
        body: serde_json::Value,
    ) -> tokio::task::JoinHandle<Option<serde_json::Value>> {
        let (session, key, timeout) = (self.session.clone(), command_key(robot), self.timeout);
        let body = body.to_string();
        tokio::task::spawn_blocking(move || {
            crate::state::query_json(&session, &key, Some(body), timeout)
        })
    }

    async fn command(&self, robot: &str, body: serde_json::Value) -> Option<serde_json::Value> {
        self.query(robot, body).await.ok().flatten()
    }

    /// Takes the lease of each robot newly guided (replace mode); a refusal is answered with
    /// a status.
    pub async fn take_leases(&mut self, robots: &[String]) -> Vec<Status> {
        self.take_leases_in(robots, "replace").await
    }

    /// As [`Relayer::take_leases`], in `mode` (`replace` or `overlay`).
    pub async fn take_leases_in(&mut self, robots: &[String], mode: &str) -> Vec<Status> {
        let mut statuses = Vec::new();
        for robot in robots {
            let body = json!({"command": "teleop_acquire", "operator": self.user.name,
                              "role": self.user.role.name(), "mode": mode});
            let answer = self.command(robot, body).await;
            match answer.as_ref().and_then(|a| a["lease"].as_u64()) {
                Some(lease) => {
                    self.leases.insert(robot.clone(), lease);
                    self.refused.remove(robot);
                    self.follow_refusals(robot, lease);
                    statuses.push(Status::info(format!("guiding {robot} under lease {lease}")));
                }
                None => {
                    let why = answer
                        .as_ref()
                        .and_then(|a| a["reason"].as_str().map(String::from))
                        .unwrap_or_else(|| format!("no answer from robot `{robot}`"));
                    let why = format!("{robot} refused the lease: {why}");
                    self.refused.insert(robot.clone(), why.clone());
                    statuses.push(Status::error(why));
                }
            }
        }
        statuses
    }

    /// Relays a message under its robot's lease; a status when there is none.
    pub async fn send(&mut self, r: &Relay, t_clinic_ns: u64) -> Option<Status> {
        let Some(&lease) = self.leases.get(&r.robot) else {
            let why = self.refused.get(&r.robot).cloned();
            return Some(Status::error(
                why.unwrap_or_else(|| format!("no lease on {}", r.robot)),
            ));
        };
        self.seq += 1;
        let a = TeleopAttachment {
            lease,
            seq: self.seq,
            t_client_mono_ns: 0,
            t_client_wall_ns: wall_ns(),
            relayed: Some((t_clinic_ns, self.source)),
        };
        let encoding = Encoding::APPLICATION_CDR.with_schema(r.ty.ros2_name());
        let put = self
            .session
            .put(teleop_cmd_key(&r.robot), r.cdr.clone())
            .encoding(encoding)
            .attachment(a.to_bytes())
            .congestion_control(CongestionControl::Drop)
            .await;
        put.err()
            .map(|e| Status::error(format!("not relayed to {}: {e}", r.robot)))
    }

    /// The streams of `ended` ended (an explicit end each); the leases of `released` go back.
    pub async fn end(&mut self, ended: &[String], released: &[String]) {
        for robot in ended {
            let end = Relay {
                robot: robot.clone(),
                ty: TeleopType::End,
                cdr: vec![0, 1, 0, 0],
            };
            let _ = self.send(&end, rehab_telemetry::now_ns()).await;
        }
        for robot in released {
            self.refusal_subs.remove(robot);
            if let Some(lease) = self.leases.remove(robot) {
                let body = json!({"command": "teleop_release", "lease": lease});
                let _ = self.command(robot, body).await;
            }
            self.refused.remove(robot);
        }
    }

    /// Renews every lease held (the user's channels are still advertised), without waiting.
    pub fn renew(&self) {
        for (robot, lease) in &self.leases {
            // Not awaited: the answer matters only when it is a refusal, and the next renew
            // or command says so.
            drop(self.query(robot, json!({"command": "teleop_renew", "lease": lease})));
        }
    }
}
