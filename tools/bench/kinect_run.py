"""The filter's consistency on one simulated flight: ``relnav run`` plus single-run NEES bounds.

    python -m tools.bench.kinect_run REC --out DIR [--config FILE] [--no-backend] [--init accel|truth-sampled]
        [--vo-inflation C]

Runs what ``relnav run REC --out DIR`` runs (real VO, the VO settings of the recording's camera
unless ``--config`` has a ``[vo]``, the back end unless ``--no-backend``), writes the same files
into DIR, and prints the RMS table (the paper's Table I layout) and, per block, the run's mean NEES
with its two-sided 95% single-run interval (:func:`single_run_bounds`), the VO's gated share and
the back end's node NEES (``nodes.csv`` against the true node frames, 4 dof).

``--vo-inflation C``: the VO settings of the recording's camera with ``cov_inflation = C`` and the
``[filter]`` of ``--config`` alone (the profile's filter settings, e.g. the keyframe-image VO
error, are not applied): the profile before the keyframe error state is ``--vo-inflation 111``
(:data:`frontend.vo_config.SIM_KINECT_INDEPENDENT_INFLATION`) with the default ``[filter]``.

A single run's time-averaged NEES has no fixed chi-square distribution: the outputs at 100 Hz
are strongly correlated. :func:`single_run_bounds` takes the number of independent samples the
series is worth from its own autocorrelation (``n_eff = T / tau``, ``tau`` the integrated
autocorrelation time, summed up to the first lag where the estimated autocorrelation drops below
zero) and gives the interval of the mean of ``n_eff`` independent chi-square(d) values,
``[chi2(0.025, n_eff d), chi2(0.975, n_eff d)] / n_eff``. The autocorrelation is scale free, so
the same ``n_eff`` follows for an over- or underconfident filter: the interval is not fitted to
the answer.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

__all__ = ["integrated_autocorrelation_time", "single_run_bounds", "consistency_table", "main"]


def integrated_autocorrelation_time(x: np.ndarray) -> float:
    """``tau = 1 + 2 sum_k rho_k`` of the series ``x`` (samples), summed over the lags before the
    first negative autocorrelation estimate (at least 1)."""
    x = np.asarray(x, float)
    n = x.size
    if n < 4:
        return 1.0
    d = x - x.mean()
    f = np.fft.rfft(d, 2 * n)
    acf = np.fft.irfft(f * np.conj(f))[:n]
    if acf[0] <= 0:
        return 1.0
    rho = acf / acf[0]
    neg = np.flatnonzero(rho[1:] < 0)
    m = int(neg[0]) + 1 if neg.size else n
    return float(max(1.0, 1.0 + 2.0 * rho[1:m].sum()))


def single_run_bounds(q: np.ndarray, dof: int, p: float = 0.95) -> tuple[float, float, float]:
    """``(lo, hi, n_eff)``: the two-sided ``p`` interval of the time average of the NEES series
    ``q`` (dof ``dof``) of one run, with ``n_eff = len(q) / tau`` (see the module docstring)."""
    from scipy.stats import chi2

    q = np.asarray(q, float)
    n_eff = max(1.0, q.size / integrated_autocorrelation_time(q))
    a = (1 - p) / 2
    return float(chi2.ppf(a, dof * n_eff) / n_eff), float(chi2.ppf(1 - a, dof * n_eff) / n_eff), float(n_eff)


def consistency_table(out, truth, skip_s: float = 0.0) -> dict:
    """``{block: {"mean", "lo", "hi", "n_eff", "dof", "inside"}}`` for one run's output."""
    from tools.evaluate import dof_of, errors, nees_series

    err = errors(out, truth)
    nees = nees_series(err, out.P, out)
    dof = dof_of(out)
    sel = out.t >= out.t[0] + skip_s
    res = {}
    for k, q in nees.items():
        lo, hi, n_eff = single_run_bounds(q[sel], dof[k])
        mean = float(np.mean(q[sel]))
        res[k] = {"mean": mean, "lo": lo, "hi": hi, "n_eff": n_eff, "dof": int(dof[k]),
                  "inside": bool(lo <= mean <= hi)}
    return res


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.bench.kinect_run", description=__doc__.split("\n\n")[0])
    ap.add_argument("input", help="a simulated recording (bag + vehicle.toml + truth.csv)")
    ap.add_argument("--out", required=True, help="output folder (relnav run's files); must not exist")
    ap.add_argument("--config", help="TOML as for relnav run --config")
    ap.add_argument("--no-backend", action="store_true")
    ap.add_argument("--init", choices=["accel", "truth-sampled"], default="accel",
                    help="filter start: as in flight (accel, relnav run's) or the truth perturbed by P0")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--vo-inflation", type=float, metavar="C",
                    help="the camera's VO profile with cov_inflation C, [filter] from --config only")
    args = ap.parse_args(argv)
    from shared.bag import BagError
    from shared.config import ConfigError, load
    from tools.evaluate import table_i_md
    from tools.outputs import write_outputs
    from tools.replay import RunConfig, run_recording
    from tools.run import has_section, section_keys

    out_dir = Path(args.out)
    if out_dir.exists():
        print(f"kinect_run: error: {out_dir} exists", file=sys.stderr)
        return 2
    try:
        cfg = load(args.config, RunConfig) if args.config else RunConfig()
        vo_profile = "given" if args.config and has_section(args.config, "vo") else "auto"
        if args.vo_inflation is not None:
            if not args.vo_inflation > 0:
                raise ValueError(f"--vo-inflation must be > 0, got {args.vo_inflation}")
            import msgspec

            from frontend.vo_config import profile_for_camera
            from shared.bag import read_vehicle

            vo_cfg = msgspec.structs.replace(profile_for_camera(read_vehicle(args.input).camera)[0],
                                             cov_inflation=args.vo_inflation)
            cfg, vo_profile = msgspec.structs.replace(cfg, vo=vo_cfg), "given"
        out, truth, _ = run_recording(args.input, cfg, seed=args.seed, vo="real", progress=False,
                                      backend=not args.no_backend, init=args.init, vo_profile=vo_profile,
                                      filter_keys=section_keys(args.config, "filter"))
        if truth is None:
            raise ValueError(f"{args.input}: no truth.csv")
        m = write_outputs(out_dir, out, out.config, truth)
    except (ConfigError, BagError, ValueError, OSError) as e:
        print(f"kinect_run: error: {e}", file=sys.stderr)
        return 2
    vs = out.vo_stats
    print(f"{args.input}: {m['duration_s']:.1f} s, {m['nodes']} nodes; VO {vs['estimates']} estimates, "
          f"{vs['accepted']} applied, {vs['gated']} gated ({100 * vs['gated'] / max(1, vs['estimates']):.1f}%)")
    print(f"VO configuration: {vs.get('vo_config')}")
    print("\n".join(table_i_md(m)))
    print("\n| block | mean NEES | 95% single-run interval | n_eff | dof | inside |\n|---|---|---|---|---|---|")
    for k, r in consistency_table(out, truth).items():
        print(f"| {k} | {r['mean']:.2f} | [{r['lo']:.2f}, {r['hi']:.2f}] | {r['n_eff']:.0f} | {r['dof']} | "
              f"{'yes' if r['inside'] else 'no'} |")
    bn = m.get("backend_node_nees")
    if bn and bn.get("nodes"):
        print(f"back end node NEES (4 dof, {bn['nodes']} nodes): mean {bn['mean']:.2f} ({bn['mean'] / 4:.2f} per dof), "
              f"median {bn['median']:.2f}, last {bn['last']:.2f}, {100 * bn['fraction_inside_95']:.0f}% of the nodes "
              "inside one node's 95% interval")
    err_cal = _calibration(out, truth)
    for k, v in err_cal.items():
        print(f"{k}: {v}")
    print(f"report: {(out_dir / 'report.md').resolve()}")
    return 0


def _calibration(out, truth) -> dict:
    """The time offset and extrinsics at the end (and their final 1-sigma), when they are states."""
    from tools.evaluate import errors

    err = errors(out, truth)
    res = {}
    if "time offset" in err:
        j = len(out.P_relnav_idx) - 1
        e = 1e3 * err["time offset"][:, 0]
        s = 1e3 * np.sqrt(out.P_relnav[:, j, j])
        res["time offset error / sigma (ms) at 20 / 40 / end"] = _at(out.t, e, s)
    if "extrinsic rotation" in err:
        e = np.degrees(err["extrinsic rotation"])
        s = np.degrees(np.sqrt(np.diagonal(out.P[:, 14:17, 14:17], axis1=1, axis2=2)))
        res["extrinsic rotation error per axis (deg), end"] = np.round(e[-1], 3).tolist()
        res["extrinsic rotation sigma per axis (deg), end"] = np.round(s[-1], 3).tolist()
        res["extrinsic rotation |error| (deg) at 20 / 40 / end"] = _at(out.t, np.linalg.norm(e, axis=1),
                                                                        np.sqrt(np.sum(s ** 2, axis=1)))
        e = 1e3 * err["extrinsic position"]
        s = 1e3 * np.sqrt(np.diagonal(out.P[:, 17:20, 17:20], axis1=1, axis2=2))
        res["extrinsic position error per axis (mm), end"] = np.round(e[-1], 2).tolist()
        res["extrinsic position sigma per axis (mm), end"] = np.round(s[-1], 2).tolist()
        res["extrinsic position |error| (mm) at 20 / 40 / end"] = _at(out.t, np.linalg.norm(e, axis=1),
                                                                       np.sqrt(np.sum(s ** 2, axis=1)))
    return res


def _at(t, e, s) -> str:
    parts = []
    for tt in (20.0, 40.0, None):
        i = -1 if tt is None else int(np.searchsorted(t - t[0], tt))
        if i >= t.size:
            continue
        parts.append(f"{e[i]:+.3f} / {s[i]:.3f}")
    return "; ".join(parts)


if __name__ == "__main__":
    sys.exit(main())
