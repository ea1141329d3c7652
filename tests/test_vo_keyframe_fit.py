"""The random-effects fit of the keyframe-shared VO error (tools/bench/vo_sim.py) on errors drawn
from the model with known parameters, and the wiring of the simulated-Kinect profile's
``[filter]`` settings into ``relnav run`` (an explicit ``[filter]`` key wins)."""

from __future__ import annotations

import msgspec
import numpy as np
import pytest

from shared.config import CameraConfig, VehicleConfig
from frontend.config import FilterConfig
from frontend.vo_config import SIM_KINECT_FILTER, filter_settings_for_camera
from tools.bench.vo_sim import (_group_cov, _sqrt_spd, fit_keyframe_share, fit_keyframe_share_moments,
                                fit_keyframe_share_scaled, group_nees, keyframe_groups, keyframe_nll)
from tools.replay import RunConfig, select_vo_config


def draw_groups(rng, s, rho, n_groups=300, sizes=(3, 12)):
    """Errors of ``n_groups`` keyframes (random sizes): ``e_i = b + n_i``, ``b ~ N(0, rho s C_1)``,
    ``n_i ~ N(0, (1 - rho) s C_i)``, each C_i a random SPD matrix of VO-like scale."""
    E, C, K = [], [], []
    for k in range(n_groups):
        m = int(rng.integers(*sizes))
        Cs = []
        for _ in range(m):
            A = rng.normal(size=(6, 6)) * np.r_[[1e-3] * 3, [2e-3] * 3][:, None]
            Cs.append(A @ A.T + 1e-7 * np.eye(6))
        b = np.linalg.cholesky(rho * s * Cs[0]) @ rng.normal(size=6) if rho > 0 else np.zeros(6)
        for Ci in Cs:
            E.append(b + np.linalg.cholesky((1 - rho) * s * Ci) @ rng.normal(size=6))
            C.append(Ci)
            K.append(float(k))
    return np.array(E), np.array(C), np.array(K)


@pytest.mark.parametrize("s,rho", [(30.0, 0.6), (5.0, 0.2)])
def test_random_effects_fit_recovers_known_parameters(s, rho):
    """About 2200 estimates in 300 keyframes: the ML estimates within a few standard errors
    (s to 5 %, rho to 0.05), and the NEES of each keyframe's mean error ~1 per dof under the fitted
    model, while the independent model with the true per-estimate covariance is overconfident by
    about the design effect."""
    rng = np.random.default_rng(int(10 * rho))
    E, C, K = draw_groups(rng, s, rho)
    s_hat, rho_hat, nll = fit_keyframe_share(E, C, K)
    assert abs(s_hat / s - 1) < 0.05 and abs(rho_hat - rho) < 0.05, (s_hat, rho_hat)
    groups = keyframe_groups(K)
    assert nll <= keyframe_nll(E, C, groups, s, rho) + 1e-9  # the optimum beats the truth on its data
    # the moment fit (a second method) agrees on data of the model, less efficiently
    s_m, rho_m = fit_keyframe_share_moments(E, C, K)
    assert abs(s_m / s - 1) < 0.15 and abs(rho_m - rho) < 0.1, (s_m, rho_m)
    g = group_nees(E, C, K, s_hat, rho_hat)  # 300 keyframes x 6 dof: sd of the mean per dof 0.033
    assert 0.88 < g["per_dof"] < 1.12 and 0.88 < g["in95"] < 0.99, g
    g0 = group_nees(E, C, K, s, 0.0)
    m = np.mean([len(x) for x in groups])
    assert g0["per_dof"] > 1 + 0.5 * (m - 1) * rho, g0  # about the design effect 1 + (m - 1) rho


def test_scaled_model_fit_recovers_known_parameters():
    """Errors of the "scaled" model, ``e_i = sqrt(rho s) C_i^(1/2) beta + n_i``: its ML fit finds
    (s, rho) (a different data model than draw_groups': the constant-b fit does not), and the
    keyframe-mean NEES under the fitted scaled model is ~1 per dof."""
    rng = np.random.default_rng(21)
    s, rho = 20.0, 0.5
    E, C, K = [], [], []
    for k in range(300):
        m = int(rng.integers(3, 12))
        Cs = []
        for _ in range(m):
            A = rng.normal(size=(6, 6)) * np.r_[[1e-3] * 3, [2e-3] * 3][:, None]
            Cs.append(A @ A.T + 1e-7 * np.eye(6))
        beta = rng.normal(size=6)
        R = _sqrt_spd(np.array(Cs))
        for Ci, Ri in zip(Cs, R):
            E.append(np.sqrt(rho * s) * Ri @ beta + np.linalg.cholesky((1 - rho) * s * Ci) @ rng.normal(size=6))
            C.append(Ci)
            K.append(float(k))
    E, C, K = np.array(E), np.array(C), np.array(K)
    s_hat, rho_hat = fit_keyframe_share_scaled(E, C, K)
    assert abs(s_hat / s - 1) < 0.05 and abs(rho_hat - rho) < 0.05, (s_hat, rho_hat)
    g = group_nees(E, C, K, s_hat, rho_hat, scaled=True)
    assert 0.88 < g["per_dof"] < 1.12 and 0.88 < g["in95"] < 0.99, g


def test_likelihood_equals_the_dense_computation():
    """keyframe_nll (6 x 6 per keyframe, Woodbury / determinant lemma) against the dense Gaussian
    log-density of each keyframe's stacked errors with its 6m x 6m covariance."""
    rng = np.random.default_rng(8)
    E, C, K = draw_groups(rng, 12.0, 0.5, n_groups=20)
    groups = keyframe_groups(K)
    for s, rho in ((12.0, 0.5), (3.0, 0.05), (40.0, 0.9)):
        dense = 0.0
        for g in groups:
            S = _group_cov(C[g], s, rho)
            e = E[g].ravel()
            dense += 0.5 * (np.linalg.slogdet(S)[1] + e @ np.linalg.solve(S, e))
        assert abs(keyframe_nll(E, C, groups, s, rho) - dense) < 1e-8 * abs(dense)


def test_independent_errors_fit_a_share_near_zero():
    rng = np.random.default_rng(3)
    E, C, K = draw_groups(rng, 10.0, 0.0)
    s_hat, rho_hat, _ = fit_keyframe_share(E, C, K)
    assert abs(s_hat / 10.0 - 1) < 0.05 and rho_hat < 0.03


def _kinect_vehicle() -> VehicleConfig:
    from tools.sim.render import camera_profile

    return msgspec.structs.replace(VehicleConfig(), camera=camera_profile("kinect", CameraConfig()))


def test_kinect_profile_brings_its_filter_settings(monkeypatch):
    """The mechanism (with the keyframe error on in the profile, whatever the shipped value) and the
    shipped profile itself."""
    veh = _kinect_vehicle()
    assert filter_settings_for_camera(veh.camera) == SIM_KINECT_FILTER
    assert filter_settings_for_camera(VehicleConfig().camera) == {}
    cfg, _ = select_vo_config(RunConfig(), veh)
    assert cfg.filter == msgspec.structs.replace(FilterConfig(), **SIM_KINECT_FILTER)
    import frontend.vo_config as vc

    prof = {"vo_keyframe_error": True, "vo_keyframe_share": 0.6}
    monkeypatch.setattr(vc, "SIM_KINECT_FILTER", prof)
    cfg, why = select_vo_config(RunConfig(), veh)
    assert cfg.filter == msgspec.structs.replace(FilterConfig(), **prof)
    assert "[filter] vo_keyframe_error = true, vo_keyframe_share = 0.6" in why
    # the keys --config's [filter] sets win; the other profile settings still apply
    mine = RunConfig(filter=FilterConfig(vo_keyframe_error=False, gamma=2.0))
    cfg, _ = select_vo_config(mine, veh, "auto", filter_keys={"vo_keyframe_error", "gamma"})
    assert not cfg.filter.vo_keyframe_error and cfg.filter.gamma == 2.0
    assert cfg.filter.vo_keyframe_share == 0.6
    # an explicit [vo]: the caller's VO covariance, so none of the profile's filter settings
    cfg, _ = select_vo_config(RunConfig(), veh, "given")
    assert cfg.filter == FilterConfig()
    # the ideal camera: nothing changes
    cfg, _ = select_vo_config(RunConfig(), VehicleConfig())
    assert cfg.filter == FilterConfig()


def test_section_keys(tmp_path):
    from tools.run import section_keys

    f = tmp_path / "c.toml"
    f.write_text("[filter]\nvo_keyframe_error = false\ngamma = 1.0\n[vo]\nn_features = 3\n")
    assert section_keys(str(f), "filter") == {"vo_keyframe_error", "gamma"}
    assert section_keys(str(f), "backend") == frozenset() and section_keys(None, "filter") == frozenset()
    assert section_keys(str(tmp_path / "missing.toml"), "filter") == frozenset()
