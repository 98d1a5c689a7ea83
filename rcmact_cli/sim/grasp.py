"""The geometric grasp model and the task's success rules.

At the millimetre scale MuJoCo's contact model pushes light jaws through a 0.3 mm wire or
lets the ring creep out (reference notes, simulation.md sec. 1), so jaw-ring contact is
replaced by geometry (the SurRoL/AMBF "grasp assist", made strict). When the closing jaws'
gap shrinks to the wire diameter, the ring is attached to the jaws only if the rim really
lies between them, and the result depends on nothing but poses:

  e = P - tip, P the wire centreline point nearest the tip, in the tip frame (c closing
  axis, w pad-width axis, s shaft axis):
  1. |e_s| <= pad_length / 2         else "above_rim" / "below_rim" (pads close on air) when
                                      the tip is over the wire (in the ring plane within
                                      h_open + r_wire of its centreline), "off_ring" when not
  2. |e_w| <= pad_width / 2 + r_wire else "missed_wire"
  3. |e_c| <= h_open - r_wire        else "clipped_rim" (a pad lands on the wire) when
                                      |e_c| <= h_open + r_wire, "missed_wire" beyond
  4. angle(c, ring plane) <= max_tilt                      else "tilted"
  5. yaw = angle, in the ring plane, between c and the rim's local radial direction.
     yaw > max_yaw_deg: the pads hold the wire only at its edge, so the grasp holds on
     the floor but the ring slips out once lifted by slip_lift_mm ("slipped").
h_open is the half gap the jaws had when they last opened (a pause is not an opening).
Success and outcome functions at the end work on poses alone, so evaluation reuses them on
recorded /truth.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from rcmact_cli.core.config import doc
from rcmact_cli.sim.scene import PhantomGeometry, Retina, RingSpec


@dataclass(frozen=True)
class GraspRules:
    """Thresholds of the geometric grasp model."""

    max_yaw_deg: float = doc(10.0, "Grip orientation error beyond which a lifted ring slips out (deg).")
    max_tilt_deg: float = doc(45.0, "Closing axis tilt out of the ring plane beyond which the jaws cannot clamp (deg).")
    slip_lift_mm: float = doc(0.3, "Lift at which an insecure grip loses the ring (mm).")


@dataclass(frozen=True)
class GraspCheck:
    """Why a closure did or did not catch the ring (offsets in mm, angles in deg)."""

    grasped: bool
    secure: bool
    cause: str  # "ok", "insecure", "above_rim", "below_rim", "off_ring", "missed_wire", "clipped_rim",
    #             "tilted"
    e_c: float
    e_s: float
    e_w: float
    yaw_deg: float
    tilt_deg: float

    def to_dict(self) -> dict[str, Any]:
        return {k: (float(v) if isinstance(v, (float, np.floating)) else v)
                for k, v in self.__dict__.items()}


def nearest_rim_point(ring: RingSpec, pos: np.ndarray, R: np.ndarray, p: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(P, radial, tangent): the wire centreline point nearest p and the rim's local axes there."""
    local = R.T @ (np.asarray(p, float) - pos)
    rho = float(np.hypot(local[0], local[1]))
    u = np.array([1.0, 0.0]) if rho < 1e-9 else local[:2] / rho
    radial = R @ np.array([u[0], u[1], 0.0])
    tangent = R @ np.array([-u[1], u[0], 0.0])
    return pos + ring.centre_radius * radial, radial, tangent


def check_closure(g: PhantomGeometry, ring: RingSpec, ring_pos: np.ndarray, ring_R: np.ndarray,
                  tip: np.ndarray, tip_R: np.ndarray, h_open: float, rules: GraspRules) -> GraspCheck:
    """Apply the grasp rules to jaws closing at tip (frame tip_R) on a ring at (ring_pos, ring_R)."""
    c, w, s = tip_R[:, 0], tip_R[:, 1], tip_R[:, 2]
    P, radial, _ = nearest_rim_point(ring, ring_pos, ring_R, tip)
    e = P - tip
    e_c, e_w, e_s = float(e @ c), float(e @ w), float(e @ s)
    n = ring_R[:, 2]
    tilt = float(np.degrees(np.arcsin(min(1.0, abs(c @ n)))))
    c_p = c - (c @ n) * n
    yaw = float(np.degrees(np.arccos(min(1.0, abs(c_p @ radial) / max(np.linalg.norm(c_p), 1e-12)))))
    r_w = ring.wire_diameter / 2
    off_wire = float(np.linalg.norm(e - (e @ n) * n))  # tip to the wire centreline, in the ring plane
    cause = "ok"
    if abs(e_s) > g.pad_length / 2:
        # Above or below the rim only over the wire: a closure millimetres beside the ring
        # also has the wire off the pads along a tilted shaft, but it closed on nothing near it.
        if off_wire > h_open + r_w:
            cause = "off_ring"
        else:
            cause = "above_rim" if e @ n < 0 else "below_rim"
    elif abs(e_w) > g.pad_width / 2 + r_w:
        cause = "missed_wire"
    elif abs(e_c) > h_open - r_w:
        cause = "clipped_rim" if abs(e_c) <= h_open + r_w else "missed_wire"
    elif tilt > rules.max_tilt_deg:
        cause = "tilted"
    elif yaw > rules.max_yaw_deg:
        cause = "insecure"
    grasped = cause in ("ok", "insecure")
    return GraspCheck(grasped, cause == "ok", cause, e_c, e_s, e_w, yaw, tilt)


# --- task success --------------------------------------------------------------------
def retina_from_truth(truth: dict[str, Any]) -> Retina:
    """The retina a recorded episode ran on, from its decoded /truth attrs (flat if absent)."""
    r = truth.get("retina")
    return Retina(float(r["radius_mm"]), tuple(float(v) for v in r["apex_mm"])) if r else Retina()


def quat_to_mat(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of a unit quaternion (w, x, y, z)."""
    w, x, y, z = np.asarray(q, float) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def placement(g: PhantomGeometry, black_pos: np.ndarray, black_quat: np.ndarray,
              orange_pos: np.ndarray, retina: Retina | None = None) -> dict[str, Any]:
    """Is the black ring resting on the retina inside the orange ring?

    Inside: the horizontal centre distance is at most orange inner radius - black outer
    radius (the black ring fits entirely within the orange hole). Resting: its centre is
    within 0.1 mm of the height a ring lying on the retina has there (the wire radius on the
    flat floor; plus the bowl's sag across the ring on a curved retina) and it is tilted less
    than 10 deg from the retina's normal there.
    """
    dist = float(np.hypot(*(np.asarray(black_pos)[:2] - np.asarray(orange_pos)[:2])))
    limit = g.orange.inner_diameter / 2 - g.black.outer_radius
    n_ring = quat_to_mat(black_quat)[:, 2]
    if retina is None or not retina.curved:
        tilt = float(np.degrees(np.arccos(np.clip(n_ring[2], -1, 1))))
        resting = abs(float(black_pos[2]) - g.black.wire_diameter / 2) < 0.1 and tilt < 10.0
    else:
        x, y, z = (float(v) for v in black_pos)
        R = retina.radius
        lying = float(retina.height(x, y)) + R - np.sqrt(R * R - g.black.centre_radius ** 2) \
            + g.black.wire_diameter / 2
        tilt = float(np.degrees(np.arccos(np.clip(n_ring @ retina.normal(x, y), -1, 1))))
        resting = abs(z - lying) < 0.1 and tilt < 10.0
    return {"centre_distance_mm": dist, "inside_limit_mm": limit, "inside": dist <= limit,
            "resting": bool(resting), "tilt_deg": tilt}


@dataclass(frozen=True)
class Outcome:
    """The true result of an episode: success and, if not, its failure cause."""

    success: bool
    grasped: bool  # the black ring was held at some point
    lifted: bool  # ...and carried off the floor
    cause: str  # "success", "no_grasp:<rule>", "no_closure", "slipped", "released_outside",
    #             "not_released", "not_resting"
    details: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {"success": self.success, "grasped": self.grasped, "lifted": self.lifted,
                "cause": self.cause, "details": self.details}


def task_outcome(g: PhantomGeometry, events: list[dict[str, Any]], black_pos: np.ndarray,
                 black_quat: np.ndarray, orange_pos: np.ndarray, grasped_now: bool,
                 max_lift_mm: float, retina: Retina | None = None) -> Outcome:
    """Full-task outcome from the grasp events and the final ring poses (C0) on the episode's
    retina (flat by default; /truth attr `retina` of a recorded file, `retina_from_truth`)."""
    pl = placement(g, black_pos, black_quat, orange_pos, retina)
    closures = [e for e in events if e.get("type") == "close"]
    grasps = [e for e in closures if e.get("grasped")]
    grasped, lifted = bool(grasps), max_lift_mm > 0.5
    if grasped_now:
        cause = "not_released"
    elif not closures:
        cause = "no_closure"
    elif not grasped:
        cause = f"no_grasp:{closures[-1].get('cause', '?')}"
    elif any(e.get("type") == "slip" for e in events) and not pl["inside"]:
        cause = "slipped"
    elif not pl["inside"]:
        cause = "released_outside"
    elif not pl["resting"]:
        cause = "not_resting"
    else:
        cause = "success"
    return Outcome(cause == "success", grasped, lifted, cause, pl)
