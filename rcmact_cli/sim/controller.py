"""The software RCM controller: tip target [x, y, z, theta, gripper] (robot frame) -> joints.

The instrument is a chain rooted at the RCM (sim/scene.py): pitch about the RCM frame's
x, yaw about the rotated y, insertion along the rotated z, roll about the shaft, two
jaws. A tip position p therefore has the closed-form inverse
    u = R_rcm^T (p - o) / |p - o|,  yaw = asin(u_x),  pitch = atan2(-u_y, u_z),  depth = |p - o|
(dir = Rx(pitch) Ry(yaw) e_z = (sin yaw, -sin pitch cos yaw, cos pitch cos yaw)), so the
shaft passes through the RCM o for every command (zero RCM error by construction).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from rcmact_cli.core.config import doc


@dataclass(frozen=True)
class ControllerLimits:
    """Joint, speed and workspace limits of the simulated micromanipulator."""

    max_speed_mm_s: float = doc(10.0, "Tip speed limit (mm/s).")
    max_roll_rad_s: float = doc(3.0, "Roll speed limit (rad/s).")
    max_grip_per_s: float = doc(4.0, "Gripper speed limit (full strokes per s).")
    max_angle_rad: float = doc(0.85, "Pitch and yaw limit about the nominal shaft axis (rad).")
    min_depth_mm: float = doc(2.0, "Least insertion depth from the RCM (mm).")
    max_depth_mm: float = doc(28.0, "Greatest insertion depth from the RCM (mm).")
    max_roll_rad: float = doc(4 * np.pi, "Roll limit either way (rad); theta is unwrapped.")


def rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def rcm_ik(o: np.ndarray, R_rcm: np.ndarray, p: np.ndarray) -> tuple[float, float, float]:
    """(pitch, yaw, depth) putting the tip at p, for an RCM at o with frame R_rcm."""
    v = R_rcm.T @ (np.asarray(p, float) - o)
    depth = math.sqrt(float(v @ v))
    u0, u1, u2 = (float(x) / max(depth, 1e-12) for x in v)
    yaw = math.asin(min(1.0, max(-1.0, u0)))
    pitch = math.atan2(-u1, u2)
    return pitch, yaw, depth


def rcm_fk(o: np.ndarray, R_rcm: np.ndarray, pitch: float, yaw: float, depth: float,
           roll: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Tip position and tip frame (columns: closing axis, pad-width axis, shaft axis).

    Frame = R_rcm Rx(pitch) Ry(yaw) Rz(roll), written out (scalar math: this runs
    several times per control step).
    """
    ca, sa = math.cos(pitch), math.sin(pitch)
    cb, sb = math.cos(yaw), math.sin(yaw)
    cr, sr = math.cos(roll), math.sin(roll)
    M = np.array([[cb * cr, -cb * sr, sb],
                  [sa * sb * cr + ca * sr, -sa * sb * sr + ca * cr, -sa * cb],
                  [-ca * sb * cr + sa * sr, ca * sb * sr + sa * cr, ca * cb]])
    R = R_rcm @ M
    return o + depth * R[:, 2], R


def roll_for_closing_axis(o: np.ndarray, R_rcm: np.ndarray, p: np.ndarray, c: np.ndarray,
                          near: float = 0.0) -> float:
    """The roll that turns the jaw closing axis onto +-c at tip position p, nearest `near`."""
    pitch, yaw, depth = rcm_ik(o, R_rcm, p)
    _, R0 = rcm_fk(o, R_rcm, pitch, yaw, depth, 0.0)
    th = float(np.arctan2(R0[:, 1] @ c, R0[:, 0] @ c))
    th = (th - near + np.pi / 2) % np.pi - np.pi / 2 + near  # closing axis is +-c: period pi
    return th


class RcmController:
    """Rate-limits a tip target and maps it to joint positions through the RCM.

    Everything is in the robot frame: `o` and `R_rcm` are where the robot registered
    its RCM at insertion. The controller never sees the eye frame.
    """

    def __init__(self, o: np.ndarray, R_rcm: np.ndarray, limits: ControllerLimits,
                 q0: np.ndarray, dt: float):
        self.o = np.asarray(o, float).copy()
        self.R = np.asarray(R_rcm, float).copy()
        self.limits = limits
        self.dt = dt
        self.cmd = self.clip_workspace(np.asarray(q0, float).copy())

    def clip_workspace(self, q: np.ndarray) -> np.ndarray:
        """Project a tip target onto the reachable set (angle, depth, roll, gripper limits)."""
        L = self.limits
        q = q.copy()
        pitch, yaw, depth = rcm_ik(self.o, self.R, q[:3])
        a = L.max_angle_rad
        if abs(pitch) > a or abs(yaw) > a or not L.min_depth_mm <= depth <= L.max_depth_mm:
            pitch, yaw = min(a, max(-a, pitch)), min(a, max(-a, yaw))
            depth = min(L.max_depth_mm, max(L.min_depth_mm, depth))
            q[:3] = rcm_fk(self.o, self.R, pitch, yaw, depth)[0]
        self._ik = (tuple(q[:3]), (pitch, yaw, depth))  # joints() reuses this solution
        q[3] = min(L.max_roll_rad, max(-L.max_roll_rad, float(q[3])))
        q[4] = min(1.0, max(0.0, float(q[4])))
        return q

    def update(self, target: np.ndarray) -> np.ndarray:
        """Move the command one control period toward `target`; return the new command (5,)."""
        L, dt = self.limits, self.dt
        target = np.asarray(target, float)
        if target.shape != (5,) or not np.isfinite(target).all():
            raise ValueError(f"target must be 5 finite numbers, got {target!r}")
        step = target[:3] - self.cmd[:3]
        n = float(np.linalg.norm(step))
        vmax = L.max_speed_mm_s * dt
        new = self.cmd.copy()
        new[:3] += step if n <= vmax else step * (vmax / n)
        dr, dg = L.max_roll_rad_s * dt, L.max_grip_per_s * dt
        new[3] += min(dr, max(-dr, float(target[3] - self.cmd[3])))
        new[4] += min(dg, max(-dg, float(target[4] - self.cmd[4])))
        self.cmd = self.clip_workspace(new)
        return self.cmd.copy()

    def joints(self, q: np.ndarray | None = None) -> tuple[float, float, float, float]:
        """(pitch, yaw, depth, roll) of a command (the current one by default)."""
        q = self.cmd if q is None else q
        key, sol = getattr(self, "_ik", (None, None))
        if key != tuple(q[:3]):
            sol = rcm_ik(self.o, self.R, q[:3])
        return (*sol, float(q[3]))
