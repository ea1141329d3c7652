"""The back end as one object: messages in, messages out, no I/O of its own.

``BackEnd.handle(msg)`` takes an ``Edge``, ``Keyframe``, ``LoopClosure`` or ``Goal`` and returns
the messages to send back: the ``Ack`` (only after the journal, if one is given, has stored the
message durably) or a ``Reject`` (the message is refused and never stored: why, in one line) and,
when the map or the current node changed, every goal re-expressed in the current node's frame
(``Goal(frame="node")``). ``poll()`` returns goals after a map update published asynchronously by
the optimiser worker. The process wrapper only moves bytes.

What is accepted (``shared/MODEL.md``, "The back end's checks"): the content checks of
:mod:`backend.validation`, then whether the message fits the graph:

- an ``Edge`` ``j -> j+1`` of flight ``session``: joins the map when node ``j`` is known (the end of
  that flight's chain, its node 0, or a node whose incoming edge was refused); an edge a little
  ahead of the chain (within ``Limits.hold_window`` nodes) is stored, acknowledged and held until
  the gap before it is filled; further ahead it is neither stored nor refused (the front end
  re-sends it). A re-send identical to the stored edge is acknowledged again; a different edge to a
  stored node is refused (``conflict``);
- a ``Keyframe``: one per node (a different one for the same node is refused);
- a ``LoopClosure``: between nodes of the map, one per id;
- a ``Goal``: in a node's frame (a node of the map) or global.

Flights are sessions: node ``j`` of the k-th flight of a map has the map key
``k * NODE_STRIDE + j`` (``backend.validation.NODE_STRIDE``), so a second flight into an existing
map never collides with the first. Its nodes form a part of the map of their own, anchored at its
first node, until a loop closure joins it to the rest (``backend/parts.py``). Loop closures from
any source are screened (PCM: within one chain by ``backend/loop_closure.py``, between two chains
here, the same test on the cycle through the two chains) before they reach the optimiser; when a
new loop closure changes which set is consistent or joins two parts, the optimiser is rebuilt.
``robust_batch()`` runs GNC over the whole graph and drops what GNC rejects.

What callers (the back-end process, the offline runner, the viewer) read goes through narrow
methods: :meth:`BackEnd.batch_graph` (odometry + accepted loop closures, optimised in batch: what
a saved map holds), :meth:`BackEnd.keyframe_candidates` (where place recognition should look
first), :meth:`BackEnd.map_update` (the live map for viewers) and :meth:`BackEnd.save_map`.
"""

from __future__ import annotations

import logging
from collections import Counter, deque
from typing import Callable

import msgspec
import numpy as np
from scipy.stats import chi2

from backend.config import BackendConfig
from backend.goals import GoalError, GoalManager
from backend.graph import PoseGraph, pose4_of
from backend.incremental import SyncOptimizer
from backend.loop_closure import LoopClosureManager, candidates_from_estimate
from backend.outliers import OdometryChain, gnc_optimize, max_clique
from backend.parts import apply_items
from backend.store import ack_for
from backend.validation import (MAX_NODE, NODE_STRIDE, Invalid, Limits, check_cross_covariance, check_edge,
                                check_goal, check_keyframe, check_loop_closure)
from shared import pose4
from shared.messages import Ack, Edge, Goal, Keyframe, LoopClosure, MapUpdate, NodeGuess, Reject, digest
from shared.pose4 import compose_cov, inverse_cov, wrap
from shared.transport import LogOnce

__all__ = ["BackEnd", "Session", "Segment"]

log = logging.getLogger("relnav.backend")


# ---------------------------------------------------------------------------------------------
# Flights, chains, parts
# ---------------------------------------------------------------------------------------------
class Segment:
    """One chain ``start -> start+1 -> ... -> end`` of a flight's nodes (local ids), with its
    odometry as a :class:`PoseGraph` in map keys, anchored (identity) at its start, and the
    screening of loop closures inside it."""

    def __init__(self, session: "Session", start: int, order: int, pcm_probability: float):
        self.session, self.start, self.end, self.order = session, start, start, order
        self.graph = PoseGraph()
        self.graph.anchor(self.key(start))
        self.edges: list[Edge] = []  # in map keys, in chain order
        self.loops = LoopClosureManager(pcm_probability)
        self.dirty = False  # new loop-closure candidates since the last screening

    def key(self, local: int) -> int:
        return self.session.base + int(local)

    def keys(self) -> range:
        return range(self.key(self.start), self.key(self.end) + 1)

    def chain_pose(self, key: int) -> np.ndarray:
        """Node ``key``'s pose ``[x, y, z, yaw]`` in the segment's own frame (dead-reckoned)."""
        return pose4_of(self.graph.estimate.atPose3(int(key)))

    def __repr__(self) -> str:
        return f"Segment(flight {self.session.index}, nodes {self.start}..{self.end})"


class Session:
    """One flight (the front end's random ``session`` id) in a map: its number ``index`` in the map
    and so its keys ``base + j``, what it has stored, and its chains."""

    def __init__(self, sid: int, index: int):
        self.sid, self.index, self.base = int(sid), int(index), int(index) * NODE_STRIDE
        self.stored: dict[int, Edge] = {}  # to_node -> edge as received (joined or held)
        self.held: dict[int, Edge] = {}  # from_node -> edge waiting for its start node
        self.keyframes: dict[int, Keyframe] = {}  # node -> keyframe as received
        self.seg_of_end: dict[int, Segment] = {}  # node -> the segment it ends (may grow)
        self.seg_of_start: dict[int, Segment] = {}
        self.seg_of_node: dict[int, Segment] = {}
        self.frontier = 0  # the highest joined node (0 before the first edge)

    def name(self) -> str:
        return f"flight {self.sid:x}" if self.sid else "flight 0"


class _PairScreen:
    """PCM between the loop closures joining two chains A and B: loop closures ``a: i -> j`` and
    ``b: k -> l`` (i, k in A; j, l in B) are consistent when the cycle
    ``z_a (+) odom_B(j -> l) (+) z_b^-1 (+) odom_A(k -> i)`` is the identity within its covariance
    (chi-square, 4 dof), as ``backend/outliers.py`` does within one chain (Mangelson et al. 2018)."""

    def __init__(self, a: Segment, b: Segment, probability: float):
        self.a, self.b, self.probability = a, b, probability
        self.candidates: dict[int, LoopClosure] = {}
        self.accepted: set[int] = set()
        self._order: list[int] = []
        self._A = np.zeros((0, 0), bool)
        self.dirty = False

    def submit(self, lc: LoopClosure) -> None:
        self.candidates[lc.id] = lc
        self.dirty = True

    def _oriented(self, lc: LoopClosure):
        z, C = np.array([*lc.translation, lc.yaw]), lc.matrix()
        if lc.from_node in self.a.keys():
            return lc.from_node, lc.to_node, z, C
        zi, Ci = inverse_cov(z, C)
        return lc.to_node, lc.from_node, zi, Ci

    def screen(self) -> set[int]:
        if self.dirty:
            ca, cb = OdometryChain.from_graph(self.a.graph), OdometryChain.from_graph(self.b.graph)
            thr = chi2.ppf(self.probability, 4)
            new = [k for k in self.candidates if k not in self._order]
            n0, n = len(self._order), len(self._order) + len(new)
            A = np.zeros((n, n), bool)
            A[:n0, :n0] = self._A
            order = self._order + new
            t = [self._oriented(self.candidates[k]) for k in order]
            for q in range(n0, n):
                for p in range(q):
                    A[p, q] = A[q, p] = _cross_cycle_d2(ca, cb, t[p], t[q]) < thr
            self._order, self._A, self.dirty = order, A, False
            keep = set(max_clique(A)) if n > 1 else set(range(n))
            self.accepted = {self._order[i] for i in keep}
        return self.accepted


def _cross_cycle_d2(ca: OdometryChain, cb: OdometryChain, p, q) -> float:
    i, j, zp, Cp = p
    k, l, zq, Cq = q
    m, C = zp, Cp  # i -> j
    m, C = compose_cov(m, C, *cb.relative(j, l))  # i -> l
    m, C = compose_cov(m, C, *inverse_cov(zq, Cq))  # i -> k
    m, C = compose_cov(m, C, *ca.relative(k, i))  # i -> i
    e = m.copy()
    e[3] = wrap(e[3])
    try:
        return float(e @ np.linalg.solve(C, e))
    except np.linalg.LinAlgError:
        return np.inf


class _Candidates:
    """``BackEnd.loops``: every loop closure taken (``candidates``, by id)."""

    def __init__(self, candidates: dict[int, LoopClosure]):
        self.candidates = candidates


def _rekey(e: Edge, base: int, correlated: bool = True) -> Edge:
    """``e`` in map keys; without ``correlated`` its cross-covariance is dropped (the edge before it
    is not the one before it in the graph: the first edge of a chain, or an edge between chains)."""
    if correlated or not e.cross_covariance:
        return msgspec.structs.replace(e, from_node=base + e.from_node, to_node=base + e.to_node)
    return msgspec.structs.replace(e, from_node=base + e.from_node, to_node=base + e.to_node, cross_covariance=[])


# ---------------------------------------------------------------------------------------------
# The back end
# ---------------------------------------------------------------------------------------------
class BackEnd:
    """``journal``: a ``backend.store.Journal`` (or None: nothing is stored, acks are immediate);
    ``optimizer``: ``SyncOptimizer()`` (default) or ``IncrementalOptimizer()`` (worker process);
    ``cfg``: :class:`backend.config.BackendConfig` (probabilities of the screening and the
    candidate search, the content limits); ``limits``: :class:`backend.config.Limits`, overrides
    ``cfg.limits``."""

    def __init__(self, journal=None, optimizer=None, cfg: BackendConfig | None = None, place_recognizer=None,
                 limits: Limits | None = None):
        """``place_recognizer``: a ``backend.place_recognition.PlaceRecognizer`` (or None): keyframes
        with images are then searched for loop closures (about 0.2 s per 320x240 keyframe)."""
        self.cfg = cfg or BackendConfig()
        self.limits = limits or self.cfg.limits
        self.journal = journal
        self.place_recognizer = place_recognizer
        #: called with each newly stored keyframe (in map keys), e.g. to search it in another thread
        self.on_new_keyframe: Callable[[Keyframe], None] | None = None
        self.opt = optimizer if optimizer is not None else SyncOptimizer()
        self.sessions: dict[int, Session] = {}
        self._by_index: list[Session] = []
        self.segments: list[Segment] = []
        self.edges: list[Edge] = []  # joined odometry in map keys (chains, then the edges between chains)
        self.links: list[Edge] = []  # odometry edges that join two chains (a refused edge re-sent right)
        self.keyframes: dict[int, Keyframe] = {}  # map key -> keyframe (its ``node`` is the map key)
        self._lc: dict[int, LoopClosure] = {}
        self.loops = _Candidates(self._lc)
        self._pairs: dict[tuple[int, int], _PairScreen] = {}
        self.in_graph: dict[int, LoopClosure] = {}  # loop closures given to the optimiser
        self._breaks: dict[int, set[int]] = {}  # flight -> nodes whose incoming edge was refused
        self.goals = GoalManager()
        self._current: Session | None = None
        self._goal_version = -1
        self._structure = 0  # bumped when the plan changes (new nodes, links, loop closures)
        self._plan_cache: tuple[int, list] | None = None
        self.errors: deque[str] = deque(maxlen=200)
        self.counts: Counter[str] = Counter()
        self.refusals = LogOnce(log, what="refused or skipped messages")

    # ------------------------------------------------------------------ inputs
    def handle(self, msg) -> list:
        """One input message -> the messages to send (Ack or Reject first, then goals)."""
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

    @property
    def current_node(self) -> int | None:
        """Map key of the newest node of the flight that sent the last edge (None before any)."""
        s = self._current
        return None if s is None else s.base + s.frontier

    def _journal(self, msg) -> Ack | None:
        return self.journal.append(msg) if self.journal is not None else (
            None if isinstance(msg, Reject) else ack_for(msg))

    @staticmethod
    def _describe(msg) -> str:
        flight = getattr(msg, "session", 0)
        fl = f" of flight {flight:x}" if flight else ""
        if isinstance(msg, Edge):
            return f"edge {msg.from_node}->{msg.to_node}{fl}"
        if isinstance(msg, Keyframe):
            return f"keyframe {msg.node}{fl}"
        if isinstance(msg, LoopClosure):
            return f"loop closure {msg.id} ({msg.from_node}->{msg.to_node}, {msg.source})"
        return f"goal {msg.goal_id}"

    def _refuse(self, msg, inv: Invalid, replay: bool) -> list:
        kind, _, key = _answer_key(msg)
        if replay:
            self.counts[f"journal_skipped:{inv.code}"] += 1
            self.refusals.note(("journal", kind, inv.code),
                               f"journal: skipped a stored {self._describe(msg)} this version refuses: {inv}")
            return []
        self.counts[f"refused:{inv.code}"] += 1
        self.refusals.note(("refused", kind, inv.code), f"refused {self._describe(msg)}: {inv}")
        return [Reject(kind=kind, key=key, code=inv.code, reason=str(inv)[:1000], session=getattr(msg, "session", 0),
                       digest=digest(msg))]

    def _resend(self, msg, replay: bool) -> list:
        self.counts["journal_duplicates" if replay else "resent"] += 1
        return [] if replay else [ack_for(msg)]

    def _early(self, msg, ahead: int, replay: bool) -> list:
        if replay:  # written by an older version: not kept (the chain never reached it)
            return self._refuse(msg, Invalid("node_id", f"{ahead} nodes ahead of its flight's chain"), True)
        self.counts["early"] += 1
        self.refusals.note(("early", type(msg).__name__), f"holding back {self._describe(msg)}: {ahead} nodes "
                           "ahead of its flight's chain; taken when it is re-sent after the gap is filled")
        return []

    def _session(self, sid: int) -> Session:
        s = self.sessions.get(sid)
        if s is None:
            s = Session(sid, len(self._by_index))
            self.sessions[sid] = s
            self._by_index.append(s)
        return s

    def _owner(self, key: int) -> tuple[Session, int] | None:
        k, j = divmod(int(key), NODE_STRIDE)
        if k >= len(self._by_index):
            return None
        return self._by_index[k], j

    def _segment_of(self, key: int) -> Segment | None:
        o = self._owner(key)
        return None if o is None else o[0].seg_of_node.get(o[1])

    # ------------------------------------------------------------------ edges
    def _edge(self, e: Edge, replay: bool = False) -> list:
        lim = self.limits
        S = self.sessions.get(e.session)
        try:
            check_edge(e, lim)
        except Invalid as inv:
            return self._refuse(e, inv, replay) + self._break(e, S, replay)
        if S is not None and e.to_node in S.stored:
            if S.stored[e.to_node] == e:
                return self._resend(e, replay)
            return self._refuse(e, Invalid("conflict", f"node {e.to_node} already has a different incoming edge "
                                           "(a second flight with the same session id?)"), replay)
        frontier = S.frontier if S is not None else 0
        if e.from_node > frontier + lim.hold_window:
            return self._early(e, e.from_node - frontier, replay)
        prev = S.stored.get(e.from_node) if S is not None else None
        if prev is not None:
            try:
                check_cross_covariance(e, prev)
            except Invalid as inv:
                return self._refuse(e, inv, replay) + self._break(e, S, replay)
        out = [] if replay else [self._journal(e)]
        S = self._session(e.session)
        S.stored[e.to_node] = e
        S.held[e.from_node] = e
        joined = self._drain(S, replay)
        if joined:
            self._current = S
        return out if replay or not joined else out + self._goals_out(force=True)

    def _break(self, e: Edge, S: Session | None, replay: bool) -> list:
        """A refused edge ``j -> j+1`` near its flight's chain: the chain may restart at ``j+1`` (the
        next edge, from ``j+1``, starts a new part of the map). Journaled as a Reject record."""
        lim = self.limits
        if e.to_node != e.from_node + 1 or e.to_node > MAX_NODE:
            return []
        if e.to_node > (S.frontier if S is not None else 0) + lim.hold_window:
            return []
        if S is not None and e.to_node in S.stored:
            return []
        if e.session not in self._breaks and len(self._breaks) >= lim.max_breaks:
            return []
        b = self._breaks.setdefault(e.session, set())
        if e.to_node in b or len(b) >= lim.max_breaks:
            return []
        if not replay:
            self._journal(Reject(kind="edge", key=e.to_node, code="break", session=e.session,
                                 reason="an edge to this node was refused: the flight's chain restarts here"))
        b.add(e.to_node)
        if S is not None and self._drain(S, replay):
            self._current = S
            if not replay:
                return self._goals_out(force=True)
        return []

    def _can_join(self, S: Session, j: int) -> bool:
        if j in S.seg_of_end:
            return True
        return j not in S.seg_of_node and (j == 0 or j in self._breaks.get(S.sid, ()))

    def _drain(self, S: Session, replay: bool) -> int:
        """Join every held edge of flight S whose start node is known, in chain order."""
        n = 0
        progress = True
        while progress and S.held:
            progress = False
            for j in sorted(S.held):
                if self._can_join(S, j):
                    self._join(S, S.held.pop(j), replay)
                    n += 1
                    progress = True
        return n

    def _join(self, S: Session, e: Edge, replay: bool) -> None:
        j, t = e.from_node, e.to_node
        X = S.seg_of_end.get(j)
        Y = S.seg_of_start.get(t)
        new_part = X is None
        # Correlated consecutive edges (backend/correlated.py) only along one chain: the first edge of
        # a chain (the flight's first, or the one after a refused edge) and an edge joining two chains
        # are taken as independent, in every graph built from the plan alike.
        ek = _rekey(e, S.base, correlated=not new_part and Y is None)
        if X is None:  # the flight's first node, or a node whose incoming edge was refused
            X = Segment(S, j, len(self.segments), self.cfg.pcm_probability)
            self.segments.append(X)
            S.seg_of_end[j] = S.seg_of_start[j] = S.seg_of_node[j] = X
        self._structure += 1
        if Y is not None:  # both chains exist: this edge joins them (a re-sent refused edge, now right)
            del S.seg_of_end[j]
            self.links.append(ek)
            self.edges.append(ek)
            if not replay:
                self.opt.rebuild(self._plan())
        else:
            n_warn = len(X.graph.warnings)
            X.graph.add_edge(ek)
            for w in X.graph.warnings[n_warn:]:  # a cross-covariance that does not fit: edge kept, independent
                self.counts["cross_covariance_unused"] += 1
                self.errors.append(w)
                self.refusals.note(("cross_covariance_unused",), f"{S.name()}: {w}")
            X.edges.append(ek)
            del S.seg_of_end[j]
            X.end = t
            S.seg_of_end[t] = X
            S.seg_of_node[t] = X
            self.edges.append(ek)
            if not replay:
                if new_part:
                    self.opt.add(NodeGuess(node=X.key(j), pose=[0.0, 0.0, 0.0, 0.0], anchor=True))
                self.opt.add(ek)
        S.frontier = max(S.frontier, t)

    # ------------------------------------------------------------------ keyframes
    def _keyframe(self, kf: Keyframe, replay: bool = False) -> list:
        S = self.sessions.get(kf.session)
        try:
            check_keyframe(kf, self.limits)
        except Invalid as inv:
            return self._refuse(kf, inv, replay)
        if S is not None and kf.node in S.keyframes:
            if S.keyframes[kf.node] == kf:
                return self._resend(kf, replay)
            return self._refuse(kf, Invalid("duplicate_keyframe", f"node {kf.node} already has a different keyframe"),
                                replay)
        frontier = S.frontier if S is not None else 0
        if kf.node > frontier + self.limits.hold_window:
            return self._early(kf, kf.node - frontier, replay)
        out = [] if replay else [self._journal(kf)]
        S = self._session(kf.session)
        S.keyframes[kf.node] = kf
        key = S.base + kf.node
        rk = msgspec.structs.replace(kf, node=key)
        self.keyframes[key] = rk
        has_images = bool(kf.color and kf.depth)
        if replay:
            if self.place_recognizer is not None and has_images:
                self.place_recognizer.index(rk)
            return []
        if self.on_new_keyframe is not None:
            self.on_new_keyframe(rk)
        if self.place_recognizer is None or not has_images:
            return out
        for lc in self.place_recognizer.add(rk, extra_candidates=self.keyframe_candidates(key)):
            # Found loop closures are journaled like any other, so a restart does not redo the search.
            out += [m for m in self._loop_closure(lc) if not isinstance(m, (Ack, Reject))]
        return out

    # ------------------------------------------------------------------ loop closures
    def _loop_closure(self, lc: LoopClosure, replay: bool = False) -> list:
        try:
            check_loop_closure(lc, self.limits)
            for n in (lc.from_node, lc.to_node):
                if self._segment_of(n) is None:
                    raise Invalid("unknown_node", f"node {n} is not in the map")
        except Invalid as inv:
            return self._refuse(lc, inv, replay)
        if lc.id in self._lc:
            if self._lc[lc.id] == lc:
                return self._resend(lc, replay)
            return self._refuse(lc, Invalid("conflict", f"loop closure id {lc.id} is taken by a different one"), replay)
        out = [] if replay else [self._journal(lc)]
        self._lc[lc.id] = lc
        A, B = self._segment_of(lc.from_node), self._segment_of(lc.to_node)
        if A is B:
            A.loops.submit(lc)
            A.dirty = True
        else:
            a, b = sorted((A, B), key=lambda s: s.order)
            pair = self._pairs.get((a.order, b.order))
            if pair is None:
                pair = self._pairs[(a.order, b.order)] = _PairScreen(a, b, self.cfg.pcm_probability)
            pair.submit(lc)
        if not replay:
            self._apply_screening()
            out += self._goals_out(force=False)
        return out

    # ------------------------------------------------------------------ goals
    def _goal(self, g: Goal, replay: bool = False) -> list:
        try:
            check_goal(g, self.limits)
            if g.frame == "node" and self._segment_of(g.node) is None:
                raise Invalid("unknown_node", f"node {g.node} is not in the map")
            poses = self._current_part_poses()
            if not poses:
                raise Invalid("goal", "no map yet (a goal needs at least one node)")
        except Invalid as inv:
            return self._refuse(g, inv, replay)
        out = [] if replay else [self._journal(g)]
        try:
            self.goals.set_goal(g, poses if g.frame == "global" else self.poses())
        except GoalError as err:
            self.errors.append(str(err))
            return out
        return out if replay else out + self._goals_out(force=True)

    # ------------------------------------------------------------------ screening and optimisation
    def _screen(self) -> dict[int, LoopClosure]:
        ids: set[int] = set()
        for seg in self.segments:
            if seg.dirty:
                seg.loops.screen(seg.graph)
                seg.dirty = False
            ids |= seg.loops.accepted
        for pair in self._pairs.values():
            ids |= pair.screen()
        return {k: self._lc[k] for k in self._lc if k in ids}

    def _apply_screening(self) -> None:
        acc = self._screen()
        removed = set(self.in_graph) - set(acc)
        added = [k for k in acc if k not in self.in_graph]
        if not removed and not added:
            return
        part = self._part_index()
        joins = any(part[self._segment_of(acc[k].from_node).order] != part[self._segment_of(acc[k].to_node).order]
                    for k in added)
        self.in_graph = acc
        self._structure += 1
        if removed or joins:
            self.opt.rebuild(self._plan())
            return
        for k in added:
            self.opt.add(acc[k])

    def _adjacency(self) -> dict[int, list[tuple[Segment, int, int, np.ndarray]]]:
        """Segment order -> (other segment, node here, node there, pose of there in here's node frame)."""
        adj: dict[int, list] = {s.order: [] for s in self.segments}
        conn = [(e.from_node, e.to_node, [*e.translation, e.yaw]) for e in self.links]
        conn += [(lc.from_node, lc.to_node, [*lc.translation, lc.yaw]) for lc in self.in_graph.values()]
        for u, v, z in conn:
            A, B = self._segment_of(u), self._segment_of(v)
            if A is None or B is None or A is B:
                continue
            z = np.asarray(z, float)
            adj[A.order].append((B, u, v, z))
            adj[B.order].append((A, v, u, pose4.inverse(z)))
        return adj

    def _parts(self) -> list[list[tuple[Segment, np.ndarray]]]:
        """Parts of the map: each a list of (segment, pose of its start in the part's frame), the
        part's root first (its smallest key, at the identity), then breadth-first along the links."""
        adj = self._adjacency()
        seen: set[int] = set()
        parts = []
        for root in sorted(self.segments, key=lambda s: s.key(s.start)):
            if root.order in seen:
                continue
            seen.add(root.order)
            part = [(root, np.zeros(4))]
            k = 0
            while k < len(part):
                seg, T0 = part[k]
                k += 1
                for other, u, v, z in adj[seg.order]:
                    if other.order in seen:
                        continue
                    seen.add(other.order)
                    T_u = pose4.compose(T0, seg.chain_pose(u))
                    T_v = pose4.compose(T_u, z)
                    part.append((other, pose4.compose(T_v, pose4.inverse(other.chain_pose(v)))))
            parts.append(part)
        return parts

    def _part_index(self) -> dict[int, int]:
        """Segment order -> index of its part."""
        return {seg.order: p for p, part in enumerate(self._parts()) for seg, _ in part}

    def _plan(self) -> list:
        """Everything the optimiser holds, in an order it can take: per part its root's anchor, then
        each chain (its first node's guess, its edges), then the edges between chains and the loop
        closures."""
        if self._plan_cache is not None and self._plan_cache[0] == self._structure:
            return self._plan_cache[1]
        items: list = []
        for part in self._parts():
            for k, (seg, T0) in enumerate(part):
                items.append(NodeGuess(node=seg.key(seg.start), pose=[float(x) for x in T0], anchor=k == 0))
                items += seg.edges
        items += self.links
        items += list(self.in_graph.values())
        self._plan_cache = (self._structure, items)
        return items

    def _graph(self) -> PoseGraph:
        """Odometry plus the loop closures given to the optimiser, as one batch graph (unsolved);
        one anchor per part."""
        return apply_items(PoseGraph(), self._plan())

    def robust_batch(self) -> list:
        """GNC over odometry + screened loop closures; loop closures GNC rejects leave the graph.
        Returns the goals in the current node's frame."""
        pg = self._graph()
        ids = list(self.in_graph)
        if ids:
            _, w = gnc_optimize(pg, self.cfg.gnc_probability)
            w_lc = w[pg.loop_closure_factor_indices()]
            self.in_graph = {k: self.in_graph[k] for k, wk in zip(ids, w_lc) if wk > 0.5}
            self._structure += 1
        self.opt.rebuild(self._plan())
        return self._goals_out(force=True)

    def poll(self) -> list:
        """Goals re-expressed after an asynchronous map update (empty if the map did not change)."""
        return self._goals_out(force=False)

    def restart_optimizer(self, optimizer) -> None:
        """Replace a dead optimiser worker by ``optimizer`` and give it the whole graph."""
        self.opt = optimizer
        if self.edges:
            self.opt.rebuild(self._plan())

    # ------------------------------------------------------------------ map and goals
    def batch_graph(self) -> PoseGraph | None:
        """The map as one :class:`backend.graph.PoseGraph`: odometry plus the accepted loop
        closures, optimised in batch (the first node of each part at the identity). None before
        the first edge."""
        if not self.edges:
            return None
        pg = self._graph()
        pg.optimize()
        return pg

    def node_marginals(self, pg: PoseGraph | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """``(nodes (K,), pose4 (K, 4), C (K, 4, 4))``: each node of the batch map (``pg``, default
        :meth:`batch_graph`) with its pose ``[x, y, z, yaw]`` and marginal covariance over it, in the
        map's frame (the first node of each part at the identity), from one ``gtsam.Marginals``
        (:meth:`backend.graph.PoseGraph.node_covariances`). None before the first edge."""
        pg = self.batch_graph() if pg is None else pg
        if pg is None:
            return None
        nodes, C = pg.node_covariances()
        P = np.array([pose4_of(pg.estimate.atPose3(int(n))) for n in nodes]).reshape(-1, 4)
        return nodes, P, C

    def keyframe_candidates(self, node: int) -> list[int]:
        """Earlier nodes of ``node``'s chain that the odometry cannot tell apart from ``node``'s
        position (:func:`backend.loop_closure.candidates_from_estimate`): where place recognition
        should look first. Empty when ``node`` is not in the graph yet."""
        seg = self._segment_of(node)
        if seg is None:
            return []
        c = self.cfg
        try:
            return candidates_from_estimate(seg.graph, node, c.candidate_probability, c.candidate_min_gap,
                                            c.candidate_max)
        except ValueError:
            return []

    def map_key(self) -> tuple:
        """Changes whenever :meth:`map_update` would: new nodes, loop closures or optimisation."""
        snap = self.opt.snapshot()
        return len(self.edges), len(self.in_graph), -1 if snap is None else snap.version

    def map_update(self) -> MapUpdate:
        """The current map for viewers (``backend/map``): node poses in W, odometry and loop-closure
        pairs, and which part each node belongs to."""
        poses = self.poses()
        nodes = sorted(poses)
        snap = self.opt.snapshot()
        odo = [n for e in self.edges if e.from_node in poses and e.to_node in poses for n in (e.from_node, e.to_node)]
        loops = [n for lc in self.in_graph.values() if lc.from_node in poses and lc.to_node in poses
                 for n in (lc.from_node, lc.to_node)]
        part_of = {}
        for p, part in enumerate(self._parts()):
            for seg, _ in part:
                part_of.update(dict.fromkeys(seg.keys(), p))
        return MapUpdate(version=-1 if snap is None else int(snap.version), nodes=nodes,
                         poses=np.concatenate([poses[n] for n in nodes]).tolist() if nodes else [],
                         odometry=odo, loops=loops, parts=[part_of.get(n, 0) for n in nodes])

    def sessions_summary(self) -> list[dict]:
        """Per flight: its number in the map, its id, its first key, nodes joined, keyframes, held edges."""
        return [{"index": s.index, "session": s.sid, "first_key": s.base,
                 "nodes": sum(len(seg.keys()) for seg in self.segments if seg.session is s),
                 "keyframes": len(s.keyframes), "held_edges": len(s.held)} for s in self._by_index]

    def save_map(self, path, extra: dict | None = None):
        """Save :meth:`batch_graph` with the keyframes (``backend.store.save_map``); None without edges."""
        from backend.store import save_map

        pg = self.batch_graph()
        if pg is None:
            return None
        return save_map(path, pg, self.keyframes, extra={"loop_closures": len(self.in_graph),
                                                         "sessions": self.sessions_summary(), **(extra or {})})

    def poses(self) -> dict[int, np.ndarray]:
        """Node poses ``[x, y, z, yaw]`` in W: the optimised map, plus nodes the optimiser has not
        published yet, dead-reckoned from their newest optimised ancestor (a new part from its
        anchor at the identity)."""
        snap = self.opt.snapshot()
        poses = snap.as_dict() if snap is not None else {}
        for it in self._plan():
            if isinstance(it, NodeGuess):
                if it.node not in poses:
                    poses[it.node] = np.asarray(it.pose, float)
            elif isinstance(it, Edge):
                if it.to_node not in poses and it.from_node in poses:
                    poses[it.to_node] = pose4.compose(poses[it.from_node], [*it.translation, it.yaw])
        return poses

    def _current_part_poses(self) -> dict[int, np.ndarray]:
        """Poses of the nodes in the current node's part (every node before the first edge's flight)."""
        poses = self.poses()
        node = self.current_node
        if node is None or node not in poses:
            return poses
        seg = self._segment_of(node)
        idx = self._part_index()
        keep = {k for s in self.segments if idx[s.order] == idx[seg.order] for k in s.keys()}
        return {k: v for k, v in poses.items() if k in keep}

    def _goals_out(self, force: bool) -> list:
        snap = self.opt.snapshot()
        version = -1 if snap is None else snap.version
        node = self.current_node
        if not self.goals.goals or node is None or (not force and version == self._goal_version):
            return []
        self._goal_version = version
        poses = self._current_part_poses()
        if node not in poses:
            return []
        S = self._current
        out = []
        for gid in sorted(self.goals.goals):
            if self.goals.goals[gid].anchor not in poses:  # set in another part of the map: no relation yet
                self.counts["goals_in_other_part"] += 1
                continue
            g = self.goals.in_node(gid, node, poses)
            out.append(msgspec.structs.replace(g, node=node - S.base, session=S.sid))
        return out

    # ------------------------------------------------------------------ restart
    def restore(self, messages) -> None:
        """Rebuild from journal records (no acks, no journaling), then solve once. Records that this
        version refuses are skipped and counted (``counts["journal_skipped:<code>"]``)."""
        goals = []
        for m in messages:
            if isinstance(m, Edge):
                self._edge(m, replay=True)
            elif isinstance(m, LoopClosure):
                self._loop_closure(m, replay=True)
            elif isinstance(m, Keyframe):
                self._keyframe(m, replay=True)
            elif isinstance(m, Reject):
                if m.kind == "edge" and m.code == "break":
                    self._breaks.setdefault(m.session, set()).add(m.key)
                    S = self.sessions.get(m.session)
                    if S is not None:
                        self._drain(S, replay=True)
            elif isinstance(m, Goal):
                goals.append(m)
        self.in_graph = self._screen()
        self._structure += 1
        if self.edges:
            self.opt.rebuild(self._plan())
        for g in goals:  # goals last: they anchor to the rebuilt map
            self._goal(g, replay=True)


def _answer_key(msg) -> tuple[str, int, int]:
    if isinstance(msg, Edge):
        return "edge", msg.session, msg.to_node
    if isinstance(msg, Keyframe):
        return "keyframe", msg.session, msg.node
    if isinstance(msg, LoopClosure):
        return "loop_closure", 0, msg.id
    return "goal", 0, msg.goal_id
