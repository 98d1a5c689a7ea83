"""Relative action targets and image-shift augmentation: the data side, the runtime side, training."""

import dataclasses
import json

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from policy_helpers import TINY, make_episodes, seal_episodes, tiny_weights
from rcmact_cli.cli import app
from rcmact_cli.core import formats as F
from rcmact_cli.core.errors import ConfigError
from rcmact_cli.policy import data as D
from rcmact_cli.policy.checkpoint import load_checkpoint
from rcmact_cli.policy.runtime import RUNTIMES, Policy
from rcmact_cli.stages import train as T


def test_targets_round_trip_and_leave_the_gripper_absolute():
    rng = np.random.default_rng(0)
    q = rng.normal(size=(4, 5))  # (B, S)
    a = rng.normal(size=(4, 6, 5))  # (B, K, A)
    assert D.to_targets(a, q, "absolute") is a and D.from_targets(a, q, "absolute") is a
    xy = D.to_targets(a, q, "relative-xy")
    assert np.allclose(xy[..., :2], a[..., :2] - q[:, None, :2]) and np.array_equal(xy[..., 2:], a[..., 2:])
    assert np.allclose(D.from_targets(xy, q, "relative-xy"), a)


def test_relative_stats_and_batches_are_offsets_from_the_current_state(tmp_path):
    paths = sorted(make_episodes(tmp_path / "eps", n=2, rows=30).glob("*.h5"))
    eps = [D.load_episode(D.read_episode_info(p), TINY.image_size, tmp_path / "cache") for p in paths]
    k = 5
    stats = D.compute_stats(eps, chunk=k, action_mode="relative-xy")
    # by hand: every valid chunk entry of every row (the 60 rows are under max_frames)
    offs = np.concatenate([e.action[t:t + k] - np.r_[e.qpos[t, :2], 0.0, 0.0, 0.0] for e in eps for t in range(len(e))])
    assert np.allclose(stats["action_mean"], offs.mean(0))
    assert np.allclose(stats["action_std"], np.maximum(offs.std(0, ddof=1), D.STD_MIN))
    absolute = D.compute_stats(eps)
    assert np.allclose(stats["abs_action_std"], absolute["action_std"])  # evaluation's unit is kept
    ds = D.ChunkDataset(eps, k, stats, "relative-xy")
    b = ds.batch([3])
    e, t = eps[0], 3
    want = (e.action[t:t + k] - np.r_[e.qpos[t, :2], 0.0, 0.0, 0.0] - stats["action_mean"]) / stats["action_std"]
    assert np.allclose(b["action"][0], want, atol=1e-6)


def test_shift_images_moves_content_with_edge_padding_and_is_seeded():
    img = np.zeros((1, 2, 10, 12, 3), np.uint8)
    img[0, :, 4, 5] = 255  # one bright pixel per camera
    out, shift = D.shift_images(img, 2, np.random.default_rng(5))
    again, _ = D.shift_images(img, 2, np.random.default_rng(5))
    assert out.shape == img.shape and np.array_equal(out, again) and shift.shape == (1, 2, 2)
    dy, dx = np.random.default_rng(5).integers(0, 5, size=(2, 1, 1))
    for c in range(2):
        ys, xs = np.nonzero(out[0, c, :, :, 0])
        assert (ys[0], xs[0]) == (4 + 2 - dy[0, 0], 5 + 2 - dx[0, 0])  # moved by up to 2 px
        assert (xs[0] - 5, ys[0] - 4) == tuple(shift[0, c])  # the content's move (+x right, +y down)
    shared, _ = D.shift_images(np.repeat(img, 20, axis=0), 2, np.random.default_rng(1))
    assert np.array_equal(shared[:, 0], shared[:, 1])  # both views alike: disparity kept
    assert len({tuple(np.argwhere(f[:, :, 0])[0]) for f in shared[:, 0]}) > 1
    assert D.shift_images(img, 0, np.random.default_rng(0))[0] is img
    edge = np.tile(np.arange(12, dtype=np.uint8)[None, None, None, :, None], (1, 1, 10, 1, 3))
    moved, _ = D.shift_images(edge, 3, np.random.default_rng(1))
    assert moved.min() == 0 and moved.max() == 11  # replicated edge, never wrapped-around content


def train_tiny(tmp_path, mode: str, **episodes) -> tuple[dict, Policy]:
    """A tiny policy of action mode `mode` trained for 4 steps: its best.pt and the deployed policy."""
    eps = make_episodes(tmp_path / "eps", n=3, **episodes)
    cfg = dataclasses.replace(TINY, action_mode=mode, image_shift=2)
    T.run(T.TrainConfig(episodes=eps, out=tmp_path / "run", policy=cfg, steps=4, val_fraction=0))
    best = tmp_path / "run" / "checkpoints" / "best.pt"
    return load_checkpoint(best), Policy.load(best)


def query_two_states(pol: Policy, q: np.ndarray, state: slice) -> tuple[dict, np.ndarray, np.ndarray]:
    """Random frames for two states q (2, 5); `predict_chunk`'s (2, K, 5) and the model's own chunk,
    fed the normalised state's `state` entries, denormalised (the targets)."""
    rng = np.random.default_rng(0)
    images = {c: rng.integers(0, 256, (2, 24, 32, 3), dtype=np.uint8) for c in ("left", "right")}
    chunk = pol.predict_chunk(q, images)  # (B, K, 5) absolute
    with torch.no_grad():
        qn = torch.as_tensor(((q - pol.q_mean) / pol.q_std)[:, state], dtype=torch.float32)
        raw = pol.model(qn, torch.as_tensor(pol._images(images, batched=True)))[0].double().numpy()
    return images, chunk, raw * pol.a_std + pol.a_mean


def test_relative_policy_predicts_offsets_and_the_runtime_adds_the_state(tmp_path):
    data, pol = train_tiny(tmp_path, "relative-xy")
    assert data["policy_config"]["action_mode"] == "relative-xy"
    q = np.array([[1.0, 2.0, 3.0, 0.1, 0.0], [6.0, 5.0, 4.0, -0.2, 1.0]])
    _, chunk, raw = query_two_states(pol, q, slice(None))  # raw: offsets
    assert np.allclose(chunk[..., :2], raw[..., :2] + q[:, None, :2])
    assert np.allclose(chunk[..., 2:], raw[..., 2:])


def test_image_shift_changes_training_and_bad_values_are_refused(tmp_path):
    for bad in ({"action_mode": "delta"}, {"image_shift": -1}, {"image_shift": 12}):
        with pytest.raises(ConfigError):
            dataclasses.replace(TINY, **bad)
    eps = make_episodes(tmp_path / "eps", n=3)
    weights = [tiny_weights(eps, tmp_path / f"run{shift}", image_shift=shift) for shift in (0, 2)]
    assert any(not torch.equal(weights[0][k], weights[1][k]) for k in weights[0])


def test_cli_train_takes_policy_settings_from_a_config_file(tmp_path):
    eps = make_episodes(tmp_path / "eps", n=3)
    bad = tmp_path / "bad.toml"
    bad.write_text('[policy]\naction_mode = "delta"\n')
    r = CliRunner().invoke(app, ["train", str(eps), "--out", str(tmp_path / "bad"), "--config", str(bad)])
    assert r.exit_code == 2 and "bad.toml: policy.action_mode" in r.output and "relative-xy" in r.output
    assert not (tmp_path / "bad" / "checkpoints").exists()
    good = tmp_path / "absolute.toml"
    good.write_text('val_fraction = 0\nsteps = 2\n[policy]\naction_mode = "absolute"\nimage_shift = 2\n')
    r = CliRunner().invoke(app, ["train", str(eps), "--out", str(tmp_path / "ok"), "--chunk", "8", "--steps", "1",
                                 "--config", str(good), "--json"])
    assert r.exit_code == 0, r.output
    data = load_checkpoint(tmp_path / "ok" / "checkpoints" / "last.pt")
    cfg = data["policy_config"]
    assert (cfg["action_mode"], cfg["image_shift"], cfg["chunk"], data["step"]) == ("absolute", 2, 8, 1)  # flags over the file


def test_bf16_training_runs_learns_and_is_validated(tmp_path):
    with pytest.raises(ConfigError):
        dataclasses.replace(TINY, precision="fp16")
    eps = make_episodes(tmp_path / "eps", n=3)
    out = tmp_path / "bf16"
    res = T.run(T.TrainConfig(episodes=eps, out=out, policy=dataclasses.replace(TINY, precision="bf16"),
                              steps=30, val_fraction=0, log_every=5))
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    losses = [r["loss"] for r in rows if "loss" in r]
    assert np.isfinite(res.final_loss) and losses[-1] < losses[0]
    data = load_checkpoint(out / "checkpoints" / "last.pt")
    assert all(v.dtype == torch.float32 for v in data["model"].values() if v.is_floating_point())


def _project(geometry, cam: str, p: np.ndarray, w: int, h: int) -> np.ndarray:
    """Pixel (x right, y down; cv2 pixel-centre coordinates) of C0 point p in a rig camera."""
    pos, axes = geometry.camera_pose(cam)
    x, y = axes[:3], axes[3:]
    d = p - pos
    depth = d @ np.cross(y, x)  # along the viewing direction
    k = geometry.intrinsics(w, h)
    return np.array([k[0, 2] + k[0, 0] * (d @ x) / depth - 0.5, k[1, 2] - k[1, 1] * (d @ y) / depth - 0.5])


def spot_frames(geometry, p: np.ndarray, w: int, h: int) -> np.ndarray:
    """One sample's frames (1, N, H, W, 3): a bright 3x3 spot where each rig camera sees C0 point p."""
    img = np.zeros((1, len(geometry.cameras), h, w, 3), np.uint8)
    for c, cam in enumerate(geometry.cameras):
        u, v = np.round(_project(geometry, cam, p, w, h)).astype(int)
        img[0, c, v - 1:v + 2, u - 1:u + 2] = 255
    return img


def spot_centre(frames: np.ndarray, c: int) -> np.ndarray:
    """Centroid (x, y) in pixels of the bright spot in camera c of sample 0."""
    ys, xs = np.nonzero(frames[0, c, :, :, 0] > 128)
    return np.array([xs.mean(), ys.mean()])


def test_scene_shift_frames_show_the_rig_scene_moved_in_c0(tmp_path):
    from rcmact_cli.sim.scene import PhantomGeometry
    g, w, h = PhantomGeometry(), 96, 72
    mm_per_px = 0.126  # the simulated rig at 96 x 72, as docs/policy.md gives it
    eps = [D.load_episode(D.read_episode_info(p), TINY.image_size, tmp_path / "cache")
           for p in sorted(make_episodes(tmp_path / "eps", n=1, rows=12).glob("*.h5"))]
    ds = D.ChunkDataset(eps, 4, D.compute_stats(eps, chunk=4, action_mode="relative-xy"), action_mode="relative-xy")
    rng = np.random.default_rng(5)
    moved = 0
    for i in range(8):
        p = np.array([rng.uniform(-3, 3), rng.uniform(-2, 2), rng.uniform(0, 2.5)])
        img = spot_frames(g, p, w, h)
        out, shift = D.shift_images(img, 6, np.random.default_rng(i))
        t = ds.move_scene(ds.batch([0]), shift, mm_per_px)[0]
        for c, cam in enumerate(g.cameras):
            seen = spot_centre(out, c)
            # within a pixel of where the camera sees the moved point (rounding of the spot: 0.5 px)
            assert np.abs(seen - _project(g, cam, p + np.array([*t, 0.0]), w, h)).max() < 1.0
            if np.abs(shift[0, c]).max() >= 2:  # and not where it saw the point unmoved
                moved += 1
                assert np.abs(seen - _project(g, cam, p, w, h)).max() > 1.0
    assert moved >= 6  # the check above bit


def test_move_scene_moves_state_and_absolute_targets_and_keeps_offsets(tmp_path):
    paths = sorted(make_episodes(tmp_path / "eps", n=2, rows=30).glob("*.h5"))
    eps = [D.load_episode(D.read_episode_info(p), TINY.image_size, tmp_path / "cache") for p in paths]
    idx = [0, 5, 23, 30, 50]  # 23 and 50 run past their episode's end: padded entries
    shift = np.repeat(np.array([[3, -2], [0, 0], [-1, 4], [2, 2], [-3, -3]], np.float32)[:, None], 2, axis=1)
    t_expected = np.stack([shift[:, 0, 0], -shift[:, 0, 1]], -1) * 0.1
    for mode in ("relative-xy", "absolute"):
        stats = D.compute_stats(eps, chunk=8, action_mode=mode)
        ds = D.ChunkDataset(eps, 8, stats, action_mode=mode)
        batch = ds.batch(idx)
        before = {key: v.copy() for key, v in batch.items()}
        t = ds.move_scene(batch, shift, 0.1)
        assert np.allclose(t, t_expected)
        qm, qs = np.asarray(stats["qpos_mean"]), np.asarray(stats["qpos_std"])
        am, ast = np.asarray(stats["action_mean"]), np.asarray(stats["action_std"])
        q0, q1 = before["qpos"] * qs + qm, batch["qpos"] * qs + qm
        assert np.allclose(q1[:, :2] - q0[:, :2], t, atol=1e-4)
        assert np.array_equal(batch["qpos"][:, 2:], before["qpos"][:, 2:])  # height, roll, gripper
        a0 = D.from_targets(before["action"] * ast + am, q0, mode)
        a1 = D.from_targets(batch["action"] * ast + am, q1, mode)
        valid = ~before["is_pad"]
        # every commanded point moved with the tip: offsets unchanged, absolute points moved by t
        assert np.allclose((a1 - a0)[..., :2][valid], np.broadcast_to(t[:, None], a0[..., :2].shape)[valid], atol=1e-4)
        assert np.allclose(a1[..., 2:], a0[..., 2:], atol=1e-5)
        assert np.array_equal(batch["action"][before["is_pad"]], before["action"][before["is_pad"]])
        if mode == "relative-xy":
            assert np.array_equal(batch["action"], before["action"])


def test_shift_scene_changes_training_is_recorded_and_bad_values_are_refused(tmp_path):
    for bad in ({"shift_scene": -0.1, "image_shift": 2}, {"shift_scene": 0.126, "image_shift": 0}):
        with pytest.raises(ConfigError, match="shift-scene"):
            dataclasses.replace(TINY, **bad)
    eps = make_episodes(tmp_path / "eps", n=3)
    weights = [tiny_weights(eps, tmp_path / f"run{s}", image_shift=2, shift_scene=s) for s in (0.0, 0.126)]
    assert any(not torch.equal(weights[0][k], weights[1][k]) for k in weights[0])
    conf = tmp_path / "scene.toml"
    conf.write_text('shift_scene = 0.126\nval_fraction = 0\n[policy]\nimage_shift = 2\n')
    r = CliRunner().invoke(app, ["train", str(eps), "--out", str(tmp_path / "cli"), "--chunk", "8", "--steps", "2",
                                 "--config", str(conf), "--json"])
    assert r.exit_code == 0, r.output
    assert load_checkpoint(tmp_path / "cli" / "checkpoints" / "last.pt")["policy_config"]["shift_scene"] == 0.126
    conf.write_text('shift_scene = 0.126\n[policy]\nimage_shift = 0\n')
    r = CliRunner().invoke(app, ["train", str(eps), "--out", str(tmp_path / "bad"), "--config", str(conf)])
    assert r.exit_code == 2 and "scene.toml: shift_scene" in r.output and not (tmp_path / "bad" / "checkpoints").exists()


def _set_camera_matrix(eps, P) -> None:
    """Give every camera of every episode in `eps` the camera matrix P (attr of its frames)."""
    import h5py

    from rcmact_cli.core import formats as F
    for path in sorted(eps.glob("*.h5")):
        with h5py.File(path, "r+") as f:
            for cam in ("left", "right"):
                if P is None:
                    del f[F.image_key(cam)].attrs[F.A_P]
                else:
                    f[F.image_key(cam)].attrs[F.A_P] = P
    seal_episodes(eps)  # the folder's manifest over the changed files


def test_shift_scene_auto_reads_the_floor_scale_from_the_camera_matrices(tmp_path):
    from rcmact_cli.core.errors import InputError

    eps = make_episodes(tmp_path / "eps", n=3)  # 32x24 frames
    aug = dataclasses.replace(TINY, image_shift=2)  # trains at 32x24: 0.25 mm per px
    T.run(T.TrainConfig(episodes=eps, out=tmp_path / "none", policy=aug, steps=1, val_fraction=0))
    none = load_checkpoint(tmp_path / "none" / "checkpoints" / "last.pt")
    assert none["policy_config"]["shift_scene"] == 0.0  # no camera model: the frames move alone
    overhead = np.array([[4.0, 0, 0, 16], [0, -4.0, 0, 12], [0, 0, 0, 1]])  # 4 px per mm, image down = -y
    _set_camera_matrix(eps, overhead)
    T.run(T.TrainConfig(episodes=eps, out=tmp_path / "auto", policy=aug, steps=3, val_fraction=0))  # auto: default
    auto = load_checkpoint(tmp_path / "auto" / "checkpoints" / "last.pt")
    assert auto["policy_config"]["shift_scene"] == pytest.approx(0.25)
    given = tiny_weights(eps, tmp_path / "given", image_shift=2, shift_scene=0.25)
    assert all(torch.equal(auto["model"][k], given[k]) for k in given)  # the same training as the number

    r = CliRunner().invoke(app, ["train", str(eps), "--out", str(tmp_path / "cli"), "--chunk", "8", "--steps", "1",
                                 "--json"])
    assert r.exit_code == 0, r.output  # the cpu preset trains at 96x72: 0.25 * 32 / 96
    assert load_checkpoint(tmp_path / "cli" / "checkpoints" / "last.pt")["policy_config"]["shift_scene"] == \
        pytest.approx(0.25 / 3, abs=1e-6)

    with pytest.raises(ConfigError, match="set by train"):
        T.TrainConfig(episodes=eps, out=tmp_path / "x", policy=dataclasses.replace(aug, shift_scene=0.2))
    with pytest.raises(ConfigError, match="auto or a number"):
        T.TrainConfig(episodes=eps, out=tmp_path / "x", policy=aug, shift_scene="big")
    _set_camera_matrix(eps, np.array([[4.0, 0, 0, 16], [0, 4.0, 0, 12], [0, 0, 0, 1]]))  # image down = +y
    with pytest.raises(InputError, match="image axes"):
        T.run(T.TrainConfig(episodes=eps, out=tmp_path / "badax", policy=aug, steps=1, val_fraction=0))
    assert not (tmp_path / "badax" / "checkpoints").exists()


def test_tool_frame_targets_are_offsets_in_the_tools_frame_and_invert_exactly():
    rng = np.random.default_rng(1)
    q = rng.normal(size=(4, 5)) * [3, 3, 2, 2, 0.5]  # (B, S)
    a = rng.normal(size=(4, 6, 5)) * [3, 3, 2, 2, 0.5]  # (B, K, A)
    t = D.to_targets(a, q, "relative-tool")
    c, s = np.cos(q[:, 3])[:, None], np.sin(q[:, 3])[:, None]
    dx, dy = a[..., 0] - q[:, None, 0], a[..., 1] - q[:, None, 1]
    np.testing.assert_allclose(t[..., 0], c * dx + s * dy, atol=1e-12)  # Rz(-theta_t) (a_xy - q_xy)
    np.testing.assert_allclose(t[..., 1], -s * dx + c * dy, atol=1e-12)
    np.testing.assert_allclose(t[..., 2:4], a[..., 2:4] - q[:, None, 2:4], atol=1e-12)
    assert np.array_equal(t[..., 4], a[..., 4])  # the gripper stays absolute
    np.testing.assert_allclose(D.from_targets(t, q, "relative-tool"), a, rtol=0, atol=1e-12)
    np.testing.assert_allclose(D.to_targets(D.from_targets(a, q, "relative-tool"), q, "relative-tool"), a,
                               rtol=0, atol=1e-12)
    assert D.state_input(q, "relative-tool").shape == (4, 1) and np.array_equal(D.state_input(q, "relative-tool")[:, 0], q[:, 4])
    assert D.state_input(q, "relative-xy") is q and D.state_input_dim(5, "relative-tool") == 1


def _moved(e, R, d, phi):
    """Episode e with its robot frame changed: p -> R p + d, theta -> theta + phi (states and actions)."""
    out = {}
    for name in ("qpos", "action"):
        v = getattr(e, name).copy()
        v[:, :3] = v[:, :3] @ R.T + d
        v[:, 3] += phi
        out[name] = v
    return dataclasses.replace(e, **out)


def test_a_change_of_robot_frame_leaves_tool_frame_inputs_and_targets_unchanged(tmp_path):
    from rcmact_cli.core.geometry import so3_exp

    paths = sorted(make_episodes(tmp_path / "eps", n=2, rows=30).glob("*.h5"))
    eps = [D.load_episode(D.read_episode_info(p), TINY.image_size, tmp_path / "cache") for p in paths]
    idx, k = [0, 7, 25, 31, 50], 8  # 25 and 50 run past their episode's end: padded entries
    rng = np.random.default_rng(2)

    def batch(episodes, mode):
        return D.ChunkDataset(episodes, k, D.compute_stats(episodes, chunk=k, action_mode=mode), mode).batch(idx)

    for _ in range(4):  # a rotation about the vertical and a translation, as a whole-episode frame change
        phi = rng.uniform(-np.pi, np.pi)
        R, d = so3_exp(np.array([0.0, 0.0, phi])), rng.normal(size=3) * 5.0
        moved = [_moved(e, R, d, phi) for e in eps]
        a, b = batch(eps, "relative-tool"), batch(moved, "relative-tool")
        assert a["qpos"].shape == (5, 1)
        np.testing.assert_allclose(b["qpos"], a["qpos"], atol=1e-6)
        np.testing.assert_allclose(b["action"], a["action"], atol=1e-5)
        assert np.array_equal(a["is_pad"], b["is_pad"]) and np.array_equal(a["images"], b["images"])
        # the other modes see the frame: the same change moves their inputs or targets
        for mode in ("relative-xy", "absolute"):
            x, y = batch(eps, mode), batch(moved, mode)
            assert not (np.allclose(x["qpos"], y["qpos"], atol=1e-3) and np.allclose(x["action"], y["action"], atol=1e-3))
    # a tilt of the frame (a rotation about a horizontal axis) mixes z into x, y: no 4-DoF pose cancels it
    tilted = [_moved(e, so3_exp(np.array([0.3, 0.0, 0.0])), np.zeros(3), 0.0) for e in eps]
    assert not np.allclose(batch(eps, "relative-tool")["action"], batch(tilted, "relative-tool")["action"], atol=1e-3)


def test_a_tool_frame_policy_is_fed_the_gripper_and_deploys_absolute_commands(tmp_path):
    data, pol = train_tiny(tmp_path, "relative-tool", fmt=F.SYNCED_FORMAT)
    assert data["state_dim"] == 5 and data["model"]["state_proj.weight"].shape[1] == 1
    assert data["model"]["vae_state.weight"].shape[1] == 1
    q = np.array([[1.0, 2.0, 3.0, 0.7, 0.0], [6.0, 5.0, 4.0, -0.2, 1.0]])
    images, chunk, raw = query_two_states(pol, q, slice(4, 5))  # fed the gripper alone; raw: tool-frame offsets
    np.testing.assert_allclose(chunk, D.from_targets(raw, q, "relative-tool"), atol=1e-5)
    np.testing.assert_allclose(D.to_targets(chunk, q, "relative-tool"), raw, atol=1e-5)  # and back
    # the same observation at another x, y, z and theta: the same offsets, so the commands move with the tool
    q2 = q.copy()
    q2[:, :4] += [2.0, -1.0, 0.5, 0.4]
    np.testing.assert_allclose(D.to_targets(pol.predict_chunk(q2, images), q2, "relative-tool"), raw, atol=1e-5)
    # uncalibrated (identity transform): the first robot-frame command is the chunk's first entry
    o = {"qpos": q[0], "images": {c: v[0] for c, v in images.items()}}
    plain = Policy.load(tmp_path / "run" / "checkpoints" / "best.pt",
                        dataclasses.replace(RUNTIMES["paper"], inference_delay_ms=0.0))
    np.testing.assert_allclose(plain.act(o, 0.0), chunk[0, 0], atol=1e-9)


def test_move_scene_leaves_a_tool_frame_batch_unchanged(tmp_path):
    eps = [D.load_episode(D.read_episode_info(p), TINY.image_size, tmp_path / "cache")
           for p in sorted(make_episodes(tmp_path / "eps", n=2, rows=30).glob("*.h5"))]
    ds = D.ChunkDataset(eps, 8, D.compute_stats(eps, chunk=8, action_mode="relative-tool"), "relative-tool")
    batch = ds.batch([0, 5, 23])
    before = {key: v.copy() for key, v in batch.items()}
    t = ds.move_scene(batch, np.full((3, 2, 2), 3.0, np.float32), 0.1)
    assert np.allclose(t, [[0.3, -0.3]] * 3)
    for key in before:
        assert np.array_equal(batch[key], before[key])
