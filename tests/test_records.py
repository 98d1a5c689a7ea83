"""Results records and their intervals: hand-computed values, round trips, bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest

from rcmact_cli.core import formats as F
from rcmact_cli.core import records as R
from rcmact_cli.core.errors import InputError
from rcmact_cli.core.stats import bootstrap_interval, intervals_separate, wilson_interval


def test_wilson_interval_by_hand():
    # 11/20, z = 1.96: p = 0.55, denominator 1 + z^2/n = 1.19208, centre (0.55 + 0.09604) / 1.19208
    # = 0.54194, half-width 1.96 * sqrt(0.012375 + 0.00240100) / 1.19208 = 0.19986.
    lo, hi = wilson_interval(11, 20)
    assert lo == pytest.approx(0.34208, abs=1e-4) and hi == pytest.approx(0.74181, abs=1e-4)
    # 0/20: the lower bound is 0, the upper z^2/n / (1 + z^2/n) = 0.19208 / 1.19208 = 0.16113.
    assert wilson_interval(0, 20) == (0.0, pytest.approx(0.16113, abs=1e-4))
    lo, hi = wilson_interval(20, 20)
    assert hi == 1.0 and lo == pytest.approx(1 - 0.16113, abs=1e-4)
    assert wilson_interval(0, 0) is None
    with pytest.raises(ValueError):
        wilson_interval(3, 2)


def test_bootstrap_interval_by_hand():
    rng = np.random.default_rng(0)
    # Two episodes 0 and 1: the resampled mean is 0, 0.5 or 1 with probability 1/4, 1/2, 1/4,
    # so the 2.5 % and 97.5 % percentiles are 0 and 1.
    assert bootstrap_interval([0.0, 1.0], rng) == (0.0, 1.0)
    assert bootstrap_interval([2.5, 2.5, 2.5], rng) == (2.5, 2.5)
    assert bootstrap_interval([None, 4.0], rng) == (4.0, 4.0)
    assert bootstrap_interval([], rng) is None
    lo, hi = bootstrap_interval(list(range(10)), rng)
    # the mean 4.5 with sd sqrt(8.25 / 10) = 0.908: a 95 % interval of about 4.5 -+ 1.78
    assert 2.4 < lo < 3.1 and 5.9 < hi < 6.6


def test_intervals_separate():
    assert intervals_separate((0.1, 0.3), (0.35, 0.6)) is True
    assert intervals_separate((0.1, 0.4), (0.35, 0.6)) is False
    assert intervals_separate(None, (0, 1)) is None


def offline_file(path, values):
    rows = [{"episode_id": f"e{i}", "mse": v, "grasp_deviation_mm": None if v is None else 2 * v}
            for i, v in enumerate(values)]
    F.write_json(path, {"format": R.OFFLINE_FORMAT, "format_version": 1, "in_sample": False,
                        "n_no_grasp": sum(v is None for v in values), "episodes": rows,
                        "aggregate": {"mse": {}, "grasp_deviation_mm": {}}})
    return path


def deployment_file(path, grasp, reach, success, n, contacts=3, interventions=None):
    """evaluate --rollouts' file: totals, and n trials of which the first `contacts` touch the retina
    (clearance -0.05 mm, else 0.2 mm); `interventions` per trial where the safety filter was on."""
    trials = [{"min_clearance_mm": -0.05 if i < contacts else 0.2, "interventions": interventions}
              for i in range(n)]
    F.write_json(path, {"format": R.DEPLOYMENT_FORMAT, "format_version": 1,
                        "totals": {"grasp": grasp, "reach": reach, "success": success, "n": n,
                                   "retina_contact_trials": contacts},
                        "completion_time_s": {"median": 12.0, "q1": 11.0, "q3": 14.0, "n": success},
                        "trials": trials})
    return path


def failures_file(path):
    trials = [{"label": "success", "evidence": {}},
              {"label": "lateral_misreach", "evidence": {"closures": [{"drift_at_closure_mm": 0.1},
                                                                      {"drift_at_closure_mm": 0.27}]}},
              {"label": "other", "evidence": {}}]
    F.write_json(path, {"format": R.FAILURES_FORMAT, "format_version": 1, "n_trials": 3, "trials": trials,
                        "counts": {"success": 1, "lateral_misreach": 1, "other": 1}})
    return path


def make_record(tmp_path, name="rcm-act--s0", row="RCM-ACT", success=11, runtime="paper", seed=0,
                scenes=1000, row_id="rcm-act", experiment="table1", rig="paper", runtime_config=None,
                rollout_config=None, contacts=3, interventions=None):
    cfg = {"training": "rcm-act", "seed": seed, "runtime": runtime, "scenes": scenes, "row": row_id}
    if runtime_config is not None:  # a runtime file: its [runtime] table and other rollout keys
        cfg["runtime_config"] = {"path": f"runtime/{runtime}.toml",
                                 "content": {**(rollout_config or {}), "runtime": runtime_config}}
    return R.build_record(experiment, name, row, cfg, rig=rig, commands=["rcmact train calibrated"],
                          offline=offline_file(tmp_path / f"{name}-off.json", [0.01, 0.03, None]),
                          deployment=deployment_file(tmp_path / f"{name}-dep.json", 12, 15, success, 20,
                                                     contacts, interventions),
                          failures=failures_file(tmp_path / f"{name}-fail.json"))


def test_record_round_trip_and_contents(tmp_path):
    rec = make_record(tmp_path)
    R.write_record(tmp_path / "results" / "paper" / "table1" / "c.json", rec)
    back = R.read_record(tmp_path / "results" / "paper" / "table1" / "c.json")
    assert back == rec
    assert rec.config_hash == R.config_hash({"scenes": 1000, "seed": 0, "runtime": "paper", "row": "rcm-act",
                                             "training": "rcm-act"})  # key order does not matter
    assert rec.code_version.startswith("0.1.0")
    d = rec.metrics["deployment"]
    assert d["success"]["k"] == 11 and d["success"]["ci95"] == pytest.approx(list(wilson_interval(11, 20)))
    assert d["retina_contact"]["k"] == 3 and d["retina_contact"]["ci95"] == pytest.approx(list(wilson_interval(3, 20)))
    assert d["min_clearance_mm"] == [-0.05] * 3 + [0.2] * 17 and d["interventions"] == [None] * 20
    off = rec.metrics["offline"]
    assert off["n_episodes"] == 3 and off["mse"]["n"] == 2 and off["mse"]["mean"] == pytest.approx(0.02)
    assert off["grasp_deviation_mm"]["ci95"][0] >= 0.02 and off["grasp_deviation_mm"]["ci95"][1] <= 0.06
    assert rec.metrics["failures"]["misreach_drift_mm"] == [0.27]  # the closing that mis-reached
    assert [i["path"] for i in rec.inputs] == [str(tmp_path / f"rcm-act--s0-{k}.json") for k in ("off", "dep", "fail")]
    # rebuilt from the same files: the same bytes (the bootstrap is seeded by the config hash)
    R.write_record(tmp_path / "again.json", make_record(tmp_path))
    assert (tmp_path / "again.json").read_bytes() == (tmp_path / "results" / "paper" / "table1" / "c.json").read_bytes()
    assert R.read_records(tmp_path / "results") == [rec]


def test_bad_records_and_inputs_name_file_and_field(tmp_path):
    good = make_record(tmp_path).to_json()
    for change, field in (({"format": "rcmact-report"}, "format"), ({"format_version": 2}, "format_version"),
                          ({"config": {"seed": 1}}, "config_hash")):
        p = tmp_path / f"bad-{field}.json"
        p.write_text(json.dumps({**good, **change}))
        with pytest.raises(InputError, match=field) as e:
            R.read_record(p)
        assert str(p) in str(e.value)
    missing = {k: v for k, v in good.items() if k != "metrics"}
    (tmp_path / "missing.json").write_text(json.dumps(missing))
    with pytest.raises(InputError, match="metrics: field missing"):
        R.read_record(tmp_path / "missing.json")
    with pytest.raises(InputError, match="expected 'rcmact-eval-deployment'"):
        R.build_record("t", "c", "r", {}, "default", [], deployment=offline_file(tmp_path / "o.json", [1.0]))
    F.write_json(tmp_path / "short.json", {"format": R.DEPLOYMENT_FORMAT, "totals": {"grasp": 1}})
    with pytest.raises(InputError, match="deployment: lacks what a record reads"):
        R.build_record("t", "c", "r", {}, "default", [], deployment=tmp_path / "short.json")
    with pytest.raises(InputError, match="at least one evaluation file"):
        R.build_record("t", "c", "r", {}, "default", [])


def test_calibration_metrics_from_a_real_calibration(tmp_path, raw_dir):
    from rcmact_cli.stages import calibrate, ingest, sync

    ingest.run(ingest.IngestConfig(inputs=(raw_dir,), out=tmp_path / "ing"))
    sync.run(sync.SyncConfig(episodes=tmp_path / "ing", out=tmp_path / "syn"))
    res = calibrate.run(calibrate.CalibrateConfig(episodes=tmp_path / "syn", out=tmp_path / "cal"))
    rec = R.build_record("table2", "f3--s0", "3 fiducials", {"fiducials": 3}, "default", [],
                         calibration=tmp_path / "cal" / "calibration.json")
    cal = rec.metrics["calibration"]
    assert cal["n_episodes"] == 3 and cal["fiducials"] == 3
    offsets = [e["offset_mm"] for e in res.episodes]
    assert cal["offset_mm"]["median"] == pytest.approx(np.median(offsets))
    loo = [x for e in res.episodes for x in e["loo_mm"]]
    assert cal["loo_mm"]["n"] == len(loo) == 9 and cal["loo_mm"]["p95"] == pytest.approx(np.percentile(loo, 95))
    summary = json.loads((tmp_path / "cal" / "calibration.json").read_text())
    assert cal["holdout"] == summary["holdout"]
    assert [e["episode_id"] for e in cal["episodes"]] == ["ep000", "ep001", "ep002"]
