"""Incremental optimisation with iSAM2, off the caller's thread.

:class:`Isam2Core` is the algorithm (no threads, no I/O): it takes edges and loop closures in
batches, updates GTSAM's iSAM2 once per batch, and gives the estimate; ``batch_lm()`` re-solves
the whole graph with Levenberg-Marquardt and restarts iSAM2 from that solution.

:class:`IncrementalOptimizer` runs an :class:`Isam2Core` in a worker so that accepting an edge
never waits for an optimisation: :meth:`~IncrementalOptimizer.add` only appends to a queue (O(1)).
The worker drains everything queued, runs one iSAM2 update and publishes the estimate.

Correlated odometry factors (``backend/correlated.py``: linear containers over three nodes) are
linearised where iSAM2's estimate puts their nodes when they arrive. Whenever iSAM2 relinearises
variables, the correlated factors whose linearisation point is then more than the relinearisation
threshold from iSAM2's are rebuilt there and swapped in (``removeFactorIndices``), as iSAM2
relinearises its own factors: with the next update (:meth:`Isam2Core.update`: no update of its own,
which would re-eliminate and count towards ``relinearize_skip``), or at once when the worker is idle
(:meth:`Isam2Core.relinearize`). (A ``gtsam.CustomFactor`` instead: its Python callback receives a copy of the whole
``Values`` in these bindings, so each call grows with the graph: 36 s for one relinearisation pass
at 2,000 nodes, measured.) ``batch_lm()`` solves with every correlated factor relinearised to a
fixed point.

Two worker kinds. ``"process"`` (default): a child process. GTSAM's Python bindings hold the GIL
for the whole of an update (measured: a 0.47 s LM call stalls every other Python thread for
0.46 s), so only a separate process keeps the accept path under a millisecond while an update runs.
``"thread"``: a thread in this process, for deterministic tests and small graphs; its accept latency
is bounded by the GIL, not by the queue.
"""

from __future__ import annotations

import multiprocessing as mp
import queue
import struct
import threading
import time
from collections import deque

import gtsam
import numpy as np

from backend.graph import PoseGraph, edge_pose3
from shared.messages import Edge, LoopClosure, NodeGuess, decode, encode

__all__ = ["Isam2Core", "Snapshot", "IncrementalOptimizer", "SyncOptimizer"]


class Snapshot:
    """An optimised map: node ids (int64, n) and poses ``[x, y, z, yaw]`` in W (float64, n x 4),
    with the sequence number of the last input it includes and the time it was published."""

    __slots__ = ("seq", "nodes", "pose4", "t_published", "version", "settled")

    def __init__(self, seq: int, nodes: np.ndarray, pose4: np.ndarray, version: int = 0, settled: bool = True):
        self.settled = settled  # False: taken before the worker's idle relinearisation
        self.seq = seq
        self.nodes = nodes
        self.pose4 = pose4
        self.version = version
        self.t_published = time.perf_counter()

    def as_dict(self) -> dict[int, np.ndarray]:
        return {int(n): p for n, p in zip(self.nodes, self.pose4)}

    def to_bytes(self) -> bytes:
        n = len(self.nodes)
        return struct.pack("<qqqq", self.seq, self.version, n, int(self.settled)) + \
            self.nodes.astype("<i8").tobytes() + self.pose4.astype("<f8").tobytes()

    @classmethod
    def from_bytes(cls, b: bytes) -> "Snapshot":
        seq, version, n, settled = struct.unpack_from("<qqqq", b)
        nodes = np.frombuffer(b, dtype="<i8", count=n, offset=32)
        pose4 = np.frombuffer(b, dtype="<f8", count=4 * n, offset=32 + 8 * n).reshape(n, 4)
        return cls(seq, nodes, pose4, version, bool(settled))


def _pose4_array(values: gtsam.Values) -> tuple[np.ndarray, np.ndarray]:
    keys = np.array(sorted(values.keys()), dtype=np.int64)
    M = gtsam.utilities.extractPose3(values)  # rows: R (row-major 9), t (3), in key order
    order = np.argsort(np.array(list(values.keys()), dtype=np.int64))
    M = M[order]
    yaw = np.arctan2(M[:, 3], M[:, 0])  # R[1,0], R[0,0]
    return keys, np.column_stack([M[:, 9:12], yaw])


class Isam2Core:
    """Pose graph + iSAM2. ``add(items)`` then ``update()``; ``snapshot()`` for the estimate.

    Bad input (an edge from an unknown node to a known one, a loop closure to an unknown node) is
    recorded in ``rejected`` and skipped; it never stops the worker."""

    def __init__(self, relinearize_threshold: float = 0.05, relinearize_skip: int = 5,
                 factorization: str = "CHOLESKY"):
        # Relinearisation 0.05 / every 5th update: measured at 5,000 nodes with 1,000-node loops,
        # median update 0.8 ms, p99 77 ms, 3 cm from batch LM; (0.01, 1) gives 3.1 / 108 ms, 6 mm.
        self.params = gtsam.ISAM2Params()
        self.params.setFactorization(factorization)
        self.params.setRelinearizeThreshold(relinearize_threshold)
        self.params.relinearizeSkip = relinearize_skip
        self.fallbacks = 0
        self._last = gtsam.Values()
        self._last_version = -1
        self.isam = gtsam.ISAM2(self.params)
        self.graph = PoseGraph()
        self.container_threshold = float(relinearize_threshold)  # rad / m, for correlated factors
        self._isam_idx: list[int] = []  # graph factor k -> its index in iSAM2
        self._swap: list[int] = []  # correlated factors rebuilt, to replace theirs in iSAM2 next update
        self._sent_factors = 0
        self._new_values = gtsam.Values()
        self.seq = 0  # sequence number of the last input taken
        self.version = 0
        self.rejected: list[str] = []

    def _pose(self, node: int) -> gtsam.Pose3:
        if self._new_values.exists(node):
            return self._new_values.atPose3(node)
        if self._last_version == self.version and self._last.exists(node):
            return self._last.atPose3(node)  # the estimate of the last published map: the current one
        return self.isam.calculateEstimatePose3(node)

    def _parent_pose(self, node: int) -> gtsam.Pose3:
        """:meth:`_pose`, or the graph's dead-reckoned pose of a node added by the same call."""
        if self._new_values.exists(node) or self.isam.valueExists(node):
            return self._pose(node)
        return self.graph.estimate.atPose3(node)

    def _lin_pose(self, node: int) -> gtsam.Pose3:
        """Where a new correlated factor is linearised: iSAM2's linearisation point (where iSAM2
        linearises it), a new node's initial value, or (a node added by the same call, when waiting
        edges join) the graph's dead-reckoned pose; its new node where :meth:`_insert_new` puts it
        (the parent's estimate composed with the edge)."""
        if self._new_values.exists(node):
            return self._new_values.atPose3(node)
        theta = self.isam.getLinearizationPoint()
        if theta.exists(node):
            return theta.atPose3(node)
        return self.graph.estimate.atPose3(node)

    def add(self, item, seq: int | None = None) -> None:
        """Take one Edge, LoopClosure or NodeGuess (the first node of a part of the map that no
        edge joins to the rest: ``backend/parts.py``); not yet optimised: call :meth:`update`."""
        try:
            if isinstance(item, NodeGuess):
                from backend.parts import add_node_guess

                if add_node_guess(self.graph, item.node, item.pose, item.anchor):
                    self._new_values.insert(item.node, self.graph.estimate.atPose3(item.node))
            elif isinstance(item, Edge):
                self._insert_new(self.graph.add_edge(item, pose_of=self._lin_pose, parent_of=self._parent_pose))
            elif isinstance(item, LoopClosure):
                self.graph.add_loop_closure(item)
            else:
                raise TypeError(f"cannot add {type(item).__name__}")
        except ValueError as e:  # GraphError: reported, never fatal for the worker
            self.rejected.append(str(e))
        if seq is not None:
            self.seq = seq

    def add_many(self, items, seqs=None) -> None:
        """:meth:`add` for many inputs in order; runs of edges go in one vectorised pass
        (:meth:`backend.graph.PoseGraph.add_edges`)."""
        items = list(items)
        seqs = [None] * len(items) if seqs is None else list(seqs)
        k = 0
        while k < len(items):
            if not isinstance(items[k], Edge):
                self.add(items[k], seqs[k])
                k += 1
                continue
            m = k
            while m < len(items) and isinstance(items[m], Edge):
                m += 1
            self._insert_new(self.graph.add_edges(items[k:m], pose_of=self._lin_pose, errors=self.rejected,
                                                  parent_of=self._parent_pose))
            for s in seqs[k:m]:
                if s is not None:
                    self.seq = s
            k = m

    def _insert_new(self, idx) -> None:
        first = self.graph.first_node
        if first is not None and not self.isam.valueExists(first) and not self._new_values.exists(first):
            self._new_values.insert(first, self.graph.estimate.atPose3(first))
        for k in idx:  # new nodes start from the latest estimate of their parent
            r = self.graph.records[k]
            if not self._new_values.exists(r.j) and not self.isam.valueExists(r.j):
                self._new_values.insert(r.j, self._pose(r.i).compose(edge_pose3(r.translation, r.yaw)))

    def update(self) -> bool:
        """One iSAM2 update with everything added since the last one. Returns False if nothing new."""
        n = self.graph.graph.size()
        if n == self._sent_factors and self._new_values.size() == 0 and not self._swap:
            return False
        new = gtsam.NonlinearFactorGraph()
        swap, self._swap = self._swap, []  # correlated factors rebuilt after the last relinearisation
        for k in swap:
            new.add(self.graph.graph.at(k))
        for k in range(self._sent_factors, n):
            new.add(self.graph.graph.at(k))
        try:
            r = self.isam.update(new, self._new_values, [self._isam_idx[k] for k in swap])
            idx = [int(k) for k in r.getNewFactorsIndices()]
            for k, i in zip(swap, idx):
                self._isam_idx[k] = i
            self._isam_idx += idx[len(swap):]
            if r.getVariablesRelinearized() and self.graph.correlated:
                # rebuilt now at iSAM2's new linearisation point, swapped in with the next update
                self._swap = self.graph.relinearize(self.isam.getLinearizationPoint(), self.container_threshold,
                                                    nodes=r.getMarkedKeys())
        except RuntimeError:
            # Cholesky declared the system indeterminate. This happens on long chains without loop
            # closures: yaw, and so position, uncertainty grows to tens of degrees / metres while
            # roll and pitch stay held at 1e-5 rad (measured: a 3,600-node chain of the benchmark's
            # long-loop flight). Restart iSAM2 with QR (about 1.5x slower per update, robust) from
            # the last estimate.
            if self.params.getFactorization() == "QR":
                raise
            self._restart_qr()
        self._sent_factors = n
        self._new_values = gtsam.Values()
        self.version += 1
        return True

    def _restart_qr(self) -> None:
        self.fallbacks += 1
        self.params.setFactorization("QR")
        vals = gtsam.Values()
        for k in self.graph.estimate.keys():
            if self._new_values.exists(k):
                vals.insert(k, self._new_values.atPose3(k))
            elif self._last.exists(k):
                vals.insert(k, self._last.atPose3(k))
            else:
                vals.insert(k, self.graph.estimate.atPose3(k))
        self._restart(vals)

    def _restart(self, vals: gtsam.Values) -> None:
        """A new iSAM2 over the whole graph from ``vals`` (factor indices are the graph's again;
        correlated factors not linearised at ``vals`` are rebuilt there first)."""
        if self.graph.correlated:
            self.graph.relinearize(vals, threshold=1e-9)
        self.isam = gtsam.ISAM2(self.params)
        self.isam.update(self.graph.graph, vals)
        self._isam_idx = list(range(self.graph.graph.size()))
        self._swap = []

    def relinearize(self) -> int:
        """Relinearise every variable whose delta exceeds the threshold, now (regardless of
        ``relinearize_skip``), and swap in the correlated factors that moved with them
        (:meth:`_swap_correlated`): what the worker does when it is idle. Returns how many
        variables and factors were."""
        try:
            r = self.isam.update(gtsam.NonlinearFactorGraph(), gtsam.Values(), force_relinearize=True)
            n = int(r.getVariablesRelinearized())
            if n and self.graph.correlated:
                n += self._swap_correlated(r.getMarkedKeys())
        except RuntimeError:
            if self.params.getFactorization() == "QR":
                raise
            self._restart_qr()
            n = 0
        self.version += 1
        return n

    def _swap_correlated(self, nodes=None) -> int:
        """After iSAM2 relinearised variables: the correlated factors whose linearisation point is
        now more than the relinearisation threshold from iSAM2's are rebuilt at iSAM2's (where
        iSAM2 linearises them: exact there) and swapped in by a second update, as iSAM2 relinearises
        its own factors. (Swapping them into the relinearising update itself, built at the
        estimate, does not converge; rebuilding every factor whose point moved at all costs a
        re-elimination per update: measured.) Returns how many were swapped."""
        ks = sorted(set(self._swap) | set(self.graph.relinearize(self.isam.getLinearizationPoint(),
                                                                 self.container_threshold, nodes=nodes)))
        self._swap = []
        if ks:
            new = gtsam.NonlinearFactorGraph()
            for k in ks:
                new.add(self.graph.graph.at(k))
            r = self.isam.update(new, gtsam.Values(), [self._isam_idx[k] for k in ks])
            for k, i in zip(ks, r.getNewFactorsIndices()):
                self._isam_idx[k] = int(i)
        return len(ks)

    def estimate(self) -> gtsam.Values:
        self._last = self.isam.calculateEstimate()
        self._last_version = self.version
        return self._last

    def snapshot(self, settled: bool = True) -> Snapshot:
        nodes, pose4 = _pose4_array(self.estimate()) if self._sent_factors else (np.zeros(0, np.int64), np.zeros((0, 4)))
        return Snapshot(self.seq, nodes, pose4, self.version, settled)

    def batch_lm(self) -> None:
        """Levenberg-Marquardt on the whole graph from the current estimate (correlated factors
        relinearised to a fixed point, :meth:`backend.graph.PoseGraph.optimize`), then restart
        iSAM2 there."""
        self.update()
        vals = self.graph.optimize(initial=self.estimate())
        self._restart(vals)
        self.version += 1


class SyncOptimizer:
    """The :class:`IncrementalOptimizer` interface without a worker: each ``add`` updates at once.
    For deterministic offline runs and tests."""

    def __init__(self, **core_kwargs):
        self._kw = core_kwargs
        self.core = Isam2Core(**core_kwargs)
        self._seq = 0
        self._snap: Snapshot | None = None

    def add(self, msg) -> int:
        self._seq += 1
        self.core.add(msg, self._seq)
        self.core.update()
        self._snap = None
        return self._seq

    def rebuild(self, items) -> int:
        self.core = Isam2Core(**self._kw)
        items = list(items)
        self.core.add_many(items, range(self._seq + 1, self._seq + 1 + len(items)))  # edges vectorised
        self._seq += len(items)
        self.core.update()
        self.core.batch_lm()
        self._snap = None
        return self._seq

    def request_batch(self) -> int:
        self.core.batch_lm()
        self._snap = None
        return self._seq

    def snapshot(self) -> Snapshot | None:
        if self._snap is None and self.core.version:
            self._snap = self.core.snapshot()
        return self._snap

    def wait_for(self, seq=None, timeout=0.0) -> Snapshot | None:
        return self.snapshot()

    alive = True

    def close(self) -> None:
        pass


# ---------------------------------------------------------------------------------------------
# Workers
# ---------------------------------------------------------------------------------------------
_EDGE, _BATCH, _QUIT, _RESET = b"E", b"B", b"Q", b"R"


def _worker_loop(get_all, publish, core_kwargs, idle=None):
    """Shared by both worker kinds: ``get_all(block)`` -> list of (seq, tag, payload); ``idle()``
    -> True when no input is waiting.

    With ``idle``, updates taken while inputs arrive do not relinearise (iSAM2's relinearisation
    after a loop closure is what costs: measured 85 ms at 5,000 nodes against 5 ms for the loop
    closure itself); the worker relinearises once it has nothing else to do, and publishes again."""
    kwargs = dict(core_kwargs)
    if idle is not None:
        kwargs["relinearize_skip"] = 1 << 30
    core = Isam2Core(**kwargs)
    stale = 0  # idle relinearisation passes still to do
    while True:
        if stale and idle is not None and idle():
            n = core.relinearize()
            stale = stale - 1 if n else 0
            publish(core.snapshot(settled=not stale))
            continue
        items = get_all(True)
        batch = quit_ = False
        run: list = []  # consecutive inputs, added in one pass (edges vectorised)

        def flush():
            if run:
                core.add_many([m for m, _ in run], [s for _, s in run])
                run.clear()

        for seq, tag, payload in items:
            if tag == _EDGE:
                run.append((decode(payload), seq))
                continue
            flush()
            if tag == _RESET:  # start over (the inputs that follow rebuild the graph)
                core = Isam2Core(**kwargs)
                core.seq = seq
                batch = True
            elif tag == _BATCH:
                batch = True
                core.seq = max(core.seq, seq)
            elif tag == _QUIT:
                quit_ = True
        flush()
        changed = core.update()
        if batch:
            core.batch_lm()
            changed = True
        if changed:
            stale = 0 if (batch or idle is None) else 3
            publish(core.snapshot(settled=not stale))
        if quit_:
            return


def _process_main(conn_in, conn_out, core_kwargs):
    buf: deque = deque()
    lock = threading.Condition()

    def reader():
        while True:
            try:
                b = conn_in.recv_bytes()
            except (EOFError, OSError):
                b = struct.pack("<q", -1) + _QUIT
            seq = struct.unpack_from("<q", b)[0]
            with lock:
                buf.append((seq, b[8:9], b[9:]))
                lock.notify()
            if b[8:9] == _QUIT:
                return

    threading.Thread(target=reader, daemon=True).start()

    def get_all(block):
        with lock:
            while not buf:
                lock.wait()
            out = list(buf)
            buf.clear()
        return out

    def idle():
        with lock:
            return not buf

    _worker_loop(get_all, lambda s: conn_out.send_bytes(s.to_bytes()), core_kwargs, idle)
    conn_out.close()


class IncrementalOptimizer:
    """iSAM2 in a worker. ``add(msg)`` is O(1); ``snapshot()`` is the latest optimised map.

    ``lag`` records, for each published map, how long after its newest input was accepted it
    became available here (seconds)."""

    def __init__(self, kind: str = "process", switch_interval_s: float | None = 0.0005, **core_kwargs):
        """``switch_interval_s``: for the process worker, set this interpreter's GIL switch interval
        (``sys.setswitchinterval``; Python's default is 5 ms, which is how long ``add`` can wait
        while the receiver thread unpacks a map). None leaves it alone. It is process-wide."""
        if kind not in ("process", "thread"):
            raise ValueError(f"worker kind must be 'process' or 'thread', got {kind!r}")
        if kind == "process" and switch_interval_s is not None:
            import sys

            sys.setswitchinterval(switch_interval_s)
        self.kind = kind
        self._seq = 0
        self._submitted: deque = deque()  # (seq, time accepted); appended here, popped by the receiver
        self._latest: Snapshot | None = None
        self._cv = threading.Condition()
        self.lags: list[float] = []
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        if kind == "thread":
            def get_all(block):
                out = [self._q.get()]
                while True:
                    try:
                        out.append(self._q.get_nowait())
                    except queue.Empty:
                        return out
            self._thread = threading.Thread(target=_worker_loop, daemon=True,
                                            args=(get_all, self._on_snapshot, core_kwargs, self._q.empty))
            self._thread.start()
        else:
            ctx = mp.get_context("spawn")
            a_in, b_in = ctx.Pipe(duplex=False)  # a_in: worker reads, b_in: we write
            a_out, b_out = ctx.Pipe(duplex=False)
            self._proc = ctx.Process(target=_process_main, args=(a_in, b_out, core_kwargs), daemon=True)
            self._proc.start()
            a_in.close()
            b_out.close()
            self._conn_in, self._conn_out = b_in, a_out
            self._sender = threading.Thread(target=self._send_loop, daemon=True)
            self._sender.start()
            self._receiver = threading.Thread(target=self._recv_loop, daemon=True)
            self._receiver.start()

    # ------------------------------------------------------------------ accept path (O(1))
    def _put(self, tag: bytes, payload: bytes) -> int:
        self._seq += 1
        seq = self._seq
        self._submitted.append((seq, time.perf_counter()))
        self._q.put((seq, tag, payload))
        return seq

    def add(self, msg: Edge | LoopClosure | NodeGuess) -> int:
        """Queue an edge, loop closure or node guess; returns its sequence number. Never waits for the optimiser."""
        return self._put(_EDGE, encode(msg))

    @property
    def alive(self) -> bool:
        """False once the worker has died (it should not; the back end then starts a new one)."""
        return self._thread.is_alive() if self.kind == "thread" else self._proc.is_alive()

    def request_batch(self) -> int:
        """Ask for a batch Levenberg-Marquardt over the whole graph (runs in the worker)."""
        return self._put(_BATCH, b"")

    def rebuild(self, items) -> int:
        """Replace the whole graph by ``items`` (edges and loop closures), solved in one batch."""
        self._put(_RESET, b"")
        seq = self._seq
        for m in items:
            seq = self.add(m)
        return seq

    # ------------------------------------------------------------------ worker side plumbing
    def _send_loop(self):
        while True:
            seq, tag, payload = self._q.get()
            try:
                self._conn_in.send_bytes(struct.pack("<q", seq) + tag + payload)
            except OSError:
                return
            if tag == _QUIT:
                return

    def _recv_loop(self):
        while True:
            try:
                b = self._conn_out.recv_bytes()
            except (EOFError, OSError):
                return
            self._on_snapshot(Snapshot.from_bytes(b))

    def _on_snapshot(self, snap: Snapshot) -> None:
        now = time.perf_counter()
        snap.t_published = now
        t_sub = None
        while self._submitted and self._submitted[0][0] <= snap.seq:
            seq, t_sub = self._submitted.popleft()  # the newest input this map includes is last
        if t_sub is not None:
            self.lags.append(now - t_sub)
        with self._cv:
            self._latest = snap
            self._cv.notify_all()

    # ------------------------------------------------------------------ queries
    def snapshot(self) -> Snapshot | None:
        return self._latest

    def wait_for(self, seq: int | None = None, timeout: float = 60.0, settled: bool = True) -> Snapshot:
        """Block until the published map includes input ``seq`` (default: everything queued so far)
        and, with ``settled``, has been relinearised after it."""
        seq = self._seq if seq is None else seq
        deadline = time.monotonic() + timeout
        with self._cv:
            while self._latest is None or self._latest.seq < seq or (settled and not self._latest.settled):
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError(f"optimiser did not reach input {seq} within {timeout} s")
                self._cv.wait(left)
            return self._latest

    def close(self) -> None:
        self._put(_QUIT, b"")
        if self.kind == "thread":
            self._thread.join(timeout=10)
        else:
            self._proc.join(timeout=10)
            if self._proc.is_alive():
                self._proc.terminate()
            self._conn_out.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
