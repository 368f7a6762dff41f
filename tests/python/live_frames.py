"""A clinic-side client with no code of the rehab project: the eclipse-zenoh package,
mcap-ros2-support's ros2msg/CDR decoder and jsonschema. Given only a robot id, it finds the
robot's session by its frames' key, fetches the schemas from the robot, decodes every frame by
the ros2msg schema its encoding names until the session's summary comes, and checks every
event, running metrics and the summary against the JSON Schema theirs name.

Usage: live_frames.py ROBOT LISTEN_ENDPOINT TIMEOUT_S
Prints `ready` once subscribed, then one JSON object: the session, the schemas, the JSON
payloads' validation, and every decoded sample (each field as the decoder gave it, a float as
its 64 bits). Any failure is one line on standard error and exit status 1, never a hang.
"""

import json
import sys
import threading
import time

import jsonschema
from mcap_ros2._dynamic import generate_dynamic

from peer_client import bits, serve


class Received:
    """What the subscribers got, by kind: (key, encoding, payload)."""

    def __init__(self):
        self.lock = threading.Lock()
        self.by_kind = {"frames": [], "summary": [], "events": [], "metrics": []}

    def callback(self, kind):
        def on_sample(sample):
            item = (str(sample.key_expr), str(sample.encoding), sample.payload.to_bytes())
            with self.lock:
                self.by_kind[kind].append(item)

        return on_sample

    def wait_for(self, kind, deadline):
        while time.time() < deadline:
            with self.lock:
                if self.by_kind[kind]:
                    return list(self.by_kind[kind])
            time.sleep(0.01)
        raise RuntimeError(f"no {kind} came")

    def all(self, kind):
        with self.lock:
            return list(self.by_kind[kind])



def schema_of(encoding):
    """`application/cdr;rehab_msgs/msg/TelemetryFrame@4` → (media, name, version)."""
    media, schema = encoding.split(";", 1)
    name, version = schema.split("@")
    return media, name, int(version)


def decode_frames(received, text, name, robot, session_id):
    decode = generate_dynamic(name, text)[name]
    fields = [line.split()[1] for line in text.split("MSG: rehab_msgs/TelemetrySample\n")[1].splitlines()]
    samples, seqs = [], []
    for _, _, payload in received.all("frames"):
        f = decode(payload)
        if f.session_id != session_id or f.robot_id != robot:
            raise RuntimeError(f"a frame of {f.robot_id}/{f.session_id}")
        seqs.append(f.seq)
        for s in f.samples:
            samples.append({k: bits(getattr(s, k)) for k in fields})
    return samples, seqs


def validate_json(received, texts, robot):
    validated, invalid = {}, []
    for kind in ("events", "metrics", "summary"):
        for key, encoding, payload in received.all(kind):
            _, name, _ = schema_of(encoding)
            schema = json.loads(texts[f"rehab/{robot}/schema/{name}"])
            validator = jsonschema.validators.validator_for(schema)(schema)
            errors = [e.message for e in validator.iter_errors(json.loads(payload))]
            if errors:
                invalid.append({"key": key, "errors": errors[:3]})
            validated[kind] = validated.get(kind, 0) + 1
    return validated, invalid


def run(session, robot, timeout_s):
    received = Received()
    subs = [
        session.declare_subscriber(f"rehab/{robot}/session/*/{kind}", received.callback(kind))
        for kind in ("frames", "summary", "events", "metrics")
    ]
    print("ready", flush=True)
    deadline = time.time() + timeout_s
    key, encoding, _ = received.wait_for("frames", deadline)[0]
    # rehab/<robot>/session/<id>/frames
    session_id = key.split("/")[3]
    media, name, version = schema_of(encoding)
    texts = {}
    for reply in session.get(f"rehab/{robot}/schema/**", timeout=5.0):
        texts[str(reply.ok.key_expr)] = reply.ok.payload.to_string()
    received.wait_for("summary", deadline)
    time.sleep(0.2)
    for s in subs:
        s.undeclare()
    samples, seqs = decode_frames(received, texts[f"rehab/{robot}/schema/{name}"], name, robot, session_id)
    validated, invalid = validate_json(received, texts, robot)
    return {
        "session_id": session_id,
        "media": media,
        "schema": name,
        "version": version,
        "schema_keys": sorted(texts),
        "validated": validated,
        "invalid": invalid,
        "seqs": seqs,
        "samples": samples,
    }


def main():
    robot, listen, timeout_s = sys.argv[1], sys.argv[2], float(sys.argv[3])
    serve(listen, lambda session: run(session, robot, timeout_s))


main()
