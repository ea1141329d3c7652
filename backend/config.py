"""Back-end configuration (``relnav backend --config FILE``, the ``[backend]`` section of ``relnav run``).

Loaded from TOML with :func:`shared.config.load` (unknown keys are errors naming the key); every
field has a default, so a file only needs what it changes. Units: seconds, probabilities in [0, 1).
"""

from __future__ import annotations

from typing import Annotated

import msgspec

from shared.config import Pos

__all__ = ["BackendConfig"]

Prob01 = Annotated[float, msgspec.Meta(gt=0.0, lt=1.0)]
PosInt = Annotated[int, msgspec.Meta(ge=1)]


class BackendConfig(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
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
