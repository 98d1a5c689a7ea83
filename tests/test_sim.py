"""Simulator: model compiles and steps cleanly, RCM holds, controller reaches, grasp rules, files."""

from __future__ import annotations

import json
import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import h5py  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from typer.testing import CliRunner  # noqa: E402

from rcmact_cli.core import formats as F  # noqa: E402
from rcmact_cli.core.geometry import fit_rigid  # noqa: E402
from rcmact_cli.sim.env import EnvConfig, EyeSimEnv  # noqa: E402
from rcmact_cli.sim.expert import run_expert_episode  # noqa: E402
from rcmact_cli.sim.grasp import GraspRules, check_closure  # noqa: E402
from sim_helpers import digest as _digest  # noqa: E402

SMALL = dict(image_width=32, image_height=24)


@pytest.fixture(scope="module")
def env() -> EyeSimEnv:
    return EyeSimEnv(EnvConfig(render=False))


@pytest.fixture(scope="module")
def demo(env):
    """One physics-only expert episode, with per-step RCM error and contacts collected."""
    from rcmact_cli.sim.recorder import Recorder

    rec = Recorder()
    res = run_expert_episode(env, [7, 0], recorder=rec, render=False)
    return res, rec, env.warnings()


def test_model_compiles_and_steps_without_warnings(env):
    env.reset([1, 2])
    for k in range(120):
        env.step(np.concatenate([env.to_robot(np.array([0.5, 0.5, 1.0])), [0.3, k / 120]]))
    assert env.warnings() == {}
    assert env.model.nu == 0 and env.model.nmocap == 2  # the RCM and the curved retina


def test_expert_demo_succeeds_with_zero_rcm_error_and_no_warnings(demo):
    res, rec, warnings = demo
    assert res["outcome"].success, res["outcome"]
    assert warnings == {}
    rcm = np.asarray(rec.truth["rcm_error"])
    assert rcm.max() < 1e-3  # < 1 um over the whole demo
    assert 15.0 <= res["task_duration_s"] <= 25.0


def test_fiducial_touches_recover_the_true_offset_on_the_ideal_rig():
    from rcmact_cli.sim.rig import IDEAL

    env = EyeSimEnv(EnvConfig(render=False, rig=IDEAL))
    env.reset([7, 0])
    fids = env.touch_fiducials(np.random.default_rng(0))
    ref = env.g.fiducials()
    ids = sorted(fids)
    R, d = fit_rigid(np.array([ref[i] for i in ids]), np.array([fids[i][0] for i in ids]))
    assert np.abs(R - env.R0).max() < 0.01 and np.linalg.norm(d - env.d0) < 0.05
    assert np.linalg.norm(env.d0) > 0.3  # the offset is large enough to matter


def test_controller_reaches_targets_within_20_um(env):
    env.reset([3, 3])
    rng = np.random.default_rng(0)
    for _ in range(3):
        p = np.array([rng.uniform(-3, 3), rng.uniform(-2, 2), rng.uniform(0.5, 4)])
        target = np.concatenate([env.to_robot(p), [rng.uniform(-1, 1), 0.0]])
        for _ in range(240):
            obs, info = env.step(target, render=False)
        assert np.linalg.norm(obs.qpos[:3] - target[:3]) < 0.02
        assert np.linalg.norm(info.tip_c0 - p) < 0.02
        assert abs(obs.qpos[3] - target[3]) < 1e-9


def test_controller_enforces_speed_limit(env):
    env.reset([3, 4])
    q0 = env.qpos_robot()
    far = q0 + np.array([5.0, 0, 0, 0, 0])
    obs, _ = env.step(far, render=False)
    step = np.linalg.norm(obs.qpos[:3] - q0[:3])
    assert step == pytest.approx(env.config.limits.max_speed_mm_s / env.config.control_hz, rel=1e-6)


# --- grasp rules: each one on the real model, with the jaws closing at a chosen pose -------
def _close_at(env: EyeSimEnv, offset_c0: np.ndarray, roll_extra_deg: float = 0.0,
              grip_steps: int = 0) -> EyeSimEnv:
    """Reset with the black ring at a known place, bring the jaws to the expert's grasp pose
    (+ offset, + roll error), close them, lift 1.5 mm; returns the env for inspection.
    grip_steps > 0 closes the way a 15 Hz runtime does: that many gripper targets, each held
    for 4 control periods, so the jaws pause between them."""
    from rcmact_cli.sim.expert import ExpertConfig, grasp_plan

    rings = {"black": (np.array([1.0, 1.5]), 0.0), "orange": (np.array([-1.5, -0.8]), 0.0)}
    env.reset([5, 5], rcm_offset=(np.eye(3), np.zeros(3)), rings=rings)
    plan = grasp_plan(env, np.random.default_rng(1), ExpertConfig(grasp_spread_deg=0, roll_noise_deg=0))
    G = plan["grasp_point"] + offset_c0
    th = plan["theta"] + np.radians(roll_extra_deg)

    def go(p, grip, n):
        for _ in range(n):
            env.step(np.concatenate([env.to_robot(p), [th, grip]]), render=False)

    go(G + [0, 0, 2.0], 0.0, 90)
    go(G, 0.0, 90)
    for grip in np.linspace(0, 1, grip_steps + 1)[1:]:
        go(G, grip, 4)
    go(G, 1.0, 30)
    go(G + [0, 0, 1.5], 1.0, 90)
    return env


def _closure(env):
    return [e for e in env.events if e["type"] == "close"][-1]


def test_grasp_correct_pose_holds_after_lift(env):
    _close_at(env, np.zeros(3))
    assert _closure(env)["cause"] == "ok" and env.grasp is not None
    assert env.ring_pose("black")[0][2] > 1.4  # carried up with the jaws


def test_grasp_closing_above_rim_grasps_nothing(env):
    _close_at(env, np.array([0, 0, 0.45]))
    assert _closure(env)["cause"] == "above_rim" and env.grasp is None
    assert env.ring_pose("black")[0][2] < 0.2


def _grasp_radial(env):
    """Unit radial direction (C0, in-plane) of the ring at _close_at's nominal grasp point."""
    from rcmact_cli.sim.expert import ExpertConfig, grasp_plan

    _close_at(env, np.zeros(3))
    bc = np.array([1.0, 1.5, 0.0])
    G = grasp_plan(env, np.random.default_rng(1), ExpertConfig(grasp_spread_deg=0))["grasp_point"]
    radial = (G - bc) * [1, 1, 0]
    return radial / np.linalg.norm(radial)


def test_grasp_straddling_wrong_place_misses(env):
    # Jaws centred 0.8 mm radially outside the rim: the wire is not between the pads.
    radial = _grasp_radial(env)
    _close_at(env, 0.8 * radial)
    assert _closure(env)["cause"] == "missed_wire" and env.grasp is None
    _close_at(env, 0.4 * radial)  # a pad lands on the wire
    assert _closure(env)["cause"] == "clipped_rim" and env.grasp is None


def test_grasp_closing_in_paused_steps_starts_from_the_open_jaws(env):
    # The wire 0.12 mm off the jaws' centre along the closing axis fits between the open pads
    # (0.31 mm). Closed in ten held steps, as the 15 Hz runtime closes a continuous gripper:
    # the pauses are not openings, so the closure still starts from the open jaws and the
    # ring is caught (restarting at every pause made a pad land on the wire).
    _close_at(env, 0.12 * _grasp_radial(env), grip_steps=10)
    ev = _closure(env)
    assert abs(ev["e_c"]) > 0.1 and ev["cause"] == "ok" and env.grasp is not None


def test_grasp_orientation_off_by_more_than_10_deg_drops_after_lift(env):
    _close_at(env, np.zeros(3), roll_extra_deg=14.0)
    ev = _closure(env)
    assert ev["grasped"] and ev["cause"] == "insecure" and ev["yaw_deg"] > 10
    assert any(e["type"] == "slip" for e in env.events) and env.grasp is None
    # It was lifted a little, then fell back to the floor.
    for _ in range(30):
        env.step(env.ctrl.cmd, render=False)
    assert env.ring_pose("black")[0][2] < 0.2


def test_grasp_orientation_within_10_deg_holds(env):
    _close_at(env, np.zeros(3), roll_extra_deg=6.0)
    assert _closure(env)["cause"] == "ok" and env.grasp is not None


def test_check_closure_pure_rules():
    from rcmact_cli.sim.scene import PhantomGeometry

    g = PhantomGeometry()
    ring = g.black
    I = np.eye(3)
    # Tip frame: closing axis x (radial at the +x rim point), shaft straight down.
    tipR = np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])
    P = np.array([ring.centre_radius, 0, ring.wire_diameter / 2])
    rules = GraspRules()
    assert check_closure(g, ring, np.array([0, 0, ring.wire_diameter / 2]), I, P, tipR, 0.46, rules).secure
    high = check_closure(g, ring, np.array([0, 0, 0.15]), I, P + [0, 0, 0.3], tipR, 0.46, rules)
    assert high.cause == "above_rim"
    hole = check_closure(g, ring, np.array([0, 0, 0.15]), I, np.array([0, 0, 0.15]), tipR, 0.46, rules)
    assert hole.cause == "missed_wire"
    # Closing 2.5 mm outside the rim with the shaft tilted 20 deg: the wire is off the pads along
    # the shaft, but the jaws were nowhere over it, so this is not a closure above the rim.
    a = np.radians(20.0)
    tilted = np.array([[np.cos(a), 0, np.sin(a)], [0, -1.0, 0], [np.sin(a), 0, -np.cos(a)]])
    beside = check_closure(g, ring, np.array([0, 0, 0.15]), I, P + [2.5, 0, 0.3], tilted, 0.46, rules)
    assert abs(beside.e_s) > g.pad_length / 2 and beside.cause == "off_ring"
    # ...while the same tilted shaft 0.3 mm over the wire still closes above the rim.
    over = check_closure(g, ring, np.array([0, 0, 0.15]), I, P + [0, 0, 0.3], tilted, 0.46, rules)
    assert over.cause == "above_rim"


# --- recorded files -------------------------------------------------------------------
def _demos(tmp: Path, workers: int = 1, seed: int = 3, n: int = 1):
    from rcmact_cli.stages.simulate import DemosConfig, run

    return run(DemosConfig(out=tmp, episodes=n, seed=seed, workers=workers, image_width=32,
                           image_height=24, camera_hz=10.0))


@pytest.fixture(scope="module")
def demo_files(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("demos")
    res = _demos(tmp / "a", workers=1, n=2)
    return tmp, res


def test_simulated_files_are_valid_raw(demo_files):
    from rcmact_cli.core.raw import validate_raw

    tmp, res = demo_files
    assert len(res.episodes) == 2 and res.phantom.exists()
    for row in res.episodes:
        with F.open_h5(row["path"], [F.RAW_FORMAT]) as f:
            info = validate_raw(f, row["path"])
            assert f[F.FID_P].shape == (3, 3) and f[F.PHANTOM_REF].shape == (3, 3)
            assert f[F.camera_key("left", F.FRAMES)].attrs[F.A_ENCODING] == "jpeg"
            assert f[F.FID_T][()].max() < f[f"{F.PROPRIO}/{F.T_NS}"][0]  # touches precede the task
            assert 0.02 < float(f.attrs[F.A_MOTION_SCALE]) < 0.05
            tr = f[F.TRUTH]
            T = len(f[f"{F.PROPRIO}/{F.T_NS}"])
            assert tr["rings/black/pos"].shape == (T, 3) and tr["contacts/floor_count"].shape == (T,)
            assert json.loads(tr.attrs["outcome"])["success"]
            assert F.read_provenance(f)["stage"] == "simulate demos"
        assert info is not None
    ph = F.read_phantom(res.phantom)
    assert sorted(ph["fiducials"]) == [1, 2, 3]


def test_camera_matrices_place_the_ring_where_it_is_rendered_and_reach_training(demo_files, tmp_path):
    """P (attr of each raw camera) projects the true black ring onto its dark blob in the rendered
    frame; sync and calibrate carry P in the pixels they write, and training reads the floor scale
    the rig has (0.126 mm per px at 96x72, from 128x96 frames of 0.0947)."""
    from rcmact_cli.core.images import frames_encoding, read_frame
    from rcmact_cli.policy.data import scan_episodes, scene_mm_per_px
    from rcmact_cli.stages import calibrate, ingest, sync

    tmp, res = demo_files
    for row in res.episodes:
        with F.open_h5(row["path"], [F.RAW_FORMAT]) as f:
            ring = f[f"{F.TRUTH}/rings/black/pos"][0]
            for cam in ("left", "right"):
                ds = f[F.camera_key(cam, F.FRAMES)]
                img = read_frame(ds, 0, frames_encoding(ds)).astype(float).mean(-1)
                h = ds.parent.attrs[F.A_P] @ np.r_[ring, 1.0]
                ys, xs = np.nonzero(img < 40)  # the black ring: nothing else in the scene is that dark
                assert len(xs) > 3
                # within a pixel (0.38 mm at 32x24; 0.2 px at 128x96, measured)
                assert np.hypot(xs.mean() + 0.5 - h[0] / h[2], ys.mean() + 0.5 - h[1] / h[2]) < 1.0
    ingest.run(ingest.IngestConfig(inputs=(res.out,), out=tmp_path / "ing", strict=True))
    sync.run(sync.SyncConfig(episodes=tmp_path / "ing", out=tmp_path / "syn", image_size=(64, 48),
                             resample=False))  # the 10-Hz test cameras
    calibrate.run(calibrate.CalibrateConfig(episodes=tmp_path / "syn", out=tmp_path / "cal"))
    infos = scan_episodes(F.list_h5(tmp_path / "cal"))  # unresampled, on one nominal clock
    with F.open_h5(infos[0].path) as f, F.open_h5(res.episodes[0]["path"]) as raw:
        P_raw = raw[f"{F.CAMERA}/left"].attrs[F.A_P]
        P_cal = f[F.image_key("left")].attrs[F.A_P]
        assert np.allclose(P_cal[:2], P_raw[:2] * 2) and np.allclose(P_cal[2], P_raw[2])  # 32x24 -> 64x48
        assert np.allclose(f[F.image_key("left")].attrs[F.A_K][:2], raw[f"{F.CAMERA}/left"].attrs[F.A_K][:2] * 2)
    assert scene_mm_per_px(infos, (96, 72)) == pytest.approx(0.1263, abs=2e-4)
    assert scene_mm_per_px(infos, (128, 96)) == pytest.approx(0.0947, abs=2e-4)


def test_ingest_strict_accepts_simulated_files(demo_files):
    from rcmact_cli.cli import app

    tmp, res = demo_files
    r = CliRunner().invoke(app, ["ingest", "--strict", str(res.out), "--out", str(tmp / "ing"), "--json"])
    assert r.exit_code == 0, r.output
    assert len(json.loads(r.stdout)["episodes"]) == 2


def test_same_seed_same_data_and_workers_do_not_matter(demo_files):
    tmp, res = demo_files
    res2 = _demos(tmp / "b", workers=2, n=2)
    for a, b in zip(res.episodes, res2.episodes):
        assert a["episode_id"] == b["episode_id"]
        assert _digest(Path(a["path"])) == _digest(Path(b["path"]))  # every dataset and attr
        with h5py.File(a["path"]) as fa, h5py.File(b["path"]) as fb:
            for k in (f"{F.PROPRIO}/{F.Q}", F.camera_key("left", F.T_NS), f"{F.TRUTH}/rings/black/pos"):
                assert np.array_equal(fa[k][()], fb[k][()])
            fr_a, fr_b = fa[F.camera_key("right", F.FRAMES)], fb[F.camera_key("right", F.FRAMES)]
            assert all(np.array_equal(x, y) for x, y in zip(fr_a[()], fr_b[()]))
    other = _demos(tmp / "c", seed=4, n=1)
    with h5py.File(res.episodes[0]["path"]) as fa, h5py.File(other.episodes[0]["path"]) as fc:
        assert not np.array_equal(fa[F.FID_P][()], fc[F.FID_P][()])


def test_cli_simulate_demos(tmp_path):
    from rcmact_cli.cli import app

    out = tmp_path / "raw"
    r = CliRunner().invoke(app, ["simulate", "demos", "--episodes", "1", "--seed", "1", "--out", str(out),
                                 "--image-size", "32x24", "--camera-hz", "10", "--json"])
    assert r.exit_code == 0, r.output
    d = json.loads(r.stdout)
    assert d["episodes"][0]["success"] and (out / "ep_000.h5").exists() and (out / "phantom.json").exists()
    with h5py.File(out / "ep_000.h5") as f:
        rec = F.read_provenance(f)["config"]
    assert rec["dart_noise_mm"] == 0.3  # the recipe's demonstrations are the default, on record
    bad = CliRunner().invoke(app, ["simulate", "demos", "--episodes", "0", "--out", str(out)])
    assert bad.exit_code == 2 and "--episodes" in bad.output
    bad = CliRunner().invoke(app, ["simulate", "demos", "--dart-noise", "2", "--out", str(tmp_path / "x")])
    assert bad.exit_code == 2 and "--dart-noise" in bad.output and not (tmp_path / "x").exists()


@pytest.mark.parametrize("spread", [0.0, 5.0, 20.0])
def test_grasp_point_spread_stays_within_its_bound(env, spread):
    from rcmact_cli.sim.expert import ExpertConfig, grasp_plan

    env.reset(np.random.default_rng(3))
    bc = env.ring_pose("black")[0]
    nominal = np.arctan2(bc[1] - env.port[1], bc[0] - env.port[0]) + np.pi / 2
    phis = np.array([grasp_plan(env, np.random.default_rng(i), ExpertConfig(grasp_spread_deg=spread))["phi"]
                     for i in range(40)])
    dev = np.degrees((phis - nominal + np.pi) % (2 * np.pi) - np.pi)
    assert np.abs(dev).max() <= spread + 1e-9
    if spread:
        assert np.abs(dev).max() > 0.7 * spread  # the spread is used, not just bounded


def test_env_renders_stereo_images_that_differ():
    env = EyeSimEnv(EnvConfig(**SMALL))
    obs = env.reset([0, 1])
    assert set(obs.images) == {"left", "right"}
    L, R = obs.images["left"], obs.images["right"]
    assert L.shape == (24, 32, 3) and L.dtype == np.uint8
    assert not np.array_equal(L, R)  # the baseline gives two views
    assert L.min() < 40  # the black ring is visible against the floor


@pytest.mark.parametrize("rig", ["ideal", "paper"])
def test_drift_moves_the_robot_rcm_off_the_port(rig):
    from rcmact_cli.sim.rig import rig_profile

    env = EyeSimEnv(EnvConfig(render=False, rig=rig_profile(rig)))
    env.reset([8, 8], drift=True)
    hold = env.qpos_robot()
    errs = [env.step(hold, render=False)[1].rcm_error_mm for _ in range(300)]
    assert errs[-1] > 1e-3
    if rig == "ideal":  # a random walk of the whole transform
        assert not np.allclose(env.R, env.R0)
    else:  # a creep: constant velocity, no rotation
        assert np.allclose(env.R, env.R0) and np.linalg.norm(env.drift_rate) > 0
        assert np.allclose(env.d - env.d0, env.drift_rate * env.t)
    env.reset([8, 8], drift=False)
    assert max(env.step(hold, render=False)[1].rcm_error_mm for _ in range(30)) < 1e-6


def test_outcome_is_recomputable_from_recorded_truth(demo_files):
    from rcmact_cli.sim.grasp import retina_from_truth, task_outcome
    from rcmact_cli.sim.recorder import read_truth
    from rcmact_cli.sim.scene import PhantomGeometry

    _, res = demo_files
    with h5py.File(res.episodes[0]["path"]) as f:
        tr = read_truth(f)
    lift = float((tr["rings/black/pos"][:, 2] - tr["rings/black/pos"][0, 2]).max())
    out = task_outcome(PhantomGeometry(), tr["events"], tr["rings/black/pos"][-1],
                       tr["rings/black/quat"][-1], tr["rings/orange/pos"][-1],
                       bool(tr["grasped"][-1]), lift, retina_from_truth(tr))
    assert out.success == tr["outcome"]["success"] and out.cause == tr["outcome"]["cause"]
    assert tr["grasped"].any() and tr["contacts/floor_count"].dtype == np.int32


def test_dart_offsets_are_smooth_noise_gated_off_around_the_grasp():
    from rcmact_cli.sim.expert import ExpertConfig, dart_offsets

    dt, n = 1 / 60, 6000
    traj = np.zeros((n, 5))
    traj[3000:4000, 4] = np.linspace(0, 1, 1000)  # closing starts at row 3000 ...
    traj[4000:5000, 4] = 1.0  # ... held closed, then open again
    cfg = ExpertConfig(dart_noise_mm=0.3, dart_tau_s=0.5)
    off = dart_offsets(traj, dt, cfg, np.random.default_rng(0))
    t = np.arange(n) * dt
    t_close = t[np.argmax(traj[:, 4] > 0)]  # the first row with the gripper closing
    assert np.all(off[(t >= t_close - 0.3) & (t < t[5000])] == 0)  # last 0.3 s before, and while closed
    assert np.all(off[(t > t_close - 1.0) & (t < t_close - 0.3)].std(0) < 0.3)  # fading
    free = off[:2500]
    assert 0.15 < free.std() < 0.45 and np.abs(np.diff(free, axis=0)).max() < 0.4  # ~0.3 mm, continuous
    assert np.abs(off[5000:]).max() > 0  # back on once the gripper is open again
    assert np.array_equal(off, dart_offsets(traj, dt, cfg, np.random.default_rng(0)))  # seeded


def test_dart_demo_succeeds_and_records_the_intended_target(env):
    from rcmact_cli.sim.expert import ExpertConfig
    from rcmact_cli.sim.recorder import Recorder

    recs = []
    for noise in (0.0, 0.3):
        rec = Recorder()
        res = run_expert_episode(env, [7, 0], ExpertConfig(dart_noise_mm=noise), recorder=rec, render=False)
        assert res["outcome"].success, res["outcome"]
        recs.append(rec)
    clean, dart = recs
    assert np.allclose(np.asarray(clean.command_q), np.asarray(dart.command_q))  # same intended plan
    gap = np.linalg.norm(np.asarray(dart.proprio_q)[:, :3] - np.asarray(clean.proprio_q)[:, :3], axis=1)
    assert gap.max() > 0.2  # ... executed off-plan
