"""State layout of the relative MEKF (shared/MODEL.md "State", Part II for relnav's additions).

True state ``x`` (flat float64 vector), in this order:
``[p_NB (3, m, in N), q_NB (4, xyzw), v_B (3, m/s, in B), b_g (3, rad/s), b_a (2, x/y, m/s^2)]``
(15 numbers), with extrinsics ``[q_BC (4, xyzw), p_BC (3, m, in B)]`` (22), then relnav's
optional states ``b_az`` (1, m/s^2: the z accelerometer bias, ``[filter] accel_bias_z``),
``t_d`` (1, s: the camera-IMU time offset, ``[filter] estimate_time_offset``) and ``b_K`` (6, the
current keyframe image's VO error, tangent ``[omega (rad), v (m)]`` on the camera side as the VO
residual, ``[filter] vo_keyframe_error``) followed by its flag (1: 0 until the first VO estimate
against the keyframe initialises the block, then 1; shared/MODEL.md "Keyframe-image VO error"),
and always last
``q_NBr`` (4, xyzw): the keyframe's roll and pitch used by the VO model (shared/MODEL.md
``R_NBr``), and ``d_node`` (1, m): the node origin's global down coordinate used by the sonar
model, so that snapshots and replays carry them.

Error state ``dx`` (order binding, shared/MODEL.md):
``[dp (3, in N), dth (3, body side: R_NB = R^_NB Exp(dth)), dv (3), db_g (3), db_a (2)]`` (14),
with extrinsics ``[dth_c (3): R_BC = R^_BC Exp(dth_c), dp_c (3)]`` (20): shared/MODEL.md's
blocks, which every output carries. Then relnav's (Part II), each optional:
``db_az`` (1), ``dt_d`` (1, s), ``db_K`` (6: ``b_K = b^_K + db_K``), the keyframe clones ``dth_r`` (3):
``R_NBr = R^_NBr Exp(dth_r)``
and ``dd`` (1): ``d_node = d^_node + dd``, and last the Schmidt consider states (never corrected):
the error of the last emitted edge ``[dx, dy, dz, dyaw]`` (4, ``[filter] edge_cross_covariance``)
and the current node's global pose error ``[dx, dy, dz, dyaw]`` in W (4,
``[filter] global_covariance``).

:class:`Layout` holds every offset; functions of the model take it beside ``x``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shared.geometry import quat_exp, quat_mul, quat_normalize

# fixed true-state slices (shared/MODEL.md's blocks)
XP, XQ, XV, XBG, XBA, XQC, XPC = (slice(0, 3), slice(3, 7), slice(7, 10), slice(10, 13),
                                   slice(13, 15), slice(15, 19), slice(19, 22))
# fixed error-state slices
EP, ETH, EV, EBG, EBA, ETHC, EPC = (slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12),
                                     slice(12, 14), slice(14, 17), slice(17, 20))
NX_BASE, NX_EXT = 15, 22
NE_BASE, NE_EXT = 14, 20

XQR, XD = slice(-5, -1), -1  # q_NBr and d_node: always the last five numbers


@dataclass(frozen=True)
class Layout:
    """Offsets of every block of the true state (``x*``) and the error state (``e*``); -1 for a
    block that is off. ``n``: error-state length; ``nx``: true-state length; ``n_model``: 14 or 20
    (shared/MODEL.md's blocks); ``n_consider``: the trailing Schmidt consider states (4 or 8)."""

    ext: bool = False
    baz: bool = True
    td: bool = False
    clone: bool = True
    edge_clone: bool = False
    glob: bool = False
    kf_error: bool = False

    @property
    def _x_opt(self) -> int:
        """True-state numbers between shared/MODEL.md's blocks and ``q_NBr``."""
        return int(self.baz) + int(self.td) + (7 if self.kf_error else 0)

    @property
    def n_model(self) -> int:
        return NE_EXT if self.ext else NE_BASE

    # true state
    @property
    def xbaz(self) -> int:
        return (NX_EXT if self.ext else NX_BASE) if self.baz else -1

    @property
    def xtd(self) -> int:
        return (NX_EXT if self.ext else NX_BASE) + int(self.baz) if self.td else -1

    @property
    def xkf(self) -> int:
        """Start of ``b_K`` (6) and its initialised flag (``x[xkf + 6]``, 0 or 1); -1 when off."""
        return (NX_EXT if self.ext else NX_BASE) + int(self.baz) + int(self.td) if self.kf_error else -1

    @property
    def nx(self) -> int:
        return (NX_EXT if self.ext else NX_BASE) + self._x_opt + 5

    # error state
    @property
    def ebaz(self) -> int:
        return self.n_model if self.baz else -1

    @property
    def etd(self) -> int:
        return self.n_model + int(self.baz) if self.td else -1

    @property
    def ekf(self) -> int:
        """Start of ``db_K`` (6, ``[omega, v]``); -1 when off."""
        return self.n_model + int(self.baz) + int(self.td) if self.kf_error else -1

    @property
    def eclone(self) -> int:
        """Start of ``[dth_r (3), dd (1)]``."""
        return self.n_model + int(self.baz) + int(self.td) + (6 if self.kf_error else 0) if self.clone else -1

    @property
    def n_core(self) -> int:
        """Error states before the consider states."""
        return self.n_model + int(self.baz) + int(self.td) + (6 if self.kf_error else 0) + (4 if self.clone else 0)

    @property
    def eedge(self) -> int:
        return self.n_core if self.edge_clone else -1

    @property
    def eglob(self) -> int:
        return self.n_core + (4 if self.edge_clone else 0) if self.glob else -1

    @property
    def n_consider(self) -> int:
        return 4 * (int(self.edge_clone) + int(self.glob))

    @property
    def n(self) -> int:
        return self.n_core + self.n_consider

    def accel_bias(self) -> list[int]:
        """Error-state indices of the accelerometer bias (x, y and, when estimated, z)."""
        return [12, 13] + ([self.ebaz] if self.baz else [])

    def complete_x(self, x0, t_d0: float = 0.0) -> np.ndarray:
        """A full true-state vector from ``x0`` in this layout (``nx`` numbers) or in the layout of
        :func:`make_state` (shared/MODEL.md's 15/22 numbers, optionally followed by ``q_NBr`` and
        ``d_node``): ``b_az`` = 0, ``t_d`` = ``t_d0`` and ``b_K`` = 0 (not initialised) are inserted,
        ``q_NBr``/``d_node``
        default to identity / 0 (set at the first sample)."""
        x0 = np.array(x0, dtype=float).ravel()
        nb = NX_EXT if self.ext else NX_BASE
        if x0.size == self.nx:
            return x0
        if x0.size not in (nb, nb + 5):
            raise ValueError(f"x0 has {x0.size} numbers, expected {nb}, {nb + 5} or {self.nx}")
        tail = x0[nb:] if x0.size == nb + 5 else np.array([0, 0, 0, 1.0, 0.0])
        mid = ([0.0] if self.baz else []) + ([float(t_d0)] if self.td else []) + ([0.0] * 7 if self.kf_error else [])
        return np.concatenate([x0[:nb], mid, tail])


def layout_of(cfg) -> Layout:
    """The :class:`Layout` of a :class:`frontend.config.FilterConfig`."""
    return Layout(ext=cfg.use_extrinsics, baz=cfg.accel_bias_z, td=cfg.estimate_time_offset,
                  clone=cfg.keyframe_clone, edge_clone=cfg.edge_cross_covariance, glob=cfg.global_covariance,
                  kf_error=cfg.vo_keyframe_error)


def has_ext(x) -> bool:
    """Legacy helper for :func:`make_state` vectors (15/22 numbers + q_NBr, d_node)."""
    return len(x) == NX_EXT + 5


def make_state(q_NB_xyzw=(0, 0, 0, 1), v_B=(0, 0, 0), b_g=(0, 0, 0), b_a=(0, 0), p_NB=(0, 0, 0),
               q_BC_xyzw=None, p_BC=None, q_NBr_xyzw=(0, 0, 0, 1), d_node=0.0) -> np.ndarray:
    """Assemble shared/MODEL.md's true-state vector (extrinsics when both are given) followed by
    q_NBr and d_node; :meth:`Layout.complete_x` inserts relnav's states (``b_az`` = 0: set
    ``x[L.xbaz]`` afterwards). ``b_a`` may have 3 numbers: only x and y are used here."""
    parts = [np.asarray(p_NB, float), quat_normalize(q_NB_xyzw), np.asarray(v_B, float),
             np.asarray(b_g, float), np.asarray(b_a, float)[:2]]
    if q_BC_xyzw is not None and p_BC is not None:
        parts += [quat_normalize(q_BC_xyzw), np.asarray(p_BC, float)]
    parts += [quat_normalize(q_NBr_xyzw), [float(d_node)]]
    return np.concatenate(parts)


def inject(x: np.ndarray, dx: np.ndarray, L: Layout) -> np.ndarray:
    """``x (+) dx``: additive blocks add, rotations right-multiply (shared/MODEL.md update, paper
    eq. 31): ``q <- normalise(q (x) Exp_q(dth))``, the same for ``q_BC`` and ``q_NBr``. The consider
    states have no true-state counterpart (their gain rows are zero)."""
    x = np.array(x, dtype=float)
    dx = np.asarray(dx, dtype=float)
    x[XP] += dx[EP]
    x[XQ] = quat_normalize(quat_mul(x[XQ], quat_exp(dx[ETH])))
    x[XV] += dx[EV]
    x[XBG] += dx[EBG]
    x[XBA] += dx[EBA]
    if L.ext:
        x[XQC] = quat_normalize(quat_mul(x[XQC], quat_exp(dx[ETHC])))
        x[XPC] += dx[EPC]
    if L.baz:
        x[L.xbaz] += dx[L.ebaz]
    if L.td:
        x[L.xtd] += dx[L.etd]
    if L.kf_error:  # the keyframe image's VO error (additive; its flag is not an estimate)
        x[L.xkf:L.xkf + 6] += dx[L.ekf:L.ekf + 6]
    if L.clone:  # keyframe clones: attitude, then node down
        c = L.eclone
        x[XQR] = quat_normalize(quat_mul(x[XQR], quat_exp(dx[c:c + 3])))
        x[XD] += dx[c + 3]
    return x
