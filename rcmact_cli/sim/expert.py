"""The scripted surgeon: fiducial touches, then grasp the black ring and place it in the orange one.

Human-like but uniform enough to imitate from 30 demonstrations: every episode uses the
same strategy (vertical approach from a fixed hover height, grasp on the rim point whose
radial direction is across the shaft, vertical lift, carry, vertical lower, release),
with minimum-jerk segments (Flash & Hogan 1985), a per-episode speed factor, hand tremor
scaled down by the motion-scaling factor, small overshoot corrections, a randomised
grasp point and small roll and placement errors.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from rcmact_cli.core.config import doc
from rcmact_cli.sim.controller import roll_for_closing_axis


@dataclass(frozen=True)
class ExpertConfig:
    """How the scripted expert moves."""

    speed_min: float = doc(0.85, "Slowest per-episode speed factor (1 = nominal timing).")
    speed_max: float = doc(1.15, "Fastest per-episode speed factor.")
    motion_scale_min: float = doc(1 / 35, "Smallest per-episode motion-scaling factor (instrument/hand).")
    motion_scale_max: float = doc(1 / 25, "Largest per-episode motion-scaling factor.")
    hand_tremor_mm: float = doc(0.15, "Hand tremor amplitude before motion scaling (mm; ~0.18 mm RMS in surgeons).")
    overshoot_mm: float = doc(0.12, "Largest overshoot at the end of a reach, corrected after (mm).")
    grasp_spread_deg: float = doc(20.0, "Grasp point spread on the rim about the nominal point (deg).")
    roll_noise_deg: float = doc(1.5, "Std of the roll error at the grasp (deg).")
    place_noise_mm: float = doc(0.08, "Std of the placement error over the orange ring (mm).")
    hover_height_mm: float = doc(2.5, "Tip height for approach, lift and carry (mm above the floor).")
    grasp_clearance_mm: float = doc(0.15, "Tip height above the wire centre at the grasp (mm); mid-window of the pad-length rule, pads clear of the floor.")
    release_height_mm: float = doc(0.1, "Tip height above the grasp height at release; the ring is set down on the floor first (mm).")
    dart_noise_mm: float = doc(0.0, "DART (Laskey et al. 2017): std of a smooth random offset added to the "
                                    "executed tip position, not to the recorded action, so the demos show "
                                    "the expert correcting from off-plan states; faded out before the "
                                    "closure and off while the gripper is closed. 0 = off.")
    dart_tau_s: float = doc(0.5, "Correlation time of the DART offset (s; an Ornstein-Uhlenbeck process).")


def min_jerk_path(points: Sequence[np.ndarray], durations: Sequence[float], dt: float) -> np.ndarray:
    """Samples every dt of minimum-jerk segments through `points` (the start point excluded)."""
    out = []
    for a, b, T in zip(points[:-1], points[1:], durations):
        a, b = np.asarray(a, float), np.asarray(b, float)
        n = max(1, int(round(T / dt)))
        tau = np.arange(1, n + 1) / n
        s = 10 * tau ** 3 - 15 * tau ** 4 + 6 * tau ** 5  # (n,)
        out.append(a + (b - a) * s[:, None])
    return np.concatenate(out) if out else np.zeros((0, len(points[0])))


def wrap_angle(x: float) -> float:
    """x (rad) wrapped to [-pi, pi)."""
    return (x + np.pi) % (2 * np.pi) - np.pi


def dart_fade(t_close, t):
    """DART's gate before a closure at t_close (s): 1 until 1 s before, 0 from 0.3 s before."""
    return np.clip((t_close - 0.3 - t) / 0.7, 0.0, 1.0)


def grasp_plan(env, rng: np.random.Generator, cfg: ExpertConfig) -> dict[str, Any]:
    """Where and how the expert grasps and places (C0): grasp point, roll, drop point."""
    g = env.g
    bc = env.ring_pose("black")[0]
    oc = env.ring_pose("orange")[0]
    # Nominal grasp point: the rim point whose radial direction is across the shaft, so the
    # jaws can close radially with the shaft in its natural tilt.
    psi = np.arctan2(bc[1] - env.port[1], bc[0] - env.port[0])
    phi = psi + np.pi / 2 + np.radians(rng.uniform(-cfg.grasp_spread_deg, cfg.grasp_spread_deg))
    if env.retina.curved:  # the ring lies tilted on the bowl: its rim point, seen in its plane
        from rcmact_cli.sim.grasp import quat_to_mat

        G, theta = tilted_rim_grasp(env, bc, quat_to_mat(env.ring_pose("black")[1]), phi,
                                    cfg.grasp_clearance_mm)
    else:
        z_g = g.black.wire_diameter / 2 + cfg.grasp_clearance_mm
        G, theta = rim_grasp(env, bc, phi, z_g)
    theta += np.radians(rng.normal() * cfg.roll_noise_deg)
    target_xy = oc[:2] + (G[:2] - bc[:2]) + rng.normal(size=2) * cfg.place_noise_mm
    return {"grasp_point": G, "theta": float(theta), "drop_xy": target_xy, "phi": float(phi)}


def rim_grasp(env, centre: np.ndarray, phi: float, z: float) -> tuple[np.ndarray, float]:
    """The black ring's rim point at azimuth phi (rad, C0) at tip height z, and the roll that
    closes the jaws radially there (across the wire, perpendicular to the shaft)."""
    radial = np.array([np.cos(phi), np.sin(phi), 0.0])
    G = np.array([centre[0], centre[1], z]) + env.g.black.centre_radius * radial
    s = G - env.port
    s /= np.linalg.norm(s)
    c = np.cross(s, np.cross([0.0, 0.0, 1.0], radial))
    c /= np.linalg.norm(c)
    return G, roll_for_closing_axis(env.port, env.R_nom, G, c, near=0.0)


def tilted_rim_grasp(env, centre: np.ndarray, R_ring: np.ndarray, phi: float,
                     clearance: float) -> tuple[np.ndarray, float]:
    """On a tilted ring (pose centre, R_ring): the rim point whose direction from the centre,
    in the ring's plane, is seen from above at azimuth phi, with the tip `clearance` above the
    wire there, and the roll that closes the jaws radially in the ring's plane."""
    n = R_ring[:, 2]
    h = np.array([np.cos(phi), np.sin(phi), 0.0])
    radial = h - (h @ n) * n
    radial /= np.linalg.norm(radial)
    G = centre + env.g.black.centre_radius * radial + np.array([0.0, 0.0, clearance])
    s = G - env.port
    s /= np.linalg.norm(s)
    c = np.cross(s, np.cross(n, radial))
    c /= np.linalg.norm(c)
    return G, roll_for_closing_axis(env.port, env.R_nom, G, c, near=0.0)


def plan_task(env, rng: np.random.Generator, cfg: ExpertConfig) -> tuple[np.ndarray, dict[str, Any]]:
    """The task-part target trajectory (n, 5) in C0 (theta rad, gripper 0..1) and its plan."""
    dt = env.dt_ctrl
    plan = grasp_plan(env, rng, cfg)
    speed = rng.uniform(cfg.speed_min, cfg.speed_max)
    G, th, T = plan["grasp_point"], plan["theta"], plan["drop_xy"]
    zh, zg = cfg.hover_height_mm, G[2]
    zr = zg + cfg.release_height_mm
    if env.retina.curved:
        # Heights from the retina under each point: hover above the higher one; set the ring
        # down 0.2 mm lower than the drop point's height difference says, so that it meets the
        # bowl (which pushes it up in the grip) whatever tilt it has there, as on the flat floor.
        hg, ht = (float(env.retina.height(*xy)) for xy in (G[:2], T))
        zh = max(hg, ht) + cfg.hover_height_mm
        zr = zg + (ht - hg) + cfg.release_height_mm - 0.2
    start = np.concatenate([env.to_c0(env.ctrl.cmd[:3]), env.ctrl.cmd[3:5]])

    def q(xy, z, theta, grip):
        return np.array([xy[0], xy[1], z, theta, grip])

    def overshoot(frm, to):
        v = np.asarray(to[:2]) - np.asarray(frm[:2])
        return to[:2] + v / max(np.linalg.norm(v), 1e-9) * rng.uniform(0.3, 1.0) * cfg.overshoot_mm

    hover_g = q(G[:2], zh, th, 0)
    wps = [start, q(overshoot(start, G), zh, th, 0), hover_g, q(G[:2], zg, th, 0), q(G[:2], zg, th, 0),
           q(G[:2], zg, th, 1), q(G[:2], zg, th, 1), q(G[:2], zh, th, 1),
           q(overshoot(G, T), zh, th, 1), q(T, zh, th, 1), q(T, zr, th, 1), q(T, zr, th, 1),
           q(T, zr, th, 0), q(T, zr, th, 0), q(T, zh, th, 0), q(start[:2], start[2], th, 0)]
    base = [3.0, 0.6, 2.5, 0.3, 0.8, 0.3, 2.0, 3.5, 0.6, 2.0, 0.3, 0.6, 0.5, 1.5, 2.0]
    durations = [b / speed for b in base]
    traj = min_jerk_path(wps, durations, dt)  # (n, 5)
    # Hand tremor, seen through the motion scaling: a few 7-12 Hz sinusoids per axis.
    t = np.arange(len(traj)) * dt
    amp = cfg.hand_tremor_mm * env.motion_scale / np.sqrt(3)
    for _ in range(3):
        f = rng.uniform(7, 12, size=3)
        ph = rng.uniform(0, 2 * np.pi, size=3)
        traj[:, :3] += amp * np.sin(2 * np.pi * f * t[:, None] + ph)
    plan.update(speed=float(speed), duration_s=float(len(traj) * dt))
    return traj, plan


def dart_offsets(traj: np.ndarray, dt: float, cfg: ExpertConfig, rng: np.random.Generator) -> np.ndarray:
    """(n, 3) executed-minus-intended tip offsets (mm) for a target trajectory (n, 5).

    An Ornstein-Uhlenbeck process of std dart_noise_mm per axis, scaled by a gate that is 1
    while the gripper target is open, falls linearly to 0 over the 1 s before the gripper
    starts to close (0 from 0.3 s before), and stays 0 while the target is closed, so the
    expert's own grasp and release are executed as planned.
    """
    n = len(traj)
    sd = cfg.dart_noise_mm
    a = np.exp(-dt / cfg.dart_tau_s)
    eps = np.zeros((n, 3))
    e = rng.normal(size=3) * sd
    for i in range(n):
        e = a * e + np.sqrt(1 - a * a) * sd * rng.normal(size=3)
        eps[i] = e
    t = np.arange(n) * dt
    gate = (traj[:, 4] <= 0).astype(float)
    closing = np.flatnonzero(np.diff((traj[:, 4] > 0).astype(int)) == 1) + 1  # rows where closing starts
    for c in closing:
        gate = np.minimum(gate, np.where(t < t[c], dart_fade(t[c], t), 1.0))
    return eps * gate[:, None]


def run_expert_episode(env, seed, cfg: ExpertConfig | None = None, recorder=None,
                       rcm_offset=None, drift: bool = False, settle_s: float = 0.5,
                       render: bool = True) -> dict[str, Any]:
    """Reset, touch the fiducials, perform the task; returns the outcome and plan.

    With a recorder, the streams cover the task part (after the fiducial touches, which
    go to /fiducials with their own times), as a policy rollout does.
    """
    cfg = cfg or ExpertConfig()
    rng = np.random.default_rng(seed)
    env.reset(rng, rcm_offset=rcm_offset, drift=drift)
    env.motion_scale = float(rng.uniform(cfg.motion_scale_min, cfg.motion_scale_max))
    fids = env.touch_fiducials(rng)  # with the rig's touch errors
    traj_c0, plan = plan_task(env, rng, cfg)
    # The surgeon steers by what they see; the instrument moves in the robot frame of the
    # episode's start (drift, when on, is not compensated).
    traj = traj_c0.copy()
    traj[:, :3] = traj_c0[:, :3] @ env.R0.T + env.d0
    hold = np.repeat(traj[-1:], int(settle_s / env.dt_ctrl), axis=0)
    traj = np.concatenate([traj, hold])
    hand0 = traj[0, :3].copy()
    # DART offsets come from their own stream, so dart_noise_mm = 0 leaves every episode as before.
    offsets = (dart_offsets(traj, env.dt_ctrl, cfg, np.random.default_rng([*np.atleast_1d(seed), 7]))
               if cfg.dart_noise_mm > 0 else np.zeros((len(traj), 3)))
    if recorder is not None:
        recorder.start(env, fids)
    for target, off in zip(traj, offsets):
        executed = target.copy()
        executed[:3] += off
        obs, info = env.step(executed, render=render)
        if recorder is not None:
            hand = np.concatenate([(target[:3] - hand0) / env.motion_scale, target[3:]])
            recorder.add(obs, info, target, hand)
    outcome = env.outcome()
    return {"outcome": outcome, "plan": plan, "motion_scale": env.motion_scale,
            "task_duration_s": plan["duration_s"], "fiducials": fids}
