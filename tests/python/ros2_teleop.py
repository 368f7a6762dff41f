"""A ROS 2 operator that is not ours: an rmw_zenoh node built from rmw_zenoh's formats (as
`ros2_peer.py`, whose message texts and RIHS01 hash it shares), over the eclipse-zenoh package,
its messages encoded by mcap-ros2-support's CDR serializer. No code of the rehab project.

It does what an rmw_zenoh publisher does: it reads its domain's liveliness tokens, finds the
robot's subscriptions `/<robot>/clicked_point`, `/<robot>/servo_node/delta_twist_cmds`,
`/<robot>/servo_node/delta_joint_cmds` and `/<robot>/cmd_vel` and its publisher
`/<robot>/servo_node/status`, checks each type hash against the one it computes itself,
declares its own node and publisher tokens, and publishes with rmw_zenoh's 33-byte attachment
(sequence number, source time, its GID). It streams `geometry_msgs/msg/PointStamped` targets
at 20 Hz, then commands the robot must refuse (a JointJog naming a joint the arm has not, a
sample without the attachment), listens to `servo_node/status`, and stops when the robot's
node leaves.

Usage: ros2_teleop.py LISTEN_ENDPOINT ROBOT DOMAIN_ID TIMEOUT_S X Y
Prints `ready`, then one JSON object: what it discovered, what it sent, the statuses heard.
Any failure is one line on standard error and exit status 1, never a hang.
"""

import struct
import sys
import threading
import time

import xxhash
import zenoh
from mcap_ros2._dynamic import generate_dynamic, serialize_dynamic

from peer_client import serve
from ros2_peer import Graph, dds_name, rihs01, schema_text

SUBSCRIPTIONS = {
    "clicked_point": "geometry_msgs/msg/PointStamped",
    "servo_node/delta_twist_cmds": "geometry_msgs/msg/TwistStamped",
    "servo_node/delta_joint_cmds": "control_msgs/msg/JointJog",
    "cmd_vel": "geometry_msgs/msg/Twist",
}
STATUS = ("servo_node/status", "std_msgs/msg/Int8")


def endpoints(graph, robot, kind):
    with graph.lock:
        return {e["topic"]: e for e in graph.alive.values() if e["kind"] == kind and e["topic"].startswith(f"/{robot}/")}


def discover(graph, robot, deadline):
    """The robot's four subscriptions and its status publisher, each hash checked."""
    want = {f"/{robot}/{t}" for t in SUBSCRIPTIONS}
    while True:
        subs, pubs = endpoints(graph, robot, "MS"), endpoints(graph, robot, "MP")
        if want <= subs.keys() and f"/{robot}/{STATUS[0]}" in pubs:
            break
        if time.time() > deadline:
            raise RuntimeError(f"discovered only {sorted(subs)} and {sorted(pubs)}")
        time.sleep(0.005)
    for topic, ty in [*SUBSCRIPTIONS.items(), STATUS]:
        e = (subs | pubs)[f"/{robot}/{topic}"]
        if (e["type"], e["hash"]) != (dds_name(ty), rihs01(ty)):
            raise RuntimeError(f"{topic}: the token says {e['type']} {e['hash']}, the type is {rihs01(ty)}")
    return {"subscriptions": sorted(subs), "publishers": sorted(pubs)}


class Publisher:
    """Our own rmw_zenoh publisher: its token, its GID, its sequence, its encoder."""

    def __init__(self, session, domain, node_token, nid, eid, topic, ty):
        zid = str(session.info.zid())
        self.token = (
            f"@ros2_lv/{domain}/{zid}/{nid}/{eid}/MP/%/%/teleop_client/"
            f"{topic.replace('/', '%')}/{dds_name(ty)}/{rihs01(ty)}/::,10:,:,:,,"
        )
        self.gid = xxhash.xxh3_128_intdigest(self.token.encode()).to_bytes(16, "little")
        self.key = f"{domain}/{topic.strip('/')}/{dds_name(ty)}/{rihs01(ty)}"
        self.encode = serialize_dynamic(ty, schema_text(ty))[ty]
        self.liveliness = session.liveliness().declare_token(self.token)
        self.pub = session.declare_publisher(self.key)
        self.seq = 0

    def put(self, message, with_attachment=True):
        self.seq += 1
        att = struct.pack("<qqB", self.seq, time.time_ns(), 16) + self.gid
        self.pub.put(self.encode(message), attachment=att if with_attachment else None)


def header(frame_id):
    now = time.time_ns()
    return {"stamp": {"sec": now // 10**9, "nanosec": now % 10**9}, "frame_id": frame_id}


def run(session, robot, domain, timeout_s, x, y):
    graph = Graph()
    lv = session.liveliness().declare_subscriber(f"@ros2_lv/{domain}/**", graph.on_token, history=True)
    print("ready", flush=True)
    deadline = time.time() + timeout_s
    discovered = discover(graph, robot, deadline)
    statuses, lock = [], threading.Lock()
    status_key = f"{domain}/{robot}/{STATUS[0]}/{dds_name(STATUS[1])}/{rihs01(STATUS[1])}"
    decode = generate_dynamic(STATUS[1], schema_text(STATUS[1]))[STATUS[1]]

    def on_status(sample):
        with lock:
            statuses.append(decode(sample.payload.to_bytes()).data)

    status_sub = session.declare_subscriber(status_key, on_status)
    zid = str(session.info.zid())
    node = session.liveliness().declare_token(f"@ros2_lv/{domain}/{zid}/0/0/NN/%/%/teleop_client")
    point = Publisher(session, domain, node, 0, 1, f"/{robot}/clicked_point", SUBSCRIPTIONS["clicked_point"])
    jog = Publisher(session, domain, node, 0, 2, f"/{robot}/servo_node/delta_joint_cmds", SUBSCRIPTIONS["servo_node/delta_joint_cmds"])
    time.sleep(0.3)
    sent = {"targets": 0, "unknown_joint": 0, "no_attachment": 0}
    # The targets, 20 Hz for 3 s: the hand goes there.
    for _ in range(60):
        point.put({"header": header(f"{robot}/base_link"), "point": {"x": x, "y": y, "z": 0.0}})
        sent["targets"] += 1
        time.sleep(0.05)
    # A jog of a joint this arm has not, and a target without rmw_zenoh's attachment: refused.
    jog.put({"header": header(""), "joint_names": ["wrist"], "displacements": [], "velocities": [0.5], "duration": 0.0})
    sent["unknown_joint"] += 1
    point.put({"header": header(f"{robot}/base_link"), "point": {"x": 0.5, "y": 0.5, "z": 0.0}}, with_attachment=False)
    sent["no_attachment"] += 1
    left = graph.node_left.wait(max(0.0, deadline - time.time()))
    status_sub.undeclare()
    lv.undeclare()
    if not left:
        raise RuntimeError("the robot's node never left")
    with lock:
        heard = sorted(set(statuses))
        count = len(statuses)
    return {"discovered": discovered, "sent": sent, "statuses": heard, "status_messages": count}


def main():
    listen, robot, domain = sys.argv[1], sys.argv[2], int(sys.argv[3])
    timeout_s, x, y = float(sys.argv[4]), float(sys.argv[5]), float(sys.argv[6])
    serve(listen, lambda session: run(session, robot, domain, timeout_s, x, y))


if __name__ == "__main__":
    main()
