"""Plain GTSAM, as a user of its Python API would optimise a g2o file: the reference process that
``tools.bench.posegraph`` times ``relnav optimize`` against.

    python -m tools.bench.gtsam_baseline IN.g2o OUT.g2o {2d,3d}

``gtsam.readG2o``; a prior on the first pose; GTSAM's own initialisation (``InitializePose3``, the
chordal relaxation plus one Gauss-Newton step, in 3D; ``lago.initialize`` in 2D); when GTSAM throws
on the graph itself (LAGO accepts only diagonal noise models; cubicle's indefinite information) the
initialisation runs on a copy with unit noise models, and when that throws too (LAGO on ais2klinik:
``IndexError: map::at``), LM starts from the file's own guess; Levenberg-Marquardt with GTSAM's
default parameters; ``gtsam.writeG2o``. Nothing but gtsam is imported. Prints
``init=<what> error=<GTSAM error> iterations=<n>``.
"""

import sys

import gtsam


def unit_copy(graph: gtsam.NonlinearFactorGraph, is3d: bool) -> gtsam.NonlinearFactorGraph:
    """The graph with each between factor's noise model replaced by a unit one."""
    out = gtsam.NonlinearFactorGraph()
    between = gtsam.BetweenFactorPose3 if is3d else gtsam.BetweenFactorPose2
    unit = gtsam.noiseModel.Unit.Create(6 if is3d else 3)
    for k in range(graph.size()):
        f = graph.at(k)
        out.add(between(f.keys()[0], f.keys()[1], f.measured(), unit) if isinstance(f, between) else f)
    return out


def main(argv=None) -> int:
    inp, out, dim = (sys.argv[1:] if argv is None else argv)
    is3d = dim == "3d"
    graph, initial = gtsam.readG2o(inp, is3d)
    first = min(graph.keyVector())  # files with only edges (manhattan) have no initial values
    if is3d:
        pose = initial.atPose3(first) if initial.exists(first) else gtsam.Pose3()
        graph.add(gtsam.PriorFactorPose3(first, pose, gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)))
        init = gtsam.InitializePose3.initialize
    else:
        pose = initial.atPose2(first) if initial.exists(first) else gtsam.Pose2()
        graph.add(gtsam.PriorFactorPose2(first, pose, gtsam.noiseModel.Isotropic.Sigma(3, 1e-6)))
        init = gtsam.lago.initialize
    try:
        start, how = init(graph), "gtsam"
    except (RuntimeError, ValueError, IndexError):
        try:
            start, how = init(unit_copy(graph, is3d)), "gtsam-unit-noise"
        except (RuntimeError, ValueError, IndexError):
            start, how = initial, "file"
    optimizer = gtsam.LevenbergMarquardtOptimizer(graph, start, gtsam.LevenbergMarquardtParams())
    result = optimizer.optimize()
    gtsam.writeG2o(graph, result, out)
    print(f"init={how} error={graph.error(result)!r} iterations={optimizer.iterations()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
