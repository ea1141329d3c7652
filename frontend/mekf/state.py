"""State layout of the relative MEKF (MODEL.md "State").

True state ``x`` (flat float64 vector):
``[p_NB (3, m, in N), q_NB (4, xyzw), v_B (3, m/s, in B), b_g (3, rad/s), b_a (2, m/s^2)]``
(15 numbers), followed with extrinsics by ``[q_BC (4, xyzw), p_BC (3, m, in B)]`` (22).

Error state ``dx`` (order binding, MODEL.md):
``[dp (3, in N), dth (3, body side: R_NB = R^_NB Exp(dth)), dv (3), db_g (3), db_a (2)]`` (14),
with extrinsics ``[dth_c (3): R_BC = R^_BC Exp(dth_c), dp_c (3)]`` (20).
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


def sizes(use_extrinsics: bool) -> tuple[int, int]:
    """(true-state length, error-state length)."""
    return (NX_EXT, NE_EXT) if use_extrinsics else (NX_BASE, NE_BASE)


def make_state(q_NB_xyzw=(0, 0, 0, 1), v_B=(0, 0, 0), b_g=(0, 0, 0), b_a=(0, 0), p_NB=(0, 0, 0),
               q_BC_xyzw=None, p_BC=None) -> np.ndarray:
    """Assemble a true-state vector (extrinsics appended when both are given)."""
    parts = [np.asarray(p_NB, float), quat_normalize(q_NB_xyzw), np.asarray(v_B, float),
             np.asarray(b_g, float), np.asarray(b_a, float)]
    if q_BC_xyzw is not None and p_BC is not None:
        parts += [quat_normalize(q_BC_xyzw), np.asarray(p_BC, float)]
    return np.concatenate(parts)


def inject(x: np.ndarray, dx: np.ndarray) -> np.ndarray:
    """``x (+) dx``: additive blocks add, rotations right-multiply (MODEL.md update, paper eq. 31).

    ``q <- normalise(q (x) Exp_q(dth))``; the same for ``q_BC`` when present.
    """
    x = np.array(x, dtype=float)
    dx = np.asarray(dx, dtype=float)
    x[XP] += dx[EP]
    x[XQ] = quat_normalize(quat_mul(x[XQ], quat_exp(dx[ETH])))
    x[XV] += dx[EV]
    x[XBG] += dx[EBG]
    x[XBA] += dx[EBA]
    if dx.size == NE_EXT:
        x[XQC] = quat_normalize(quat_mul(x[XQC], quat_exp(dx[ETHC])))
        x[XPC] += dx[EPC]
    return x
