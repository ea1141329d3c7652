"""A stand-in back end for the transport tests: a real process that acknowledges every edge.

    python tests/_peer_ack.py ENDPOINT [--drop-first N]

Listens on ENDPOINT, acks each valid Edge on frontend/edge, prints 'ready' and then one line per ack.
With --ignore N it ignores (does not ack) the first N edges, to exercise re-sending.
"""
import sys
import threading
import time

from shared.messages import Ack, Edge
from shared.transport import Bus, TransportConfig


def main() -> None:
    endpoint = sys.argv[1]
    ignore = int(sys.argv[3]) if len(sys.argv) > 3 and sys.argv[2] == "--ignore" else 0
    bus = Bus(TransportConfig(listen=[endpoint]), name="backend")
    seen = {"n": 0}
    lock = threading.Lock()

    def on_edge(e: Edge) -> None:
        with lock:
            seen["n"] += 1
            if seen["n"] <= ignore:
                return
        bus.publish("backend/ack", Ack(kind="edge", key=e.to_node))
        print(f"ack {e.to_node}", flush=True)

    bus.subscribe("frontend/edge", on_edge, kind=Edge)
    print("ready", flush=True)
    try:
        while True:
            time.sleep(0.2)
            if bus.stats.get("dropped:frontend/edge"):
                print(f"dropped {bus.stats['dropped:frontend/edge']}", flush=True)
                bus.stats["dropped:frontend/edge"] = 0
    finally:
        bus.close()


if __name__ == "__main__":
    main()
