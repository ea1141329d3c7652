"""VO-only runs: the keyframe VO and a 6-DoF pose graph with loop closures, no IMU.

``relnav run INPUT --out DIR`` takes this path when INPUT has no IMU: a TUM RGB-D folder, or a
relnav recording (bag + ``vehicle.toml``) without IMU messages (:func:`is_vo_only_input`). Without
a gyro there is no gravity direction, so the front end's relative MEKF and its gravity-aligned
4-DoF nodes do not apply; instead:

1. **VO** (:func:`tools.vo.run_relnav`, the same as ``relnav vo``: Kinect profile for TUM folders,
   constant-velocity model of its own estimates for the rolling-shutter and depth-time
   corrections). Each VO keyframe becomes a **node**: its camera pose ``T_WC`` (W = the first
   keyframe's camera, OpenCV optical axes, at the identity).
2. **Odometry edges** ``T_{C(j-1) C(j)}`` with the VO's 6x6 covariance (tangent ``[omega, v]``,
   right perturbation: GTSAM's Pose3 convention, :mod:`backend.graph6`). After a tracking loss the
   new keyframe has no VO estimate against the old one; the edge is then measured again as a loop
   closure would be (step 4, seeded by place recognition or the motion model's prediction,
   ``source = "relocalised"``), else it is the prediction with ``lost_sigma_rot`` /
   ``lost_sigma_trans`` (``"prediction"``), which only the loop closures can correct.
3. **Candidates** for node j among nodes ``<= j - min_gap``: by appearance (bag-of-words,
   :class:`backend.place_recognition.PlaceDatabase`, ``appearance_top_k`` above
   ``appearance_min_score``; dropped when the graph is sure the two views do not overlap,
   ``gate_appearance``) and by the graph's own estimate (:func:`backend.graph6.pose_candidates`:
   views that may overlap, ``max_angle_deg`` / ``max_distance``, within the chained covariance;
   ``pose_top_k``).
4. **Measurement** by the VO itself: keyframe i as the VO's keyframe, node j's image as the current
   image, with node j's twist and depth time so that the rolling-shutter and colour-to-depth
   corrections apply as in the odometry, and a seed for the search (never a measurement): the
   graph's estimate of ``T_CiCj`` for pose candidates; for an appearance candidate the graph has
   no good seed for (or whose graph-seeded search failed), place recognition's geometric
   verification (:func:`backend.place_recognition.verify_pair`: ORB + PnP RANSAC + point-to-plane
   ICP, on the keyframes' images undistorted to the pinhole K, since it has no distortion model)
   first, and its pose as the seed. The VO's checks (RANSAC inliers, robust refinement, covariance
   size) are the verification of the graph-seeded ones. On fr1_rpy the
   verified ICP poses are off by 1.9 cm / 2.1 deg (median) with a covariance that explains a
   hundredth of that (mean NEES ~1000 for 6 dof: the depth and colour images of a Kinect are 12-20
   ms apart and the ICP works on depth alone), the VO's by 1.6 cm / 0.8 deg with NEES ~8.5: so
   the graph gets the VO's measurement and covariance.
5. **Screening** (:class:`backend.graph6.LoopScreen6`): each closure against the odometry, then PCM
   in SE(3); the accepted set is the maximum clique, re-evaluated as closures arrive. The graph
   (anchor + odometry + accepted closures) is re-optimised (batch Levenberg-Marquardt) whenever the
   accepted set grows, and at the end with GNC (``gnc``; odometry known inliers).

Outputs (:func:`tools.outputs.write_vo_only_outputs`): trajectories before and after optimisation
(keyframes and every frame), the edges, every loop-closure candidate with its fate (and with truth
its error), the map (:func:`backend.graph6.save_map6`, ``relnav view`` shows it), and with truth
``metrics.json`` / ``report.md``: ATE (evo, SE(3) alignment, as ``relnav vo``) before and after.
"""

from __future__ import annotations

import json
import math
import sys
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

import msgspec
import numpy as np

from frontend.vo_config import VoConfig

__all__ = ["LoopConfig", "GraphConfig", "kinect_graph_profile", "VoOnlyConfig", "VoOnlyOutput", "LoopRecord", "is_vo_only_input", "load_config",
           "VoOnlySlam", "run_vo_only", "evaluate_vo_only", "report_md", "run_command"]

_PosInt = Annotated[int, msgspec.Meta(ge=1)]
_NonNegInt = Annotated[int, msgspec.Meta(ge=0)]
_Pos = Annotated[float, msgspec.Meta(gt=0.0)]
_Prob = Annotated[float, msgspec.Meta(gt=0.0, lt=1.0)]


class LoopConfig(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    """``[loops]`` of a VO-only run's ``--config``: the loop-closure search and screening."""

    enabled: bool = True  # search for loop closures at all
    min_gap: _PosInt = 2  # candidates are nodes at least this many keyframes back
    appearance_top_k: _NonNegInt = 3  # bag-of-words candidates per keyframe (0: none)
    appearance_min_score: Annotated[float, msgspec.Meta(ge=0.0, le=1.0)] = 0.1  # cosine similarity
    pose_top_k: _NonNegInt = 3  # candidates from the graph's estimate per keyframe (0: none)
    max_angle_deg: _Pos = 30.0  # a view within this rotation may overlap (camera ~60 x 45 deg)
    max_distance: _Pos = 0.5  # m, and within this translation
    pose_probability: _Prob = 0.99  # chi-square gate of the pose candidates (6 dof)
    gate_appearance: bool = True  # drop appearance candidates whose view the graph is sure does not overlap
    probability: _Prob = 0.99  # PCM: pairwise consistency (chi-square, 6 dof)
    unary_probability: _Prob = 0.999  # each closure against the odometry alone
    gnc: bool = True  # GNC (TLS) over the accepted closures at the end
    lost_sigma_rot: _Pos = 0.2  # rad per axis, an edge that is only the motion model's prediction
    lost_sigma_trans: _Pos = 0.1  # m per axis, likewise


_NonNeg = Annotated[float, msgspec.Meta(ge=0.0)]


class GraphConfig(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    """``[graph]`` of a VO-only run's ``--config``: the covariance model of the 6-DoF graph
    (:mod:`backend.graph6`, shared/MODEL.md "VO-only runs"). An edge measured by the VO gets
    ``residual_scale (C - F_vo - Ad F_vo Ad^T)``: the VO's covariance C without its own per-image
    floor ``F_vo`` (``[vo] image_sigma_rot / _trans``, which counts each image's error as if it
    were independent per estimate), scaled; each node gets the per-image error ``image_sigma_rot``
    (rad per axis) / ``image_sigma_trans`` (m per axis), shared by all its edges. Defaults: the
    VO's covariance unchanged and no image error; TUM folders: :func:`kinect_graph_profile`."""

    residual_scale: _Pos = 1.0
    image_sigma_rot: _NonNeg = 0.0
    image_sigma_trans: _NonNeg = 0.0

    def image_cov(self) -> np.ndarray | None:
        """The per-image error's 6x6 covariance (``[omega, v]``), None if zero."""
        if self.image_sigma_rot == 0.0 and self.image_sigma_trans == 0.0:
            return None
        sr, st = max(self.image_sigma_rot, 1e-7), max(self.image_sigma_trans, 1e-7)
        return np.diag([sr * sr] * 3 + [st * st] * 3)


def kinect_graph_profile() -> GraphConfig:
    """The graph's covariance model for the Kinect VO (:func:`frontend.vo_config.kinect_profile`),
    fitted by maximum likelihood on the FIRST half of tum-rgbd-fr1-rpy-15hz (keyframes 0-66 of a
    VO-only run: 65 odometry edges and the accepted loop closures between them, errors against
    the motion capture at -10 ms, ``e_ij = a_j - Ad(Z_ij^-1) a_i + n_ij`` jointly, the image
    errors ``a_k`` shared by every edge of image k) and checked on the second half: joint NEES
    0.98 per dof over 1278 dof (the VO's covariance as it is, its floor counted per edge: 1.68).
    The model explains the errors far better than independent per-edge floors (log-likelihood
    +739 on the first half, +1557 on all, same number of parameters). Per-axis fit: 6.1 / 6.2 /
    5.8 mm, isotropic here. The motion capture's own ~1 mm is inside ``image_sigma_trans``
    (1 mm^2 of 37 mm^2). ``python -m tools.bench.vo_only_cov`` re-fits it."""
    return GraphConfig(residual_scale=0.432, image_sigma_rot=4.61e-3, image_sigma_trans=6.06e-3)


class VoOnlyConfig(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    """The ``--config`` TOML of a VO-only run: ``[vo]`` (:class:`frontend.vo_config.VoConfig` keys,
    over the Kinect profile for TUM folders, the defaults otherwise), ``[graph]``
    (:class:`GraphConfig`, over :func:`kinect_graph_profile` for TUM folders) and ``[loops]``
    (:class:`LoopConfig`). Written as ``config.toml`` with every run."""

    vo: VoConfig = msgspec.field(default_factory=VoConfig)
    loops: LoopConfig = msgspec.field(default_factory=LoopConfig)
    graph: GraphConfig = msgspec.field(default_factory=GraphConfig)

    def edge_cov(self, T_ij, cov, image_terms=None) -> np.ndarray:
        """The graph's covariance of an edge the VO measured as ``(T_ij, cov)`` (:class:`GraphConfig`):
        ``residual_scale (C - F_vo)`` with ``F_vo`` the VO's own per-image terms of both images
        exactly as the VO added them (:func:`frontend.vo.odometry.image_error_cov` with
        ``image_terms = (z_C, rate_C, z_K, rate_K)``, the result's ``info["image_terms"]``: the
        constant, angular-rate and depth terms of the current and the keyframe image). Without
        ``image_terms`` only the constant part (rate 0, depth 0) is removed. If the difference is
        not positive definite the VO's covariance is kept (then scaled)."""
        from frontend.vo.odometry import image_error_cov

        C = np.asarray(cov, float)
        v = self.vo
        if v.image_sigma_rot or v.image_sigma_trans or v.image_rate_sigma_s or v.image_sigma_trans_rel:
            z_C, rate_C, z_K, rate_K = (0.0, 0.0, 0.0, 0.0) if image_terms is None else map(float, image_terms)
            R = C - image_error_cov(v, np.asarray(T_ij, float), z_C, rate_C, z_K, rate_K)
            if np.linalg.eigvalsh(0.5 * (R + R.T))[0] > 0:
                C = R
        C = self.graph.residual_scale * C
        return 0.5 * (C + C.T)

    def truth_cov(self, T_ij, edge_cov) -> np.ndarray:
        """Covariance of an edge's error against the truth: the graph's edge covariance plus the two
        images' own errors (``F + Ad(T_ij^-1) F Ad^T``)."""
        from shared.geometry import se3_adjoint, se3_inv

        F = self.graph.image_cov()
        C = np.asarray(edge_cov, float)
        if F is None:
            return C
        Ad = se3_adjoint(se3_inv(np.asarray(T_ij, float)))
        return C + F + Ad @ F @ Ad.T


def load_config(path: str | Path | None, tum: bool) -> VoOnlyConfig:
    """``--config`` FILE (or the defaults): its ``[vo]`` keys replace those of the base profile
    (:func:`frontend.vo_config.kinect_profile` for TUM folders, ``VoConfig()`` otherwise). Raises
    :class:`shared.config.ConfigError` naming the file and key."""
    from shared.config import ConfigError
    from frontend.vo_config import kinect_profile

    base = kinect_profile() if tum else VoConfig()
    gbase = kinect_graph_profile() if tum else GraphConfig()
    if path is None:
        return VoOnlyConfig(vo=base, graph=gbase)
    path = Path(path)
    try:
        raw = msgspec.toml.decode(path.read_bytes())
    except OSError as e:
        raise ConfigError(f"{path}: cannot read configuration: {e.strerror}") from None
    except msgspec.DecodeError as e:
        raise ConfigError(f"{path}: not valid TOML: {e}") from None
    extra = sorted(set(raw) - {"vo", "loops", "graph"})
    if extra:
        raise ConfigError(f"{path}: a VO-only run (no IMU) takes only [vo], [graph] and [loops], not {', '.join(extra)}")
    vo, graph = msgspec.to_builtins(base), msgspec.to_builtins(gbase)
    if not all(isinstance(raw.get(k, {}), dict) for k in ("vo", "loops", "graph")):
        raise ConfigError(f"{path}: [vo], [graph] and [loops] must be tables")
    vo.update(raw.get("vo", {}))
    graph.update(raw.get("graph", {}))
    try:
        return msgspec.convert({"vo": vo, "loops": raw.get("loops", {}), "graph": graph}, VoOnlyConfig)
    except msgspec.ValidationError as e:
        raise ConfigError(f"{path}: {e}") from None


def is_vo_only_input(path: str | Path) -> bool:
    """A TUM RGB-D folder, or a bag folder whose IMU topic has no messages (no gyro)."""
    from shared.tum_rgbd import is_tum_rgbd
    from frontend.sources import recording_has_imu

    p = Path(path)
    if is_tum_rgbd(p):
        return True
    return recording_has_imu(p) is False


# ============================================================================================
# The run
# ============================================================================================
@dataclass
class Node:
    """A keyframe node: ``frame`` = index of its image in the run's frame records, ``T_WC_vo`` its
    chained VO pose, ``edge`` how its incoming edge was measured ("vo", "relocalised",
    "prediction"; None for node 0). Kept in memory: the image (``rgbd``, ~1.5 MB) and the VO
    keyframe without its images (features, points, grey image)."""

    node: int
    t: float
    frame: int
    T_WC_vo: np.ndarray
    rgbd: object  # shared.messages.RgbdFrame
    vo_kf: object  # frontend.vo.keyframe.VoKeyframe (rgb / depth_m dropped)
    depth_dt: float
    twist: np.ndarray | None
    edge: str | None = None
    place: object = None  # backend.place_recognition.PlaceFeatures


@dataclass
class LoopRecord:
    """One loop-closure candidate ``i -> j`` and what became of it. ``sources``: "appearance"
    and/or "pose"; ``status``: "accepted", or why not ("not verified", "not measured",
    "odometry check", "PCM", "GNC"); ``T``, ``cov``: the VO's measurement T_CiCj and its
    covariance in the graph (:meth:`VoOnlyConfig.edge_cov`; None if not measured); ``d2``: squared Mahalanobis distance against the odometry; ``bow``: appearance
    score."""

    lc_id: int
    i: int
    j: int
    sources: list[str]
    status: str
    T: np.ndarray | None = None
    cov: np.ndarray | None = None
    T_verify: np.ndarray | None = None
    d2: float = math.nan
    bow: float = math.nan
    ms_verify: float = 0.0
    ms_measure: float = 0.0


@dataclass
class VoOnlyOutput:
    """Everything a VO-only run produced (see the module docstring)."""

    path: Path
    kind: str
    camera: object
    config: VoOnlyConfig
    records: list  # tools.vo.FrameRecord per frame
    nodes: list[Node]
    graph: object  # backend.graph6.PoseGraph6: anchor, odometry, accepted loop closures, optimised
    loops: list[LoopRecord]
    truth: tuple | None  # (t, T_WC (N, 4, 4)) of the camera, or None
    notes: list[str] = field(default_factory=list)
    stats: object = None
    timing: dict = field(default_factory=dict)
    gnc_rejected: list[int] = field(default_factory=list)
    appearance_gated: int = 0  # appearance candidates dropped: the graph is sure the views do not overlap

    def keyframe_poses(self, optimized: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """``(t (K,), T_WC (K, 4, 4))`` of the keyframes, optimised or chained by the VO."""
        t = np.array([n.t for n in self.nodes])
        if optimized:
            return t, np.array([self.graph.T_WC(n.node) for n in self.nodes]).reshape(-1, 4, 4)
        return t, np.array([n.T_WC_vo for n in self.nodes]).reshape(-1, 4, 4)

    def frame_poses(self, optimized: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """``(t, T_WC)`` of every frame: each frame's chained pose relative to the last keyframe at or
        before it, re-anchored at that keyframe's optimised pose (the VO's own pose without)."""
        from shared.geometry import se3_inv

        t = np.array([r.t for r in self.records])
        T = np.array([r.T_WC for r in self.records]).reshape(-1, 4, 4)
        if not optimized or not self.nodes:
            return t, T
        kf_frames = np.array([n.frame for n in self.nodes])
        out = np.empty_like(T)
        for f in range(len(T)):
            k = int(np.searchsorted(kf_frames, f, side="right") - 1)
            if k < 0:
                out[f] = T[f]
                continue
            n = self.nodes[k]
            out[f] = self.graph.T_WC(n.node) @ se3_inv(n.T_WC_vo) @ T[f]
        return t, out


def _undistortion_maps(camera):
    import cv2

    if not np.any(np.asarray(camera.distortion, float) != 0):
        return None
    return cv2.initUndistortRectifyMap(camera.K, camera.D, None, camera.K, (camera.width, camera.height),
                                       cv2.CV_32FC1)


class VoOnlySlam:
    """The graph side of a VO-only run: :meth:`on_frame` is :func:`tools.vo.run_relnav`'s callback;
    :meth:`finish` does the final screening and optimisation. See the module docstring."""

    def __init__(self, camera, cfg: VoOnlyConfig):
        from backend.graph6 import LoopScreen6, PoseGraph6

        self.camera = camera
        self.cfg = cfg
        self.lc = cfg.loops
        self.nodes: list[Node] = []
        icov = cfg.graph.image_cov()
        self.all = PoseGraph6(image_cov=icov)  # anchor, odometry and every closure that passed the odometry check
        self.graph = PoseGraph6(image_cov=icov)  # anchor, odometry and the accepted closures (optimised)
        self.chain = None
        self.screen = LoopScreen6(self.lc.probability, self.lc.unary_probability)
        self.loops: list[LoopRecord] = []
        self._tried: set[tuple[int, int]] = set()
        self._accepted: set[int] = set()
        self._estimate: dict[int, np.ndarray] = {}  # the optimised poses (node -> T_WC)
        self._frame = -1
        self.timing: Counter = Counter()
        self._maps = _undistortion_maps(camera)
        self._vocab = self._db = None
        if self.lc.enabled:
            from backend.place_recognition import PlaceDatabase, Vocabulary

            self._vocab = Vocabulary.load()
            self._db = PlaceDatabase()
        self._mvo = None  # the VO that measures loop closures (keyframe = the old node)
        from backend.place_recognition import VerifyConfig

        # place recognition with the graph's per-image error (the Kinect's, for TUM folders)
        self._verify_cfg = VerifyConfig(image_sigma_rot=cfg.graph.image_sigma_rot,
                                        image_sigma_trans=cfg.graph.image_sigma_trans)
        self.appearance_gated = 0

    # ------------------------------------------------------------------ per frame
    def on_frame(self, record, vo) -> None:
        self._frame += 1
        if not record.new_keyframe:
            return
        import dataclasses

        from shared.messages import RgbdFrame

        kf = vo.keyframe
        rgbd = RgbdFrame(t=kf.t, width=kf.rgb.shape[1], height=kf.rgb.shape[0],
                         color=np.ascontiguousarray(kf.rgb, np.uint8).tobytes(),
                         depth=np.clip(np.nan_to_num(np.round(kf.depth_m * 1000.0)), 0, 65535).astype("<u2").tobytes())
        slim = dataclasses.replace(kf, rgb=None, depth_m=None)
        twist = record.info.get("twist") if record.info else None
        node = Node(len(self.nodes), float(record.t), self._frame, np.asarray(record.T_WC, float).copy(), rgbd, slim,
                    float(record.depth_dt), None if twist is None else np.asarray(twist, float))
        self._add_node(node, record)

    def _add_node(self, node: Node, record) -> None:
        from backend.graph6 import Chain6

        self.nodes.append(node)
        j = node.node
        t0 = time.process_time()
        self._place_features(node)
        if j == 0:
            self.all.anchor(0)
            self.graph.anchor(0)
            self.chain = Chain6(first=0)
            self._estimate[0] = np.eye(4)
        else:
            T, C, how = self._odometry(node, record)
            node.edge = how
            self.all.add_odometry(j - 1, j, T, C)
            self.graph.add_odometry(j - 1, j, T, C)
            self.chain.append(T, C)
            self._estimate[j] = self._estimate[j - 1] @ T
        self.timing["graph_s"] += time.process_time() - t0
        if self.lc.enabled and j >= self.lc.min_gap:
            self._search(node)
        if self._db is not None and node.place is not None:
            self._db.add(j, node.place.bow)

    def _odometry(self, node: Node, record):
        from shared.geometry import se3_inv

        prev = self.nodes[node.node - 1]
        if record.status == "ok" and record.T_KC is not None and record.cov is not None:
            T = np.asarray(record.T_KC, float)
            return T, self.cfg.edge_cov(T, record.cov, (record.info or {}).get("image_terms")), "vo"
        # lost: measure the edge again, seeded by the prediction, then by place recognition
        T_pred = se3_inv(prev.T_WC_vo) @ node.T_WC_vo
        res = self._measure(prev, node, T_pred)
        if res is None and self._vocab is not None:
            v = self._verify(prev, node)
            if v is not None:
                res = self._measure(prev, node, v.T_CiCj)
        if res is not None:
            return res[0], self.cfg.edge_cov(*res), "relocalised"
        sr, st = self.lc.lost_sigma_rot, self.lc.lost_sigma_trans
        return T_pred, np.diag([sr * sr] * 3 + [st * st] * 3), "prediction"

    # ------------------------------------------------------------------ place recognition
    def _pinhole_keyframe(self, node: Node):
        """The node as a :class:`shared.messages.Keyframe` for place recognition: images undistorted
        to the pinhole K (colour bilinear, depth nearest), roll = pitch = 0, T_BC = identity."""
        import cv2

        from shared.messages import Keyframe

        rgb, depth = node.rgbd.color_array(), node.rgbd.depth_mm()
        if self._maps is not None:
            rgb = cv2.remap(rgb, *self._maps, cv2.INTER_LINEAR)
            depth = cv2.remap(depth, *self._maps, cv2.INTER_NEAREST)
        c = self.camera
        return Keyframe(node=node.node, t=node.t, roll=0.0, pitch=0.0, fx=c.fx, fy=c.fy, cx=c.cx, cy=c.cy,
                        width=c.width, height=c.height, T_BC=np.eye(4).ravel().tolist(),
                        color=np.ascontiguousarray(rgb).tobytes(), depth=np.ascontiguousarray(depth, "<u2").tobytes())

    def _place_features(self, node: Node) -> None:
        if self._vocab is None:
            return
        from backend.place_recognition import keyframe_features

        t0 = time.process_time()
        node.place = keyframe_features(self._pinhole_keyframe(node), self._vocab)
        self.timing["place_features_s"] += time.process_time() - t0

    def _verify(self, a: Node, b: Node):
        from backend.place_recognition import verify_pair

        t0 = time.process_time()
        try:
            return verify_pair(self._pinhole_keyframe(a), a.place, self._pinhole_keyframe(b), b.place, self._verify_cfg)
        finally:
            self.timing["verify_s"] += time.process_time() - t0
            self.timing["verify_n"] += 1

    def _measure(self, a: Node, b: Node, T_prior):
        """The VO's estimate of ``T_{C_a C_b}`` (node a as its keyframe, node b's image) seeded by
        ``T_prior``, with node b's twist and depth time; ``(T, cov, image_terms)`` (the VO's
        ``info["image_terms"]``, for :meth:`VoOnlyConfig.edge_cov`) or None."""
        import msgspec as _m

        from frontend.vo import KeyframeVO

        if self._mvo is None:
            cfg = _m.structs.replace(self.cfg.vo, kf_translation=1e9, kf_rotation=1e9, kf_min_inliers=1,
                                     kf_min_overlap=0.0)  # never a keyframe of its own
            self._mvo = KeyframeVO(self.camera, cfg)
        t0 = time.process_time()
        try:
            vo = self._mvo
            vo.reset()
            vo.keyframe = a.vo_kf
            res = vo.process(b.rgbd, T_CrC_prior=np.asarray(T_prior, float), depth_dt=b.depth_dt, twist_C=b.twist)
        finally:
            self.timing["measure_s"] += time.process_time() - t0
            self.timing["measure_n"] += 1
        if not res.ok:
            return None
        return np.asarray(res.T_CrC, float), np.asarray(res.cov, float), res.info.get("image_terms")

    def _search(self, node: Node) -> None:
        from backend.graph6 import pose_candidates, view_overlap
        from shared.geometry import se3_inv

        lc, j = self.lc, node.node
        cands: dict[int, list[str]] = {}
        bow: dict[int, float] = {}
        if lc.appearance_top_k and node.place is not None:
            for i, s in self._db.query(node.place.bow, j - lc.min_gap, lc.appearance_top_k, lc.appearance_min_score):
                bow[i] = s
                if lc.gate_appearance and not view_overlap(self._estimate, self.chain, i, j, math.radians(
                        lc.max_angle_deg), lc.max_distance, lc.pose_probability)[0]:
                    self.appearance_gated += 1  # the graph is sure these views do not overlap
                    continue
                cands.setdefault(i, []).append("appearance")
        if lc.pose_top_k:
            t0 = time.process_time()
            for i in pose_candidates(self._estimate, self.chain, j, lc.min_gap, math.radians(lc.max_angle_deg),
                                     lc.max_distance, lc.pose_probability, lc.pose_top_k):
                cands.setdefault(i, []).append("pose")
            self.timing["pose_candidates_s"] += time.process_time() - t0
        grew = False
        for i, src in sorted(cands.items()):
            if (i, j) in self._tried:
                continue
            self._tried.add((i, j))
            a = self.nodes[i]
            rec = LoopRecord(len(self.loops), i, j, src, "not measured", bow=bow.get(i, math.nan))
            self.loops.append(rec)
            m = None
            if "pose" in src:  # the graph's estimate as the seed: the VO's own search
                c0 = time.process_time()
                m = self._measure(a, node, se3_inv(self._estimate[i]) @ self._estimate[j])
                rec.ms_measure += 1e3 * (time.process_time() - c0)
            if m is None and "appearance" in src:  # place recognition's verified pose as the seed
                c0 = time.process_time()
                v = self._verify(a, node)
                rec.ms_verify = 1e3 * (time.process_time() - c0)
                if v is None:
                    rec.status = "not verified"
                    continue
                rec.T_verify = np.asarray(v.T_CiCj, float)
                c0 = time.process_time()
                m = self._measure(a, node, rec.T_verify)
                rec.ms_measure += 1e3 * (time.process_time() - c0)
            if m is None:
                continue
            rec.T, rec.cov = m[0], self.cfg.edge_cov(*m)
            ok, rec.d2 = self.screen.submit(self.chain, i, j, rec.T, rec.cov, rec.lc_id)
            if not ok:
                rec.status = "odometry check"
                continue
            self.all.add_loop_closure(i, j, rec.T, rec.cov, rec.lc_id, "+".join(src))
            rec.status = "PCM"  # until the clique takes it
            grew = True
        if grew:
            self._update_accepted()

    def _update_accepted(self, final: bool = False) -> None:
        t0 = time.process_time()
        acc = set(self.screen.accepted())
        changed = acc != self._accepted
        self._accepted = acc
        for r in self.loops:
            if r.status in ("accepted", "PCM"):
                r.status = "accepted" if r.lc_id in acc else "PCM"
        if changed or final:
            g = self.all.without_loop_closures(acc)
            for n, T in self._estimate.items():  # start from the last optimum
                g.set_pose(n, T)
            if final and self.lc.gnc:
                w = g.gnc(self.lc.probability)
                out = [g.records[k].lc_id for k in range(len(w)) if g.records[k] is not None
                       and g.records[k].kind == "loop_closure" and w[k] < 0.5]
                if out:
                    for r in self.loops:
                        if r.lc_id in out:
                            r.status = "GNC"
                    g = g.without_loop_closures(acc - set(out))
                    g.optimize()
                self.gnc_rejected = out
            else:
                g.optimize()
            self.graph = g
            self._estimate = {n: g.T_WC(n) for n in g.nodes()}
        self.timing["optimise_s"] += time.process_time() - t0

    def finish(self):
        self.gnc_rejected = []
        if self.nodes:
            self._update_accepted(final=True)
        return self.graph


def run_vo_only(path: str | Path, cfg: VoOnlyConfig | None = None, *, progress: bool = False,
                max_frames: int | None = None) -> VoOnlyOutput:
    """The VO-only run over a recording (see the module docstring). ``cfg``: default
    :func:`load_config` (None); ``max_frames``: only the first N frames."""
    import cv2

    from tools.vo import open_recording, run_relnav

    rec = open_recording(path)
    if cfg is None:
        cfg = load_config(None, rec.kind == "tum")
    cv2.setNumThreads(1)
    slam = VoOnlySlam(rec.camera, cfg)
    bar = None
    cb = None
    if progress:
        from tqdm import tqdm

        total = getattr(rec.stats, "pairs", None) if rec.kind == "tum" else None
        if max_frames is not None and total:
            total = min(total, max_frames)
        bar = tqdm(total=total or None, unit="frame", desc="relnav run (VO only)", leave=False)
        cb = lambda n: bar.update(1)  # noqa: E731

    def frames():
        for k, f in enumerate(rec.frames()):
            if max_frames is not None and k >= max_frames:
                return
            yield f

    t0, c0 = time.perf_counter(), time.process_time()
    try:
        records = run_relnav(frames(), rec.camera, cfg.vo, progress=cb, on_frame=slam.on_frame)
        slam.finish()
    finally:
        if bar is not None:
            bar.close()
    timing = dict(slam.timing)
    timing["wall_s"] = time.perf_counter() - t0
    timing["cpu_s"] = time.process_time() - c0
    if len(records) < 2:
        raise ValueError(f"{path}: fewer than 2 readable RGB-D frames"
                         + (f" ({rec.stats.summary()})" if hasattr(rec.stats, "summary") else ""))
    return VoOnlyOutput(Path(path), rec.kind, rec.camera, cfg, records, slam.nodes, slam.graph, slam.loops,
                        rec.truth, list(rec.notes), rec.stats, timing, list(slam.gnc_rejected), slam.appearance_gated)


# ============================================================================================
# Evaluation
# ============================================================================================
def _err(T_true, T_est):
    from shared.geometry import se3_inv, se3_log

    return se3_log(se3_inv(T_true) @ T_est)


def evaluate_vo_only(out: VoOnlyOutput, truth_offset_s: float = 0.0) -> dict:
    """Metrics against the ground truth (``out.truth`` shifted by ``truth_offset_s``, see
    :func:`tools.vo.shift_truth`): ATE (evo, SE(3) Umeyama alignment without scale, RMSE) of the
    keyframes and of every frame before and after optimisation, RPE of the frames, and every
    loop closure's error ``Log(T_true^-1 T)`` with its NEES."""
    from shared.geometry import se3_inv
    from tools.vo import CHI2_6_95, rpe_ate, shift_truth, truth_at

    truth = shift_truth(out.truth, truth_offset_s)
    m: dict = {"truth_offset_s": truth_offset_s}
    for name, fn in (("keyframes", out.keyframe_poses), ("frames", out.frame_poses)):
        t, _ = fn(False)
        T_true, valid = truth_at(t, truth)
        v = np.flatnonzero(valid)
        for key, opt in (("vo", False), ("optimized", True)):
            _, T = fn(opt)
            r = rpe_ate(t[v], T[v], T_true[v])
            if name == "keyframes":
                r = {k: r[k] for k in ("poses", "ate_m") if k in r} | ({"notes": r["notes"]} if "notes" in r else {})
            m.setdefault(name, {})[key] = r
    tk = np.array([n.t for n in out.nodes])
    T_true_k, valid_k = truth_at(tk, truth)
    lcs = []
    for r in out.loops:
        d = {"id": r.lc_id, "i": r.i, "j": r.j, "sources": r.sources, "status": r.status}
        if r.T is not None and valid_k[r.i] and valid_k[r.j]:
            T_ij = se3_inv(T_true_k[r.i]) @ T_true_k[r.j]
            e = _err(T_ij, r.T)
            d.update(err_trans_m=float(np.linalg.norm(e[3:])), err_rot_deg=float(np.degrees(np.linalg.norm(e[:3]))),
                     nees=float(e @ np.linalg.solve(out.config.truth_cov(r.T, r.cov), e)))
            if r.T_verify is not None:
                ev = _err(T_ij, r.T_verify)
                d.update(verify_err_trans_m=float(np.linalg.norm(ev[3:])),
                         verify_err_rot_deg=float(np.degrees(np.linalg.norm(ev[:3]))))
        lcs.append(d)
    m["loop_closure_errors"] = lcs
    acc = [d for d in lcs if d["status"] == "accepted" and "nees" in d]
    summ = {}
    for name, sel in (("accepted", acc), ("rejected", [d for d in lcs if d["status"] != "accepted" and "nees" in d])):
        if not sel:
            summ[name] = {"n": 0}
            continue
        te = np.array([d["err_trans_m"] for d in sel])
        re = np.array([d["err_rot_deg"] for d in sel])
        ne = np.array([d["nees"] for d in sel])
        summ[name] = {"n": len(sel), "trans_median_m": float(np.median(te)), "trans_p90_m": float(np.percentile(te, 90)),
                      "trans_max_m": float(te.max()), "rot_median_deg": float(np.median(re)),
                      "rot_p90_deg": float(np.percentile(re, 90)), "rot_max_deg": float(re.max()),
                      "nees_mean": float(ne.mean()), "nees_median": float(np.median(ne)),
                      "in95": float(np.mean((ne >= CHI2_6_95[0]) & (ne <= CHI2_6_95[1]))),
                      "beyond_99.9": int(np.sum(ne > 22.458))}
    m["loop_closure_summary"] = summ
    # the odometry edges against the truth, for comparison
    odo = []
    for n in out.nodes[1:]:
        if n.edge is None or not (valid_k[n.node - 1] and valid_k[n.node]):
            continue
        r = next(x for x in out.graph.records if x is not None and x.kind == "odometry" and x.j == n.node)
        e = _err(se3_inv(T_true_k[n.node - 1]) @ T_true_k[n.node], r.T)
        odo.append((np.linalg.norm(e[3:]), np.degrees(np.linalg.norm(e[:3])), float(e @ np.linalg.solve(out.config.truth_cov(r.T, r.cov), e))))
    if odo:
        o = np.array(odo)
        m["odometry_edge_errors"] = {"n": len(o), "trans_median_m": float(np.median(o[:, 0])),
                                     "rot_median_deg": float(np.median(o[:, 1])), "nees_mean": float(o[:, 2].mean())}
    return m


def counts(out: VoOnlyOutput) -> dict:
    """What the run did: frames, estimates, keyframes, how the edges were measured, and the loop
    closures by stage."""
    c = Counter(r.status for r in out.loops)
    src = Counter(s for r in out.loops for s in r.sources)
    return {"frames": len(out.records), "estimates": sum(r.status == "ok" for r in out.records),
            "keyframes": len(out.nodes), "edges": dict(Counter(n.edge for n in out.nodes[1:])),
            "vo_failures": dict(Counter(r.status for r in out.records if r.status not in ("ok", "first"))),
            "loop_candidates": len(out.loops), "candidates_by_source": dict(src),
            "appearance_gated": out.appearance_gated,
            "verified": sum(r.T_verify is not None for r in out.loops),
            "measured": sum(r.T is not None for r in out.loops),
            "loop_closures_accepted": c.get("accepted", 0),
            "rejected": {k: v for k, v in c.items() if k != "accepted"}}


def report_md(out: VoOnlyOutput, m: dict | None, title: str) -> str:
    c = counts(out)
    L = [f"# {title}", "", "VO-only run (no IMU): keyframe VO, 6-DoF pose graph of keyframe camera poses, loop "
         "closures (appearance + the graph's estimate, measured by the VO, screened against the odometry and by "
         "PCM in SE(3), GNC), batch optimisation. Frame: W = the first keyframe's camera (OpenCV optical axes).", ""]
    L += [f"- {n}" for n in out.notes]
    L += [f"- {c['frames']} frames, {c['estimates']} VO estimates, {c['keyframes']} keyframes; edges: "
          + ", ".join(f"{k} {v}" for k, v in sorted(c["edges"].items())),
          "- VO without estimate: " + (", ".join(f"{k} {v}" for k, v in sorted(c["vo_failures"].items())) or "none"),
          f"- loop-closure candidates {c['loop_candidates']} (" + ", ".join(f"{k} {v}" for k, v in
                                                                          sorted(c["candidates_by_source"].items()))
          + f"), verified by place recognition {c['verified']}, measured by the VO {c['measured']}, accepted "
          f"{c['loop_closures_accepted']}; not accepted: "
          + (", ".join(f"{k} {v}" for k, v in sorted(c["rejected"].items())) or "none"),
          f"- CPU {out.timing.get('cpu_s', 0):.1f} s (place features {out.timing.get('place_features_s', 0):.1f} s, "
          f"verification {out.timing.get('verify_s', 0):.1f} s for {out.timing.get('verify_n', 0)}, VO measurements "
          f"{out.timing.get('measure_s', 0):.1f} s for {out.timing.get('measure_n', 0)}, optimisation "
          f"{out.timing.get('optimise_s', 0):.1f} s); wall {out.timing.get('wall_s', 0):.1f} s", ""]
    if m is None:
        L.append("No ground truth: no accuracy numbers.")
        return "\n".join(L) + "\n"
    f = lambda x: "-" if x is None else f"{x:.4f}"  # noqa: E731
    L += [f"Ground truth at image stamp {m['truth_offset_s']:+.3f} s. ATE: evo, SE(3) Umeyama alignment without "
          "scale, RMSE (m); RPE: all frame pairs 1 s apart, m/s and deg/s.", "",
          "| trajectory | ATE keyframes (m) | ATE frames (m) | RPE frames (m/s) | RPE frames (deg/s) |", "|---|---|---|---|---|"]
    for key, name in (("vo", "chained VO"), ("optimized", "optimised graph")):
        k, fr = m["keyframes"][key], m["frames"][key]
        L.append(f"| {name} | {f(k.get('ate_m'))} | {f(fr.get('ate_m'))} | {f(fr.get('rpe_trans_m_s'))} | "
                 f"{'-' if fr.get('rpe_rot_deg_s') is None else format(fr['rpe_rot_deg_s'], '.3f')} |")
    L.append("")
    L += ["Loop closures against the truth (error = Log(T_true^-1 T), NEES with the graph's edge covariance plus both images' own errors, 6 dof):", "",
          "| closures | n | trans median / p90 / max (m) | rot median / p90 / max (deg) | NEES mean | beyond chi2 99.9% |",
          "|---|---|---|---|---|---|"]
    for name, s in m["loop_closure_summary"].items():
        if not s["n"]:
            L.append(f"| {name} | 0 | - | - | - | - |")
            continue
        L.append(f"| {name} | {s['n']} | {s['trans_median_m']:.4f} / {s['trans_p90_m']:.4f} / {s['trans_max_m']:.4f} | "
                 f"{s['rot_median_deg']:.2f} / {s['rot_p90_deg']:.2f} / {s['rot_max_deg']:.2f} | {s['nees_mean']:.1f} | "
                 f"{s['beyond_99.9']} |")
    if "odometry_edge_errors" in m:
        o = m["odometry_edge_errors"]
        L += ["", f"Odometry edges for comparison: {o['n']}, trans median {o['trans_median_m']:.4f} m, rot median "
              f"{o['rot_median_deg']:.2f} deg, NEES mean {o['nees_mean']:.1f}."]
    return "\n".join(L) + "\n"


# ============================================================================================
# Command (relnav run on a recording without IMU)
# ============================================================================================
def run_command(args) -> int:
    """``relnav run INPUT --out DIR`` for an input without IMU (called by :mod:`tools.run`)."""
    from shared.config import ConfigError
    from tools.outputs import OutputError, check_out_dir, staged_out_dir, write_vo_only_outputs

    def error(msg) -> int:
        print(f"relnav run: error: {msg}", file=sys.stderr)
        return 2

    if getattr(args, "vo", "real") == "synthetic":
        return error(f"{args.input}: --vo synthetic draws the VO from truth.csv and needs an IMU; this recording "
                     "has none (a VO-only run uses the real VO)")
    off = float(getattr(args, "truth_offset", 0.0) or 0.0)
    if not math.isfinite(off) or abs(off) > 1.0:
        return error("--truth-offset must be a number of seconds in [-1, 1]")
    force = getattr(args, "force", False)
    from shared.tum_rgbd import is_tum_rgbd

    try:
        check_out_dir(Path(args.out), force)
        cfg = load_config(args.config, is_tum_rgbd(args.input))
        if getattr(args, "no_backend", False):
            cfg = msgspec.structs.replace(cfg, loops=msgspec.structs.replace(cfg.loops, enabled=False))
        out = run_vo_only(args.input, cfg, progress=not getattr(args, "quiet", False))
        m = evaluate_vo_only(out, off) if out.truth is not None else None
        with staged_out_dir(Path(args.out), force) as stage:
            write_vo_only_outputs(stage, out, m, report_md(out, m, f"relnav run {out.path.name} (VO only)"))
    except (ConfigError, OutputError, ValueError, OSError) as e:
        return error(e)
    c = counts(out)
    print(f"VO-only run (no IMU in {args.input}): {c['frames']} frames in {out.timing['wall_s']:.1f} s, "
          f"{c['estimates']} VO estimates, {c['keyframes']} keyframes -> {args.out}")
    print(f"loop closures: {c['loop_candidates']} candidates, {c['measured']} measured, "
          f"{c['loop_closures_accepted']} accepted")
    if m is not None:
        s = m["loop_closure_summary"]["accepted"]
        if s["n"]:
            print(f"accepted loop closures vs truth: translation median {s['trans_median_m']:.4f} m "
                  f"(max {s['trans_max_m']:.4f}), rotation median {s['rot_median_deg']:.2f} deg "
                  f"(max {s['rot_max_deg']:.2f}), NEES mean {s['nees_mean']:.1f}")
        k, fr = m["keyframes"], m["frames"]
        fmt = lambda x: "-" if x is None else f"{x:.4f} m"  # noqa: E731
        print(f"ATE keyframes: chained VO {fmt(k['vo'].get('ate_m'))}, optimised {fmt(k['optimized'].get('ate_m'))}; "
              f"every frame: {fmt(fr['vo'].get('ate_m'))} -> {fmt(fr['optimized'].get('ate_m'))} "
              f"(truth at image stamp {off:+.3f} s)")
    else:
        print("no ground truth: no accuracy numbers")
    print(f"report: {(Path(args.out) / 'report.md').resolve()}")
    return 0


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(type(o).__name__)


def dumps_metrics(m: dict) -> str:
    return json.dumps(m, indent=2, default=_json_default)
