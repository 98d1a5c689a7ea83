"""Online re-calibration as the runtime runs it (RuntimeConfig.recalibrate = "online").

    online = OnlineRecalibration(OnlineConfig(), Ps, rcm_robot, half_length_mm, start, anchors, t_s=0.0)
    online.observe(t_frame, qpos_robot, {cam: image})    # views exposed at t_frame, with the kinematics then
    est = online.update(t_now)                            # the current (R, d) in P's frame, and its sigma
    policy.set_transform(online.policy_transform(base))   # the policy's targets follow the estimate

Each frame is held until `delay_s` (the camera latency) has passed since its exposure, as on
the rig, then the tip detector (policy/tipdetect.py, hinted by the kinematics through the latest
estimate) finds the jaws' distal end in it; once every camera has a detection less than
`max_gap_s` old, the point triangulated through the recordings' P (each moved by the tool's
motion since its frame), its covariance for the detector's pixel error, and the same point from
the kinematics (robot frame) are one pair of the window fit (policy/recalibrate.OnlineFit).

The estimate is the transform from the frame of P (the phantom model's C0) to the robot. The
policy's own transform maps its training frame (the run's C0 reference) instead; the two differ
by a fixed transform the episode start fixes, so the policy's current transform is
T_est o T_start^-1 o T_policy,start.
"""

from __future__ import annotations

from typing import Any, Mapping

import h5py
import numpy as np

from rcmact_cli.core import formats as F
from rcmact_cli.core import geometry as G
from rcmact_cli.policy.recalibrate import OnlineConfig, OnlineFit, triangulate, triangulation_cov
from rcmact_cli.policy.tipdetect import DetectorConfig, detect_tip, hint, jaw_end, shaft_axis

TRANSFORM_COLUMNS = ("t_ns", "R", "d", "sigma_mm", "n_used", "n_rejected", "R_true", "d_true", "tip")


class OnlineRecalibration:
    """The tip detector and the window fit, fed frame pairs and asked for the current transform."""

    def __init__(self, config: OnlineConfig, Ps: Mapping[str, np.ndarray], rcm_robot: np.ndarray,
                 half_length_mm: float, start: tuple[np.ndarray, np.ndarray], anchors: np.ndarray,
                 t_s: float = 0.0, delay_s: float = 0.0, max_gap_s: float = 0.05,
                 detector: DetectorConfig = DetectorConfig()):
        self.config = config
        self.Ps = {c: np.asarray(P, float) for c, P in Ps.items()}
        self.rcm_robot = np.asarray(rcm_robot, float)
        self.half_length_mm = float(half_length_mm)
        self.start = (np.asarray(start[0], float), np.asarray(start[1], float))
        self.fit = OnlineFit(config, self.start, anchors, t_s)
        self.delay_s, self.max_gap_s = float(delay_s), float(max_gap_s)
        self.detector = detector
        self.pending: list[tuple[float, str, np.ndarray, np.ndarray]] = []  # (t, cam, qpos, image)
        self.latest: dict[str, tuple[float, np.ndarray, np.ndarray]] = {}  # cam -> (t, jaw end robot, uv)
        self.current = {"R": self.start[0], "d": self.start[1], "sigma_xyz_mm": np.zeros(3),
                        "n_used": 0, "n_rejected": 0}
        self.n_frames = self.n_found = self.n_pairs = 0

    def observe(self, t_s: float, qpos_robot: np.ndarray, images: Mapping[str, np.ndarray]) -> None:
        """Frames of one or more cameras exposed at t_s (s), with the robot-frame state qpos (5,) then."""
        for c, im in images.items():
            if c in self.Ps:
                self.pending.append((float(t_s), c, np.asarray(qpos_robot, float)[:3].copy(), im))

    def _detect(self, t_s: float, cam: str, tip_robot: np.ndarray, image: np.ndarray) -> None:
        """Find the jaws' end in one frame; pair it with the other cameras' latest frames."""
        R, d, _ = self.fit.last
        point = jaw_end(tip_robot, self.rcm_robot, self.half_length_mm)
        uv = detect_tip(image, *hint(self.Ps[cam], R, d, point, shaft_axis(tip_robot, self.rcm_robot)),
                        self.detector)
        self.n_frames += 1
        if not np.isfinite(uv).all():
            return
        self.n_found += 1
        self.latest[cam] = (t_s, point, uv)
        if len(self.latest) < len(self.Ps) or any(t_s - t > self.max_gap_s for t, _, _ in self.latest.values()):
            return
        # Unsynchronised cameras see the tool at different instants: each camera's P is moved by the
        # tool's motion since its frame (kinematics, mapped into C0 with the latest estimate), so that
        # all views triangulate the point where it is now.
        Ps = [moved_camera(self.Ps[c], (point - p_c) @ R) for c, (_, p_c, _) in self.latest.items()]  # R^T (now - then)
        uvs = [uv_c for _, _, uv_c in self.latest.values()]
        self.latest = {}
        p = triangulate(Ps, uvs)
        if np.isfinite(p).all():
            px = self.config.detector_px * image.shape[1] / 128.0
            self.n_pairs += self.fit.add(t_s, point, p, triangulation_cov(Ps, p, px))

    def update(self, t_s: float) -> dict[str, Any]:
        """Detect in the frames that have arrived by t_s (exposure + delay_s), fit; the estimate
        (OnlineFit.estimate)."""
        due = t_s - self.delay_s + 1e-9
        ready = sorted((e for e in self.pending if e[0] <= due), key=lambda e: e[0])
        self.pending = [e for e in self.pending if e[0] > due]
        for t, cam, tip, image in ready:
            self._detect(t, cam, tip, image)
        self.current = self.fit.estimate(t_s)
        return self.current

    def policy_transform(self, base: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """The policy's transform now: its episode-start `base` moved as the estimate moved since the start."""
        R0i, d0i = G.inverse(*self.start)
        return G.compose(*G.compose(self.current["R"], self.current["d"], R0i, d0i), *base)


def moved_camera(P: np.ndarray, shift: np.ndarray) -> np.ndarray:
    """The camera P (3, 4) that sees a point X as P saw X - shift: P with its last column less
    P[:, :3] shift, for a frame taken before the point moved by shift (3,) (C0, mm)."""
    out = np.array(P, dtype=np.float64)
    out[:, 3] -= out[:, :3] @ np.asarray(shift, float)
    return out


def write_transform(f: h5py.File, rows: Mapping[str, np.ndarray], attrs: Mapping[str, Any]) -> None:
    """/runtime/transform of an open rollout file: one row per control period (docs/formats.md)."""
    grp = f.create_group(F.RUNTIME_TRANSFORM)
    n = len(rows["t_ns"])
    shapes = {"R": (n, 3, 3), "R_true": (n, 3, 3), "d": (n, 3), "d_true": (n, 3), "sigma_mm": (n, 3), "tip": (n, 3)}
    for k in TRANSFORM_COLUMNS:
        dtype = np.int64 if k in ("t_ns", "n_used", "n_rejected") else np.float64
        grp.create_dataset(k, data=np.asarray(rows[k], dtype).reshape(shapes.get(k, (n,))), track_times=False)
    for k, v in attrs.items():
        grp.attrs[k] = v


def read_transform(f: h5py.File) -> dict[str, Any] | None:
    """/runtime/transform of an open file as arrays and attrs; None where re-calibration was off."""
    if F.RUNTIME_TRANSFORM not in f:
        return None
    grp = f[F.RUNTIME_TRANSFORM]
    out: dict[str, Any] = {k: grp[k][()] for k in TRANSFORM_COLUMNS}
    out.update({k: (F.attr_str(v) if isinstance(v, (bytes, str)) else v) for k, v in grp.attrs.items()})
    return out


def tip_error(rows: Mapping[str, np.ndarray], R: np.ndarray | None = None, d: np.ndarray | None = None) -> np.ndarray:
    """(n, 3) mm, C0: where each row's estimate (or the one transform R, d) maps the row's
    kinematic tip, minus where its true transform does."""
    tip = np.asarray(rows["tip"], float)
    R_est = rows["R"] if R is None else np.broadcast_to(R, rows["R"].shape)
    d_est = rows["d"] if d is None else np.broadcast_to(d, rows["d"].shape)
    est = np.einsum("nji,nj->ni", R_est, tip - d_est)  # R^T (p - d)
    true = np.einsum("nji,nj->ni", rows["R_true"], tip - rows["d_true"])
    return est - true


def summary(rows: Mapping[str, np.ndarray], points: int = 100) -> dict[str, Any]:
    """A trial's tracking in numbers: the RMS tip-position error of the online estimate and of the
    episode-start fit (the first row's estimate: no pair has been fitted then), and a series of at
    most `points` rows for the report's figure (t_s from the first row, mm)."""
    n = len(rows["t_ns"])
    if not n:
        return {"tip_error_rms_mm": None, "start_error_rms_mm": None, "series": None}
    e, e0 = tip_error(rows), tip_error(rows, rows["R"][0], rows["d"][0])
    take = np.unique(np.linspace(0, n - 1, min(n, points)).round().astype(int))
    t = (np.asarray(rows["t_ns"]) - rows["t_ns"][0]) / 1e9
    return {"tip_error_rms_mm": float(np.sqrt((e ** 2).sum(1).mean())),
            "start_error_rms_mm": float(np.sqrt((e0 ** 2).sum(1).mean())),
            "series": {"t_s": t[take].tolist(), "error_mm": np.linalg.norm(e[take], axis=1).tolist(),
                       "start_error_mm": np.linalg.norm(e0[take], axis=1).tolist(),
                       "sigma_mm": np.linalg.norm(np.asarray(rows["sigma_mm"])[take], axis=1).tolist(),
                       "d": np.asarray(rows["d"])[take].tolist(), "d_true": np.asarray(rows["d_true"])[take].tolist()}}
