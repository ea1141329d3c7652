"""Offline pose-graph benchmark: whole ``relnav optimize`` processes beside plain GTSAM processes,
same run, same graphs, plus the SE-Sync certificate.

    python -m tools.bench.posegraph [--data DIR] [--sets a,b,...] [--repeats N] [--no-certify]

For every ``*.g2o`` in ``--data`` (default ``../shared/benchmarks/posegraph``, relative to the current
directory): wall-clock time of the whole process ``python -m tools.cli optimize SET.g2o --out ...``
(imports, parsing, initialisation, LM, writing the graph and its JSON) and of the whole process
``python -m tools.bench.gtsam_baseline SET.g2o ...`` (plain GTSAM: readG2o, InitializePose3 / LAGO,
LM with GTSAM's defaults, writeG2o; see that module), run alternately ``--repeats`` times; medians and
their ratio. Then once ``relnav optimize --certify``: SE-Sync's optimum and whether it is certified,
the certificate's own time (from the JSON summary). f* is SE-Sync's published optimum (README of the
data directory). gtsam.readG2o stops at the first FIX line (ais2klinik has one): the baseline reads a
copy without FIX lines, made before timing.
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

F_STAR = {"sphere2500": 1.687e3, "torus3D": 2.423e4, "parking-garage": 1.263, "cubicle": 7.171e2,
          "manhattan": 6.432e3, "city10000": 6.386e2, "intel": 5.235e1}


def _run(cmd) -> tuple[float, subprocess.CompletedProcess]:
    t0 = time.perf_counter()
    p = subprocess.run(cmd, capture_output=True, text=True)
    return time.perf_counter() - t0, p


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=Path("../shared/benchmarks/posegraph"))
    ap.add_argument("--sets", default="", help="comma-separated names (default: every .g2o in --data)")
    ap.add_argument("--repeats", type=int, default=5, help="timing repeats per process (median)")
    ap.add_argument("--no-certify", action="store_true")
    args = ap.parse_args(argv)
    names = args.sets.split(",") if args.sets else sorted(p.stem for p in args.data.glob("*.g2o"))
    py = sys.executable
    rows = []
    print(f"{'set':15s} {'dim':>3s} {'poses':>6s} | {'GTSAM err':>12s} {'(plain)':>12s} {'SE-Sync':>10s} "
          f"{'f* cert.':>10s} {'f* publ.':>8s} {'cert':>4s} {'relnav s':>8s} {'GTSAM s':>8s} {'ratio':>5s} "
          f"{'cert. s':>7s}")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for name in names:
            path = args.data / f"{name}.g2o"
            if not path.exists():
                print(f"{name}: not present, skipped")
                continue
            text = path.read_text()
            dim = "3d" if "SE3" in text[:2000] else "2d"
            base_in = path
            if re.search(r"^FIX", text, flags=re.M):
                base_in = tmp / f"{name}_nofix.g2o"
                base_in.write_text("".join(x for x in text.splitlines(True) if not x.startswith("FIX")))
            relnav = [py, "-m", "tools.cli", "optimize", str(path), "--out", str(tmp / f"{name}_relnav.g2o")]
            base = [py, "-m", "tools.bench.gtsam_baseline", str(base_in), str(tmp / f"{name}_gtsam.g2o"), dim]
            t_r, t_b = [], []
            p_r = p_b = None
            for _ in range(args.repeats):
                dt, p_r = _run(relnav)
                t_r.append(dt)
                dt, p_b = _run(base)
                t_b.append(dt)
            if p_r.returncode != 0:
                print(f"{name:15s} relnav failed: {p_r.stderr.strip().splitlines()[-1]}")
                continue
            s = json.loads((tmp / f"{name}_relnav.json").read_text())
            m = re.search(r"init=(\S+) error=(\S+)", p_b.stdout)
            base_err = float(m.group(2)) if (p_b.returncode == 0 and m) else float("nan")
            base_init = m.group(1) if m else "failed"
            cert, t_cert, fcert = "-", float("nan"), float("nan")
            if not args.no_certify:
                _, p_c = _run(relnav + ["--certify"])
                if p_c.returncode == 0:
                    c = json.loads((tmp / f"{name}_relnav.json").read_text())
                    cert = "yes" if c["certified"] else "no"
                    t_cert = c["certificate_time_s"]
                    fcert = c["certificate"]["sesync_optimum"]
                else:
                    cert = "err"
            fstar = f"{F_STAR[name]:.4g}" if name in F_STAR else "-"
            tr, tb = float(np.median(t_r)), float(np.median(t_b))
            g = re.search(r"(\d+) poses", p_r.stdout)
            print(f"{name:15s} {dim:>3s} {g.group(1) if g else '?':>6s} | {s['gtsam_error']:12.7g} {base_err:12.7g} "
                  f"{s['sesync_objective']:10.6g} {fcert:10.6g} {fstar:>8s} {cert:>4s} {tr:8.2f} {tb:8.2f} "
                  f"{tr / tb:5.2f} {t_cert:7.2f}   (GTSAM init: {base_init})", flush=True)
            rows.append((name, tr, tb))
    print(f"Times: medians of {args.repeats} whole processes each, run alternately. 'GTSAM err (plain)': the "
          "baseline's final error; 'SE-Sync': SE-Sync's objective at relnav's result; 'f* cert.': the SE-Sync "
          "optimum that --certify reaches from it and checks; 'cert. s': the certificate's own time.")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
