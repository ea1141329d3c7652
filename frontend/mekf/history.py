"""Bounded history for delayed VO (paper III.D.5): ring buffers of IMU intervals, the state and
covariance after each interval, and the scalar measurements inside each interval.

Global interval index ``k`` (monotonic) lives in slot ``k % cap``. Interval ``k`` spans
``(t_{k-1}, t_k]``; its sonar samples are the contiguous global range
``son_first[k] .. son_first[k] + son_count[k] - 1`` of the sonar ring. A restore at an image time
``t_img`` takes the snapshot after interval ``k0 - 1`` where ``t_{k0-1} < t_img <= t_{k0}``.
"""

from __future__ import annotations

import numpy as np

__all__ = ["History"]


class History:
    def __init__(self, cap: int, nx: int, n: int):
        if cap < 4:
            raise ValueError("history capacity must be at least 4 intervals")
        self.cap = int(cap)
        self.imu_t = np.zeros(cap)
        self.imu_u = np.zeros((cap, 6))  # gyro (3), accel (3), B FRD
        self.snap_x = np.zeros((cap, nx))
        self.snap_P = np.zeros((cap, n, n))
        self.son_first = np.zeros(cap, dtype=np.int64)
        self.son_count = np.zeros(cap, dtype=np.int64)
        self.acc_status = np.zeros(cap, dtype=np.int64)
        self.son_cap = int(cap)
        self.son_t = np.zeros(cap)
        self.son_z = np.zeros(cap)
        self.son_status = np.zeros(cap, dtype=np.int64)
        # memoryviews of the per-sample fields: the filter stores every IMU sample through them
        # (an item store on a memoryview costs a fraction of a numpy scalar store)
        self.imu_t_mv = memoryview(self.imu_t)
        self.imu_u_mv = memoryview(self.imu_u.reshape(-1))  # row b at 6 b .. 6 b + 5
        self.son_first_mv = memoryview(self.son_first)
        self.son_count_mv = memoryview(self.son_count)
        self.acc_status_mv = memoryview(self.acc_status)
        self.son_t_mv = memoryview(self.son_t)
        self.k = -1  # index of the newest IMU sample / interval
        self.son_n = 0  # number of sonar samples ever stored
        self.vo_interval: dict[int, object] = {}  # interval index -> VO result applied in it

    def slot(self, k: int) -> int:
        return k % self.cap

    def oldest_restorable(self) -> int:
        """Smallest k0 such that the snapshot after k0 - 1 and all inputs of k0.. are still held."""
        return max(1, self.k - self.cap + 2)

    def interval_of(self, t: float) -> int | None:
        """k0 with t_{k0-1} < t <= t_{k0}, or None if t is outside the held history."""
        lo = self.oldest_restorable()
        if self.k < 1 or t > self.imu_t[self.slot(self.k)] or t <= self.imu_t[self.slot(lo - 1)]:
            return None
        # binary search over the held range
        a, b = lo, self.k
        while a < b:
            m = (a + b) // 2
            if self.imu_t[self.slot(m)] >= t:
                b = m
            else:
                a = m + 1
        return a

    def t_of(self, k: int) -> float:
        return float(self.imu_t[self.slot(k)])

    def forget_vo_before(self, k0: int) -> None:
        for k in [k for k in self.vo_interval if k < k0]:
            del self.vo_interval[k]
