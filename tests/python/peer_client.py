"""What the test's Python clients share: a Zenoh peer listening where the robot connects, one
JSON answer on standard output (or one line on standard error and exit status 1), and floats
sent as their 64 bits."""

import json
import os
import struct
import sys
import traceback

import zenoh


def bits(v):
    """A float as its 64 bits (exact through JSON), an array element-wise, an integer as is."""
    if isinstance(v, float):
        return struct.unpack("<Q", struct.pack("<d", v))[0]
    if isinstance(v, (list, tuple)):
        return [bits(x) for x in v]
    return v


def serve(listen, run):
    """Opens a peer listening on `listen`, prints `run(session)` as JSON, and exits (never a
    hang: Zenoh's callback threads must not hold the interpreter's exit)."""
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps([listen]))
    session = zenoh.open(conf)
    status = 1
    try:
        print(json.dumps(run(session)), flush=True)
        status = 0
    except Exception:
        print(traceback.format_exc().strip().replace("\n", " | "), file=sys.stderr, flush=True)
    finally:
        session.close()
    sys.stdout.flush()
    os._exit(status)
