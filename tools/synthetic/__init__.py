"""Truth-driven generators for tests, benchmarks and the filter's own checks (never used onboard):

- :mod:`tools.synthetic.vo`: VO results drawn from the true poses with exactly their reported covariance;
- :mod:`tools.synthetic.modelsim`: flights simulated with the filter's own model (the NEES checks);
- :mod:`tools.synthetic.graph`: keyframe pose graphs with noisy edges and true or wrong loop closures.
"""
