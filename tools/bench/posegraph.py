"""Offline pose-graph benchmark: whole ``relnav optimize`` processes beside plain GTSAM processes,
same run, same graphs, plus the SE-Sync certificate.

    python -m tools.bench.posegraph [--data DIR] [--sets a,b,...] [--repeats N] [--no-certify]

For every ``*.g2o`` in ``--data`` (default ``../shared/benchmarks/posegraph``, relative to the current
directory): the time of the whole process ``python -m tools.cli optimize SET.g2o --out ...``
(interpreter start, imports, parsing, initialisation, LM, writing the graph and its JSON) and of the
whole process ``python -m tools.bench.gtsam_baseline SET.g2o ...`` (plain GTSAM: readG2o,
InitializePose3 / LAGO, LM with GTSAM's defaults, writeG2o; see that module), run alternately
``--repeats`` times (relnav first in odd rounds, plain GTSAM first in even ones); medians of the wall
clock and of the CPU time (user + system, from ``wait4``: what the process itself used, the better
measure on a loaded machine), and their ratios. Then once ``relnav optimize --certify``: SE-Sync's
optimum and whether it is certified, the certificate's own time (from the JSON summary). f* is
SE-Sync's published optimum (README of the data directory). ``gtsam.readG2o`` stops reading edges at
the first FIX line (ais2klinik has one): the baseline reads a copy without FIX lines, made before
timing. Each process runs once untimed first (bytecode caches, file cache); the children run with
bytecode caching on (``PYTHONDONTWRITEBYTECODE`` removed from their environment). The load average
before and after is printed with the table.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

F_STAR = {"sphere2500": 1.687e3, "torus3D": 2.423e4, "parking-garage": 1.263, "cubicle": 7.171e2,
          "manhattan": 6.432e3, "city10000": 6.386e2, "intel": 5.235e1}


#: The children's environment: bytecode caching on (``PYTHONDONTWRITEBYTECODE`` unset), as for any
#: installed Python program; otherwise every relnav process would compile its modules from source.
_ENV = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}


def _timed(cmd) -> tuple[float, float, subprocess.CompletedProcess]:
    """``(wall s, CPU s (user + system) of the child, completed process)``; the CPU time is the
    growth of this process's RUSAGE_CHILDREN over the run (children run one at a time)."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    p = subprocess.run(cmd, capture_output=True, text=True, env=_ENV)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime), p


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=Path("../shared/benchmarks/posegraph"))
    ap.add_argument("--sets", default="", help="comma-separated names (default: every .g2o in --data)")
    ap.add_argument("--repeats", type=int, default=5, help="timing repeats per process (median)")
    ap.add_argument("--no-certify", action="store_true")
    args = ap.parse_args(argv)
    names = args.sets.split(",") if args.sets else sorted(p.stem for p in args.data.glob("*.g2o"))
    py = sys.executable
    load0 = os.getloadavg()
    print(f"load average before: {load0[0]:.2f} {load0[1]:.2f} {load0[2]:.2f} ({os.cpu_count()} CPUs)")
    print(f"{'set':15s} {'dim':>3s} {'poses':>6s} | {'GTSAM err':>14s} {'plain GTSAM':>14s} {'rel.diff':>9s} | "
          f"{'SE-Sync':>10s} {'f* cert.':>10s} {'f* publ.':>8s} {'cert':>4s} | {'relnav s':>8s} {'GTSAM s':>8s} "
          f"{'ratio':>5s} | {'CPU s':>6s} {'GTSAM':>6s} {'ratio':>5s} | {'cert. s':>7s}")
    worst = 0.0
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
            t_r, t_b, c_r, c_b = [], [], [], []
            p_r = p_b = None
            _timed(relnav), _timed(base)  # warm-up (bytecode, file cache), not timed
            for k in range(args.repeats):
                for which in ((relnav, base) if k % 2 == 0 else (base, relnav)):
                    wall, cpu, p = _timed(which)
                    if which is relnav:
                        t_r.append(wall), c_r.append(cpu)
                        p_r = p
                    else:
                        t_b.append(wall), c_b.append(cpu)
                        p_b = p
            if p_r.returncode != 0:
                print(f"{name:15s} relnav failed: {p_r.stderr.strip().splitlines()[-1]}")
                continue
            s = json.loads((tmp / f"{name}_relnav.json").read_text())
            m = re.search(r"init=(\S+) error=(\S+)", p_b.stdout)
            base_err = float(m.group(2)) if (p_b.returncode == 0 and m) else float("nan")
            base_init = m.group(1) if m else "failed"
            cert, t_cert, fcert = "-", float("nan"), float("nan")
            if not args.no_certify:
                _, _, p_c = _timed(relnav + ["--certify"])
                if p_c.returncode == 0:
                    c = json.loads((tmp / f"{name}_relnav.json").read_text())
                    cert = "yes" if c["certified"] else "no"
                    t_cert = c["certificate_time_s"]
                    fcert = c["certificate"]["sesync_optimum"]
                else:
                    cert = "err"
            fstar = f"{F_STAR[name]:.4g}" if name in F_STAR else "-"
            tr, tb = float(np.median(t_r)), float(np.median(t_b))
            cr, cb = float(np.median(c_r)), float(np.median(c_b))
            worst = max(worst, tr / tb)
            g = re.search(r"(\d+) poses", p_r.stdout)
            rel = (s["gtsam_error"] - base_err) / base_err
            print(f"{name:15s} {dim:>3s} {g.group(1) if g else '?':>6s} | {s['gtsam_error']:14.10g} {base_err:14.10g} "
                  f"{rel:9.1e} | {s['sesync_objective']:10.6g} {fcert:10.6g} {fstar:>8s} {cert:>4s} | {tr:8.2f} {tb:8.2f} "
                  f"{tr / tb:5.2f} | {cr:6.2f} {cb:6.2f} {cr / cb:5.2f} | {t_cert:7.2f}   (relnav init: {s['init_method']}, "
                  f"GTSAM init: {base_init})", flush=True)
    load1 = os.getloadavg()
    print(f"load average after: {load1[0]:.2f} {load1[1]:.2f} {load1[2]:.2f}; largest wall ratio {worst:.2f}")
    print(f"Times: medians of {args.repeats} whole processes each, run alternately. 'GTSAM err': relnav's final "
          "GTSAM error, 'plain GTSAM' the baseline's, 'rel.diff' (relnav - plain) / plain; 'SE-Sync': SE-Sync's "
          "objective at relnav's result; 'f* cert.': the SE-Sync optimum that --certify reaches from it and checks; "
          "'CPU s': user + system time of the process; 'cert. s': the certificate's own time.")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
