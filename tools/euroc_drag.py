"""The rotor-drag model on real data: fit mu/m on EuRoC V1_01 (AscTec Firefly hexacopter).

Model (shared/MODEL.md, paper eq. 12-13): the accelerometer's lateral channels read
``a_lat = -(mu/m) v_lat + b``, where "lateral" is the plane perpendicular to the thrust axis and
``v_lat`` is the body velocity in that plane. EuRoC's IMU frame S is not FRD (x points up, and
the sensor is tilted about 20 degrees from the thrust axis), so the thrust axis is estimated as
the mean direction of the specific force in flight and the lateral plane is taken perpendicular
to it; the drag model is isotropic in that plane, so no other axis choice is needed.

Velocity comes from the motion-capture truth (central differences of the position, rotated into
S with the truth attitude). Both signals are averaged over a window (the IMU carries rotor
vibration far above the drag's bandwidth); the fit is reported per window length, with the
fraction of lateral specific-force variance the model explains (R^2) and RMS before and after.

Rotor vibration is coloured, not white at the IMU rate: :func:`vibration_noise_table` fits the
drag measurement's noise model the filter uses (``[filter] drag_decimation``, ``drag_noise_std``):
the residual of the fit at the IMU rate, averaged over non-overlapping blocks of m samples, per m
its standard deviation and the lag-1 correlation of consecutive block means; the smallest m whose
block means are close to white (lag-1 correlation below 0.2) is recommended, with that std.

``relnav euroc-drag [DIR]`` prints both tables (DIR defaults to ../shared/datasets/euroc-v1_01-imu beside
the repository).
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from shared.datasets import read_euroc_imu, read_tum
from shared.geometry import quat_to_rot

#: ``../shared/datasets/euroc-v1_01-imu`` beside the repository (the workspace's data sets); a
#: 70 s slice of the same files is in tests/data/euroc-v1_01-imu.
DEFAULT_DIR = Path(__file__).resolve().parents[2] / "shared" / "datasets" / "euroc-v1_01-imu"


def check_folder(folder: Path) -> None:
    """A readable EuRoC folder (imu0.csv, groundtruth-200hz.tum), else a ValueError naming what is missing."""
    folder = Path(folder)
    if not folder.is_dir():
        raise ValueError(f"{folder}: no such folder (give the EuRoC V1_01 folder with imu0.csv and "
                         "groundtruth-200hz.tum)")
    missing = [f for f in ("imu0.csv", "groundtruth-200hz.tum") if not (folder / f).is_file()]
    if missing:
        raise ValueError(f"{folder}: no {' or '.join(missing)} (expected EuRoC V1_01's imu0.csv and "
                         "groundtruth-200hz.tum)")


@dataclass(frozen=True)
class DragFit:
    window_s: float
    mu_over_m: float  # 1/s
    bias: tuple[float, float]  # m/s^2 in the lateral basis
    r2: float  # fraction of lateral specific-force variance explained
    rms_before: float  # m/s^2, lateral specific force about its mean
    rms_after: float  # m/s^2, residual
    samples: int


def thrust_axis(accel_S: np.ndarray) -> np.ndarray:
    """Unit vector along the mean specific force (the thrust axis, pointing 'up' the thrust)."""
    u = np.asarray(accel_S, float).mean(axis=0)
    return u / np.linalg.norm(u)


def lateral_basis(u: np.ndarray) -> np.ndarray:
    """2x3 orthonormal rows spanning the plane perpendicular to ``u``."""
    helper = np.eye(3)[np.argmin(np.abs(u))]
    e1 = np.cross(u, helper)
    e1 /= np.linalg.norm(e1)
    return np.stack([e1, np.cross(u, e1)])


def _moving_average(x: np.ndarray, n: int) -> np.ndarray:
    if n <= 1:
        return x
    k = np.ones(n) / n
    return np.column_stack([np.convolve(x[:, i], k, mode="valid") for i in range(x.shape[1])])


def fit_drag(a_lat: np.ndarray, v_lat: np.ndarray, window: int = 1, window_s: float = 0.0) -> DragFit:
    """Least squares ``a_lat = -k v_lat + b`` (one k for both axes, a bias per axis)."""
    a = _moving_average(np.asarray(a_lat, float), window)
    v = _moving_average(np.asarray(v_lat, float), window)
    n = len(a)
    A = np.zeros((2 * n, 3))
    A[0::2, 0], A[1::2, 0] = -v[:, 0], -v[:, 1]
    A[0::2, 1] = 1.0
    A[1::2, 2] = 1.0
    y = a.reshape(-1)
    coef, *_ = np.linalg.lstsq(A, y, rcond=None)
    res = y - A @ coef
    centred = (a - a.mean(axis=0)).reshape(-1)
    return DragFit(window_s, float(coef[0]), (float(coef[1]), float(coef[2])),
                   float(1.0 - res.var() / centred.var()), float(np.sqrt(np.mean(centred**2))),
                   float(np.sqrt(np.mean(res**2))), n)


def true_thrust_axis(folder: Path, t_range: tuple[float, float] | None = None, trim_s: float = 5.0) -> np.ndarray:
    """Unit vector in S along the mean TRUE specific force (the thrust axis) over ``t_range``: the
    motion capture's acceleration minus gravity, rotated into S. Unlike :func:`thrust_axis` of the
    accelerometer's mean it is not tilted by the accelerometer's bias (on V1_01 0.55 m/s^2 across
    the thrust, 3.2 degrees)."""
    t_imu, _, _ = read_euroc_imu(folder / "imu0.csv")
    t_gt, p_W, q_WS = read_tum(folder / "groundtruth-200hz.tum")
    keep = (t_gt > t_imu[0] + trim_s) & (t_gt < t_imu[-1] - trim_s)
    if t_range is not None:
        keep &= (t_gt >= t_range[0]) & (t_gt <= t_range[1])
    if keep.sum() < 10:
        raise ValueError(f"{folder}: too little overlap of IMU and truth for the thrust axis")
    a_W = np.gradient(np.gradient(p_W, t_gt, axis=0), t_gt, axis=0)
    R_WS = np.array([quat_to_rot(q) for q in q_WS[keep]])
    f_S = np.einsum("kji,kj->ki", R_WS, a_W[keep] + [0.0, 0.0, 9.81])  # W is z-up: f = a - g
    return thrust_axis(f_S)


def euroc_signals(folder: Path, trim_s: float = 5.0, t_range: tuple[float, float] | None = None,
                  u_S: np.ndarray | None = None) -> dict:
    """At the truth's times (200 Hz), ``trim_s`` inside the IMU's span (and inside ``t_range``,
    absolute seconds, when given), all in the IMU frame S: ``t`` (s), specific force ``a_S``
    (m/s^2, interpolated), gyro ``w_S`` (rad/s, interpolated), its backward difference ``wdot_S``
    (rad/s^2, as the filter forms it), truth velocity ``v_S`` (m/s); the lateral basis ``E`` (2x3)
    of the thrust axis ``u_S`` (None: the accelerometer's mean over those samples) and the sample
    period ``dt`` (s)."""
    t_imu, gyro, acc = read_euroc_imu(folder / "imu0.csv")
    t_gt, p_W, q_WS = read_tum(folder / "groundtruth-200hz.tum")
    keep = (t_gt > t_imu[0] + trim_s) & (t_gt < t_imu[-1] - trim_s)
    if t_range is not None:
        keep &= (t_gt >= t_range[0]) & (t_gt <= t_range[1])
    if keep.sum() < 10:
        raise ValueError(f"{folder}: too little overlap of IMU and truth for the drag fit")
    v_W = np.gradient(p_W, t_gt, axis=0)
    R_WS = np.array([quat_to_rot(q) for q in q_WS])
    v_S = np.einsum("kji,kj->ki", R_WS, v_W)
    acc_gt = np.column_stack([np.interp(t_gt, t_imu, acc[:, i]) for i in range(3)])
    w_gt = np.column_stack([np.interp(t_gt, t_imu, gyro[:, i]) for i in range(3)])
    wdot = np.zeros_like(w_gt)
    wdot[1:] = np.diff(w_gt, axis=0) / np.diff(t_gt)[:, None]
    acc_gt, v_S, w_gt, wdot = acc_gt[keep], v_S[keep], w_gt[keep], wdot[keep]
    wdot[0] = wdot[1] if len(wdot) > 1 else 0.0
    return {"t": t_gt[keep], "a_S": acc_gt, "w_S": w_gt, "wdot_S": wdot, "v_S": v_S,
            "E": lateral_basis(thrust_axis(acc_gt) if u_S is None else np.asarray(u_S, float)),
            "dt": float(np.median(np.diff(t_gt)))}


def euroc_lateral_signals(folder: Path, trim_s: float = 5.0, t_range: tuple[float, float] | None = None,
                          u_S: np.ndarray | None = None):
    """Lateral specific force and lateral body velocity at the truth's times (200 Hz), ``trim_s``
    inside the IMU's span (and inside ``t_range``, absolute seconds, when given)."""
    s = euroc_signals(folder, trim_s, t_range, u_S)
    return s["a_S"] @ s["E"].T, s["v_S"] @ s["E"].T, s["dt"]


@dataclass(frozen=True)
class LeverFit:
    """Drag with the IMU off the drag centre M (shared/MODEL.md "Drag lever arm"):
    ``a_lat = -(mu/m) v_lat + b - [w' x p + w x (w x p) + (mu/m) w x p]_lat``, ``p = p_SM`` the
    position of M relative to the IMU in S (m)."""
    window_s: float
    mu_over_m: float  # 1/s
    bias: tuple[float, float]  # m/s^2 in the lateral basis
    p_SM: tuple[float, float, float]  # m, in the IMU frame S
    r2: float  # fraction of lateral specific-force variance explained, with the lever arm
    r2_drag_only: float  # the same for the plain drag model (fit_drag), same samples and window
    samples: int


def lever_correction_S(w_S, wdot_S, p_SM, mu_over_m: float) -> np.ndarray:
    """(K, 3) in S: ``w' x p + w x (w x p) + (mu/m) w x p`` (what the filter adds to the
    accelerometer, :func:`frontend.mekf.measurements.drag_lever_correction`, written again here
    row-wise for the fit)."""
    p = np.asarray(p_SM, float)
    wxp = np.cross(w_S, p)
    return np.cross(wdot_S, p) + np.cross(w_S, wxp) + mu_over_m * wxp


def fit_drag_lever(sig: dict, window_s: float = 0.1) -> LeverFit:
    """Least squares of :class:`LeverFit`'s model on ``window_s`` moving averages of
    :func:`euroc_signals`' output: linear in (mu/m, b, p) except the small ``(mu/m) w x p`` term,
    which is fixed at the previous iterate's mu/m (three passes)."""
    E, dt = sig["E"], sig["dt"]
    n_win = max(1, int(round(window_s / dt)))
    a = _moving_average(sig["a_S"] @ E.T, n_win)
    v = _moving_average(sig["v_S"] @ E.T, n_win)
    n = len(a)
    y = np.concatenate([a[:, 0], a[:, 1]])
    k = fit_drag(sig["a_S"] @ E.T, sig["v_S"] @ E.T, n_win).mu_over_m
    for _ in range(3):
        X = np.zeros((2 * n, 6))
        for i in range(2):
            X[i * n:(i + 1) * n, 0] = -v[:, i]
            X[i * n:(i + 1) * n, 1 + i] = 1.0
        for j in range(3):
            f = _moving_average(lever_correction_S(sig["w_S"], sig["wdot_S"], np.eye(3)[j], k) @ E.T, n_win)
            X[:n, 3 + j], X[n:, 3 + j] = -f[:, 0], -f[:, 1]
        coef, *_ = np.linalg.lstsq(X, y, rcond=None)
        k = float(coef[0])
    res = y - X @ coef
    centred = (a - a.mean(axis=0)).reshape(-1, order="F")
    plain = fit_drag(sig["a_S"] @ E.T, sig["v_S"] @ E.T, n_win, window_s)
    return LeverFit(window_s, k, (float(coef[1]), float(coef[2])), tuple(float(c) for c in coef[3:6]),
                    float(1.0 - res.var() / centred.var()), plain.r2, n)


def lever_residual(sig: dict, fit: LeverFit) -> np.ndarray:
    """(K, 2) lateral residual at the IMU rate of the lever-arm drag model: the corrected
    specific force minus ``-(mu/m) v_lat + b``."""
    E = sig["E"]
    z = (sig["a_S"] + lever_correction_S(sig["w_S"], sig["wdot_S"], fit.p_SM, fit.mu_over_m)) @ E.T
    return z - (-fit.mu_over_m * (sig["v_S"] @ E.T) + np.asarray(fit.bias))


def euroc_drag_table(folder: Path = DEFAULT_DIR, windows_s=(0.005, 0.1, 0.25, 0.5, 1.0),
                     t_range: tuple[float, float] | None = None, u_S: np.ndarray | None = None) -> list[DragFit]:
    a_lat, v_lat, dt = euroc_lateral_signals(Path(folder), t_range=t_range, u_S=u_S)
    return [fit_drag(a_lat, v_lat, max(1, int(round(w / dt))), w) for w in windows_s]


@dataclass(frozen=True)
class NoiseFit:
    decimation: int  # m: IMU samples per drag update
    std: float  # m/s^2, standard deviation of one m-sample mean of the residual (per axis)
    white_std: float  # m/s^2, what white noise of the same per-sample variance would give: std_1 / sqrt(m)
    lag1: float  # correlation of consecutive m-sample means (both axes pooled)
    rate_hz: float = 200.0  # IMU rate

    @property
    def update_std(self) -> float:
        """m/s^2: the std to give one update so that a run of correlated updates carries no more
        information than it has: ``std sqrt((1 + rho) / (1 - rho))`` (AR(1) long-run variance)."""
        r = min(max(self.lag1, -0.9), 0.9)
        return self.std * float(np.sqrt((1 + r) / (1 - r)))

    @property
    def long_run_density(self) -> float:
        """(m/s^2)^2/Hz: the low-frequency noise density this row implies, update_std^2 m / rate."""
        return self.update_std ** 2 * self.decimation / self.rate_hz


def vibration_noise_table(folder: Path = DEFAULT_DIR, decimations=(1, 2, 5, 10, 20, 40, 80),
                          window_s: float = 0.5, t_range: tuple[float, float] | None = None,
                          lever: bool = False, u_S: np.ndarray | None = None) -> list[NoiseFit]:
    """The drag residual's noise per decimation m (see the module docstring), with mu/m and the
    biases of the ``window_s`` fit (over ``t_range``, absolute seconds, when given); ``lever``:
    the residual of the lever-arm model (:func:`fit_drag_lever`) instead of the plain one."""
    if lever:
        sig = euroc_signals(Path(folder), t_range=t_range, u_S=u_S)
        return noise_fits(lever_residual(sig, fit_drag_lever(sig, window_s)), decimations)
    a_lat, v_lat, dt = euroc_lateral_signals(Path(folder), t_range=t_range, u_S=u_S)
    f = fit_drag(a_lat, v_lat, max(1, int(round(window_s / dt))), window_s)
    res = a_lat - (-f.mu_over_m * v_lat + np.asarray(f.bias))
    return noise_fits(res, decimations)


def noise_fits(res: np.ndarray, decimations) -> list[NoiseFit]:
    """:class:`NoiseFit` rows of a residual (K, 2) sampled at the IMU rate."""
    res = np.asarray(res, float)
    s1 = float(np.sqrt(np.mean(res ** 2)))
    out = []
    for m in decimations:
        k = res.shape[0] // m
        b = res[: k * m].reshape(k, m, -1).mean(axis=1)
        b = b - b.mean(axis=0)
        lag = float(np.sum(b[1:] * b[:-1]) / np.sum(b * b))
        out.append(NoiseFit(int(m), float(np.sqrt(np.mean(b ** 2))), s1 / np.sqrt(m), lag))
    return out


#: Lags (s) of :func:`residual_statistics`' autocorrelation and its PSD bands (Hz).
ACF_LAGS_S = (0.005, 0.01, 0.1, 0.5, 1.0, 2.0, 5.0)
PSD_BANDS_HZ = ((0.05, 0.3), (0.3, 1.0), (1.0, 3.0), (3.0, 10.0), (10.0, 30.0), (30.0, 100.0))


def residual_statistics(res: np.ndarray, dt: float) -> dict:
    """Autocorrelation (both axes pooled, at :data:`ACF_LAGS_S`) and mean one-sided PSD
    ((m/s^2)^2/Hz, Welch, 20 s segments, axes averaged) per :data:`PSD_BANDS_HZ` of a lateral
    residual (K, 2) sampled every ``dt`` s."""
    from scipy.signal import welch

    r = np.asarray(res, float) - np.mean(res, axis=0)
    den = float(np.sum(r * r))
    acf = {}
    for lag_s in ACF_LAGS_S:
        lag = int(round(lag_s / dt))
        acf[lag_s] = float(np.sum(r[lag:] * r[:-lag]) / den) if 0 < lag < len(r) else float("nan")
    f, P = welch(r, fs=1.0 / dt, nperseg=min(len(r), int(round(20.0 / dt))), axis=0)
    P = P.mean(axis=1)
    psd = {b: float(P[(f >= b[0]) & (f < b[1])].mean()) if np.any((f >= b[0]) & (f < b[1])) else float("nan")
           for b in PSD_BANDS_HZ}
    return {"acf": acf, "psd": psd}


def format_residual_table(rows: dict[str, dict]) -> str:
    head = ("| residual | " + " | ".join(f"ACF {l:g} s" for l in ACF_LAGS_S) + " | "
            + " | ".join(f"PSD {a:g}-{b:g} Hz" for a, b in PSD_BANDS_HZ) + " |")
    lines = [head, "|---" * (1 + len(ACF_LAGS_S) + len(PSD_BANDS_HZ)) + "|"]
    for name, st in rows.items():
        lines.append(f"| {name} | " + " | ".join(f"{v:.2f}" for v in st["acf"].values()) + " | "
                     + " | ".join(f"{v:.1e}" for v in st["psd"].values()) + " |")
    return "\n".join(lines)


def recommended_noise(fits: list[NoiseFit]) -> NoiseFit:
    """The row with the largest long-run noise density (the drag model's error is largest at low
    frequency, where it matters for the velocity): its decimation and update_std are the
    filter's ``drag_decimation`` and ``drag_noise_std``."""
    return max(fits, key=lambda f: f.long_run_density)


def format_noise_table(fits: list[NoiseFit]) -> str:
    rec = recommended_noise(fits)
    lines = ["| drag decimation m | update rate (Hz) | std of the m-sample mean (m/s^2) | "
             "white-noise prediction std_1/sqrt(m) | lag-1 correlation | update std (m/s^2) | "
             "long-run density ((m/s^2)^2/Hz) |", "|---|---|---|---|---|---|---|"]
    for f in fits:
        mark = " (recommended)" if f is rec else ""
        lines.append(f"| {f.decimation}{mark} | {f.rate_hz / f.decimation:.1f} | {f.std:.3f} | {f.white_std:.3f} | "
                     f"{f.lag1:.2f} | {f.update_std:.3f} | {f.long_run_density:.2e} |")
    return "\n".join(lines)


def format_table(fits: list[DragFit]) -> str:
    lines = ["| averaging window (s) | mu/m (1/s) | R^2 explained | lateral RMS before (m/s^2) | after | samples |",
             "|---|---|---|---|---|---|"]
    for f in fits:
        lines.append(f"| {f.window_s:.3f} | {f.mu_over_m:.3f} | {f.r2:.3f} | {f.rms_before:.3f} | "
                     f"{f.rms_after:.3f} | {f.samples} |")
    return "\n".join(lines)


def add_arguments(p) -> None:
    p.add_argument("folder", nargs="?", default=str(DEFAULT_DIR),
                   help="folder with imu0.csv and groundtruth-200hz.tum (EuRoC V1_01)")


def main(args) -> int:
    folder = Path(args.folder)
    try:
        check_folder(folder)
        fits = euroc_drag_table(folder)
    except (OSError, ValueError) as e:
        print(f"relnav euroc-drag: error: {e}", file=sys.stderr)
        return 2
    print(f"rotor-drag fit on {folder} (lateral plane perpendicular to the mean thrust axis)")
    print(format_table(fits))
    print("\nvibration noise of the drag measurement (residual of the 0.5 s fit, block means of m samples):")
    print(format_noise_table(vibration_noise_table(folder)))
    sig = euroc_signals(folder)
    t0, t1 = sig["t"][0], sig["t"][-1]
    half = euroc_signals(folder, t_range=(t0, t0 + 0.5 * (t1 - t0)))
    lev = fit_drag_lever(half, window_s=0.5)
    plain = fit_drag(half["a_S"] @ half["E"].T, half["v_S"] @ half["E"].T, int(round(0.5 / half["dt"])), 0.5)
    print(f"\ndrag with the IMU's lever arm from the drag centre, fitted on the first half ({t1 - t0:.0f} s flight): "
          f"mu/m = {lev.mu_over_m:.3f} 1/s, p_SM = ({', '.join(f'{c:.3f}' for c in lev.p_SM)}) m in the IMU frame")
    print("| window (s) | R^2 drag only (fit half) | R^2 with lever arm (fit half) | R^2 drag only (other half) | "
          "R^2 with lever arm (other half) |\n|---|---|---|---|---|")
    rest = euroc_signals(folder, t_range=(t0 + 0.5 * (t1 - t0), t1))
    for w in (0.1, 0.5, 1.0):
        fw = fit_drag_lever(half, window_s=w)
        n = max(1, int(round(w / rest["dt"])))
        pw = fit_drag(half["a_S"] @ half["E"].T, half["v_S"] @ half["E"].T, n, w)
        print(f"| {w:g} | {fw.r2_drag_only:.3f} | {fw.r2:.3f} | {_r2_on(rest, pw.mu_over_m, pw.bias, None, n):.3f} | "
              f"{_r2_on(rest, fw.mu_over_m, fw.bias, fw.p_SM, n):.3f} |")
    res_plain = half["a_S"] @ half["E"].T - (-plain.mu_over_m * (half["v_S"] @ half["E"].T) + np.asarray(plain.bias))
    print("\nresidual at the IMU rate (first half): autocorrelation and PSD ((m/s^2)^2/Hz)")
    print(format_residual_table({"drag only": residual_statistics(res_plain, half["dt"]),
                                 "drag with lever arm": residual_statistics(lever_residual(half, lev), half["dt"])}))
    return 0


def _r2_on(sig: dict, mu: float, bias, p_SM, n_win: int) -> float:
    """R^2 on other samples of a model fitted elsewhere (the mean of these samples removed from
    the variance; the fitted bias kept): ``n_win``-sample moving averages."""
    E = sig["E"]
    a = sig["a_S"] if p_SM is None else sig["a_S"] + lever_correction_S(sig["w_S"], sig["wdot_S"], p_SM, mu)
    z = _moving_average(a @ E.T, n_win)
    raw = _moving_average(sig["a_S"] @ E.T, n_win)
    r = z - (-mu * _moving_average(sig["v_S"] @ E.T, n_win) + np.asarray(bias))
    return float(1.0 - np.mean(r ** 2) / np.mean((raw - raw.mean(axis=0)) ** 2))
