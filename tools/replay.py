"""The whole system offline over a recording (``relnav run``): sensor messages and VO results in
arrival order through the front end, every Edge and Keyframe on to a back end in the same process,
the edges chained into a global trajectory, and one :class:`RunOutput` for the outputs.

- ``vo="real"`` (default): the images go through the keyframe VO inside
  :class:`frontend.frontend.FrontEnd` (inline, ``threaded=False``: deterministic, each VO result
  released ``vo_delay_s`` after its image); with ``backend=True`` every Edge and Keyframe goes on
  to a :class:`backend.service.BackEnd` (synchronous iSAM2, place recognition optional). Truth is
  optional (no truth.csv: node 0 at the W origin, yaw 0, the down of node 0 from the first sonar
  range).
- ``vo="synthetic"``: the VO is :mod:`tools.synthetic.vo` drawn from the truth beside the bag (the
  images' time stamps are used, their pixels are not); needs truth.csv.

No file I/O here except reading the recording; :mod:`tools.outputs` writes the files.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import msgspec
import numpy as np

from backend.config import BackendConfig
from shared.config import VehicleConfig
from shared.geometry import quat_slerp, quat_to_rot, quat_to_rot_batch, se3
from shared.messages import Edge, ImuSample, Keyframe, RgbdFrame, SonarSample
from frontend.config import FrontendConfig
from frontend.mekf.filter import RelativeMekf
from frontend.mekf.global_chain import GlobalChain
from frontend.mekf.recorder import FilterRecord, FilterRecorder
from frontend.mekf.state import XP, XQ
from tools.synthetic.vo import SyntheticVoConfig, draw_vo, node_frames

if TYPE_CHECKING:
    from backend.service import BackEnd

__all__ = ["RunConfig", "RunOutput", "collect_output", "interp_poses", "start_pose", "run_recording",
           "replay_filter", "replay_frontend", "vo_statistics", "node_poses", "select_vo_config"]


class RunConfig(FrontendConfig):
    """The ``--config FILE`` of ``relnav run``: the front end's tree (``[filter]``, ``[vo]``,
    ``vo_delay_s``) plus ``[synthetic_vo]`` (``--vo synthetic``) and ``[backend]``
    (:class:`backend.config.BackendConfig`). Saved as ``config.toml`` with every run."""

    synthetic_vo: SyntheticVoConfig = msgspec.field(default_factory=SyntheticVoConfig)
    backend: BackendConfig = msgspec.field(default_factory=BackendConfig)

    def frontend(self) -> FrontendConfig:
        """The front end's part of the tree."""
        return FrontendConfig(filter=self.filter, vo=self.vo, vo_delay_s=self.vo_delay_s)


@dataclass
class RunOutput:
    """Everything a run produced, for the output files and the evaluation (:mod:`tools.evaluate`).

    Per filter output (T rows, every IMU sample): ``t`` (s), ``node`` (the node each state is in),
    ``x`` (true-state vectors, :mod:`frontend.mekf.state` layout), ``P`` (shared/MODEL.md's error-state
    covariance, 14x14 or 20x20), ``P_global_pos`` (3x3 covariance of the chained global position
    from the filter's consider states, None without them). Per node (K): ``node_id``, ``node_t``
    (image time of its keyframe; node 0: the filter start)."""

    t: np.ndarray
    node: np.ndarray
    x: np.ndarray
    P: np.ndarray
    node_id: np.ndarray
    node_t: np.ndarray
    edges: list[Edge]
    T_WN0: np.ndarray  # node 0's global pose (4x4) used for the chain
    config: FrontendConfig
    vo: Literal["real", "synthetic"]
    n_vo: int  # VO results made (real) or drawn (synthetic)
    counts: dict = field(default_factory=dict)
    P_global_pos: np.ndarray | None = None
    #: (T, m, m) covariance over relnav's extra calibration/bias states beside the accelerometer
    #: bias x, y: indices ``P_relnav_idx`` of the full error state (b_a x, b_a y, b_az, t_d, as present)
    P_relnav: np.ndarray | None = None
    P_relnav_idx: tuple = ()
    vo_stats: dict | None = None  # real VO: see vo_statistics
    backend: "BackEnd | None" = None  # the back end that received every Edge and Keyframe

    def global_poses(self) -> tuple[np.ndarray, np.ndarray, GlobalChain]:
        """Chained global body poses ``T_WN(node) T_NB`` (T, 4, 4) and 3x3 position covariances."""
        chain = GlobalChain(T_WN0=self.T_WN0)
        for e in self.edges:
            chain.add_edge(e)
        T = np.empty((self.t.size, 4, 4))
        C = np.empty((self.t.size, 3, 3))
        for i, (j, x, P) in enumerate(zip(self.node, self.x, self.P)):
            T[i] = chain.vehicle_pose(int(j), se3(quat_to_rot(x[XQ]), x[XP]))
            C[i] = chain.position_cov(int(j), x[XP], P[0:3, 0:3])
        if self.P_global_pos is not None:
            C = self.P_global_pos
        return T, C, chain


def _global_position_covs(f: RelativeMekf, rec: FilterRecord, edges: list[Edge], yaw0: float) -> np.ndarray | None:
    """(T, 3, 3) covariances of the chained global position from the filter's consider states
    (None without them, or when the record holds only shared/MODEL.md's block); ``yaw0``: node 0's global yaw."""
    if not f.L.glob or rec.P.shape[1] != f.n:  # (the edge-clone consider states alone hold no global pose)
        return None
    yaw = {0: yaw0}
    for e in edges:
        yaw[e.to_node] = yaw[e.from_node] + e.yaw
    return np.array([f.global_position_cov(P, yaw[int(j)], x[XP]) for j, x, P in zip(rec.node, rec.x, rec.P)])


def collect_output(rec: FilterRecord, f: RelativeMekf, edges: list[Edge], T_WN0: np.ndarray | None, counts: dict,
                   config: FrontendConfig, vo: Literal["real", "synthetic"], n_vo: int, **extra) -> RunOutput:
    """The one place a :class:`RunOutput` is assembled: the record cut to shared/MODEL.md's covariance
    block, the global-position covariances from the consider states, and node 0's pose (default:
    the W origin, yaw 0, at node 0's down coordinate as the filter knew it)."""
    if rec.t.size == 0:
        raise ValueError("the recording has no usable IMU sample (the filter never started)")
    if T_WN0 is None:
        in0 = np.flatnonzero(rec.node == 0)
        T_WN0 = se3(np.eye(3), [0.0, 0.0, float(rec.x[in0[-1], -1]) if in0.size else 0.0])
    nm = f.n_model
    yaw0 = float(np.arctan2(T_WN0[1, 0], T_WN0[0, 0]))
    idx = [12, 13] + [i for i in (f.L.ebaz, f.L.etd) if i >= 0]
    if rec.P.shape[1] == f.n and len(idx) > 2:
        extra.setdefault("P_relnav", np.ascontiguousarray(rec.P[:, idx][:, :, idx]))
        extra.setdefault("P_relnav_idx", tuple(idx))
    return RunOutput(t=rec.t, node=rec.node, x=rec.x, P=np.ascontiguousarray(rec.P[:, :nm, :nm]),
                     node_id=rec.node_id, node_t=rec.node_t, edges=list(edges), T_WN0=np.asarray(T_WN0, float),
                     config=config, vo=vo, n_vo=int(n_vo), counts=counts,
                     P_global_pos=_global_position_covs(f, rec, edges, yaw0), **extra)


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
    from frontend.mekf.state import EBA, EBG, ETH, EV, NE_BASE, make_state

    f0 = RelativeMekf(cfg.filter, vehicle)
    P0 = f0.P[:NE_BASE, :NE_BASE]
    e = np.linalg.cholesky(P0) @ rng.normal(size=NE_BASE)
    T0 = interp_poses(truth["t"], truth["p_W"], truth["q_WB_xyzw"], [t0])[0]
    R_rel = T_WN0[:3, :3].T @ T0[:3, :3]
    i = int(np.clip(np.searchsorted(truth["t"], t0), 0, truth["t"].size - 1))
    ext = {}
    if cfg.filter.use_extrinsics:
        ext = dict(q_BC_xyzw=vehicle.camera.q_BC_xyzw, p_BC=vehicle.camera.p_BC)
    x = f0.L.complete_x(make_state(q_NB_xyzw=quat_from_rot(R_rel @ so3_exp(-e[ETH])), v_B=truth["v_B"][i] - e[EV],
                                   b_g=truth["b_g"][i] - e[EBG], b_a=truth["b_a"][i][:2] - e[EBA], **ext))
    L = f0.L  # relnav's states: the truth perturbed by their own initial deviations
    if L.baz:
        x[L.xbaz] = truth["b_a"][i][2] - np.sqrt(f0.P[L.ebaz, L.ebaz]) * rng.normal()
    if L.td:
        x[L.xtd] = truth.get("t_d", 0.0) - np.sqrt(f0.P[L.etd, L.etd]) * rng.normal()
    return x


def start_pose(truth: dict, t0: float) -> np.ndarray:
    """Node 0 in W (4x4): the true body pose at ``t0`` with roll and pitch removed (the known start)."""
    T0 = interp_poses(truth["t"], truth["p_W"], truth["q_WB_xyzw"], [t0])[0]
    return node_frames(T0, np.zeros((0, 4, 4)))[0]


def vo_statistics(counts: dict, n_frames: int, n_nodes: int) -> dict:
    """What the keyframe VO did, from :meth:`FrontEnd.all_counts`: images given, estimates made,
    estimates the filter applied (``accepted``) or gated out, keyframes declared, nodes created,
    and every failure reason with its count (``frontend.vo.quality.REASONS`` and the front end's
    own, e.g. ``vo_bad_frame``)."""
    from frontend.vo.quality import REASONS

    failures = {r: int(counts[f"vo.{r}"]) for r in REASONS if counts.get(f"vo.{r}", 0)}
    for k in ("vo_bad_frame", "frame_time_bad", "vo_exception", "vo_busy_dropped", "vo_keyframe_unknown",
              "vo_keyframe_rejected"):
        if counts.get(k, 0):
            failures[k] = int(counts[k])
    return {"frames": int(n_frames), "estimates": int(counts.get("vo.ok", 0)),
            "accepted": int(counts.get("filter.vo_accepted", 0)), "gated": int(counts.get("filter.vo_gated", 0)),
            "too_old": int(counts.get("filter.vo_too_old", 0)), "keyframes": int(counts.get("vo.keyframe", 0)),
            "nodes": int(n_nodes), "failures": failures}


def replay_frontend(messages, vehicle: VehicleConfig, cfg: FrontendConfig, *, T_WN0: np.ndarray | None = None,
                    backend=None, progress=None, x0=None, keyframe_images: bool | None = None) -> RunOutput:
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
    recorder = FilterRecorder()
    fe = FrontEnd(vehicle, cfg, threaded=False, keyframe_images=keyframe_images, T_WN0=T_WN0, x0=x0,
                  recorder=recorder)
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
            progress(fe.mekf.t)  # the filter's clock (an outlier stamp is not progress)
    take(fe.finish())
    counts = fe.all_counts()
    return collect_output(recorder.arrays(), fe.mekf, edges, T_WN0, counts, cfg, "real",
                          int(counts.get("vo.ok", 0)), vo_stats=vo_statistics(counts, n_frames, len(edges)),
                          backend=backend)


def part_frames(pg, T_WN0: np.ndarray, edges=()) -> dict[int, np.ndarray]:
    """``{node: T_W_part (4, 4)}``: where the frame of each node's part of the batch map lies in W.

    The back end puts the first node of every part at the identity (``backend.parts``); node 0's part
    lies at ``T_WN0``. A later part (the chain cut by an edge the back end refused) is placed by the
    front end's own chain of ``edges`` (every edge it emitted, refused or not) from node 0 to the
    part's first node: the dead-reckoned pose of that node, the best the run knows. A part the
    chain does not reach (no edges given) is placed at ``T_WN0``."""
    from backend.store import graph_parts
    from shared.geometry import rot_z, se3

    T_WN0 = np.asarray(T_WN0, float)
    chain = {0: T_WN0}
    for e in sorted(edges, key=lambda e: e.to_node):
        if e.from_node in chain and e.to_node not in chain:
            chain[e.to_node] = chain[e.from_node] @ se3(rot_z(e.yaw), np.asarray(e.translation, float))
    frames: dict[int, np.ndarray] = {}
    for part in graph_parts(pg):
        T = T_WN0 if 0 in part else chain.get(part[0], T_WN0)
        for n in part:
            frames[int(n)] = T
    return frames


def node_poses(pg, T_WN0: np.ndarray, edges=()) -> tuple[np.ndarray, np.ndarray]:
    """``(nodes (K,), T_WN (K, 4, 4))``: the graph's node poses in W, each part placed by
    :func:`part_frames` (one part: node 0's pose ``T_WN0``)."""
    nodes = np.array(pg.nodes(), dtype=np.int64)
    frames = part_frames(pg, T_WN0, edges)
    return nodes, np.array([frames[int(n)] @ pg.T_WN(int(n)) for n in nodes]).reshape(-1, 4, 4)


def replay_filter(messages, vehicle: VehicleConfig, cfg: FrontendConfig, vo_events, T_WN0=None,
                  progress=None, x0=None) -> RunOutput:
    """The filter alone over time-ordered sensor ``messages`` merged with ``vo_events``
    (``(arrival_time, VoMeasurement)``, sorted: a VO running elsewhere, e.g. drawn from the truth).
    ``progress(t)`` is called with the IMU time. ``x0``: initial state (default: level from the
    first accelerometer sample, at rest, zero biases)."""
    recorder = FilterRecorder()
    yaw0 = 0.0 if T_WN0 is None else float(np.arctan2(T_WN0[1, 0], T_WN0[0, 0]))
    f = RelativeMekf(cfg.filter, vehicle, x0=x0, yaw_WN0=yaw0, recorder=recorder)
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
                progress(f.t)
        elif isinstance(msg, SonarSample):
            f.on_sonar(msg)
    f.flush()
    edges += f.pop_edges()
    counts = {**dict(f.counts), "sonar": f.sonar_counts.tolist(), "accel": f.accel_counts.tolist()}
    return collect_output(recorder.arrays(), f, edges, T_WN0, counts, cfg, "synthetic", vo_i)


def run_recording(input_dir: str | Path, cfg: FrontendConfig, seed: int = 0, vo: str = "synthetic",
                  progress: bool = True, init: str = "accel", global_covariance: bool = True,
                  backend: bool = False, place_recognition: bool = False,
                  edit_messages=None, vo_profile: str = "auto",
                  filter_keys=()) -> tuple[RunOutput, dict | None, VehicleConfig]:
    """Run over a recording directory (a rosbag2 bag + ``vehicle.toml``, ``truth.csv`` optional).
    Returns ``(output, truth or None, vehicle)``.

    ``cfg``: a :class:`RunConfig` (a plain :class:`frontend.config.FrontendConfig` takes the
    defaults of the other sections). ``vo="real"`` (the CLI's default; this function keeps
    ``"synthetic"`` as its default for the existing callers): the keyframe VO on the images;
    ``backend=True`` also runs the back end (synchronous optimiser, ``cfg.backend``;
    ``place_recognition=True`` searches keyframes for loop closures), available as
    ``output.backend``. ``vo="synthetic"``: VO drawn from the truth with ``seed`` (``cfg.synthetic_vo``);
    with ``backend=True`` the back end takes the filter's edges (no keyframes).
    ``edit_messages(iterable) -> iterable``: applied to the recording's message stream before the
    run (tests inject bad frames with it).

    ``vo_profile`` (``vo="real"``): ``"auto"`` (default) gives a ``cfg`` whose ``[vo]`` is the
    defaults the VO settings that fit the recording's camera (:func:`select_vo_config`);
    ``"given"`` keeps ``cfg.vo`` as it is (``relnav run --config`` with a ``[vo]`` section). The
    choice and its reason are in ``output.vo_stats["vo_config"]`` and the run's ``report.md``.
    The profile's ``[filter]`` settings (:func:`frontend.vo_config.filter_settings_for_camera`)
    come with it, except the keys named in ``filter_keys`` (those ``--config``'s ``[filter]`` sets).

    ``global_covariance`` turns on the filter's global consider states (when the configuration has
    the keyframe clones) so that the chained global position has a covariance; the estimate is
    the same either way.

    ``init="accel"``: the filter starts as it would in flight (level from the first accelerometer
    sample, at rest, zero biases). ``init="truth-sampled"`` (Monte Carlo consistency): the truth at
    the first sample perturbed by a draw from the filter's initial covariance, as the NEES test
    assumes.

    A recording without IMU (:func:`tools.vo_only.is_vo_only_input`) is a VO-only run instead:
    returns ``(tools.vo_only.VoOnlyOutput, None, None)`` (its truth is ``output.truth``; ``cfg``
    a :class:`tools.vo_only.VoOnlyConfig`, anything else takes its defaults)."""
    from shared.bag import read_bag, read_truth, read_vehicle

    from tools.vo_only import is_vo_only_input

    if is_vo_only_input(input_dir):  # no IMU (a TUM folder, a bag without /imu): tools/vo_only.py
        from tools.vo_only import VoOnlyConfig, run_vo_only

        out = run_vo_only(input_dir, cfg if isinstance(cfg, VoOnlyConfig) else None, progress=progress)
        return out, None, None
    if vo not in ("real", "synthetic"):
        raise ValueError(f"--vo {vo}: expected 'real' or 'synthetic'")
    if init not in ("accel", "truth-sampled"):
        raise ValueError(f"init must be 'accel' or 'truth-sampled', got {init!r}")
    input_dir = Path(input_dir)
    if not isinstance(cfg, RunConfig):
        cfg = RunConfig(filter=cfg.filter, vo=cfg.vo, vo_delay_s=cfg.vo_delay_s)
    if global_covariance and cfg.filter.keyframe_clone and not cfg.filter.global_covariance:
        cfg = msgspec.structs.replace(cfg, filter=msgspec.structs.replace(cfg.filter, global_covariance=True))
    vehicle = read_vehicle(input_dir)
    vo_choice = None
    if vo == "real":
        cfg, vo_choice = select_vo_config(cfg, vehicle, vo_profile, filter_keys)
    truth = read_truth(input_dir) if (input_dir / "truth.csv").exists() else None
    if truth is not None and truth["t"].size < 2:
        truth = None
    if truth is not None:  # a simulated flight with [realism]: the true camera calibration
        from tools.synthetic.vo import read_calibration_truth

        cal = read_calibration_truth(input_dir) or {"T_BC": vehicle.camera.T_BC, "t_d": 0.0, "time_offset_s": 0.0}
        truth.update(T_BC=cal["T_BC"], t_d=cal["t_d"], time_offset_s=cal["time_offset_s"])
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
                be = BackEnd(optimizer=SyncOptimizer(), cfg=cfg.backend, place_recognizer=pr)
            out = replay_frontend(all_msgs, vehicle, cfg.frontend(), T_WN0=T_WN0, backend=be, progress=cb, x0=x0)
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
            # drawn with the realism's calibration errors: the poses at the true exposure times, the
            # true mounting (the filter has the stamps and vehicle.toml's mounting)
            t_exp = img_t - truth.get("time_offset_s", 0.0)
            T_WB_img = interp_poses(truth["t"], truth["p_W"], truth["q_WB_xyzw"], t_exp)
            svo = draw_vo(img_t, T_WB_img, truth.get("T_BC", vehicle.camera.T_BC), cfg.synthetic_vo, rng)
            vo_events = sorted(zip(svo.arrivals.tolist(), svo.results), key=lambda e: e[0])
            out = replay_filter(msgs, vehicle, cfg.frontend(), vo_events, T_WN0=T_WN0, progress=cb, x0=x0)
            if backend:  # the back end on the filter's edges (no keyframe images: no place recognition)
                from backend.incremental import SyncOptimizer
                from backend.service import BackEnd

                out.backend = BackEnd(optimizer=SyncOptimizer(), cfg=cfg.backend)
                for e in out.edges:
                    out.backend.handle(e)
    finally:
        if bar is not None:
            bar.close()
    out.config = cfg
    if vo_choice is not None and out.vo_stats is not None:
        out.vo_stats["vo_config"] = vo_choice
    return out, truth, vehicle


def select_vo_config(cfg: RunConfig, vehicle: VehicleConfig, vo_profile: str = "auto",
                     filter_keys=()) -> tuple[RunConfig, str]:
    """``(cfg, what)``: the run's configuration with the VO settings for this recording, and one
    line saying which and why.

    ``vo_profile="given"``, or a ``cfg.vo`` that differs from the defaults (a caller's own
    settings): ``cfg`` unchanged. ``"auto"`` with the default ``[vo]``: the profile of
    :func:`frontend.vo_config.profile_for_camera` for the recording's declared camera
    (``vehicle.toml`` ``[camera] profile``; ``"kinect"`` for a flight simulated with the Kinect
    camera gets :func:`frontend.vo_config.sim_kinect_profile`), with the ``[filter]`` settings
    that belong to it (:func:`frontend.vo_config.filter_settings_for_camera`: the keyframe-image VO
    error fitted with the simulated-Kinect covariance) except the keys in ``filter_keys``."""
    from frontend.vo_config import VoConfig, filter_settings_for_camera, profile_for_camera

    if vo_profile not in ("auto", "given"):
        raise ValueError(f"vo_profile must be 'auto' or 'given', got {vo_profile!r}")
    if vo_profile == "given":
        return cfg, "given: the [vo] of --config (an explicit [vo] always wins over the camera's profile)"
    if cfg.vo != VoConfig():
        return cfg, "given: the caller's own [vo] settings"
    vo_cfg, name, why = profile_for_camera(vehicle.camera)
    fs = {k: v for k, v in filter_settings_for_camera(vehicle.camera).items() if k not in set(filter_keys)}
    if fs:
        cfg = msgspec.structs.replace(cfg, filter=msgspec.structs.replace(cfg.filter, **fs))
        why += "; [filter] " + ", ".join(f"{k} = {str(v).lower() if isinstance(v, bool) else v}" for k, v in fs.items())
    return msgspec.structs.replace(cfg, vo=vo_cfg), f"{name}: {why}"
