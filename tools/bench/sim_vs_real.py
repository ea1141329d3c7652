"""Benchmark: the keyframe VO on a real Kinect recording beside simulated Kinect flights, at matched motion.

    python -m tools.bench.sim_vs_real REAL [--sim NAME=DIR ...] [--work DIR] [--truth-offset S]
                                      [--vo-config {auto,defaults,kinect}] [--bins]

``REAL``: a TUM RGB-D folder with ground truth (tum-rgbd-fr1-rpy-15hz). ``--sim NAME=DIR``: a
simulated recording (``relnav simulate ... --out DIR``) to compare, e.g. ``manual=/tmp/m``; without
any, the two reference flights are simulated into ``--work`` (default: a temporary folder, removed
afterwards; an existing simulation there is reused): ``manual`` and ``handheld-rpy``, 24 s, seed of
the scenario, 640 x 480, the ``kinect`` camera profile (about 1-3 min each on one core).

Every recording runs through the same VO (:func:`tools.vo.run_relnav`) in this process: with
``--vo-config auto`` (default) as ``relnav vo`` would (the Kinect profile of
:func:`frontend.vo_config.kinect_profile` for TUM folders, the defaults for simulated recordings),
``kinect`` / ``defaults`` for all. Printed:

1. the summary table: RPE over 1 s (m/s, deg/s), failures (share and reasons), keyframes, median
   per-frame error (the estimate T_KC against the true one), truth motion percentiles;
2. with ``--bins`` (also the default output's second table): per-frame VO error against motion,
   binned by the true angular rate at the frame (deg/s) and by the true rotation from the keyframe
   (deg): frames, median translation error (mm), median rotation error (deg), median tracked
   features (LK tracks), inlier share and failures per bin, for each recording side by side;
3. image statistics per recording (medians over frames): ORB features detected, KLT tracks,
   mean gradient magnitude of the grey image (grey levels / px), share of pixels with valid depth.

Truth angular rate at frame t: ``|Log(R_WC(t - h)^T R_WC(t + h))| / 2h``, h = 1/30 s, from the
(interpolated) truth.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
from collections import Counter
from pathlib import Path

if __name__ == "__main__":  # one core
    for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

from tools import vo as V  # noqa: E402
from tools.vo import FR1_RPY_TRUTH_OFFSET_S  # noqa: E402

__all__ = ["per_frame", "binned", "summary", "image_stats", "main", "RATE_BINS_DPS", "ROT_BINS_DEG"]

RATE_BINS_DPS = (0.0, 10.0, 25.0, 50.0, 100.0, 1e9)
ROT_BINS_DEG = (0.0, 2.0, 5.0, 10.0, 1e9)
SIM_SCENARIOS = ("manual", "handheld-rpy")
H_RATE_S = 1.0 / 30.0


def _rot_angle(R: np.ndarray) -> np.ndarray:
    """Rotation angles (rad) of (N, 3, 3) matrices."""
    c = (np.trace(R, axis1=1, axis2=2) - 1.0) / 2.0
    return np.arccos(np.clip(c, -1.0, 1.0))


def _rate_dps(t: np.ndarray, truth) -> np.ndarray:
    """True angular rate (deg/s) at times t: ``|Log(R_WC(t - h)^T R_WC(t + h))| / 2h`` (NaN without truth)."""
    Tm, vm = V.truth_at(t - H_RATE_S, truth)
    Tp, vp = V.truth_at(t + H_RATE_S, truth)
    rate = np.degrees(_rot_angle(np.transpose(Tm[:, :3, :3], (0, 2, 1)) @ Tp[:, :3, :3])) / (2 * H_RATE_S)
    rate[~(vm & vp)] = np.nan
    return rate


def per_frame(records: list, truth) -> dict:
    """Per frame (arrays of len(records)): t, status, true angular rate (deg/s), true rotation
    (deg) and translation (m) of the frame from its keyframe (the keyframe the estimate is in; for
    frames without an estimate the last keyframe before them), the estimate's translation (m) and
    rotation (deg) error (NaN without estimate or truth), VO diagnostics (KLT tracks, inliers share)."""
    from shared.geometry import se3_inv

    n = len(records)
    t = np.array([r.t for r in records])
    rate = _rate_dps(t, truth)
    # keyframe of each frame: the estimate's, else the latest keyframe before the frame
    kt = np.full(n, np.nan)
    last_kf = np.nan
    for i, r in enumerate(records):
        kt[i] = r.keyframe_t if r.keyframe_t is not None else last_kf
        if r.new_keyframe:
            last_kf = r.t
    has_k = np.isfinite(kt)
    rate_kf = np.full(n, np.nan)
    rate_kf[has_k] = _rate_dps(kt[has_k], truth)
    T_C, vc = V.truth_at(t, truth)
    T_K, vk = V.truth_at(np.where(has_k, kt, t), truth)
    T_KC = np.array([se3_inv(a) @ b for a, b in zip(T_K, T_C)])
    rot_kf = np.degrees(_rot_angle(T_KC[:, :3, :3]))
    trans_kf = np.linalg.norm(T_KC[:, :3, 3], axis=1)
    bad = ~(has_k & vc & vk)
    rot_kf[bad] = np.nan
    trans_kf[bad] = np.nan
    fe = V.frame_errors(records, truth)
    e_t = np.full(n, np.nan)
    e_r = np.full(n, np.nan)
    e_t[fe["idx"]] = np.linalg.norm(fe["e"][:, 3:], axis=1)
    e_r[fe["idx"]] = np.degrees(np.linalg.norm(fe["e"][:, :3], axis=1))
    E = np.full((n, 6), np.nan)
    E[fe["idx"]] = fe["e"]
    klt = np.array([float(r.info.get("n_klt", np.nan)) for r in records])
    inl = np.array([float(r.info.get("overlap", np.nan)) for r in records])
    return {"t": t, "status": np.array([r.status for r in records]), "rate_dps": rate, "rate_kf_dps": rate_kf,
            "rate_max_dps": np.fmax(rate, rate_kf) if n else rate, "rot_kf_deg": rot_kf,
            "trans_kf_m": trans_kf, "err_t_m": e_t, "err_r_deg": e_r, "n_klt": klt, "overlap": inl,
            "keyframe_t": kt, **{f"e_{k}": E[:, j] for j, k in enumerate(("wx", "wy", "wz", "vx", "vy", "vz"))}}


def _bin_rows(pf: dict, key: str, edges) -> list[dict]:
    rows = []
    x = pf[key]
    counted = pf["status"] != "first"
    for lo, hi in zip(edges[:-1], edges[1:]):
        m = counted & np.isfinite(x) & (x >= lo) & (x < hi)
        ok = m & np.isfinite(pf["err_t_m"])
        fails = int(np.count_nonzero(m & (pf["status"] != "ok")))
        rows.append({"lo": lo, "hi": hi, "n": int(m.sum()), "n_est": int(ok.sum()), "fail": fails,
                     "err_t_mm": float(np.median(pf["err_t_m"][ok]) * 1e3) if ok.any() else math.nan,
                     "err_r_deg": float(np.median(pf["err_r_deg"][ok])) if ok.any() else math.nan,
                     "klt": float(np.nanmedian(pf["n_klt"][ok])) if ok.any() and np.isfinite(pf["n_klt"][ok]).any()
                     else math.nan})
    return rows


def binned(pf: dict) -> dict:
    """Per-frame errors binned by true angular rate (deg/s) and by true rotation from the keyframe (deg)."""
    return {"rate_dps": _bin_rows(pf, "rate_dps", RATE_BINS_DPS),
            "rate_max_dps": _bin_rows(pf, "rate_max_dps", RATE_BINS_DPS),
            "rot_kf_deg": _bin_rows(pf, "rot_kf_deg", ROT_BINS_DEG)}


def summary(records: list, truth) -> dict:
    m = V.evaluate(records, truth, with_nees=False)
    pf = per_frame(records, truth)
    n = int(np.count_nonzero(pf["status"] != "first"))
    fails = Counter(s for s in pf["status"] if s not in ("ok", "first"))
    r = pf["rate_dps"][np.isfinite(pf["rate_dps"])]
    return {"rpe_t": m["rpe_trans_m_s"], "rpe_r": m["rpe_rot_deg_s"], "frames": n,
            "failures": int(sum(fails.values())), "reasons": dict(fails), "keyframes": m["keyframes"],
            "err_t_mm": float(np.nanmedian(pf["err_t_m"]) * 1e3), "err_r_deg": float(np.nanmedian(pf["err_r_deg"])),
            "rate_p50_p90": (float(np.percentile(r, 50)), float(np.percentile(r, 90))), "pf": pf}


def image_stats(frames: list, cfg, step: int = 4) -> dict:
    """Medians over every ``step``-th frame: ORB features after the grid (the VO's detector and
    settings), mean grey gradient magnitude (grey levels / px, central differences / 2), valid-depth share."""
    import cv2

    from frontend.vo.features import detect, make_detector

    orb = make_detector(cfg)
    nf, grad, valid = [], [], []
    for frame, _ in frames[::step]:
        g = cv2.cvtColor(frame.color_array(), cv2.COLOR_RGB2GRAY)
        nf.append(len(detect(g, orb, cfg).uv))
        gf = g.astype(np.float32)
        gx = 0.5 * (gf[1:-1, 2:] - gf[1:-1, :-2])
        gy = 0.5 * (gf[2:, 1:-1] - gf[:-2, 1:-1])
        grad.append(float(np.mean(np.hypot(gx, gy))))
        d = frame.depth_m()
        valid.append(float(np.mean(np.isfinite(d) & (d > 0))))
    return {"features": float(np.median(nf)), "grad": float(np.median(grad)), "valid_depth": float(np.median(valid))}


def _write_per_frame(folder: Path, name: str, pf: dict) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    keys = [k for k in pf if k != "status"]
    fn = folder / ("".join(c if c.isalnum() or c in "-_" else "_" for c in name) + ".csv")
    with fn.open("w") as f:
        f.write(",".join(keys + ["status"]) + "\n")
        for i in range(len(pf["t"])):
            f.write(",".join(f"{pf[k][i]:.9g}" for k in keys) + f",{pf['status'][i]}\n")


def _simulate(work: Path, scenario: str) -> Path:
    out = work / scenario
    if (out / "truth.csv").is_file():
        return out
    from tools.cli import main as cli_main

    print(f"sim_vs_real: simulating {scenario} (24 s, 640 x 480, kinect) into {out}", file=sys.stderr)
    rc = cli_main(["simulate", "--scenario", scenario, "--duration", "24", "--width", "640", "--height", "480",
                   "--camera-profile", "kinect", "--quiet", "--out", str(out)])
    if rc:
        raise ValueError(f"simulating {scenario} failed (exit {rc})")
    return out


def _fmt(x, d=3):
    return "n/a" if x is None or not np.isfinite(x) else f"{x:.{d}g}"


def report(results: dict[str, dict], with_bins: bool = True) -> str:
    L = ["| data | RPE trans (m/s) | RPE rot (deg/s) | failures | reasons | keyframes | median frame error (mm / deg) "
         "| truth rate p50 / p90 (deg/s) | ORB features | KLT tracks | grey gradient | valid depth |",
         "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, s in results.items():
        reasons = ", ".join(f"{k} {v}" for k, v in sorted(s["reasons"].items())) or "-"
        pf = s["pf"]
        ok = np.isfinite(pf["n_klt"])
        im = s.get("image", {})
        L.append(f"| {name} | {_fmt(s['rpe_t'])} | {_fmt(s['rpe_r'])} | {s['failures']} / {s['frames']} "
                 f"({100 * s['failures'] / max(s['frames'], 1):.1f}%) | {reasons} | {s['keyframes']} | "
                 f"{s['err_t_mm']:.2f} / {s['err_r_deg']:.3f} | {s['rate_p50_p90'][0]:.0f} / {s['rate_p50_p90'][1]:.0f} | "
                 f"{_fmt(im.get('features'))} | {_fmt(float(np.median(pf['n_klt'][ok])) if ok.any() else None)} | "
                 f"{_fmt(im.get('grad'))} | {_fmt(im.get('valid_depth'), 2)} |")
    if with_bins:
        for key, title in (("rate_dps", "true angular rate at the frame (deg/s)"),
                           ("rate_max_dps", "the larger true angular rate of the frame and its keyframe (deg/s)"),
                           ("rot_kf_deg", "true rotation from the keyframe (deg)")):
            L.append("")
            L.append(f"Per-frame error by {title}: frames (failures) / median trans error mm / median rot error deg "
                     "/ median KLT tracks")
            names = list(results)
            L.append("| bin | " + " | ".join(names) + " |")
            L.append("|---|" + "---|" * len(names))
            bins = {n: binned(results[n]["pf"])[key] for n in names}
            for k in range(len(bins[names[0]])):
                b0 = bins[names[0]][k]
                hi = "inf" if b0["hi"] > 1e8 else f"{b0['hi']:g}"
                cells = []
                for n in names:
                    b = bins[n][k]
                    cells.append("-" if b["n"] == 0 else
                                 f"{b['n']} ({b['fail']}) / {_fmt(b['err_t_mm'])} / {_fmt(b['err_r_deg'])} / "
                                 f"{_fmt(b['klt'])}")
                L.append(f"| {b0['lo']:g}-{hi} | " + " | ".join(cells) + " |")
    return "\n".join(L)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.bench.sim_vs_real", description=__doc__.split("\n\n")[0])
    ap.add_argument("real", help="a TUM RGB-D folder with groundtruth.txt (e.g. tum-rgbd-fr1-rpy-15hz)")
    ap.add_argument("--sim", action="append", default=[], metavar="NAME=DIR",
                    help="a simulated recording to compare (repeatable); default: simulate manual and handheld-rpy")
    ap.add_argument("--work", metavar="DIR", help="where to simulate (kept; reused when already there)")
    ap.add_argument("--truth-offset", type=float, default=FR1_RPY_TRUTH_OFFSET_S, metavar="S",
                    help=f"real ground truth at image stamp + S (default {FR1_RPY_TRUTH_OFFSET_S:g})")
    ap.add_argument("--vo-config", choices=("auto", "defaults", "kinect"), default="auto",
                    help="VO settings: as relnav vo (auto), the defaults or the Kinect profile for all")
    ap.add_argument("--no-bins", action="store_true", help="only the summary table")
    ap.add_argument("--per-frame", metavar="DIR", help="also write each recording's per-frame numbers (CSV) into DIR")
    args = ap.parse_args(argv)
    import cv2

    from frontend.vo_config import VoConfig, kinect_profile

    cv2.setNumThreads(1)
    sims: list[tuple[str, Path]] = []
    for s in args.sim:
        if "=" not in s:
            print(f"sim_vs_real: error: --sim {s!r}: expected NAME=DIR", file=sys.stderr)
            return 2
        k, v = s.split("=", 1)
        sims.append((k, Path(v)))
    tmp = None
    try:
        real = V.open_recording(args.real)
        if real.truth is None:
            raise ValueError(f"{args.real}: no ground truth")
        if not sims:
            work = Path(args.work) if args.work else Path(tmp := tempfile.mkdtemp(prefix="sim_vs_real_"))
            work.mkdir(parents=True, exist_ok=True)
            sims = [(f"simulated {sc}, kinect", _simulate(work, sc)) for sc in SIM_SCENARIOS]
        recs = [(f"real {real.path.name}", real, args.truth_offset)]
        for name, p in sims:
            r = V.open_recording(p)
            if r.truth is None:
                raise ValueError(f"{p}: no truth.csv")
            recs.append((name, r, 0.0))
        results = {}
        for name, rec, off in recs:
            cfg = (V.vo_config_for(rec) if args.vo_config == "auto"
                   else kinect_profile() if args.vo_config == "kinect" else VoConfig())
            frames = list(rec.frames())
            records = V.run_relnav(frames, rec.camera, cfg)
            s = summary(records, V.shift_truth(rec.truth, off))
            s["image"] = image_stats(frames, cfg)
            results[name] = s
            if args.per_frame:
                _write_per_frame(Path(args.per_frame), name, s["pf"])
            print(f"sim_vs_real: {name} done", file=sys.stderr)
    except (ValueError, OSError) as e:
        print(f"sim_vs_real: error: {e}", file=sys.stderr)
        return 2
    finally:
        if tmp is not None:
            import shutil

            shutil.rmtree(tmp, ignore_errors=True)
    print(f"VO settings: {args.vo_config}; RPE over 1 s, all frames; failures = frames without an estimate")
    print(report(results, with_bins=not args.no_bins))
    return 0


if __name__ == "__main__":
    sys.exit(main())
