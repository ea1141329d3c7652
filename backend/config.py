"""Back-end configuration (``relnav backend --config FILE``, the ``[backend]`` section of ``relnav run``).

Loaded from TOML with :func:`shared.config.load` (unknown keys are errors naming the key); every
field has a default, so a file only needs what it changes. Units: seconds, probabilities in [0, 1).
"""

from __future__ import annotations

import math
from typing import Annotated

import msgspec

from shared.config import Pos, Section

__all__ = ["BackendConfig", "Limits"]

Prob01 = Annotated[float, msgspec.Meta(gt=0.0, lt=1.0)]
PosInt = Annotated[int, msgspec.Meta(ge=1)]


class Limits(Section, frozen=True):
    """The content bounds of :mod:`backend.validation` (``[limits]`` of ``relnav backend --config``,
    ``[backend.limits]`` of ``relnav run``): wide enough for any real flight; a message beyond one is
    refused with a ``Reject`` naming it."""

    min_eig: Pos = 1e-14  # m^2 / rad^2: smallest covariance eigenvalue, a sigma of 0.1 um / 0.1 urad
    max_eig: Pos = 1e4  # m^2 / rad^2: largest, 100 m / 100 rad
    max_cond: Pos = 1e12  # covariance condition number
    max_step_m: Pos = 100.0  # one edge's translation
    max_loop_m: Pos = 1e4  # one loop closure's translation
    max_yaw_rad: Pos = 2 * math.pi  # |yaw| of an edge or loop closure
    max_goal_m: Pos = 1e4  # a goal's distance from the map origin
    max_pixels: PosInt = 4096 * 4096  # a keyframe image
    max_keypoints: PosInt = 100_000  # a keyframe's keypoints
    hold_window: PosInt = 1000  # edges / keyframes this many nodes ahead of a flight's chain are held
    max_breaks: PosInt = 1000  # refused edges that restart a flight's chain, per flight

    def __post_init__(self) -> None:
        if self.max_eig <= self.min_eig:
            raise ValueError("limits.max_eig must exceed limits.min_eig")


class BackendConfig(Section):
    """Screening probabilities, the keyframe candidate search and the process's periods."""

    # Loop-closure screening (backend/loop_closure.py, backend/outliers.py)
    pcm_probability: Prob01 = 0.99  # PCM: a cycle is consistent below chi2.ppf(p, 4)
    gnc_probability: Prob01 = 0.99  # GNC (TLS): inlier threshold chi2.ppf(p, 6)
    # Candidates from the graph's own estimate, handed to place recognition with each keyframe
    candidate_probability: Prob01 = 0.99  # chi-square gate on the 3-DoF position difference
    candidate_min_gap: PosInt = 20  # nodes back along the chain, at least
    candidate_max: PosInt = 5  # at most this many, nearest first
    # The back-end process (backend/process.py)
    poll_s: Pos = 0.1  # inbox wait; goals re-sent after an asynchronous map update this often
    map_period_s: Pos = 0.5  # viewers get the map (backend/map) at most this often
    robust_period_s: Pos = 10.0  # GNC over the whole graph at most this often (and before saving)
    limits: Limits = msgspec.field(default_factory=Limits)  # what a message may contain (backend/validation.py)
