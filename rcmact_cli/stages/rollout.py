"""Rollout: deploy a trained policy in closed loop on the simulated rig (paper Sec. IV-A.4).

Each trial is a fresh seeded scene with its own RCM offset. As on the rig: the episode
starts with the scripted calibration (the tip touches the three fiducials, measured with
noise) and (R, d) is solved against the run's C0 reference exactly as `rcmact calibrate`
does; then the policy is queried at `query_hz` with the action buffer while the control
thread sends a target at `control_hz` and the robot controller runs at 60 Hz; a chunk
queried at t becomes usable at t + inference delay. The trial ends at the time limit, or
1 s after the black ring rests inside the orange ring with the gripper open. Every trial is
recorded in the raw format with /truth; a trial that crashes is recorded in
rollouts.json as a failure with its reason, never dropped.
"""

from __future__ import annotations

import json
import os
import traceback
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Optional

import numpy as np

from rcmact_cli.core import formats as F
from rcmact_cli.core.config import ProgressFn, doc, progress_or_default, to_jsonable
from rcmact_cli.core.errors import ConfigError, InputError
from rcmact_cli.core.images import decode, encode_jpeg

STAGE = "rollout"
INDEX = "rollouts.json"
ROLLOUTS_FORMAT = "rcmact-rollouts"
WEIGHTINGS = ("exp", "act", "none")
GRIPPER_MODES = ("binary", "continuous")
CLOSE_ABOVE, OPEN_BELOW = 0.5, 0.3  # default hysteresis of the binary gripper state


GRIPPER_SHUT = ("closed", "armed")  # states in which the jaws are sent shut


def gripper_state(command: float, state: str, close_above: float = CLOSE_ABOVE,
                  open_below: float = OPEN_BELOW) -> str:
    """The next state of the binary gripper: "open", "closed", "armed" or "released".

    A blended chunk ramps the gripper entry through intermediate values; sent as a jaw
    position, that slow partial closure narrows the jaws before the wire is between them.
    The controller instead receives a state: it shuts once the command exceeds close_above;
    once the command has been at or above open_below while shut ("armed"), it opens when the
    command falls below open_below ("released"), and may close again only after the command
    has come down to close_above. With open_below <= close_above this is a plain hysteresis;
    with open_below > close_above an early closing decision (a low close_above) still lets
    the release wait for a clear opening command, and the opening ramp cannot re-close it.
    """
    if state == "open":
        return "closed" if command > close_above else "open"
    if state == "closed":
        return "armed" if command >= open_below else "closed"
    if state == "armed" and command >= open_below:
        return "armed"
    return "open" if command <= close_above else "released"  # armed and let go, or released


@dataclass(frozen=True)
class RolloutConfig:
    run: Path = doc(help="Training run directory (holds config.json and checkpoints/).")
    out: Path = doc(Path("rollouts"), help="Output directory for trial files and rollouts.json.")
    trials: int = doc(20, help="Closed-loop trials (paper: 20).")
    seed: int = doc(1000, help="Seed of the first trial's scene; trial i uses the seed pair (seed, i).")
    workers: int = doc(1, help="Trials run in parallel processes.")
    drift: bool = doc(False, help="Mid-episode RCM drift (stress trials).")
    time_limit_s: float = doc(25.0, help="Trial time limit after calibration (s).")
    query_hz: float = doc(5.0, help="Policy query rate (paper: 5 Hz).")
    control_hz: float = doc(15.0, help="Rate at which buffered targets are sent (paper: 15 Hz).")
    inference_delay_ms: float = doc(80.0, help="Delay before a queried chunk can be used (paper: <= 80 ms).")
    weighting: str = doc("exp", help="Buffer weighting: exp (w_i = m^i, newest first), act "
                                     "(original ACT exp(-k i), oldest first), none (latest chunk).")
    m: float = doc(0.8, help="Buffer decay m (paper: 0.8).")
    n_chunks: int = doc(3, help="Chunks kept in the buffer, N (paper: 3).")
    fiducials: Optional[int] = doc(None, help="Fiducials used at calibration (default: as the "
                                              "run's training episodes were calibrated).")
    fiducial_noise_mm: float = doc(0.01, help="Std of each fiducial touch measurement per axis (mm).")
    image_size: Optional[tuple[int, int]] = doc(None, help="Rendered WxH (default: the simulator's).")
    video: bool = doc(False, help="Also write an MP4 of the stereo views per trial.")
    jpeg_quality: int = doc(90, help="The rig's camera JPEG quality; live frames pass through it so "
                                     "the policy sees what it was trained on.")
    gripper: str = doc("continuous", help="How the gripper entry of a target is sent: continuous (a jaw "
                                          "position) or binary (an open/close state with hysteresis: "
                                          "close above gripper_close_above, open below gripper_open_below).")
    gripper_close_above: float = doc(CLOSE_ABOVE, help="Binary gripper: the commanded opening above which "
                                                       "the jaws are sent shut (0 open .. 1 closed).")
    gripper_open_below: float = doc(OPEN_BELOW, help="Binary gripper: shut jaws open again once the command, "
                                                     "having been at or above this while shut, falls below it.")
    checkpoint: str = doc("best", help="Which checkpoint of each run is deployed: best (lowest validation "
                                      "loss) or last (the end of training).")
    ensemble: tuple[Path, ...] = doc((), help="More training runs deployed together with RUN as one policy: "
                                             "every query averages their chunks with RUN's (e.g. training "
                                             "seeds on the same episodes). Each must match RUN's inputs.")

    def __post_init__(self):
        if self.trials < 1:
            raise ConfigError("trials", self.trials, "need at least one trial")
        if self.workers < 1:
            raise ConfigError("workers", self.workers, "need at least one worker")
        if self.weighting not in WEIGHTINGS:
            raise ConfigError("weighting", self.weighting, f"use one of {', '.join(WEIGHTINGS)}")
        for name in ("time_limit_s", "query_hz", "control_hz"):
            if getattr(self, name) <= 0:
                raise ConfigError(name, getattr(self, name), "must be positive")
        if self.inference_delay_ms < 0:
            raise ConfigError("inference_delay_ms", self.inference_delay_ms, "must be >= 0")
        if self.gripper not in GRIPPER_MODES:
            raise ConfigError("gripper", self.gripper, f"use one of {', '.join(GRIPPER_MODES)}")
        for name in ("gripper_close_above", "gripper_open_below"):
            if not 0 <= getattr(self, name) <= 1:
                raise ConfigError(name, getattr(self, name), "must be in 0..1")
        if self.checkpoint not in CHECKPOINTS:
            raise ConfigError("checkpoint", self.checkpoint, f"use one of {', '.join(CHECKPOINTS)}")
        if self.fiducials not in (None, 1, 2, 3):
            raise ConfigError("fiducials", self.fiducials, "use 1, 2 or 3 fiducials")


@dataclass
class RolloutResult:
    out: Path
    run: Path
    method: str
    trials: list[dict] = field(default_factory=list)

    @property
    def successes(self) -> int:
        return sum(bool(t.get("outcome", {}).get("success")) for t in self.trials)


CHECKPOINTS = ("best", "last")


def read_run(run: Path, checkpoint: str = "best") -> dict[str, Any]:
    """RUN/config.json plus the C0 reference and fiducial count of its calibrated episodes;
    `checkpoint` picks the run's best.pt (lowest validation loss) or last.pt (end of training)."""
    run = Path(run)
    if not run.is_dir():
        raise InputError("run directory not found", run)
    if checkpoint not in CHECKPOINTS:
        raise InputError(f"checkpoint must be one of {', '.join(CHECKPOINTS)}, got {checkpoint!r}",
                         field="--checkpoint")
    cfg = F.read_json(run / "config.json", "run config (config.json; is this a training run?)")
    ckpt = run / cfg.get("checkpoints", {}).get(checkpoint, f"checkpoints/{checkpoint}.pt")
    if not ckpt.is_file():
        raise InputError("run has no checkpoint (train it first)", ckpt)
    info = {"config": cfg, "checkpoint": ckpt, "calibrated": cfg.get("input_format") == F.CALIBRATED_FORMAT,
            "reference": None, "fiducials": None, "phantom_id": None}
    if info["calibrated"]:
        for ep in cfg.get("episodes", []):
            p = Path(ep["path"])
            if not p.is_file():
                continue
            with F.open_h5(p, [F.CALIBRATED_FORMAT]) as f:
                c = f[F.S_CALIB]
                ids, ref = c["reference_ids"][()], c["reference_p"][()]
                info["reference"] = {int(i): ref[k] for k, i in enumerate(ids)}
                info["fiducials"] = int(c.attrs["n_fiducials"])
                if F.PHANTOM in f and "phantom_id" in f[F.PHANTOM].attrs:
                    info["phantom_id"] = F.attr_str(f[F.PHANTOM].attrs["phantom_id"])
            break
        if info["reference"] is None:
            raise InputError("none of the run's calibrated episodes can be read to find its C0 "
                             "reference (moved or deleted?)", run / "config.json", "episodes")
    return info


def _video_writer(path: Path, w: int, h: int, fps: float):
    import cv2

    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (2 * w, h))
    return vw if vw.isOpened() else None


def run_trial(cfg: RolloutConfig, run_info: dict[str, Any], trial: int) -> dict[str, Any]:
    """One closed-loop trial; returns its rollouts.json row (never raises for a crash)."""
    from rcmact_cli.policy.runtime import Policy
    from rcmact_cli.sim.env import EnvConfig, EyeSimEnv
    from rcmact_cli.sim.recorder import Recorder
    from rcmact_cli.stages.calibrate import calibrate_points

    seed = [int(cfg.seed), int(trial)]
    row: dict[str, Any] = {"trial": trial, "seed": seed, "file": None, "crashed": False,
                           "reason": None, "outcome": {"success": False}}
    try:
        env_cfg = EnvConfig() if cfg.image_size is None else EnvConfig(
            image_width=cfg.image_size[0], image_height=cfg.image_size[1])
        env = EyeSimEnv(env_cfg)
        policy = Policy.load(run_info["checkpoint"], query_hz=cfg.query_hz, weighting=cfg.weighting,
                             m=cfg.m, n_chunks=cfg.n_chunks, ensemble=run_info["ensemble"],
                             inference_delay_s=cfg.inference_delay_ms / 1000.0)
        rng = np.random.default_rng(seed)
        env.reset(rng, drift=cfg.drift)
        fids = env.touch_fiducials(rng, cfg.fiducial_noise_mm)
        transform = None
        if run_info["calibrated"]:
            n_fid = cfg.fiducials or run_info["fiducials"] or 3
            fit = calibrate_points(run_info["reference"], {i: p for i, (p, _) in fids.items()},
                                   n_fid, Path(f"trial {trial}"))
            transform = (fit["R"], fit["d"])
            row["calibration"] = {"R": fit["R"], "d": fit["d"], "fre_rms_mm": fit["fre_rms_mm"],
                                  "fiducials": n_fid}
        policy.reset(transform)
        rec = Recorder(jpeg_quality=cfg.jpeg_quality)
        rec.start(env, fids)
        obs, info = env.step(env.qpos_robot())  # one step at rest: the first observation
        rec.add(obs, info, env.qpos_robot())
        t0 = env.t
        every = max(1, int(round(env.config.control_hz / cfg.control_hz)))
        target = env.qpos_robot()
        done_since = None
        video = None
        if cfg.video:
            h, w = env_cfg.image_height, env_cfg.image_width
            cfg.out.mkdir(parents=True, exist_ok=True)
            video = _video_writer(cfg.out / f"trial_{trial:03d}.mp4", w, h, env_cfg.camera_hz)
        k = 0
        grip = "open"
        while env.t - t0 < cfg.time_limit_s:
            if k % every == 0:
                # Live frames pass through the rig's JPEG encoder: the policy was trained on them.
                images = {c: decode(encode_jpeg(im, cfg.jpeg_quality)) for c, im in obs.images.items()}
                target = policy.act({"qpos": obs.qpos, "images": images}, env.t - t0)
                if cfg.gripper == "binary":
                    grip = gripper_state(float(target[4]), grip, cfg.gripper_close_above,
                                         cfg.gripper_open_below)
                    target[4] = 1.0 if grip in GRIPPER_SHUT else 0.0
            obs, info = env.step(target)
            rec.add(obs, info, target)
            if video is not None and obs.new_frames.get("left") is not None and "right" in obs.images:
                frame = np.concatenate([obs.images["left"], obs.images["right"]], axis=1)
                video.write(frame[:, :, ::-1])
            k += 1
            if k % 15 == 0:
                out = env.outcome()
                settled = out.success and float(target[4]) < 0.5
                done_since = (done_since or env.t) if settled else None
                if done_since is not None and env.t - done_since >= 1.0:
                    break
        if video is not None:
            video.release()
        outcome = env.outcome().to_dict()
        # Completion: when the ring was first seen resting inside with the jaws open.
        end = done_since if done_since is not None else env.t
        outcome["completion_time_s"] = float(end - t0) if outcome["success"] else None
        name = f"trial_{trial:03d}.h5"
        prov = F.Provenance(format=F.RAW_FORMAT, stage=STAGE,
                            config={"rollout": cfg, "trial": trial, "seed": seed},
                            inputs=[run_info["checkpoint_record"]])
        rec.write(cfg.out / name, f"trial_{trial:03d}", prov, outcome,
                  extra={"seed": seed, "policy": {"run": str(cfg.run), "method": run_info["config"].get("method"),
                                                  "query_hz": cfg.query_hz, "control_hz": cfg.control_hz,
                                                  "inference_delay_ms": cfg.inference_delay_ms,
                                                  "weighting": cfg.weighting, "m": cfg.m,
                                                  "gripper": cfg.gripper,
                                                  "gripper_close_above": cfg.gripper_close_above,
                                                  "gripper_open_below": cfg.gripper_open_below,
                                                  "n_chunks": cfg.n_chunks},
                         "calibration": row.get("calibration")})
        row.update(file=name, outcome=outcome)
    except Exception as e:  # noqa: BLE001 - a crashed trial is a recorded failure
        row.update(crashed=True, reason=f"{type(e).__name__}: {e}",
                   traceback=traceback.format_exc(limit=5))
    return to_jsonable(row)


def _worker(args) -> dict:
    cfg, run_info, trial = args
    os.environ.setdefault("MUJOCO_GL", "egl")
    import torch

    torch.set_num_threads(1)  # one process per core; threads would fight
    return run_trial(cfg, run_info, trial)


def run(cfg: RolloutConfig, progress: Optional[ProgressFn] = None) -> RolloutResult:
    """Run every trial and write rollouts.json."""
    progress = progress_or_default(progress)
    run_info = read_run(cfg.run, cfg.checkpoint)
    run_info["checkpoint_record"] = F.input_record(run_info["checkpoint"])
    run_info["ensemble"] = []
    for member in cfg.ensemble:
        other = read_run(member, cfg.checkpoint)
        for key in ("calibrated", "phantom_id", "fiducials"):
            if other[key] != run_info[key]:
                raise InputError(f"ensemble run differs from {cfg.run} in {key} "
                                 f"({other[key]!r} vs {run_info[key]!r})", member, key)
        run_info["ensemble"].append(other["checkpoint"])
    if (cfg.out / INDEX).exists() and any(cfg.out.glob("trial_*.h5")):
        old = F.read_json(cfg.out / INDEX, "rollouts index")
        if old.get("phantom_id") not in (None, run_info["phantom_id"]) and run_info["phantom_id"]:
            raise InputError("holds rollouts from another phantom; choose another --out", cfg.out)
    cfg.out.mkdir(parents=True, exist_ok=True)
    res = RolloutResult(out=cfg.out, run=cfg.run, method=run_info["config"].get("method", "?"))
    jobs = [(cfg, run_info, i) for i in range(cfg.trials)]
    progress("rollouts", 0, cfg.trials)
    if cfg.workers == 1:
        rows = []
        for i, job in enumerate(jobs):
            rows.append(run_trial(*job))
            progress("rollouts", i + 1, cfg.trials)
    else:
        import multiprocessing as mp

        # spawn, not fork: the caller may hold torch's thread pools (rcmact demo trains in this
        # process first), and a forked child can deadlock on their locks
        with ProcessPoolExecutor(cfg.workers, mp_context=mp.get_context("spawn")) as pool:
            rows = []
            for i, r in enumerate(pool.map(_worker, jobs)):
                rows.append(r)
                progress("rollouts", i + 1, cfg.trials)
    res.trials = rows
    phantom = None
    for r in rows:
        if r["file"]:
            with F.open_h5(cfg.out / r["file"]) as f:
                phantom = F.attr_str(f[F.PHANTOM].attrs.get("phantom_id", "")) or None
            break
    F.write_json(cfg.out / INDEX, {
        F.A_FORMAT: ROLLOUTS_FORMAT, F.A_VERSION: F.FORMAT_VERSION, F.A_STAGE: STAGE,
        F.A_RCMACT_VERSION: F.Provenance("", "", {}, []).rcmact_version,
        F.A_CONFIG: to_jsonable(replace(cfg, out=cfg.out)), "run": str(cfg.run),
        "method": res.method, "checkpoint": run_info["checkpoint_record"],
        "ensemble": [F.input_record(c) for c in run_info["ensemble"]],
        "phantom_id": phantom, "trials": rows})
    return res
