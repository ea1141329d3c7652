"""What the relative MEKF produced over a run, recorded for reports and evaluation (``relnav run``).

A :class:`FilterRecorder` given to :class:`frontend.mekf.filter.RelativeMekf` receives, at every IMU
sample, the state as first processed in real time (a delayed VO result applied later through the
replay changes the history, not what was reported at the time), and every node the filter created.
:meth:`FilterRecorder.arrays` returns them as one :class:`FilterRecord` of named arrays.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["NodeInfo", "FilterRecord", "FilterRecorder"]


@dataclass(frozen=True)
class NodeInfo:
    """A node of the filter: id, image time of its keyframe (node 0: the filter start, s), and the
    roll / pitch (rad) of the body at that instant (the node frame's removed tilt)."""

    node: int
    t: float
    roll: float
    pitch: float


@dataclass(frozen=True)
class FilterRecord:
    """The filter's outputs, one row per IMU sample (T rows) and one per node (K)."""

    t: np.ndarray  # (T,) s
    node: np.ndarray  # (T,) the node each state is relative to
    x: np.ndarray  # (T, nx) true-state vectors (frontend.mekf.state layout)
    P: np.ndarray  # (T, n, n) error-state covariance (all n states, consider states included)
    nodes: tuple[NodeInfo, ...]  # (K,) in creation order

    @property
    def node_id(self) -> np.ndarray:
        return np.array([n.node for n in self.nodes], dtype=np.int64)

    @property
    def node_t(self) -> np.ndarray:
        return np.array([n.t for n in self.nodes], dtype=float)


class FilterRecorder:
    """Collects the rows of a :class:`FilterRecord` (the filter calls :meth:`state` and :meth:`node`)."""

    def __init__(self):
        self._t: list[float] = []
        self._node: list[int] = []
        self._x: list[np.ndarray] = []
        self._P: list[np.ndarray] = []
        self._nodes: list[NodeInfo] = []

    def __len__(self) -> int:
        return len(self._t)

    def state(self, t: float, node: int, x: np.ndarray, P: np.ndarray) -> None:
        """One output (copies are kept)."""
        self._t.append(float(t))
        self._node.append(int(node))
        self._x.append(np.array(x, dtype=float))
        self._P.append(np.array(P, dtype=float))

    def node(self, info: NodeInfo) -> None:
        self._nodes.append(info)

    def arrays(self) -> FilterRecord:
        n = self._P[0].shape[0] if self._P else 0
        nx = self._x[0].size if self._x else 0
        return FilterRecord(t=np.asarray(self._t, float), node=np.asarray(self._node, np.int64),
                            x=np.asarray(self._x, float).reshape(-1, nx),
                            P=np.asarray(self._P, float).reshape(-1, n, n), nodes=tuple(self._nodes))
