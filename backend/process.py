"""The back-end process: ``relnav backend --map DIR``.

Wires a :class:`backend.service.BackEnd` to the transport (:mod:`shared.transport`) and to a
journal in ``DIR/journal.bin``; it only moves messages:

- in: ``frontend/edge``, ``frontend/keyframe`` (from the front end), ``operator/goal``,
  ``operator/loop_closure`` (from the viewer, an operator or another robot);
- out: ``backend/ack`` (after the journal is flushed), ``backend/reject`` (a message refused, and
  why: :mod:`backend.validation`), ``backend/goal`` (goals in the current node's coordinates, again
  after every new node and every map update), ``backend/map`` (:class:`shared.messages.MapUpdate`
  for live viewers, at most twice a second, when it changed).

The folder is locked (``DIR/lock``, :class:`backend.store.MapLock`): a second back end on it stops
at once naming the first one's pid. Each run draws a random back-end id, announced in its
liveliness token ``<prefix>/alive/backend/<id hex>`` and put into every Ack, Reject and Goal it
sends (signed with HMAC-SHA256 when ``RELNAV_ACK_SECRET`` is set), so that front ends believe
only the back end they see (``shared/transport.py``).

Loop closures are screened (PCM) as they arrive; GNC over the whole graph runs when new ones have
come and the inbox is idle (at most every ``robust_period_s`` of :class:`backend.config.BackendConfig`,
``--config FILE``) and before the map is saved.
On start it rebuilds the graph from the journal, so a crash or restart loses nothing that was
acknowledged; the front end re-sends what was not; journal records this version refuses are skipped
and counted. On SIGINT / SIGTERM it saves the map as ``DIR/map`` (g2o graph, keyframes, metadata)
and exits; if the optimised map cannot be saved it saves the unoptimised one, and if that fails too
it says so and exits with code 1 (the journal has everything; restarting rebuilds the map). Closing
is bounded (``close_timeout_s``); a second signal exits at once. Malformed messages are dropped and
counted by the transport; messages the back end refuses are answered, logged once per kind and
counted, never fatal. A dead optimiser worker is replaced and given the whole graph.
"""

from __future__ import annotations

import logging
import os
import queue
import secrets
import signal
import sys
import threading
import time
from pathlib import Path

from backend.config import BackendConfig
from shared.messages import Ack, Edge, Goal, Keyframe, LoopClosure, MapUpdate, Reject
from shared.transport import Bus, LogOnce, TransportConfig, secret_from_env, stamp

__all__ = ["BackendProcess", "add_arguments", "main"]

log = logging.getLogger("relnav.backend")


class BackendProcess:
    """The back end behind a bus. ``run()`` loops until :meth:`stop` (or a signal)."""

    def __init__(self, map_dir: Path, transport: TransportConfig, place_recognition: bool = False,
                 cfg: BackendConfig | None = None, secret: bytes | None = None):
        from backend.maplock import MapLock

        self.map_dir = Path(map_dir)
        self.lock = MapLock(self.map_dir)  # first, before anything heavy: raises StoreError naming the holder
        from backend.service import BackEnd
        from backend.store import Journal

        if self.lock.took_over:
            log.info("took over the lock of %s from pid %d (no longer running)", self.map_dir, self.lock.took_over)
        try:
            self._open(transport, place_recognition, cfg, secret, BackEnd, Journal)
        except BaseException:
            self.lock.release()
            raise

    def _open(self, transport, place_recognition, cfg, secret, BackEnd, Journal) -> None:
        self.journal = Journal(self.map_dir / "journal.bin")
        from backend.incremental import IncrementalOptimizer

        # iSAM2 in a worker process: storing and acknowledging an edge never waits for an update.
        self.cfg = cfg or BackendConfig()
        self.secret = secret
        self.backend_id = secrets.randbits(62) | 1
        self.backend = BackEnd(journal=self.journal, optimizer=IncrementalOptimizer(kind="process"), cfg=self.cfg)
        restored = self.journal.messages
        # Place recognition runs in its own thread (about 0.2 s per keyframe): storing and
        # acknowledging a keyframe never waits for it. Its loop closures come back through the
        # inbox and are journaled, screened and optimised like any other.
        self.recognizer = None
        self._kf_jobs: queue.Queue = queue.Queue()
        if place_recognition:
            from backend.place_recognition import PlaceRecognizer

            self.recognizer = PlaceRecognizer()
            self.backend.place_recognizer = self.recognizer  # indexes the restored keyframes
        if restored:
            self.backend.restore(restored)
        self.backend.place_recognizer = None  # from now on searched in the thread, not inline
        refused = sum(v for k, v in self.backend.counts.items() if k.startswith("journal_skipped"))
        self.restored = len(restored) - refused  # records replayed into the map
        self.skipped = len(self.journal.skipped) + refused  # unreadable, or refused by this version
        if self.recognizer is not None:
            self.backend.on_new_keyframe = self._queue_keyframe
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
        self.failures = LogOnce(log, what="failures")
        self.optimizer_restarts = 0
        self.save_problem: str | None = None
        self.bus = Bus(transport, name="backend", instance=f"{self.backend_id:016x}")
        for topic, kind in (("frontend/edge", Edge), ("frontend/keyframe", Keyframe),
                            ("operator/goal", Goal), ("operator/loop_closure", LoopClosure)):
            self.bus.subscribe(topic, self.inbox.put, kind=kind)

    def _send(self, out: list) -> None:
        for m in out:
            if isinstance(m, Ack):
                self.bus.publish("backend/ack", stamp(m, self.backend_id, self.secret))
            elif isinstance(m, Reject):
                self.bus.publish("backend/reject", stamp(m, self.backend_id, self.secret))
            elif isinstance(m, Goal):
                self.bus.publish("backend/goal", stamp(m, self.backend_id, self.secret))

    def _queue_keyframe(self, kf: Keyframe) -> None:
        if kf.color and kf.depth:
            self._kf_jobs.put((kf, self.backend.keyframe_candidates(kf.node)))

    def _fail(self, what: str) -> None:
        self.errors += 1
        self.failures.note(what, what, exc_info=True)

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
                self._fail("place recognition failed")

    def _handle(self, msg) -> None:
        if isinstance(msg, LoopClosure):
            self._new_loops += 1
        try:
            self._send(self.backend.handle(msg))
        except Exception:  # a bug on one message must not take the map down: log, count, go on
            self._fail(f"failed to handle a {type(msg).__name__}")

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
            self._fail("robust (GNC) optimisation failed")

    def _check_optimizer(self) -> None:
        """A dead iSAM2 worker is replaced (at most every 5 s) and given the whole graph."""
        if self.backend.opt.alive or time.monotonic() < getattr(self, "_next_restart", 0.0):
            return
        from backend.incremental import IncrementalOptimizer

        self._next_restart = time.monotonic() + 5.0
        self.optimizer_restarts += 1
        log.warning("the optimiser worker died; starting a new one with the whole graph")
        try:
            self.backend.restart_optimizer(IncrementalOptimizer(kind="process"))
        except Exception:
            self._fail("restarting the optimiser failed")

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
                self._check_optimizer()
                try:
                    self._send(self.backend.poll())
                except Exception:
                    self._fail("map update failed")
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
                        self._fail("publishing the map failed")
                next_map = now + c.map_period_s

    def stop(self) -> None:
        self._stop.set()

    def close(self, save: bool = True) -> Path | None:
        """Stop, save the map (``DIR/map``) and release everything. Never raises: what fails is
        logged and, for the map, kept in :attr:`save_problem` (the journal keeps everything)."""
        path = None

        def step(what, fn):
            try:
                return fn()
            except Exception:
                self._fail(what)
                return None

        if self.recognizer is not None:
            self._kf_jobs.put(None)
            self._pr_thread.join(timeout=30)
            while not self.inbox.empty():  # loop closures found after the last poll
                self._handle(self.inbox.get_nowait())
        if save and self.backend.in_graph:
            self._robust()  # the saved map holds only the loop closures GNC keeps
        if save:
            path = self._save()
        step("stopping the optimiser", self.backend.opt.close)
        step("closing the journal", self.journal.close)
        step("closing the zenoh session", self.bus.close)
        step("releasing the lock", self.lock.release)
        return path

    def _save(self) -> Path | None:
        from backend.store import save_map

        target = self.map_dir / "map"
        try:
            return self.backend.save_map(target)  # odometry + accepted loop closures, batch
        except Exception as e:
            first = f"{type(e).__name__}: {e}"
            log.error("could not save the optimised map (%s); saving the unoptimised graph", first)
        try:
            pg = self.backend._graph()
            return save_map(target, pg, self.backend.keyframes,
                            extra={"optimised": False, "sessions": self.backend.sessions_summary()})
        except Exception as e:
            self.save_problem = (f"could not save the map ({first}; unoptimised: {type(e).__name__}: {e}); "
                                 f"the journal {self.journal.path} has everything: restart the back end to rebuild it")
            log.error("%s", self.save_problem)
            return None


def add_arguments(p) -> None:
    p.add_argument("--map", required=True, type=Path, help="map folder (journal.bin inside; created if missing)")
    p.add_argument("--listen", action="append", default=None,
                   help="zenoh endpoint to listen on (default tcp/127.0.0.1:7447); repeatable")
    p.add_argument("--connect", action="append", default=[], help="zenoh endpoint to connect to; repeatable")
    p.add_argument("--place-recognition", action="store_true",
                   help="search every keyframe with images for loop closures")
    p.add_argument("--config", type=Path, default=None,
                   help="back-end TOML (backend.config.BackendConfig: probabilities, periods)")
    p.add_argument("--zenoh-config", type=Path, default=None,
                   help="zenoh JSON5 configuration to start from (TLS, access control); default "
                        "$RELNAV_ZENOH_CONFIG if set")
    p.add_argument("--close-timeout", type=float, default=120.0,
                   help="seconds allowed for saving the map and closing on exit (default 120)")


def main(args) -> int:
    logging.basicConfig(level=logging.INFO, format="relnav backend: %(message)s")
    # Signals from the very start: one that comes while the journal is replayed stops the back end
    # as soon as it is up (it then saves the map); a second one exits at once.
    stopping = threading.Event()
    holder: list = []

    def on_signal(*_):
        if stopping.is_set():  # a second signal: no more waiting
            print("relnav backend: interrupted again; exiting without saving (the journal has everything)",
                  file=sys.stderr, flush=True)
            os._exit(130)
        stopping.set()
        if holder:
            holder[0].stop()

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, on_signal)
    try:
        from shared.config import load

        bcfg = load(args.config, BackendConfig) if args.config else BackendConfig()
        cfg = TransportConfig(listen=args.listen or ["tcp/127.0.0.1:7447"], connect=args.connect,
                              zenoh_config=str(args.zenoh_config or ""))
        proc = BackendProcess(args.map, cfg, place_recognition=args.place_recognition, cfg=bcfg,
                              secret=secret_from_env())
    except (ValueError, OSError, RuntimeError) as e:
        print(f"relnav backend: {e}", file=sys.stderr)
        return 2
    holder.append(proc)
    if stopping.is_set():
        proc.stop()
    skipped = f", {proc.skipped} skipped" if proc.skipped else ""
    print(f"relnav backend: listening on {', '.join(cfg.listen)}; map {args.map.resolve()} "
          f"({proc.restored} records restored from the journal{skipped}); "
          f"back-end id {proc.backend_id:016x}"
          + ("; acks signed" if proc.secret else ""), flush=True)
    try:
        proc.run()
    finally:
        def too_slow():
            print(f"relnav backend: closing took more than {args.close_timeout:g} s; exiting now (the journal "
                  f"{proc.journal.path} has everything)", file=sys.stderr, flush=True)
            os._exit(1)

        watchdog = threading.Timer(args.close_timeout, too_slow)
        watchdog.daemon = True
        watchdog.start()
        proc._stop.set()
        path = proc.close()
        watchdog.cancel()
        b = proc.backend
        refused = sum(v for k, v in b.counts.items() if k.startswith("refused"))
        print(f"relnav backend: handled {proc.handled} messages, {len(b.edges)} edges, "
              f"{len(b.keyframes)} keyframes, {len(b.in_graph)} loop closures, {len(b.sessions)} flights; "
              f"refused {refused}, dropped "
              f"{sum(v for k, v in proc.bus.stats.items() if k.startswith('dropped'))} malformed, "
              f"{proc.errors} failed"
              + (f"; map saved to {path}" if path else ""), flush=True)
        if proc.save_problem:
            print(f"relnav backend: {proc.save_problem}", file=sys.stderr, flush=True)
    return 1 if proc.save_problem else 0
