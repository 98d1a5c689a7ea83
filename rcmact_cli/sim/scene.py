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
from functools import cached_property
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

    @cached_property
    def _corner_coef(self) -> np.ndarray:
        """(16, 4) multipliers of c*h, c, w, s giving the pad-box corners in the tip frame."""
        return np.array([[sd, sd * dc, dw * self.pad_width / 2, ds * self.pad_length / 2]
                         for sd in (-1, 1) for dc in (0.0, self.pad_thickness)
                         for dw in (-1, 1) for ds in (-1, 1)])

    def tool_points(self, tip: np.ndarray, R: np.ndarray, h: float) -> np.ndarray:
        """(17, 3) instrument points that can touch the phantom: the 16 pad-box corners and
        the shaft's distal end, for the tip at `tip` with frame R (columns c, w, s) and each
        jaw h mm off the axis (in the frame of tip and R, C0 for the phantom)."""
        k = self._corner_coef
        A = k[:, 1:].copy()
        A[:, 0] += k[:, 0] * h  # (16, 3) corner offsets in the tip frame (c, w, s)
        corners = tip + A @ R.T
        shaft_end = tip - R[:, 2] * (self.pad_length / 2 + 0.05) - np.array([0, 0, self.shaft_radius])
        return np.vstack([corners, shaft_end])

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


HFIELD_N = 41  # retina heightfield samples per side (its look): 0.41 mm apart, 2 um off the sphere
TILE_MM = 1.0  # collision tiles of the curved retina: 1 mm apart, a flat tile 11 um off the sphere
# Where the rings can be (C0: ring centres within +-3.6 x +-2.6 mm, plus the orange ring's
# outer radius) and how far the bowl's lowest point is moved (clipped): the tiles cover that.
RING_REACH_MM = (4.7, 3.7)
RETINA_SHIFT_MAX_MM = 2.5
RETINA_BODY = "retina"  # mocap body carrying the curved retina's tiles, at the bowl's lowest point
HFIELD_Z0 = -1.0  # the heightfield's zero level (C0 z, mm), below any drawn apex
HFIELD_ELEV = 11.0  # its elevation range (mm)


@dataclass(frozen=True)
class Retina:
    """The surface the rings rest on: the flat floor z = 0 (radius 0), or a spherical bowl of
    `radius` (mm) whose lowest point, the apex, is at `apex` (C0 mm), as the eye's posterior
    wall is seen from inside. Heights are capped where the bowl would turn vertical."""

    radius: float = 0.0
    apex: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @property
    def curved(self) -> bool:
        return self.radius > 0

    def height(self, x, y) -> np.ndarray:
        """Surface z (mm) under C0 point(s) (x, y)."""
        x, y = np.asarray(x, float), np.asarray(y, float)
        if not self.curved:
            return np.zeros(np.broadcast(x, y).shape)
        R, (ax, ay, az) = self.radius, self.apex
        r2 = np.minimum((x - ax) ** 2 + (y - ay) ** 2, 0.95 * R * R)
        return az + R - np.sqrt(R * R - r2)

    def normal(self, x: float, y: float) -> np.ndarray:
        """Upward unit normal of the surface at (x, y)."""
        if not self.curved:
            return np.array([0.0, 0.0, 1.0])
        R, (ax, ay, _) = self.radius, self.apex
        dx, dy = x - ax, y - ay
        root = np.sqrt(max(R * R - dx * dx - dy * dy, 0.05 * R * R))
        n = np.array([-dx / root, -dy / root, 1.0])
        return n / np.linalg.norm(n)

    def hfield(self, half_size: float) -> np.ndarray:
        """Heightfield data (HFIELD_N, HFIELD_N) in [0, 1] over [-half_size, half_size]^2."""
        u = np.linspace(-half_size, half_size, HFIELD_N)
        X, Y = np.meshgrid(u, u)  # rows run along y, as MuJoCo's hfield rows
        return np.clip((self.height(X, Y) - HFIELD_Z0) / HFIELD_ELEV, 0.0, 1.0)

    def to_dict(self) -> dict[str, Any]:
        return {"radius_mm": self.radius, "apex_mm": list(self.apex)}


LIGHT = "microscope"
RETINA_TEXTURE = "retina.png"  # asset name of the fundus texture (microscope looks)


def retina_texture(size: int = 512, seed: int = 7) -> np.ndarray:
    """A fundus-like texture (size, size, 3) uint8 RGB, the same for every episode (the phantom's
    print): orange-red mottled background, a pale optic disc off to one side, and vessels that
    leave it in curving, branching, narrowing runs (darker red, 0.03-0.13 mm wide on the floor)."""
    import cv2

    rng = np.random.default_rng(seed)
    u = np.linspace(0, 2 * np.pi, size)
    X, Y = np.meshgrid(u, u)
    mottle = sum(rng.uniform(0.01, 0.03) * np.sin(rng.integers(2, 9) * X + rng.uniform(0, 6))
                 * np.cos(rng.integers(2, 9) * Y + rng.uniform(0, 6)) for _ in range(6))
    img = np.stack([0.82 + mottle, 0.42 + 0.8 * mottle, 0.30 + 0.5 * mottle], -1)  # (S, S, 3)
    disc = np.array([0.82 * size, 0.46 * size])
    cv2.circle(img, tuple(int(v) for v in disc), int(0.05 * size), (0.95, 0.80, 0.55), -1, cv2.LINE_AA)
    vessel = (0.62, 0.20, 0.14)
    stack = [(disc.copy(), a, 4.0) for a in rng.uniform(0, 2 * np.pi, 5)]
    while stack:
        p, ang, w = stack.pop()
        for _ in range(int(rng.integers(12, 30))):
            ang += rng.normal() * 0.25
            q = p + 0.015 * size * np.array([np.cos(ang), np.sin(ang)])
            cv2.line(img, tuple(int(v) for v in p), tuple(int(v) for v in q), vessel,
                     max(1, int(round(w))), cv2.LINE_AA)
            p = q
            if w > 1.2 and rng.random() < 0.08:
                stack.append((p.copy(), ang + rng.choice([-1, 1]) * rng.uniform(0.4, 0.9), w * 0.7))
        w *= 0.8
    return (np.clip(img, 0, 1) * 255).astype(np.uint8)


def model_assets(looks: bool) -> dict[str, bytes]:
    """Files the MJCF refers to (MjModel.from_xml_string(xml, assets)): the fundus texture."""
    if not looks:
        return {}
    import cv2

    ok, png = cv2.imencode(".png", retina_texture()[:, :, ::-1])
    return {RETINA_TEXTURE: png.tobytes()}


def _retina_tiles(radius: float, half_x: float = RING_REACH_MM[0] + RETINA_SHIFT_MAX_MM,
                  half_y: float = RING_REACH_MM[1] + RETINA_SHIFT_MAX_MM) -> str:
    """The curved retina's collision surface: thin boxes tangent to a bowl of `radius` whose
    lowest point is the body origin. A heightfield collides badly with the 0.3 mm wire
    (prisms much wider than the capsules: dropped rings bounced up or sank through, measured);
    box-capsule contact is analytic. Each tile costs every physics step (MuJoCo places every
    geom), so they are 1 mm apart and cover only where rings can be. Stiffer than the default (solref 0.004 s, still >= 2 dt):
    with 0.01 s a ring tilted 15-30 deg off the bowl, let go touching it at one point, sank
    0.25 mm into the tiles as it swung down and was kicked onto its edge (4 of 15 drops,
    measured); with 0.004 s all 15 settled flat. Invisible (group 3): the look is the
    heightfield."""
    bowl = Retina(radius)
    out = []
    k = 0
    for x in np.arange(-half_x, half_x + 1e-9, TILE_MM):
        for y in np.arange(-half_y, half_y + 1e-9, TILE_MM):
            if x * x + y * y > 0.8 * radius * radius:
                continue
            n = bowl.normal(x, y)
            c = np.array([x, y, float(bowl.height(x, y))]) - 0.25 * n
            out.append(f'<geom name="tile_{k}" type="box" pos="{_f(c)}" quat="{_f(_quat(rotation_between(np.array([0.0, 0.0, 1.0]), n)))}" '
                       f'size="{TILE_MM / 2 + 0.02:.6g} {TILE_MM / 2 + 0.02:.6g} 0.25" contype="1" conaffinity="1" '
                       f'solref="0.004 1" group="3" rgba="0 0 0 0"/>')
            k += 1
    return "\n      ".join(out)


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
               timestep: float = 1.0 / 240, retina_radius: float = 0.0, looks: bool = False) -> str:
    """The MJCF text of the whole rig at a given render size and physics step (s).

    With a retina_radius (mm) the floor is a spherical bowl: tiles on a mocap body the
    simulator puts at the episode's lowest point, and a heightfield it fills per episode for
    the look (`Retina.hfield`); without, the flat floor plane z = 0. With looks, a
    microscope's: the fundus texture (`model_assets`), the light a spot that falls off toward
    the field's edge, a dimmer headlight, and a specular steel instrument.
    """
    curved_retina = retina_radius > 0
    if looks:
        texture_xml = (f'<texture name="retina" type="2d" file="{RETINA_TEXTURE}"/>\n'
                       f'    <material name="retina" texture="retina" texrepeat="1 1" specular="0.1"/>\n'
                       f'    <material name="steel" specular="0.9" shininess="0.9" reflectance="0.1"/>')
        # A spot on the field's centre whose light falls to about half at the view's edge.
        light_xml = (f'<light name="{LIGHT}" pos="0 0 60" dir="0 0 -1" castshadow="false" '
                     f'diffuse="0.85 0.85 0.85" specular="0.6 0.6 0.6" cutoff="8" exponent="90"/>')
        headlight_xml = '<headlight ambient="0.2 0.2 0.2" diffuse="0.15 0.15 0.15" specular="0.02 0.02 0.02"/>'
        steel = ' material="steel"'
    else:
        texture_xml = ('<texture name="retina" type="2d" builtin="checker" rgb1="0.86 0.62 0.55" '
                       'rgb2="0.84 0.60 0.53"\n             width="64" height="64"/>\n'
                       '    <material name="retina" texture="retina" texrepeat="8 8"/>')
        light_xml = (f'<light name="{LIGHT}" pos="0 0 60" dir="0 0 -1" castshadow="false" '
                     f'diffuse="0.5 0.5 0.5"/>')
        headlight_xml = '<headlight ambient="0.35 0.35 0.35" diffuse="0.5 0.5 0.5" specular="0.05 0.05 0.05"/>'
        steel = ""
    port, Rn = g.port, g.rcm_rotation()
    a = g.floor_radius
    if curved_retina:
        floor_asset = (f'<hfield name="retina" nrow="{HFIELD_N}" ncol="{HFIELD_N}" '
                       f'size="{a:.6g} {a:.6g} {HFIELD_ELEV:.6g} 0.5"/>')
        floor_xml = (f'<geom name="{FLOOR_GEOM}" type="hfield" hfield="retina" pos="0 0 {HFIELD_Z0:.6g}" '
                     f'class="visual" material="retina"/>\n'
                     f'    <body name="{RETINA_BODY}" mocap="true">\n      {_retina_tiles(retina_radius)}\n    </body>')
    else:
        floor_asset = ""
        floor_xml = (f'<geom name="{FLOOR_GEOM}" type="plane" size="{a:.6g} {a:.6g} 0.1"\n'
                     f'          contype="1" conaffinity="1" rgba="0 0 0 0" group="3"/>\n'
                     f'    <geom name="retina" type="cylinder" pos="0 0 -0.05" size="{a:.6g} 0.05"\n'
                     f'          class="visual" material="retina"/>')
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
    {headlight_xml}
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
    <mesh name="wall" vertex="{verts}" face="{faces}"/>{floor_asset}
    {_torus_mesh(g.black)}
    {_torus_mesh(g.orange, 64)}
    {texture_xml}
  </asset>
  <worldbody>
    {light_xml}
    {floor_xml}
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
                  size="{g.shaft_radius:.6g}" rgba="0.75 0.75 0.78 1"{steel}/>
            <body name="roll_link">
              <joint name="roll" type="hinge" axis="0 0 1" range="-12.6 12.6"/>
              <inertial pos="0 0 0" mass="0.001" diaginertia="1e-5 1e-5 1e-5"/>
              <site name="{TIP_SITE}" size="0.03" rgba="0 1 0 0"/>
              <body name="jaw_l">
                <joint name="jaw_l" type="slide" axis="1 0 0" range="0 {half_gap:.6g}"/>
                <geom name="pad_l" class="tool" type="box" pos="{g.pad_thickness / 2:.6g} 0 0" {pad}
                      rgba="0.55 0.55 0.6 1"{steel}/>
              </body>
              <body name="jaw_r">
                <joint name="jaw_r" type="slide" axis="-1 0 0" range="0 {half_gap:.6g}"/>
                <geom name="pad_r" class="tool" type="box" pos="{-g.pad_thickness / 2:.6g} 0 0" {pad}
                      rgba="0.55 0.55 0.6 1"{steel}/>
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
