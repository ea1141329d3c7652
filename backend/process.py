"""The back-end process: ``relnav backend --map DIR``.

Wires a :class:`backend.service.BackEnd` to the transport (:mod:`shared.transport`) and to a
journal in ``DIR/journal.bin``; it only moves messages:

- in: ``frontend/edge``, ``frontend/keyframe`` (from the front end), ``operator/goal``,
  ``operator/loop_closure`` (from the viewer, an operator or another robot);
- out: ``backend/ack`` (after the journal is flushed), ``backend/goal`` (goals in the current
  node's coordinates, again after every new node and every map update), ``backend/map``
  (:class:`shared.messages.MapUpdate` for live viewers, at most twice a second, when it changed).

Loop closures are screened (PCM) as they arrive; GNC over the whole graph runs when new ones have
come and the inbox is idle (at most every ``robust_period_s`` of :class:`backend.config.BackendConfig`,
``--config FILE``) and before the map is saved.
On start it rebuilds the graph from the journal, so a crash or restart loses nothing that was
acknowledged; the front end re-sends what was not. On SIGINT / SIGTERM it saves the map as
``DIR/map`` (g2o graph, keyframes, metadata) and exits. Malformed messages are dropped and counted
by the transport; messages the back end cannot use are logged and counted, never fatal.
"""

from __future__ import annotations

import logging
import queue
import signal
import sys
import threading
import time
from pathlib import Path

from backend.config import BackendConfig
from shared.messages import Ack, Edge, Goal, Keyframe, LoopClosure, MapUpdate
from shared.transport import Bus, TransportConfig

__all__ = ["BackendProcess", "add_arguments", "main"]

log = logging.getLogger("relnav.backend")


class BackendProcess:
    """The back end behind a bus. ``run()`` loops until :meth:`stop` (or a signal)."""

    def __init__(self, map_dir: Path, transport: TransportConfig, place_recognition: bool = False,
                 cfg: BackendConfig | None = None):
        from backend.service import BackEnd
        from backend.store import Journal

        self.map_dir = Path(map_dir)
        self.map_dir.mkdir(parents=True, exist_ok=True)
        self.journal = Journal(self.map_dir / "journal.bin")
        from backend.incremental import IncrementalOptimizer

        # iSAM2 in a worker process: storing and acknowledging an edge never waits for an update.
        self.cfg = cfg or BackendConfig()
        self.backend = BackEnd(journal=self.journal, optimizer=IncrementalOptimizer(kind="process"), cfg=self.cfg)
        restored = self.journal.messages
        if restored:
            self.backend.restore(restored)
        self.restored = len(restored)
        # Place recognition runs in its own thread (about 0.2 s per keyframe): storing and
        # acknowledging a keyframe never waits for it. Its loop closures come back through the
        # inbox and are journaled, screened and optimised like any other.
        self.recognizer = None
        self._kf_jobs: queue.Queue = queue.Queue()
        if place_recognition:
            from backend.place_recognition import PlaceRecognizer

            self.recognizer = PlaceRecognizer()
            for m in restored:
                if isinstance(m, Keyframe) and m.color and m.depth:
                    self.recognizer.index(m)
            self._pr_thread = threading.Thread(target=self._recognise, name="relnav-place-recognition",
                                               daemon=True)
            self._pr_thread.start()
        # PCM screens every loop closure as it comes; GNC over the whole graph (robust_batch) runs
        # when loop closures have arrived and the inbox is idle, at most every cfg.robust_period_s,
        # and at close.
        self._new_loops = 0
        self.inbox: queue.Queue = queue.Queue()
        self._stop = threading.Event()
        self.handled = 0
        self.errors = 0
        self.bus = Bus(transport, name="backend")
        for topic, kind in (("frontend/edge", Edge), ("frontend/keyframe", Keyframe),
                            ("operator/goal", Goal), ("operator/loop_closure", LoopClosure)):
            self.bus.subscribe(topic, self.inbox.put, kind=kind)

    def _send(self, out: list) -> None:
        for m in out:
            if isinstance(m, Ack):
                self.bus.publish("backend/ack", m)
            elif isinstance(m, Goal):
                self.bus.publish("backend/goal", m)

    def _recognise(self) -> None:
        while True:
            job = self._kf_jobs.get()
            if job is None:
                return
            kf, extra = job
            try:
                for lc in self.recognizer.add(kf, extra_candidates=extra):
                    self.inbox.put(lc)
            except Exception:
                self.errors += 1
                log.exception("place recognition failed on node %d", kf.node)

    def _handle(self, msg) -> None:
        if (self.recognizer is not None and isinstance(msg, Keyframe) and msg.color and msg.depth
                and msg.node not in self.backend.keyframes):
            self._kf_jobs.put((msg, self.backend.keyframe_candidates(msg.node)))
        if isinstance(msg, LoopClosure):
            self._new_loops += 1
        try:
            self._send(self.backend.handle(msg))
        except Exception:  # a bug on one message must not take the map down: log, count, go on
            self.errors += 1
            log.exception("failed to handle %s", type(msg).__name__)

    def step(self, timeout: float) -> int:
        """Handle what has arrived (waiting up to ``timeout`` for the first); returns the count."""
        n = 0
        try:
            msg = self.inbox.get(timeout=timeout)
        except queue.Empty:
            return 0
        while True:
            self._handle(msg)
            n += 1
            try:
                msg = self.inbox.get_nowait()
            except queue.Empty:
                break
        self.handled += n
        return n

    def map_update(self) -> MapUpdate:
        """The current map for viewers (``backend/map``)."""
        return self.backend.map_update()

    def _robust(self) -> None:
        self._new_loops = 0
        try:
            self._send(self.backend.robust_batch())
        except Exception:
            self.errors += 1
            log.exception("robust (GNC) optimisation failed")

    def run(self) -> None:
        next_poll = time.monotonic()
        next_map = time.monotonic()
        c = self.cfg
        next_robust = time.monotonic() + c.robust_period_s
        published = None
        while not self._stop.is_set():
            self.step(c.poll_s)
            now = time.monotonic()
            if now >= next_poll:
                try:
                    self._send(self.backend.poll())
                except Exception:
                    self.errors += 1
                    log.exception("map update failed")
                next_poll = now + c.poll_s
            if self._new_loops and now >= next_robust and self.inbox.empty():
                self._robust()
                next_robust = time.monotonic() + c.robust_period_s
            if now >= next_map and self.backend.edges:
                key = self.backend.map_key()
                if key != published:  # only when the map changed (new nodes or a new optimisation)
                    try:
                        self.bus.publish("backend/map", self.map_update())
                        published = key
                    except Exception:
                        self.errors += 1
                        log.exception("publishing the map failed")
                next_map = now + c.map_period_s

    def stop(self) -> None:
        self._stop.set()

    def close(self, save: bool = True) -> Path | None:
        path = None
        if self.recognizer is not None:
            self._kf_jobs.put(None)
            self._pr_thread.join(timeout=30)
            while not self.inbox.empty():  # loop closures found after the last poll
                self._handle(self.inbox.get_nowait())
        if save and self.backend.in_graph:
            self._robust()  # the saved map holds only the loop closures GNC keeps
        if save:
            path = self.backend.save_map(self.map_dir / "map")  # odometry + accepted loop closures, batch
        self.backend.opt.close()
        self.journal.close()
        self.bus.close()
        return path


def add_arguments(p) -> None:
    p.add_argument("--map", required=True, type=Path, help="map folder (journal.bin inside; created if missing)")
    p.add_argument("--listen", action="append", default=None,
                   help="zenoh endpoint to listen on (default tcp/127.0.0.1:7447); repeatable")
    p.add_argument("--connect", action="append", default=[], help="zenoh endpoint to connect to; repeatable")
    p.add_argument("--place-recognition", action="store_true",
                   help="search every keyframe with images for loop closures")
    p.add_argument("--config", type=Path, default=None,
                   help="back-end TOML (backend.config.BackendConfig: probabilities, periods)")


def main(args) -> int:
    logging.basicConfig(level=logging.INFO, format="relnav backend: %(message)s")
    try:
        from shared.config import load

        bcfg = load(args.config, BackendConfig) if args.config else BackendConfig()
        cfg = TransportConfig(listen=args.listen or ["tcp/127.0.0.1:7447"], connect=args.connect)
        proc = BackendProcess(args.map, cfg, place_recognition=args.place_recognition, cfg=bcfg)
    except (ValueError, OSError, RuntimeError) as e:
        print(f"relnav backend: {e}", file=sys.stderr)
        return 2
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: proc.stop())
    print(f"relnav backend: listening on {', '.join(cfg.listen)}; map {args.map.resolve()} "
          f"({proc.restored} records restored from the journal)", flush=True)
    try:
        proc.run()
    finally:
        path = proc.close()
        b = proc.backend
        print(f"relnav backend: handled {proc.handled} messages, {len(b.edges)} edges, "
              f"{len(b.keyframes)} keyframes, {len(b.in_graph)} loop closures; dropped "
              f"{sum(v for k, v in proc.bus.stats.items() if k.startswith('dropped'))} malformed, "
              f"{proc.errors} failed"
              + (f"; map saved to {path}" if path else ""), flush=True)
    return 0
