"""Online re-calibration: triangulation through the recordings' P, and the sliding-window fit
against known drifted transforms (synthetic pairs, hand-set errors)."""

from __future__ import annotations

import numpy as np
import pytest

from rcmact_cli.core import geometry as G
from rcmact_cli.core.errors import ConfigError
from rcmact_cli.policy.recalibrate import OnlineConfig, OnlineFit, project, triangulate, triangulation_cov
from rcmact_cli.sim.scene import PhantomGeometry

GEO = PhantomGeometry()
ANCHORS = np.stack(list(GEO.fiducials().values()))
R0, D0 = G.so3_exp(np.radians([1.0, -2.0, 0.5])), np.array([0.4, -0.7, 0.2])


@pytest.fixture
def rng():
    return np.random.default_rng(3)


R1, D1 = G.so3_exp(np.radians([0.3, 0.2, -0.4])) @ R0, D0 + np.array([0.3, -0.2, 0.1])  # after drift


def pairs(rng, n=45, spread=1.0, noise=0.05, R=R1, d=D1):
    x = np.array([0.5, 0.3, 1.0]) + rng.normal(size=(n, 3)) * spread  # true tips in C0
    return x @ R.T + d, x + rng.normal(size=(n, 3)) * noise  # (robot, measured C0)


def centroid_error(est, R, d, p=np.array([0.5, 0.3, 1.0])):
    """Where the estimate puts the true tip at p (C0), against where it is (mm)."""
    robot = R @ p + d
    return float(np.linalg.norm(est["R"].T @ (robot - est["d"]) - p))


def test_triangulation_through_the_simulators_cameras():
    Ps = [GEO.projection(c, 128, 96) for c in GEO.cameras]
    p = np.array([0.7, -1.2, 0.4])
    assert np.allclose(triangulate(Ps, [project(P, p) for P in Ps]), p, atol=1e-9)
    assert np.isnan(triangulate(Ps, [project(Ps[0], p), np.full(2, np.nan)])).all()


def test_the_window_follows_a_drifted_transform(rng):
    fit = OnlineFit(OnlineConfig(sample_sigma_mm=0.05, tau_s=100.0), (R0, D0), ANCHORS)
    for k, (y, x) in enumerate(zip(*pairs(rng))):
        fit.add(10.0 + k / 15, y, x)
    est = fit.estimate(13.0)
    start = centroid_error({"R": R0, "d": D0}, R1, D1)
    assert start > 0.3  # the drift itself
    assert centroid_error(est, R1, D1) < 0.03 and est["n_used"] == 45 and est["n_rejected"] == 0
    assert 0 < est["sigma_mm"] < 0.02


def test_a_still_tool_keeps_the_start_rotation(rng):
    fit = OnlineFit(OnlineConfig(), (R0, D0), ANCHORS)
    y, x = pairs(rng, n=30, spread=0.0, noise=0.0)
    for k in range(30):
        fit.add(5.0 + k / 15, y[k], x[k])
    est = fit.estimate(7.0)
    assert G.rotation_angle_deg(est["R"] @ R0.T) < 1e-6
    # the point seen lands between what it measures and what the prior says, by their weights:
    # 30 samples of exp(-age / 3 s) / 0.3^2 against 3 anchors of 1/(0.02^2 + 0.06^2 * 7 s)
    ages = 7.0 - (5.0 + np.arange(30) / 15)
    W, Wp = np.exp(-ages / 3.0).sum() / 0.3 ** 2, 3 / (0.02 ** 2 + 0.06 ** 2 * 7.0)
    expected = (W * y[0] + Wp * G.apply(R0, D0, x[0])) / (W + Wp)
    assert np.allclose(G.apply(est["R"], est["d"], x[0]), expected, atol=1e-9)


def test_outliers_are_dropped(rng):
    y, x = pairs(rng, noise=0.05)
    bad = np.arange(0, 45, 9)  # 5 of 45 detections 3 mm off
    x[bad] += np.array([3.0, 0.0, -1.0])
    fit = OnlineFit(OnlineConfig(sample_sigma_mm=0.05, tau_s=100.0), (R0, D0), ANCHORS)
    for k in range(45):
        fit.add(k / 15, y[k], x[k])
    est = fit.estimate(3.0)
    assert est["n_rejected"] == 5 and centroid_error(est, R1, D1) < 0.03


def test_old_pairs_leave_the_window_and_no_detection_is_skipped(rng):
    fit = OnlineFit(OnlineConfig(window_s=1.0), (R0, D0), ANCHORS)
    y, x = pairs(rng, n=30)
    for k in range(30):
        fit.add(k / 15, y[k], x[k])
    assert not fit.add(2.0, y[0], np.full(3, np.nan))
    assert fit.estimate(2.0)["n_used"] == sum(k / 15 >= 1.0 for k in range(30))
    assert fit.estimate(10.0)["n_used"] == 0  # nothing seen: the prior alone
    assert G.rotation_angle_deg(fit.estimate(10.0)["R"] @ R0.T) < 1e-9


@pytest.mark.parametrize("field", ["window_s", "sample_sigma_mm", "outlier_k"])
def test_bad_config(field):
    with pytest.raises(ConfigError, match=field.replace("_", "-")):
        OnlineConfig(**{field: 0.0})


def test_weighted_kabsch_by_hand():
    x = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    y = x + np.array([1.0, 2.0, 3.0])
    y[0] += np.array([0.0, 0.0, 0.4])  # one pair off by 0.4 mm in z
    R, d = G.kabsch(x, y, np.array([1.0, 1e9, 1e9, 1e9]))  # ...with almost no weight
    assert np.allclose(R, np.eye(3), atol=1e-8) and np.allclose(d, [1, 2, 3], atol=1e-8)
    R, d = G.kabsch(x, y, np.ones(4))  # equal weights: the plain fit
    R2, d2 = G.kabsch(x, y)
    assert np.allclose(R, R2) and np.allclose(d, d2)


def test_recent_pairs_weigh_more(rng):
    # tau 0.5 s, and a prior too weak to matter: the transform steps 0.1 mm in z half way through
    fit = OnlineFit(OnlineConfig(sample_sigma_mm=0.05, tau_s=0.5, drift_mm_per_sqrt_s=1.0), (R0, D0), ANCHORS)
    D2 = D1 + np.array([0.0, 0.0, 0.1])
    for k, (y, x) in enumerate(zip(*pairs(rng, n=45, noise=0.01))):
        fit.add(k / 15, y + (D2 - D1 if k >= 22 else 0), x)
        fit.estimate(k / 15)
    est = fit.estimate(3.0)
    assert centroid_error(est, R1, D2) < 0.02 and centroid_error(est, R1, D1) > 0.08


def test_a_prior_already_off_is_left_behind(rng):
    # the transform drifted 0.37 mm before the first pair: every pair is beyond the gate of the
    # start estimate, so the fit starts from all of them instead of rejecting them all
    fit = OnlineFit(OnlineConfig(sample_sigma_mm=0.02, tau_s=100.0), (R0, D0), ANCHORS)
    for k, (y, x) in enumerate(zip(*pairs(rng, noise=0.01))):
        fit.add(k / 15, y, x)
        est = fit.estimate(k / 15)
    assert est["n_rejected"] == 0 and centroid_error(est, R1, D1) < 0.03


def test_covariance_weighted_fit_by_hand():
    # the cube's corners, their measured z sheared by 0.5 x (a depth error that grows across the
    # view): the isotropic fit takes the shear's rotation part, atan(0.5 / 2) = 14.04 deg about y
    # (the polar factor of [[1, 0], [0.5, 1]]); with z trusted 100x less than x, y it does not
    x_true = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
    y = G.apply(R1, D1, x_true)
    x = x_true + np.outer(0.5 * x_true[:, 0], [0, 0, 1])
    R_iso, _ = G.kabsch(x, y)
    assert G.rotation_angle_deg(R_iso.T @ R1) == pytest.approx(np.degrees(np.arctan(0.25)), abs=1e-6)
    info = np.broadcast_to(np.diag([1e4, 1e4, 1.0]), (8, 3, 3))
    R, d, cov = G.kabsch_cov(x, y, info, R_iso, D1)
    assert G.rotation_angle_deg(R.T @ R1) < 0.02 and np.linalg.norm(d - D1) < 1e-3
    # isotropic information: the weighted Kabsch minimiser itself, and the covariance of a
    # translation from n equal points is sigma^2 / n per axis
    R2, d2, cov2 = G.kabsch_cov(x, y, np.broadcast_to(np.eye(3) * 4.0, (8, 3, 3)), R0, D0)
    assert np.allclose(R2, R_iso, atol=1e-9) and np.allclose(d2, G.kabsch(x, y)[1], atol=1e-9)
    J = np.hstack([G.skew(x.mean(0)), -np.eye(3)])
    assert np.allclose(np.diag(J @ cov2 @ J.T), 0.25 / 8)


def test_triangulation_covariance_is_the_linearised_spread():
    Ps = [GEO.projection(c, 128, 96) for c in GEO.cameras]
    p = np.array([0.5, 0.3, 0.3])
    J = np.vstack([np.stack([(project(P, p + e) - project(P, p - e)) / 2e-4 for e in np.eye(3) * 1e-4], axis=1)
                   for P in Ps])  # (4, 3) px/mm by central differences
    cov = triangulation_cov(Ps, p, 0.5)
    assert np.allclose(cov, 0.25 * np.linalg.inv(J.T @ J), rtol=1e-5)
    std = np.sqrt(np.diag(cov))
    assert std[2] > 20 * std[0]  # a 5 mm baseline at 80 mm: depth is the poor axis


def test_the_anisotropic_window_keeps_depth_noise_out_of_x_y_and_the_rotation(rng):
    # tips triangulated from 0.3 px detections through the simulator's cameras (depth ~30x worse
    # than x, y): the isotropic fit lets the depth noise tilt the rotation and so move x, y; weighted
    # by each pair's own covariance it does not. Depth itself is as well known either way.
    Ps = [GEO.projection(c, 128, 96) for c in GEO.cameras]
    xy, tilt = {"iso": [], "aniso": []}, {"iso": [], "aniso": []}
    for trial in range(6):
        y, _ = pairs(rng, n=45)
        x_true = G.apply_inverse(R1, D1, y)
        meas = [triangulate(Ps, [project(P, p) + rng.normal(size=2) * 0.3 for P in Ps]) for p in x_true]
        for name in xy:
            fit = OnlineFit(OnlineConfig(sample_sigma_mm=0.6, tau_s=100.0, drift_mm_per_sqrt_s=1.0), (R0, D0), ANCHORS)
            for k in range(45):
                fit.add(k / 15, y[k], meas[k], triangulation_cov(Ps, meas[k], 0.3) if name == "aniso" else None)
            est = fit.estimate(3.0)
            e = G.apply_inverse(est["R"], est["d"], y) - x_true  # (45, 3) C0
            xy[name].append(np.sqrt((e[:, :2] ** 2).sum(1).mean()))
            tilt[name].append(G.rotation_angle_deg(est["R"].T @ R1))
    assert np.mean(xy["aniso"]) < 0.2 * np.mean(xy["iso"]) and np.mean(tilt["aniso"]) < 0.2 * np.mean(tilt["iso"])
    assert est["sigma_xyz_mm"][2] > 10 * est["sigma_xyz_mm"][0]  # the estimate knows which axis is poor
