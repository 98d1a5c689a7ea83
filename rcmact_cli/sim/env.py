"""EyeSimEnv: the simulated rig for demonstrations and closed-loop policy rollouts.

World frame = C0 (the phantom). Each episode the robot frame is p_robot = R p_C0 + d;
targets, proprioception and fiducial touches are in the robot frame, as on the rig.
The instrument is kinematic (a stiff position-controlled manipulator): each 60 Hz
control period the joints move linearly to the controller's new command while MuJoCo
integrates the rings and contacts in `substeps` physics steps.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, field
from typing import Any, Optional, Sequence

import numpy as np

from rcmact_cli.core.config import doc
from rcmact_cli.core.geometry import random_rotation, rotation_between, so3_exp, so3_log
from rcmact_cli.sim import scene as S
from rcmact_cli.sim.controller import ControllerLimits, RcmController, rcm_fk
from rcmact_cli.sim.expert import min_jerk_path
from rcmact_cli.sim.grasp import GraspCheck, GraspRules, check_closure, quat_to_mat
from rcmact_cli.sim.rig import PAPER, RigProfile

HOME_C0 = np.array([-1.0, 0.0, 3.0])  # tip rest point in C0 between phases (mm)
EPOCH_NS = 1_700_000_000_000_000_000  # recordings start near this wall-clock time
PHANTOM_STIFFNESS = 50.0  # mN/mm, contact force model of the phantom surfaces
MANUFACTURING_SEED = 20240  # the simulated phantom's own dimple errors: one draw, fixed
CHECK_FIDUCIAL = 3  # the fiducial touched again after the calibration (the held-out touch)


@dataclass(frozen=True)
class EnvConfig:
    """Everything that shapes a simulated episode except its seed."""

    image_width: int = doc(128, "Rendered image width (px).")
    image_height: int = doc(96, "Rendered image height (px).")
    render: bool = doc(True, "Render the cameras (off: physics only, no images).")
    control_hz: float = doc(60.0, "Control and proprioception rate (Hz).")
    substeps: int = doc(12, "Physics steps per control period (dt = 1 / (control_hz * substeps)).")
    camera_hz: float = doc(30.0, "Camera frame rate (Hz).")
    ring_min_gap_mm: float = doc(0.8, "Least clearance between the rings' outer edges at reset (mm).")
    geometry: S.PhantomGeometry = field(default_factory=S.PhantomGeometry)
    rig: RigProfile = field(default_factory=lambda: PAPER)
    limits: ControllerLimits = field(default_factory=ControllerLimits)
    rules: GraspRules = field(default_factory=GraspRules)

    def __post_init__(self) -> None:
        from rcmact_cli.core.errors import ConfigError

        for name in ("image_width", "image_height", "substeps"):
            if getattr(self, name) < 1:
                raise ConfigError(name, getattr(self, name), "must be at least 1")
        for name in ("control_hz", "camera_hz"):
            if getattr(self, name) <= 0:
                raise ConfigError(name, getattr(self, name), "must be positive")


@dataclass
class Observation:
    """What the policy sees: images (H, W, 3) uint8 RGB per camera, qpos (5,) robot frame."""

    t: float  # s since reset
    t_ns: int  # proprioception timestamp (with jitter)
    qpos: np.ndarray  # (5,) x, y, z mm, theta rad, gripper 0..1
    images: dict[str, np.ndarray]  # latest frame of each camera (empty when not rendering)
    new_frames: dict[str, tuple[int, np.ndarray]]  # frames captured this step: (t_ns, image)


@dataclass
class StepInfo:
    """Ground truth after a step (C0, mm)."""

    t: float
    grasped: bool
    rings: dict[str, tuple[np.ndarray, np.ndarray]]  # name -> (pos (3,), quat (4,) wxyz)
    contacts: dict[str, float]  # floor_count/depth/force, wall_count/depth/force
    rcm_error_mm: float
    tip_c0: np.ndarray
    command: np.ndarray  # (5,) rate-limited command actually executed, robot frame
    R: np.ndarray
    d: np.ndarray
    event: Optional[dict[str, Any]] = None


class EyeSimEnv:
    """The eye-phantom rig: reset(seed) -> Observation; step(target) -> (Observation, StepInfo)."""

    def __init__(self, config: EnvConfig | None = None):
        os.environ.setdefault("MUJOCO_GL", "egl")
        import mujoco

        self.mj = mujoco
        self.config = cfg = config or EnvConfig()
        self.g = cfg.geometry
        self.rig = cfg.rig
        # Each dimple's offset from its design position (fixed for the phantom, in C0).
        self.fiducial_errors = {i: np.random.default_rng([MANUFACTURING_SEED, i]).normal(size=3)
                                * self.rig.fiducial_manufacturing_mm for i in self.g.fiducials()}
        self.dt_ctrl = 1.0 / cfg.control_hz
        xml = S.build_mjcf(self.g, cfg.image_width, cfg.image_height, self.dt_ctrl / cfg.substeps,
                           retina_radius=self.rig.retina_radius_mm, looks=self.rig.microscope_looks)
        self.model = m = mujoco.MjModel.from_xml_string(xml, S.model_assets(self.rig.microscope_looks))
        self.data = mujoco.MjData(m)
        self._jq = {j: int(m.jnt_qposadr[m.joint(j).id]) for j in S.JOINTS}
        self._jv = {j: int(m.jnt_dofadr[m.joint(j).id]) for j in S.JOINTS}
        self._ring_q = {r: int(m.jnt_qposadr[m.joint(r).id]) for r in S.RINGS}
        self._ring_v = {r: int(m.jnt_dofadr[m.joint(r).id]) for r in S.RINGS}
        self._ring_body = {r: m.body(r).id for r in S.RINGS}
        self._mocap = int(m.body_mocapid[m.body(S.RCM_BODY).id])
        self._insert_body = m.body("insert_link").id
        self._floor = m.geom(S.FLOOR_GEOM).id
        self._tool_array = np.array([m.geom(n).id for n in S.INSTRUMENT_GEOMS])
        self._renderer = None
        self._tip_cache = None
        self.port = self.g.port
        self.R_nom = self.g.rcm_rotation()
        self.retina = S.Retina()
        self._light0 = None
        self.lighting = {"brightness": 1.0, "colour_shift": 0.0}

    # --- episode set-up --------------------------------------------------------------
    def sample_rings(self, rng: np.random.Generator) -> dict[str, tuple[np.ndarray, float]]:
        """Random non-overlapping ring centres (C0) and yaws, inside the microscope view."""
        g, gap = self.g, self.config.ring_min_gap_mm
        need = g.black.outer_radius + g.orange.outer_radius + gap
        while True:
            o = np.array([rng.uniform(-2.5, 2.5), rng.uniform(-1.2, 1.2)])
            b = np.array([rng.uniform(-3.6, 3.6), rng.uniform(-2.6, 2.6)])
            if np.linalg.norm(o - b) >= need:
                return {"orange": (o, float(rng.uniform(0, 2 * np.pi))),
                        "black": (b, float(rng.uniform(0, 2 * np.pi)))}

    def sample_offset(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """A random robot/eye transform as the rig profile draws it (rotation, |d| ~ rcm_translation_mm)."""
        c = self.rig
        if c.rcm_rotation_gaussian:
            R = so3_exp(rng.normal(size=3) * np.radians([c.rcm_rotation_deg, c.rcm_rotation_deg, c.rcm_yaw_deg]))
        else:
            R = random_rotation(rng, c.rcm_rotation_deg)
        v = rng.normal(size=3)
        d = v / np.linalg.norm(v) * c.rcm_translation_mm * rng.uniform(0.5, 1.0)
        return R, d

    def reset(self, seed: int | Sequence[int] | np.random.Generator,
              rcm_offset: tuple[np.ndarray, np.ndarray] | None = None,
              drift: bool = False, rings: dict[str, tuple[np.ndarray, float]] | None = None
              ) -> Observation:
        """Start an episode: new rings, robot/eye offset (R, d), tip at home, clocks at 0."""
        mj, m, cfg = self.mj, self.model, self.config
        rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
        self.rng = rng
        mj.mj_resetData(m, self.data)
        d_ = self.data
        # The rig's per-episode draws have a stream of their own (spawning does not advance
        # `rng`), so they leave the scene and every other draw where the ideal rig has them.
        rr = self._rig_rng = rng.spawn(1)[0]
        self._set_retina(rr)
        self._set_lighting(rr)
        self.rings0 = rings if rings is not None else self.sample_rings(rng)
        R, d = rcm_offset if rcm_offset is not None else self.sample_offset(rng)
        self.R0, self.d0 = np.asarray(R, float).copy(), np.asarray(d, float).copy()
        self.R, self.d = self.R0.copy(), self.d0.copy()
        self.drift = drift
        self._drift_w = np.zeros(3)
        self._drift_t = np.zeros(3)
        for name, (xy, yaw) in self.rings0.items():
            spec = self.g.black if name == "black" else self.g.orange
            q = self._ring_q[name]
            if self.retina.curved:  # on the bowl, tilted with it, 20 um clear: physics settles it
                n = self.retina.normal(*xy)
                R_ring = rotation_between(np.array([0.0, 0.0, 1.0]), n) @ so3_exp(np.array([0, 0, yaw]))
                quat = np.zeros(4)
                mj.mju_mat2Quat(quat, R_ring.reshape(-1))
                z = float(self.retina.height(*xy)) + self.ring_sag(spec) + spec.wire_diameter / 2 + 0.02
                d_.qpos[q:q + 3] = [xy[0], xy[1], z]
                d_.qpos[q + 3:q + 7] = quat
                continue
            d_.qpos[q:q + 3] = [xy[0], xy[1], spec.wire_diameter / 2]
            d_.qpos[q + 3:q + 7] = [np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]
        # The robot registered its RCM at the port on insertion: in its own frame that is
        # R port + d, with its pivot axes R R_nom. The controller only knows these.
        self.rcm_robot = self.R0 @ self.port + self.d0
        self.R_rcm_robot = self.R0 @ self.R_nom
        q0 = np.concatenate([self.to_robot(HOME_C0), [0.0, 0.0]])
        self.ctrl = RcmController(self.rcm_robot, self.R_rcm_robot, cfg.limits, q0, self.dt_ctrl)
        self._place_rcm()
        self.grasp: dict[str, Any] | None = None  # ring, relative pose, secure, rest z
        self._joints = self._joint_vector(self.ctrl.cmd)
        self._set_joints(self._joints, np.zeros(6))
        self.t, self.step_index = 0.0, 0
        self.t0_ns = EPOCH_NS + int(rng.integers(0, 10 ** 12))
        self._h_open = self.g.jaw_opening / 2
        self.events: list[dict[str, Any]] = []
        self.max_lift = 0.0
        self.fiducials_measured: dict[int, tuple[np.ndarray, int]] = {}
        self.fiducial_checks: dict[int, tuple[np.ndarray, int]] = {}
        self.motion_scale = 1 / 30  # set by whoever drives the episode through a hand device
        self.model.body_gravcomp[[self._ring_body[r] for r in S.RINGS]] = 1e-12
        self._cam_next = {c: float(rng.uniform(0, 1 / cfg.camera_hz)) for c in self.g.cameras}
        if self.rig.cameras_triggered:  # one trigger: both cameras expose at the same instants
            self._cam_next = dict.fromkeys(self.g.cameras, self._cam_next[self.g.cameras[0]])
        self._cam_k = {c: 0 for c in self.g.cameras}
        self._latest: dict[str, np.ndarray] = {}
        self._pending: dict[str, list[tuple[float, np.ndarray]]] = {c: [] for c in self.g.cameras}
        self._dropping = dict.fromkeys(self.g.cameras, False)
        self.timing = self._sample_timing(rr)
        self.drift_rate = (self._sample_creep(rr) if drift and self.rig.drift_model == "creep"
                           else np.zeros(3))
        mj.mj_forward(m, d_)
        # Let the rings settle onto the floor before anything is observed.
        for _ in range(int(0.3 * cfg.control_hz)):
            mj.mj_step(m, d_, nstep=cfg.substeps)
        self._moving_steps = 1
        self._update_rest()
        mj.mj_forward(m, d_)
        return self._observe(render_all=True)

    def _set_retina(self, rng: np.random.Generator) -> None:
        """Draw this episode's retina (its lowest point's place) and load it into the heightfield."""
        r = self.rig
        if r.retina_radius_mm <= 0:
            return
        ax, ay = np.clip(rng.normal(size=2) * r.retina_shift_sd_mm, -S.RETINA_SHIFT_MAX_MM, S.RETINA_SHIFT_MAX_MM)
        self.retina = S.Retina(r.retina_radius_mm, (float(ax), float(ay),
                                                    float(rng.normal() * r.retina_height_sd_mm)))
        self.data.mocap_pos[self.model.body_mocapid[self.model.body(S.RETINA_BODY).id]] = self.retina.apex
        hid = self.model.hfield("retina").id
        adr, n = self.model.hfield_adr[hid], S.HFIELD_N ** 2
        self.model.hfield_data[adr:adr + n] = self.retina.hfield(self.g.floor_radius).ravel()
        if self._renderer is not None:
            self._renderer.upload_hfield(hid)

    def _set_lighting(self, rng: np.random.Generator) -> None:
        """This episode's light: brightness factor b and colour shift c (gains b(1+c), b, b(1-c))."""
        r = self.rig
        m, lid = self.model, self.model.light(S.LIGHT).id
        if self._light0 is None:
            self._light0 = (m.light_diffuse[lid].copy(), m.vis.headlight.diffuse.copy(),
                            m.vis.headlight.ambient.copy())
        b = float(max(0.2, 1.0 + rng.normal() * r.light_brightness_sd))
        c = float(rng.normal() * r.light_colour_sd)
        gain = b * np.array([1.0 + c, 1.0, 1.0 - c])
        m.light_diffuse[lid] = self._light0[0] * gain
        m.vis.headlight.diffuse = self._light0[1] * gain
        m.vis.headlight.ambient = self._light0[2] * gain
        if self._renderer is not None:
            self._renderer.static_changed()
        self.lighting = {"brightness": b, "colour_shift": c}

    def ring_sag(self, spec: S.RingSpec) -> float:
        """How far a ring's centre sits above the retina under it beyond its wire radius: the
        bowl's sag across the ring (mm; 0 on the flat floor)."""
        if not self.retina.curved:
            return 0.0
        R = self.retina.radius
        return float(R - np.sqrt(R * R - spec.centre_radius ** 2))

    def surface_clearance(self, p: np.ndarray) -> np.ndarray:
        """Height of C0 point(s) p (..., 3) above the retina (mm)."""
        p = np.asarray(p, float)
        return p[..., 2] - self.retina.height(p[..., 0], p[..., 1])

    def _sample_timing(self, rng: np.random.Generator) -> dict[str, Any]:
        """Per-episode stamp offsets (ms): each camera's capture-to-stamp latency and the camera
        computer's clock offset from the robot computer's."""
        r = self.rig
        lat = {c: float(max(0.0, r.camera_latency_ms + rng.normal() * r.camera_latency_sd_ms))
               for c in self.g.cameras}
        return {"latency_ms": lat, "clock_offset_ms": float(rng.normal() * r.clock_offset_sd_ms)}

    def _sample_creep(self, rng: np.random.Generator) -> np.ndarray:
        """A trial's creep velocity (mm/s, robot frame): exponential size over the reference time,
        uniformly random direction."""
        r = self.rig
        u = rng.normal(size=3)
        return u / np.linalg.norm(u) * rng.exponential(r.drift_creep_mean_mm) / r.drift_creep_ref_s

    # --- frames ----------------------------------------------------------------------
    def to_robot(self, p: np.ndarray) -> np.ndarray:
        """C0 point(s) -> robot frame at the current (possibly drifted) offset."""
        return np.asarray(p) @ self.R.T + self.d

    def to_c0(self, p: np.ndarray) -> np.ndarray:
        return (np.asarray(p) - self.d) @ self.R

    def _place_rcm(self) -> None:
        """Put the instrument root where the robot's RCM is in C0 (the port unless drifted)."""
        o = self.R.T @ (self.rcm_robot - self.d)
        Rr = self.R.T @ self.R_rcm_robot
        q = np.zeros(4)
        self.mj.mju_mat2Quat(q, Rr.reshape(-1))
        self.data.mocap_pos[self._mocap] = o
        self.data.mocap_quat[self._mocap] = q
        self._rcm_c0, self._Rrcm_c0 = o, Rr

    def _joint_vector(self, cmd: np.ndarray) -> np.ndarray:
        pitch, yaw, depth, roll = self.ctrl.joints(cmd)
        h = self.g.jaw_opening / 2 * (1.0 - cmd[4])
        if self.grasp is not None:
            h = max(h, self.grasp["spec"].wire_diameter / 2)  # the wire holds the jaws apart
        return np.array([pitch, yaw, depth, roll, h, h])

    def _set_joints(self, qj: np.ndarray, vj: np.ndarray) -> None:
        for k, j in enumerate(S.JOINTS):
            self.data.qpos[self._jq[j]] = qj[k]
            self.data.qvel[self._jv[j]] = vj[k]

    def tip_pose_c0(self, qj: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Tip position and frame (c, w, s columns) in C0 for joint vector qj (current by default)."""
        qj = self._joints if qj is None else qj
        key = (tuple(qj[:4]), tuple(self._rcm_c0))
        if self._tip_cache is not None and self._tip_cache[0] == key:
            return self._tip_cache[1]
        out = rcm_fk(self._rcm_c0, self._Rrcm_c0, qj[0], qj[1], qj[2], qj[3])
        self._tip_cache = (key, out)
        return out

    def tool_points_c0(self) -> np.ndarray:
        """(17, 3) tool points that can touch the phantom now (C0, mm): PhantomGeometry.tool_points."""
        tip, R = self.tip_pose_c0()
        return self.g.tool_points(tip, R, self._joints[4])

    def ring_pose(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        q = self._ring_q[name]
        return self.data.qpos[q:q + 3].copy(), self.data.qpos[q + 3:q + 7].copy()

    # --- stepping --------------------------------------------------------------------
    def step(self, target: np.ndarray, render: bool = True) -> tuple[Observation, StepInfo]:
        """Send one tip target (5,) in the robot frame; advance one control period."""
        cmd, event = self._advance(target)
        self.mj.mj_kinematics(self.model, self.data)
        contacts = self._contacts()
        obs = self._observe(render_all=False, render=render and self.config.render)
        info = StepInfo(self.t, self.grasp is not None,
                        {r: self.ring_pose(r) for r in S.RINGS}, contacts, self.rcm_error(),
                        self.tip_pose_c0()[0], cmd, self.R.copy(), self.d.copy(), event)
        return obs, info

    def _advance(self, target: np.ndarray) -> tuple[np.ndarray, Optional[dict[str, Any]]]:
        """One control period of everything that has a future: drift, command, joints, physics,
        grasp. Returns the executed command and the grasp event. MuJoCo's derived quantities
        (positions of bodies and geoms) are left stale: the next mj_step recomputes them."""
        mj, m, d_, cfg = self.mj, self.model, self.data, self.config
        if self.drift:
            self._advance_drift()
        cmd = self.ctrl.update(np.asarray(target, float))
        q_prev = self._joints
        q_new = self._joint_vector(cmd)
        if self._physics_needed():
            # Rings in motion: integrate them while the joints sweep linearly to q_new.
            self._set_joints(q_prev, (q_new - q_prev) / self.dt_ctrl)
            if self.grasp is not None:
                self._carry(q_prev, q_new)
            mj.mj_step(m, d_, nstep=cfg.substeps)
            self._joints = q_new
            self._set_joints(q_new, np.zeros(6))
            if self.grasp is not None:
                self._carry(q_new, q_new)
            self._update_rest()
        else:
            # Both rings rest and nothing can touch them (instrument-ring contact is the
            # grasp model's): physics would leave them where they are, so only the
            # kinematic instrument moves.
            self._joints = q_new
            self._set_joints(q_new, np.zeros(6))
            if self.grasp is not None:
                self._carry(q_new, q_new)
        self.t += self.dt_ctrl
        self.step_index += 1
        return cmd, self._grasp_logic(q_prev, q_new)

    def _physics_needed(self) -> bool:
        """Integrate only while a ring can move: falling/settling, or carried near the other ring."""
        if self._moving_steps > 0:
            return True
        if self.grasp is None:
            return False
        bp = self.ring_pose("black")[0]
        op = self.ring_pose("orange")[0]
        near = np.hypot(*(bp[:2] - op[:2])) < self.g.orange.outer_radius + self.g.black.outer_radius + 0.5
        return bool(near and (bp[2] < 1.0 if not self.retina.curved else self.surface_clearance(bp) < 1.0))

    def _update_rest(self) -> None:
        """Count down to rest: rings slower than 0.05 mm/s and 0.05 rad/s for 0.1 s are frozen."""
        v = np.concatenate([self.data.qvel[self._ring_v[r]:self._ring_v[r] + 6] for r in S.RINGS
                            if self.grasp is None or self.grasp["ring"] != r])
        if len(v) and np.abs(v).max() > 0.05:
            self._moving_steps = max(self._moving_steps, int(0.1 * self.config.control_hz))
        else:
            self._moving_steps -= 1
            if self._moving_steps <= 0:
                self._moving_steps = 0
                for r in S.RINGS:
                    if self.grasp is None or self.grasp["ring"] != r:
                        self.data.qvel[self._ring_v[r]:self._ring_v[r] + 6] = 0.0

    def _advance_drift(self) -> None:
        c, rng, dt = self.rig, self.rng, self.dt_ctrl
        if c.drift_model == "creep":
            self._drift_t = self._drift_t + self.drift_rate * dt
            self.d = self.d0 + self._drift_t
            self._place_rcm()
            return
        self._drift_t = self._drift_t + rng.normal(size=3) * c.drift_mm_per_sqrt_s * np.sqrt(dt)
        self._drift_w = self._drift_w + rng.normal(size=3) * np.radians(c.drift_deg_per_sqrt_s) * np.sqrt(dt)
        self.R = so3_exp(self._drift_w) @ self.R0
        self.d = self.d0 + self._drift_t
        self._place_rcm()

    def _carry(self, qa: np.ndarray, qb: np.ndarray) -> None:
        """Hold the grasped ring rigidly in the jaws: pose at qa, velocity toward qb's pose."""
        gr = self.grasp
        pa, Ra = self.tip_pose_c0(qa)
        pb, Rb = self.tip_pose_c0(qb)
        Rl, pl = gr["R_rel"], gr["p_rel"]
        ra, rRa = pa + Ra @ pl, Ra @ Rl
        # The held ring tilts with the shaft as the tip pivots about the RCM. If that would
        # push its rim into the floor, the floor wins: the ring slides up in the grip.
        spec = gr["spec"]
        if self.retina.curved:  # the rim's clearance above the bowl, at 16 points round it
            ang = np.linspace(0, 2 * np.pi, 16, endpoint=False)
            rim = ra + spec.centre_radius * (np.outer(np.cos(ang), rRa[:, 0]) + np.outer(np.sin(ang), rRa[:, 1]))
            low = float(self.surface_clearance(rim).min()) - spec.wire_diameter / 2
        else:
            low = ra[2] - spec.centre_radius * np.sqrt(max(0.0, 1 - rRa[2, 2] ** 2)) - spec.wire_diameter / 2
        if low < 0:
            ra = ra + np.array([0.0, 0.0, -low])
            gr["p_rel"] = pl = Ra.T @ (ra - pa)
        rb, rRb = pb + Rb @ pl, Rb @ Rl
        q = self._ring_q[gr["ring"]]
        v = self._ring_v[gr["ring"]]
        quat = np.zeros(4)
        self.mj.mju_mat2Quat(quat, rRa.reshape(-1))
        self.data.qpos[q:q + 3] = ra
        self.data.qpos[q + 3:q + 7] = quat
        w_world = so3_log(rRb @ rRa.T) / self.dt_ctrl
        self.data.qvel[v:v + 3] = (rb - ra) / self.dt_ctrl
        self.data.qvel[v + 3:v + 6] = rRa.T @ w_world  # free-joint angular velocity is local

    def _grasp_logic(self, q_prev: np.ndarray, q_new: np.ndarray) -> dict[str, Any] | None:
        """Closure, release and slip of the black ring (only it is graspable: the task's ring)."""
        r_w = self.g.black.wire_diameter / 2
        h_prev, h_cmd = q_prev[4], self.g.jaw_opening / 2 * (1.0 - self.ctrl.cmd[4])
        # The closure starts where the jaws last opened. A hold is not an opening: between two
        # 15 Hz targets the 60 Hz joints stand still, and a continuous close spans several
        # targets, and restarting at holds would put every such closure's start one target
        # before the wire (the paper's continuous gripper would then clip the rim).
        if h_cmd > h_prev:
            self._h_open = max(h_cmd, r_w)
        if self.grasp is None:
            if h_prev > r_w >= h_cmd:
                tip, tipR = self.tip_pose_c0(q_new)
                pos, quat = self.ring_pose("black")
                chk = check_closure(self.g, self.g.black, pos, quat_to_mat(quat), tip, tipR,
                                    self._h_open, self.config.rules)
                ev = {"type": "close", "t": self.t, **chk.to_dict()}
                self.events.append(ev)
                if chk.grasped:
                    self._attach(chk, pos, quat, tip, tipR)
                return ev
            return None
        gr = self.grasp
        pos, _ = self.ring_pose("black")
        lift = float(pos[2] - gr["rest_z"])
        self.max_lift = max(self.max_lift, lift)
        if h_cmd > r_w + 1e-6:
            return self._release("open", lift)
        if not gr["secure"] and lift > self.config.rules.slip_lift_mm:
            return self._release("slip", lift)
        return None

    def _attach(self, chk: GraspCheck, pos, quat, tip, tipR) -> None:
        R_ring = quat_to_mat(quat)
        self.grasp = {"ring": "black", "spec": self.g.black, "secure": chk.secure,
                      "R_rel": tipR.T @ R_ring, "p_rel": tipR.T @ (pos - tip), "rest_z": float(pos[2])}
        self.model.body_gravcomp[self._ring_body["black"]] = 1.0
        self._joints = self._joint_vector(self.ctrl.cmd)
        self._set_joints(self._joints, np.zeros(6))

    def _release(self, kind: str, lift: float) -> dict[str, Any]:
        v = self._ring_v["black"]
        self.data.qvel[v:v + 6] = 0.0
        self.model.body_gravcomp[self._ring_body["black"]] = 1e-12
        self.grasp = None
        self._joints = self._joint_vector(self.ctrl.cmd)
        self._set_joints(self._joints, np.zeros(6))
        self._moving_steps = int(0.3 * self.config.control_hz)  # let it fall and settle
        ev = {"type": kind, "t": self.t, "lift_mm": lift}
        self.events.append(ev)
        return ev

    # --- measurements ----------------------------------------------------------------
    def rcm_error(self) -> float:
        """Distance (mm) from the port to the shaft line, read from the MuJoCo state."""
        d_ = self.data
        bid = self._insert_body
        o = d_.xpos[bid]
        u = d_.xmat[bid].reshape(3, 3)[:, 2]
        v = self.port - o
        return float(np.linalg.norm(v - (v @ u) * u))

    def _contacts(self) -> dict[str, float]:
        """Instrument contacts with the retina floor and the inner wall, per step.

        The instrument is kinematic and collides with nothing in MuJoCo, so contact is
        measured on the geometry: the 16 pad-box corners and the shaft's distal end
        against the floor plane z = 0 and the inner sphere. Depth in mm; force from a
        compliant phantom surface of PHANTOM_STIFFNESS mN/mm (an estimate for a
        silicone phantom, not a measurement), summed over touching points.
        """
        g = self.g
        P = self.tool_points_c0()  # (17, 3)
        floor_pen = np.maximum(0.0, -(self.surface_clearance(P) if self.retina.curved else P[:, 2]))
        rel = P - g.eye_centre
        wall_pen = np.maximum(0.0, np.sqrt(np.einsum("ij,ij->i", rel, rel)) - g.eye_inner_radius)
        out = {}
        for name, pen in (("floor", floor_pen), ("wall", wall_pen)):
            touching = pen > 0
            out[f"{name}_count"] = int(touching.sum())
            out[f"{name}_depth"] = float(pen.max())
            out[f"{name}_force"] = float(PHANTOM_STIFFNESS * pen.sum())
        return out

    def qpos_robot(self) -> np.ndarray:
        """The proprioceptive state: forward kinematics in the robot frame."""
        tip, _ = self.tip_pose_c0()
        h = self._joints[4]
        grip = 1.0 - 2 * h / self.g.jaw_opening
        return np.concatenate([self.to_robot(tip), [self._joints[3], grip]])

    def _observe(self, render_all: bool, render: bool = True) -> Observation:
        cfg, rig = self.config, self.rig
        jit = int(self.rng.normal() * rig.proprio_jitter_ms * 1e6)
        t_ns = self.t0_ns + int(round(self.t * 1e9)) + jit
        new: dict[str, tuple[int, np.ndarray]] = {}
        if render and cfg.render:
            for cam in self.g.cameras:
                if render_all or self.t >= self._cam_next[cam]:
                    self._capture(cam, render_all, new)
                # A frame reaches the policy once its latency has passed.
                pend = self._pending[cam]
                while pend and pend[0][0] <= self.t:
                    self._latest[cam] = pend.pop(0)[1]
        else:
            self._run_cameras()
        return Observation(self.t, t_ns, self.qpos_robot(), dict(self._latest), new)

    def _run_cameras(self) -> None:
        """Cameras keep running while nobody records them: their next exposure moves on."""
        for cam in self.g.cameras:
            while self.t >= self._cam_next[cam]:
                self._cam_next[cam] += 1.0 / self.config.camera_hz

    def _capture(self, cam: str, render_all: bool, new: dict[str, tuple[int, np.ndarray]]) -> None:
        """Expose `cam` now: render it, and unless the frame is dropped, stamp it into `new`."""
        t_cap = self._cam_next[cam]
        self._cam_k[cam] += 1
        self._cam_next[cam] = t_cap + 1.0 / self.config.camera_hz
        if render_all:
            self._latest[cam] = self._render(cam)
            return
        if self._dropped(cam):
            return  # dropped frame: the stream has a gap
        img = self._render(cam)
        lat = self.timing["latency_ms"][cam]
        self._pending[cam].append((t_cap + lat / 1000.0, img))
        cj = int(self.rng.normal() * self.rig.camera_jitter_ms * 1e6)
        # Stamped on the camera computer's clock, latency after the exposure.
        shift = int(round((lat + self.timing["clock_offset_ms"]) * 1e6))
        new[cam] = (self.t0_ns + int(round(t_cap * 1e9)) + cj + shift, img)

    def _dropped(self, cam: str) -> bool:
        """Whether this frame of `cam` is lost: independent drops, or runs of drops (a two-state
        chain whose dropped state lasts camera_drop_burst frames on average)."""
        r = self.rig
        if r.camera_drop_burst <= 1:
            return bool(self.rng.random() < r.camera_drop_prob)
        if self._dropping[cam]:
            self._dropping[cam] = bool(self._rig_rng.random() < 1.0 - 1.0 / r.camera_drop_burst)
        else:  # entry rate that makes the stationary dropped fraction camera_drop_prob
            p_in = r.camera_drop_prob / (r.camera_drop_burst * (1.0 - r.camera_drop_prob))
            self._dropping[cam] = bool(self._rig_rng.random() < p_in)
        return self._dropping[cam]

    def _render(self, cam: str) -> np.ndarray:
        if self._renderer is None:
            from rcmact_cli.sim.render import CameraRenderer

            self._renderer = CameraRenderer(self.model, self.config.image_height, self.config.image_width)
        return self._renderer.render(self.data, cam)

    def render(self) -> dict[str, np.ndarray]:
        """Images of the current state from every camera, (H, W, 3) uint8 RGB."""
        self.mj.mj_kinematics(self.model, self.data)
        return {cam: self._render(cam) for cam in self.g.cameras}

    def warnings(self) -> dict[str, int]:
        """MuJoCo warning counters that fired (should stay empty)."""
        return {str(self.mj.mjtWarning(i)).split(".")[-1]: int(w.number)
                for i, w in enumerate(self.data.warning) if w.number}

    def outcome(self):
        """The true task outcome now (sim/grasp.py rules)."""
        from rcmact_cli.sim.grasp import task_outcome

        bp, bq = self.ring_pose("black")
        return task_outcome(self.g, self.events, bp, bq, self.ring_pose("orange")[0],
                            self.grasp is not None, self.max_lift, self.retina)

    # --- the scripted episode-start calibration --------------------------------------
    def touch_fiducials(self, rng: np.random.Generator, noise_mm: float | None = None,
                        speed: float = 1.0) -> dict[int, tuple[np.ndarray, int]]:
        """Touch each fiducial under the RCM and return {id: (p robot frame (3,), t_ns)}.

        The same motion the expert makes: approach 1 mm off the wall along the inward
        normal, touch, dwell, back off, then return home. The measured point is the
        tip's forward kinematics plus N(0, noise_mm) per axis (the rig's
        fiducial_noise_mm by default), plus the rig's touch errors (`touch_error`). With
        the rig's check_touch, fiducial CHECK_FIDUCIAL is touched once more after the
        three: `self.fiducial_checks` (held out of the calibration).
        """
        noise_mm = self.rig.fiducial_noise_mm if noise_mm is None else noise_mm
        out: dict[int, tuple[np.ndarray, int]] = {}
        theta = float(self.ctrl.cmd[3])
        fids = self.g.fiducials()
        for fid, p in fids.items():
            out[fid] = self._touch(fid, p, rng, noise_mm, speed, theta)
        self.fiducial_checks = {}
        if self.rig.check_touch:
            fid = CHECK_FIDUCIAL
            self.fiducial_checks[fid] = self._touch(fid, fids[fid], rng, noise_mm, speed, theta)
        cur = self.to_c0(self.ctrl.cmd[:3])
        self._follow(min_jerk_path([cur, HOME_C0], [2.0 / speed], self.dt_ctrl), theta)
        self._follow(min_jerk_path([HOME_C0, HOME_C0], [0.3], self.dt_ctrl), theta)
        self.fiducials_measured = out
        return out

    def _touch(self, fid: int, p: np.ndarray, rng: np.random.Generator, noise_mm: float,
               speed: float, theta: float) -> tuple[np.ndarray, int]:
        """One touch of the dimple at p (C0): the measured point (robot frame) and its stamp."""
        inward = self.g.eye_centre - p
        inward /= np.linalg.norm(inward)
        a = p + 1.0 * inward
        cur = self.to_c0(self.ctrl.cmd[:3])
        self._follow(min_jerk_path([cur, a], [2.0 / speed], self.dt_ctrl), theta)
        self._follow(min_jerk_path([a, p], [0.8 / speed], self.dt_ctrl), theta)
        self._follow(min_jerk_path([p, p], [0.2], self.dt_ctrl), theta)
        meas = self.qpos_robot()[:3] + rng.normal(size=3) * noise_mm
        r = self.rig
        if r.touch_lateral_mm or r.touch_compliance_mm or r.fiducial_manufacturing_mm:
            meas = meas + self.R @ self.touch_error(fid, p, rng)
        t_ns = self.t0_ns + int(round(self.t * 1e9))
        self._follow(min_jerk_path([p, p], [0.2], self.dt_ctrl), theta)
        self._follow(min_jerk_path([p, a], [0.6 / speed], self.dt_ctrl), theta)
        return meas, t_ns

    def touch_error(self, fid: int, p: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Where a touch of dimple `fid` (design position p, C0) reads off the design point (C0 mm).

        The dimple's manufacturing offset (fixed), plus where the teleoperated tip ends up in
        it, N(0, touch_lateral_mm) along the two tangent directions of the wall, plus how far
        it presses into the compliant wall, |N(0, touch_compliance_mm)| outward.
        """
        r = self.rig
        n = p - self.g.eye_centre
        n /= np.linalg.norm(n)  # outward wall normal
        t1 = np.cross(n, [0.0, 0.0, 1.0])
        t1 /= np.linalg.norm(t1)
        t2 = np.cross(n, t1)
        a, b, c = rng.normal(size=3)
        return (self.fiducial_errors[fid] + r.touch_lateral_mm * (a * t1 + b * t2)
                + r.touch_compliance_mm * abs(c) * n)

    def _follow(self, path, theta: float) -> None:
        """Steps along `path` (C0) that nobody observes: state and random draws as step(render=False)
        makes them, without the observation and truth it would build and discard."""
        for p in path:
            self._advance(np.concatenate([self.to_robot(p), [theta, 0.0]]))
            self.rng.normal()  # the proprio stamp's jitter, drawn as _observe draws it
            self._run_cameras()
