"""Shared fixtures: synthetic raw episodes built on the fly (nothing is downloaded)."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from rcmact_cli.io.synthetic import SyntheticSpec, write_synthetic_episode  # noqa: E402


def make_raw_dir(root: Path, n: int = 3, spec: SyntheticSpec = SyntheticSpec(), seed: int = 0) -> Path:
    raw = root / "raw"
    raw.mkdir(parents=True, exist_ok=True)
    for i in range(n):
        write_synthetic_episode(raw / f"ep{i:03d}.h5", np.random.default_rng([seed, i]),
                                f"ep{i:03d}", spec)
    return raw


@pytest.fixture
def raw_dir(tmp_path: Path) -> Path:
    """Three small synthetic raw episodes (JPEG frames, commands, dropped frames)."""
    return make_raw_dir(tmp_path)


def reseal(folder: Path) -> None:
    """Rewrite a folder's manifest over its files as they are now: a hand-edited folder that the
    manifest check accepts, so a test reaches the check behind it."""
    import json

    from rcmact_cli.core import folders as FD
    from rcmact_cli.core import runs as RN

    m = json.loads((folder / "manifest.json").read_text())
    keep = {k: v for k, v in m.items() if k not in ("format", "format_version", "stage", "rcmact_version",
                                                   "config", "inputs", "files")}
    ignore = {RN.TRAIN_STAGE: RN.RUN_EXTRAS, RN.ROLLOUT_STAGE: (RN.FAILURES_FILE,)}.get(m["stage"], ())
    FD.write_manifest(folder, m["stage"], m["config"], m["inputs"], ignore, **keep)


@pytest.fixture(scope="package")  # built once for the whole tests directory
def sim_run(tmp_path_factory) -> Path:
    """A tiny policy trained for two steps on two short simulated demos (the whole chain, real
    files): ROOT/run, and ROOT/rollouts with one closed-loop trial of it (64x48 frames)."""
    import dataclasses

    from rcmact_cli.stages import calibrate, ingest, rollout, simulate, sync, train
    from tests.policy_helpers import TINY

    root = tmp_path_factory.mktemp("sim_run")
    simulate.run(simulate.DemosConfig(out=root / "raw", episodes=2, seed=7, image_width=32, image_height=24,
                                      camera_hz=10.0))
    ingest.run(ingest.IngestConfig(inputs=(root / "raw",), out=root / "ing", strict=True))
    sync.run(sync.SyncConfig(episodes=root / "ing", out=root / "syn", rate=10.0))
    calibrate.run(calibrate.CalibrateConfig(episodes=root / "syn", out=root / "cal"))
    train.run(train.TrainConfig(episodes=root / "cal", out=root / "run", policy=dataclasses.replace(TINY, chunk=6),
                                steps=2, val_fraction=0))
    rollout.run(rollout.RolloutConfig(run=root / "run", out=root / "rollouts", trials=1, time_limit_s=2.0,
                                      image_size=(64, 48)))
    return root
