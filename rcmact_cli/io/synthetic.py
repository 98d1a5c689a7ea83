"""A small deterministic generator of raw episodes (rcmact-raw), for tests and benchmarks.

It is not the simulator: trajectories are smooth curves and frames are flat images with a
moving disc, so files are cheap to make at any size. Everything is in the robot frame,
p_robot = R p_C0 + d, with (R, d) drawn per episode.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import h5py
import numpy as np

from rcmact_cli.core import formats as F
from rcmact_cli.core import geometry as G

# Fiducial dimples in C0 (mm): three non-collinear points on the inner wall.
REFERENCE_FIDUCIALS = {1: np.array([-6.0, -4.0, 3.0]), 2: np.array([6.5, -3.0, 2.5]),
                       3: np.array([0.5, 7.0, 3.5])}


# [R | t] of a camera 50 mm above the C0 floor looking straight down, image x = C0 x, image
# down = C0 -y (the simulated microscope's axes): P = K @ OVERHEAD_CAMERA.
OVERHEAD_CAMERA = np.array([[1.0, 0, 0, 0], [0, -1.0, 0, 0], [0, 0, -1.0, 50.0]])


@dataclass(frozen=True)
class SyntheticSpec:
    duration_s: float = 4.0
    proprio_hz: float = 60.0
    camera_hz: float = 30.0
    width: int = 32
    height: int = 24
    encoding: str | None = "jpeg"  # None: raw uint8 frames
    drop_prob: float = 0.02
    jitter_ms: float = 1.5
    with_command: bool = True
    offset_mm: float = 1.0
    offset_deg: float = 3.0
    fiducial_noise_mm: float = 0.01


def _stamps(rng: np.random.Generator, t0_ns: int, hz: float, duration_s: float,
            jitter_ms: float, drop_prob: float) -> np.ndarray:
    n = int(duration_s * hz)
    t = t0_ns + (np.arange(n) * 1e9 / hz + rng.normal(0, jitter_ms * 1e6, n)).astype(np.int64)
    t = np.maximum.accumulate(t)
    t[1:] = np.maximum(t[1:], t[:-1] + 1)  # strictly increasing
    keep = rng.random(n) >= drop_prob
    keep[0] = keep[-1] = True
    return t[keep]


def trajectory_c0(t_s: np.ndarray) -> np.ndarray:
    """A smooth (T, 5) state trajectory in C0: a loop over the floor, roll sweep, one grasp."""
    x = 3.0 * np.sin(0.8 * t_s)
    y = 2.0 * np.sin(1.1 * t_s + 0.3)
    z = 1.5 + 0.8 * np.cos(0.6 * t_s)
    theta = 0.4 * t_s  # keeps increasing: exercises unwrapping
    theta = np.angle(np.exp(1j * theta))  # recorded wrapped to (-pi, pi]
    grip = (t_s > t_s.max() * 0.5).astype(np.float64)
    return np.stack([x, y, z, theta, grip], axis=1)


def make_frame(t_s: float, w: int, h: int, cam_shift: float) -> np.ndarray:
    img = np.full((h, w, 3), (200, 170, 150), np.uint8)
    cx = int(w / 2 + w / 4 * np.sin(0.8 * t_s) + cam_shift)
    cy = int(h / 2 + h / 4 * np.sin(1.1 * t_s))
    cv2.circle(img, (cx, cy), max(2, w // 10), (20, 20, 20), -1)
    return img


def write_synthetic_episode(path: str | Path, rng: np.random.Generator, episode: str = "ep000",
                            spec: SyntheticSpec = SyntheticSpec()) -> dict:
    """Write one raw episode; returns the true (R, d) and the C0 fiducials."""
    R = G.random_rotation(rng, spec.offset_deg)
    d = rng.normal(size=3)
    d *= spec.offset_mm / np.linalg.norm(d)
    t0 = 1_700_000_000_000_000_000 + int(rng.integers(0, 10**9))
    with h5py.File(path, "w") as f:
        f.attrs[F.A_FORMAT] = F.RAW_FORMAT
        f.attrs[F.A_VERSION] = F.FORMAT_VERSION
        f.attrs[F.A_EPISODE_ID] = episode
        f.attrs[F.A_LENGTH_UNIT] = F.LENGTH_UNIT
        f.attrs[F.A_MOTION_SCALE] = 1 / 30
        f.attrs[F.A_SOURCE] = "synthetic"
        tp = _stamps(rng, t0, spec.proprio_hz, spec.duration_s, spec.jitter_ms, 0.0)
        q = trajectory_c0((tp - t0) / 1e9)
        q[:, :3] = G.apply(R, d, q[:, :3])
        f[f"{F.PROPRIO}/{F.T_NS}"] = tp
        f[f"{F.PROPRIO}/{F.Q}"] = q
        if spec.with_command:
            tc = tp + 2_000_000
            qc = trajectory_c0((tc - t0) / 1e9 + 1 / spec.proprio_hz)
            qc[:, :3] = G.apply(R, d, qc[:, :3])
            f[f"{F.COMMAND}/{F.T_NS}"] = tc
            f[f"{F.COMMAND}/{F.Q}"] = qc
        for i, cam in enumerate(F.CAMERAS):
            tc = _stamps(rng, t0 + int(5e6 * (i + 1)), spec.camera_hz, spec.duration_s,
                         spec.jitter_ms, spec.drop_prob)
            g = f.create_group(f"{F.CAMERA}/{cam}")
            K = np.array([[100.0, 0, spec.width / 2], [0, 100.0, spec.height / 2], [0, 0, 1]])
            g.attrs[F.A_K] = K
            g.attrs[F.A_P] = K @ OVERHEAD_CAMERA
            g[F.T_NS] = tc
            frames = [make_frame((t - t0) / 1e9, spec.width, spec.height, 2 * i) for t in tc]
            if spec.encoding is None:
                g.create_dataset(F.FRAMES, data=np.stack(frames), chunks=(1, spec.height, spec.width, 3))
            else:
                ext = ".jpg" if spec.encoding == "jpeg" else ".png"
                ds = g.create_dataset(F.FRAMES, (len(tc),), dtype=h5py.vlen_dtype(np.uint8))
                for j, img in enumerate(frames):
                    ok, buf = cv2.imencode(ext, cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
                    ds[j] = buf.ravel()
                ds.attrs[F.A_ENCODING] = spec.encoding
        ids = np.array(sorted(REFERENCE_FIDUCIALS), dtype=np.int64)
        ref = np.stack([REFERENCE_FIDUCIALS[i] for i in ids])
        meas = G.apply(R, d, ref) + rng.normal(0, spec.fiducial_noise_mm, ref.shape)
        f[F.FID_IDS] = ids
        f[F.FID_P] = meas
        f[F.FID_T] = tp[0] + np.array([1, 2, 3], dtype=np.int64) * 100_000_000
        f[F.PHANTOM_REF] = ref
    return {"R": R, "d": d, "ref": ref}
