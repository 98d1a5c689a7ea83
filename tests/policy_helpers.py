"""Synthetic synced/calibrated episodes for the policy and train tests.

Each episode has a dark "ring" blob at a random place in a grey scene, seen by two cameras
(the right view shifted by a disparity); the tool moves from a random start toward the
ring's position in mm, closes the gripper there, then lifts. So the actions depend on the
images, as in the real task, and a policy can only fit them by looking.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Sequence

import numpy as np

from rcmact_cli.core import formats as F
from rcmact_cli.policy.configuration import PolicyConfig

TINY = PolicyConfig(chunk=8, image_width=32, image_height=24, backbone_width=8, backbone_stride=8,
                    dim_model=32, n_heads=2, dim_feedforward=64, n_encoder_layers=1, n_decoder_layers=2,
                    n_vae_layers=1, latent_dim=8, batch_size=8, warmup_steps=2)


def make_episode(path: Path, rng: np.random.Generator, episode_id: str, rows: int = 40, hw=(24, 32),
                 fmt: str = F.CALIBRATED_FORMAT, cameras: Sequence[str] = ("left", "right"),
                 task_start: int = 4, rate_hz: float = 15.0, resampled: bool = True, dim: int = 5,
                 ring_px: float = 2.0, tip_px: float = 0.0) -> Path:
    """One episode; `ring_px` is the ring's outer radius in pixels (an annulus from 2.5 px up);
    `tip_px` > 0 draws the tool tip too, a bright disc of that radius where q places it."""
    h, w = hw
    ring = rng.uniform([0.2, 0.2], [0.8, 0.8])  # (u, v) in image fractions
    target = np.array([ring[0] * 10.0, ring[1] * 8.0, 2.0])  # mm
    start = rng.uniform([0, 0, 5], [10, 8, 7])
    s = np.clip(np.linspace(-0.1, 1.3, rows), 0, 1)[:, None]
    pos = start + (target - start) * s  # (T, 3) mm
    q = np.zeros((rows, dim))
    q[:, :3] = pos
    q[:, 3] = 0.1 * np.arange(rows) / rows
    if dim > 4:
        q[:, 4] = (s[:, 0] >= 1).astype(float)
    action = np.concatenate([q[1:], q[-1:]], axis=0)  # next state as target
    yy, xx = np.mgrid[0:h, 0:w]
    images = {}
    for c, cam in enumerate(cameras):
        cx, cy = ring[0] * w + (w / 16 if c else 0), ring[1] * h
        r2 = (xx - cx) ** 2 + (yy - cy) ** 2
        blob = (r2 < ring_px ** 2) & ((r2 >= (ring_px / 2) ** 2) if ring_px >= 2.5 else True)
        base = np.full((rows, h, w, 3), 170, np.uint8)
        base[:, blob] = 20
        if tip_px > 0:
            for t in range(rows):
                tx, ty = pos[t, 0] / 10.0 * w + (w / 16 if c else 0), pos[t, 1] / 8.0 * h
                base[t, (xx - tx) ** 2 + (yy - ty) ** 2 < tip_px ** 2] = 250
        base += rng.integers(0, 8, base.shape, dtype=np.uint8)
        images[cam] = base
    prov = F.Provenance(format=fmt, stage="test", config={}, inputs=[])
    with F.create_h5(path, prov) as f:
        f.attrs[F.A_EPISODE_ID] = episode_id
        f.attrs[F.A_LENGTH_UNIT] = "mm"
        f.attrs[F.A_RATE_HZ] = rate_hz
        f.attrs[F.A_RESAMPLED] = resampled
        f.attrs[F.A_CAMERAS] = json.dumps(list(cameras))
        f.attrs[F.A_TASK_START] = task_start
        f.create_dataset(F.S_T_NS, data=(np.arange(rows) * 1e9 / rate_hz).astype(np.int64))
        f.create_dataset(F.S_QPOS, data=q)
        f.create_dataset(F.S_ACTION, data=action)
        for cam, im in images.items():
            f.create_dataset(F.image_key(cam), data=im, chunks=(1, h, w, 3))
    return path


def make_episodes(directory: Path, n: int = 4, seed: int = 0, **kw) -> Path:
    """n episodes in a complete folder (with the manifest sync or calibrate would write)."""
    directory.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    for i in range(n):
        make_episode(directory / f"ep_{i:03d}.h5", rng, f"ep_{i:03d}", **kw)
    return seal_episodes(directory, kw.get("fmt", F.CALIBRATED_FORMAT))


def seal_episodes(directory: Path, fmt: str = F.CALIBRATED_FORMAT) -> Path:
    """Write the folder manifest over the episode files there now."""
    from rcmact_cli.core import folders as FD

    if fmt == F.CALIBRATED_FORMAT:
        c0 = F.c0_record({1: np.zeros(3), 2: np.array([4.0, 0, 0]), 3: np.array([0, 4.0, 0])}, "test", "reference")
        FD.write_manifest(directory, "calibrate", {"fiducials": 3}, [], c0=c0)
    else:
        FD.write_manifest(directory, "sync", {}, [])
    return directory


def tiny_weights(episodes: Path, out: Path, steps: int = 3, **policy_changes) -> dict:
    """Train TINY (with `policy_changes`) for a few steps on `episodes`; the last state dict."""
    import dataclasses

    from rcmact_cli.policy.checkpoint import load_checkpoint
    from rcmact_cli.stages import train as T

    scene = str(policy_changes.pop("shift_scene", "auto"))  # a setting of train, resolved into the policy
    T.run(T.TrainConfig(episodes=episodes, out=out, policy=dataclasses.replace(TINY, **policy_changes),
                        steps=steps, val_fraction=0, shift_scene=scene))
    return load_checkpoint(out / "checkpoints" / "last.pt")["model"]
