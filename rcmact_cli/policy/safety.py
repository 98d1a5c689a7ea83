"""The safety filter between the policy and the robot: every target in, the nearest safe one out.

    guard = SafetyFilter(SafetyConfig(), geometry, rcm=(o, R_rcm), limits=limits)
    guard.reset(transform=(R, d), qpos=q0, t_s=0.0)      # p_robot = R p_C0 + d, as Policy.reset
    for t, obs in stream:
        target = policy.act(obs, t)
        step = guard(target, obs.qpos, t, chunk_t_s=...)   # step.sent goes to the controller
        if step.stop: ...                                   # end the trial: step.stop says why

The paper keeps the robot safe with the software RCM alone and checks the phantom after the
trials; it names action-projection no-go zones near the retina and a live tool-retina
clearance as what clinical use needs (Sec. V). This layer is that projection, made explicit
so that each rule can be checked by hand. Rules, in the order they are applied:

  non_finite   a target with NaN/inf: hold position and stop the trial
  stale        no new chunk usable for more than stale_s: hold position (x, y, z, theta as
               measured, gripper as last sent)
  joint_limit  the shaft pivots about the robot's RCM within its angle, depth and roll limits
               (the controller's reachable set, sim/controller.py)
  wall         every tool point at least wall_margin_mm inside the eye sphere and below the
               optical window
  floor        every tool point at least floor_margin_mm above the retina plane z = 0 (C0),
               plus margin_growth_mm_per_sqrt_s * sqrt(time since the transform was set) for
               a transform that drifts: the tip is lifted along the C0 z axis, the nearest
               target that clears it
  speed        |v| <= max speed per channel (x, y, z together; theta; gripper)
  accel        |dv| <= max acceleration * dt per channel, and no faster than it can stop
               at the goal (|v| <= sqrt(2 a distance))
  descent      while the lowest tool point is within slow_zone_mm of the floor margin, the
               tip descends (C0 z) at most max_descent_mm_s
  rcm_offset   the port, mapped with the current transform, has moved more than
               max_rcm_offset_mm from the RCM the robot pivots about: stop the trial

Geometry is evaluated in C0 with the filter's current transform (the episode-start fit, or
an online estimate through `set_transform`), for the whole tool, not just the tip: the 16
pad corners and the shaft end of PhantomGeometry.tool_points, with the jaws as open as the
more open of the target and the measured gripper. A target no rule changes is sent
unchanged, bit for bit.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any, Optional

import h5py
import numpy as np

from rcmact_cli.core import formats as F
from rcmact_cli.core.config import doc, to_jsonable
from rcmact_cli.core.errors import ConfigError
from rcmact_cli.sim.controller import ControllerLimits, RcmController, rcm_fk, rcm_ik
from rcmact_cli.sim.scene import PhantomGeometry, Retina

REASONS = ("non_finite", "stale", "joint_limit", "wall", "floor", "speed", "accel", "descent",
           "rcm_offset")
BIT = {r: 1 << i for i, r in enumerate(REASONS)}  # a step's reasons as one int (the log's `reason`)
STOPS = ("non_finite", "rcm_offset")
_TOL = 1e-9  # a change smaller than this (mm, rad, 1) is no intervention


def reason_names(mask: int) -> list[str]:
    """The reason codes set in a bit mask."""
    return [r for r in REASONS if mask & BIT[r]]


@dataclass(frozen=True)
class SafetyConfig:
    """Limits of the safety filter (mm, s, rad; gripper 0 open .. 1 closed)."""

    floor_margin_mm: float = doc(0.07, "Least height of any tool point above the retina plane (mm): the "
                                       "episode-start fit from three 10 um touches errs by up to 0.063 mm in z "
                                       "over the floor (p99.9). The expert's open jaws reach -0.03..+0.03 mm at "
                                       "its grasp height and the grasp rule accepts the tip up to ~0.39 mm above "
                                       "the floor, so the grasp stays reachable.")
    margin_growth_mm_per_sqrt_s: float = doc(0.0, "Growth of the floor margin with the time since the transform "
                                                  "was set (mm/sqrt(s)): a bound on a random-walk drift the "
                                                  "transform does not follow (the simulator's --drift: 0.06 per axis).")
    slow_zone_mm: float = doc(0.3, "Height above the floor margin within which descent is bounded (mm).")
    max_descent_mm_s: float = doc(1.5, "Fastest descent of the tip (C0 z) inside the slow zone (mm/s).")
    wall_margin_mm: float = doc(0.3, "Least distance of any tool point inside the eye wall and the window (mm).")
    max_speed_mm_s: float = doc(6.0, "Tip speed limit of the sent targets (mm/s; the expert peaks at ~4, "
                                     "the controller at 10).")
    max_accel_mm_s2: float = doc(60.0, "Tip acceleration limit (mm/s^2; the expert's 15 Hz targets reach ~12).")
    max_roll_rad_s: float = doc(2.0, "Roll speed limit (rad/s; the expert ~1, the controller 3).")
    max_roll_accel_rad_s2: float = doc(30.0, "Roll acceleration limit (rad/s^2).")
    max_grip_per_s: float = doc(4.0, "Gripper speed limit (strokes/s; the controller's).")
    max_grip_accel_per_s2: float = doc(60.0, "Gripper acceleration limit (strokes/s^2).")
    stale_s: float = doc(0.5, "Hold position when no new chunk has become usable for this long (s; "
                              "the paper queries every 0.2 s).")
    max_rcm_offset_mm: float = doc(5.0, "Stop when the port under the current transform is this far from "
                                        "the robot's RCM (mm): a sanity bound on the transform.")
    control_hz: float = doc(15.0, "Rate of the targets (Hz): the first step's dt and the floor of later ones.")

    def __post_init__(self) -> None:
        for name in ("slow_zone_mm", "max_descent_mm_s", "max_speed_mm_s", "max_accel_mm_s2",
                     "max_roll_rad_s", "max_roll_accel_rad_s2", "max_grip_per_s", "max_grip_accel_per_s2",
                     "stale_s", "max_rcm_offset_mm", "control_hz"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(name, v, "must be positive")
        for name in ("floor_margin_mm", "wall_margin_mm", "margin_growth_mm_per_sqrt_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ConfigError(name, v, "must be >= 0")


@dataclass(frozen=True)
class SafetyStep:
    """One filtered target: what was sent, which rules changed it, and whether to stop."""

    sent: np.ndarray  # (5,) robot frame
    reasons: int  # bit mask over REASONS
    stop: Optional[str] = None  # a reason in STOPS, with a sentence, when the trial must end

    @property
    def intervened(self) -> bool:
        return self.reasons != 0


def _changed(a: np.ndarray, b: np.ndarray) -> bool:
    return bool(np.max(np.abs(np.asarray(a) - np.asarray(b))) > _TOL)


def limit_rate(goal: np.ndarray, prev: np.ndarray, v_prev: np.ndarray, dt: float, v_max: float,
               a_max: float) -> tuple[np.ndarray, int]:
    """One step from prev toward goal (vectors of one channel) under |v| <= v_max, |v - v_prev| <= a_max dt
    and |v| <= sqrt(2 a_max |goal - prev|) (stop at the goal); returns (point, reason bits)."""
    step = goal - prev
    dist = float(np.linalg.norm(step))
    v = step / dt
    speed = dist / dt
    bits = 0
    cap = min(v_max, math.sqrt(2.0 * a_max * dist))
    if speed > cap:
        v = v * (cap / speed)
        bits |= BIT["speed"] if cap == v_max else BIT["accel"]
    dv = v - v_prev
    n = float(np.linalg.norm(dv))
    if n > a_max * dt:
        v = v_prev + dv * (a_max * dt / n)
        bits |= BIT["accel"]
    return (goal.copy() if bits == 0 else prev + v * dt), bits


class SafetyFilter:
    """Projects each target onto the safe set; keeps the log of every intervention."""

    def __init__(self, config: SafetyConfig, geometry: PhantomGeometry,
                 rcm: tuple[np.ndarray, np.ndarray], limits: ControllerLimits | None = None,
                 retina: Retina | None = None):
        self.config, self.g = config, geometry
        # the surface of the no-go zone as the phantom model has it (RigProfile.phantom_retina):
        # flat z = 0, or the curved bowl; the episode's own anatomy is not known to deployment
        self.retina = retina or Retina()
        self.o = np.asarray(rcm[0], float).copy()
        self.R_rcm = np.asarray(rcm[1], float).copy()
        self.limits = limits or ControllerLimits()
        # The controller's own workspace projection: the filter sends only reachable targets.
        self._reach = RcmController(self.o, self.R_rcm, self.limits,
                                    np.concatenate([self.o + self.R_rcm[:, 2] * self.limits.min_depth_mm,
                                                    [0.0, 0.0]]), 1.0 / config.control_hz)
        self.reset()

    # --- episode state -----------------------------------------------------------------
    def reset(self, transform: tuple[np.ndarray, np.ndarray] | None = None,
              qpos: np.ndarray | None = None, t_s: float = 0.0) -> None:
        """Start an episode at the measured qpos (robot frame) with transform (R, d), None = identity."""
        self.margin_mm = self.config.floor_margin_mm  # the floor margin now (grows with margin_growth)
        self.set_transform(transform, t_s)
        self.prev = None if qpos is None else np.asarray(qpos, float).copy()
        self.v_prev = np.zeros(5)
        self.t_prev: float | None = None if qpos is None else float(t_s)
        self.log: list[tuple[float, int, np.ndarray, np.ndarray]] = []  # (t s, reasons, commanded, sent)
        self.min_clearance_mm = math.inf  # of the sent targets, under the filter's transform
        self.n_targets = 0

    def set_transform(self, transform: tuple[np.ndarray, np.ndarray] | None, t_s: float | None = None) -> None:
        """The robot/eye transform the zones are mapped with (p_robot = R p_C0 + d), as known at
        t_s (s; default the last target's time): the margin's growth restarts there."""
        self.t_transform = float(t_s) if t_s is not None else (getattr(self, "t_prev", None) or 0.0)
        if transform is None:
            self.R, self.d = np.eye(3), np.zeros(3)
        else:
            self.R = np.asarray(transform[0], float).reshape(3, 3).copy()
            self.d = np.asarray(transform[1], float).reshape(3).copy()

    # --- geometry ------------------------------------------------------------------------
    def tool_points_c0(self, q: np.ndarray, grip_measured: float | None = None) -> np.ndarray:
        """(17, 3) tool points in C0 for a robot-frame target q (5,), the jaws as open as the more
        open of q's gripper and the measured one."""
        pitch, yaw, depth = rcm_ik(self.o, self.R_rcm, q[:3])
        _, M = rcm_fk(self.o, self.R_rcm, pitch, yaw, depth, float(q[3]))
        grip = float(q[4]) if grip_measured is None else min(float(q[4]), float(grip_measured))
        h = self.g.jaw_opening / 2 * (1.0 - min(1.0, max(0.0, grip)))
        tip = (np.asarray(q[:3], float) - self.d) @ self.R  # R^T (p - d)
        return self.g.tool_points(tip, self.R.T @ M, h)

    def heights(self, P: np.ndarray) -> np.ndarray:
        """Height (mm) of C0 points P (n, 3) above the retina surface."""
        return P[:, 2] - self.retina.height(P[:, 0], P[:, 1]) if self.retina.curved else P[:, 2]

    def clearance(self, q: np.ndarray, grip_measured: float | None = None) -> float:
        """Height (mm) of the lowest tool point above the retina for target q."""
        return float(self.heights(self.tool_points_c0(q, grip_measured)).min())

    def _shift_c0(self, q: np.ndarray, dp_c0: np.ndarray) -> np.ndarray:
        out = q.copy()
        out[:3] = q[:3] + self.R @ dp_c0
        return out

    def _wall_excess(self, P: np.ndarray) -> tuple[float, float]:
        c = self.config
        r = np.sqrt(((P - self.g.eye_centre) ** 2).sum(axis=1))
        return (float(r.max() - (self.g.eye_inner_radius - c.wall_margin_mm)),
                float(P[:, 2].max() - (self.g.window_height - c.wall_margin_mm)))

    def project_workspace(self, q: np.ndarray, grip_measured: float | None = None) -> tuple[np.ndarray, int]:
        """The nearest target to q that is reachable, inside the eye and clear of the floor; reason bits."""
        bits = 0
        out = self._reach.clip_workspace(q)
        if _changed(out, q):
            bits |= BIT["joint_limit"]
        for _ in range(6):  # each move changes the shaft's tilt a little: iterate to the fixed point
            P = self.tool_points_c0(out, grip_measured)
            sphere, window = self._wall_excess(P)
            low = self.margin_mm - float(self.heights(P).min())
            if sphere <= _TOL and window <= _TOL and low <= _TOL:
                break
            if sphere > _TOL:  # toward the eye centre, by the farthest point's excess
                tip = (out[:3] - self.d) @ self.R
                u = self.g.eye_centre - tip
                out = self._shift_c0(out, u / np.linalg.norm(u) * (sphere + 1e-7))
                bits |= BIT["wall"]
            elif window > _TOL:
                out = self._shift_c0(out, np.array([0.0, 0.0, -(window + 1e-7)]))
                bits |= BIT["wall"]
            else:  # straight up off the retina: the nearest point that clears it
                out = self._shift_c0(out, np.array([0.0, 0.0, low + 1e-7]))
                bits |= BIT["floor"]
            out = self._reach.clip_workspace(out)
        return out, bits

    def is_safe(self, q: np.ndarray, grip_measured: float | None = None) -> bool:
        P = self.tool_points_c0(q, grip_measured)
        sphere, window = self._wall_excess(P)
        return sphere <= 1e-6 and window <= 1e-6 and float(self.heights(P).min()) >= self.margin_mm - 1e-6

    # --- the filter ----------------------------------------------------------------------
    def __call__(self, target: np.ndarray, qpos: np.ndarray, t_s: float,
                 chunk_t_s: float | None = None) -> SafetyStep:
        """Filter one target (5,) robot frame at time t_s (s); chunk_t_s: when the newest chunk
        became usable (None: the runtime has none yet and holds the pose itself)."""
        c = self.config
        self.n_targets += 1
        commanded = np.array(target, dtype=np.float64).reshape(-1)
        qpos = np.asarray(qpos, float)
        if self.prev is None:
            self.prev, self.t_prev = qpos.copy(), t_s - 1.0 / c.control_hz
        dt = max(t_s - self.t_prev, 1.0 / c.control_hz) if self.t_prev is not None else 1.0 / c.control_hz
        hold = np.concatenate([qpos[:4], self.prev[4:5]])
        self.margin_mm = c.floor_margin_mm + c.margin_growth_mm_per_sqrt_s * math.sqrt(max(0.0, t_s - self.t_transform))
        bits, stop = 0, None
        if commanded.shape != (5,) or not np.isfinite(commanded).all():
            bits |= BIT["non_finite"]
            stop = f"non_finite: the policy sent {np.array2string(commanded, precision=4)}"
            goal = hold
        elif chunk_t_s is not None and t_s - chunk_t_s > c.stale_s:
            bits |= BIT["stale"]
            goal = hold
        else:
            goal = commanded
        grip_meas = float(qpos[4])
        goal, b = self.project_workspace(goal, grip_meas)
        bits |= b
        sent = goal.copy()
        sent[:3], b1 = limit_rate(goal[:3], self.prev[:3], self.v_prev[:3], dt, c.max_speed_mm_s, c.max_accel_mm_s2)
        sent[3:4], b2 = limit_rate(goal[3:4], self.prev[3:4], self.v_prev[3:4], dt, c.max_roll_rad_s,
                                   c.max_roll_accel_rad_s2)
        sent[4:5], b3 = limit_rate(goal[4:5], self.prev[4:5], self.v_prev[4:5], dt, c.max_grip_per_s,
                                   c.max_grip_accel_per_s2)
        bits |= b1 | b2 | b3
        sent, b = self._bound_descent(sent, dt, grip_meas)
        bits |= b
        if b1 | b2 | b3 | b:  # the rate-limited point is off the segment to the safe goal: check again
            sent, b = self.project_workspace(sent, grip_meas)
            bits |= b
        if not self.is_safe(sent, grip_meas):  # no safe point found near: stay where the last one was
            sent = self.prev.copy()
        port_robot = self.R @ self.g.port + self.d
        off = float(np.linalg.norm(port_robot - self.o))
        if off > c.max_rcm_offset_mm and stop is None:
            bits |= BIT["rcm_offset"]
            stop = f"rcm_offset: the port is {off:.3f} mm from the robot's RCM (limit {c.max_rcm_offset_mm} mm)"
        if not (stop or _changed(sent, commanded)):
            # a limit that changed nothing is no intervention; a stale policy is logged regardless
            bits &= BIT["stale"]
            sent = commanded.copy()
        self.v_prev = (sent - self.prev) / dt
        self.prev, self.t_prev = sent.copy(), float(t_s)
        self.min_clearance_mm = min(self.min_clearance_mm, self.clearance(sent, grip_meas))
        if bits:
            self.log.append((float(t_s), bits, commanded.copy() if commanded.shape == (5,)
                             else np.full(5, np.nan), sent.copy()))
        return SafetyStep(sent, bits, stop)

    def _bound_descent(self, q: np.ndarray, dt: float, grip_measured: float) -> tuple[np.ndarray, int]:
        """Lift q so the tip descends (C0 z) at most max_descent_mm_s once the tool is in the slow zone."""
        c = self.config
        z_prev = float(((self.prev[:3] - self.d) @ self.R)[2])
        z = float(((q[:3] - self.d) @ self.R)[2])
        if z >= z_prev:
            return q, 0
        tip_above_low = z - self.clearance(q, grip_measured)  # tip height over the lowest point
        z_ok = min(z_prev - c.max_descent_mm_s * dt, self.margin_mm + c.slow_zone_mm + tip_above_low)
        if z >= z_ok - _TOL:
            return q, 0
        return self._shift_c0(q, np.array([0.0, 0.0, z_ok - z])), BIT["descent"]

    # --- the record ----------------------------------------------------------------------
    def counts(self) -> dict[str, int]:
        """Interventions per reason over the episode (a step may count under several)."""
        return {r: sum(1 for _, m, _, _ in self.log if m & BIT[r]) for r in REASONS}


def write_log(f: h5py.File, guard: SafetyFilter, t0_ns: int, stop: str | None = None) -> None:
    """/runtime/safety of an open rollout file: one row per intervention (docs/formats.md);
    t0_ns is the clock time of the filter's t = 0."""
    grp = f.create_group(F.RUNTIME_SAFETY)
    n = len(guard.log)
    rows = {"t_ns": np.asarray([t0_ns + int(round(t * 1e9)) for t, _, _, _ in guard.log], np.int64),
            "reason": np.asarray([m for _, m, _, _ in guard.log], np.int32),
            "commanded": np.asarray([c for _, _, c, _ in guard.log], np.float64).reshape(n, 5),
            "sent": np.asarray([s for _, _, _, s in guard.log], np.float64).reshape(n, 5)}
    for k, v in rows.items():
        grp.create_dataset(k, data=v, track_times=False)
    grp.attrs["reasons"] = json.dumps(list(REASONS))
    grp.attrs["counts"] = json.dumps(guard.counts(), sort_keys=True)
    grp.attrs["n_targets"] = int(guard.n_targets)
    grp.attrs["stop"] = stop or ""
    grp.attrs["config"] = json.dumps(to_jsonable(guard.config), sort_keys=True)
    grp.attrs["min_planned_clearance_mm"] = float(guard.min_clearance_mm)


def read_log(f: h5py.File) -> Optional[dict[str, Any]]:
    """/runtime/safety of an open file as arrays and decoded attrs; None where the filter was off."""
    if F.RUNTIME_SAFETY not in f:
        return None
    grp = f[F.RUNTIME_SAFETY]
    out: dict[str, Any] = {k: grp[k][()] for k in ("t_ns", "reason", "commanded", "sent")}
    for k in ("reasons", "counts", "config"):
        out[k] = json.loads(F.attr_str(grp.attrs[k]))
    out["n_targets"] = int(grp.attrs["n_targets"])
    out["stop"] = F.attr_str(grp.attrs["stop"]) or None
    out["min_planned_clearance_mm"] = float(grp.attrs["min_planned_clearance_mm"])
    return out
