"""Readers and writers for the plain-text data sets relnav meets: TUM trajectories and EuRoC IMU CSV.

Every reader names the file and line of the first bad row, and never returns a partial array.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["read_tum", "write_tum", "read_euroc_imu"]


def _read_rows(path: Path, sep: str | None, n_fields: int, what: str, convert) -> list:
    """Non-comment lines of a text table, each split and converted; errors name file and line.
    ``what`` says what a row must be (e.g. "a TUM line has 8 numbers")."""
    rows = []
    with path.open() as f:
        for i, line in enumerate(f, 1):
            s = line.strip()
            if not s or s.startswith("#"):
                continue
            parts = s.split(sep)
            if len(parts) != n_fields:
                raise ValueError(f"{path}:{i}: {what}, found {len(parts)}")
            try:
                rows.append(convert(parts))
            except ValueError:
                raise ValueError(f"{path}:{i}: not a number in {s!r}") from None
    return rows


def read_tum(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """TUM trajectory ``t x y z qx qy qz qw`` -> (t (K,), p (K,3), q_xyzw (K,4))."""
    path = Path(path)
    rows = _read_rows(path, None, 8, "a TUM line has 8 numbers", lambda parts: [float(x) for x in parts])
    a = np.array(rows, float).reshape(-1, 8)
    return a[:, 0], a[:, 1:4], a[:, 4:8]


def write_tum(path: str | Path, t, p, q_xyzw, header: str | None = None) -> Path:
    """Write a TUM file (atomically: a temp file renamed into place)."""
    path = Path(path)
    a = np.column_stack([np.asarray(t, float), np.asarray(p, float).reshape(-1, 3),
                         np.asarray(q_xyzw, float).reshape(-1, 4)])
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("w") as f:
        if header:
            for line in header.splitlines():
                f.write(f"# {line}\n")
        np.savetxt(f, a, fmt="%.9f")
    tmp.replace(path)
    return path


def read_euroc_imu(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """EuRoC ``imu0/data.csv`` -> (t seconds (K,), gyro (K,3) rad/s, accel (K,3) m/s^2), sensor frame."""
    path = Path(path)
    rows = _read_rows(path, ",", 7, "an EuRoC IMU row has 7 fields", lambda parts: (int(parts[0]), [float(x) for x in parts[1:]]))
    if not rows:
        raise ValueError(f"{path}: no IMU samples")
    t_ns = np.array([r[0] for r in rows], dtype=np.int64)
    data = np.array([r[1] for r in rows], float)
    # seconds relative to nothing: keep absolute epoch seconds (float64 keeps ~0.2 us at 1.4e9 s)
    return t_ns * 1e-9, data[:, :3], data[:, 3:]
