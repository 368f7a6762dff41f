"""A remote operator with no code of the rehab project: the eclipse-zenoh package only. It
takes the robot's lease with a `teleop_acquire` query on `rehab/<robot>/cmd`, streams
`geometry_msgs/msg/PointStamped` targets in CDR (built here with `struct`) at 50 Hz on
`rehab/<robot>/teleop/cmd` with the 32-byte attachment (lease, seq, monotonic and wall
clocks), has a second operator try the lease, sends commands the robot must drop (a stranger's
lease, no attachment), and releases the lease.

Usage: teleop_native.py ROBOT LISTEN_ENDPOINT TIMEOUT_S X Y
Prints one JSON object: every reply, what was sent. Any failure is one line on standard error
and exit status 1, never a hang.

Or: teleop_native.py --jog-until-killed ROBOT CONNECT_ENDPOINT TIMEOUT_S — an operator that
jogs until the test kills it (the clinic gone mid-stream).

Or: teleop_native.py --track ROBOT LISTEN_ENDPOINT TIMEOUT_S — an operator streaming a moving
target at 50 Hz for 6 s (through the impairment proxy).
"""

import json
import math
import os
import struct
import sys
import time

import zenoh

from peer_client import serve


def query(session, key, body):
    for reply in session.get(key, payload=json.dumps(body), timeout=5.0):
        if reply.ok is not None:
            return json.loads(reply.ok.payload.to_string())
        return {"error": reply.err.payload.to_string()}
    return {"error": "no reply"}


def point_stamped(robot, x, y):
    """geometry_msgs/msg/PointStamped in CDR little-endian: header (stamp, frame_id), point."""
    frame = f"{robot}/base_link".encode() + b"\0"
    body = struct.pack("<iI", 0, 0) + struct.pack("<I", len(frame)) + frame
    body += b"\0" * ((8 - len(body) % 8) % 8)
    return b"\x00\x01\x00\x00" + body + struct.pack("<3d", x, y, 0.0)


def attachment(lease, seq):
    return struct.pack("<QQQQ", lease, seq, time.monotonic_ns(), time.time_ns())


def acquire_lease(session, cmd, deadline):
    """Ana's teleop_acquire, asked again until the session is active (or the deadline)."""
    acquire = {"command": "teleop_acquire", "operator": "ana", "role": "therapist"}
    grant = query(session, cmd, acquire)
    while not grant.get("accepted") and time.time() < deadline:
        time.sleep(0.1)
        grant = query(session, cmd, acquire)
    return grant


def teleop_publisher(session, robot, schema):
    """A publisher on the native key, the message type in the encoding's schema."""
    return session.declare_publisher(
        f"rehab/{robot}/teleop/cmd",
        encoding=zenoh.Encoding.APPLICATION_CDR.with_schema(schema),
        congestion_control=zenoh.CongestionControl.DROP,
        priority=zenoh.Priority.REAL_TIME,
        express=True,
    )


def run(session, robot, timeout_s, x, y):
    print("ready", flush=True)
    cmd = f"rehab/{robot}/cmd"
    deadline = time.time() + timeout_s
    grant = acquire_lease(session, cmd, deadline)
    lease = grant["lease"]
    refused = query(session, cmd, {"command": "teleop_acquire", "operator": "ben", "role": "therapist"})
    publisher = teleop_publisher(session, robot, "geometry_msgs/msg/PointStamped")
    payload = point_stamped(robot, x, y)
    sent = 0
    for seq in range(1, 101):
        publisher.put(payload, attachment=attachment(lease, seq))
        sent += 1
        if seq % 10 == 0:
            # Ben's, under a lease he does not hold, and one without an attachment.
            publisher.put(point_stamped(robot, 0.5, 0.5), attachment=attachment(lease + 1000, seq))
            publisher.put(point_stamped(robot, 0.5, 0.5))
        time.sleep(0.02)
    time.sleep(0.3)
    release = query(session, cmd, {"command": "teleop_release", "lease": lease})
    return {"grant": grant, "refused": refused, "release": release, "sent": sent}


def jog_until_killed(robot, connect, timeout_s):
    """Connects to a peer, takes the lease and jogs at 0.05 m/s along +y at 50 Hz, printing
    `jogging` once the first command is out, until it is killed (the test's SIGKILL)."""
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps([connect]))
    session = zenoh.open(conf)
    print("ready", flush=True)
    cmd = f"rehab/{robot}/cmd"
    deadline = time.time() + timeout_s
    grant = acquire_lease(session, cmd, deadline)
    publisher = teleop_publisher(session, robot, "geometry_msgs/msg/Twist")
    twist = b"\x00\x01\x00\x00" + struct.pack("<6d", 0.0, 0.05, 0.0, 0.0, 0.0, 0.0)
    seq = 0
    while time.time() < deadline:
        seq += 1
        publisher.put(twist, attachment=attachment(grant["lease"], seq))
        if seq == 1:
            print("jogging", flush=True)
        time.sleep(0.02)
    os._exit(1)


def track(session, robot, timeout_s):
    """Takes the lease and streams a target moving on a 15 mm circle about (0.20, 0.27) m,
    once per 4 s, at 50 Hz for 6 s; then releases."""
    print("ready", flush=True)
    cmd = f"rehab/{robot}/cmd"
    deadline = time.time() + timeout_s
    grant = acquire_lease(session, cmd, deadline)
    lease = grant["lease"]
    publisher = teleop_publisher(session, robot, "geometry_msgs/msg/PointStamped")
    start, seq = time.time(), 0
    while time.time() - start < 6.0:
        t = time.time() - start
        x = 0.20 + 0.015 * math.cos(2 * math.pi * t / 4.0)
        y = 0.27 + 0.015 * math.sin(2 * math.pi * t / 4.0)
        seq += 1
        publisher.put(point_stamped(robot, x, y), attachment=attachment(lease, seq))
        time.sleep(0.02)
    time.sleep(0.5)
    release = query(session, cmd, {"command": "teleop_release", "lease": lease})
    return {"grant": grant, "sent": seq, "release": release}


def main():
    if sys.argv[1] == "--track":
        serve(sys.argv[3], lambda session: track(session, sys.argv[2], float(sys.argv[4])))
        return
    if sys.argv[1] == "--jog-until-killed":
        jog_until_killed(sys.argv[2], sys.argv[3], float(sys.argv[4]))
        return
    robot, listen, timeout_s, x, y = sys.argv[1], sys.argv[2], float(sys.argv[3]), float(sys.argv[4]), float(sys.argv[5])
    serve(listen, lambda session: run(session, robot, timeout_s, x, y))


if __name__ == "__main__":
    main()
