"""The stereo microscope's renderer: what stands still drawn once, what moves every frame.

On llvmpipe (software OpenGL) a frame's cost is mostly geoms that do not move: the textured
retina heightfield alone is about two thirds of it, and a ring at rest costs as much as the
instrument. So each camera keeps a still layer, colour and depth, of the static geoms
(MuJoCo's mjCAT_STATIC) and of the moving ones that have stood still for REST_FRAMES frames
(a ring at rest), redrawn when one of them moves; each frame renders only the other geoms,
less those whose bounding sphere lies outside the view frustum, over a cleared buffer and
takes, per pixel, whichever of the two is nearer. That is what one mjr_render of the whole
scene gives, bit for bit, when every geom is opaque and nothing is shadowed, reflected or
multisampled (so in this model, scene.build_mjcf; otherwise every frame is rendered whole):
a pixel shows its nearest fragment, and a fragment's colour and depth do not depend on what
else is drawn. Only between fragments of equal depth would the draw order decide, so a frame
with such a tie across the two layers is rendered whole. tests/test_sim_render.py compares
the two renderings frame by frame.
"""

from __future__ import annotations

import mujoco
import numpy as np

STATIC = int(mujoco.mjtCatBit.mjCAT_STATIC)
MOVING = int(mujoco.mjtCatBit.mjCAT_DYNAMIC) | int(mujoco.mjtCatBit.mjCAT_DECOR)
ALL = int(mujoco.mjtCatBit.mjCAT_ALL)
STILL = STATIC | int(mujoco.mjtCatBit.mjCAT_DYNAMIC)  # decorations are drawn with what moves
REST_FRAMES = 15  # frames a geom stands still before it joins the still layer (a redraw costs ~10 frames' saving)


class CameraRenderer:
    """Images (H, W, 3) uint8 RGB from the model's named cameras, as mujoco.Renderer renders them."""

    def __init__(self, model: mujoco.MjModel, height: int, width: int):
        # mujoco.Renderer owns the GL and MuJoCo render contexts (and frees them in order).
        self._gl = mujoco.Renderer(model, height, width)
        self.model = model
        self._ctx = self._gl._mjr_context
        self._scene = mujoco.MjvScene(model, maxgeom=1000)
        self._option = mujoco.MjvOption()
        self._rect = mujoco.MjrRect(0, 0, width, height)
        self._rgb = np.empty((height, width, 3), np.uint8)  # GL rows run bottom-up
        self._depth = np.empty((height, width), np.float32)  # 0 at the far plane (reversed z)
        self._near3 = np.empty((height, width, 3), bool)
        self._moving: np.ndarray | None = None  # ids of the drawn geoms of mjCAT_DYNAMIC, (G,)
        self._layered = True  # whether layers give the whole render (set at the first frame)
        self._views: dict[str, _View] = {}
        self.whole_frames = 0  # frames rendered whole because of a depth tie

    def static_changed(self) -> None:
        """Forget the still layers: call after changing how any geom looks (lights, heightfield)."""
        for v in self._views.values():
            v.layer = None

    def upload_hfield(self, hfield_id: int) -> None:
        """Send a heightfield's new data to the GL context (and forget the still layers)."""
        self._gl._gl_context.make_current()
        mujoco.mjr_uploadHField(self.model, self._ctx, hfield_id)
        self.static_changed()

    def render(self, data: mujoco.MjData, camera: str) -> np.ndarray:
        """The camera's image of `data` (kinematics must be current)."""
        self._gl._gl_context.make_current()  # another renderer's context may be current
        v = self._views.get(camera) or self._new_view(data, camera)
        if not self._layered:
            self._draw(data, v, ALL)
            return self._rgb[::-1].copy()
        ids = self._moving
        pose = np.concatenate([data.geom_xpos[ids], data.geom_xmat[ids]], axis=1)  # (G, 12)
        v.still_for = np.where((pose == v.pose).all(1), v.still_for + 1, 0)
        v.pose = pose
        seen = v.in_view(data.geom_xpos[ids], self.model.geom_rbound[ids])
        resting = (v.still_for >= REST_FRAMES) & seen
        if (v.layer is None or (pose[v.members] != v.layer_pose[v.members]).any()
                or (resting & ~v.members).any()):
            self._draw(data, v, STILL, hide=ids[~resting])
            # Where the layer is empty, the moving pass (cleared alike) is the whole frame: a depth
            # below any fragment's makes it win there, and never ties.
            v.layer = (self._rgb.copy(), np.where(self._depth > 0, self._depth, np.float32(-1.0)))
            v.members, v.layer_pose = resting, pose
        rgb_s, depth_s = v.layer
        self._draw(data, v, MOVING, hide=ids[v.members | ~seen])
        if (self._depth == depth_s).any():
            self.whole_frames += 1
            self._draw(data, v, ALL)
            return self._rgb[::-1].copy()
        near = np.greater(self._depth, depth_s)
        for c in range(3):  # a full-shape mask: copyto with a broadcast one is ~10x slower
            self._near3[..., c] = near
        out = rgb_s.copy()
        np.copyto(out, self._rgb, where=self._near3)
        return out[::-1].copy()  # GL rows run bottom-up

    def close(self) -> None:
        self._gl.close()

    def _draw(self, data: mujoco.MjData, view: "_View", catmask: int, hide: np.ndarray | None = None) -> None:
        """Render the geoms of `catmask` less `hide` into self._rgb and self._depth."""
        rgba = self.model.geom_rgba
        alpha = rgba[hide, 3].copy() if hide is not None else None
        try:  # mjv_updateScene leaves out a geom of alpha 0
            if hide is not None:
                rgba[hide, 3] = 0.0
            mujoco.mjv_updateScene(self.model, data, self._option, None, view.camera, catmask, self._scene)
        finally:
            if hide is not None:
                rgba[hide, 3] = alpha
        mujoco.mjr_render(self._rect, self._scene, self._ctx)
        mujoco.mjr_readPixels(self._rgb, self._depth, self._rect, self._ctx)

    def _new_view(self, data: mujoco.MjData, name: str) -> "_View":
        cam = mujoco.MjvCamera()
        cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
        cam.fixedcamid = self.model.camera(name).id
        mujoco.mjv_updateScene(self.model, data, self._option, None, cam, ALL, self._scene)
        if self._moving is None:
            geoms = self._scene.geoms[:self._scene.ngeom]
            self._moving = np.array([g.objid for g in geoms if g.category == int(mujoco.mjtCatBit.mjCAT_DYNAMIC)
                                     and g.objtype == int(mujoco.mjtObj.mjOBJ_GEOM)], int)
            m = self.model
            self._layered = bool(m.vis.quality.offsamples == 0 and not m.light_castshadow.any() and all(
                g.rgba[3] == 1 and not (g.reflectance > 0 and g.type == int(mujoco.mjtGeom.mjGEOM_PLANE))
                for g in geoms))
        fixed = self.model.cam_bodyid[cam.fixedcamid] == 0
        v = self._views[name] = _View(cam, self._scene.camera[0], self._rect, len(self._moving), fixed)
        return v


class _View:
    """One camera: its frustum, the moving geoms' recent poses, and its still layer."""

    def __init__(self, camera: mujoco.MjvCamera, gl: mujoco.MjvGLCamera, rect: mujoco.MjrRect, n: int,
                 fixed: bool):
        self.camera = camera
        self.pose = np.full((n, 12), np.nan)  # the moving geoms' poses at the last frame
        self.still_for = np.zeros(n, int)  # frames each has stood still
        self.layer: tuple[np.ndarray, np.ndarray] | None = None  # (rgb, depth), GL row order
        self.members = np.zeros(n, bool)  # the moving geoms in it
        self.layer_pose = self.pose
        self.planes = _frustum_planes(gl, rect) if fixed else None

    def in_view(self, pos: np.ndarray, radius: np.ndarray) -> np.ndarray:
        """Whether each bounding sphere (pos (G, 3), radius (G,)) may reach the image: False only
        for one wholly outside a side of the view frustum (its triangles make no fragment)."""
        if self.planes is None:
            return np.ones(len(pos), bool)
        origin, normals = self.planes
        dist = (pos - origin) @ normals.T  # (G, 5) signed distances outside each plane
        return ~(dist > 1.05 * radius[:, None] + 0.05).any(1)  # a margin for float32 rendering


def _frustum_planes(gl: mujoco.MjvGLCamera, rect: mujoco.MjrRect) -> tuple[np.ndarray, np.ndarray]:
    """A fixed camera's origin (3,) and the outward unit normals (5, 3) (world) of planes through it
    that bound its view: the frustum's four sides as mjr_render sets them up (the width from the
    viewport's aspect unless the camera fixes it), and behind the camera."""
    fwd = np.asarray(gl.forward, float)
    right = np.cross(fwd, np.asarray(gl.up, float))
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    n, c, top, bottom = gl.frustum_near, gl.frustum_center, gl.frustum_top, gl.frustum_bottom
    half = gl.frustum_width or 0.5 * rect.width / rect.height * (top - bottom)
    sides = [n * right - (c + half) * fwd, -n * right + (c - half) * fwd,
             n * up - top * fwd, -n * up + bottom * fwd]
    normals = [v / np.linalg.norm(v) for v in sides] + [-fwd]
    return np.asarray(gl.pos, float), np.asarray(normals)
