"""The relative MEKF (Leishman & McLain), in the conventions of ``shared/MODEL.md``.

Modules: ``state`` (layout, injection), ``dynamics`` (propagation, A, B, G, Q), ``measurements``
(sonar, accelerometer drag, VO), ``update`` (Joseph form, gate), ``reset`` (edge, reset Jacobian),
``fast`` (numba kernels, tested against the numpy reference), ``history`` (delayed VO),
``filter`` (:class:`RelativeMekf`), ``global_chain`` (T_WN chaining for reports). A simulation of
the filter's own model for tests and benchmarks is :mod:`tools.synthetic.modelsim`.
"""
