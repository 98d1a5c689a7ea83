"""Evaluate and rollout: hand-checked metrics, and the real chain sim -> train -> rollouts."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
from typer.testing import CliRunner

from conftest import reseal
from rcmact_cli.cli import app
from rcmact_cli.core import formats as F
from rcmact_cli.stages import calibrate, evaluate, ingest, rollout, simulate, sync, train
from rcmact_cli.policy.data import grasp_frame
from rcmact_cli.policy.runtime import RUNTIMES
from rcmact_cli.stages.evaluate import episode_metrics, reached_orange
from tests.policy_helpers import TINY

runner = CliRunner()


def test_grasp_frame_is_first_closing_frame():
    assert grasp_frame(np.array([0, 0.2, 0.6, 1, 0.2, 1])) == 2
    assert grasp_frame(np.zeros(5)) is None


def test_episode_metrics_by_hand():
    expert = np.zeros((6, 5))
    expert[3:, 4] = 1.0  # expert closes at frame 3, at the origin
    pred = np.zeros((6, 5))
    pred[:, 0] = 0.3
    pred[:, 2] = -0.4
    pred[5:, 4] = 1.0  # policy closes at frame 5 at (0.3, 0, -0.4)
    std = np.array([0.5, 1, 1, 1, 1])
    m = episode_metrics(pred, expert, std)
    # per frame: (0.3/0.5)^2 + 0.4^2 = 0.52; plus gripper (1)^2 on frames 3, 4
    assert m["mse"] == pytest.approx((6 * 0.52 + 2 * 1.0) / 6)
    assert m["grasp_deviation_mm"] == pytest.approx(0.5)
    assert m["grasp_deviation_xy_mm"] == pytest.approx(0.3)
    assert m["grasp_deviation_z_mm"] == pytest.approx(0.4)
    assert m["grasping_latency_frames"] == 2
    never = episode_metrics(np.zeros((6, 5)), expert, std)
    assert never["grasp_deviation_mm"] is None and never["policy_grasp_frame"] is None


def test_reach_needs_tip_inside_hole_and_low():
    orange = np.zeros((3, 3))
    tip = np.array([[0.5, 0, 3.0], [0.5, 0, 1.0], [3.0, 0, 0.5]])
    truth = {"tip": tip, "rings/orange/pos": orange}
    assert reached_orange(truth, 2.0)
    truth = {"tip": tip[[0, 2]], "rings/orange/pos": orange[:2]}
    assert not reached_orange(truth, 2.0)


@pytest.fixture(scope="module")
def chain(tmp_path_factory):
    """Two short simulated demos -> data stages -> a tiny trained policy."""
    tmp = tmp_path_factory.mktemp("chain")
    simulate.run(simulate.DemosConfig(out=tmp / "raw", episodes=3, seed=7, image_width=32,
                                      image_height=24, camera_hz=10.0))
    ingest.run(ingest.IngestConfig(inputs=(tmp / "raw",), out=tmp / "ing", strict=True))
    sync.run(sync.SyncConfig(episodes=tmp / "ing", out=tmp / "syn", rate=10.0))
    calibrate.run(calibrate.CalibrateConfig(episodes=tmp / "syn", out=tmp / "cal"))
    policy = dataclasses.replace(TINY, chunk=6)
    train.run(train.TrainConfig(episodes=tmp / "cal", out=tmp / "run", policy=policy, steps=6,
                                eval_every=3, val_samples=16))
    return tmp


def test_rollouts_record_every_trial_and_score(chain):
    out = chain / "roll"
    # the ideal rig: its 10 um touches let the calibration check below be tight
    res = rollout.run(rollout.RolloutConfig(run=chain / "run", out=out, trials=2, time_limit_s=1.5,
                                            image_size=(32, 24), rig="ideal"))
    assert len(res.trials) == 2 and not any(t["crashed"] for t in res.trials)
    index = json.loads((out / "rollouts.json").read_text())
    assert index["phantom_id"] and index["method"] == "RCM-ACT"
    for t in index["trials"]:
        assert (out / t["file"]).is_file()
        # the trial's calibration recovered its own offset from the noisy touches
        assert t["calibration"]["fre_rms_mm"] < 0.05
    # rollouts are raw episodes: ingest --strict accepts them
    ingest.run(ingest.IngestConfig(inputs=(out,), out=chain / "roll_ing", strict=True))
    ev = evaluate.run(evaluate.EvaluateConfig(run=chain / "run", rollouts=out))
    d = ev.deployment
    assert d["n_trials"] == 2 and d["totals"]["n"] == 2
    assert d["totals"]["success"] == sum(t["success"] for t in d["trials"])
    assert ev.written == [chain / "run" / "eval" / "deploy-roll.json"]
    assert d["runtime"] == {"runtime": "rcmact", "gripper": "binary", "weighting": "act", "m": 0.8,
                            "n_chunks": 15, "latent": "zero"}
    # a second runtime on the same run is a second file beside the first, or where --out says
    other = evaluate.run(evaluate.EvaluateConfig(run=chain / "run", rollouts=out, out=chain / "elsewhere.json"))
    assert other.written == [chain / "elsewhere.json"] and (chain / "run" / "eval" / "deploy-roll.json").is_file()


def test_crashed_trial_is_a_recorded_failure(chain, monkeypatch):
    def boom(*a, **k):
        raise RuntimeError("renderer lost")

    monkeypatch.setattr("rcmact_cli.sim.env.EyeSimEnv.touch_fiducials", boom)
    res = rollout.run(rollout.RolloutConfig(run=chain / "run", out=chain / "crash", trials=1,
                                            time_limit_s=1.0, image_size=(32, 24)))
    t = res.trials[0]
    assert t["crashed"] and "renderer lost" in t["reason"] and t["file"] is None
    ev = evaluate.run(evaluate.EvaluateConfig(run=chain / "run", rollouts=chain / "crash"))
    assert ev.deployment["trials"][0]["cause"] == "crashed"
    assert ev.deployment["totals"]["success"] == 0


def test_offline_evaluation_in_sample_is_flagged(chain):
    ev = evaluate.run(evaluate.EvaluateConfig(run=chain / "run", episodes=chain / "cal",
                                              all_episodes=True))
    off = ev.offline
    assert off["in_sample"] is True
    assert len(off["episodes"]) == 3
    for e in off["episodes"]:
        assert e["mse"] >= 0 and e["expert_grasp_frame"] is not None
    saved = json.loads((chain / "run" / "eval" / "offline.json").read_text())
    assert saved["aggregate"]["mse"]["n"] == 3
    # the generalisation probe: per episode, and over the training episodes found
    assert all(e["first_frame_endpoint_mm"] >= 0 for e in off["episodes"])
    n_train = len(json.loads((chain / "run" / "config.json").read_text())["split"]["train"])
    assert saved["first_frame_endpoint_mm_training_episodes"]["n"] == n_train


def test_offline_needs_held_out_episodes(chain, tmp_path):
    r = runner.invoke(app, ["evaluate", str(chain / "run"), "--episodes", str(chain / "cal")])
    cfg = json.loads((chain / "run" / "config.json").read_text())
    if cfg["split"]["val"]:
        assert r.exit_code == 0, r.output
    else:
        assert r.exit_code == 2 and "--all-episodes" in r.output


def test_evaluate_bad_inputs(chain, tmp_path):
    r = runner.invoke(app, ["evaluate", str(tmp_path), "--episodes", str(chain / "cal")])
    assert r.exit_code == 2 and "config.json" in r.output
    r = runner.invoke(app, ["evaluate", str(chain / "run")])
    assert r.exit_code == 2 and "--episodes" in r.output
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "config.json").write_text("{}")
    r = runner.invoke(app, ["evaluate", str(tmp_path / "run"), "--episodes", str(chain / "cal")])
    assert r.exit_code == 2 and "training has not finished (no manifest.json)" in r.output


def test_rollouts_from_another_phantom_refused(chain, tmp_path):
    out = tmp_path / "r"
    rollout.run(rollout.RolloutConfig(run=chain / "run", out=out, trials=1, time_limit_s=0.5, image_size=(32, 24)))
    index = json.loads((out / "rollouts.json").read_text())
    (out / "rollouts.json").write_text(json.dumps({**index, "phantom_id": "deadbeef"}))
    reseal(out)
    r = runner.invoke(app, ["evaluate", str(chain / "run"), "--rollouts", str(out)])
    assert r.exit_code == 2 and "phantom deadbeef" in r.output.replace("\n", " "), r.output


def test_cli_rollout_json(chain):
    small = chain / "small.toml"
    small.write_text("image_size = [32, 24]\n[runtime]\nname = \"paper\"\nm = 0.6\n")
    r = runner.invoke(app, ["simulate", "rollout", str(chain / "run"), "--trials", "1",
                            "--time-limit", "1", "--config", str(small), "--out",
                            str(chain / "cli_roll"), "--json"])
    assert r.exit_code == 0, r.output
    res = json.loads(r.stdout)
    assert res["trials"][0]["trial"] == 0
    index = json.loads((chain / "cli_roll" / "rollouts.json").read_text())
    assert index["runtime"] == "paper (m 0.6)" and index["config"]["runtime"]["n_chunks"] == 3
    assert index["config"]["image_size"] == [32, 24]
    r = runner.invoke(app, ["simulate", "rollout", str(chain / "run"), "--trials", "1", "--time-limit", "1",
                            "--config", str(small), "--runtime", "rcmact", "--out", str(chain / "cli_roll2")])
    assert r.exit_code == 0, r.output  # --runtime picks the preset, the file's m applies over it
    index = json.loads((chain / "cli_roll2" / "rollouts.json").read_text())
    assert index["runtime"] == "rcmact (m 0.6)" and index["config"]["runtime"]["gripper"] == "binary"
    for text, where in (("[runtime]\nm = 2.0\n", "runtime.m"), ("trails = 3\n", "trails"),
                        ("[runtime]\nname = \"fast\"\n", "--runtime")):
        small.write_text(text)
        r = runner.invoke(app, ["simulate", "rollout", str(chain / "run"), "--config", str(small),
                                "--out", str(chain / "bad_roll")])
        assert r.exit_code == 2 and where in r.output, r.output
    assert not (chain / "bad_roll").exists()


def test_checkpoint_option_picks_best_or_last(chain, tmp_path):
    small = tmp_path / "small.toml"
    small.write_text("image_size = [32, 24]\n")
    r = runner.invoke(app, ["simulate", "rollout", str(chain / "run"), "--trials", "1", "--time-limit", "1",
                            "--config", str(small), "--out", str(tmp_path / "last"), "--checkpoint", "last", "--json"])
    assert r.exit_code == 0, r.output
    index = json.loads((tmp_path / "last" / "rollouts.json").read_text())
    assert index["checkpoint"]["path"].endswith("last.pt")
    run = tmp_path / "run"
    shutil.copytree(chain / "run", run)
    r = runner.invoke(app, ["evaluate", str(run), "--episodes", str(chain / "cal"), "--all-episodes",
                            "--checkpoint", "last", "--json"])
    assert r.exit_code == 0, r.output
    assert json.loads((run / "eval" / "offline.json").read_text())["checkpoint"]["path"].endswith("last.pt")
    for cmd in (["simulate", "rollout", str(chain / "run"), "--out", str(tmp_path / "bad")],
                ["evaluate", str(run), "--episodes", str(chain / "cal")]):
        r = runner.invoke(app, cmd + ["--checkpoint", "final"])
        assert r.exit_code == 2 and "checkpoint" in r.output, r.output
    assert not (tmp_path / "bad").exists()


def test_offline_replay_samples_the_latent_as_a_config_file_says(chain, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(chain / "run", run)
    conf = tmp_path / "encoder.toml"

    def replay(text):
        conf.write_text(text)
        r = runner.invoke(app, ["evaluate", str(run), "--episodes", str(chain / "cal"), "--all-episodes",
                                "--config", str(conf), "--json"])
        assert r.exit_code == 0, r.output
        return json.loads((run / "eval" / "offline.json").read_text())

    zero = replay("")
    sample = replay('latent = "sample"\n')
    assert (zero["latent"], sample["latent"]) == ("zero", "sample") and sample["config"]["seed"] == 0
    assert sample["buffer"] == zero["buffer"] == {"weighting": "exp", "m": 0.8, "n_chunks": 3}
    mse = lambda off: [e["mse"] for e in off["episodes"]]  # noqa: E731
    assert mse(replay('latent = "sample"\n')) == mse(sample)  # seeded: the same numbers again
    assert mse(sample) != mse(zero)
    assert mse(replay('latent = "sample"\nseed = 5\n')) != mse(sample)
    assert replay('latent = "sample"\nm = 0.6\n')["buffer"]["m"] == 0.6
    for text, where in (('latent = "mean"\n', "encoder.toml: latent"), ("run = \"x\"\n", "encoder.toml: run")):
        conf.write_text(text)
        r = runner.invoke(app, ["evaluate", str(run), "--episodes", str(chain / "cal"), "--config", str(conf)])
        assert r.exit_code == 2 and where in r.output, r.output


def test_binary_gripper_state_has_hysteresis_and_an_armed_release():
    from rcmact_cli.core.errors import ConfigError
    from rcmact_cli.policy.runtime import RuntimeConfig, gripper_state

    def run(seq, **kw):
        state, out = "open", []
        for c in seq:
            state = gripper_state(c, state, **kw)
            out.append(state in ("closed", "armed"))
        return out

    seq = [0.1, 0.45, 0.55, 0.4, 0.35, 0.25, 0.6]
    assert run(seq) == [False, False, True, True, True, False, True]  # close > 0.5, open < 0.3
    assert run(seq, close_above=0.3, open_below=0.2) == [False, True, True, True, True, True, True]
    # an early closing decision (0.15) with the release waiting for a clear opening (< 0.5):
    seq = [0.1, 0.2, 0.3, 0.45, 0.9, 1.0, 0.6, 0.4, 0.2, 0.1, 0.3]
    assert run(seq, close_above=0.15, open_below=0.5) == [False, True, True, True, True, True, True, False,
                                                          False, False, True]  # the ramp down cannot re-close
    with pytest.raises(ConfigError):
        RuntimeConfig(gripper_close_above=1.2)


def test_no_resample_chain_trains_evaluates_and_deploys(tmp_path):
    """`sync --no-resample` -> calibrate -> train -> evaluate -> rollout, as a user runs it:
    the index-paired rows are on the nominal 60 Hz grid, the same in every episode."""
    def rcmact(*args):
        r = runner.invoke(app, [*map(str, args)])
        assert r.exit_code == 0, r.output
        return r

    rcmact("simulate", "demos", "-n", 2, "--seed", 7, "--image-size", "32x24", "--camera-hz", 10,
           "--out", tmp_path / "raw")
    rcmact("ingest", tmp_path / "raw", "--out", tmp_path / "ing", "--strict")
    rcmact("sync", tmp_path / "ing", "--out", tmp_path / "syn", "--no-resample")
    rcmact("calibrate", tmp_path / "syn", "--out", tmp_path / "cal")
    measured = []
    for p in F.list_h5(tmp_path / "cal"):
        with F.open_h5(p) as f:
            assert f.attrs[F.A_RATE_HZ] == 60.0 and not f.attrs[F.A_RESAMPLED]
            measured.append(float(f.attrs[F.A_MEASURED_RATE_HZ]))
    assert len(set(measured)) == 2  # each episode its own effective rate, one nominal grid
    (tmp_path / "tiny.toml").write_text("val_fraction = 0\n[policy]\nimage_width = 32\nimage_height = 24\n"
                                        "dim_model = 32\nn_decoder_layers = 1\nbatch_size = 4\nkeypoints = 4\n")
    rcmact("train", tmp_path / "cal", "--out", tmp_path / "run", "--steps", 2, "--chunk", 6,
           "--config", tmp_path / "tiny.toml", "--threads", 1)
    run_cfg = json.loads((tmp_path / "run" / "config.json").read_text())
    assert run_cfg["method"] == "RCM-ACT w/o resample" and run_cfg["rate_hz"] == 60.0
    rcmact("evaluate", tmp_path / "run", "--episodes", tmp_path / "cal", "--all-episodes")
    rcmact("simulate", "rollout", tmp_path / "run", "--trials", 1, "--time-limit", 1,
           "--out", tmp_path / "roll")
    ev = json.loads(rcmact("evaluate", tmp_path / "run", "--rollouts", tmp_path / "roll", "--json").stdout)
    assert ev["deployment"]["totals"]["n"] == 1
    index = json.loads((tmp_path / "roll" / "rollouts.json").read_text())
    assert index["method"] == "RCM-ACT w/o resample"

# --- the safety filter in deployment (policy/safety.py; unit tests in test_safety.py) ------------
NO_FILTER = dataclasses.replace(RUNTIMES["rcmact"], safety=False)  # the rcmact preset filters; off here

def _targets(path: Path) -> np.ndarray:
    with h5py.File(path) as f:
        return f["command/q"][()]


def test_with_safety_off_the_policys_targets_are_sent_unchanged(chain, tmp_path, monkeypatch):
    from rcmact_cli.policy.runtime import Policy

    acted, good = [], Policy.act
    monkeypatch.setattr(Policy, "act", lambda self, o, t=None: acted.append(good(self, o, t)) or acted[-1])
    res = rollout.run(rollout.RolloutConfig(run=chain / "run", out=tmp_path / "off", trials=1, time_limit_s=1.0,
                                            image_size=(32, 24), runtime=NO_FILTER))
    sent = _targets(tmp_path / "off" / res.trials[0]["file"])[1:]  # row 0: the first observation at rest
    assert np.array_equal(sent[::4], np.stack(acted))  # 60 Hz rows, a new 15 Hz target every 4th
    assert "safety" not in res.trials[0]
    with h5py.File(tmp_path / "off" / res.trials[0]["file"]) as f:
        assert "runtime" not in f and len(f["truth/floor_clearance"]) == len(f["truth/t_ns"])


def test_a_policy_pushed_into_the_retina_is_kept_off_it(chain, tmp_path, monkeypatch):
    from rcmact_cli.policy.safety import read_log
    from rcmact_cli.stages import report
    from tests.safety_helpers import make_policy_bad

    make_policy_bad(monkeypatch, "retina", push_mm=6.0)
    scores = {}
    for name, on in (("off", False), ("on", True)):
        # the ideal rig: the default floor margin covers its start fit, not the paper rig's
        res = rollout.run(rollout.RolloutConfig(run=chain / "run", out=tmp_path / name, trials=1, time_limit_s=2.0,
                                                image_size=(32, 24), rig="ideal",
                                                runtime=dataclasses.replace(RUNTIMES["rcmact"], safety=on)))
        assert not res.trials[0]["crashed"], res.trials[0].get("reason")
        scores[name] = evaluate.score_trial(tmp_path / name / res.trials[0]["file"])
    assert scores["off"]["retina_contact_steps"] > 0 and scores["off"]["min_clearance_mm"] < 0
    assert scores["off"]["interventions"] is None
    on = scores["on"]
    assert on["retina_contact_steps"] == 0 and on["min_clearance_mm"] > 0
    assert on["interventions"] > 0 and on["safety_counts"]["floor"] > 0
    with h5py.File(tmp_path / "on" / "trial_000.h5") as f:
        log = read_log(f)
        truth_t = f["truth/t_ns"][()]
    assert len(log["reason"]) == on["interventions"] and log["n_targets"] >= len(log["reason"])
    # each intervention at a control step of the trial's clock (to the ns rounding)
    assert np.abs(truth_t[np.searchsorted(truth_t, log["t_ns"] - 2)] - log["t_ns"]).max() <= 2
    assert (log["commanded"][:, 2] < log["sent"][:, 2]).any()  # lifted off the retina
    index = json.loads((tmp_path / "on" / "rollouts.json").read_text())
    assert index["trials"][0]["safety"]["interventions"] == on["interventions"]
    ev = evaluate.run(evaluate.EvaluateConfig(run=chain / "run", rollouts=tmp_path / "on"))
    assert ev.deployment["totals"]["retina_contact_trials"] == 0
    assert ev.deployment["totals"]["interventions"] == on["interventions"]
    rep = report.run(report.ReportConfig(runs=(chain / "run",), out=tmp_path / "rep", figures=False))
    rows = next(t for t in rep.tables if t["name"] == "safety")["rows"]  # one per trial of each deployment
    assert ["RCM-ACT", 0, on["success"], on["interventions"],
                     " ".join(f"{k}:{v}" for k, v in sorted(on["safety_counts"].items())),
                     round(on["min_clearance_mm"], 3), 0, None] in rows


def test_the_watchdog_holds_when_chunks_go_stale(chain, tmp_path, monkeypatch):
    from rcmact_cli.policy import safety
    from rcmact_cli.sim.env import EyeSimEnv
    from rcmact_cli.sim.rig import PAPER

    zones, episode = [], []  # the surface the filter is given, and the episode's own
    monkeypatch.setattr(safety.SafetyFilter, "__init__", lambda self, *a, _init=safety.SafetyFilter.__init__, **k:
                        zones.append(a[4]) or _init(self, *a, **k))
    monkeypatch.setattr(EyeSimEnv, "_set_retina", lambda self, rng, _set=EyeSimEnv._set_retina:
                        _set(self, rng) or episode.append(self.retina))
    # one query a second: the 0.6 s chunks run out and nothing new arrives for > 0.5 s
    res = rollout.run(rollout.RolloutConfig(run=chain / "run", out=tmp_path, trials=1, time_limit_s=2.0,
                                            image_size=(32, 24),
                                            runtime=dataclasses.replace(RUNTIMES["rcmact"], query_hz=1.0, safety=True)))
    assert res.trials[0]["safety"]["counts"]["stale"] > 0
    # on the paper rig the filter knows the phantom model's retina, not where this episode drew it
    assert zones == [PAPER.phantom_retina()] and zones[0].apex == (0.0, 0.0, 0.0) and zones[0].radius == 11.5
    assert episode[-1].radius == 11.5 and episode[-1].apex != zones[0].apex


def test_cli_rollout_safety_option(chain, tmp_path):
    small = tmp_path / "small.toml"
    small.write_text("image_size = [32, 24]\n")
    base = ["simulate", "rollout", str(chain / "run"), "--trials", "1", "--time-limit", "0.5",
            "--config", str(small), "--json"]
    r = runner.invoke(app, base + ["--out", str(tmp_path / "off"), "--safety", "off"])
    assert r.exit_code == 0, r.output
    assert "safety" not in json.loads(r.stdout)["trials"][0]
    r = runner.invoke(app, base + ["--out", str(tmp_path / "on"), "--safety", "on"])
    assert r.exit_code == 0, r.output
    assert "safety" in json.loads(r.stdout)["trials"][0]
    r = runner.invoke(app, base + ["--out", str(tmp_path / "preset")])
    assert r.exit_code == 0, r.output
    assert "safety" in json.loads(r.stdout)["trials"][0]  # the rcmact preset deploys through the filter
    r = runner.invoke(app, base + ["--out", str(tmp_path / "paper"), "--runtime", "paper"])
    assert r.exit_code == 0, r.output
    assert "safety" not in json.loads(r.stdout)["trials"][0]  # the paper's runtime has no filter either
    r = runner.invoke(app, base + ["--out", str(tmp_path / "bad"), "--safety", "maybe"])
    assert r.exit_code == 2 and "--safety" in r.output


def test_recalibration_off_never_runs_and_online_records_the_transform(chain, tmp_path, monkeypatch):
    from rcmact_cli.policy import online as O
    from rcmact_cli.policy.runtime import Policy

    acted, good = [], Policy.act
    monkeypatch.setattr(Policy, "act", lambda self, o, t=None: acted.append(good(self, o, t)) or acted[-1])
    real = O.OnlineRecalibration
    monkeypatch.setattr(O, "OnlineRecalibration", lambda *a, **k: pytest.fail("re-calibration ran with it off"))
    kw = dict(run=chain / "run", trials=1, time_limit_s=1.5, rig="ideal", drift=True)
    off = rollout.run(rollout.RolloutConfig(out=tmp_path / "off", runtime=RUNTIMES["paper"], **kw))
    sent = _targets(tmp_path / "off" / off.trials[0]["file"])[1:]
    assert np.array_equal(sent[::4], np.stack(acted))  # the policy's targets as sent without the option
    with h5py.File(tmp_path / "off" / off.trials[0]["file"]) as f:
        assert "runtime" not in f and "recalibration" not in off.trials[0]
        assert "online" not in json.loads(f.attrs["config"])["rollout"]
    monkeypatch.setattr(O, "OnlineRecalibration", real)
    on_rt = dataclasses.replace(RUNTIMES["paper"], recalibrate="online")
    on = rollout.run(rollout.RolloutConfig(out=tmp_path / "online", runtime=on_rt, **kw))
    row = on.trials[0]
    assert not row["crashed"], row.get("reason")
    with h5py.File(tmp_path / "online" / row["file"]) as f:
        tr = O.read_transform(f)
        truth_t = f["truth/t_ns"][()]
        assert json.loads(f.attrs["config"])["rollout"]["online"]["tau_s"] == 3.0
    n = len(tr["t_ns"])
    assert n == len(sent[::4]) and tr["R"].shape == (n, 3, 3) and tr["sigma_mm"].shape == (n, 3)
    assert np.isin(tr["t_ns"], truth_t).all()  # one row per control period, on the trial's clock
    assert not np.allclose(tr["d_true"][0], tr["d_true"][-1])  # drift: the truth moved
    assert row["recalibration"]["frames"] == tr["frames"] > 0 and tr["pairs"] > 0
    assert 0 < row["recalibration"]["tip_error_rms_mm"] < 2.0
    # evaluate scores it, the report tables and draws it
    from rcmact_cli.stages import report

    ev = evaluate.run(evaluate.EvaluateConfig(run=chain / "run", rollouts=tmp_path / "online"))
    scored = ev.deployment["trials"][0]["recalibration"]
    assert scored["tip_error_rms_mm"] == pytest.approx(row["recalibration"]["tip_error_rms_mm"])
    assert len(scored["series"]["t_s"]) == min(n, 100)
    rep = report.run(report.ReportConfig(runs=(chain / "run",), out=tmp_path / "rep"))
    rows = next(t for t in rep.tables if t["name"] == "recalibration")["rows"]
    assert [r[3] for r in rows] == [round(scored["tip_error_rms_mm"], 3)]
    assert (tmp_path / "rep" / "online_transform.png").is_file()


def test_online_recalibration_needs_a_calibrated_run(chain, tmp_path, monkeypatch):
    from rcmact_cli.core import runs
    from rcmact_cli.core.errors import ConfigError

    real = runs.read_run
    monkeypatch.setattr(rollout, "read_run", lambda *a: {**real(*a), "calibrated": False})
    with pytest.raises(ConfigError, match="without calibration"):
        rollout.run(rollout.RolloutConfig(run=chain / "run", out=tmp_path / "r", trials=1,
                                          runtime=dataclasses.replace(RUNTIMES["rcmact"], recalibrate="online")))


def test_cli_rollout_recalibrate_option_and_the_workflow_file(chain, tmp_path):
    from pathlib import Path

    base = ["simulate", "rollout", str(chain / "run"), "--trials", "1", "--time-limit", "0.5", "--json"]
    r = runner.invoke(app, base + ["--out", str(tmp_path / "bad"), "--recalibrate", "maybe"])
    assert r.exit_code == 2 and "recalibrate" in r.output
    online = Path(__file__).resolve().parents[1] / "workflow/config/runtime/rcmact-online.toml"
    cfg = rollout.resolve_config(chain / "run", online)
    assert cfg.runtime.recalibrate == "online" and cfg.runtime.label() == "rcmact (safety off, recalibrate online)"
    small = tmp_path / "small.toml"
    small.write_text("image_size = [64, 48]\n" + online.read_text())
    r = runner.invoke(app, base + ["--out", str(tmp_path / "on"), "--config", str(small), "--recalibrate", "online"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["trials"][0]["recalibration"]["frames"] > 0
