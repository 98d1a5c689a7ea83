"""The simulator's renderer (sim/render.py) gives, frame by frame, what one whole-scene mjr_render gives."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from rcmact_cli.sim.env import EnvConfig, EyeSimEnv  # noqa: E402
from rcmact_cli.sim.expert import ExpertConfig, run_expert_episode  # noqa: E402
from rcmact_cli.sim.render import CameraRenderer  # noqa: E402
from rcmact_cli.sim.rig import rig_profile  # noqa: E402


class Checked(CameraRenderer):
    """CameraRenderer that renders every frame whole too (its own GL context) and keeps count."""

    def __init__(self, model, height, width):
        super().__init__(model, height, width)
        self.whole = mujoco.Renderer(model, height, width)
        self.frames = self.mismatches = self.layers_with_rings = self.culled = 0

    def upload_hfield(self, hfield_id):
        super().upload_hfield(hfield_id)
        self.whole._gl_context.make_current()
        mujoco.mjr_uploadHField(self.model, self.whole._mjr_context, hfield_id)

    def render(self, data, camera):
        img = super().render(data, camera)
        self.whole.update_scene(data, camera=camera)
        self.frames += 1
        self.mismatches += not np.array_equal(img, self.whole.render())
        v = self._views[camera]
        self.layers_with_rings += bool(v.members.any())
        self.culled += int((~v.in_view(data.geom_xpos[self._moving], self.model.geom_rbound[self._moving])).sum())
        return img


@pytest.mark.parametrize("rig", ["paper", "ideal"])
def test_renderer_matches_a_whole_scene_render_every_frame(rig, monkeypatch):
    monkeypatch.setattr("rcmact_cli.sim.render.CameraRenderer", Checked)
    env = EyeSimEnv(EnvConfig(image_width=48, image_height=36, rig=rig_profile(rig)))
    for i in range(2):  # the second episode: new retina, light and rings in the same renderer
        run_expert_episode(env, [11, i], ExpertConfig(dart_noise_mm=0.3))
    r = env._renderer
    assert r.frames > 1500 and r.mismatches == 0
    assert r.layers_with_rings > r.frames // 3  # resting rings were drawn from the still layer
    assert r.culled > 0  # and geoms outside the view were left out


TIE_XML = """<mujoco>
  <visual><global offwidth="40" offheight="30"/><quality shadowsize="0" offsamples="0"/></visual>
  <worldbody>
    <light name="lamp" pos="0 0 5" dir="0 0 -1" castshadow="false"/>
    <camera name="top" pos="0 0 10" xyaxes="1 0 0 0 1 0" fovy="40"/>
    <geom name="floor" type="box" size="2 2 0.1" rgba="0.2 0.6 0.2 1"/>
    <body name="lid" mocap="true"><geom name="lid" type="box" size="2 2 0.1" rgba="0.9 0.1 0.1 1"/></body>
  </worldbody>
</mujoco>"""


def test_a_depth_tie_between_still_and_moving_geoms_renders_the_frame_whole():
    model = mujoco.MjModel.from_xml_string(TIE_XML)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)  # the moving box coincides with the still one
    r, whole = CameraRenderer(model, 30, 40), mujoco.Renderer(model, 30, 40)
    img = r.render(data, "top")
    whole.update_scene(data, camera="top")
    assert r.whole_frames == 1 and np.array_equal(img, whole.render())
    data.mocap_pos[0] = [1.0, 0.0, 0.5]  # lifted clear: no tie, composited
    mujoco.mj_forward(model, data)
    img = r.render(data, "top")
    whole.update_scene(data, camera="top")
    assert r.whole_frames == 1 and np.array_equal(img, whole.render())
    assert len(np.unique(img.reshape(-1, 3), axis=0)) > 2  # floor and lid both in view


def test_the_still_layer_is_redrawn_when_the_light_changes():
    model = mujoco.MjModel.from_xml_string(TIE_XML)
    data = mujoco.MjData(model)
    data.mocap_pos[0] = [1.0, 0.0, 0.5]
    mujoco.mj_forward(model, data)
    r, whole = CameraRenderer(model, 30, 40), mujoco.Renderer(model, 30, 40)
    before = r.render(data, "top")
    model.light_diffuse[0] *= 0.5
    r.static_changed()
    img = r.render(data, "top")
    whole.update_scene(data, camera="top")
    assert np.array_equal(img, whole.render()) and not np.array_equal(img, before)


def test_a_model_with_a_transparent_geom_is_rendered_whole():
    model = mujoco.MjModel.from_xml_string(TIE_XML.replace('rgba="0.9 0.1 0.1 1"', 'rgba="0.9 0.1 0.1 0.5"'))
    data = mujoco.MjData(model)
    data.mocap_pos[0] = [1.0, 0.0, 0.5]
    mujoco.mj_forward(model, data)
    r, whole = CameraRenderer(model, 30, 40), mujoco.Renderer(model, 30, 40)
    img = r.render(data, "top")
    whole.update_scene(data, camera="top")
    assert not r._layered and np.array_equal(img, whole.render())
