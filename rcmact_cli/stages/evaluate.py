"""Evaluate: the paper's Table I metrics, offline and in deployment (Sec. IV-B).

Offline (`--episodes`): on the run's held-out episodes, the policy is run along each expert
episode's recorded observations, with the same query rate and action buffer as in
deployment, and its executed action trajectory is compared with the expert's:
  MSE        (1/T) sum_t ||a_pred,t - a_expert,t||^2 over the 5-D action, each dimension
             divided by the training std (normalised units, eq. 5);
  grasp deviation  ||p_policy - p_expert|| (mm) of the commanded tip position at each one's
             grasp frame, the first frame its gripper command exceeds 0.5 (eq. 6), with its
             in-plane (xy) and depth (z) parts;
  grasping latency |t_policy,grasp - t_expert,grasp| in frames (eq. 7).
Positions are compared in the frame of the episode file (C0 for calibrated episodes). Each
query's latent is z = 0, or with `latent = "sample"` (a --config file) a draw z ~ N(0, I) as
the runtime of the same name makes it (the paper's "w. Encoder" row), seeded by (seed, k) for
the k-th replayed episode; the first-frame probe stays at z = 0.

Deployment (`--rollouts DIR`): from the trial files' /truth: black-ring grasps, orange-ring
reaches, full-task successes and completion time (median, IQR over successes), written to
RUN/eval/deploy-<DIR name>.json, so one run holds a deployment per runtime it was tried under.
  reach: at some control step the tip is inside the orange ring's hole in plane
         (centre distance < inner radius) and below the hover height (z < 1.5 mm above
         the floor), with the black ring held or not (Table I caption: reach is counted
         independently of grasp success).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

import h5py
import numpy as np

from rcmact_cli import __version__
from rcmact_cli.core import folders as FD
from rcmact_cli.core import formats as F
from rcmact_cli.core import runs as RN
from rcmact_cli.core.config import ProgressFn, doc, progress_or_default, to_jsonable
from rcmact_cli.core.errors import ConfigError, InputError
from rcmact_cli.core.runs import CHECKPOINTS, read_run
from rcmact_cli.policy.data import grasp_frame
from rcmact_cli.policy.buffer import WEIGHTINGS
from rcmact_cli.policy.runtime import LATENTS

STAGE = "evaluate"
REACH_MAX_Z_MM = 1.5
METRICS = ("mse", "grasp_deviation_mm", "grasp_deviation_xy_mm", "grasp_deviation_z_mm",
           "grasping_latency_frames")


@dataclass(frozen=True)
class EvaluateConfig:
    run: Path = doc(help="Training run directory.")
    episodes: Optional[Path] = doc(None, help="Episode directory for offline evaluation (the run's "
                                              "held-out episodes are looked up in it).")
    rollouts: Optional[Path] = doc(None, help="Rollout directory (rcmact simulate rollout) to score.")
    query_hz: float = doc(5.0, help="Policy query rate in offline replay (as deployed).")
    weighting: str = doc("exp", help="Buffer weighting: exp, act or none.")
    m: float = doc(0.8, help="Buffer decay m.")
    n_chunks: int = doc(3, help="Chunks kept in the buffer, N.")
    latent: str = doc("zero", help="The latent z of each replayed query: zero (z = 0, as deployed by both "
                                   "runtime presets) or sample (z ~ N(0, I), the runtime's latent = sample).")
    seed: int = doc(0, help="Seed of the sampled latents: replayed episode k draws from (seed, k), as "
                            "rollout trial k does from (its seed, k).")
    all_episodes: bool = doc(False, help="Evaluate every episode found, not only the held-out "
                                         "ones (flagged in-sample in the output).")
    checkpoint: str = doc("best", help="Which checkpoint is evaluated offline: best or last.")
    out: Optional[Path] = doc(None, help="Where the deployment evaluation is written (default "
                                         "RUN/eval/deploy-<rollouts folder name>.json).")

    def __post_init__(self):
        if self.episodes is None and self.rollouts is None:
            raise ConfigError("episodes", None, "give --episodes DIR, --rollouts DIR, or both")
        if self.weighting not in WEIGHTINGS:
            raise ConfigError("weighting", self.weighting, f"use one of {', '.join(WEIGHTINGS)}")
        if self.checkpoint not in CHECKPOINTS:
            raise ConfigError("checkpoint", self.checkpoint, f"use one of {', '.join(CHECKPOINTS)}")
        if self.latent not in LATENTS:
            raise ConfigError("latent", self.latent, f"use one of {', '.join(LATENTS)}")


@dataclass
class EvaluateResult:
    run: Path
    method: str
    offline: Optional[dict] = None
    deployment: Optional[dict] = None
    written: list[Path] = field(default_factory=list)


def stats(values: list[Optional[float]]) -> dict[str, Any]:
    v = np.array([x for x in values if x is not None], float)
    if len(v) == 0:
        return {"mean": None, "median": None, "std": None, "min": None, "max": None, "n": 0,
                "q1": None, "q3": None}
    return {"mean": float(v.mean()), "median": float(np.median(v)), "std": float(v.std()),
            "min": float(v.min()), "max": float(v.max()), "n": int(len(v)),
            "q1": float(np.percentile(v, 25)), "q3": float(np.percentile(v, 75))}


def episode_metrics(pred: np.ndarray, expert: np.ndarray, a_std: np.ndarray) -> dict[str, Any]:
    """Table I offline metrics of one episode from (T, 5) predicted and expert actions."""
    err = (pred - expert) / a_std  # (T, 5) normalised
    out: dict[str, Any] = {"mse": float((err ** 2).sum(1).mean()), "frames": int(len(pred))}
    ge, gp = grasp_frame(expert[:, 4]), grasp_frame(pred[:, 4])
    out.update(expert_grasp_frame=ge, policy_grasp_frame=gp)
    if ge is None or gp is None:
        out.update({k: None for k in METRICS[1:]})
        return out
    delta = pred[gp, :3] - expert[ge, :3]
    out.update(grasp_deviation_mm=float(np.linalg.norm(delta)),
               grasp_deviation_xy_mm=float(np.linalg.norm(delta[:2])),
               grasp_deviation_z_mm=float(abs(delta[2])), grasping_latency_frames=abs(gp - ge))
    return out


def first_frame_endpoint(policy, qpos0: np.ndarray, images0: dict, expert: np.ndarray) -> float:
    """Generalisation probe: the chunk predicted from the episode's first task frame alone.

    At that frame the tool rests at home in every episode, so only the images say where the
    rings are. Returns the in-plane distance (mm) between the chunk's last entry and the
    expert's action at the same time. Small on training episodes and large on held-out ones
    means the policy memorised its scenes (docs/results.md).
    """
    chunk = policy.predict_chunk(qpos0[None], {c: im[None] for c, im in images0.items()})[0]  # (K, 5)
    k = min(len(chunk), len(expert)) - 1
    return float(np.linalg.norm(chunk[k, :2] - expert[k, :2]))


def first_frame_error(policy, path: Path) -> float:
    """first_frame_endpoint of an episode file (for episodes that are not replayed)."""
    with F.open_h5(path, [F.SYNCED_FORMAT, F.CALIBRATED_FORMAT]) as f:
        s = int(f.attrs.get(F.A_TASK_START, 0))
        return first_frame_endpoint(policy, f[F.S_QPOS][s], {c: f[F.image_key(c)][s] for c in policy.cameras},
                                    f[F.S_ACTION][s:])


def replay_episode(policy, path: Path, progress: ProgressFn, task: str, seed: Any = None) -> dict[str, Any]:
    """Run the policy along one recorded episode (`seed` seeds a sampled latent); returns its metrics."""
    with F.open_h5(path, [F.SYNCED_FORMAT, F.CALIBRATED_FORMAT]) as f:
        cams = F.camera_list(f, path)
        missing = [c for c in policy.cameras if c not in cams or F.image_key(c) not in f]
        if missing:
            raise InputError(f"episode lacks camera(s) {missing} the policy uses", path, F.A_CAMERAS)
        rate = float(f.attrs[F.A_RATE_HZ])
        if abs(rate - policy.rate_hz) > 1e-6:
            raise InputError(f"episode is on a {rate:g} Hz grid, the policy was trained at "
                             f"{policy.rate_hz:g} Hz", path, F.A_RATE_HZ)
        s = int(f.attrs.get(F.A_TASK_START, 0))
        qpos, expert = f[F.S_QPOS][s:], f[F.S_ACTION][s:]
        images = {c: f[F.image_key(c)] for c in policy.cameras}
        policy.reset(None, seed)  # the file's own frame: C0 for calibrated, robot for synced files
        pred = np.empty_like(expert)
        for i in range(len(qpos)):
            obs = {"qpos": qpos[i], "images": {c: images[c][s + i] for c in policy.cameras}}
            pred[i] = policy.act(obs, i / rate)
            if i % 50 == 0:
                progress(task, i, len(qpos))
        row = episode_metrics(pred, expert, policy.abs_a_std)
        row.update(episode_id=F.episode_id(f), file=str(path), first_frame_endpoint_mm=first_frame_endpoint(
            policy, qpos[0], {c: images[c][s] for c in policy.cameras}, expert))
        return row


def evaluate_offline(cfg: EvaluateConfig, info: dict, progress: ProgressFn) -> dict[str, Any]:
    from rcmact_cli.policy.runtime import Policy, RuntimeConfig

    run_cfg = info["config"]
    source = FD.verify_folder(cfg.episodes, ("sync", "calibrate"))
    if info["calibrated"] and (source.get("c0") or {}).get("id") != info["c0"].get("id"):
        raise InputError(f"calibrated against another C0 ({(source.get('c0') or {}).get('source')}) than "
                         f"the run's training episodes ({info['c0'].get('source')}): positions would be "
                         "compared in different frames", cfg.episodes / F.MANIFEST, "c0")
    files = {}
    for p in F.list_h5(cfg.episodes, "episodes"):
        with F.open_h5(p, [F.SYNCED_FORMAT, F.CALIBRATED_FORMAT]) as f:
            files[F.episode_id(f)] = p
    split = run_cfg.get("split", {})
    held_out = list(split.get("test") or [])
    in_sample = False
    if cfg.all_episodes:
        chosen = sorted(files)
        in_sample = bool(set(chosen) & set(split.get("train", [])))
    else:
        if not held_out:
            held_out = list(split.get("val") or [])
        chosen = [e for e in held_out if e in files]
        if not chosen:
            raise InputError(f"none of the run's held-out episodes {held_out} is in this directory "
                             "(use --all-episodes to evaluate in-sample)", cfg.episodes)
    # Offline replay: the buffer as configured, no inference delay, the gripper entry as predicted.
    runtime = RuntimeConfig(name="paper", query_hz=cfg.query_hz, weighting=cfg.weighting, m=cfg.m,
                            n_chunks=cfg.n_chunks, inference_delay_ms=0.0, gripper="continuous",
                            latent=cfg.latent)
    policy = Policy.load(info["checkpoint"], runtime)
    rows = [replay_episode(policy, files[e], progress, f"offline {k + 1}/{len(chosen)} {e}", [cfg.seed, k])
            for k, e in enumerate(chosen)]
    trained = [e for e in split.get("train", []) if e in files]
    agg = {k: stats([r[k] for r in rows]) for k in METRICS + ("first_frame_endpoint_mm",)}
    probe_train = stats([first_frame_error(policy, files[e]) for e in trained])
    checkpoint = F.input_record(info["checkpoint"], info["checkpoint_sha256"])
    return {**provenance(cfg, [FD.manifest_record(cfg.run), checkpoint, FD.manifest_record(cfg.episodes)]),
            F.A_FORMAT: RN.OFFLINE_FORMAT, "run": str(cfg.run), "method": run_cfg.get("method"),
            "checkpoint": checkpoint,
            "buffer": {"weighting": cfg.weighting, "m": cfg.m, "n_chunks": cfg.n_chunks},
            "query_hz": cfg.query_hz, "latent": cfg.latent, "fiducials": info["fiducials"],
            "chunk": run_cfg.get("policy", {}).get("chunk"), "in_sample": in_sample,
            "n_no_grasp": sum(r["policy_grasp_frame"] is None for r in rows),
            "episode_files": [F.input_record(files[e], source["sha256"].get(files[e].name)) for e in chosen],
            "episodes": rows, "aggregate": agg,
            "first_frame_endpoint_mm_training_episodes": probe_train}


def reached_orange(truth: dict[str, np.ndarray], orange_inner_radius: float) -> bool:
    tip, orange = truth["tip"], truth["rings/orange/pos"]
    inside = np.hypot(*(tip[:, :2] - orange[:, :2]).T) < orange_inner_radius
    return bool((inside & (tip[:, 2] < REACH_MAX_Z_MM)).any())


def score_trial(path: Path) -> dict[str, Any]:
    """Deployment columns of one recorded trial, from its /truth."""
    from rcmact_cli.policy.online import read_transform, summary
    from rcmact_cli.policy.safety import read_log
    from rcmact_cli.sim.recorder import read_truth

    with F.open_h5(path, [F.RAW_FORMAT]) as f:
        if F.TRUTH not in f:
            raise InputError("has no /truth group: not a simulated rollout", path, "/truth")
        truth = read_truth(f)
        geometry = json.loads(F.attr_str(f[F.PHANTOM].attrs.get("geometry", "null")) or "null")
        safety = read_log(f)
        transform = read_transform(f)
    outcome = truth.get("outcome", {})
    r_orange = _orange_inner_radius(geometry)
    clearance = truth.get("floor_clearance")
    return {"grasped": bool(outcome.get("grasped")), "reached": reached_orange(truth, r_orange),
            "success": bool(outcome.get("success")), "cause": outcome.get("cause"),
            "completion_time_s": outcome.get("completion_time_s"),
            # Retina contact: control steps with any tool point below the floor (/truth/contacts).
            "retina_contact_steps": int((truth["contacts/floor_count"] > 0).sum()),
            "min_clearance_mm": float(clearance.min()) if clearance is not None and len(clearance) else None,
            "interventions": None if safety is None else len(safety["reason"]),
            "safety_counts": None if safety is None else {k: v for k, v in safety["counts"].items() if v},
            "safety_stop": None if safety is None else safety["stop"],
            # Online re-calibration (/runtime/transform): the estimate's tip-position error against the truth.
            **({} if transform is None else {"recalibration": summary(transform)})}


def _orange_inner_radius(geometry: Optional[dict]) -> float:
    if geometry and "orange_ring" in geometry:
        return geometry["orange_ring"]["inner_diameter_mm"] / 2
    from rcmact_cli.sim.scene import PhantomGeometry

    return PhantomGeometry().orange.inner_diameter / 2


def provenance(cfg: EvaluateConfig, inputs: list[dict[str, str]]) -> dict[str, Any]:
    """The provenance keys of an evaluation file (the format is set by the caller)."""
    return {F.A_VERSION: F.FORMAT_VERSION, F.A_STAGE: STAGE, F.A_RCMACT_VERSION: __version__,
            F.A_CONFIG: to_jsonable(cfg), F.A_INPUTS: inputs}


def check_rollouts_identity(index: dict[str, Any], info: dict[str, Any], path: Path) -> None:
    """Refuse rollouts made from another run, or from a checkpoint the run does not hold now."""
    run_manifest = FD.manifest_record(info["run"])["sha256"]
    if (index.get("run_manifest") or {}).get("sha256") != run_manifest:
        raise InputError(f"rollouts were made from run {index.get('run')}, whose manifest is not "
                         f"{info['run']}'s: they are another run's deployment", path, "run_manifest")
    sha = (index.get("checkpoint") or {}).get("sha256")
    if sha not in info["manifest"]["sha256"].values():
        raise InputError(f"rollouts were made from checkpoint {str(sha)[:12]}, which {info['run']} does "
                         "not hold", path, "checkpoint")


def evaluate_deployment(cfg: EvaluateConfig, info: dict, progress: ProgressFn) -> dict[str, Any]:
    RN.verify_rollouts(cfg.rollouts)
    index = RN.read_rollouts(cfg.rollouts)
    check_rollouts_identity(index, info, cfg.rollouts / RN.ROLLOUTS_INDEX)
    if info["phantom_id"] and index.get("phantom_id") and index["phantom_id"] != info["phantom_id"]:
        raise InputError(f"rollouts come from phantom {index['phantom_id']}, the run was trained on "
                         f"phantom {info['phantom_id']}", cfg.rollouts / RN.ROLLOUTS_INDEX, "phantom_id")
    trials = []
    for k, t in enumerate(index["trials"]):
        progress("score rollouts", k, len(index["trials"]))
        row = {"trial": t["trial"], "file": t.get("file"), "seed": t.get("seed"),
               "crashed": bool(t.get("crashed")), "reason": t.get("reason")}
        if t.get("crashed") or not t.get("file"):
            row.update(grasped=False, reached=False, success=False, completion_time_s=None,
                       cause="crashed", retina_contact_steps=None, min_clearance_mm=None,
                       interventions=None, safety_counts=None, safety_stop=None)
        else:
            row.update(score_trial(cfg.rollouts / t["file"]))
        trials.append(row)
    rconf = index.get(F.A_CONFIG, {})
    rt = rconf.get("runtime") or {}
    times = [t["completion_time_s"] for t in trials if t["success"]]
    return {**provenance(cfg, [FD.manifest_record(cfg.run), FD.manifest_record(cfg.rollouts)]),
            F.A_FORMAT: RN.DEPLOYMENT_FORMAT, "run": str(cfg.run), "checkpoint": index.get("checkpoint"),
            "method": info["config"].get("method"), "rollouts": str(cfg.rollouts),
            "buffer": {"weighting": rt.get("weighting"), "m": rt.get("m"), "n_chunks": rt.get("n_chunks")},
            "runtime": RN.runtime_of(index),
            "fiducials": rconf.get("fiducials") or info["fiducials"], "drift": bool(rconf.get("drift")),
            "safety": rconf.get("safety"),
            "chunk": info["config"].get("policy", {}).get("chunk"),
            "n_trials": len(trials), "trials": trials,
            "totals": {"grasp": sum(t["grasped"] for t in trials),
                       "reach": sum(t["reached"] for t in trials),
                       "success": sum(t["success"] for t in trials), "n": len(trials),
                       "retina_contact_trials": sum(bool(t["retina_contact_steps"]) for t in trials),
                       "interventions": (sum(t["interventions"] for t in trials if t["interventions"] is not None)
                                         if any(t["interventions"] is not None for t in trials) else None)},
            "completion_time_s": {k: stats(times)[k] for k in ("median", "q1", "q3", "n")}}


def run(cfg: EvaluateConfig, progress: Optional[ProgressFn] = None) -> EvaluateResult:
    """Score the run offline and/or in deployment; write RUN/eval/offline.json and the
    deployment's RUN/eval/deploy-<rollouts name>.json (or cfg.out)."""
    progress = progress_or_default(progress)
    info = read_run(cfg.run, cfg.checkpoint)
    info["run"] = cfg.run
    FD.remove_temp_files(cfg.run / RN.EVAL_DIR)
    res = EvaluateResult(run=cfg.run, method=info["config"].get("method", "?"))
    if cfg.episodes is not None:
        res.offline = evaluate_offline(cfg, info, progress)
        F.write_json(RN.offline_path(cfg.run), res.offline)
        res.written.append(RN.offline_path(cfg.run))
    if cfg.rollouts is not None:
        res.deployment = evaluate_deployment(cfg, info, progress)
        path = cfg.out or RN.deployment_path(cfg.run, cfg.rollouts)
        F.write_json(path, res.deployment)
        res.written.append(path)
    return res
