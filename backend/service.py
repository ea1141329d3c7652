"""The back end as one object: messages in, messages out, no I/O of its own.

``BackEnd.handle(msg)`` takes an ``Edge``, ``Keyframe``, ``LoopClosure`` or ``Goal`` and returns
the messages to send back: the ``Ack`` (only after the journal, if one is given, has stored the
message durably) and, when the map or the current node changed, every goal re-expressed in the
current node's frame (``Goal(frame="node")``). ``poll()`` returns goals after a map update
published asynchronously by the optimiser worker. The process wrapper only moves bytes.

Loop closures from any source are screened (PCM against the odometry, ``backend/loop_closure.py``)
before they reach the optimiser; when a new loop closure changes which set is consistent, the
optimiser is rebuilt from the odometry and the new consistent set. ``robust_batch()`` runs GNC over
the whole graph and drops what GNC rejects.

What callers (the back-end process, the offline runner, the viewer) read goes through narrow
methods: :meth:`BackEnd.batch_graph` (odometry + accepted loop closures, optimised in batch: what
a saved map holds), :meth:`BackEnd.keyframe_candidates` (where place recognition should look
first), :meth:`BackEnd.map_update` (the live map for viewers) and :meth:`BackEnd.save_map`.
"""

from __future__ import annotations

import numpy as np

from backend.config import BackendConfig
from backend.goals import GoalError, GoalManager
from backend.graph import GraphError, PoseGraph, pose4_of
from backend.incremental import SyncOptimizer
from backend.loop_closure import LoopClosureManager, candidates_from_estimate
from backend.outliers import gnc_optimize
from backend.store import ack_for
from shared import pose4
from shared.messages import Ack, Edge, Goal, Keyframe, LoopClosure, MapUpdate

__all__ = ["BackEnd"]


class BackEnd:
    """``journal``: a ``backend.store.Journal`` (or None: nothing is stored, acks are immediate);
    ``optimizer``: ``SyncOptimizer()`` (default) or ``IncrementalOptimizer()`` (worker process);
    ``cfg``: :class:`backend.config.BackendConfig` (probabilities of the screening and the
    candidate search)."""

    def __init__(self, journal=None, optimizer=None, cfg: BackendConfig | None = None, place_recognizer=None):
        """``place_recognizer``: a ``backend.place_recognition.PlaceRecognizer`` (or None): keyframes
        with images are then searched for loop closures (about 0.2 s per 320x240 keyframe)."""
        self.cfg = cfg or BackendConfig()
        self.journal = journal
        self.place_recognizer = place_recognizer
        self.opt = optimizer if optimizer is not None else SyncOptimizer()
        self.odometry = PoseGraph()  # odometry only: PCM's chain and the dead-reckoned tail
        self.edges: list[Edge] = []
        self.keyframes: dict[int, Keyframe] = {}
        self.loops = LoopClosureManager(self.cfg.pcm_probability)
        self.in_graph: dict[int, LoopClosure] = {}  # loop closures given to the optimiser
        self.goals = GoalManager()
        self.current_node: int | None = None
        self._goal_version = -1
        self.errors: list[str] = []

    # ------------------------------------------------------------------ inputs
    def handle(self, msg) -> list:
        """One input message -> the messages to send (Ack first, then goals)."""
        if isinstance(msg, Edge):
            return self._edge(msg)
        if isinstance(msg, Keyframe):
            return self._keyframe(msg)
        if isinstance(msg, LoopClosure):
            return self._loop_closure(msg)
        if isinstance(msg, Goal):
            return self._goal(msg)
        self.errors.append(f"back end ignores {type(msg).__name__} messages")
        return []

    def _store(self, msg) -> list:
        if isinstance(msg, Keyframe):
            self.keyframes[msg.node] = msg
        return [self.journal.append(msg) if self.journal is not None else ack_for(msg)]

    def _edge(self, e: Edge, replay: bool = False) -> list:
        waiting = list(self.odometry.pending)
        n_warn = len(self.odometry.warnings)
        try:
            added = self.odometry.add_edge(e)
        except GraphError as err:
            self.errors.append(str(err))
            return [] if replay else [ack_for(e)]  # acknowledged so the front end stops resending it
        self.errors += self.odometry.warnings[n_warn:]  # a cross-covariance not used (edge kept, independent)
        out = [] if replay else self._store(e)
        if not added:
            # a resend (already stored before a restart), or an edge waiting in the graph for the
            # gap before it: stored and acknowledged, it joins the map when the gap is filled
            return out
        # this edge and those that were waiting for it, in the order the graph took them (each one
        # after the edge that made its start node known: poses() chains them in this order)
        by_key = {(x.from_node, x.to_node): x for x in [e, *waiting]}
        joined = [by_key[(r.i, r.j)] for r in self.odometry.records[-len(added):]]
        for j in joined:
            self.edges.append(j)
            if not replay:
                self.opt.add(j)
            if self.current_node is None or j.to_node > self.current_node:
                self.current_node = j.to_node
        return out if replay else out + self._goals_out(force=True)

    def _keyframe(self, kf: Keyframe) -> list:
        out = self._store(kf)
        if self.place_recognizer is None or not kf.color or not kf.depth:
            return out
        for lc in self.place_recognizer.add(kf, extra_candidates=self.keyframe_candidates(kf.node)):
            # Found loop closures are journaled like any other, so a restart does not redo the search.
            out += [m for m in self._loop_closure(lc) if not isinstance(m, Ack)]
        return out

    def _loop_closure(self, lc: LoopClosure, replay: bool = False) -> list:
        out = [] if replay else self._store(lc)
        if not self.loops.submit(lc):
            return out
        if not replay:
            self._apply_screening()
            out += self._goals_out(force=False)
        return out

    def _goal(self, g: Goal, replay: bool = False) -> list:
        out = [] if replay else self._store(g)
        try:
            self.goals.set_goal(g, self.poses())
        except GoalError as err:
            self.errors.append(str(err))
            return out
        return out if replay else out + self._goals_out(force=True)

    # ------------------------------------------------------------------ screening and optimisation
    def _apply_screening(self) -> None:
        try:
            accepted, _ = self.loops.screen(self.odometry)
        except ValueError as err:  # odometry not (yet) a single chain
            self.errors.append(str(err))
            return
        acc = {lc.id: lc for lc in accepted}
        if set(self.in_graph) - set(acc):
            self.in_graph = acc
            self.opt.rebuild([*self.edges, *acc.values()])
            return
        for k, lc in acc.items():
            if k not in self.in_graph:
                self.in_graph[k] = lc
                self.opt.add(lc)

    def _graph(self) -> PoseGraph:
        """Odometry plus the loop closures given to the optimiser, as one batch graph (unsolved)."""
        pg = PoseGraph()
        pg.add_edges(self.edges)
        for lc in self.in_graph.values():
            pg.add_loop_closure(lc)
        return pg

    def robust_batch(self) -> list:
        """GNC over odometry + screened loop closures; loop closures GNC rejects leave the graph.
        Returns the goals in the current node's frame."""
        pg = self._graph()
        ids = list(self.in_graph)
        if ids:
            _, w = gnc_optimize(pg, self.cfg.gnc_probability)
            w_lc = w[pg.loop_closure_factor_indices()]
            self.in_graph = {k: self.in_graph[k] for k, wk in zip(ids, w_lc) if wk > 0.5}
        self.opt.rebuild([*self.edges, *self.in_graph.values()])
        return self._goals_out(force=True)

    def poll(self) -> list:
        """Goals re-expressed after an asynchronous map update (empty if the map did not change)."""
        return self._goals_out(force=False)

    # ------------------------------------------------------------------ map and goals
    def batch_graph(self) -> PoseGraph | None:
        """The map as one :class:`backend.graph.PoseGraph`: odometry plus the accepted loop
        closures, optimised in batch (first node at the identity). None before the first edge."""
        if not self.edges:
            return None
        pg = self._graph()
        pg.optimize()
        return pg

    def node_marginals(self, pg: PoseGraph | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """``(nodes (K,), pose4 (K, 4), C (K, 4, 4))``: each node of the batch map (``pg``, default
        :meth:`batch_graph`) with its pose ``[x, y, z, yaw]`` and marginal covariance over it, in the
        map's frame (first node at the identity), from one ``gtsam.Marginals``
        (:meth:`backend.graph.PoseGraph.node_covariances`). None before the first edge."""
        pg = self.batch_graph() if pg is None else pg
        if pg is None:
            return None
        nodes, C = pg.node_covariances()
        P = np.array([pose4_of(pg.estimate.atPose3(int(n))) for n in nodes]).reshape(-1, 4)
        return nodes, P, C

    def keyframe_candidates(self, node: int) -> list[int]:
        """Earlier nodes that the odometry cannot tell apart from ``node``'s position
        (:func:`backend.loop_closure.candidates_from_estimate`): where place recognition should look
        first. Empty when ``node`` is not in the graph yet or the graph is not one chain."""
        if not self.odometry.has_node(node):
            return []
        c = self.cfg
        try:
            return candidates_from_estimate(self.odometry, node, c.candidate_probability, c.candidate_min_gap,
                                            c.candidate_max)
        except ValueError:
            return []

    def map_key(self) -> tuple:
        """Changes whenever :meth:`map_update` would: new nodes, loop closures or optimisation."""
        snap = self.opt.snapshot()
        return len(self.edges), len(self.in_graph), -1 if snap is None else snap.version

    def map_update(self) -> MapUpdate:
        """The current map for viewers (``backend/map``): node poses in W, odometry and loop-closure pairs."""
        poses = self.poses()
        nodes = sorted(poses)
        snap = self.opt.snapshot()
        odo = [n for e in self.edges if e.from_node in poses and e.to_node in poses for n in (e.from_node, e.to_node)]
        loops = [n for lc in self.in_graph.values() if lc.from_node in poses and lc.to_node in poses
                 for n in (lc.from_node, lc.to_node)]
        return MapUpdate(version=-1 if snap is None else int(snap.version), nodes=nodes,
                         poses=np.concatenate([poses[n] for n in nodes]).tolist() if nodes else [],
                         odometry=odo, loops=loops)

    def save_map(self, path, extra: dict | None = None):
        """Save :meth:`batch_graph` with the keyframes (``backend.store.save_map``); None without edges."""
        from backend.store import save_map

        pg = self.batch_graph()
        if pg is None:
            return None
        return save_map(path, pg, self.keyframes, extra={"loop_closures": len(self.in_graph), **(extra or {})})

    def poses(self) -> dict[int, np.ndarray]:
        """Node poses ``[x, y, z, yaw]`` in W: the optimised map, plus nodes the optimiser has not
        published yet, dead-reckoned from their newest optimised ancestor."""
        snap = self.opt.snapshot()
        poses = snap.as_dict() if snap is not None else {}
        if not poses and self.odometry.first_node is not None:
            poses[self.odometry.first_node] = np.zeros(4)
        for e in self.edges:
            if e.to_node not in poses and e.from_node in poses:
                poses[e.to_node] = pose4.compose(poses[e.from_node], [*e.translation, e.yaw])
        return poses

    def _goals_out(self, force: bool) -> list:
        snap = self.opt.snapshot()
        version = -1 if snap is None else snap.version
        if not self.goals.goals or self.current_node is None or (not force and version == self._goal_version):
            return []
        self._goal_version = version
        return self.goals.outgoing(self.current_node, self.poses())

    # ------------------------------------------------------------------ restart
    def restore(self, messages) -> None:
        """Rebuild from journal records (no acks, no journaling), then solve once."""
        for m in messages:
            if isinstance(m, Edge):
                self._edge(m, replay=True)
            elif isinstance(m, LoopClosure):
                self._loop_closure(m, replay=True)
            elif isinstance(m, Keyframe):
                self.keyframes[m.node] = m
                if self.place_recognizer is not None and m.color and m.depth:
                    self.place_recognizer.index(m)
        accepted = []
        if self.loops.candidates:
            try:
                accepted, _ = self.loops.screen(self.odometry)
            except ValueError as err:
                self.errors.append(str(err))
        self.in_graph = {lc.id: lc for lc in accepted}
        if self.edges:
            self.opt.rebuild([*self.edges, *self.in_graph.values()])
        for m in messages:  # goals last: they anchor to the rebuilt map
            if isinstance(m, Goal):
                self._goal(m, replay=True)
