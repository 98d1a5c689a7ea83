"""Rollout: deploy a trained policy in closed loop on the simulated rig (paper Sec. IV-A.4).

Each trial is a fresh seeded scene with its own RCM offset. As on the rig: the episode
starts with the scripted calibration (the tip touches the three fiducials, measured with
noise) and (R, d) is solved against the run's C0 reference exactly as `rcmact calibrate`
does; then the policy is queried at `query_hz` with the action buffer while the control
thread sends a target at `control_hz` and the robot controller runs at 60 Hz; a chunk
queried at t becomes usable at t + inference delay. Unless `safety` is off, every target
passes the safety filter (policy/safety.py) first, its zones mapped with a fit of the touches
to the phantom model's fiducials. The trial ends at the time limit, 1 s after the black ring
rests inside the orange ring with the gripper open, or when the filter stops it. With
`runtime.recalibrate = "online"` every frame the cameras expose goes to online
re-calibration (policy/online.py) once the camera latency has passed, and at every control
period the policy (and the filter's zones) map with its current estimate; the estimate, its
uncertainty and the true transform go to /runtime/transform. Every trial is
recorded in the raw format with /truth; a trial that crashes is recorded in
rollouts.json as a failure with its reason, never dropped.
"""

from __future__ import annotations

import contextlib
import json
import os
import traceback
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Optional

import numpy as np

from rcmact_cli.core import folders as FD
from rcmact_cli.core import formats as F
from rcmact_cli.core import runs
from rcmact_cli.core.config import ProgressFn, apply_overrides, doc, progress_or_default, read_toml, replace_given, to_jsonable
from rcmact_cli.core.errors import ConfigError, InputError
from rcmact_cli.core.images import decode, encode_jpeg
from rcmact_cli.core.runs import CHECKPOINTS, episode_calibration, read_run
from rcmact_cli.policy.runtime import RUNTIMES, RuntimeConfig
from rcmact_cli.sim.rig import rig_profile
from rcmact_cli.policy import online as O
from rcmact_cli.policy import safety as S
from rcmact_cli.policy.recalibrate import OnlineConfig

STAGE = "rollout"
@dataclass(frozen=True)
class RolloutConfig:
    run: Path = doc(help="Training run directory (holds config.json and checkpoints/).")
    out: Path = doc(Path("rollouts"), help="Output directory for trial files and rollouts.json.")
    trials: int = doc(20, help="Closed-loop trials (paper: 20).")
    seed: int = doc(1000, help="Seed of the first trial's scene; trial i uses the seed pair (seed, i).")
    workers: int = doc(1, help="Trials run in parallel processes.")
    rig: str = doc("paper", help="Rig profile the trials run on: 'paper', 'ideal' or a rig file "
                                       "(.toml: a base profile and the properties that differ; docs/simulator.md).")
    drift: Optional[bool] = doc(None, help="Mid-episode RCM drift (default: the rig's; on for 'paper').")
    time_limit_s: float = doc(25.0, help="Trial time limit after calibration (s).")
    runtime: RuntimeConfig = doc(RUNTIMES["rcmact"], help="How the policy is deployed: a preset of "
                                 "policy/runtime.py RUNTIMES (paper, rcmact) with overrides.")
    fiducials: Optional[int] = doc(None, help="Fiducials used at calibration (default: as the "
                                              "run's training episodes were calibrated).")
    fiducial_noise_mm: Optional[float] = doc(None, help="Std of each fiducial touch's kinematic reading per "
                                                       "axis (mm; default: the rig's).")
    image_size: Optional[tuple[int, int]] = doc(None, help="Rendered WxH (default: the simulator's).")
    video: bool = doc(False, help="Also write an MP4 of the stereo views per trial.")
    jpeg_quality: int = doc(90, help="The rig's camera JPEG quality; live frames pass through it so "
                                     "the policy sees what it was trained on.")
    checkpoint: str = doc("best", help="Which checkpoint of each run is deployed: best (lowest validation "
                                      "loss) or last (the end of training).")
    server: Optional[str] = doc(None, help="ws://HOST:PORT of an `rcmact serve` of RUN: every trial queries "
                                          "that server (policy, buffer and calibration there) instead of "
                                          "loading the policy in this process.")
    force: bool = doc(False, help="Replace an existing --out that is not a complete rollout output.")
    safety_limits: S.SafetyConfig = doc(default_factory=S.SafetyConfig, help="The safety filter's limits "
                                        "(runtime.safety turns it on).")
    online: OnlineConfig = doc(default_factory=OnlineConfig, help="The online re-calibration's window fit "
                               "(runtime.recalibrate = online turns it on).")

    @property
    def drift_on(self) -> bool:
        """Whether trials drift: as given, else the rig's deployment default."""
        return rig_profile(self.rig).drift_in_deployment if self.drift is None else bool(self.drift)

    def __post_init__(self):
        if self.trials < 1:
            raise ConfigError("trials", self.trials, "need at least one trial")
        if self.workers < 1:
            raise ConfigError("workers", self.workers, "need at least one worker")
        if self.time_limit_s <= 0:
            raise ConfigError("time_limit_s", self.time_limit_s, "must be positive")
        if self.checkpoint not in CHECKPOINTS:
            raise ConfigError("checkpoint", self.checkpoint, f"use one of {', '.join(CHECKPOINTS)}")
        rig_profile(self.rig)  # the name must be known
        if self.fiducials not in (None, 1, 2, 3):
            raise ConfigError("fiducials", self.fiducials, "use 1, 2 or 3 fiducials")
        if self.runtime.recalibrate == "online" and self.server:
            raise ConfigError("recalibrate", self.runtime.recalibrate,
                              "online re-calibration needs the policy in this process (no --server)")


def resolve_config(run: Path, config_file: Optional[Path] = None, runtime: Optional[str] = None,
                   **options: Any) -> RolloutConfig:
    """The RolloutConfig of a command line: the runtime preset (`runtime`, else the file's
    [runtime] name, else rcmact), the file's overrides over it, then the options given (None =
    not given)."""
    data = read_toml(config_file) if config_file is not None else {}
    table = dict(data.get("runtime", {})) if isinstance(data.get("runtime"), dict) else data.get("runtime", {})
    name = runtime or (table.pop("name", None) if isinstance(table, dict) else None) or "rcmact"
    if runtime and isinstance(table, dict):
        table.pop("name", None)
    if name not in RUNTIMES:
        raise ConfigError("runtime", name, f"use one of {', '.join(RUNTIMES)}")
    base = RolloutConfig(run=run, runtime=RUNTIMES[name])
    if data:
        base = apply_overrides(base, {**data, "runtime": table} if "runtime" in data else data,
                               Path(config_file), skip=("run",))
    return replace_given(base, **options)


@dataclass
class RolloutResult:
    out: Path
    run: Path
    method: str
    trials: list[dict] = field(default_factory=list)

    @property
    def successes(self) -> int:
        return sum(bool(t.get("outcome", {}).get("success")) for t in self.trials)


def _video_writer(path: Path, w: int, h: int, fps: float):
    import cv2

    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (2 * w, h))
    return vw if vw.isOpened() else None


def run_trial(cfg: RolloutConfig, run_info: dict[str, Any], trial: int) -> dict[str, Any]:
    """One closed-loop trial; returns its rollouts.json row (never raises for a crash)."""
    from rcmact_cli.policy.runtime import Policy
    from rcmact_cli.policy.wire import PolicyClient
    from rcmact_cli.sim.env import EnvConfig, EyeSimEnv
    from rcmact_cli.sim.recorder import Recorder
    from rcmact_cli.core.geometry import calibrate_points

    seed = [int(cfg.seed), int(trial)]
    row: dict[str, Any] = {"trial": trial, "seed": seed, "file": None, "crashed": False,
                           "reason": None, "outcome": {"success": False}}
    stack = contextlib.ExitStack()
    try:
        rig = rig_profile(cfg.rig)
        env_cfg = EnvConfig(rig=rig) if cfg.image_size is None else EnvConfig(
            image_width=cfg.image_size[0], image_height=cfg.image_size[1], rig=rig)
        env = EyeSimEnv(env_cfg)
        if cfg.server:  # the policy, its buffer and the episode's calibration live in `rcmact serve`
            policy = stack.enter_context(PolicyClient(cfg.server))
        else:
            policy = Policy.load(run_info["checkpoint"], cfg.runtime)
        rng = np.random.default_rng(seed)
        env.reset(rng, drift=cfg.drift_on)
        fids = env.touch_fiducials(rng, cfg.fiducial_noise_mm)
        touches = {i: p for i, (p, _) in fids.items()}
        if cfg.server:
            calibration = policy.reset(fiducials=touches, n_fiducials=cfg.fiducials, seed=seed)
        else:
            transform, calibration = episode_calibration(run_info, touches, cfg.fiducials, f"trial {trial}")
            policy.reset(transform, seed)  # the trial's seed also seeds a sampled latent
        if calibration is not None:
            row["calibration"] = calibration
        rec = Recorder(jpeg_quality=cfg.jpeg_quality)
        rec.start(env, fids)
        obs, info = env.step(env.qpos_robot())  # one step at rest: the first observation
        rec.add(obs, info, env.qpos_robot())
        t0 = env.t
        guard = None
        if cfg.runtime.safety:
            guard = S.SafetyFilter(replace(cfg.safety_limits, control_hz=cfg.runtime.control_hz), env.g,
                                   (env.rcm_robot, env.R_rcm_robot), env.config.limits,
                                   env.rig.phantom_retina())
            # The zones live in the phantom's frame: fit the touches to the phantom model's own
            # fiducials (the run's C0 may be its first episode's frame, or none for plain ACT).
            zone_fit = calibrate_points(env.g.fiducials(), touches, min(3, len(touches)), Path(f"trial {trial}"))
            guard.reset((zone_fit["R"], zone_fit["d"]), obs.qpos, 0.0)
        online = None
        if cfg.runtime.recalibrate == "online":
            online, transform_rows = _start_online(cfg, env, touches, trial), _transform_rows()
        clearance = [float(env.surface_clearance(env.tool_points_c0()).min())]  # true lowest tool point per step (mm)
        stop = None
        every = max(1, int(round(env.config.control_hz / cfg.runtime.control_hz)))
        target = env.qpos_robot()
        done_since = None
        video = None
        if cfg.video:
            h, w = env_cfg.image_height, env_cfg.image_width
            video = _video_writer(run_info["dest"] / f"trial_{trial:03d}.mp4", w, h, env_cfg.camera_hz)
        k = 0
        while env.t - t0 < cfg.time_limit_s:
            if online is not None:
                if obs.new_frames:  # frames exposed at this step, with the kinematics now
                    online.observe(env.t - t0, obs.qpos, {c: im for c, (_, im) in obs.new_frames.items()})
                if k % every == 0:
                    est = online.update(env.t - t0)
                    policy.set_transform(online.policy_transform(transform))
                    if guard is not None:
                        guard.set_transform((est["R"], est["d"]), env.t - t0)
                    _log_transform(transform_rows, est, env, t0)
            if k % every == 0:
                # Live frames pass through the rig's JPEG encoder: the policy was trained on them.
                images = {c: decode(encode_jpeg(im, cfg.jpeg_quality)) for c, im in obs.images.items()}
                target = policy.act({"qpos": obs.qpos, "images": images}, env.t - t0)
                if guard is not None:
                    # a served policy's buffer is on the server: no chunk times, no stale rule
                    buffer = getattr(policy, "buffer", None)
                    step = guard(target, obs.qpos, env.t - t0,
                                 buffer.newest_usable_s(env.t - t0) if buffer is not None else None)
                    target, stop = step.sent, step.stop
                    if stop:
                        break
            obs, info = env.step(target)
            rec.add(obs, info, target)
            clearance.append(float(env.surface_clearance(env.tool_points_c0()).min()))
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
                            config={"rollout": recorded_config(cfg), "trial": trial, "seed": seed},
                            inputs=[run_info["checkpoint_record"]])
        rec.write(run_info["dest"] / name, f"trial_{trial:03d}", prov, outcome,
                  extra={"seed": seed, "policy": {"run": str(cfg.run), "method": run_info["config"].get("method"),
                                                  **to_jsonable(cfg.runtime), "runtime": cfg.runtime.label()},
                         "calibration": row.get("calibration")},
                  more=lambda f: _write_runtime(f, guard, env.t0_ns + int(round(t0 * 1e9)), stop, clearance,
                                                None if online is None else (online, transform_rows)))
        row.update(file=name, outcome=outcome)
        if guard is not None:
            row["safety"] = {"interventions": len(guard.log), "counts": guard.counts(), "stop": stop}
        if online is not None:
            track = O.summary({k: np.asarray(v) for k, v in transform_rows.items()})
            row["recalibration"] = {"frames": online.n_frames, "found": online.n_found, "pairs": online.n_pairs,
                                    "tip_error_rms_mm": track["tip_error_rms_mm"],
                                    "start_error_rms_mm": track["start_error_rms_mm"]}
    except Exception as e:  # noqa: BLE001 - a crashed trial is a recorded failure
        row.update(crashed=True, reason=f"{type(e).__name__}: {e}",
                   traceback=traceback.format_exc(limit=5))
    finally:
        stack.close()
    return to_jsonable(row)


def _write_runtime(f, guard, t0_ns: int, stop: Optional[str], clearance: list[float], online=None) -> None:
    f.create_dataset(F.TRUTH_CLEARANCE, data=np.asarray(clearance, np.float64), track_times=False)
    if guard is not None:
        S.write_log(f, guard, t0_ns, stop)
    if online is not None:
        tracker, rows = online
        O.write_transform(f, {k: np.asarray(v) for k, v in rows.items()},
                          {"config": json.dumps(to_jsonable(tracker.config), sort_keys=True),
                           "detector": json.dumps(to_jsonable(tracker.detector), sort_keys=True),
                           "frames": tracker.n_frames, "found": tracker.n_found, "pairs": tracker.n_pairs,
                           "frame": "robot = R p + d, p in the frame of the recording's P (the phantom's C0)"})


def _start_online(cfg: RolloutConfig, env, touches: dict[int, np.ndarray], trial: int):
    """The trial's online re-calibration: its prior the touches fitted to the phantom model's
    fiducials (the frame of the cameras' P), its delay the slower camera's latency."""
    from rcmact_cli.core.geometry import calibrate_points

    start = calibrate_points(env.g.fiducials(), touches, min(3, len(touches)), Path(f"trial {trial}"))
    w, h = env.config.image_width, env.config.image_height
    return O.OnlineRecalibration(cfg.online, {c: env.g.projection(c, w, h) for c in env.g.cameras},
                                 env.rcm_robot, env.g.pad_length / 2, (start["R"], start["d"]),
                                 np.stack(list(env.g.fiducials().values())), 0.0,
                                 max(env.timing["latency_ms"].values()) / 1000.0, 1.5 / env.config.camera_hz)


def _transform_rows() -> dict[str, list]:
    return {k: [] for k in O.TRANSFORM_COLUMNS}


def _log_transform(rows: dict[str, list], est: dict[str, Any], env, t0: float) -> None:
    """One row of /runtime/transform: the estimate, its sigma and the truth (the simulator's)."""
    for k, v in (("t_ns", env.t0_ns + int(round(env.t * 1e9))), ("R", est["R"]), ("d", est["d"]),
                 ("sigma_mm", est["sigma_xyz_mm"]), ("n_used", est["n_used"]), ("n_rejected", est["n_rejected"]),
                 ("R_true", env.R.copy()), ("d_true", env.d.copy()), ("tip", env.qpos_robot()[:3])):
        rows[k].append(v)


def _worker(args) -> dict:
    cfg, run_info, trial = args
    os.environ.setdefault("MUJOCO_GL", "egl")
    import torch

    torch.set_num_threads(1)  # one process per core; threads would fight
    return run_trial(cfg, run_info, trial)


def check_server(cfg: RolloutConfig, run_info: dict[str, Any]) -> None:
    """Refuse a server that serves another checkpoint, or deploys it with another runtime than
    `cfg.runtime` (the trials' records name cfg's; the control rate and the safety filter are the
    client's)."""
    from rcmact_cli.policy.wire import PolicyClient

    with PolicyClient(cfg.server) as client:
        hello = client.hello
    if hello["checkpoint"]["sha256"] != run_info["checkpoint_record"]["sha256"]:
        raise InputError(f"the server at {cfg.server} serves {hello['checkpoint']['path']}, not "
                         f"{run_info['checkpoint']} (SHA-256 differs)", field="--server")
    ours = to_jsonable(cfg.runtime)
    differ = [f"{k} {v!r} (here {ours[k]!r})" for k, v in hello["runtime"].items()
              if k not in ("control_hz", "name", "safety") and v != ours.get(k)]
    if differ:
        raise InputError(f"the server runs {', '.join(differ)}; start it with the same runtime",
                         field="--server")


def run(cfg: RolloutConfig, progress: Optional[ProgressFn] = None) -> RolloutResult:
    """Run every trial and write rollouts.json; the folder is built beside --out and published
    whole. The run must be finished and its checkpoint must load: a checkpoint that cannot be
    deployed stops here, before any trial is scored."""
    from rcmact_cli.policy.runtime import Policy

    progress = progress_or_default(progress)
    run_info = read_run(cfg.run, cfg.checkpoint)
    run_info["checkpoint_record"] = F.input_record(run_info["checkpoint"], run_info["checkpoint_sha256"])
    if cfg.runtime.recalibrate == "online" and not run_info["calibrated"]:
        raise ConfigError("recalibrate", "online", f"the run {cfg.run} was trained without calibration: "
                                                   "there is no robot/eye transform to keep current")
    if cfg.server:
        check_server(cfg, run_info)
    else:
        Policy.load(run_info["checkpoint"], cfg.runtime)  # refuse what cannot deploy
    res = RolloutResult(out=cfg.out, run=cfg.run, method=run_info["config"].get("method", "?"))
    with FD.FolderOutput(cfg.out, STAGE, cfg.force) as out:
        run_info["dest"] = out.path
        rows = _run_trials(cfg, run_info, progress)
        res.trials = rows
        phantom = None
        for r in rows:
            if r["file"]:
                with F.open_h5(out.path / r["file"]) as f:
                    phantom = F.attr_str(f[F.PHANTOM].attrs.get("phantom_id", "")) or None
                break
        config = recorded_config(cfg)
        identity = {"run": str(cfg.run), "run_manifest": FD.manifest_record(cfg.run),
                    "checkpoint": run_info["checkpoint_record"], "c0_id": (run_info["c0"] or {}).get("id")}
        inputs = [identity["run_manifest"], run_info["checkpoint_record"]]
        F.write_json(out.path / runs.ROLLOUTS_INDEX, {
            **F.Provenance(runs.ROLLOUTS_FORMAT, STAGE, config, inputs).to_json(), **identity,
            "method": res.method, "runtime": cfg.runtime.label(), "phantom_id": phantom, "trials": rows})
        out.publish(config, inputs, **identity)
    return res


def recorded_config(cfg: RolloutConfig) -> dict[str, Any]:
    """The config rollout files record: without --out, --workers and --force, which cannot change
    a trial, so the same rollouts written anywhere are the same bytes (nor the online fit's
    settings where re-calibration is off)."""
    skip = ("out", "workers", "force") + (("online",) if cfg.runtime.recalibrate == "off" else ())
    recorded = {k: v for k, v in to_jsonable(cfg).items() if k not in skip}
    return {**recorded, "drift": cfg.drift_on}  # the rig's default resolved


def _run_trials(cfg: RolloutConfig, run_info: dict[str, Any], progress: ProgressFn) -> list[dict]:
    jobs = [(cfg, run_info, i) for i in range(cfg.trials)]
    progress("rollouts", 0, cfg.trials)
    rows = []
    if cfg.workers == 1:
        for i, job in enumerate(jobs):
            rows.append(run_trial(*job))
            progress("rollouts", i + 1, cfg.trials)
        return rows
    import multiprocessing as mp

    # spawn, not fork: the caller may hold torch's thread pools (rcmact demo trains in this
    # process first), and a forked child can deadlock on their locks
    with ProcessPoolExecutor(cfg.workers, mp_context=mp.get_context("spawn")) as pool:
        for i, r in enumerate(pool.map(_worker, jobs)):
            rows.append(r)
            progress("rollouts", i + 1, cfg.trials)
    return rows
