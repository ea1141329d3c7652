"""The front end run offline over a recording (``relnav run``): sensor messages and VO results in
arrival order through the relative MEKF, the edges chained into a global trajectory.

- ``vo="real"`` (default): the images go through the keyframe VO inside
  :class:`frontend.frontend.FrontEnd` (inline, ``threaded=False``: deterministic, each VO result
  released ``vo_delay_s`` after its image); with ``backend=True`` every Edge and Keyframe goes on
  to a :class:`backend.service.BackEnd` (synchronous iSAM2, place recognition optional) in the
  same process. Truth is optional (no truth.csv: node 0 at the W origin, yaw 0, the down of
  node 0 from the first sonar range).
- ``vo="synthetic"``: the VO is :mod:`frontend.synthetic_vo` drawn from the truth beside the bag
  (the images' time stamps are used, their pixels are not); needs truth.csv.

No file I/O here except reading the recording; :mod:`tools.run` writes the outputs.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

import numpy as np

import msgspec

from shared.config import VehicleConfig
from shared.geometry import quat_slerp, quat_to_rot, quat_to_rot_batch, se3
from shared.messages import Edge, ImuSample, Keyframe, RgbdFrame, SonarSample
from frontend.config import FrontendConfig
from frontend.mekf.filter import RelativeMekf
from frontend.mekf.global_chain import GlobalChain
from frontend.synthetic_vo import draw_vo
from frontend.vo_config import VoConfig

__all__ = ["RunConfig", "RunOutput", "interp_poses", "start_pose", "run_recording", "run_messages",
           "run_frontend", "vo_statistics", "optimized_graph", "node_poses"]


class RunConfig(FrontendConfig):
    """The ``--config FILE`` of ``relnav run``: ``[filter]``, ``[synthetic_vo]`` (``--vo synthetic``)
    and ``[vo]`` (the keyframe VO, :class:`frontend.vo_config.VoConfig`), plus ``vo_delay_s``, the
    time after its image at which an inline VO result reaches the filter (``--vo real``)."""

    vo: VoConfig = msgspec.field(default_factory=VoConfig)
    vo_delay_s: Annotated[float, msgspec.Meta(ge=0.0)] = 0.1


@dataclass
class RunOutput:
    t: np.ndarray  # (T,) filter output times (every IMU sample)
    node: np.ndarray  # (T,) current node id
    x: np.ndarray  # (T, nx) state vectors (frontend.mekf.state layout)
    P: np.ndarray  # (T, n, n) MODEL.md error-state covariance (14 or 20)
    node_id: np.ndarray  # (K,)
    node_t: np.ndarray  # (K,) image time of each node's keyframe (node 0: filter start)
    edges: list[Edge]
    T_WN0: np.ndarray  # node 0's global pose used for the chain
    counts: dict = field(default_factory=dict)
    vo_keyframe_T_WB: np.ndarray | None = None  # true body poses at the keyframes (synthetic VO)
    n_vo: int = 0
    P_global_pos: np.ndarray | None = None  # (T, 3, 3) from the filter's global consider states
    config: FrontendConfig | None = None  # the effective configuration
    vo: str = "synthetic"  # which VO produced the results
    vo_stats: dict | None = None  # real VO: see vo_statistics
    backend: object | None = None  # the BackEnd that received every Edge and Keyframe (or None)
    keyframe_t: np.ndarray | None = None  # image times of the VO keyframes the filter used (= node_t[1:])

    def global_poses(self) -> tuple[np.ndarray, np.ndarray, GlobalChain]:
        """Chained global body poses ``T_WN(node) T_NB`` (T, 4, 4) and 3x3 position covariances."""
        chain = GlobalChain(T_WN0=self.T_WN0)
        for e in self.edges:
            chain.add_edge(e)
        T = np.empty((self.t.size, 4, 4))
        C = np.empty((self.t.size, 3, 3))
        for i, (j, x, P) in enumerate(zip(self.node, self.x, self.P)):
            T[i] = chain.vehicle_pose(int(j), se3(quat_to_rot(x[3:7]), x[0:3]))
            C[i] = chain.position_cov(int(j), x[0:3], P[0:3, 0:3])
        if self.P_global_pos is not None:
            C = self.P_global_pos
        return T, C, chain


def interp_poses(t_truth, p_W, q_WB_xyzw, t) -> np.ndarray:
    """Body poses (len(t), 4, 4) at times ``t`` from a truth table: linear position, slerp rotation."""
    t = np.asarray(t, float)
    i = np.clip(np.searchsorted(t_truth, t, side="right") - 1, 0, len(t_truth) - 2)
    a = np.clip((t - t_truth[i]) / (t_truth[i + 1] - t_truth[i]), 0.0, 1.0)
    out = np.tile(np.eye(4), (t.size, 1, 1))
    out[:, :3, :3] = quat_to_rot_batch(quat_slerp(q_WB_xyzw[i], q_WB_xyzw[i + 1], a))
    out[:, :3, 3] = (1 - a)[:, None] * p_W[i] + a[:, None] * p_W[i + 1]
    return out


def _sampled_initial_state(truth, t0, T_WN0, cfg, vehicle, rng):
    from shared.geometry import quat_from_rot, so3_exp
    from frontend.mekf.state import make_state

    P0 = RelativeMekf(cfg.filter, vehicle).P[:14, :14]
    e = np.linalg.cholesky(P0) @ rng.normal(size=14)
    T0 = interp_poses(truth["t"], truth["p_W"], truth["q_WB_xyzw"], [t0])[0]
    R_rel = T_WN0[:3, :3].T @ T0[:3, :3]
    i = int(np.clip(np.searchsorted(truth["t"], t0), 0, truth["t"].size - 1))
    ext = {}
    if cfg.filter.use_extrinsics:
        ext = dict(q_BC_xyzw=vehicle.camera.q_BC_xyzw, p_BC=vehicle.camera.p_BC)
    return make_state(q_NB_xyzw=quat_from_rot(R_rel @ so3_exp(-e[3:6])), v_B=truth["v_B"][i] - e[6:9],
                      b_g=truth["b_g"][i] - e[9:12], b_a=truth["b_a"][i][:2] - e[12:14], **ext)


def _global_position_covs(f: RelativeMekf, rec: list, edges: list[Edge], psi0: float) -> np.ndarray | None:
    """(T, 3, 3) covariances of the chained global position from the filter's consider states
    (None without them); ``psi0``: node 0's global yaw."""
    if not f.n_consider:
        return None
    yaw = {0: psi0}
    for e in edges:
        yaw[e.to_node] = yaw[e.from_node] + e.yaw
    return np.array([f.global_position_cov(r[3], yaw[r[1]], r[2][0:3]) for r in rec])


def start_pose(truth: dict, t0: float) -> np.ndarray:
    """Node 0 in W (4x4): the true body pose at ``t0`` with roll and pitch removed (the known start)."""
    from frontend.synthetic_vo import node_frames

    T0 = interp_poses(truth["t"], truth["p_W"], truth["q_WB_xyzw"], [t0])[0]
    return node_frames(T0, np.zeros((0, 4, 4)))[0]


def vo_statistics(counts: dict, n_frames: int, n_nodes: int) -> dict:
    """What the keyframe VO did, from :meth:`FrontEnd.all_counts`: images given, estimates made,
    estimates the filter applied (``accepted``) or gated out, keyframes declared, nodes created,
    and every failure reason with its count (``frontend.vo.quality.REASONS`` and the front end's
    own, e.g. ``vo_bad_frame``)."""
    from frontend.vo.quality import REASONS

    failures = {r: int(counts[f"vo.{r}"]) for r in REASONS if counts.get(f"vo.{r}", 0)}
    for k in ("vo_bad_frame", "vo_exception", "vo_busy_dropped", "vo_keyframe_unknown", "vo_keyframe_rejected"):
        if counts.get(k, 0):
            failures[k] = int(counts[k])
    return {"frames": int(n_frames), "estimates": int(counts.get("vo.ok", 0)),
            "accepted": int(counts.get("filter.vo_accepted", 0)), "gated": int(counts.get("filter.vo_gated", 0)),
            "too_old": int(counts.get("filter.vo_too_old", 0)), "keyframes": int(counts.get("vo.keyframe", 0)),
            "nodes": int(n_nodes), "failures": failures}


def run_frontend(messages, vehicle: VehicleConfig, cfg: FrontendConfig, vo_cfg: VoConfig | None = None, *,
                 T_WN0: np.ndarray | None = None, backend=None, vo_delay_s: float = 0.1, progress=None,
                 x0=None, keyframe_images: bool | None = None) -> RunOutput:
    """The real front end (:class:`frontend.frontend.FrontEnd`, inline VO, deterministic) over
    ``messages`` (ImuSample / SonarSample / RgbdFrame in arrival order; anything else is counted
    as ``unexpected_message``). Every Edge and Keyframe it emits is handed to ``backend``
    (a :class:`backend.service.BackEnd`, or None); the back end's goals are not fed back.

    ``T_WN0``: node 0 in W (default: origin, yaw 0, down = node 0's down from the first sonar
    range). ``progress(t)`` is called with the IMU time. ``x0``: initial filter state (default:
    level from the first accelerometer sample). ``keyframe_images``: send the keyframes' images
    (default: only when there is a back end)."""
    from frontend.frontend import FrontEnd

    if keyframe_images is None:
        keyframe_images = backend is not None
    fe = FrontEnd(vehicle, cfg, vo_cfg, threaded=False, vo_delay_s=vo_delay_s, keyframe_images=keyframe_images)
    f = fe.mekf
    if x0 is not None:
        f.set_initial_state(x0)
    if T_WN0 is not None:
        f.psi_WN = float(np.arctan2(T_WN0[1, 0], T_WN0[0, 0]))
    psi0 = f.psi_WN
    f.record = []
    edges: list[Edge] = []
    n_frames = 0

    def take(out):
        for o in out:
            if isinstance(o, Edge):
                edges.append(o)
            if backend is not None and isinstance(o, (Edge, Keyframe)):
                backend.handle(o)

    for msg in messages:
        if isinstance(msg, RgbdFrame):
            n_frames += 1
        take(fe.handle(msg))
        if progress is not None and isinstance(msg, ImuSample):
            progress(msg.t)
    take(fe.finish())
    f.flush()
    take(fe._new_nodes())  # edges of keyframes applied by the last flush (none in practice)
    rec = f.record
    f.record = None
    if not rec:
        raise ValueError("the recording has no usable IMU sample (the filter never started)")
    nm = f.n_model
    if T_WN0 is None:
        d0 = next((float(r[2][-1]) for r in reversed(rec) if r[1] == 0), 0.0)
        T_WN0 = se3(np.eye(3), [0.0, 0.0, d0])
    counts = {**fe.all_counts(), "sonar": f.sonar_counts.tolist(), "accel": f.accel_counts.tolist()}
    node_t = np.array([n.t for n in f.nodes])
    return RunOutput(
        P_global_pos=_global_position_covs(f, rec, edges, psi0),
        t=np.array([r[0] for r in rec]), node=np.array([r[1] for r in rec], dtype=np.int64),
        x=np.array([r[2] for r in rec]), P=np.array([r[3][:nm, :nm] for r in rec]),
        node_id=np.array([n.node for n in f.nodes], dtype=np.int64), node_t=node_t,
        edges=edges, T_WN0=T_WN0, counts=counts, n_vo=int(counts.get("vo.ok", 0)), vo="real",
        vo_stats=vo_statistics(counts, n_frames, len(edges)), backend=backend, keyframe_t=node_t[1:])


def optimized_graph(backend):
    """The back end's map as one :class:`backend.graph.PoseGraph`: odometry plus the loop closures
    it accepted, optimised in batch (node 0 at the identity). None without edges."""
    from backend.graph import PoseGraph

    if backend is None or not backend.edges:
        return None
    pg = PoseGraph()
    for e in backend.edges:
        pg.add_edge(e)
    for lc in backend.in_graph.values():
        pg.add_loop_closure(lc)
    pg.optimize()
    return pg


def node_poses(pg, T_WN0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(nodes (K,), T_WN (K, 4, 4))``: the graph's node poses placed in W by node 0's pose."""
    nodes = np.array(pg.nodes(), dtype=np.int64)
    return nodes, np.array([T_WN0 @ pg.T_WN(int(n)) for n in nodes]).reshape(-1, 4, 4)


def run_messages(messages, vehicle: VehicleConfig, cfg: FrontendConfig, vo_events, T_WN0=None,
                 progress=None, x0=None) -> RunOutput:
    """Run the filter over time-ordered sensor ``messages`` merged with ``vo_events``
    (``(arrival_time, VoMeasurement)``, sorted). ``progress(t)`` is called with the IMU time. ``x0``:
    initial state (default: level from the first accelerometer sample, at rest, zero biases)."""
    f = RelativeMekf(cfg.filter, vehicle, x0=x0)
    if T_WN0 is not None:
        f.psi_WN = float(np.arctan2(T_WN0[1, 0], T_WN0[0, 0]))
    psi0 = f.psi_WN
    f.record = []
    vo_i = 0
    edges: list[Edge] = []
    for msg in messages:
        t = msg.t
        while vo_i < len(vo_events) and vo_events[vo_i][0] <= t:
            f.on_vo(vo_events[vo_i][1])
            vo_i += 1
        if isinstance(msg, ImuSample):
            f.on_imu(msg)
            if progress is not None:
                progress(t)
        elif isinstance(msg, SonarSample):
            f.on_sonar(msg)
    f.flush()
    edges += f.pop_edges()
    rec = f.record
    f.record = None
    nm = f.n_model
    if T_WN0 is None:
        T_WN0 = se3(np.eye(3), [0.0, 0.0, f.d_node if f.d_node is not None else 0.0])
    Cg = _global_position_covs(f, rec, edges, psi0)
    return RunOutput(
        P_global_pos=Cg,
        t=np.array([r[0] for r in rec]), node=np.array([r[1] for r in rec], dtype=np.int64),
        x=np.array([r[2] for r in rec]), P=np.array([r[3][:nm, :nm] for r in rec]),
        node_id=np.array([n.node for n in f.nodes], dtype=np.int64), node_t=np.array([n.t for n in f.nodes]),
        edges=edges, T_WN0=T_WN0, counts={**dict(f.counts), "sonar": f.sonar_counts.tolist(),
                                          "accel": f.accel_counts.tolist()}, n_vo=vo_i)


def run_recording(input_dir: str | Path, cfg: FrontendConfig, seed: int = 0, vo: str = "synthetic",
                  progress: bool = True, init: str = "accel", global_covariance: bool = True,
                  backend: bool = False, place_recognition: bool = False,
                  edit_messages=None) -> tuple[RunOutput, dict | None, VehicleConfig]:
    """Run over a recording directory (a rosbag2 bag + ``vehicle.toml``, ``truth.csv`` optional).
    Returns ``(output, truth or None, vehicle)``.

    ``vo="real"`` (the CLI's default; this function keeps ``"synthetic"`` as its default for the
    existing callers): the keyframe VO on the images (``cfg.vo`` and ``cfg.vo_delay_s`` when ``cfg``
    is a :class:`RunConfig`); ``backend=True`` also runs the back end (synchronous optimiser;
    ``place_recognition=True`` searches keyframes for loop closures), available as
    ``output.backend``. ``vo="synthetic"``: VO drawn from the truth with ``seed``.
    ``edit_messages(iterable) -> iterable``: applied to the recording's message stream before the
    run (tests inject bad frames with it).

    ``global_covariance`` turns on the filter's global consider states (when the configuration has
    the keyframe clones) so that the chained global position has a covariance; the estimate is
    the same either way.

    ``init="accel"``: the filter starts as it would in flight (level from the first accelerometer
    sample, at rest, zero biases). ``init="truth-sampled"`` (Monte Carlo consistency): the truth at
    the first sample perturbed by a draw from the filter's initial covariance, as the NEES test
    assumes."""
    from shared.bag import read_bag, read_truth, read_vehicle

    if vo not in ("real", "synthetic"):
        raise ValueError(f"--vo {vo}: expected 'real' or 'synthetic'")
    if init not in ("accel", "truth-sampled"):
        raise ValueError(f"init must be 'accel' or 'truth-sampled', got {init!r}")
    input_dir = Path(input_dir)
    if global_covariance and cfg.filter.keyframe_clone and not cfg.filter.global_covariance:
        cfg = msgspec.structs.replace(cfg, filter=msgspec.structs.replace(cfg.filter, global_covariance=True))
    vehicle = read_vehicle(input_dir)
    truth = read_truth(input_dir) if (input_dir / "truth.csv").exists() else None
    if truth is not None and truth["t"].size < 2:
        truth = None
    if truth is None and (vo == "synthetic" or init == "truth-sampled"):
        from shared.bag import BagError

        raise BagError(f"{input_dir / 'truth.csv'}: missing or empty; --vo synthetic and init='truth-sampled' "
                       "need the truth (use --vo real)")
    # Streamed (a full flight's images do not fit in memory twice): read up to the first IMU sample
    # to know the start time, then hand the rest on as it is read.
    stream = iter(read_bag(input_dir, vehicle, order="record"))
    if edit_messages is not None:
        stream = iter(edit_messages(stream))
    head = []
    for m in stream:
        head.append(m)
        if isinstance(m, ImuSample):
            break
    if not head or not isinstance(head[-1], ImuSample):
        from shared.bag import BagError

        raise BagError(f"{input_dir}: the recording has no IMU messages")
    all_msgs = itertools.chain(head, stream)
    t0 = head[-1].t
    T_WN0 = start_pose(truth, t0) if truth is not None else None
    bar = None
    cb = None
    if progress:
        from tqdm import tqdm

        t_end = truth["t"][-1] if truth is not None else None
        bar = tqdm(total=None if t_end is None else round(t_end - t0, 1), unit="s", desc="relnav run", leave=False)
        state = {"last": t0}

        def cb(t):
            if t - state["last"] >= 0.5:
                bar.update(round(t - state["last"], 1))
                state["last"] = t

    x0 = None
    if init == "truth-sampled":
        x0 = _sampled_initial_state(truth, t0, T_WN0, cfg, vehicle, np.random.default_rng([seed, 1]))
    try:
        if vo == "real":
            be = None
            if backend:
                from backend.incremental import SyncOptimizer
                from backend.service import BackEnd

                pr = None
                if place_recognition:
                    from backend.place_recognition import PlaceRecognizer

                    pr = PlaceRecognizer()
                be = BackEnd(optimizer=SyncOptimizer(), place_recognizer=pr)
            out = run_frontend(all_msgs, vehicle, cfg, getattr(cfg, "vo", None), T_WN0=T_WN0, backend=be,
                               vo_delay_s=getattr(cfg, "vo_delay_s", 0.1), progress=cb, x0=x0)
        else:
            msgs = []
            img_t = []
            for m in all_msgs:
                if isinstance(m, RgbdFrame):
                    img_t.append(m.t)  # the synthetic VO uses only the image times
                else:
                    msgs.append(m)
            img_t = np.asarray(img_t)
            rng = np.random.default_rng(seed)
            T_WB_img = interp_poses(truth["t"], truth["p_W"], truth["q_WB_xyzw"], img_t)
            svo = draw_vo(img_t, T_WB_img, vehicle.camera.T_BC, cfg.synthetic_vo, rng)
            vo_events = sorted(zip(svo.arrivals.tolist(), svo.results), key=lambda e: e[0])
            out = run_messages(msgs, vehicle, cfg, vo_events, T_WN0=T_WN0, progress=cb, x0=x0)
            out.vo_keyframe_T_WB = svo.keyframe_T_WB
            out.keyframe_t = svo.keyframe_t
    finally:
        if bar is not None:
            bar.close()
    out.config = cfg
    return out, truth, vehicle
