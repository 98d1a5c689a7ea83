"""Rig profiles: the ideal rig is the original simulator bit for bit; each property of the paper
rig is measured from what the simulator records (docs/simulator.md, "Rig profiles")."""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import h5py  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from typer.testing import CliRunner  # noqa: E402

from rcmact_cli.core import formats as F  # noqa: E402
from rcmact_cli.core.errors import ConfigError  # noqa: E402
from rcmact_cli.sim.env import EnvConfig, EyeSimEnv  # noqa: E402
from rcmact_cli.sim.grasp import quat_to_mat  # noqa: E402
from rcmact_cli.sim.rig import IDEAL, PAPER, RigProfile, rig_profile  # noqa: E402
from rcmact_cli.sim.scene import PhantomGeometry  # noqa: E402
from rcmact_cli.stages import calibrate, ingest, sync  # noqa: E402
from rcmact_cli.stages.simulate import DemosConfig, run  # noqa: E402
from sim_helpers import digest  # noqa: E402

# `simulate demos --episodes 1 --seed 3 --image-size 32x24 --camera-hz 10` on the original
# simulator, which the ideal rig is (DART 0.3 mm). Its digest() was taken on the development
# machine before the rig profiles existed; physics differs by ~1e-14 mm across CPUs and the JPEG
# frames with the codec's build, so elsewhere the recorded numbers are compared instead, to 1e-4.
ORIGINAL_EPISODE_SHA256 = "b108d08bed312cbe86ee41f7d94af440167000dcaff1ba08b51d76dda211f018"
ORIGINAL_EPISODE = {"proprio_rows": 1105, "left_frames": 182,
                    "proprio_q_sum": [679.677345, -82.440012, 1595.475926, -1232.379429, 337.68441],
                    "tip_last": [-0.530249, 0.235752, 3.364077], "black_last": [-2.12542, -0.749839, 0.147144]}


def _episode_numbers(path: Path) -> dict:
    with h5py.File(path) as f:
        return {"proprio_rows": f["proprio/q"].shape[0], "left_frames": f["camera/left/t_ns"].shape[0],
                "proprio_q_sum": f["proprio/q"][()].sum(0), "tip_last": f["truth/tip"][-1],
                "black_last": f["truth/rings/black/pos"][-1]}


def _is_original(path: Path) -> bool:
    if digest(path) == ORIGINAL_EPISODE_SHA256:
        return True
    got = _episode_numbers(path)
    return all(np.allclose(got[k], v, atol=1e-4, rtol=0) for k, v in ORIGINAL_EPISODE.items())


def _demos(out: Path, rig: str, n: int = 1, seed: int = 3) -> object:
    return run(DemosConfig(out=out, episodes=n, seed=seed, image_width=32, image_height=24,
                           camera_hz=10.0, rig=rig))


def test_ideal_rig_reproduces_the_original_simulator_bit_for_bit(tmp_path):
    res = _demos(tmp_path / "ideal", "ideal")
    assert _is_original(Path(res.episodes[0]["path"]))
    with h5py.File(res.episodes[0]["path"]) as f:
        assert F.read_provenance(f)["config"]["rig"] == "ideal" and F.FID_CHECK_IDS not in f
    paper = _demos(tmp_path / "paper", "paper")
    assert not _is_original(Path(paper.episodes[0]["path"]))


def test_profiles_are_checked_and_named():
    assert rig_profile("paper") is PAPER and rig_profile("ideal") is IDEAL
    assert PAPER == RigProfile()  # the defaults are the paper's
    with pytest.raises(ConfigError, match="--rig"):
        rig_profile("lab")
    with pytest.raises(ConfigError, match="--camera-drop-burst"):
        dataclasses.replace(PAPER, camera_drop_burst=0.5)
    with pytest.raises(ConfigError, match="--touch-lateral-mm"):
        dataclasses.replace(PAPER, touch_lateral_mm=-1.0)
    r = CliRunner().invoke(__import__("rcmact_cli.cli", fromlist=["app"]).app,
                           ["simulate", "demos", "--rig", "lab", "--out", "x"])
    assert r.exit_code == 2 and "--rig" in r.output
    # what deployment knows of the retina: the phantom model's, not an episode's draw
    assert not IDEAL.phantom_retina().curved and PAPER.phantom_retina().height(0.0, 0.0) == 0.0
    assert PAPER.phantom_retina().height(3.0, 0.0) == pytest.approx(11.5 - np.sqrt(11.5 ** 2 - 9.0))


def test_a_rig_file_sets_properties_over_its_base_and_bad_files_are_one_line_errors(tmp_path):
    from rcmact_cli.core.errors import InputError

    own = tmp_path / "exact.toml"
    own.write_text('base = "paper"\ntouch_lateral_mm = 0\ntouch_compliance_mm = 0.0\n')
    r = rig_profile(str(own))
    assert r == dataclasses.replace(PAPER, name="exact", touch_lateral_mm=0.0, touch_compliance_mm=0.0)
    assert isinstance(r.touch_lateral_mm, float)
    named = tmp_path / "lab.toml"
    named.write_text('base = "ideal"\nname = "our-lab"\ncamera_latency_ms = 35\n')
    assert rig_profile(str(named)) == dataclasses.replace(IDEAL, name="our-lab", camera_latency_ms=35.0)
    # the grid's own rig file: same scene draws as the paper rig, touches on the dimples' centres
    grid = rig_profile(str(Path(__file__).parents[1] / "workflow/config/rig/exact-touches.toml"))
    env_p, env_x = (EyeSimEnv(EnvConfig(render=False, rig=r)) for r in (PAPER, grid))
    p = env_p.g.fiducials()[1]
    e_p, e_x = (env.touch_error(1, p.copy(), np.random.default_rng(5)) for env in (env_p, env_x))
    assert np.allclose(e_x, env_x.fiducial_errors[1]) and np.linalg.norm(e_p - e_x) > 0.05
    for text, match in [('touch_lateral_mm = "wide"\n', "touch_lateral_mm: expected a number"),
                        ("retina_radius = 3.0\n", "retina_radius: unknown key"),
                        ('base = "lab"\n', "base: unknown base profile"),
                        ("touch_lateral_mm = -1.0\n", "touch_lateral_mm"),
                        ("touch_lateral_mm = \n", "not valid TOML"),
                        ('name = "ideal"\n', "name: a rig file's name must differ")]:
        bad = tmp_path / "bad.toml"
        bad.write_text(text)
        with pytest.raises(InputError, match=match):
            rig_profile(str(bad))
    with pytest.raises(InputError, match="config file not found"):
        rig_profile(str(tmp_path / "missing.toml"))
    bad.write_text("drift_model = \"jump\"\n")
    r = CliRunner().invoke(__import__("rcmact_cli.cli", fromlist=["app"]).app,
                           ["simulate", "demos", "--rig", str(bad), "--out", str(tmp_path / "x")])
    assert r.exit_code == 2 and "drift_model" in r.output and "Traceback" not in r.output


def test_rcm_rotation_override_sets_the_tilt_and_scales_the_turn():
    from rcmact_cli.stages.simulate import DemosConfig

    r = DemosConfig(out="x", rcm_rotation_deg=6.0).rig_profile
    assert (r.rcm_rotation_deg, r.rcm_yaw_deg) == (6.0, 6.0 * PAPER.rcm_yaw_deg / PAPER.rcm_rotation_deg)
    r = DemosConfig(out="x", rcm_rotation_deg=0.0).rig_profile
    assert (r.rcm_rotation_deg, r.rcm_yaw_deg) == (0.0, 0.0)  # no rotation at all
    env = EyeSimEnv(EnvConfig(render=False, rig=r))
    R, _ = env.sample_offset(np.random.default_rng(0))
    assert np.allclose(R, np.eye(3))
    r = DemosConfig(out="x", rig="ideal", rcm_rotation_deg=2.0).rig_profile
    assert (r.rcm_rotation_deg, r.rcm_yaw_deg, r.rcm_rotation_gaussian) == (2.0, 0.0, False)
    assert DemosConfig(out="x").rig_profile == PAPER


def _touch_model(env: EyeSimEnv, rng: np.random.Generator) -> tuple[dict, dict]:
    """An episode's calibration and check touches as env.touch_fiducials measures them, without
    the motion (the tip reaches each dimple: test_sim): robot-frame design point + R touch_error
    + the kinematic reading's noise."""
    R, d = env.sample_offset(rng)
    ref = env.g.fiducials()

    def touch(k):
        p = ref[k]
        return R @ (p + env.touch_error(k, p, rng)) + d + rng.normal(size=3) * env.rig.fiducial_noise_mm

    meas = {k: touch(k) for k in ref}
    return meas, {3: touch(3)}


def test_holdout_residual_per_fiducial_count_matches_table_ii():
    """The hold-out residual as a fraction of the marker baseline over 1000 episodes, against
    Table II (px / 398 px): every row within 20 %. The rows for 1 and 3 fiducials set the rotation
    and the touch error; the row for 2 follows from the dimple layout and the tilt/turn split."""
    env = EyeSimEnv(EnvConfig(render=False))
    ref = env.g.fiducials()
    rng = np.random.default_rng(11)
    eps = [{"episode_id": str(i), "rows": 600, "holdout": calibrate.holdout_residual(ref, *_touch_model(env, rng))}
           for i in range(1000)]
    rows = calibrate.holdout_summary(eps)
    for n in ("1", "2", "3"):
        assert rows[n]["median"] == pytest.approx(rows[n]["paper_median"], rel=0.2), rows[n]
        assert rows[n]["p95"] == pytest.approx(rows[n]["paper_p95"], rel=0.2), rows[n]
    assert rows["1"]["median"] > rows["2"]["median"] > rows["3"]["median"]  # each marker helps
    # the environment's own touches (with the motion) on 10 episodes: the same model
    env_eps = []
    for i in range(10):
        r = np.random.default_rng([11, i])
        env.reset(r)
        touched = env.touch_fiducials(r)
        env_eps.append({"episode_id": str(i), "rows": 1, "holdout": calibrate.holdout_residual(
            ref, {k: p for k, (p, _) in touched.items()}, {k: p for k, (p, _) in env.fiducial_checks.items()})})
    env_rows = calibrate.holdout_summary(env_eps)
    assert env_rows["3"]["median"] == pytest.approx(rows["3"]["median"], rel=0.5)
    # the ideal rig: under 2 % of the baseline with one fiducial, no held-out touch for three
    env = EyeSimEnv(EnvConfig(render=False, rig=IDEAL))
    rng = np.random.default_rng([11, 0])
    env.reset(rng)
    touched = env.touch_fiducials(rng)
    h = calibrate.holdout_residual(ref, {k: p for k, (p, _) in touched.items()}, {})
    assert h["held_out_touch"] == "calibration" and set(h["fraction"]) == {"1", "2"}
    assert h["fraction"]["1"] < 0.02


def test_drift_is_on_in_deployment_and_3_in_20_trials_pass_0_2_mm():
    from rcmact_cli.stages.rollout import RolloutConfig

    assert RolloutConfig(run=Path("r")).drift_on is True  # the paper rig's default
    assert RolloutConfig(run=Path("r"), rig="ideal").drift_on is False
    env = EyeSimEnv(EnvConfig(render=False))
    over = []
    for i in range(100):  # the creep is linear (test_sim): its size over 20 s is |rate| 20 s
        env.reset(np.random.default_rng([1000, i]), drift=True)
        over.append(np.linalg.norm(env.drift_rate) * PAPER.drift_creep_ref_s > 0.2)
    assert 0.08 <= np.mean(over) <= 0.25  # paper: 3 of 20
    env.reset(np.random.default_rng([1000, 0]), drift=False)
    assert not env.drift_rate.any()


@pytest.fixture(scope="module")
def paper_chain(tmp_path_factory):
    """Two paper-rig demos, ingested, synced at 10 Hz and calibrated."""
    tmp = tmp_path_factory.mktemp("paper")
    res = _demos(tmp / "raw", "paper", n=2)
    ingest.run(ingest.IngestConfig(inputs=(res.out,), out=tmp / "ing", strict=True))
    syn = sync.run(sync.SyncConfig(episodes=tmp / "ing", out=tmp / "syn", rate=10.0))
    cal = calibrate.run(calibrate.CalibrateConfig(episodes=tmp / "syn", out=tmp / "cal"))
    return tmp, res, syn, cal


def test_sync_measures_the_cameras_latency_offset_drops_and_jitter(paper_chain):
    tmp, res, syn, _ = paper_chain
    runs = []
    for row, rep in zip(res.episodes, syn.episodes):
        with h5py.File(row["path"]) as f:
            timing = json.loads(f[F.TRUTH].attrs["timing"])
        lat = timing["latency_ms"]
        so = rep["stream_offsets"]
        # one trigger: the stamp offset between the cameras is their latency difference
        assert so["left_minus_right_ms"] == pytest.approx(lat["left"] - lat["right"], abs=1.0)
        assert so["streams"]["proprio"]["jitter_ms"] == pytest.approx(PAPER.proprio_jitter_ms, rel=0.2)
        assert so["streams"]["proprio"]["rate_hz"] == pytest.approx(60.0, rel=1e-3)
        for cam in F.CAMERAS:
            st = so["streams"][cam]
            assert st["rate_hz"] == pytest.approx(10.0, rel=1e-3)
            assert st["jitter_ms"] == pytest.approx(PAPER.camera_jitter_ms, rel=0.35)
            runs.append(st["longest_drop_run"])
            frames = row["frames"][cam]
            assert 0 < st["dropped"] < 0.1 * (frames + st["dropped"])
    assert max(runs) >= 2  # drops come in runs
    report = json.loads((tmp / "syn" / F.SYNC_REPORT).read_text())
    assert "stream_offsets" in report["episodes"][0]


def test_calibrate_reports_the_holdout_residual_from_the_check_touch(paper_chain):
    tmp, res, _, cal = paper_chain
    with h5py.File(res.episodes[0]["path"]) as f:
        assert list(f[F.FID_CHECK_IDS][()]) == [3]
        check = f[F.FID_CHECK_P][0]
        meas = {int(i): p for i, p in zip(f[F.FID_IDS][()], f[F.FID_P][()])}
        ref = {i: p for i, p in enumerate(f[F.PHANTOM_REF][()], start=1)}
    e = cal.episodes[0]
    h = e["holdout"]
    assert h["held_out_touch"] == "check" and set(h["fraction"]) == {"1", "2", "3"}
    R, d = calibrate.G.fit_rigid(np.stack([ref[i] for i in (1, 2, 3)]), np.stack([meas[i] for i in (1, 2, 3)]))
    assert h["residual_mm"]["3"] == pytest.approx(np.linalg.norm(R @ ref[3] + d - check), abs=1e-9)
    assert cal.holdout["3"]["frames"] == sum(x["rows"] for x in cal.episodes)
    assert cal.holdout["3"]["paper_p95"] == pytest.approx(0.207)
    summary = json.loads((tmp / "cal" / F.CALIBRATION_SUMMARY).read_text())
    assert summary["holdout"]["1"]["episodes"] == 2
    with h5py.File(tmp / "cal" / Path(e["file"]).name) as f:
        assert json.loads(f[F.S_CALIB].attrs["holdout"])["fiducial"] == 3


def test_rings_rest_on_a_curved_retina_whose_height_varies_between_episodes():
    env = EyeSimEnv(EnvConfig(render=False))
    heights, tilts, seats = [], [], []
    for i in range(20):
        env.reset(np.random.default_rng([5, i]))
        assert env.retina.curved and env.warnings() == {}
        for name, spec in (("black", env.g.black), ("orange", env.g.orange)):
            pos, quat = env.ring_pose(name)
            n = quat_to_mat(quat)[:, 2]
            tilts.append(np.degrees(np.arccos(n @ env.retina.normal(*pos[:2]))))
            seats.append(float(env.surface_clearance(pos)) - spec.wire_diameter / 2 - env.ring_sag(spec))
            heights.append(pos[2])
    assert max(tilts) < 2.0  # lying on the bowl, tilted with it
    assert np.abs(seats).max() < 0.02  # resting on it (soft contact: a few um in)
    assert np.ptp(heights) > 0.5 and np.std(heights) > 0.15  # the grasp height is not one number
    slope = max(np.degrees(np.arccos(env.retina.normal(x, y)[2])) for x in (-3, 3) for y in (-2, 2))
    assert slope > 10.0  # the rings lie tilted where the bowl slopes


def test_expert_succeeds_on_the_curved_retina_and_the_file_records_it(paper_chain):
    from rcmact_cli.sim.grasp import retina_from_truth, task_outcome
    from rcmact_cli.sim.recorder import read_truth

    _, res, _, _ = paper_chain
    for row in res.episodes:
        assert row["success"], row
        with h5py.File(row["path"]) as f:
            tr = read_truth(f)
        ret = retina_from_truth(tr)
        assert ret.curved and ret.radius == PAPER.retina_radius_mm
        out = task_outcome(PhantomGeometry(), tr["events"], tr["rings/black/pos"][-1], tr["rings/black/quat"][-1],
                           tr["rings/orange/pos"][-1], bool(tr["grasped"][-1]), 1.0, ret)
        assert out.success  # recomputable from the file, on its own retina


def test_frames_look_like_a_microscope_and_vary_with_the_lamp(paper_chain):
    """Measured on rendered frames: vessels (dark red pixels) on the retina, light falling off
    toward the edges, brightness following each episode's lamp; the ideal rig has none of it."""
    from rcmact_cli.core.images import frames_encoding, read_frame

    _, res, _, _ = paper_chain
    for row in res.episodes:
        with h5py.File(row["path"]) as f:
            ds = f[F.camera_key("left", F.FRAMES)]
            img = read_frame(ds, 0, frames_encoding(ds)).astype(float)
            assert json.loads(f[F.TRUTH].attrs["lighting"])["brightness"] > 0
        red = img[..., 0] / np.maximum(img[..., 1], 1.0)
        assert (red > 2.6).mean() > 0.01  # vessels
    looks = {}
    for rig in ("paper", "ideal"):
        env = EyeSimEnv(EnvConfig(image_width=64, image_height=48, rig=rig_profile(rig)))
        means, lamps, falloff = [], [], []
        for i in range(6):
            obs = env.reset([4, i])
            g = obs.images["left"].astype(float).mean(-1)  # (H, W)
            means.append(g.mean())
            lamps.append(env.lighting["brightness"])
            falloff.append(g[18:30, 26:38].mean() / np.mean([g[:6, :6].mean(), g[:6, -6:].mean(),
                                                             g[-6:, :6].mean(), g[-6:, -6:].mean()]))
        looks[rig] = (np.std(means) / np.mean(means), np.corrcoef(means, lamps)[0, 1] if np.std(lamps) else 0.0,
                      float(np.median(falloff)))
    spread, corr, fall = looks["paper"]
    assert spread > 0.03 and corr > 0.8 and fall > 1.15
    assert looks["ideal"][0] < 0.03 and looks["ideal"][2] < 1.1


def test_a_drifting_trial_records_its_drift_in_the_truth(tmp_path):
    """What a rollout records (env -> Recorder, as rollout.run_trial): the trial's drift."""
    from rcmact_cli.sim.recorder import Recorder, read_truth

    env = EyeSimEnv(EnvConfig(image_width=32, image_height=24))
    rng = np.random.default_rng([1000, 3])
    env.reset(rng, drift=True)
    fids = env.touch_fiducials(rng)
    rec = Recorder()
    rec.start(env, fids)
    hold = env.qpos_robot()
    for _ in range(600):  # 10 s
        obs, info = env.step(hold)
        rec.add(obs, info, hold)
    prov = F.Provenance(format=F.RAW_FORMAT, stage="test", config={}, inputs=[])
    path = rec.write(tmp_path / "trial_000.h5", "trial_000", prov, env.outcome().to_dict())
    with h5py.File(path) as f:
        tr = read_truth(f)
    assert tr["drift"] and np.allclose(tr["drift_rate_mm_s"], env.drift_rate)
    moved = np.linalg.norm(tr["d"] - tr["d"][0], axis=1).max()
    assert tr["drift_mm"] == pytest.approx(moved) and moved == pytest.approx(
        np.linalg.norm(env.drift_rate) * 599 / 60, rel=1e-6)
    assert json.loads(json.dumps(tr["rig"]))["name"] == "paper" and "latency_ms" in tr["timing"]


def test_a_trial_stopped_at_its_first_step_is_recorded(tmp_path):
    """A rollout the safety filter stops at once records one step and at most one frame a camera
    (a one-element list of JPEG buffers must stay a list of buffers, not become a 2-D array)."""
    from rcmact_cli.sim.recorder import Recorder

    env = EyeSimEnv(EnvConfig(image_width=32, image_height=24))
    rng = np.random.default_rng([1000, 9])
    env.reset(rng)
    rec = Recorder()
    rec.start(env, env.touch_fiducials(rng))
    for _ in range(3):
        obs, info = env.step(env.qpos_robot())
        if any(obs.new_frames.values()):
            rec.add(obs, info, env.qpos_robot())
            break
    prov = F.Provenance(format=F.RAW_FORMAT, stage="test", config={}, inputs=[])
    path = rec.write(tmp_path / "trial_000.h5", "trial_000", prov, env.outcome().to_dict())
    with h5py.File(path) as f:
        n = {c: len(f[F.camera_key(c, F.FRAMES)]) for c in env.g.cameras}
        assert f[f"{F.PROPRIO}/{F.Q}"].shape == (1, F.Q_DIM)
        assert 1 in n.values() and set(n.values()) <= {0, 1}
        for c in env.g.cameras:
            if n[c]:
                assert f[F.camera_key(c, F.FRAMES)][0][:2].tolist() == [0xFF, 0xD8]  # a JPEG buffer
    # ... and failure-classify reads it as a trial that never closed, in 0 s
    from rcmact_cli.stages import failure_classify as FC

    got = FC.classify_trial(FC.FailureConfig(rollouts=tmp_path), env.g, FC.read_trial(path))
    assert got["label"] == "other" and got["evidence"]["duration_s"] == 0.0
