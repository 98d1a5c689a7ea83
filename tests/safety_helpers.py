"""A deliberately bad policy, and scripted deployment trials through the safety filter.

The bad policy is any policy's targets made unsafe in one of two ways:
  retina  every target pushed `push_mm` down toward the retina (C0 z, the policy's own frame)
  noise   N(0, noise_mm) added to x, y and z of every target (robot frame)
The scripted trial is the expert's plan (tests/failure_helpers.py, mode "success") sent as a
policy would send it: one target per 15 Hz control period, held for the 60 Hz steps between,
optionally made bad, optionally through the filter, recorded like a rollout.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable, Optional

import numpy as np

from rcmact_cli.policy.safety import SafetyConfig, SafetyFilter
from rcmact_cli.sim.env import EyeSimEnv
from rcmact_cli.core.geometry import calibrate_points
from tests.failure_helpers import scripted_targets

BAD_MODES = ("retina", "noise")


def perturb(target: np.ndarray, R: np.ndarray, mode: str, rng: np.random.Generator,
            push_mm: float = 1.0, noise_mm: float = 0.5) -> np.ndarray:
    """A robot-frame target (5,) made bad; R is the policy's robot/eye rotation (p_robot = R p_C0 + d)."""
    out = np.array(target, dtype=np.float64)
    if mode == "retina":
        out[:3] -= R @ np.array([0.0, 0.0, push_mm])
    elif mode == "noise":
        out[:3] += rng.normal(size=3) * noise_mm
    else:
        raise ValueError(f"mode must be one of {BAD_MODES}, got {mode!r}")
    return out


def make_policy_bad(monkeypatch, mode: str, seed: int = 0, **kw) -> None:
    """Patch Policy.act so every deployed policy in this process sends bad targets."""
    from rcmact_cli.policy.runtime import Policy

    good = Policy.act
    rng = np.random.default_rng(seed)

    def act(self, observation, t_s=None):
        return perturb(good(self, observation, t_s), self.R, mode, rng, **kw)

    monkeypatch.setattr(Policy, "act", act)


def scripted_trial(env: EyeSimEnv, seed: int, bad: Optional[str] = None,
                   safety: Optional[SafetyConfig] = None, drift: bool = False, control_hz: float = 15.0,
                   track: Optional[Callable[[EyeSimEnv, float], Any]] = None,
                   on_step: Optional[Callable[[EyeSimEnv, Any], None]] = None, sensed_retina: bool = False,
                   **kw) -> dict[str, Any]:
    """One scripted trial; returns its outcome, retina contact steps, least true clearance (mm)
    and the filter's interventions (None without the filter). The filter maps its zones with the
    episode-start transform; `track(env, t)`, called at every target, may return a newer (R, d).
    Its retina is the phantom model's, or with `sensed_retina` the episode's own (what sensing the
    surface would give at best).
    With `on_step(env, observation)` the cameras run (the env must render) and every 60 Hz
    observation goes to it."""
    rng = np.random.default_rng([seed, 0])
    env.reset(rng, drift=drift)
    fids = env.touch_fiducials(rng, 0.01)
    traj = scripted_targets(env, rng, "success")
    traj[:, :3] = traj[:, :3] @ env.R0.T + env.d0  # steered in the start frame, as the policy is
    traj = np.concatenate([traj, np.repeat(traj[-1:], int(1.0 / env.dt_ctrl), axis=0)])
    guard = None
    if safety is not None:
        guard = SafetyFilter(safety, env.g, (env.rcm_robot, env.R_rcm_robot), env.config.limits,
                             env.retina if sensed_retina else env.rig.phantom_retina())
        fit = calibrate_points(env.g.fiducials(), {i: p for i, (p, _) in fids.items()}, 3, Path(f"seed {seed}"))
        guard.reset((fit["R"], fit["d"]), env.qpos_robot(), 0.0)  # as the rollout stage fits its zones
    bad_rng = np.random.default_rng([seed, 1])
    every = max(1, int(round(env.config.control_hz / control_hz)))
    contact_steps, clear, target = 0, np.inf, None
    for k, planned in enumerate(traj):
        if k % every == 0:
            target = planned if bad is None else perturb(planned, env.R0, bad, bad_rng, **kw)
            if guard is not None:
                new = None if track is None else track(env, k * env.dt_ctrl)
                if new is not None:
                    guard.set_transform(new, k * env.dt_ctrl)
                target = guard(target, env.qpos_robot(), k * env.dt_ctrl).sent
        obs, info = env.step(target, render=on_step is not None)
        if on_step is not None:
            on_step(env, obs)
        contact_steps += info.contacts["floor_count"] > 0
        clear = min(clear, float(env.surface_clearance(env.tool_points_c0()).min()))
    return {"outcome": env.outcome().to_dict(), "contact_steps": int(contact_steps),
            "min_clearance_mm": clear, "interventions": None if guard is None else len(guard.log),
            "counts": None if guard is None else guard.counts()}
