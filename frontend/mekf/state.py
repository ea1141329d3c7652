"""State layout of the relative MEKF (shared/MODEL.md "State").

True state ``x`` (flat float64 vector):
``[p_NB (3, m, in N), q_NB (4, xyzw), v_B (3, m/s, in B), b_g (3, rad/s), b_a (2, m/s^2)]``
(15 numbers), followed with extrinsics by ``[q_BC (4, xyzw), p_BC (3, m, in B)]`` (22), and always
last by ``q_NBr`` (4, xyzw): the keyframe's roll and pitch used by the VO model (shared/MODEL.md
``R_NBr``), and ``d_node`` (1, m): the node origin's global down coordinate used by the sonar
model, so that snapshots and replays carry them (20 or 27 numbers).

Error state ``dx`` (order binding, shared/MODEL.md):
``[dp (3, in N), dth (3, body side: R_NB = R^_NB Exp(dth)), dv (3), db_g (3), db_a (2)]`` (14),
with extrinsics ``[dth_c (3): R_BC = R^_BC Exp(dth_c), dp_c (3)]`` (20). Optionally (config
``keyframe_clone``) the keyframe attitude error ``dth_r`` (3): ``R_NBr = R^_NBr Exp(dth_r)`` is
appended, and the node-down error ``dd`` (1): ``d_node = d^_node + dd`` (18 or 24). shared/MODEL.md treats
R_NBr and d_node as exact; it is in fact the filter's roll/pitch estimate
at the keyframe (and d_node the estimated height of the keyframe), whose errors are correlated
with the state; ignoring that makes the VO update overconfident in roll and pitch and the sonar
update overconfident in height (see tests/test_mekf_filter.py). The clones are copies of the
attitude and height errors taken at the reset (stochastic cloning); outputs carry only shared/MODEL.md's blocks.
"""

from __future__ import annotations

import numpy as np

from shared.geometry import quat_exp, quat_mul, quat_normalize

# true-state slices
XP, XQ, XV, XBG, XBA, XQC, XPC = (slice(0, 3), slice(3, 7), slice(7, 10), slice(10, 13),
                                   slice(13, 15), slice(15, 19), slice(19, 22))
# error-state slices
EP, ETH, EV, EBG, EBA, ETHC, EPC = (slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12),
                                     slice(12, 14), slice(14, 17), slice(17, 20))
NX_BASE, NX_EXT = 15, 22
NE_BASE, NE_EXT = 14, 20


def sizes(use_extrinsics: bool, keyframe_clone: bool = False, global_covariance: bool = False) -> tuple[int, int]:
    """(true-state length incl. q_NBr and d_node, error-state length incl. the optional clones and
    the 4 global consider states ``[dx, dy, dz, dyaw]`` of the current node in W, which come last)."""
    nx = (NX_EXT if use_extrinsics else NX_BASE) + 5
    n = (NE_EXT if use_extrinsics else NE_BASE) + (4 if keyframe_clone else 0) + (4 if global_covariance else 0)
    return nx, n


XQR, XD = slice(-5, -1), -1  # q_NBr and d_node: always the last five numbers


def has_ext(x) -> bool:
    return len(x) == NX_EXT + 5


def model_dim(x) -> int:
    """Length of shared/MODEL.md's error state (14 or 20) for a true-state vector ``x``."""
    return NE_EXT if has_ext(x) else NE_BASE


def make_state(q_NB_xyzw=(0, 0, 0, 1), v_B=(0, 0, 0), b_g=(0, 0, 0), b_a=(0, 0), p_NB=(0, 0, 0),
               q_BC_xyzw=None, p_BC=None, q_NBr_xyzw=(0, 0, 0, 1), d_node=0.0) -> np.ndarray:
    """Assemble a true-state vector (extrinsics when both are given; q_NBr and d_node last)."""
    parts = [np.asarray(p_NB, float), quat_normalize(q_NB_xyzw), np.asarray(v_B, float),
             np.asarray(b_g, float), np.asarray(b_a, float)]
    if q_BC_xyzw is not None and p_BC is not None:
        parts += [quat_normalize(q_BC_xyzw), np.asarray(p_BC, float)]
    parts += [quat_normalize(q_NBr_xyzw), [float(d_node)]]
    return np.concatenate(parts)


def inject(x: np.ndarray, dx: np.ndarray) -> np.ndarray:
    """``x (+) dx``: additive blocks add, rotations right-multiply (shared/MODEL.md update, paper eq. 31).

    ``q <- normalise(q (x) Exp_q(dth))``; the same for ``q_BC`` when present.
    """
    x = np.array(x, dtype=float)
    dx = np.asarray(dx, dtype=float)
    x[XP] += dx[EP]
    x[XQ] = quat_normalize(quat_mul(x[XQ], quat_exp(dx[ETH])))
    x[XV] += dx[EV]
    x[XBG] += dx[EBG]
    x[XBA] += dx[EBA]
    nm = model_dim(x)
    if nm == NE_EXT:
        x[XQC] = quat_normalize(quat_mul(x[XQC], quat_exp(dx[ETHC])))
        x[XPC] += dx[EPC]
    if dx.size > nm:  # keyframe clones: attitude, then node down
        x[XQR] = quat_normalize(quat_mul(x[XQR], quat_exp(dx[nm:nm + 3])))
        x[XD] += dx[nm + 3]
    return x
