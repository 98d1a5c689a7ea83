"""Online RCM re-calibration: the instrument tip as a moving fiducial (beyond the paper, Sec. IV-B/V).

    fit = OnlineFit(OnlineConfig(), prior=(R0, d0), anchors=fiducials_c0, t_s=0.0)
    for t, tip_robot, uv in stream:                         # kinematics; the tip in each camera (px)
        p = triangulate(Ps, uv)                              # Ps: the recordings' camera matrices
        fit.add(t, tip_robot, p, triangulation_cov(Ps, p, px))
        est = fit.estimate(t)                                # {"R", "d", "sigma_mm", "sigma_xyz_mm", ...}

The paper fits (R, d), p_robot = R p_C0 + d, once from the fiducial touches at the episode's
start, and names mid-episode drift it cannot correct. Here every control period adds a pair:
the tip in the robot frame (forward kinematics) and the same tip in C0 (triangulated from both
microscope views). The fit over a sliding window is calibrate's rigid fit, weighted, with
outliers rejected, and with a prior from the episode-start fit: the fiducial pattern, recentred
on the window's points, enters as pseudo-pairs (x, R0 x + d0) whose weight falls as the drift
the prior cannot know accumulates. A short or degenerate window (the tool still, or moving on a
line) so keeps the start fit's rotation instead of swinging; recentred, the pattern has no lever
arm through which a translation drift would be taken for a rotation (at the fiducial sites
themselves, 10 mm away, a 0.3 mm shift seen at one point turns the fit by ~0.5 deg).

Weights: a window pair the inverse of its C0 covariance (`triangulation_cov` for the detector's
pixel error, plus floor_sigma_mm^2 I; sample_sigma_mm^2 I where none is given) times its recency
exp(-age / tau_s); an anchor 1 / (prior_sigma_mm^2 + drift_mm_per_sqrt_s^2 * (t - t_start)) in
every axis. Stereo with the simulator's 5 mm baseline at 80 mm resolves depth ~30x worse than
x, y (benchmarks/stereo_depth.py): weighted by its covariance, a pair's depth counts for what it
is worth and its noise stays out of x, y and the rotation (core.geometry.kabsch_cov). A pair
more than outlier_k Mahalanobis units (times the window's robust residual scale) off is
dropped and the fit repeated, starting from the pairs within outlier_k of the latest estimate.
What the tip detector delivers and what the fit then achieves is measured in
benchmarks/tip_detector.py and benchmarks/online_rcm.py (docs/safety.md).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from rcmact_cli.core import geometry as G
from rcmact_cli.core.config import doc
from rcmact_cli.core.errors import ConfigError


def triangulate(Ps: Sequence[np.ndarray], uvs: Sequence[np.ndarray]) -> np.ndarray:
    """The C0 point (3,) seen at pixel uv_k (u right, v down) by camera P_k (3, 4): linear DLT
    (Hartley & Zisserman, Sec. 12.2), NaN where fewer than two views are finite."""
    rows = []
    for P, uv in zip(Ps, uvs):
        P, uv = np.asarray(P, float), np.asarray(uv, float)
        if np.isfinite(uv).all():
            rows += [uv[0] * P[2] - P[0], uv[1] * P[2] - P[1]]
    if len(rows) < 4:
        return np.full(3, np.nan)
    _, _, Vt = np.linalg.svd(np.asarray(rows))  # (2V, 4)
    X = Vt[-1]
    return X[:3] / X[3]


def project(P: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Pixel (u, v) of C0 point p (3,) through camera P (3, 4)."""
    h = np.asarray(P, float) @ np.append(np.asarray(p, float), 1.0)
    return h[:2] / h[2]


def projection_jacobian(P: np.ndarray, p: np.ndarray) -> np.ndarray:
    """d(u, v)/dp (2, 3) of camera P (3, 4) at C0 point p (px/mm)."""
    P, p = np.asarray(P, float), np.asarray(p, float)
    h = P @ np.append(p, 1.0)
    return (P[:2, :3] * h[2] - np.outer(h[:2], P[2, :3])) / h[2] ** 2


def triangulation_cov(Ps: Sequence[np.ndarray], p: np.ndarray, px: float) -> np.ndarray:
    """Covariance (3, 3) in mm^2 of the point p triangulated from cameras Ps with independent
    N(0, px^2) errors per pixel coordinate: px^2 (J^T J)^-1, J the stacked projection Jacobians
    (linearised least squares; with the simulator's 5 mm baseline its depth variance is ~1000x
    its x, y variance, benchmarks/stereo_depth.py)."""
    J = np.vstack([projection_jacobian(P, p) for P in Ps])  # (2V, 3)
    return px ** 2 * np.linalg.inv(J.T @ J)


@dataclass(frozen=True)
class OnlineConfig:
    """The sliding-window fit (mm, s)."""

    window_s: float = doc(3.0, "Pairs older than this are dropped (s).")
    tau_s: float = doc(3.0, "A pair's weight falls as exp(-age / tau_s) (s): newer pairs see the drifted "
                            "transform, older ones average noise (under --drift with a 0.1 px stand-in "
                            "detector: 0.148 mm RMS at 3 s, 0.155 at 1.5 s, 0.198 at 0.5 s).")
    sample_sigma_mm: float = doc(0.3, "Position error of one triangulated tip (mm; its weight is 1/sigma^2).")
    prior_sigma_mm: float = doc(0.02, "Error of the episode-start fit at the anchors (mm).")
    drift_mm_per_sqrt_s: float = doc(0.06, "Random-walk rate of the drift the prior cannot follow (mm/sqrt(s)).")
    outlier_k: float = doc(3.0, "Drop pairs whose residual exceeds k times the residual scale.")
    detector_px: float = doc(0.6, "Pixel error per image coordinate of the tip detector at 128 px wide, scaled "
                                  "with the width: each pair's covariance (benchmarks/tip_detector.py: the "
                                  "grey detector's error is 0.6 px RMS per coordinate on the paper rig).")
    floor_sigma_mm: float = doc(0.01, "Error added in quadrature to a pair given with its own covariance (mm): "
                                      "the kinematics, and a bound on how far any one detection is trusted.")

    def __post_init__(self) -> None:
        for name in ("window_s", "tau_s", "sample_sigma_mm", "prior_sigma_mm", "outlier_k", "floor_sigma_mm",
                     "detector_px"):
            if not getattr(self, name) > 0:
                raise ConfigError(name, getattr(self, name), "must be positive")
        if not self.drift_mm_per_sqrt_s >= 0:
            raise ConfigError("drift_mm_per_sqrt_s", self.drift_mm_per_sqrt_s, "must be >= 0")


class OnlineFit:
    """The current (R, d) from a sliding window of (robot, C0) tip pairs and the episode-start prior."""

    def __init__(self, config: OnlineConfig, prior: tuple[np.ndarray, np.ndarray], anchors: np.ndarray,
                 t_s: float = 0.0):
        self.config = config
        self.R0 = np.asarray(prior[0], float).reshape(3, 3)
        self.d0 = np.asarray(prior[1], float).reshape(3)
        self.anchors = np.asarray(anchors, float).reshape(-1, 3)  # (K, 3) C0
        self.t_start = float(t_s)
        self.pairs: deque[tuple[float, np.ndarray, np.ndarray, np.ndarray]] = deque()  # (t, robot, C0, cov)
        self.last = (self.R0, self.d0, self.t_start)  # the latest estimate and its time

    def add(self, t_s: float, p_robot: np.ndarray, p_c0: np.ndarray, cov: np.ndarray | None = None) -> bool:
        """Add one pair; `cov` (3, 3) is the C0 point's error covariance (mm^2; `triangulation_cov`),
        None = sample_sigma_mm in every axis. A non-finite pair (no detection) is skipped.
        Returns whether it was kept."""
        p_robot, p_c0 = np.asarray(p_robot, float), np.asarray(p_c0, float)
        if not (np.isfinite(p_robot).all() and np.isfinite(p_c0).all()):
            return False
        c = self.config
        cov = (np.eye(3) * c.sample_sigma_mm ** 2 if cov is None
               else np.asarray(cov, float).reshape(3, 3) + np.eye(3) * c.floor_sigma_mm ** 2)
        if not np.isfinite(cov).all():
            return False
        self.pairs.append((float(t_s), p_robot.copy(), p_c0.copy(), cov))
        return True

    def estimate(self, t_s: float) -> dict[str, Any]:
        """(R, d) at t_s with its uncertainty at the window's centroid: sigma_xyz_mm (3,), the std
        per C0 axis of where the estimate maps the tip, sigma_mm their RMS (scaled by the residual
        where it exceeds the pairs' own errors). The prior pattern is recentred on the window's
        plain mean.

        The fit minimises sum_i e_i^T W_i e_i over the window and the anchors, e_i the pair's
        residual in C0 and W_i its inverse covariance times its recency weight: with covariances
        from `triangulation_cov` the poorly seen depth axis counts for what it is worth, where an
        isotropic weight lets its noise into every axis (core.geometry.kabsch_cov, started from
        the weighted Kabsch fit)."""
        c = self.config
        while self.pairs and self.pairs[0][0] < t_s - c.window_s:
            self.pairs.popleft()
        age = max(0.0, t_s - self.t_start)
        w_prior = 1.0 / (c.prior_sigma_mm ** 2 + c.drift_mm_per_sqrt_s ** 2 * age)
        pattern = self.anchors - self.anchors.mean(0)  # (K, 3)
        n_all = len(self.pairs)
        x_w = np.array([p for _, _, p, _ in self.pairs]).reshape(-1, 3)  # (n, 3) C0
        y_w = np.array([p for _, p, _, _ in self.pairs]).reshape(-1, 3)  # (n, 3) robot
        cov_w = np.array([s for _, _, _, s in self.pairs]).reshape(-1, 3, 3)  # (n, 3, 3) mm^2
        # Outliers are judged first against the latest estimate, with the drift since it allowed:
        # a fit that started from every pair would let a few mis-detections of millimetres set the scale.
        R_l, d_l, t_l = self.last
        grown = cov_w + np.eye(3) * c.drift_mm_per_sqrt_s ** 2 * max(0.0, t_s - t_l)
        keep = (mahalanobis(G.apply_inverse(R_l, d_l, y_w) - x_w, grown) <= c.outlier_k if n_all
                else np.ones(0, bool))
        if keep.sum() < 0.5 * len(keep):  # the latest estimate itself is off (the transform moved
            keep[:] = True  # before the first pairs): start from every pair
        info_w = np.linalg.inv(cov_w) if n_all else np.zeros((0, 3, 3))  # (n, 3, 3)
        recency = np.exp(-(t_s - np.array([t for t, _, _, _ in self.pairs])) / c.tau_s)  # (n,)
        w_iso = recency / np.trace(cov_w, axis1=1, axis2=2) * 3 if n_all else np.zeros(0)  # Kabsch start
        for _ in range(3):
            x_a = pattern + (x_w[keep].mean(0) if keep.any() else self.anchors.mean(0))
            x = np.vstack([x_w[keep], x_a])
            y = np.vstack([y_w[keep], x_a @ self.R0.T + self.d0])
            R, d = G.kabsch(x, y, np.concatenate([w_iso[keep], np.full(len(self.anchors), w_prior)]))
            info = np.concatenate([info_w[keep] * recency[keep, None, None],
                                   np.broadcast_to(np.eye(3) * w_prior, (len(x_a), 3, 3))])
            R, d, _ = G.kabsch_cov(x, y, info, R, d)
            m = mahalanobis(G.apply_inverse(R, d, y_w) - x_w, cov_w) if n_all else np.zeros(0)
            scale = max(1.0, 1.4826 * float(np.median(m[keep]))) if keep.any() else 1.0
            new = m <= c.outlier_k * scale
            if np.array_equal(new, keep):
                break
            keep = new
        self.last = (R, d, float(t_s))
        n = int(keep.sum())
        # The data's information, deflated where the residuals exceed the pairs' own errors (the
        # drift within the window), with the anchors' at full weight: the covariance of the fit.
        chi = float(np.mean(m[keep] ** 2) / 3) if n else 1.0
        centre = x_w[keep].mean(0) if n else self.anchors.mean(0)
        x_a = pattern + centre
        info = np.concatenate([info_w[keep] * recency[keep, None, None] / max(1.0, chi),
                               np.broadcast_to(np.eye(3) * w_prior, (len(x_a), 3, 3))])
        _, _, cov6 = G.kabsch_cov(np.vstack([x_w[keep], x_a]), np.vstack([y_w[keep], x_a @ self.R0.T + self.d0]),
                                  info, R, d, steps=1)
        J = np.hstack([G.skew(centre), -np.eye(3)])  # (3, 6): the mapped centre's change per step
        sigma_xyz = np.sqrt(np.diag(J @ cov6 @ J.T))
        w_total = float(np.trace(info[:n], axis1=1, axis2=2).sum()) + 3 * len(self.anchors) * w_prior
        return {"R": R, "d": d, "sigma_mm": float(np.sqrt(np.mean(sigma_xyz ** 2))), "sigma_xyz_mm": sigma_xyz,
                "n_used": n, "n_rejected": n_all - n,
                "prior_weight": float(3 * len(self.anchors) * w_prior / w_total)}


def mahalanobis(e: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """sqrt(e_i^T cov_i^-1 e_i) (n,) of residuals e (n, 3) with covariances cov (n, 3, 3)."""
    e = np.asarray(e, float).reshape(-1, 3)
    if not len(e):
        return np.zeros(0)
    return np.sqrt(np.einsum("ni,ni->n", e, np.linalg.solve(cov, e[..., None])[..., 0]))
