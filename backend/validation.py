"""What the back end accepts: the content checks every Edge, LoopClosure, Keyframe and Goal passes
before it is journaled, acknowledged or given to the optimiser.

``shared.messages`` checks the form of a message when it is decoded (lengths, finite numbers,
symmetric covariances). This module checks that its content is something the pose graph, iSAM2,
GNC and the map files can take, with bounds wide enough for any real flight (:class:`Limits`):

- covariances (4x4 over ``[x, y, z, yaw]``, units m^2 and rad^2, mixed): symmetric positive
  definite with every eigenvalue in ``[min_eig, max_eig]`` and a condition number of at most
  ``max_cond``. Legitimate edges reach 1e-12 (the filter's initial position sigma of 1e-6 m on
  an edge taken before any motion) and condition numbers of 4e8 (that edge's yaw variance 4e-4);
  a zero or indefinite covariance makes GTSAM's ``Gaussian.Covariance`` singular and iSAM2 stop
  with "Indeterminate linear system";
- an edge's cross-covariance with the previous edge: entries bounded by Cauchy-Schwarz
  (``|X_ij| <= sqrt(C_ii C_prev_jj)``) when the previous edge is known (the back end checks that);
- translations within ``max_step_m`` (one keyframe step; an indoor keyframe step is centimetres to
  a metre, and even minutes of IMU-only flight stay below 100 m) or ``max_loop_m`` (a loop closure
  across the map), yaw within ``+-max_yaw_rad``;
- node ids below :data:`MAX_NODE` (per flight: at 15 keyframes/s that is 18 hours);
- keyframes: positive focal lengths, a rigid ``T_BC``, roll and pitch within +-90 degrees, images
  and keypoints within ``max_pixels`` / ``max_keypoints``, finite keypoints;
- goals within ``max_goal_m`` of the map origin.

Whether a message fits the graph (node ids that follow a flight's chain, loop closures between known
nodes, re-sends identical to what is stored) is the back end's check (``backend/service.py``), which
turns every failure into a ``shared.messages.Reject`` with one of the :data:`CODES`.
"""

from __future__ import annotations

import math

import numpy as np

from backend.config import Limits  # the bounds, settable as [limits] of the back end's TOML
from shared.messages import Edge, Goal, Keyframe, LoopClosure

__all__ = ["Limits", "Invalid", "MAX_NODE", "NODE_STRIDE", "CODES", "check_covariance", "check_edge",
           "check_loop_closure", "check_keyframe", "check_goal", "check_cross_covariance", "check_content"]

#: Global node keys: flight (session) number k of a map owns the keys ``[k * NODE_STRIDE, (k+1) * NODE_STRIDE)``.
NODE_STRIDE = 1_000_000
#: The largest node id a flight may use (its keys stay inside its own block).
MAX_NODE = NODE_STRIDE - 1
#: Reason classes of a refusal (``Reject.code``).
CODES = ("covariance", "cross_covariance", "translation", "yaw", "node_id", "size", "camera", "conflict",
         "duplicate_keyframe", "unknown_node", "goal", "too_many")


class Invalid(ValueError):
    """A message the back end refuses: ``code`` (one of :data:`CODES`) and the reason as text."""

    def __init__(self, code: str, text: str):
        super().__init__(text)
        self.code = code


def check_covariance(C, name: str = "covariance", lim: Limits = Limits()) -> None:
    """Symmetric positive definite, eigenvalues in ``[min_eig, max_eig]``, condition <= ``max_cond``."""
    C = np.asarray(C, float)
    if not np.all(np.isfinite(C)):
        raise Invalid("covariance", f"{name} is not finite")
    if not np.allclose(C, C.T, rtol=1e-6, atol=1e-12 * max(1.0, float(np.abs(C).max()))):
        raise Invalid("covariance", f"{name} is not symmetric")
    ev = np.linalg.eigvalsh(0.5 * (C + C.T))
    if ev[0] < lim.min_eig:
        what = "indefinite" if ev[0] < 0 else "singular or nearly so"
        raise Invalid("covariance", f"{name} is {what}: smallest eigenvalue {ev[0]:.3g} < {lim.min_eig:g}")
    if ev[-1] > lim.max_eig:
        raise Invalid("covariance", f"{name} is implausibly large: eigenvalue {ev[-1]:.3g} > {lim.max_eig:g}")
    if ev[-1] / ev[0] > lim.max_cond:
        raise Invalid("covariance", f"{name} is ill-conditioned: condition number {ev[-1] / ev[0]:.3g} > "
                                    f"{lim.max_cond:g}")


def _check_pose(translation, yaw: float, max_m: float, lim: Limits) -> None:
    d = float(np.linalg.norm(translation))
    if d > max_m:
        raise Invalid("translation", f"translation of {d:.4g} m is beyond {max_m:g} m")
    if abs(yaw) > lim.max_yaw_rad:
        raise Invalid("yaw", f"yaw {yaw:.4g} rad is outside +-{lim.max_yaw_rad:.4g}")


def check_edge(e: Edge, lim: Limits = Limits()) -> None:
    """Content of an odometry edge (not whether it fits the graph)."""
    if e.to_node != e.from_node + 1:
        raise Invalid("node_id", f"an edge goes from a node to the next one (got {e.from_node} -> {e.to_node})")
    if e.to_node > MAX_NODE:
        raise Invalid("node_id", f"node ids of a flight stay below {MAX_NODE + 1} (got {e.to_node})")
    _check_pose(e.translation, e.yaw, lim.max_step_m, lim)
    check_covariance(e.matrix(), "covariance", lim)


def check_cross_covariance(e: Edge, prev: Edge) -> None:
    """``e.cross_covariance`` (``E[e e_prev^T]``) within Cauchy-Schwarz of the two covariances."""
    X = e.cross_matrix()
    if X is None:
        return
    bound = np.sqrt(np.outer(np.diag(e.matrix()), np.diag(prev.matrix())))
    if np.any(np.abs(X) > bound * (1 + 1e-9) + 1e-300):
        raise Invalid("cross_covariance", "cross-covariance with the previous edge exceeds what the two "
                                          "covariances allow (Cauchy-Schwarz)")


def check_loop_closure(lc: LoopClosure, lim: Limits = Limits()) -> None:
    _check_pose(lc.translation, lc.yaw, lim.max_loop_m, lim)
    check_covariance(lc.matrix(), "covariance", lim)


def check_keyframe(kf: Keyframe, lim: Limits = Limits()) -> None:
    if kf.node > MAX_NODE:
        raise Invalid("node_id", f"node ids of a flight stay below {MAX_NODE + 1} (got {kf.node})")
    if kf.width * kf.height > lim.max_pixels:
        raise Invalid("size", f"{kf.width}x{kf.height} images are larger than {lim.max_pixels} pixels")
    if len(kf.keypoints) // 3 > lim.max_keypoints:
        raise Invalid("size", f"{len(kf.keypoints) // 3} keypoints (at most {lim.max_keypoints})")
    if kf.keypoints and not np.all(np.isfinite(kf.keypoints)):
        raise Invalid("size", "keypoints are not finite")
    if not (0 < kf.fx < 1e5 and 0 < kf.fy < 1e5):
        raise Invalid("camera", f"focal lengths {kf.fx:g}, {kf.fy:g} px are not in (0, 1e5)")
    if not (-kf.width <= kf.cx <= 2 * kf.width and -kf.height <= kf.cy <= 2 * kf.height):
        raise Invalid("camera", f"principal point ({kf.cx:g}, {kf.cy:g}) is far outside the image")
    if abs(kf.roll) > math.pi / 2 or abs(kf.pitch) > math.pi / 2:
        raise Invalid("camera", f"roll / pitch ({kf.roll:.3g}, {kf.pitch:.3g}) rad beyond +-90 degrees")
    T = np.asarray(kf.T_BC, float).reshape(4, 4)
    R = T[:3, :3]
    if (not np.allclose(T[3], [0, 0, 0, 1], atol=1e-9) or not np.allclose(R.T @ R, np.eye(3), atol=1e-6)
            or np.linalg.det(R) < 0 or np.linalg.norm(T[:3, 3]) > 10.0):
        raise Invalid("camera", "T_BC is not a rigid transform of the camera mounting (within 10 m)")


def check_goal(g: Goal, lim: Limits = Limits()) -> None:
    if float(np.linalg.norm(g.position)) > lim.max_goal_m:
        raise Invalid("goal", f"position is beyond {lim.max_goal_m:g} m")
    if abs(g.yaw) > lim.max_yaw_rad:
        raise Invalid("yaw", f"yaw {g.yaw:.4g} rad is outside +-{lim.max_yaw_rad:.4g}")


def check_content(msg, lim: Limits = Limits()) -> None:
    """The check of ``msg``'s type (raises :class:`Invalid`)."""
    if isinstance(msg, Edge):
        check_edge(msg, lim)
    elif isinstance(msg, LoopClosure):
        check_loop_closure(msg, lim)
    elif isinstance(msg, Keyframe):
        check_keyframe(msg, lim)
    elif isinstance(msg, Goal):
        check_goal(msg, lim)
