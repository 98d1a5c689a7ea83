"""The eye phantom, rings, instrument and stereo microscope as one MJCF model, built from numbers.

Frame C0 is the phantom frame (mm): origin at the centre of the flat inner floor (the
"retina" where the rings lie), z up through the optical window. The world frame of the
MuJoCo model *is* C0; the robot frame of an episode is related to it by
p_robot = R p_C0 + d (paper Sec. III-B), and only the instrument root (the RCM) moves
with it. Units: mm, g, s (gravity 9810 mm/s^2). How each number was chosen is in
sim/assets/README.md and docs/simulator.md.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np

from rcmact_cli.core.geometry import rotation_between

# Element names: the simulator addresses everything by these, never by index.
RCM_BODY = "rcm"
JOINTS = ("pitch", "yaw", "insert", "roll", "jaw_l", "jaw_r")
TIP_SITE = "tip"
FLOOR_GEOM = "floor"
RINGS = ("black", "orange")
INSTRUMENT_GEOMS = ("shaft", "pad_l", "pad_r")


@dataclass(frozen=True)
class RingSpec:
    """A ring lying flat on the floor: a torus of `segments` capsules."""

    name: str
    inner_diameter: float  # mm
    wire_diameter: float  # mm
    rgba: tuple[float, float, float, float]

    @property
    def centre_radius(self) -> float:
        """Radius of the wire's centreline (mm)."""
        return self.inner_diameter / 2 + self.wire_diameter / 2

    @property
    def outer_radius(self) -> float:
        return self.inner_diameter / 2 + self.wire_diameter


@dataclass(frozen=True)
class PhantomGeometry:
    """Every dimension of the simulated rig (mm, deg). Its hash is the phantom_id."""

    eye_inner_radius: float = 11.5  # hollow sphere, 24 mm outer diameter with a 0.5 mm shell
    eye_centre_height: float = 8.0  # sphere centre above the floor; floor disk radius follows
    window_height: float = 18.0  # flat optical window plane (z in C0)
    port_azimuth_deg: float = 180.0  # scleral port position on the sphere
    port_elevation_deg: float = 35.0  # above the sphere's equator
    # (azimuth deg, height above floor mm): on the inner wall, not on the floor.
    fiducial_sites: tuple[tuple[float, float], ...] = ((0.0, 3.0), (70.0, 4.0), (-70.0, 2.5))
    fiducial_inset: float = 0.1  # tip centre stops this far inside the wall surface (dimple)
    black: RingSpec = RingSpec("black", 1.22, 0.30, (0.03, 0.03, 0.03, 1.0))
    orange: RingSpec = RingSpec("orange", 4.02, 0.30, (1.0, 0.45, 0.05, 1.0))
    shaft_radius: float = 0.3  # 23G instrument
    jaw_opening: float = 0.92  # gap between the pads when fully open (paper Sec. IV-A)
    pad_length: float = 0.4  # along the shaft, centred on the tip point
    pad_width: float = 0.2  # across the shaft, perpendicular to the closing axis
    pad_thickness: float = 0.06
    camera_height: float = 80.0  # microscope objective above the floor
    camera_baseline: float = 5.0  # between the two cameras, along x
    camera_fovy_deg: float = 6.5  # vertical field of view; ~9 mm of floor at 80 mm
    cameras: tuple[str, ...] = ("left", "right")

    @property
    def eye_centre(self) -> np.ndarray:
        return np.array([0.0, 0.0, self.eye_centre_height])

    @property
    def floor_radius(self) -> float:
        return float(np.sqrt(self.eye_inner_radius ** 2 - self.eye_centre_height ** 2))

    @property
    def window_radius(self) -> float:
        h = self.window_height - self.eye_centre_height
        return float(np.sqrt(self.eye_inner_radius ** 2 - h ** 2))

    @property
    def port(self) -> np.ndarray:
        """The scleral port (the RCM) in C0, on the inner sphere."""
        az, el = np.radians(self.port_azimuth_deg), np.radians(self.port_elevation_deg)
        r = self.eye_inner_radius
        return self.eye_centre + r * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az),
                                               np.sin(el)])

    def rcm_rotation(self) -> np.ndarray:
        """Nominal RCM frame in C0: z along the shaft from the port to the floor centre."""
        z = -self.port / np.linalg.norm(self.port)
        return rotation_between(np.array([0.0, 0.0, 1.0]), z)

    def fiducials(self) -> dict[int, np.ndarray]:
        """Fiducial dimple points in C0 (what the tip centre touches), ids 1..K."""
        out = {}
        for i, (az_deg, h) in enumerate(self.fiducial_sites, start=1):
            dz = h - self.eye_centre_height
            rho = np.sqrt((self.eye_inner_radius - self.fiducial_inset) ** 2 - dz ** 2)
            az = np.radians(az_deg)
            out[i] = np.array([rho * np.cos(az), rho * np.sin(az), h])
        return out

    def camera_pose(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """Camera position and its xyaxes (x right, y up in the image), converging on the floor."""
        sign = -1.0 if name == self.cameras[0] else 1.0
        pos = np.array([sign * self.camera_baseline / 2, 0.0, self.camera_height])
        look = -pos / np.linalg.norm(pos)  # toward the floor centre
        x = np.cross(look, [0.0, 1.0, 0.0])
        x /= np.linalg.norm(x)
        y = np.cross(x, look)
        return pos, np.concatenate([x, y])

    def intrinsics(self, width: int, height: int) -> np.ndarray:
        """3x3 pinhole K (px) of every camera at a given image size (square pixels)."""
        f = (height / 2) / np.tan(np.radians(self.camera_fovy_deg) / 2)
        return np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1.0]])

    def projection(self, name: str, width: int, height: int) -> np.ndarray:
        """3x4 camera matrix P of a camera: C0 points (mm, homogeneous) to pixel-edge coordinates
        (u right, v down, origin at the top-left corner, as K), the way MuJoCo renders them."""
        pos, axes = self.camera_pose(name)
        x, y = axes[:3], axes[3:]
        rows = np.stack([x, -y, np.cross(y, x)])  # image right, image down, viewing direction
        return self.intrinsics(width, height) @ np.hstack([rows, -(rows @ pos)[:, None]])

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def _f(v) -> str:
    return " ".join(f"{float(x):.6g}" for x in np.atleast_1d(v))


def _quat(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of a rotation matrix."""
    import mujoco

    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.asarray(R, dtype=np.float64).reshape(-1))
    return q


def _torus_mesh(ring: RingSpec, n_major: int = 48, n_minor: int = 8) -> str:
    """A torus mesh asset for the ring's look (one draw call; capsules cost ~0.2 ms each on llvmpipe)."""
    rc, rw = ring.centre_radius, ring.wire_diameter / 2
    verts, faces = [], []
    for i in range(n_major):
        u = 2 * np.pi * i / n_major
        for j in range(n_minor):
            v = 2 * np.pi * j / n_minor
            rr = rc + rw * np.cos(v)
            verts.append((rr * np.cos(u), rr * np.sin(u), rw * np.sin(v)))
    for i in range(n_major):
        for j in range(n_minor):
            a = i * n_minor + j
            b = ((i + 1) % n_major) * n_minor + j
            a2 = i * n_minor + (j + 1) % n_minor
            b2 = ((i + 1) % n_major) * n_minor + (j + 1) % n_minor
            faces += [(a, b, b2), (a, b2, a2)]
    return (f'<mesh name="{ring.name}_torus" vertex="{_f(np.array(verts).ravel())}" '
            f'face="{" ".join(f"{x} {y} {z}" for x, y, z in faces)}"/>')


def _ring_xml(ring: RingSpec, collide_segments: int) -> str:
    """A free ring body: a visual torus mesh and a collision polygon of capsules."""
    rc, rw = ring.centre_radius, ring.wire_diameter / 2
    # gravcomp: a nonzero value at compile time makes MuJoCo keep its gravity-compensation
    # pass, so the simulator can switch it to 1 at run time while the ring is held.
    lines = [f'<body name="{ring.name}" pos="0 0 {rw:.6g}" gravcomp="1e-12">', f'  <freejoint name="{ring.name}"/>',
             f'  <geom name="{ring.name}_vis" type="mesh" mesh="{ring.name}_torus" class="ringvis" '
             f'rgba="{_f(ring.rgba)}"/>']
    ang = np.linspace(0, 2 * np.pi, collide_segments + 1)
    for k in range(collide_segments):
        a = np.array([rc * np.cos(ang[k]), rc * np.sin(ang[k]), 0])
        b = np.array([rc * np.cos(ang[k + 1]), rc * np.sin(ang[k + 1]), 0])
        lines.append(f'  <geom class="ringcol" name="{ring.name}_c{k}" fromto="{_f(a)} {_f(b)}" '
                     f'size="{rw:.6g}"/>')
    lines.append("</body>")
    return "\n".join(lines)


def _shell_mesh(g: PhantomGeometry, n_az: int = 48, n_el: int = 12) -> tuple[str, str]:
    """Vertices and faces of the inner eye wall between floor and window (visual only)."""
    c, r = g.eye_centre, g.eye_inner_radius
    el0 = np.arcsin(-g.eye_centre_height / r)
    el1 = np.arcsin((g.window_height - g.eye_centre_height) / r)
    verts, faces = [], []
    for i, el in enumerate(np.linspace(el0, el1, n_el)):
        for j, az in enumerate(np.linspace(0, 2 * np.pi, n_az, endpoint=False)):
            verts.append(c + r * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)]))
    for i in range(n_el - 1):
        for j in range(n_az):
            a, b = i * n_az + j, i * n_az + (j + 1) % n_az
            faces += [(a, a + n_az, b), (b, a + n_az, b + n_az)]  # inward-facing
    return _f(np.array(verts).ravel()), " ".join(f"{a} {b} {c_}" for a, b, c_ in faces)


def build_mjcf(g: PhantomGeometry, width: int = 128, height: int = 96,
               timestep: float = 1.0 / 240) -> str:
    """The MJCF text of the whole rig at a given render size and physics step (s)."""
    port, Rn = g.port, g.rcm_rotation()
    verts, faces = _shell_mesh(g)
    fid_xml = "\n".join(
        f'<geom name="fiducial_{i}" type="sphere" pos="{_f(p)}" size="0.25" class="visual" '
        f'rgba="0.15 0.1 0.1 1"/>' for i, p in g.fiducials().items())
    cams = []
    for name in g.cameras:
        pos, xy = g.camera_pose(name)
        cams.append(f'<camera name="{name}" pos="{_f(pos)}" xyaxes="{_f(xy)}" '
                    f'fovy="{g.camera_fovy_deg:.6g}"/>')
    half_gap = g.jaw_opening / 2
    pad = f'size="{g.pad_thickness / 2:.6g} {g.pad_width / 2:.6g} {g.pad_length / 2:.6g}"'
    # Contact settings (docs/simulator.md, reference notes sec. 1): solref >= 2 dt, a
    # 10 um compliant layer, elliptic cones. impratio stays 1: nothing is pinched by
    # physics, and impratio 10 made a ring landing on its edge gain ~100 mm/s in one
    # step in 2 of 60 expert episodes (measured). Instrument-ring contacts are excluded
    # The instrument collides with nothing in MuJoCo: it is kinematic (a stiff position-
    # controlled robot), jaw-ring contact is the grasp model's (sim/grasp.py), and its
    # contacts with floor and wall are measured analytically (env._contacts).
    return f"""<mujoco model="rcmact_eye_phantom">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{timestep:.9g}" gravity="0 0 -9810" integrator="implicitfast" cone="elliptic"
          impratio="1" iterations="30" ls_iterations="20"/>
  <size memory="8M"/>
  <statistic extent="30" center="0 0 6"/>
  <visual>
    <global offwidth="{width}" offheight="{height}"/>
    <quality shadowsize="0" offsamples="0"/>
    <map znear="0.01" zfar="20"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.5 0.5 0.5" specular="0.05 0.05 0.05"/>
  </visual>
  <default>
    <geom solref="0.01 1" solimp="0.95 0.99 0.01" friction="0.6 0.005 0.0001" condim="3"/>
    <default class="visual"><geom contype="0" conaffinity="0" group="1"/></default>
    <default class="ringvis"><geom contype="0" conaffinity="0" group="1" mass="0"/></default>
    <default class="ringcol"><geom type="capsule" contype="1" conaffinity="1" group="3" density="0.0078"
                                   rgba="0 0 0 0"/></default>
    <default class="tool"><geom contype="0" conaffinity="0" group="2" density="0.008"/></default>
  </default>
  <asset>
    <mesh name="wall" vertex="{verts}" face="{faces}"/>
    {_torus_mesh(g.black)}
    {_torus_mesh(g.orange, 64)}
    <texture name="retina" type="2d" builtin="checker" rgb1="0.86 0.62 0.55" rgb2="0.84 0.60 0.53"
             width="64" height="64"/>
    <material name="retina" texture="retina" texrepeat="8 8"/>
  </asset>
  <worldbody>
    <light name="microscope" pos="0 0 60" dir="0 0 -1" castshadow="false" diffuse="0.5 0.5 0.5"/>
    <geom name="{FLOOR_GEOM}" type="plane" size="{g.floor_radius:.6g} {g.floor_radius:.6g} 0.1"
          contype="1" conaffinity="1" rgba="0 0 0 0" group="3"/>
    <geom name="retina" type="cylinder" pos="0 0 -0.05" size="{g.floor_radius:.6g} 0.05"
          class="visual" material="retina"/>
    <geom name="wall" type="mesh" mesh="wall" class="visual" rgba="0.92 0.85 0.8 1"/>
    <geom name="port" type="cylinder" pos="{_f(port)}" quat="{_f(_quat(Rn))}" size="0.45 0.3"
          class="visual" rgba="0.6 0.6 0.65 1"/>
    {fid_xml}
    {''.join(cams)}
    <body name="{RCM_BODY}" mocap="true" pos="{_f(port)}" quat="{_f(_quat(Rn))}">
      <body name="pitch_link">
        <joint name="pitch" type="hinge" axis="1 0 0" range="-0.9 0.9"/>
        <geom class="tool" type="sphere" size="0.05" contype="0" mass="0.001"/>
        <body name="yaw_link">
          <joint name="yaw" type="hinge" axis="0 1 0" range="-0.9 0.9"/>
          <geom class="tool" type="sphere" size="0.05" contype="0" mass="0.001"/>
          <body name="insert_link">
            <joint name="insert" type="slide" axis="0 0 1" range="1 30"/>
            <geom name="shaft" class="tool" type="capsule" fromto="0 0 -40 0 0 {-g.pad_length / 2 - 0.05:.6g}"
                  size="{g.shaft_radius:.6g}" rgba="0.75 0.75 0.78 1"/>
            <body name="roll_link">
              <joint name="roll" type="hinge" axis="0 0 1" range="-12.6 12.6"/>
              <inertial pos="0 0 0" mass="0.001" diaginertia="1e-5 1e-5 1e-5"/>
              <site name="{TIP_SITE}" size="0.03" rgba="0 1 0 0"/>
              <body name="jaw_l">
                <joint name="jaw_l" type="slide" axis="1 0 0" range="0 {half_gap:.6g}"/>
                <geom name="pad_l" class="tool" type="box" pos="{g.pad_thickness / 2:.6g} 0 0" {pad}
                      rgba="0.55 0.55 0.6 1"/>
              </body>
              <body name="jaw_r">
                <joint name="jaw_r" type="slide" axis="-1 0 0" range="0 {half_gap:.6g}"/>
                <geom name="pad_r" class="tool" type="box" pos="{-g.pad_thickness / 2:.6g} 0 0" {pad}
                      rgba="0.55 0.55 0.6 1"/>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
    {_ring_xml(g.black, 8)}
    {_ring_xml(g.orange, 12)}
  </worldbody>
</mujoco>
"""
