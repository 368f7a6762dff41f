"""A ROS 2 subscriber that is not ours: rmw_zenoh's formats implemented here from its source
(`rmw_zenoh_cpp/src/detail/liveliness_utils.cpp`, `attachment_helpers.cpp`, Jazzy 0.2.4+),
over the eclipse-zenoh package, with rosidl's RIHS01 type hash (REP 2011) computed from the
Jazzy message texts below and mcap-ros2-support's CDR decoder. No code of the rehab project.

It does what an rmw_zenoh node does to subscribe: it reads the liveliness tokens of its domain
(`@ros2_lv/<domain>/…`), finds the publishers of `sensor_msgs/msg/JointState` and
`tf2_msgs/msg/TFMessage` among them, checks that their type hash is the one it computes
itself, builds each topic's data key from its own formula, subscribes there, and decodes every
sample, checking its attachment (sequence number, source time, the publisher's GID, which is
XXH3-128 of the publisher's token). It stops when the node's token goes away.

Usage: ros2_peer.py LISTEN_ENDPOINT DOMAIN_ID TIMEOUT_S
Prints `ready` once its liveliness subscriber is declared, then one JSON object: the node and
topics it discovered, and every message decoded, by topic (floats as their 64 bits). Any
failure is one line on standard error and exit status 1, never a hang.
"""

import hashlib
import json
import struct
import sys
import threading
import time

import xxhash
import zenoh
from mcap_ros2._dynamic import generate_dynamic

from peer_client import bits, serve

# The Jazzy definitions, as a ROS 2 installation has them (comments and constants left out).
MESSAGES = {
    "builtin_interfaces/msg/Time": "int32 sec\nuint32 nanosec\n",
    "std_msgs/msg/Header": "builtin_interfaces/Time stamp\nstring frame_id\n",
    "sensor_msgs/msg/JointState": (
        "std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\n"
        "float64[] effort\n"
    ),
    "geometry_msgs/msg/Vector3": "float64 x\nfloat64 y\nfloat64 z\n",
    "geometry_msgs/msg/Quaternion": "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n",
    "geometry_msgs/msg/Transform": "Vector3 translation\nQuaternion rotation\n",
    "geometry_msgs/msg/TransformStamped": (
        "std_msgs/Header header\nstring child_frame_id\nTransform transform\n"
    ),
    "tf2_msgs/msg/TFMessage": "geometry_msgs/TransformStamped[] transforms\n",
    "geometry_msgs/msg/Twist": "Vector3 linear\nVector3 angular\n",
    "geometry_msgs/msg/TwistStamped": "std_msgs/Header header\nTwist twist\n",
    "geometry_msgs/msg/Point": "float64 x\nfloat64 y\nfloat64 z\n",
    "geometry_msgs/msg/PointStamped": "std_msgs/Header header\nPoint point\n",
    "control_msgs/msg/JointJog": (
        "std_msgs/Header header\nstring[] joint_names\nfloat64[] displacements\n"
        "float64[] velocities\nfloat64 duration\n"
    ),
    "std_msgs/msg/Int8": "int8 data\n",
}

# type_description_interfaces/msg/FieldType
PRIMITIVES = {"int8": 2, "int32": 6, "uint32": 7, "float64": 11, "string": 17}
NESTED, UNBOUNDED_SEQUENCE = 1, 144


def fields_of(name):
    """(field name, type id, nested type name) of a message, resolving names as rosidl does."""
    package = name.split("/")[0]
    out = []
    for line in MESSAGES[name].splitlines():
        ty, field = line.split()[:2]
        seq = ty.endswith("[]")
        ty = ty.removesuffix("[]")
        if ty in PRIMITIVES:
            type_id, nested = PRIMITIVES[ty], ""
        else:
            pkg, _, short = ty.rpartition("/")
            type_id, nested = NESTED, f"{pkg or package}/msg/{short}"
        out.append((field, type_id + (UNBOUNDED_SEQUENCE if seq else 0), nested))
    return out


def referenced(name, seen):
    for _, _, nested in fields_of(name):
        if nested and nested not in seen:
            seen.add(nested)
            referenced(nested, seen)
    return seen


def description(name):
    return {
        "type_name": name,
        "fields": [
            {
                "name": f,
                "type": {
                    "type_id": t,
                    "capacity": 0,
                    "string_capacity": 0,
                    "nested_type_name": n,
                },
            }
            for f, t, n in fields_of(name)
        ],
    }


def rihs01(name):
    """rosidl_generator_type_description's hash: SHA-256 of json.dumps of the description."""
    doc = {
        "type_description": description(name),
        "referenced_type_descriptions": [description(r) for r in sorted(referenced(name, set()))],
    }
    return "RIHS01_" + hashlib.sha256(json.dumps(doc).encode()).hexdigest()


def dds_name(name):
    package, _, short = name.split("/")
    return f"{package}::msg::dds_::{short}_"


def schema_text(name):
    """The MCAP `ros2msg` form: the message, then each dependency after a separator."""
    text = MESSAGES[name]
    for r in sorted(referenced(name, set())):
        short = r.replace("/msg/", "/")
        text += "=" * 80 + f"\nMSG: {short}\n" + MESSAGES[r]
    return text


WANTED = {dds_name(n): n for n in ("sensor_msgs/msg/JointState", "tf2_msgs/msg/TFMessage")}


def parse_token(key):
    """rmw_zenoh's liveliness token → its parts, with `%` back to `/`."""
    p = key.split("/")
    if len(p) < 9 or p[0] != "@ros2_lv":
        raise ValueError(f"not an rmw_zenoh token: {key}")
    demangle = lambda s: s.replace("%", "/")
    e = {
        "domain": int(p[1]),
        "zid": p[2],
        "nid": p[3],
        "id": p[4],
        "kind": p[5],
        "enclave": demangle(p[6]),
        "namespace": demangle(p[7]),
        "node": demangle(p[8]),
    }
    if e["kind"] in ("MP", "MS"):
        if len(p) != 13:
            raise ValueError(f"an endpoint token of {len(p)} parts: {key}")
        e.update(topic=demangle(p[9]), type=p[10], hash=p[11], qos=p[12])
    return e


class Graph:
    """What the liveliness tokens said: the entities alive, and the node's departure."""

    def __init__(self):
        self.lock = threading.Lock()
        self.alive = {}
        self.node_left = threading.Event()
        self.errors = []

    def on_token(self, sample):
        key = str(sample.key_expr)
        try:
            e = parse_token(key)
        except ValueError as err:
            with self.lock:
                self.errors.append(str(err))
            return
        with self.lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self.alive[key] = e
            else:
                self.alive.pop(key, None)
                if e["kind"] == "NN":
                    self.node_left.set()

    def publishers(self):
        with self.lock:
            return {k: e for k, e in self.alive.items() if e["kind"] == "MP" and e["type"] in WANTED}

    def nodes(self):
        with self.lock:
            return [e for e in self.alive.values() if e["kind"] == "NN"]



class Topic:
    """One discovered publisher: its data key from our own formula, and what arrived there."""

    def __init__(self, session, domain, token, e):
        self.name, self.type = e["topic"], WANTED[e["type"]]
        own_hash = rihs01(self.type)
        if e["hash"] != own_hash:
            raise RuntimeError(f"{self.name}: the token says {e['hash']}, the type is {own_hash}")
        # rmw_zenoh copies the hash's low 64 bits, then its high 64 bits (little endian): the
        # 128-bit value in little endian.
        self.gid = xxhash.xxh3_128_intdigest(token.encode()).to_bytes(16, "little")
        self.key = f"{domain}/{self.name.strip('/')}/{e['type']}/{own_hash}"
        self.decode = generate_dynamic(self.type, schema_text(self.type))[self.type]
        self.lock = threading.Lock()
        self.received = []
        self.sub = session.declare_subscriber(self.key, self.on_sample)

    def on_sample(self, sample):
        att = sample.attachment.to_bytes() if sample.attachment is not None else None
        with self.lock:
            self.received.append((sample.payload.to_bytes(), att))

    def report(self):
        with self.lock:
            received = list(self.received)
        messages, problems = [], []
        for payload, att in received:
            if att is None or len(att) != 33 or att[16] != 16:
                problems.append(f"attachment {att!r}")
                continue
            seq, source_ns = struct.unpack_from("<qq", att)
            if att[17:] != self.gid:
                problems.append(f"GID {att[17:].hex()} is not XXH3-128 of the token ({self.gid.hex()})")
            m = self.decode(payload)
            messages.append({"seq": seq, "source_ns": source_ns, **to_json(m)})
        return {"type": self.type, "key": self.key, "messages": messages, "problems": problems}


def to_json(m):
    if hasattr(m, "__slots__"):
        return {k: to_json(getattr(m, k)) for k in m.__slots__}
    if isinstance(m, (list, tuple)):
        return [to_json(x) for x in m]
    return bits(m)


def run(session, domain, timeout_s):
    graph = Graph()
    lv = session.liveliness().declare_subscriber(f"@ros2_lv/{domain}/**", graph.on_token, history=True)
    print("ready", flush=True)
    deadline = time.time() + timeout_s
    while len(graph.publishers()) < 3 or not graph.nodes():
        if time.time() > deadline:
            raise RuntimeError(f"discovered only {sorted(graph.alive)}")
        time.sleep(0.005)
    topics = [Topic(session, domain, k, e) for k, e in graph.publishers().items()]
    discovered = {
        "nodes": [f"{n['namespace'].rstrip('/')}/{n['node']}" for n in graph.nodes()],
        "topics": sorted([t.name, t.type] for t in topics),
        "qos": sorted(e["qos"] for e in graph.publishers().values()),
    }
    if not graph.node_left.wait(max(0.0, deadline - time.time())):
        raise RuntimeError("the node's token never went away")
    lv.undeclare()
    for t in topics:
        t.sub.undeclare()
    return {
        "discovered": discovered,
        "token_errors": graph.errors,
        "topics": {t.name: t.report() for t in topics},
    }


def main():
    listen, domain, timeout_s = sys.argv[1], int(sys.argv[2]), float(sys.argv[3])
    serve(listen, lambda session: run(session, domain, timeout_s))


if __name__ == "__main__":
    main()
