"""Simulate demos: scripted-expert episodes on the eye phantom, written as raw recordings.

`OUT/ep_<index>.h5` per episode (format rcmact-raw, with /truth), `OUT/phantom.json`
(the fiducials in C0 and the phantom geometry) and `OUT/manifest.json`, the folder built
beside OUT and published whole (core/folders.py). Episode i of seed s draws everything from
np.random.default_rng([s, i]), so files do not depend on --workers or on other episodes.
"""

from __future__ import annotations

import os
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Optional

from rcmact_cli.core import formats as F
from rcmact_cli.core.folders import FolderOutput
from rcmact_cli.core.config import ProgressFn, doc, progress_or_default, to_jsonable
from rcmact_cli.core.errors import ConfigError
from rcmact_cli.sim.rig import rig_profile

STAGE = "simulate demos"


@dataclass(frozen=True)
class DemosConfig:
    """Configuration of `rcmact simulate demos`."""

    out: Path = doc(Path("raw"), "Output directory for the raw episode files and phantom.json.")
    episodes: int = doc(30, "Number of episodes.")
    seed: int = doc(0, "Base seed; episode i draws from numpy default_rng((seed, i)).")
    first_index: int = doc(0, "Index of the first episode: a second folder starting where the first "
                              "ended extends a set without redoing it (ingest takes both).")
    workers: int = doc(1, "Parallel worker processes (output is identical for any count).")
    image_width: int = doc(128, "Image width (px).")
    image_height: int = doc(96, "Image height (px).")
    encoding: str = doc("jpeg", "Frame storage: 'jpeg' (vlen bytes) or 'raw' (uint8 arrays).")
    jpeg_quality: int = doc(90, "JPEG quality (1-100).")
    camera_hz: float = doc(30.0, "Camera frame rate (Hz).")
    rig: str = doc("paper", "Rig profile: 'paper' (calibration error, timing, drift, a curved retina and "
                            "a microscope's looks as on the paper's rig), 'ideal' (the original "
                            "simulator's values) or a rig file (.toml: a base profile and the "
                            "properties that differ); docs/simulator.md.")
    rcm_translation_mm: Optional[float] = doc(None, "Scale of the random per-episode robot/eye translation "
                                                    "(mm; default: the rig's).")
    rcm_rotation_deg: Optional[float] = doc(None, "Size of the random per-episode robot/eye rotation (deg): "
                                                  "the std of its tilt, the turn about the vertical "
                                                  "scaled with it (paper rig), or its largest angle "
                                                  "(ideal rig). Default: the rig's.")
    drift: bool = doc(False, "Add mid-episode RCM drift (the rig's drift model).")
    dart_noise_mm: float = doc(0.3, "DART noise: std of a smooth offset added to the executed tip position "
                                    "but not to the recorded action (mm; faded out at the grasp); 0 = off. "
                                    "0.3 is the recipe's (docs/results.md).")
    force: bool = doc(False, "Replace an existing --out that is not a complete output of this command.")

    def __post_init__(self) -> None:
        if self.episodes < 1:
            raise ConfigError("episodes", self.episodes, "must be at least 1")
        if self.first_index < 0:
            raise ConfigError("first_index", self.first_index, "must be >= 0")
        if self.workers < 1:
            raise ConfigError("workers", self.workers, "must be at least 1")
        if self.image_width < 16 or self.image_height < 16:
            raise ConfigError("image_size", (self.image_width, self.image_height),
                              "must be at least 16x16")
        if self.encoding not in ("jpeg", "raw"):
            raise ConfigError("encoding", self.encoding, "must be 'jpeg' or 'raw'")
        if not 1 <= self.jpeg_quality <= 100:
            raise ConfigError("jpeg_quality", self.jpeg_quality, "must be in 1..100")
        if self.camera_hz <= 0:
            raise ConfigError("camera_hz", self.camera_hz, "must be positive")
        if not 0 <= self.dart_noise_mm <= 1.0:
            raise ConfigError("dart_noise_mm", self.dart_noise_mm, "must be in 0..1 mm")
        for name in ("rcm_translation_mm", "rcm_rotation_deg"):
            if getattr(self, name) is not None and getattr(self, name) < 0:
                raise ConfigError(name, getattr(self, name), "must be >= 0")
        rig_profile(self.rig)  # the name must be known

    @property
    def rig_profile(self):
        """The rig profile with this config's overrides applied."""
        rig = rig_profile(self.rig)
        over = {k: getattr(self, k) for k in ("rcm_translation_mm", "rcm_rotation_deg")
                if getattr(self, k) is not None}
        if self.rcm_rotation_deg is not None and rig.rcm_rotation_gaussian:
            # the tilt is set; the turn keeps its ratio to it (0 tilt: no rotation at all)
            ratio = rig.rcm_yaw_deg / rig.rcm_rotation_deg if rig.rcm_rotation_deg else 1.0
            over["rcm_yaw_deg"] = self.rcm_rotation_deg * ratio
        return replace(rig, **over)


@dataclass
class DemosResult:
    out: Path
    phantom: Path
    episodes: list[dict[str, Any]] = field(default_factory=list)  # one summary row each
    success_rate: float = 0.0


def env_config(cfg: DemosConfig):
    from rcmact_cli.sim.env import EnvConfig

    return EnvConfig(image_width=cfg.image_width, image_height=cfg.image_height,
                     camera_hz=cfg.camera_hz, rig=cfg.rig_profile)


def episode_id(cfg: DemosConfig, index: int) -> str:
    return f"sim-s{cfg.seed}-e{index:03d}"


def simulate_episode(cfg: DemosConfig, index: int, env=None, dest: Optional[Path] = None) -> dict[str, Any]:
    """Simulate and write episode `index` into `dest` (default cfg.out); returns its summary row."""
    from rcmact_cli.sim.env import EyeSimEnv
    from rcmact_cli.sim.expert import ExpertConfig, run_expert_episode
    from rcmact_cli.sim.recorder import Recorder

    env = env or EyeSimEnv(env_config(cfg))
    rec = Recorder(cfg.encoding, cfg.jpeg_quality)
    expert = ExpertConfig(dart_noise_mm=cfg.dart_noise_mm)
    res = run_expert_episode(env, [cfg.seed, index], expert, recorder=rec, drift=cfg.drift)
    out = res["outcome"]
    path = (dest or cfg.out) / f"ep_{index:03d}.h5"
    recorded = recorded_config(cfg)
    prov = F.Provenance(format=F.RAW_FORMAT, stage=STAGE, config=recorded, inputs=[])
    rec.write(path, episode_id(cfg, index), prov, out.to_dict(),
              extra={"plan": res["plan"], "seed": [cfg.seed, index]})
    return {"episode_id": episode_id(cfg, index), "path": str(cfg.out / path.name), "success": out.success,
            "cause": out.cause, "task_s": round(res["task_duration_s"], 2),
            "frames": {c: len(v) for c, v in rec.frames.items()},
            "motion_scale": res["motion_scale"], "size_mb": round(path.stat().st_size / 2 ** 20, 2)}


def recorded_config(cfg: DemosConfig) -> dict[str, Any]:
    """The config a file records: --out, --workers and --force cannot change a file's content, so the
    same episodes written anywhere are the same bytes."""
    return {k: v for k, v in to_jsonable(cfg).items() if k not in ("out", "workers", "force")}


def _worker(cfg: DemosConfig, indices: list[int], dest: Path) -> list[dict[str, Any]]:
    from rcmact_cli.sim.env import EyeSimEnv

    env = EyeSimEnv(env_config(cfg))
    return [simulate_episode(cfg, i, env, dest) for i in indices]


def write_phantom_file(directory: Path) -> Path:
    from rcmact_cli.sim.recorder import phantom_geometry_dict
    from rcmact_cli.sim.scene import PhantomGeometry

    g = PhantomGeometry()
    path = directory / F.PHANTOM_FILE
    F.write_phantom(path, g.fiducials(), phantom_geometry_dict(g))
    return path


def run(cfg: DemosConfig, progress: Optional[ProgressFn] = None) -> DemosResult:
    """Simulate cfg.episodes expert episodes into cfg.out."""
    progress = progress_or_default(progress)
    os.environ.setdefault("MUJOCO_GL", "egl")
    with FolderOutput(cfg.out, STAGE, cfg.force) as out:
        write_phantom_file(out.path)
        rows = _simulate_all(cfg, out.path, progress)
        out.publish(recorded_config(cfg), [])
    rate = sum(r["success"] for r in rows) / len(rows)
    return DemosResult(cfg.out, cfg.out / F.PHANTOM_FILE, rows, rate)


def _simulate_all(cfg: DemosConfig, dest: Path, progress: ProgressFn) -> list[dict[str, Any]]:
    indices = list(range(cfg.first_index, cfg.first_index + cfg.episodes))
    rows: list[dict[str, Any]] = []
    task = "simulating episodes"
    progress(task, 0, len(indices))
    if cfg.workers == 1:
        from rcmact_cli.sim.env import EyeSimEnv

        env = EyeSimEnv(env_config(cfg))
        for k, i in enumerate(indices):
            rows.append(simulate_episode(cfg, i, env, dest))
            progress(task, k + 1, len(indices))
    else:
        import multiprocessing as mp

        # One episode per task so the bar moves; spawn: no GL context crosses a fork.
        with ProcessPoolExecutor(max_workers=cfg.workers, mp_context=mp.get_context("spawn")) as ex:
            futs = [ex.submit(_worker, cfg, [i], dest) for i in indices]
            for k, fut in enumerate(as_completed(futs)):
                rows.extend(fut.result())
                progress(task, k + 1, len(indices))
    return sorted(rows, key=lambda r: r["episode_id"])
