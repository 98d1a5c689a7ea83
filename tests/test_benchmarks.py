"""Every script in benchmarks/ runs, at its smallest setting, as the documented command does.

Each test runs one script as its own process from the repository root and checks its exit status
and the figure it prints. Sizes are tiny: these check that a benchmark still runs against the
current code (folder manifests, stage inputs, arguments), not its numbers. frame_rotation.py reads
the scripted trials failure_agreement.py writes; chunk_offsets.py and `safety_contacts.py rollout`,
which need a trained run and its recordings, are checked for their arguments and imports only.
Not run: check_lerobot_export.py (it needs lerobot's own environment, docs/lerobot.md), and
bench_policy.py's `throughput` and `localise` (their fixed synthetic data sets take 20-50 s to
build and cache even for two steps; `curve` and `share` train on the same kind of sealed folder).
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
NUMBER = r"-?\d+(?:\.\d+)?"


def bench(script: str, *args, tmp: Path, timeout: int = 300) -> str:
    """Run benchmarks/`script` with `args`; its stdout, after asserting it exited 0."""
    env = {**os.environ, "MUJOCO_GL": "egl", "TMPDIR": str(tmp)}  # temp dirs they leave end up in tmp
    r = subprocess.run([sys.executable, f"benchmarks/{script}", *map(str, args)], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, f"{script} {' '.join(map(str, args))} exited {r.returncode}:\n{r.stderr[-3000:]}"
    return r.stdout


def test_stereo_depth(tmp_path):
    out = bench("stereo_depth.py", "--sizes", "128x96", tmp=tmp_path)
    assert re.search(rf"^128x96: left camera px/mm x {NUMBER}.*z {NUMBER} mm$", out, re.M), out


def test_holdout_rotation(tmp_path):
    import json

    out = bench("holdout_rotation.py", "--episodes", "20", "--split", "12,24", tmp=tmp_path)
    row = json.loads(out.strip().splitlines()[-1])
    assert (row["tilt_deg"], row["yaw_deg"]) == (12.0, 24.0)
    assert all(row[f"fiducials_{n}"]["median"] > 0 for n in (1, 2, 3)), row




def test_bench_policy_curve_matches_the_reference(tmp_path):
    """Trains on the synthetic episodes (sealed as train requires) and checks the saved curve."""
    out = bench("bench_policy.py", "curve", "--steps", "3", "--against",
                "benchmarks/reference/loss_curve_cpu_recipe.json", tmp=tmp_path)
    assert re.search(r"max relative difference \S+ over 3 steps .*: same curve$", out, re.M), out


def test_bench_policy_share(tmp_path):
    out = bench("bench_policy.py", "share", "--steps", "2", "--calls", "3", tmp=tmp_path)
    assert re.search(rf"^training, 2 steps .*\n.*\n.*\n  share of peak, %: wall {NUMBER} ", out, re.M), out
    assert re.search(rf"^reference, 1024\^3 matmul: {NUMBER} ", out, re.M), out




def test_bench_policy_variants(tmp_path):
    out = bench("bench_policy_variants.py", "1", "cpu", tmp=tmp_path)
    assert re.search(rf"^cpu: {NUMBER}M params, {NUMBER} samples/s$", out, re.M), out


def test_bench_data_stages(tmp_path):
    out = bench("bench_data_stages.py", "--gb", "0.01", "--width", "64", "--height", "48", tmp=tmp_path)
    for stage in ("read", "copy", "ingest", "sync", "calibrate"):
        assert re.search(rf"^{stage} +\d+ +{NUMBER} +\d+ ", out, re.M), out


def test_bench_rosbag(tmp_path):
    out = bench("bench_rosbag.py", "0.2", tmp=tmp_path)
    assert re.search(rf"^0.2 s episode: bag {NUMBER} MB, 6 frames/camera, convert {NUMBER} s", out, re.M), out


def test_bench_serve(tmp_path):
    out = bench("bench_serve.py", "--calls", "10", tmp=tmp_path)
    assert re.search(rf"^query  via server  median +{NUMBER} ms", out, re.M), out
    assert re.search(rf"^buffer server / in-process median: {NUMBER}x", out, re.M), out


def test_bench_sim(tmp_path):
    import json

    out = json.loads(bench("bench_sim.py", "--episodes", "1", "--success-seeds", "1", "--command-episodes", "1",
                           tmp=tmp_path))
    assert out["physics_x_realtime"] > 0 and out["recording_x_realtime"] > 0
    assert out["whole_command"]["recorded_s"] > 0
    assert sum(out["expert_causes"].values()) == 1 and 0 <= out["expert_success"] <= 1


def test_sim_breakdown(tmp_path):
    import json

    out = json.loads(bench("sim_breakdown.py", "--episodes", "1", tmp=tmp_path))
    assert out["episodes"] == 1 and out["rendering"] > 0 and out["total"] > 0


def test_tip_detector(tmp_path):
    out = bench("tip_detector.py", "--episodes", "1", "--every", "40", tmp=tmp_path)
    for cam in ("left", "right"):
        assert re.search(rf"^paper rig 128x96 .* {cam}: \d+/\d+ found; .*RMS {NUMBER}", out, re.M), out


def test_online_rcm(tmp_path):
    out = bench("online_rcm.py", "--trials", "1", "--px", "0.3", tmp=tmp_path)
    assert re.search(rf"online fit RMS {NUMBER} mm .*retina contact trials \d/1, success \d/1$", out, re.M), out


def test_safety_contacts_margin(tmp_path):
    import json

    row = json.loads(bench("safety_contacts.py", "margin", "--draws", "100", tmp=tmp_path))
    assert row["draws"] == 100 and 0 < row["p50_mm"] <= row["max_mm"]


def test_safety_contacts_scripted(tmp_path):
    import json

    out = bench("safety_contacts.py", "scripted", "--trials", "1", "--baseline-trials", "1", "--only", "retina 1 mm",
                "--out", tmp_path / "rows.json", tmp=tmp_path)
    rows = json.loads((tmp_path / "rows.json").read_text())["rows"]
    assert [r["condition"] for r in rows] == ["retina 1 mm, off", "retina 1 mm, on"], out
    assert rows[0]["retina_contact_trials"] == 1 and rows[1]["interventions_per_trial"] > 0


@pytest.fixture(scope="module")
def scripted_trials(tmp_path_factory) -> tuple[str, Path]:
    """failure_agreement.py's output and the rollout folder it wrote (8 scripted trials)."""
    tmp = tmp_path_factory.mktemp("failure_agreement")
    return bench("failure_agreement.py", "--seeds", "1", "--out", tmp / "trials", tmp=tmp), tmp / "trials"


def test_failure_agreement(scripted_trials):
    out, trials = scripted_trials
    assert out.startswith("8 scripted trials, seeds [1]"), out
    assert re.search(r"^agreement \d/8 \(\d+%\)$", out, re.M), out
    assert len(list(trials.glob("trial_*.h5"))) == 8


def test_frame_rotation(scripted_trials, tmp_path):
    import json

    row = json.loads(bench("frame_rotation.py", scripted_trials[1], "--label", "scripted", tmp=tmp_path))
    assert row["label"] == "scripted" and row["trials"] == 8, row
    assert -1 <= row["spearman_angle_closest"] <= 1


def test_safety_contacts_rollout_parses(tmp_path):
    """`rollout` needs a trained run: its arguments and imports only."""
    out = bench("safety_contacts.py", "rollout", "--help", tmp=tmp_path)
    for arg in ("run", "--trials", "--time-limit", "--runtime", "--image-size", "--only", "--rig", "--out"):
        assert re.search(rf"^  {re.escape(arg)}\b", out, re.M), out


def test_chunk_offsets(tmp_path):
    """It needs a run, its rollouts and the ingested and raw recordings: its arguments and imports,
    and `--probe-every 0` (off) asks the policy nothing."""
    import importlib.util

    import numpy as np

    out = bench("chunk_offsets.py", "--help", tmp=tmp_path)
    for arg in ("--run", "--rollouts", "--runtime", "--every", "--probe-every"):
        assert re.search(rf"^  {re.escape(arg)}\b", out, re.M), out
    spec = importlib.util.spec_from_file_location("chunk_offsets", ROOT / "benchmarks" / "chunk_offsets.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    follow = mod.z_follow(None, np.zeros((7, 5)), {"left": np.zeros((7, 2, 2, 3), np.uint8)}, 1, 0)
    assert follow.shape == (7, 2) and np.isnan(follow).all()
