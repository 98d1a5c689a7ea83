"""workflow/Snakefile: the smoke grid end to end with real Snakemake, and the paper grid's DAG."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from rcmact_cli.core import records as R

ROOT = Path(__file__).resolve().parents[1]
SNAKEFILE = ROOT / "workflow" / "Snakefile"
BIN = Path(sys.executable).parent


def snakemake(workdir: Path, config: str, *args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PATH": f"{BIN}{os.pathsep}{os.environ.get('PATH', '')}", "MUJOCO_GL": "egl"}
    return subprocess.run([str(BIN / "snakemake"), "-s", str(SNAKEFILE), "--configfile",
                           str(ROOT / "workflow" / "config" / config), "--directory", str(workdir), *args],
                          capture_output=True, text=True, env=env, timeout=1200)


def expected_cells(config: dict) -> set[str]:
    cells = set()
    for exp, e in config["experiments"].items():
        if config.get("rig", "paper") not in e.get("rigs", [config.get("rig", "paper")]):
            continue  # an experiment of other rig profiles
        for row, r in e["rows"].items():
            if r.get("pending"):
                continue
            for seed in r.get("seeds", config["seeds"]):
                if not r.get("runtimes"):
                    cells.add(f"{exp}/{row}--s{seed}")
                for rt in r.get("runtimes", []):
                    cells |= {f"{exp}/{row}--s{seed}--{rt}--scenes{s}" for s in r.get("scene_sets", config["scene_sets"])}
    return cells


@pytest.mark.slow
def test_smoke_grid_writes_every_record_and_a_rerun_recomputes_nothing(tmp_path):
    res = snakemake(tmp_path, "smoke.yaml", "--cores", "2")
    assert res.returncode == 0, res.stderr[-3000:]
    config = yaml.safe_load((ROOT / "workflow" / "config" / "smoke.yaml").read_text())
    records = R.read_records(tmp_path / "results")
    assert {f"{r.experiment}/{r.cell}" for r in records} == expected_cells(config)
    by_cell = {f"{r.experiment}/{r.cell}": r for r in records}
    wo = by_cell["table1/wo-resample--s0--paper--scenes1000"]
    assert wo.row == "RCM-ACT w/o Resample" and wo.config["episodes"] == {"sync": "index", "fiducials": 3}
    assert any("sync work/paper/data/ingested --out work/paper/data/synced-index --no-resample" in c for c in wo.commands)
    assert sum("--rig paper" in c for c in wo.commands) == 2  # the demos and the rollout
    for r in records:
        assert r.rig == "paper" and r.code_version and len(r.config_hash) == 64
        assert r.metrics["offline"]["n_episodes"] == 1  # the one held-out demonstration
        if r.config["runtime"] is not None:
            d = r.metrics["deployment"]
            assert d["n"] == config["trials"] and d["success"]["ci95"] is not None
            assert sum(r.metrics["failures"]["counts"].values()) == config["trials"]
    assert by_cell["table1/act--s0--paper--scenes1000"].config["episodes"] == {"sync": "resample"}
    assert "calibration" not in by_cell["table1/act--s0--paper--scenes1000"].metrics
    assert by_cell["table2/f1--s0--paper--scenes1000"].metrics["calibration"]["fiducials"] == 1
    # w. Encoder: RCM-ACT's run, replayed and deployed with the latent sampled (the grid's TOML files)
    enc = by_cell["table1/encoder--s0--paper-encoder--scenes1000"]
    assert enc.config["replay_config"]["content"] == {"latent": "sample"}
    assert enc.config["runtime_config"]["content"]["runtime"] == {"name": "paper", "latent": "sample"}
    assert "replay_config" not in by_cell["table1/rcm-act--s0--paper--scenes1000"].config
    offline = next(i["path"] for i in enc.inputs if i["path"].endswith("offline.json"))
    assert json.loads((tmp_path / offline).read_text())["latent"] == "sample"
    deployment = next(i["path"] for i in enc.inputs if i["path"].endswith("deployment.json"))
    assert json.loads((tmp_path / deployment).read_text())["runtime"]["runtime"] == "paper (latent sample)"
    from rcmact_cli.report.records import record_tables
    rows = [r[:2] for t in record_tables(records) if t["name"] == "table1-paper" for r in t["rows"]]
    assert ["RCM-ACT", "rcmact"] in rows and ["RCM-ACT w. Encoder", "paper-encoder"] in rows
    stamps = {p: p.stat().st_mtime_ns for p in (tmp_path / "results").rglob("*.json")}
    again = snakemake(tmp_path, "smoke.yaml", "--cores", "2")
    assert again.returncode == 0, again.stderr[-3000:]
    assert "Nothing to be done" in again.stdout + again.stderr
    assert {p: p.stat().st_mtime_ns for p in (tmp_path / "results").rglob("*.json")} == stamps


def test_paper_grid_plans_every_cell(tmp_path):
    """A dry run of the paper grid: the DAG up to model selection, with the protocol's counts."""
    config = yaml.safe_load((ROOT / "workflow" / "config" / "paper.yaml").read_text())
    assert len(config["seeds"]) >= 3 and len(config["scene_sets"]) >= 3
    res = snakemake(tmp_path, "paper.yaml", "--cores", "2", "--dry-run", "--quiet", "rules")
    assert res.returncode == 0, res.stderr[-3000:]
    counts = {}
    for line in res.stdout.splitlines():
        parts = line.split()
        if len(parts) == 2 and parts[1].isdigit():
            counts[parts[0]] = int(parts[1])
    used = {r["training"] for e in config["experiments"].values() for r in e["rows"].values()
            if not r.get("pending")}
    assert counts["train"] == len(used) * len(config["seeds"]) * config["folds"]
    assert counts["select"] == len(used) * len(config["seeds"])
    sets = [config["episodes"][config["trainings"][t]["episodes"]] for t in used]
    calibrated = {(e["sync"], e["fiducials"]) for e in sets if e.get("fiducials")}
    assert counts["calibrate"] == len(calibrated)
    assert counts["simulate_demos"] == 1  # every episode set comes from the grid's demonstrations
    rows = config["experiments"]["table1"]["rows"]
    assert not any(r.get("pending") for r in rows.values())  # every Table I row runs
    assert len(expected_cells(config)) == 279  # docs/reproduce.md
    assert len(expected_cells({**config, "rig": "ideal"})) == 243  # rig-costs runs on the paper rig alone
    assert config["trainings"][rows["relative-frame"]["training"]]["config"] == "train/relative-frame.toml"
    assert rows["encoder"]["training"] == rows["rcm-act"]["training"]  # the same runs, z sampled


def test_the_grids_config_files_load_through_their_stages(tmp_path):
    """Every TOML a grid names is read by the stage loader its job runs, and says what its row needs."""
    from rcmact_cli.core.config import load_overrides
    from rcmact_cli.stages import evaluate, rollout, train

    config = yaml.safe_load((ROOT / "workflow" / "config" / "paper.yaml").read_text())
    files = ROOT / "workflow" / "config"
    policies = {n: train.resolve_config(tmp_path, tmp_path, files / t["config"]).policy
                for n, t in config["trainings"].items() if t.get("config")}
    assert policies["act-relative-frame"].action_mode == "relative-tool"
    assert policies["act-absolute"].action_mode == "absolute"
    runtimes = {n: rollout.resolve_config(tmp_path, files / r["config"]).runtime
                for n, r in config["runtimes"].items() if r.get("config")}
    assert (runtimes["paper-encoder"].name, runtimes["paper-encoder"].latent) == ("paper", "sample")
    assert (runtimes["rcmact-encoder"].name, runtimes["rcmact-encoder"].latent) == ("rcmact", "sample")
    assert runtimes["m0.6-n3"].latent == "zero" and runtimes["m0.6-n3"].recalibrate == "off"
    assert (runtimes["rcmact-online"].name, runtimes["rcmact-online"].recalibrate) == ("rcmact", "online")
    # the preset filters its targets; the grid compares runtimes without it, save the safety row's
    assert {n for n, r in runtimes.items() if r.safety} == {"rcmact-safety"}
    assert config["runtimes"]["rcmact"]["args"] == ["--runtime", "rcmact", "--safety", "off"]
    drifts = {n: rollout.resolve_config(tmp_path, files / config["runtimes"][n]["config"], rig="ideal")
              for n in config["experiments"]["drift"]["rows"]["rcm-act"]["runtimes"]}
    assert [(c.drift_on, c.runtime.recalibrate) for c in drifts.values()] == [
        (False, "off"), (True, "off"), (True, "online")]  # on either rig: the file decides
    # a runtime's rig file: the paper rig with the touches exact, nothing else changed
    from rcmact_cli.sim.rig import PAPER, rig_profile

    rigs = {n: rig_profile(str(files / r["rig"])) for n, r in config["runtimes"].items() if r.get("rig")}
    assert set(rigs) == {"rcmact-exact-touches", "rcmact-exact-nodrift"}
    for r in rigs.values():
        assert r == dataclasses.replace(PAPER, name="exact-touches", touch_lateral_mm=0.0, touch_compliance_mm=0.0)
    assert config["experiments"]["rig-costs"]["rigs"] == ["paper"]
    # the grid's other rig files, for `--config rig=rig/NAME.toml`: the paper rig with one thing changed
    still = rig_profile(str(files / "rig" / "still-retina.toml"))
    assert still == dataclasses.replace(PAPER, name="still-retina", retina_height_sd_mm=0.0, retina_shift_sd_mm=0.0)
    replay = load_overrides(evaluate.EvaluateConfig(run=tmp_path, episodes=tmp_path),
                            files / config["replays"]["encoder"]["config"], skip=("run", "episodes", "rollouts", "out"))
    assert replay == evaluate.EvaluateConfig(run=tmp_path, episodes=tmp_path, latent="sample")


def test_a_grid_on_a_rig_file_names_its_outputs_and_records_after_it(tmp_path):
    """`rig: FILE.toml` (relative to workflow/config/): every simulator command gets the file,
    every output and record the file's stem; experiments limited to other rigs drop out."""
    res = snakemake(tmp_path, "smoke.yaml", "--config", "rig=rig/exact-touches.toml", "--cores", "1",
                    "--dry-run", "--printshellcmds", "results/exact-touches/table1/rcm-act--s0--paper--scenes1000.json")
    assert res.returncode == 0, res.stderr[-3000:]
    out = res.stdout + res.stderr
    demos = [line for line in out.splitlines() if "simulate demos" in line]
    assert demos and all("workflow/config/rig/exact-touches.toml --workers" in line for line in demos), demos
    assert "work/exact-touches/data/raw" in out and "work/paper/" not in out
    missing = snakemake(tmp_path, "smoke.yaml", "--config", "rig=rig/none.toml", "--dry-run")
    assert missing.returncode != 0 and "rig: no file" in missing.stdout + missing.stderr


def test_a_pending_row_is_not_planned(tmp_path):
    config = yaml.safe_load((ROOT / "workflow" / "config" / "smoke.yaml").read_text())
    config["experiments"]["table1"]["rows"]["act"] = {"label": "ACT", "training": "act-typo", "pending": "why"}
    (tmp_path / "pending.yaml").write_text(yaml.safe_dump(config))
    res = snakemake(tmp_path, str(tmp_path / "pending.yaml"), "--cores", "1", "--dry-run", "--quiet", "rules")
    assert res.returncode == 0, res.stderr[-3000:]
    counts = dict(line.split() for line in res.stdout.splitlines() if len(line.split()) == 2
                  and line.split()[1].isdigit())
    assert int(counts["record"]) == len(expected_cells(config)) == 9  # the pending row's cell is not one
    assert int(counts["train"]) == 4  # nor is its training run


def test_a_grid_naming_a_missing_training_is_refused(tmp_path):
    config = yaml.safe_load((ROOT / "workflow" / "config" / "smoke.yaml").read_text())
    config["experiments"]["table1"]["rows"]["act"]["training"] = "act-typo"
    (tmp_path / "bad.yaml").write_text(yaml.safe_dump(config))
    res = snakemake(tmp_path, str(tmp_path / "bad.yaml"), "--cores", "1", "--dry-run")
    assert res.returncode != 0
    assert "experiments.table1.rows.act.training: no training 'act-typo'" in res.stdout + res.stderr
    config["experiments"]["table1"]["rows"]["act"]["training"] = "act"
    config["trainings"]["act"]["episodes"] = "synced-typo"
    (tmp_path / "bad.yaml").write_text(yaml.safe_dump(config))
    res = snakemake(tmp_path, str(tmp_path / "bad.yaml"), "--cores", "1", "--dry-run")
    assert res.returncode != 0
    assert "trainings.act.episodes: no episode set 'synced-typo'" in res.stdout + res.stderr


@pytest.mark.slow
def test_five_fold_selection_deploys_the_selected_fold(tmp_path):
    """The paper's protocol on a tiny grid: five folds trained, `select` (a Snakemake checkpoint)
    picks one, and the record's rollout and offline numbers are that fold's."""
    config = yaml.safe_load((ROOT / "workflow" / "config" / "smoke.yaml").read_text())
    config["demos"]["episodes"] = 5
    config["folds"] = 5
    config["experiments"] = {"table1": {"rows": {"rcm-act": {"label": "RCM-ACT", "training": "rcm-act",
                                                             "runtimes": ["paper"]}}}}
    (tmp_path / "five.yaml").write_text(yaml.safe_dump(config))
    res = snakemake(tmp_path, str(tmp_path / "five.yaml"), "--cores", "2")
    assert res.returncode == 0, res.stderr[-3000:]
    sel = json.loads((tmp_path / "work/paper/evals/rcm-act/s0/select.json").read_text())
    assert len(sel["candidates"]) == 5
    fold = sel["candidates"][0]["fold"]
    (rec,) = R.read_records(tmp_path / "results")
    assert any(f"--split {fold}/5" in c for c in rec.commands)
    assert sum("rcmact train" in c for c in rec.commands) == 5
    rollout = next(c for c in rec.commands if "simulate rollout" in c)
    assert f"work/paper/runs/rcm-act/s0/fold{fold} " in rollout
    offline = next(i for i in rec.inputs if i["path"].endswith("offline.json"))
    assert f"/fold{fold}/paper/" in offline["path"]
    index = json.loads((tmp_path / "work/paper/rollouts/rcm-act/s0/paper-scenes1000/rollouts.json").read_text())
    assert index["run"] == f"work/paper/runs/rcm-act/s0/fold{fold}"
