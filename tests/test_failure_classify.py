"""failure-classify: scripted rollouts with known causes are labelled from their recorded data."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import h5py  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from typer.testing import CliRunner  # noqa: E402

from failure_helpers import (SMALL, phantom_of, truth_outcome, write_rollouts_index,  # noqa: E402
                             write_scripted_rollout)
from conftest import reseal  # noqa: E402
from rcmact_cli.cli import app  # noqa: E402
from rcmact_cli.core.errors import ConfigError, InputError  # noqa: E402
from rcmact_cli.sim.env import EyeSimEnv  # noqa: E402
from rcmact_cli.stages import failure_classify as FCS  # noqa: E402
from rcmact_cli.stages.failure_classify import FailureConfig, run  # noqa: E402

# (mode, seed, drift, label the classifier must give)
SCRIPTS = [("above_rim", 11, False, FCS.SLIPPAGE), ("misreach", 12, False, FCS.MISREACH),
           ("yaw", 13, False, FCS.DROP), ("success", 14, False, FCS.SUCCESS),
           ("misreach", 21, True, FCS.MISREACH)]


@pytest.fixture(scope="module")
def rollouts(tmp_path_factory) -> Path:
    """Five scripted trials (one with RCM drift) plus a crashed trial that left no file."""
    out = tmp_path_factory.mktemp("rollouts")
    env = EyeSimEnv(SMALL)
    rows = [write_scripted_rollout(env, out / f"trial_{i:03d}.h5", seed, mode, drift=drift,
                                   render=(i == 0))
            for i, (mode, seed, drift, _) in enumerate(SCRIPTS)]
    rows.append({"trial": len(rows), "file": None, "seed": [99, 0], "crashed": True,
                 "reason": "RuntimeError: policy produced NaN", "outcome": {"success": False}})
    write_rollouts_index(out, rows, phantom_of(out / "trial_000.h5"))
    return out


@pytest.fixture(scope="module")
def result(rollouts, tmp_path_factory):
    return run(FailureConfig(rollouts=rollouts, out=tmp_path_factory.mktemp("fc") / "failures.json"))


def by_trial(result, i):
    return next(t for t in result.trials if t["trial"] == i)


def test_every_scripted_cause_gets_its_label(result):
    for i, (mode, _, _, label) in enumerate(SCRIPTS):
        assert by_trial(result, i)["label"] == label, (mode, by_trial(result, i)["summary"])
    assert result.n_trials == 6 and result.n_success == 1 and result.n_failed == 5
    assert result.counts == {"success": 1, "grasp_slippage": 1, "lateral_misreach": 2,
                             "post_grasp_drop": 1, "other": 1}


def test_success_is_judged_by_the_ring_not_by_the_gripper_at_the_end(tmp_path):
    """Jaws closed again on nothing after the ring was placed: still a success (the simulator's
    rule: released and resting inside, not held); the ring never released: a failure."""
    env = EyeSimEnv(SMALL)
    rows = [write_scripted_rollout(env, tmp_path / f"trial_{i:03d}.h5", 14, mode, render=False)
            for i, mode in enumerate(("reclose", "hold"))]
    assert [r["outcome"]["success"] for r in rows] == [True, False]
    write_rollouts_index(tmp_path, rows, phantom_of(tmp_path / "trial_000.h5"))
    res = run(FailureConfig(rollouts=tmp_path, out=tmp_path / "failures.json"))
    reclose, hold = by_trial(res, 0), by_trial(res, 1)
    assert reclose["label"] == FCS.SUCCESS and not reclose["evidence"]["gripper_open_at_end"], reclose["summary"]
    assert len(reclose["evidence"]["closures"]) == 2
    assert hold["label"] == FCS.OTHER and hold["summary"] == "still holding the ring at the end"


def test_evidence_numbers_match_the_script(result, rollouts):
    slip = by_trial(result, 0)["evidence"]["closures"][-1]
    # The script closes 0.75 mm above the expert's grasp point, which lies grasp_clearance above
    # the wire centre, i.e. grasp_clearance - r_wire above the wire top.
    assert slip["height_above_rim_mm"] == pytest.approx(expected_slip_height(), abs=0.06)
    assert slip["approach_from_vertical_deg"] < 5 and not slip["lifted"]
    reach = by_trial(result, 1)["evidence"]["closures"][-1]
    assert reach["in_plane_from_centre_mm"] == pytest.approx(0.5, abs=0.03)
    assert reach["jaws_outside_annulus"] and reach["height_above_rim_mm"] < 0.4
    assert not reach["drift_exceeded"] and reach["drift_at_closure_mm"] == 0.0
    drop = by_trial(result, 2)["evidence"]["closures"][-1]
    with h5py.File(rollouts / "trial_002.h5") as f:
        events = json.loads(f["truth"].attrs["events"])
    true_yaw = next(e["yaw_deg"] for e in events if e["type"] == "close")
    assert drop["grip_yaw_deg"] == pytest.approx(true_yaw, abs=0.5) and drop["grip_yaw_deg"] > 10
    assert drop["lifted"] and drop["lost_before_open"]
    ok = by_trial(result, 3)["evidence"]
    assert ok["closures"][-1]["grip_yaw_deg"] < 5 and ok["placement"]["inside"]


def test_drift_is_measured_from_truth_and_noted_on_a_misreach(result, rollouts):
    t = by_trial(result, 4)
    c = t["evidence"]["closures"][-1]
    with h5py.File(rollouts / "trial_004.h5") as f:
        d, d0, tt = f["truth/d"][()], f["truth"].attrs["d0"], f["truth/t_ns"][()]
        t_close = f["proprio/t_ns"][c["sample"]]
    k = np.searchsorted(tt, t_close)
    assert c["drift_at_closure_mm"] == pytest.approx(np.linalg.norm(d[k] - d0), abs=1e-9)
    assert c["drift_exceeded"] and "> 0.2 mm" in t["summary"]
    assert c["frame_error_at_closure_mm"] > 0.2  # the episode-start calibration went stale


def test_crashed_trial_is_a_failure_with_its_reason(result):
    t = by_trial(result, 5)
    assert t["label"] == "other" and not t["success"]
    assert "policy produced NaN" in t["summary"] and t["true_cause"] == "crashed"


def test_confusion_against_the_simulator_truth(result, rollouts):
    conf = result.confusion
    m = np.array(conf["matrix"])
    assert m.sum() == 6 and np.trace(m) == 6 and conf["agreement"] == 1.0
    causes = [truth_outcome(rollouts / f"trial_{i:03d}.h5")["cause"] for i in range(5)]
    assert causes[0] == "no_grasp:above_rim" and causes[2] == "slipped"
    saved = json.loads(result.out.read_text())
    assert saved["confusion"] == conf and saved["format"] == "rcmact-failures"
    assert saved["counts"] == result.counts
    assert {Path(r["path"]).name for r in saved["inputs"]} >= {"rollouts.json", "trial_000.h5"}
    assert all(len(r["sha256"]) == 64 for r in saved["inputs"])


def test_disagreement_shows_off_the_diagonal(rollouts, tmp_path):
    """A trial whose simulator verdict differs from what its data show is counted off-diagonal."""
    shutil.copytree(rollouts, tmp_path / "r")
    with h5py.File(tmp_path / "r" / "trial_000.h5", "r+") as f:
        out = json.loads(f["truth"].attrs["outcome"])
        out["cause"] = "no_grasp:missed_wire"
        f["truth"].attrs["outcome"] = json.dumps(out)
    reseal(tmp_path / "r")
    res = run(FailureConfig(rollouts=tmp_path / "r"))
    m = np.array(res.confusion["matrix"])
    L = list(FCS.LABELS)
    assert m[L.index(FCS.MISREACH), L.index(FCS.SLIPPAGE)] == 1
    assert res.confusion["agreement"] == pytest.approx(5 / 6)
    assert not by_trial(res, 0)["agree"]


def expected_slip_height() -> float:
    from rcmact_cli.sim.expert import ExpertConfig
    from rcmact_cli.sim.scene import PhantomGeometry

    return 0.75 + ExpertConfig().grasp_clearance_mm - PhantomGeometry().black.wire_diameter / 2


def test_thresholds_are_honoured(rollouts, tmp_path):
    res = run(FailureConfig(rollouts=rollouts, out=tmp_path / "a.json",
                            slip_min_mm=expected_slip_height() + 0.1))
    assert by_trial(res, 0)["label"] == "other" and "above the rim" in by_trial(res, 0)["summary"]
    res = run(FailureConfig(rollouts=rollouts, out=tmp_path / "b.json", drop_yaw_deg=20.0))
    assert by_trial(res, 2)["label"] == "other"
    res = run(FailureConfig(rollouts=rollouts, out=tmp_path / "c.json", misreach_max_mm=0.45))
    assert by_trial(res, 1)["label"] == "other"


def test_same_input_gives_identical_bytes(rollouts, tmp_path):
    run(FailureConfig(rollouts=rollouts, out=tmp_path / "1.json"))
    first = (tmp_path / "1.json").read_bytes()
    run(FailureConfig(rollouts=rollouts, out=tmp_path / "1.json"))
    assert (tmp_path / "1.json").read_bytes() == first


def test_trial_files_without_their_folder_manifest_are_refused(rollouts, tmp_path):
    d = tmp_path / "plain"
    d.mkdir()
    for i in (0, 3):
        shutil.copy(rollouts / f"trial_{i:03d}.h5", d)
    with pytest.raises(InputError, match="no manifest.json: not a complete output of `rcmact rollout`"):
        run(FailureConfig(rollouts=d))
    assert not (d / "failures.json").exists()


def test_trials_of_another_checkpoint_are_refused(rollouts, tmp_path):
    """A folder whose trial files name another checkpoint than rollouts.json mixes deployments."""
    shutil.copytree(rollouts, tmp_path / "r")
    idx = json.loads((tmp_path / "r" / "rollouts.json").read_text())
    idx["checkpoint"] = {"path": "other/best.pt", "sha256": "ab" * 32}
    (tmp_path / "r" / "rollouts.json").write_text(json.dumps(idx))
    reseal(tmp_path / "r")
    with pytest.raises(InputError, match="trial_000.h5: inputs: made from another checkpoint"):
        run(FailureConfig(rollouts=tmp_path / "r"))


def test_bad_input(rollouts, tmp_path):
    with pytest.raises(InputError, match="not found"):
        run(FailureConfig(rollouts=tmp_path / "none"))
    shutil.copytree(rollouts, tmp_path / "r")
    idx = json.loads((tmp_path / "r" / "rollouts.json").read_text())
    idx["phantom_id"] = "0123456789ab"
    (tmp_path / "r" / "rollouts.json").write_text(json.dumps(idx))
    with pytest.raises(InputError, match="rollouts.json differs from its SHA-256"):
        run(FailureConfig(rollouts=tmp_path / "r"))
    reseal(tmp_path / "r")
    with pytest.raises(InputError, match="another phantom|from phantom"):
        run(FailureConfig(rollouts=tmp_path / "r"))
    idx["phantom_id"] = None
    (tmp_path / "r" / "trial_001.h5").unlink()
    (tmp_path / "r" / "rollouts.json").write_text(json.dumps(idx))
    with pytest.raises(InputError, match="trial_001.h5 listed in manifest.json is missing"):
        run(FailureConfig(rollouts=tmp_path / "r"))
    reseal(tmp_path / "r")
    with pytest.raises(InputError, match="trial 1: file not found"):
        run(FailureConfig(rollouts=tmp_path / "r"))
    with pytest.raises(ConfigError, match="slip-max-mm"):
        FailureConfig(rollouts=rollouts, slip_min_mm=1.0, slip_max_mm=0.5)
    with pytest.raises(ConfigError, match="lift-mm"):
        FailureConfig(rollouts=rollouts, lift_mm=-1)


def test_cli(rollouts, tmp_path):
    runner = CliRunner()
    r = runner.invoke(app, ["failure-classify", str(rollouts), "--out", str(tmp_path / "f.json"), "--json"])
    assert r.exit_code == 0, r.output
    data = json.loads(r.stdout)
    assert data["n_success"] == 1 and data["confusion"]["agreement"] == 1.0
    (tmp_path / "yaw.toml").write_text("drop_yaw_deg = 20\n")
    r = runner.invoke(app, ["failure-classify", str(rollouts), "--out", str(tmp_path / "g.json"),
                            "--config", str(tmp_path / "yaw.toml")])
    assert r.exit_code == 0 and "slippage" in r.stdout and "agreement" in r.stdout
    assert json.loads((tmp_path / "g.json").read_text())["counts"]["post_grasp_drop"] == 0
    r = runner.invoke(app, ["failure-classify", str(tmp_path / "missing")])
    assert r.exit_code == 2 and "rollout directory not found" in r.output
    assert len(r.output.strip().splitlines()) == 1
    (tmp_path / "yaw.toml").write_text("drop_yaw = 20\n")
    r = runner.invoke(app, ["failure-classify", str(rollouts), "--config", str(tmp_path / "yaw.toml")])
    assert r.exit_code == 2 and "yaw.toml: drop_yaw: unknown key" in r.output


def test_the_closure_starts_where_the_jaws_last_opened():
    # Pauses (repeated readings) are not openings; a fall of the reading is.
    assert FCS.reading_at_last_opening(np.array([0.0, 0.0, 0.2, 0.2, 0.5, 0.5, 0.8])) == 0.0
    assert FCS.reading_at_last_opening(np.array([0.0, 0.6, 0.5, 0.5, 0.8])) == 0.5
    assert FCS.reading_at_last_opening(np.array([0.3, 0.3, 0.9])) == 0.3
