"""A clinic-side client with no code of the rehab project: the eclipse-zenoh package and
mcap-ros2-support's ros2msg/CDR decoder. Given only a robot id, it finds the robot's session by
its frames' key, fetches the frames' schema from the robot by the name their encoding gives,
and decodes every frame until the session's summary comes.

Usage: live_frames.py ROBOT LISTEN_ENDPOINT TIMEOUT_S
Prints `ready` once subscribed, then one JSON object: the session, the schema's name, and
every decoded sample (each field as the decoder gave it, a float as its 64 bits).
"""

import json
import struct
import sys
import threading
import time

import zenoh
from mcap_ros2._dynamic import generate_dynamic

robot, listen, timeout_s = sys.argv[1], sys.argv[2], float(sys.argv[3])
conf = zenoh.Config()
conf.insert_json5("mode", '"peer"')
conf.insert_json5("scouting/multicast/enabled", "false")
conf.insert_json5("listen/endpoints", json.dumps([listen]))
session = zenoh.open(conf)

lock = threading.Lock()
frames, summaries = [], []


def on_frame(sample):
    with lock:
        frames.append((str(sample.key_expr), str(sample.encoding), sample.payload.to_bytes()))


def on_summary(sample):
    with lock:
        summaries.append(str(sample.key_expr))


subs = [
    session.declare_subscriber(f"rehab/{robot}/session/*/frames", on_frame),
    session.declare_subscriber(f"rehab/{robot}/session/*/summary", on_summary),
]
print("ready", flush=True)

deadline = time.time() + timeout_s
while time.time() < deadline:
    with lock:
        if frames:
            break
    time.sleep(0.01)
if not frames:
    sys.exit("no frame came")
key, encoding, _ = frames[0]
# rehab/<robot>/session/<id>/frames; the encoding is application/cdr;<schema>@<version>.
session_id = key.split("/")[3]
media, schema = encoding.split(";", 1)
name, version = schema.split("@")
texts = {}
for reply in session.get(f"rehab/{robot}/schema/{name}", timeout=5.0):
    texts[str(reply.ok.key_expr)] = reply.ok.payload.to_string()
text = texts[f"rehab/{robot}/schema/{name}"]
decode = generate_dynamic(name, text)[name]

while time.time() < deadline:
    with lock:
        if summaries:
            break
    time.sleep(0.02)
if not summaries:
    sys.exit("no summary came")
time.sleep(0.2)

fields = [line.split()[1] for line in text.split("MSG: rehab_msgs/TelemetrySample\n")[1].splitlines()]
def bits(v):
    """A float as its 64 bits (exact through JSON), an array element-wise, an integer as is."""
    if isinstance(v, float):
        return struct.unpack("<Q", struct.pack("<d", v))[0]
    if isinstance(v, (list, tuple)):
        return [bits(x) for x in v]
    return v


samples, seqs = [], []
with lock:
    received = list(frames)
for _, _, payload in received:
    f = decode(payload)
    assert f.session_id == session_id and f.robot_id == robot, (f.session_id, f.robot_id)
    seqs.append(f.seq)
    for s in f.samples:
        samples.append({k: bits(getattr(s, k)) for k in fields})
print(json.dumps({
    "session_id": session_id,
    "media": media,
    "schema": name,
    "version": int(version),
    "schema_keys": sorted(texts),
    "seqs": seqs,
    "samples": samples,
}))
for s in subs:
    s.undeclare()
session.close()
