"""Online re-calibration as the runtime runs it: the transform composition by hand, the
/runtime/transform writer round trip, the runtime switch and its config, and the tracker on
frames the simulator renders."""

from __future__ import annotations

import dataclasses

import h5py
import numpy as np
import pytest

from rcmact_cli.core import geometry as G
from rcmact_cli.core.errors import ConfigError, InputError
from rcmact_cli.policy.online import (OnlineRecalibration, moved_camera, read_transform, summary, tip_error,
                                      write_transform)
from rcmact_cli.policy.recalibrate import project, triangulate
from rcmact_cli.policy.recalibrate import OnlineConfig
from rcmact_cli.policy.runtime import RUNTIMES, RuntimeConfig

RS, DS = G.so3_exp(np.radians([2.0, 0.0, -1.0])), np.array([1.0, -0.5, 0.2])  # start fit, phantom frame
RB, DB = G.so3_exp(np.radians([0.0, 3.0, 0.0])), np.array([0.3, 0.1, -0.2])  # the policy's start transform


def tracker(**kw) -> OnlineRecalibration:
    P = np.hstack([np.eye(3), np.array([[0.0], [0.0], [80.0]])])
    return OnlineRecalibration(OnlineConfig(), {"left": P, "right": P}, np.zeros(3), 0.2, (RS, DS),
                               np.eye(3), **kw)


def test_the_policy_transform_moves_as_the_estimate_moves():
    online = tracker()
    R, d = online.policy_transform((RB, DB))
    assert np.allclose(R, RB) and np.allclose(d, DB)  # nothing moved yet: the policy's own start fit
    # the estimate moves by a known drift D (p_robot = D(T_start p)): the policy's transform is D o T_base
    RD, DD = G.so3_exp(np.radians([0.0, 0.0, 0.5])), np.array([0.05, -0.02, 0.1])
    online.current = {**online.current, "R": RD @ RS, "d": RD @ DS + DD}
    R, d = online.policy_transform((RB, DB))
    assert np.allclose(R, RD @ RB) and np.allclose(d, RD @ DB + DD)


def test_a_camera_moved_by_the_motion_since_its_frame_triangulates_the_point_now():
    from rcmact_cli.sim.scene import PhantomGeometry

    g = PhantomGeometry()
    PL, PR = (g.projection(c, 128, 96) for c in g.cameras)
    now, shift = np.array([0.5, 0.3, 0.4]), np.array([0.2, -0.1, 0.05])  # the tool moved since the left frame
    uv_left, uv_right = project(PL, now - shift), project(PR, now)
    assert np.allclose(project(moved_camera(PL, shift), now), uv_left)
    assert np.allclose(triangulate([moved_camera(PL, shift), PR], [uv_left, uv_right]), now, atol=1e-9)
    assert np.linalg.norm(triangulate([PL, PR], [uv_left, uv_right]) - now) > 0.5  # unmoved: depth way off


def test_transform_writer_round_trip(tmp_path):
    n = 4
    rows = {"t_ns": np.arange(n) * 66_666_667, "R": np.stack([RS] * n), "d": np.tile(DS, (n, 1)),
            "sigma_mm": np.full((n, 3), 0.01), "n_used": np.arange(n), "n_rejected": np.zeros(n, int),
            "R_true": np.stack([RS] * n), "d_true": np.tile(DS + [0.0, 0.0, 0.1], (n, 1)), "tip": np.zeros((n, 3))}
    with h5py.File(tmp_path / "t.h5", "w") as f:
        write_transform(f, rows, {"frames": 7})
    with h5py.File(tmp_path / "t.h5") as f:
        back = read_transform(f)
    for k, v in rows.items():
        assert np.array_equal(back[k], v) and back[k].shape == np.shape(v), k
    assert back["frames"] == 7
    # the estimate's d is 0.1 mm above the truth's along robot z: it maps every point 0.1 mm along R^T z
    e = tip_error(back)
    assert np.allclose(e, np.tile(RS.T @ [0.0, 0.0, 0.1], (n, 1)))
    s = summary(back, points=3)
    assert s["tip_error_rms_mm"] == pytest.approx(0.1) == s["start_error_rms_mm"]
    assert s["series"]["t_s"] == pytest.approx([0.0, 2 / 15, 0.2], abs=1e-6)  # rows 0, 2, 3 of 4 and len(s["series"]["d"]) == 3
    with h5py.File(tmp_path / "none.h5", "w") as f:
        assert read_transform(f) is None


def test_the_runtime_switch_is_off_in_both_presets_and_checked():
    assert RUNTIMES["paper"].recalibrate == "off" and RUNTIMES["rcmact"].recalibrate == "off"
    on = dataclasses.replace(RUNTIMES["paper"], recalibrate="online")
    assert on.label() == "paper (recalibrate online)"
    with pytest.raises(ConfigError, match="recalibrate"):
        RuntimeConfig(recalibrate="sometimes")


def test_the_switch_and_the_fit_come_from_a_runtime_toml(tmp_path):
    from rcmact_cli.stages.rollout import resolve_config, RolloutConfig

    f = tmp_path / "online.toml"
    f.write_text('[runtime]\nname = "rcmact"\nrecalibrate = "online"\n[online]\ntau_s = 1.5\n')
    cfg = resolve_config(tmp_path, f)
    assert cfg.runtime.recalibrate == "online" and cfg.runtime.name == "rcmact" and cfg.online.tau_s == 1.5
    assert resolve_config(tmp_path, f, runtime="paper").runtime.recalibrate == "online"
    for text, field in (('[runtime]\nrecalibrate = "maybe"\n', "recalibrate"),
                        ("[runtime]\nrecalibrate = 1\n", "recalibrate"),
                        ("[online]\ntau_s = -1.0\n", "tau_s")):
        f.write_text(text)
        with pytest.raises((ConfigError, InputError), match=field):
            resolve_config(tmp_path, f)
    with pytest.raises(ConfigError, match="recalibrate"):
        RolloutConfig(run=tmp_path, server="ws://localhost:1", runtime=dataclasses.replace(RUNTIMES["rcmact"],
                                                                                         recalibrate="online"))


def test_frames_of_the_simulator_pull_an_offset_start_back_to_the_truth():
    from rcmact_cli.sim.env import EnvConfig, EyeSimEnv
    from rcmact_cli.sim.rig import IDEAL

    env = EyeSimEnv(EnvConfig(rig=IDEAL))
    env.reset(np.random.default_rng(11))
    # the start fit 0.25 mm off in x, y: the detected tip, seen well in x, y, corrects it
    start = (env.R.copy(), env.d + env.R @ np.array([0.25, -0.2, 0.0]))
    w, h = env.config.image_width, env.config.image_height
    online = OnlineRecalibration(OnlineConfig(prior_sigma_mm=0.5), {c: env.g.projection(c, w, h) for c in env.g.cameras},
                                 env.rcm_robot, env.g.pad_length / 2, start,
                                 np.stack(list(env.g.fiducials().values())), 0.0, delay_s=0.05,
                                 max_gap_s=0.02)
    q0 = env.qpos_robot()
    for k in range(90):
        target = q0 + np.concatenate([np.array([np.sin(k / 6), np.cos(k / 5) - 1, 0.3 * np.sin(k / 9)]) * 0.8, [0, 0]])
        env.step(target, render=False)
        cam = env.g.cameras[k % 2]  # unsynchronised cameras: one view per step, 1/60 s apart
        online.observe(env.t, env.qpos_robot(), {cam: env.render()[cam]})
        est = online.update(env.t)
    assert online.n_pairs >= 40 and len(online.pending) > 0  # the latest frames wait out the delay
    probe = env.qpos_robot()[:3]
    def err(R, d):
        return np.linalg.norm((G.apply_inverse(R, d, probe) - G.apply_inverse(env.R, env.d, probe))[:2])
    assert err(*start) > 0.3 and err(est["R"], est["d"]) < 0.1
    assert 0 < est["sigma_xyz_mm"][0] < est["sigma_xyz_mm"][2]
