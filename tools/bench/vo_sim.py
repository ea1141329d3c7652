"""Fit and check the VO covariance constants for SIMULATED Kinect images.

    python -m tools.bench.vo_sim TRAIN [CHECK ...] [--max-frames N]

TRAIN, CHECK: flights simulated with the ``kinect`` camera profile (``relnav simulate``, which
writes ``truth.csv``; ``vehicle.toml`` says ``camera.profile = "kinect"``). TRAIN should not be
the flight the numbers are reported on (the main job's is seed 0: train on seed 1).

The VO runs as ``relnav vo`` runs it (:func:`tools.vo.run_relnav`: no IMU, each image's depth
time offset from ``vehicle.toml``) with :func:`frontend.vo_config.sim_kinect_profile` but the
covariance constants neutral (``cov_inflation = 1``, no per-image floor). On TRAIN the model
``c C + F + Ad F Ad^T`` (:func:`tools.bench.vo_real.covariance_model`, the same procedure as
``python -m tools.bench.vo_real DATA --calibrate`` on real data) is fitted by maximum likelihood of
the errors ``Log(T_true^-1 T_est)`` against the simulator's true ``T_KC``. Printed for TRAIN and
every CHECK: the NEES per dof (6 dof; 1 = consistent) and the share inside the chi-square 95%
interval, with the fitted constants, with the constants in ``frontend/vo_config.py``
(:data:`frontend.vo_config.SIM_KINECT_COVARIANCE`) and with the real-Kinect ones of
:func:`frontend.vo_config.kinect_profile`. The last line is the dict to paste into
``frontend/vo_config.py`` (the one place the constants live).

Exit code 2 with a one-line message on a recording that is not a simulated kinect flight with truth.
"""

from __future__ import annotations

import argparse
import os
import sys

if __name__ == "__main__":  # one core: before numpy / OpenCV load their thread pools
    for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(_var, "1")

import msgspec  # noqa: E402
import numpy as np  # noqa: E402

from frontend.vo_config import SIM_KINECT_COVARIANCE, kinect_profile, sim_kinect_profile  # noqa: E402
from tools import vo as V  # noqa: E402
from tools.bench.vo_real import covariance_model, fit_covariance, nees_stats  # noqa: E402

__all__ = ["neutral_profile", "errors_of", "main"]


def neutral_profile(camera):
    """:func:`sim_kinect_profile` with the covariance constants neutral (c = 1, no floor)."""
    return msgspec.structs.replace(sim_kinect_profile(camera), cov_inflation=1.0, image_sigma_rot=0.0,
                                   image_sigma_trans=0.0)


def errors_of(path: str, max_frames: int | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    """The VO over one simulated recording with the neutral constants: ``(E (n, 6) errors
    [omega rad, v m], C (n, 6, 6) the VO's covariances, T_KC (n, 4, 4) the estimates, info)``."""
    rec = V.open_recording(path, warn=False)
    if rec.kind != "bag" or rec.truth is None:
        raise ValueError(f"{path}: not a simulated recording with truth.csv")
    if getattr(rec.camera, "profile", "ideal") != "kinect":
        raise ValueError(f"{path}: vehicle.toml says camera.profile = {rec.camera.profile!r}, not 'kinect'")
    frames = rec.frames()
    if max_frames is not None:
        frames = (f for k, f in zip(range(max_frames), frames))
    recs = V.run_relnav(frames, rec.camera, neutral_profile(rec.camera))
    fe = V.frame_errors(recs, rec.truth)
    C = np.array([recs[i].cov for i in fe["idx"]]).reshape(-1, 6, 6)
    T = np.array([recs[i].T_KC for i in fe["idx"]]).reshape(-1, 4, 4)
    rot = np.degrees(np.sqrt(np.mean(np.sum(fe["e"][:, :3] ** 2, axis=1))))
    trans = 1e3 * np.sqrt(np.mean(np.sum(fe["e"][:, 3:] ** 2, axis=1)))
    return fe["e"], C, T, {"frames": len(recs), "estimates": int(fe["e"].shape[0]), "rms_rot_deg": float(rot),
                           "rms_trans_mm": float(trans)}


def _row(name: str, E, C, T, params) -> str:
    s = nees_stats(E, covariance_model(params, C, T))
    return (f"    {name:34s} NEES per dof {s['per_dof']:6.2f}, in 95% {100 * s['in95']:5.1f}% "
            f"(below {100 * s['low']:4.1f}%, above {100 * s['high']:4.1f}%), per axis {s['per_axis']}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.bench.vo_sim", description=__doc__.split("\n\n")[0])
    ap.add_argument("train", help="a flight simulated with the kinect camera (truth.csv) to fit on")
    ap.add_argument("check", nargs="*", help="further simulated kinect flights to check the fit on")
    ap.add_argument("--max-frames", type=int, metavar="N", help="only the first N frames of each recording")
    args = ap.parse_args(argv)
    import cv2

    cv2.setNumThreads(1)
    kp = kinect_profile()
    sets = {}
    try:
        for path in [args.train, *args.check]:
            E, C, T, info = errors_of(path, args.max_frames)
            if E.shape[0] < 10:
                raise ValueError(f"{path}: only {E.shape[0]} estimates with truth, too few to fit")
            sets[path] = (E, C, T)
            print(f"{path}: {info['frames']} frames, {info['estimates']} estimates, RMS error "
                  f"{info['rms_rot_deg']:.3f} deg / {info['rms_trans_mm']:.2f} mm", file=sys.stderr)
    except (ValueError, OSError) as e:
        print(f"vo_sim: error: {e}", file=sys.stderr)
        return 2
    p = fit_covariance(*sets[args.train])
    cur = (SIM_KINECT_COVARIANCE["cov_inflation"], SIM_KINECT_COVARIANCE["image_sigma_rot"],
           SIM_KINECT_COVARIANCE["image_sigma_trans"])
    print(f"fit on {args.train} ({sets[args.train][0].shape[0]} estimates): cov_inflation = {p[0]:.2f}, "
          f"image_sigma_rot = {p[1]:.3g} rad ({np.degrees(p[1]):.4f} deg), image_sigma_trans = {p[2]:.3g} m")
    for path, (E, C, T) in sets.items():
        print(f"  {path}{' (fit)' if path == args.train else ' (check)'}: {E.shape[0]} estimates")
        print(_row("fitted constants", E, C, T, p))
        print(_row("frontend/vo_config.py constants", E, C, T, cur))
        print(_row("real-Kinect constants (kinect_profile)", E, C, T,
                   (kp.cov_inflation, kp.image_sigma_rot, kp.image_sigma_trans)))
        print(_row("no inflation, no floor", E, C, T, (1.0, 0.0, 0.0)))
    print(f'SIM_KINECT_COVARIANCE = {{"cov_inflation": {p[0]:.3g}, "image_sigma_rot": {p[1]:.3g}, '
          f'"image_sigma_trans": {p[2]:.3g}}}')
    return 0


if __name__ == "__main__":
    sys.exit(main())
