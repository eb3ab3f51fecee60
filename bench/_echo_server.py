"""A bare Zenoh echo queryable: the latency floor the model server is measured against.

    python bench/_echo_server.py ENDPOINT KEY PAYLOAD_BYTES

Replies to every query on KEY with a fixed payload of PAYLOAD_BYTES bytes; runs until SIGTERM.
"""

import signal
import sys
import threading

import zenoh

endpoint, key, size = sys.argv[1], sys.argv[2], int(sys.argv[3])
payload = bytes(size)
stop = threading.Event()
signal.signal(signal.SIGTERM, lambda *_: stop.set())
conf = zenoh.Config()
conf.insert_json5("mode", '"peer"')
conf.insert_json5("listen/endpoints", f'["{endpoint}"]')
conf.insert_json5("scouting/multicast/enabled", "false")
with zenoh.open(conf) as session:
    q = session.declare_queryable(key, lambda query: query.reply(query.key_expr, payload))
    print("ready", flush=True)
    stop.wait()
    q.undeclare()
