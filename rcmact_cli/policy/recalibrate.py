"""Online RCM re-calibration: the instrument tip as a moving fiducial (beyond the paper, Sec. IV-B/V).

    fit = OnlineFit(OnlineConfig(), prior=(R0, d0), anchors=fiducials_c0, t_s=0.0)
    for t, tip_robot, uv in stream:                         # kinematics; the tip in each camera (px)
        fit.add(t, tip_robot, triangulate(Ps, uv))           # Ps: the recordings' camera matrices
        est = fit.estimate(t)                                # {"R", "d", "sigma_mm", "n_used", ...}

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

Weights (1/mm^2): a window pair 1 / sample_sigma_mm^2; an anchor 1 / (prior_sigma_mm^2 +
drift_mm_per_sqrt_s^2 * (t - t_start)). A pair whose residual exceeds outlier_k times the larger
of sample_sigma_mm and the window's robust residual scale is dropped and the fit repeated,
starting from the pairs within outlier_k sigma of the latest estimate.
What the tip detector must deliver is measured in benchmarks/online_rcm.py: stereo with the
simulator's 5 mm baseline at 80 mm resolves depth ~30x worse than x, y (benchmarks/stereo_depth.py).
"""

from __future__ import annotations

import math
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

    def __post_init__(self) -> None:
        for name in ("window_s", "tau_s", "sample_sigma_mm", "prior_sigma_mm", "outlier_k"):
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
        self.pairs: deque[tuple[float, np.ndarray, np.ndarray]] = deque()  # (t, robot, C0)
        self.last = (self.R0, self.d0, self.t_start)  # the latest estimate and its time

    def add(self, t_s: float, p_robot: np.ndarray, p_c0: np.ndarray) -> bool:
        """Add one pair; a non-finite one (no detection) is skipped. Returns whether it was kept."""
        p_robot, p_c0 = np.asarray(p_robot, float), np.asarray(p_c0, float)
        if not (np.isfinite(p_robot).all() and np.isfinite(p_c0).all()):
            return False
        self.pairs.append((float(t_s), p_robot.copy(), p_c0.copy()))
        return True

    def estimate(self, t_s: float) -> dict[str, Any]:
        """(R, d) at t_s with its uncertainty: sigma_mm, the std of the fit's translation at the
        window's centroid (1 / sqrt(sum of weights) per axis, scaled by the residual where larger).
        The prior pattern is recentred on the window's plain mean."""
        c = self.config
        while self.pairs and self.pairs[0][0] < t_s - c.window_s:
            self.pairs.popleft()
        age = max(0.0, t_s - self.t_start)
        w_prior = 1.0 / (c.prior_sigma_mm ** 2 + c.drift_mm_per_sqrt_s ** 2 * age)
        pattern = self.anchors - self.anchors.mean(0)  # (K, 3)
        x_w = np.array([p for _, _, p in self.pairs]).reshape(-1, 3)  # (n, 3) C0
        y_w = np.array([p for _, p, _ in self.pairs]).reshape(-1, 3)  # (n, 3) robot
        # Outliers are judged first against the latest estimate, with the drift since it allowed:
        # a fit that started from every pair would let a few mis-detections of millimetres set the scale.
        R_l, d_l, t_l = self.last
        gate = c.outlier_k * math.sqrt(c.sample_sigma_mm ** 2 + c.drift_mm_per_sqrt_s ** 2 * max(0.0, t_s - t_l))
        keep = (np.linalg.norm(G.residuals(R_l, d_l, x_w, y_w), axis=1) <= gate if len(x_w)
                else np.ones(0, bool))
        if keep.sum() < 0.5 * len(keep):  # the latest estimate itself is off (the transform moved
            keep[:] = True  # before the first pairs): start from every pair
        w_s = 1.0 / c.sample_sigma_mm ** 2
        recency = np.exp(-(t_s - np.array([t for t, _, _ in self.pairs])) / c.tau_s)  # (n,)
        for _ in range(3):
            x_a = pattern + (x_w[keep].mean(0) if keep.any() else self.anchors.mean(0))
            x = np.vstack([x_w[keep], x_a])
            y = np.vstack([y_w[keep], x_a @ self.R0.T + self.d0])
            w = np.concatenate([w_s * recency[keep], np.full(len(self.anchors), w_prior)])
            R, d = G.kabsch(x, y, w)
            r = np.linalg.norm(G.residuals(R, d, x_w, y_w), axis=1) if len(x_w) else np.zeros(0)
            scale = max(c.sample_sigma_mm, 1.4826 * float(np.median(r[keep]))) if keep.any() else c.sample_sigma_mm
            new = r <= c.outlier_k * scale
            if np.array_equal(new, keep):
                break
            keep = new
        self.last = (R, d, float(t_s))
        n = int(keep.sum())
        rms = float(np.sqrt(np.mean(r[keep] ** 2) / 3)) if n else 0.0  # per axis
        w_data = float(w_s * recency[keep].sum()) / max(1.0, (rms / c.sample_sigma_mm) ** 2)
        sigma = math.sqrt(1.0 / (w_data + len(self.anchors) * w_prior))
        return {"R": R, "d": d, "sigma_mm": sigma, "n_used": n, "n_rejected": len(x_w) - n,
                "prior_weight": float(w_prior * len(self.anchors) / w.sum())}
