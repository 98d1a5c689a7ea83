"""The classical tip detector on rendered frames of the simulator (tiny scenes), and by hand."""

from __future__ import annotations

import numpy as np
import pytest

from rcmact_cli.core.errors import ConfigError
from rcmact_cli.policy.recalibrate import project
from rcmact_cli.policy.tipdetect import DetectorConfig, detect_tip, hint, jaw_end, shaft_axis


def test_a_drawn_shaft_by_hand():
    im = np.zeros((96, 128, 3), np.uint8)
    im[...] = (220, 110, 70)  # the retina's orange
    im[46:50, :40] = (150, 150, 155)  # a grey shaft from the left edge to u = 40
    uv = detect_tip(im, np.array([38.0, 48.0]), np.array([1.0, 0.0]))
    assert uv == pytest.approx([39.5, 48.0])  # the last pixel centre, on the shaft's centre line
    im[60:64, 50:54] = (60, 60, 60)  # dark (the black ring): not tool
    assert np.isnan(detect_tip(im, np.array([52.0, 62.0]), np.array([1.0, 0.0]))).all()
    im[20:23, 70:73] = (150, 150, 150)  # grey but not joined to a shaft behind the hint
    assert np.isnan(detect_tip(im, np.array([72.0, 21.0]), np.array([1.0, 0.0]))).all()


def test_found_on_rendered_frames_within_two_pixels():
    from rcmact_cli.sim.env import EnvConfig, EyeSimEnv

    env = EyeSimEnv(EnvConfig())
    env.reset(np.random.default_rng(5))
    half = env.g.pad_length / 2
    errors = []
    for step in range(3):
        target = env.qpos_robot() + np.array([0.4, -0.3, -0.2, 0.0, 0.0]) * (step > 0)
        env.step(target, render=False)
        images = env.render()
        tip, frame = env.tip_pose_c0()
        robot = env.qpos_robot()[:3]
        for cam, im in images.items():
            P = env.g.projection(cam, im.shape[1], im.shape[0])
            uv, a = hint(P, env.R, env.d, jaw_end(robot, env.rcm_robot, half), shaft_axis(robot, env.rcm_robot))
            assert np.allclose(uv, project(P, tip + frame[:, 2] * half), atol=1e-6)  # the hint is the truth here
            errors.append(np.linalg.norm(detect_tip(im, uv + np.array([2.0, -1.5]), a) - uv))
    assert max(errors) < 2.0


@pytest.mark.parametrize("field,value", [("radius_px", 0.0), ("spread_max", 0), ("value_min", 255), ("min_pixels", 0)])
def test_bad_config(field, value):
    with pytest.raises(ConfigError, match=field.replace("_", "-")):
        DetectorConfig(**{field: value})
