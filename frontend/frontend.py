"""The front end as one object: sensor messages in, state / edge / keyframe messages out, no I/O.

``FrontEnd.handle(msg)`` takes an :class:`~shared.messages.ImuSample`, ``SonarSample``,
``RgbdFrame`` or a ``Goal`` (in current-node coordinates, from the back end) and returns what
the front end has to say: :class:`~shared.messages.FilterState` at the IMU rate (or every
``state_every`` samples), an :class:`~shared.messages.Edge` and a
:class:`~shared.messages.Keyframe` for every new node.

Recipe:
1. IMU and sonar go straight to the relative MEKF (:class:`frontend.mekf.filter.RelativeMekf`).
2. An RGB-D frame goes to the keyframe VO (:class:`frontend.vo.odometry.KeyframeVO`) with the
   filter's predicted ``T_CrC`` as a prior. The VO runs either
   - in a worker thread (``threaded=True``, deployment): IMU processing never waits for it; a
     result is handed to the filter at the first message after it is ready, or
   - inline (``threaded=False``, offline runs and tests: deterministic): the result is handed to
     the filter once the IMU time has passed ``t_img + vo_delay_s``, as if the VO had taken that
     long. Either way the result is older than the filter and goes through the delayed-update
     replay.
3. A VO keyframe becomes the filter's next node when the filter applies the result that declared
   it (node 0 is where the filter started); when the filter emits the edge to that node, the
   keyframe's images, ORB features and roll / pitch go out with it. If the filter cannot apply a
   keyframe declaration (older than its history), the VO is told to start a new keyframe, so the
   two never disagree on which node a result refers to.
4. A goal from the back end is in the frame of the node the back end knew; if the front end has
   created nodes since, it re-expresses the goal through its own edges (shared/MODEL.md "Goals").

Bad input is counted in :attr:`counts` (with the filter's and the VO's counts) and never raises.
"""

from __future__ import annotations

import logging
import math
import queue
import threading
from collections import Counter
from dataclasses import dataclass

import numpy as np

from shared import pose4
from shared.config import VehicleConfig
from shared.geometry import yaw_of
from shared.messages import Edge, FilterState, Goal, ImuSample, Keyframe, RgbdFrame, SonarSample
from frontend.config import FrontendConfig
from frontend.mekf.filter import KEEP_NODES, RelativeMekf, VoMeasurement
from frontend.mekf.measurements import vo_predict
from frontend.mekf.recorder import FilterRecorder, NodeInfo
from frontend.vo.odometry import KeyframeVO, VoResult

__all__ = ["FrontEnd", "keyframe_message"]

log = logging.getLogger(__name__)


def keyframe_message(node: int, kf, roll: float, pitch: float, vehicle: VehicleConfig,
                     images: bool = True) -> Keyframe:
    """A :class:`shared.messages.Keyframe` from a VO keyframe (features with depth, and images).

    The keypoints are ``(u, v, z)`` in *ideal* pixels (``kf.feats.ideal``: undistorted, the
    pinhole ``fx, fy, cx, cy`` the message carries; the raw pixels for a camera without
    distortion), with ``z`` the depth of the keyframe point ``P_Cr``, so that
    ``z [(u - cx) / fx, (v - cy) / fy, 1] = P_Cr``. The images are the raw ones, as recorded."""
    cam = vehicle.camera
    uv = np.asarray(kf.feats.ideal, float).reshape(-1, 2)
    z = np.asarray(kf.P_Cr, float).reshape(-1, 3)[:, 2]
    kps = np.column_stack([uv, z]).ravel().tolist()
    desc = np.ascontiguousarray(kf.feats.desc, dtype=np.uint8).tobytes()
    color = depth = b""
    if images:
        h, w = kf.depth_m.shape
        color = np.ascontiguousarray(kf.rgb, dtype=np.uint8).tobytes()
        d = np.where(np.isfinite(kf.depth_m) & (kf.depth_m > 0), np.round(kf.depth_m * 1000.0), 0)
        depth = np.clip(d, 0, 65535).astype("<u2").tobytes()
    h, w = kf.depth_m.shape
    return Keyframe(node=node, t=float(kf.t), roll=float(roll), pitch=float(pitch), fx=cam.fx, fy=cam.fy,
                    cx=cam.cx, cy=cam.cy, width=w, height=h, T_BC=cam.T_BC.ravel().tolist(),
                    color=color, depth=depth, keypoints=kps, descriptors=desc)


@dataclass
class _Pending:
    release_t: float  # hand to the filter once the IMU time reaches this (inline mode)
    result: VoResult
    keyframe: object | None  # the VO keyframe made by this image, if any


class FrontEnd:
    """Sensor messages in, messages out (see the module docstring).

    ``cfg``: the front end's configuration tree (``[filter]``, ``[vo]``, ``vo_delay_s``).
    ``T_WN0`` (4x4): node 0's pose in W where it is known (its yaw seeds the filter's global
    consider states; default: yaw 0). ``x0``: the filter's initial state (default: level from the
    first accelerometer sample, at rest). ``recorder``: a
    :class:`frontend.mekf.recorder.FilterRecorder` for the filter's outputs (offline runs)."""

    def __init__(self, vehicle: VehicleConfig, cfg: FrontendConfig | None = None, *, threaded: bool = False,
                 state_every: int = 1, keyframe_images: bool = True, T_WN0: np.ndarray | None = None,
                 x0: np.ndarray | None = None, recorder: FilterRecorder | None = None):
        self.vehicle = vehicle
        self.cfg = cfg or FrontendConfig()
        yaw0 = 0.0 if T_WN0 is None else yaw_of(np.asarray(T_WN0, float)[:3, :3])
        self.mekf = RelativeMekf(self.cfg.filter, vehicle, x0=x0, yaw_WN0=yaw0, recorder=recorder)
        self.vo = KeyframeVO(vehicle.camera, self.cfg.vo)
        self.T_BC = vehicle.camera.T_BC
        self._depth_dt = float(getattr(vehicle.camera, "depth_time_offset_s", 0.0))
        self.vo_delay_s = float(self.cfg.vo_delay_s)
        self.state_every = max(1, int(state_every))
        self.keyframe_images = keyframe_images
        self.counts: Counter = Counter()
        self._imu_n = 0
        self._pending: list[_Pending] = []
        self._kf_by_node: dict[int, object] = {}  # node -> VO keyframe, until its edge goes out
        self._node_of_seq: dict[int, int] = {}  # VO keyframe seq -> filter node
        self._reset_vo = False
        self._edges: dict[int, Edge] = {}  # to_node -> edge, for re-expressing late goals
        self._threaded = threaded
        self._lock = threading.Lock()
        if threaded:
            self._jobs: queue.Queue = queue.Queue(maxsize=1)
            self._worker = threading.Thread(target=self._work, name="relnav-vo", daemon=True)
            self._stop = False
            self._worker.start()

    # ------------------------------------------------------------------ VO
    def _prior(self) -> tuple[np.ndarray | None, int]:
        """The filter's predicted ``T_CrC`` and the VO keyframe it is relative to (or None)."""
        kf = self.vo.keyframe
        if kf is None or not self.mekf.initialised or self._node_of_seq.get(kf.seq) != self.mekf.node:
            return None, -1  # the VO is on a keyframe the filter has not reached yet: no prior
        x, _ = self.mekf.state()
        return vo_predict(x, self.T_BC, self.mekf.L)[0], kf.seq  # with the estimated extrinsics when the filter has them

    def _run_vo(self, frame: RgbdFrame, prior, prior_seq: int) -> _Pending:
        kf = self.vo.keyframe
        if kf is None or kf.seq != prior_seq:
            prior = None  # the VO moved to a new keyframe since the prior was made
        # depth_dt: the declared depth exposure minus colour stamp (vehicle.toml; 0 for a synchronised camera)
        res = self.vo.process(frame, prior, depth_dt=self._depth_dt)
        return _Pending(frame.t + self.vo_delay_s, res, self.vo.keyframe if res.new_keyframe else None)

    def _work(self) -> None:
        while True:
            job = self._jobs.get()
            if job is None:
                return
            frame, prior, seq = job
            if self._reset_vo:
                self._reset_vo = False
                self.vo.reset()
            try:
                p = self._run_vo(frame, prior, seq)
            except Exception:  # a VO bug must not stop the thread: count and go on
                log.exception("VO failed on the image at t=%.3f", frame.t)
                with self._lock:
                    self.counts["vo_exception"] += 1
                continue
            with self._lock:
                self._pending.append(p)

    def _on_frame(self, frame: RgbdFrame) -> None:
        # Time sanity: a frame stamped far ahead of the IMU clock would become a keyframe the filter
        # never reaches (and hold every later result back); drop it, counted, logged once.
        t = float(frame.t)
        ahead = t - self.mekf.t if self.mekf.initialised else 0.0
        if not (math.isfinite(t) and ahead <= self.mekf.horizon_s):
            self.counts["frame_time_bad"] += 1
            if self.counts["frame_time_bad"] == 1:
                log.warning("image at t=%.6f is %s; dropped (further cases are only counted under "
                            "'frame_time_bad')", t, "not finite" if not math.isfinite(t) else
                            f"{ahead:.6g} s ahead of the IMU clock")
            return
        prior, seq = self._prior()
        if not self._threaded:
            try:
                self._pending.append(self._run_vo(frame, prior, seq))
            except ValueError as e:
                self.counts["vo_bad_frame"] += 1
                log.warning("image at t=%.3f rejected: %s", frame.t, e)
            return
        try:
            self._jobs.put_nowait((frame, prior, seq))
        except queue.Full:
            self.counts["vo_busy_dropped"] += 1  # the VO is still on the previous image

    def _deliver(self, now: float | None) -> None:
        """Hand finished VO results to the filter, oldest first: inline mode those whose release
        time has passed; threaded mode all that are ready. Only results for images the filter has
        reached are handed over, so a keyframe declaration takes effect at once (checked below)."""
        t_filter = self.mekf.t if self.mekf.initialised else -np.inf
        with self._lock:
            ready, keep = [], []
            for p in self._pending:
                due = now is None or self._threaded or p.release_t <= now
                (ready if due and p.result.t_img <= t_filter else keep).append(p)
            self._pending = keep
        for p in ready:
            r = p.result
            if r.T_CrC is None and not r.new_keyframe:
                continue  # no estimate (the VO counted the reason)
            if r.T_CrC is not None:
                node = self._node_of_seq.get(r.keyframe_seq)
                if node is None:
                    self.counts["vo_keyframe_unknown"] += 1  # its keyframe never became a node
                    continue
            else:
                node = self.mekf.node  # a keyframe declared without a measurement (first image, loss)
            before = self.mekf.node
            self.mekf.on_vo(VoMeasurement(t_img=r.t_img, node=node, T_CrC=r.T_CrC, cov=r.cov,
                                   new_keyframe=r.new_keyframe))
            if not r.new_keyframe:
                continue
            if self.mekf.node == before + 1:
                self._node_of_seq[p.keyframe.seq] = self.mekf.node
                self._kf_by_node[self.mekf.node] = p.keyframe
                self._prune()
            else:
                # The filter could not use this keyframe (too old for its history, ...): make the VO
                # start a new keyframe with its next image, so VO and filter agree again.
                self.counts["vo_keyframe_rejected"] += 1
                self._request_vo_reset()

    def _prune(self) -> None:
        """Bounded memory on long flights: VO results refer to the current node's keyframe (older
        ones are rejected), so only the newest few keyframe seqs are kept; edges are kept for the
        last KEEP_NODES nodes, for goals the back end sends about a recent node (an older one is
        counted as goal_node_unknown). The recorder, when there is one, keeps everything."""
        if len(self._node_of_seq) > 16:
            for seq in sorted(self._node_of_seq)[:-8]:
                del self._node_of_seq[seq]
        if len(self._edges) > KEEP_NODES:
            lo = self.mekf.node - KEEP_NODES
            for j in [j for j in self._edges if j <= lo]:
                del self._edges[j]

    def _request_vo_reset(self) -> None:
        if self._threaded:
            self._reset_vo = True  # done by the worker before its next image
        else:
            self.vo.reset()

    # ------------------------------------------------------------------ goals
    def _on_goal(self, g: Goal) -> None:
        if g.frame != "node":
            self.counts["goal_not_in_node_frame"] += 1
            log.warning("goal %d is in %s coordinates; the front end only takes current-node goals",
                        g.goal_id, g.frame)
            return
        node = self.mekf.node
        if g.node > node:
            self.counts["goal_from_future_node"] += 1
            return
        p, yaw = np.asarray(g.position, float), float(g.yaw)
        for j in range(g.node + 1, node + 1):  # nodes created since the back end answered
            e = self._edges.get(j)
            if e is None:
                self.counts["goal_node_unknown"] += 1
                return
            p, yaw = pose4.reexpress(p, yaw, e.translation, e.yaw)
        self.mekf.set_goal(g.goal_id, p, yaw)

    def goals(self) -> dict[int, tuple[np.ndarray, float]]:
        """Goals held in current-node coordinates: ``{goal_id: (position_N, yaw)}``."""
        return dict(self.mekf.goals)

    @property
    def initialised(self) -> bool:
        """True once the filter has its first IMU sample (from then on it emits states)."""
        return self.mekf.initialised

    @property
    def node(self) -> int:
        """The current node id."""
        return self.mekf.node

    @property
    def nodes(self) -> list[NodeInfo]:
        """The newest nodes the filter created (at most ``KEEP_NODES``, oldest first; a
        FilterRecorder keeps every one)."""
        return list(self.mekf.nodes)

    def state(self) -> FilterState:
        """The filter's current state message (flushes pending IMU intervals)."""
        return self.mekf.filter_state()

    # ------------------------------------------------------------------ main entry
    def handle(self, msg) -> list:
        out: list = []
        if isinstance(msg, ImuSample):
            self.mekf.on_imu(msg)
            self._deliver(self.mekf.t)  # the filter's clock (an outlier stamp is not "now")
            self._imu_n += 1
            if self.mekf.initialised and self._imu_n % self.state_every == 0:
                out.append(self.mekf.filter_state())
        elif isinstance(msg, SonarSample):
            self.mekf.on_sonar(msg)
        elif isinstance(msg, RgbdFrame):
            self._on_frame(msg)
        elif isinstance(msg, Goal):
            self._on_goal(msg)
        else:
            self.counts["unexpected_message"] += 1
        out += self._new_nodes()
        return out

    def _new_nodes(self) -> list:
        out = []
        for e in self.mekf.pop_edges():
            self._edges[e.to_node] = e
            out.append(e)
            kf = self._kf_by_node.pop(e.to_node, None)
            if kf is not None:
                info = self.mekf.nodes[-1] if self.mekf.nodes and self.mekf.nodes[-1].node == e.to_node else None
                roll, pitch = (info.roll, info.pitch) if info is not None else (0.0, 0.0)
                out.append(keyframe_message(e.to_node, kf, roll, pitch, self.vehicle, self.keyframe_images))
        return out

    def finish(self) -> list:
        """End of input: wait for the VO, apply every result still pending, process every stored
        IMU interval, and return the last messages (edges and keyframes of the last nodes, the
        final state)."""
        if self._threaded:
            self._jobs.put(None)
            self._worker.join()
        self._deliver(None)
        out: list = []
        if self.mekf.initialised:
            self.mekf.flush()
            out += self._new_nodes()
            out.append(self.mekf.filter_state())
        return out

    def all_counts(self) -> dict:
        """Every counter: the front end's own, ``filter.*`` and ``vo.*`` (ints), and the sonar and
        accelerometer update outcomes ``sonar`` / ``accel`` (lists indexed by
        ``frontend.mekf.fast.ACCEPTED``, ``GATED``, ``SKIPPED``)."""
        c = Counter(self.counts)
        c.update({f"filter.{k}": v for k, v in self.mekf.counts.items()})
        c.update({f"vo.{k}": v for k, v in self.vo.counts.items()})
        return {**c, "sonar": self.mekf.sonar_counts.tolist(), "accel": self.mekf.accel_counts.tolist()}
