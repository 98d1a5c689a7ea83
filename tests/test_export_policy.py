"""`rcmact export policy`: a run's deployable part as a run folder of its own."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from rcmact_cli.cli import app
from rcmact_cli.core import runs as RN
from rcmact_cli.core.errors import ConfigError, InputError
from rcmact_cli.policy.checkpoint import load_checkpoint
from rcmact_cli.stages import evaluate, rollout
from rcmact_cli.stages import export_policy as XP

runner = CliRunner()


def _commands(rollouts: Path) -> np.ndarray:
    with h5py.File(rollouts / "trial_000.h5") as f:
        return f["command/q"][()]


def test_exported_policy_deploys_like_its_run(sim_run, tmp_path):
    out = tmp_path / "policy"
    res = XP.run(XP.ExportPolicyConfig(run=sim_run / "run", out=out))
    assert sorted(p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file()) == \
        ["checkpoints/best.pt", "config.json", "manifest.json", "metrics.jsonl"]
    # the deployable checkpoint is the run's, byte for byte
    assert res.sha256 == RN.read_run(sim_run / "run")["checkpoint_sha256"]
    # Both deployed here, in one process: torch's float reductions depend on its thread count,
    # which other tests change, so a rollout from another point of the run is not the reference.
    ref = rollout.run(rollout.RolloutConfig(run=sim_run / "run", out=tmp_path / "ref", trials=1,
                                            time_limit_s=2.0, image_size=(64, 48)))
    roll = rollout.run(rollout.RolloutConfig(run=out, out=tmp_path / "roll", trials=1, time_limit_s=2.0,
                                             image_size=(64, 48)))
    assert not roll.trials[0]["crashed"], roll.trials[0]["reason"]
    a, b = _commands(tmp_path / "ref"), _commands(tmp_path / "roll")
    assert a.shape == b.shape and len(a) > 10
    np.testing.assert_array_equal(a, b)  # the same targets, step for step
    assert roll.trials[0]["outcome"] == ref.trials[0]["outcome"]
    ev = evaluate.run(evaluate.EvaluateConfig(run=out, rollouts=tmp_path / "roll"))
    assert ev.deployment["n_trials"] == 1 and (out / "eval" / "deploy-roll.json").is_file()
    RN.verify_run(out)  # eval/ beside the manifest, as in a trained run


def test_export_records_its_source_and_drops_training_state(sim_run, tmp_path):
    out = tmp_path / "p"
    XP.run(XP.ExportPolicyConfig(run=sim_run / "run", out=out, checkpoint="last"))
    last = torch.load(sim_run / "run" / "checkpoints" / "last.pt", weights_only=True)
    assert "optimizer" in last and "scheduler" in last
    data = load_checkpoint(out / "checkpoints" / "last.pt")
    assert not set(XP.TRAINING_STATE) & set(data)
    assert data["model"].keys() == last["model"].keys()
    assert all(torch.equal(data["model"][k], last["model"][k]) for k in last["model"])
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["checkpoints"] == {"last": "checkpoints/last.pt"}
    assert cfg["policy"] == json.loads((sim_run / "run" / "config.json").read_text())["policy"]
    m = json.loads((out / "manifest.json").read_text())
    assert m["stage"] == "export-policy" and m["source"]["which"] == "last"
    run_manifest = sim_run / "run" / "manifest.json"
    assert m["source"]["run_manifest"]["sha256"] == RN.F.sha256_file(run_manifest)
    assert m["inputs"] == [m["source"]["run_manifest"], m["source"]["checkpoint"]]
    assert m["command"] == f"rcmact export policy {sim_run / 'run'} --out {out} --checkpoint last"
    # the exported checkpoint is the only one it names
    with pytest.raises(InputError, match="names no best checkpoint"):
        RN.read_run(out, "best")
    before = (out / "checkpoints" / "last.pt").read_bytes()
    XP.run(XP.ExportPolicyConfig(run=sim_run / "run", out=out, checkpoint="last"))  # replaces its own export
    assert (out / "checkpoints" / "last.pt").read_bytes() == before


def test_export_bad_inputs(sim_run, tmp_path):
    with pytest.raises(ConfigError, match="--checkpoint"):
        XP.ExportPolicyConfig(run=sim_run / "run", checkpoint="final")
    with pytest.raises(InputError, match="not a training run"):
        XP.run(XP.ExportPolicyConfig(run=sim_run / "cal", out=tmp_path / "a"))
    with pytest.raises(InputError, match="run directory not found"):
        XP.run(XP.ExportPolicyConfig(run=tmp_path / "nothing", out=tmp_path / "b"))
    run = tmp_path / "run"
    shutil.copytree(sim_run / "run", run)
    with pytest.raises(InputError, match="is the run being exported"):
        XP.run(XP.ExportPolicyConfig(run=run, out=run))
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    with pytest.raises(InputError, match="--force"):
        XP.run(XP.ExportPolicyConfig(run=run, out=foreign))
    assert (foreign / "notes.txt").read_text() == "mine"
    with open(run / "checkpoints" / "best.pt", "ab") as f:  # changed since training
        f.write(b"x")
    with pytest.raises(InputError, match="differs from its SHA-256"):
        XP.run(XP.ExportPolicyConfig(run=run, out=tmp_path / "c"))
    (run / "manifest.json").unlink()  # an unfinished run
    with pytest.raises(InputError, match="training has not finished"):
        XP.run(XP.ExportPolicyConfig(run=run, out=tmp_path / "d"))
    assert not (tmp_path / "c").exists() and not (tmp_path / "d").exists()


def test_a_changed_export_is_refused_where_a_run_is_read(sim_run, tmp_path):
    out = tmp_path / "policy"
    XP.run(XP.ExportPolicyConfig(run=sim_run / "run", out=out))
    cfg = json.loads((out / "config.json").read_text())
    cfg["method"] = "something else"
    (out / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(InputError, match="config.json differs from its SHA-256"):
        rollout.run(rollout.RolloutConfig(run=out, out=tmp_path / "roll", trials=1))


def test_cli_export_policy(sim_run, tmp_path):
    out = tmp_path / "policy"
    r = runner.invoke(app, ["export", "policy", str(sim_run / "run"), "--out", str(out), "--json"])
    assert r.exit_code == 0, r.output
    res = json.loads(r.output)
    assert res["checkpoint"] == "best" and res["bytes"] == sum(p.stat().st_size for p in out.rglob("*")
                                                                if p.is_file() and p.name != "manifest.json")
    r = runner.invoke(app, ["export", "policy", str(sim_run / "run"), "--out", str(out)])
    assert r.exit_code == 0 and "simulate rollout" in r.output
    r = runner.invoke(app, ["export", "policy", str(sim_run / "cal"), "--out", str(tmp_path / "x")])
    assert r.exit_code == 2 and "not a training run" in r.output and len(r.output.strip().splitlines()) == 1


def test_serve_takes_an_exported_policy(sim_run, tmp_path):
    from rcmact_cli.stages import serve

    out = tmp_path / "policy"
    XP.run(XP.ExportPolicyConfig(run=sim_run / "run", out=out))
    ours, theirs = (serve.PolicyService(serve.ServeConfig(run=r)).hello for r in (out, sim_run / "run"))
    assert ours["checkpoint"]["sha256"] == theirs["checkpoint"]["sha256"]
    same = {k for k in theirs if k not in ("run", "checkpoint", "reference")}
    assert {k: ours[k] for k in same} == {k: theirs[k] for k in same}
    np.testing.assert_array_equal(ours["reference"]["p"], theirs["reference"]["p"])
