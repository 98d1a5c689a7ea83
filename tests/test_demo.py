"""`rcmact demo`: the whole chain on (a part of) sample_data, every stage's files kept."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from typer.testing import CliRunner

from rcmact_cli.cli import app

SAMPLE = Path(__file__).resolve().parents[1] / "sample_data"
runner = CliRunner()


def test_demo_runs_every_stage(tmp_path):
    raw = tmp_path / "raw"
    raw.mkdir()
    for name in ("ep_000.h5", "ep_001.h5", "phantom.json"):
        shutil.copy(SAMPLE / name, raw / name)
    out = tmp_path / "demo"
    from rcmact_cli import demo

    res = demo.run(demo.DemoConfig(raw=raw, out=out, steps=3, trials=1, time_limit_s=1.0, workers=1))
    assert list(res.seconds) == list(demo.STAGES)
    for sub in ("ingested", "synced", "calibrated", "rollouts", "report"):
        assert (out / sub).is_dir(), sub
    run = out / "runs" / "rcm-act"
    off = json.loads((run / "eval" / "offline.json").read_text())
    dep = json.loads((run / "eval" / "deploy-rollouts.json").read_text())
    assert off["in_sample"] is True  # the quick preset has no held-out split: it says so
    assert dep["n_trials"] == 1
    assert (out / "rollouts" / "failures.json").is_file()
    assert (out / "report" / "report.json").is_file()
    assert res.report.tables and res.report.tables[0]["rows"][0][0] == "RCM-ACT"
    # no shipped policy in the raw folder: said in one line, the chain's rollout drawn instead
    assert res.shipped is None and res.notes == [f"no shipped policy at {raw / 'policy'} (`rcmact export "
                                                 f"policy RUN --out {raw / 'policy'}` writes one): deployed "
                                                 "the chain's policy only"]
    assert len(res.report.tables[0]["rows"]) == 1
    assert res.media["trial"]["path"] == str(out / "rollouts" / "trial_000.h5")
    assert (out / "report" / "rollout.mp4").is_file() and (out / "report" / "keyframes.png").is_file()


def test_demo_deploys_the_shipped_policy_beside_the_chains(sim_run, tmp_path):
    """A sample folder with policy/ (`rcmact export policy`): both rows, the video from the shipped one."""
    from rcmact_cli import demo
    from rcmact_cli.stages import export_policy

    raw = tmp_path / "sample"
    raw.mkdir()
    for name in ("ep_000.h5", "ep_001.h5", "phantom.json"):
        shutil.copy(SAMPLE / name, raw / name)
    export_policy.run(export_policy.ExportPolicyConfig(run=sim_run / "run", out=raw / "policy"))
    shipped_files = sorted((p, p.read_bytes()) for p in (raw / "policy").rglob("*") if p.is_file())
    out = tmp_path / "demo"
    res = demo.run(demo.DemoConfig(raw=raw, out=out, steps=3, trials=1, time_limit_s=1.0, workers=1))
    assert res.notes == [] and res.shipped == out / "runs" / "shipped"
    assert list(res.seconds) == list(demo.STAGES)
    rows = res.report.tables[0]["rows"]
    assert [row[:3] for row in rows] == [["RCM-ACT (rcm-act)", "rcm-act", "rcmact"],
                                         ["RCM-ACT (shipped)", "shipped", "rcmact"]]
    assert rows[1][5].endswith("/1")  # the shipped policy's full-task count over its own trial
    dep = json.loads((out / "runs" / "shipped" / "eval" / "deploy-rollouts-shipped.json").read_text())
    assert dep["n_trials"] == 1 and dep["checkpoint"]["sha256"] == \
        json.loads((raw / "policy" / "manifest.json").read_text())["files"][0]["sha256"]
    assert res.media["trial"]["path"] == str(out / "rollouts-shipped" / "trial_000.h5")
    # the shipped folder itself is left as shipped (evaluate wrote into the copy)
    assert sorted((p, p.read_bytes()) for p in (raw / "policy").rglob("*") if p.is_file()) == shipped_files


def test_demo_refuses_a_shipped_policy_that_is_not_one(tmp_path):
    """Before any stage runs: a missing --shipped, or a damaged policy folder in the sample folder."""
    out = tmp_path / "demo"
    r = runner.invoke(app, ["demo", "--shipped", str(tmp_path / "nothing"), "--out", str(out)])
    assert r.exit_code == 2 and "nothing: directory not found" in r.output and not out.exists()
    raw = tmp_path / "sample"
    (raw / "policy").mkdir(parents=True)
    (raw / "policy" / "config.json").write_text("{}")
    r = runner.invoke(app, ["demo", str(raw), "--out", str(out)])
    assert r.exit_code == 2 and "no manifest.json" in r.output and not out.exists()


def test_demo_bad_preset():
    r = runner.invoke(app, ["demo", "--preset", "huge"])
    assert r.exit_code == 2 and "--preset" in r.output


def test_demo_episodes_override_is_checked():
    r = runner.invoke(app, ["demo", "--episodes", "50"])  # quick preset: uses the given raw episodes
    assert r.exit_code == 2 and "--preset full" in r.output
    r = runner.invoke(app, ["demo", "--preset", "full", "--episodes", "3"])
    assert r.exit_code == 2 and "at least 5" in r.output


def test_both_presets_deploy_with_the_rcmact_runtime(tmp_path):
    """The demo deploys with `simulate rollout`'s default: the binary gripper and ACT ensembling."""
    from rcmact_cli.policy.runtime import RUNTIMES
    from rcmact_cli.stages import rollout

    rt = rollout.RolloutConfig(run=tmp_path).runtime
    assert rt == RUNTIMES["rcmact"] and rt.label() == "rcmact"
    assert (rt.gripper, rt.gripper_close_above, rt.gripper_open_below, rt.weighting, rt.n_chunks) == \
        ("binary", 0.15, 0.5, "act", 15)


def test_full_preset_trains_five_folds_and_deploys_the_selected_one(tmp_path):
    """Model selection in the full preset (a few steps and one short trial instead of the budget)."""
    from rcmact_cli import demo

    out = tmp_path / "full"
    r = runner.invoke(app, ["demo", "--preset", "full", "--episodes", "5", "--steps", "2", "--trials", "1",
                            "--out", str(out), "-j", "2"])
    assert r.exit_code == 0, r.output
    assert "deployed" in r.output
    sel = json.loads((out / "runs" / "select.json").read_text())
    assert sorted(c["fold"] for c in sel["candidates"]) == [1, 2, 3, 4, 5]
    for k in range(1, 6):  # every fold held out a different episode and was scored on it
        assert (out / "runs" / f"fold{k}" / "eval" / "offline.json").is_file()
    assert len({tuple(c["test_episodes"]) for c in sel["candidates"]}) == 5
    conf = json.loads((out / "runs" / "fold1" / "config.json").read_text())["policy"]
    # the recipe of docs/results.md: the scene shift read from the recordings' camera matrices
    assert abs(conf["shift_scene"] - 0.126) < 0.001 and conf["image_shift"] == 3
    assert conf["action_mode"] == "relative-xy"
    link = out / "runs" / "rcm-act"
    assert link.is_symlink() and link.resolve() == Path(sel["selected"]).resolve()
    assert sel["candidates"][0]["run"] == sel["selected"]
    dep = json.loads((link / "eval" / "deploy-rollouts.json").read_text())
    assert dep["n_trials"] == 1
    assert list(demo.STAGES).index("select") == list(demo.STAGES).index("evaluate-offline") + 1
    report = json.loads((out / "report" / "report.json").read_text())
    assert "selection" in [t["name"] for t in report["tables"]]
