"""Scripted rollouts with known failure causes, written like `rcmact simulate rollout` writes them.

Each script is the expert's own plan (sim/expert.py) with one deliberate error, so the
failure has one cause the classifier must find in the recorded data:
  above_rim   the jaws close `dz` mm higher than the expert's grasp point (~0.7 mm above the rim)
  misreach    the tip goes `offset` mm beside the ring centre, across the closing axis, so
              the wire is not between the jaws
  yaw         the roll is off by `yaw_deg` at the grasp: the ring is caught but slips once lifted
  success     the expert's plan unchanged
  reclose     the expert's plan, then the jaws close again in the air above the placed ring
  hold        the expert's plan without the release: the ring is still held at the end
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from rcmact_cli.core import folders as FD
from rcmact_cli.core import formats as F
from rcmact_cli.sim.env import EnvConfig, EyeSimEnv
from rcmact_cli.sim.expert import ExpertConfig, min_jerk_path
from rcmact_cli.sim.expert import grasp_plan
from rcmact_cli.sim.recorder import Recorder
from rcmact_cli.sim.rig import IDEAL

# The scripted trials test the classifier, not the rig: the ideal rig keeps them as scripted
# (its random-walk drift gives the drifted trial its > 0.2 mm).
SMALL = EnvConfig(image_width=32, image_height=24, rig=IDEAL)


def scripted_targets(env: EyeSimEnv, rng: np.random.Generator, mode: str, **kw) -> np.ndarray:
    """The task's target trajectory (n, 5) in C0 with one deliberate error (see module doc)."""
    plan = grasp_plan(env, rng, ExpertConfig())
    G, th, T = plan["grasp_point"].copy(), plan["theta"], plan["drop_xy"]
    bc = env.ring_pose("black")[0]
    if mode == "above_rim":
        G[2] += kw.get("dz", 0.75)
    elif mode == "misreach":
        radial = (G[:2] - bc[:2]) / np.linalg.norm(G[:2] - bc[:2])
        across = np.array([-radial[1], radial[0]])
        G[:2] = bc[:2] + kw.get("offset", 0.5) * across
    elif mode == "yaw":
        th += np.radians(kw.get("yaw_deg", 15.0))
    elif mode not in ("success", "reclose", "hold"):
        raise ValueError(mode)
    start = np.concatenate([env.to_c0(env.ctrl.cmd[:3]), env.ctrl.cmd[3:5]])
    zh, zr = 2.5, G[2] + 0.3

    def q(xy, z, grip):
        return np.array([xy[0], xy[1], z, th, grip])

    wps = [start, q(G[:2], zh, 0), q(G[:2], G[2], 0), q(G[:2], G[2], 0), q(G[:2], G[2], 1),
           q(G[:2], G[2], 1), q(G[:2], zh, 1), q(T, zh, 1), q(T, zr, 1), q(T, zr, 0), q(T, zr, 0),
           q(T, zh, 0)]
    durations = [2.0, 1.5, 0.3, 0.6, 0.3, 1.2, 2.0, 1.2, 0.3, 0.5, 0.8]
    if mode == "reclose":
        wps += [q(T, zh, 1), q(T, zh, 1)]
        durations += [0.3, 0.5]
    elif mode == "hold":
        for w in wps[9:]:
            w[4] = 1.0
    return min_jerk_path(wps, durations, env.dt_ctrl)


def write_scripted_rollout(env: EyeSimEnv, path: Path, seed: int, mode: str, drift: bool = False,
                           render: bool = True, **kw) -> dict[str, Any]:
    """Run one scripted trial and write it as a rollout file; returns its rollouts.json row."""
    rng = np.random.default_rng([seed, 0])
    env.reset(rng, drift=drift)
    fids = env.touch_fiducials(rng)
    traj = scripted_targets(env, rng, mode, **kw)
    traj[:, :3] = traj[:, :3] @ env.R0.T + env.d0  # steered in the start frame, as the policy is
    rec = Recorder()
    rec.start(env, fids)
    for target in traj:
        obs, info = env.step(target, render=render)
        rec.add(obs, info, target)
    outcome = env.outcome().to_dict()
    outcome["completion_time_s"] = float(len(traj) * env.dt_ctrl) if outcome["success"] else None
    prov = F.Provenance(format=F.RAW_FORMAT, stage="test rollout", config={"mode": mode, **kw},
                        inputs=[])
    rec.write(path, path.stem, prov, outcome, extra={"seed": [seed, 0]})
    return {"trial": int(path.stem.split("_")[-1]), "file": path.name, "seed": [seed, 0],
            "crashed": False, "reason": None, "outcome": outcome}


def write_rollouts_index(out: Path, rows: list[dict[str, Any]], phantom_id: str | None) -> Path:
    """ROLLOUTS/rollouts.json as the rollout stage writes it."""
    path = out / "rollouts.json"
    F.write_json(path, {F.A_FORMAT: "rcmact-rollouts", F.A_VERSION: 1, F.A_STAGE: "rollout",
                        "run": "RUN", "phantom_id": phantom_id, "trials": rows})
    FD.write_manifest(out, "rollout", {}, [], ignore=("failures.json",))  # the folder is complete
    return path


def phantom_of(path: Path) -> str:
    with F.open_h5(path) as f:
        return F.attr_str(f[F.PHANTOM].attrs["phantom_id"])


def truth_outcome(path: Path) -> dict[str, Any]:
    with F.open_h5(path) as f:
        return json.loads(F.attr_str(f[F.TRUTH].attrs["outcome"]))
