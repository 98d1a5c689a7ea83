"""`rcmact report --results`: the paper's tables from results records, in every format."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from rcmact_cli.cli import app
from rcmact_cli.core import formats as F
from rcmact_cli.core import records as R
from rcmact_cli.core.errors import ConfigError, InputError
from rcmact_cli.core.stats import wilson_interval
from rcmact_cli.report import records as RR
from rcmact_cli.stages import report
from tests.test_records import make_record


def write_grid(tmp_path):
    """Table I: RCM-ACT at two seeds x two scene sets, ACT at one seed; a chunk sweep."""
    root = tmp_path / "results"
    recs = []
    for seed, scenes, k in ((0, 1000, 11), (0, 2000, 13), (1, 1000, 9), (1, 2000, 12)):
        recs.append(make_record(tmp_path, f"rcm-act--s{seed}--paper--scenes{scenes}", success=k, seed=seed,
                                scenes=scenes))
    recs.append(make_record(tmp_path, "act--s0--paper--scenes1000", row="ACT", row_id="act", success=0))
    recs.append(make_record(tmp_path, "act--s0--paper--scenes2000", row="ACT", row_id="act", success=1,
                            scenes=2000))
    for r in recs:
        R.write_record(root / r.rig / r.experiment / f"{r.cell}.json", r)
    return root, recs


def table(tables, name):
    (t,) = [t for t in tables if t["name"] == name]
    return [dict(zip(t["columns"], row)) for row in t["rows"]]


def test_table1_pools_seeds_and_scene_sets_with_the_paper_beside(tmp_path):
    _, recs = write_grid(tmp_path)
    tables = RR.record_tables(recs)
    rows = table(tables, "table1-paper")
    ours = [r for r in rows if r["runtime"] == "paper"]
    assert [r["Method"] for r in rows] == ["RCM-ACT", "paper: RCM-ACT", "ACT", "paper: ACT"]
    lo, hi = wilson_interval(45, 80)  # 11 + 13 + 9 + 12 of 4 x 20
    assert ours[0]["full task"] == f"45/80 [{lo * 80:.1f}, {hi * 80:.1f}]"
    assert ours[0]["cells (seeds; scene sets)"] == "4 (0, 1; 1000, 2000)"
    lo, hi = wilson_interval(11, 20)
    assert rows[1]["full task"] == f"11/20 [{lo * 20:.1f}, {hi * 20:.1f}]" and rows[1]["MSE"] == "0.01499"
    # offline: one evaluation per seed (both seeds have mean 0.02): mean of the seeds [min, max]
    assert ours[0]["MSE"] == "0.02000 [0.02000, 0.02000]"
    seeds = table(tables, "table1-seeds-paper")
    assert [(r["Method"], r["seed"], r["full task"].split(" ")[0]) for r in seeds] == [
        ("RCM-ACT", 0, "24/40"), ("RCM-ACT", 1, "21/40"), ("ACT", 0, "1/40")]
    assert seeds[0]["MSE"].startswith("0.02000 [")  # one seed: the bootstrap interval
    (cmp,) = table(tables, "comparisons-paper")
    assert (cmp["row A"], cmp["row B"], cmp["intervals"]) == ("RCM-ACT", "ACT", "separate")
    (fl,) = [r for r in table(tables, "failures-paper") if r["Method"] == "RCM-ACT"]
    assert fl["failed"] == "8/12" and fl["mis-reach"] == 4 and fl["mis-reach drift at closing mm"] == "0.27 0.27 0.27 0.27"
    # a cell another experiment records from the same files is the same trials: counted once
    shared = make_record(tmp_path, "rcm-act--s0--paper--scenes1000", success=11, experiment="safety")
    (again,) = [r for r in table(RR.record_tables(recs + [shared]), "failures-paper") if r["Method"] == "RCM-ACT"]
    assert again["failed"] == fl["failed"]
    other = make_record(tmp_path / "other", "rcm-act--s0--paper--scenes1000", success=11, experiment="safety")
    (more,) = [r for r in table(RR.record_tables(recs + [other]), "failures-paper") if r["Method"] == "RCM-ACT"]
    assert more["failed"] == "10/15"  # other files: other trials


def test_close_rows_are_called_not_separable_and_rigs_stay_apart(tmp_path):
    recs = [make_record(tmp_path, "a", row="A", row_id="a", success=10),
            make_record(tmp_path, "b", row="B", row_id="b", success=12),
            make_record(tmp_path, "c", row="A", row_id="a", success=3, rig="ideal")]
    tables = RR.record_tables(recs)
    (cmp,) = table(tables, "comparisons-paper")
    assert cmp["intervals"] == "overlap: not separable at this sample size"
    assert [r["Method"] for r in table(tables, "table1-ideal")] == ["A"]
    assert not [t for t in tables if t["name"] == "comparisons-ideal"]  # one row: nothing to compare


def test_a_runtime_file_that_only_samples_the_latent_compares_with_its_preset(tmp_path):
    recs = [make_record(tmp_path, "a", row="RCM-ACT", row_id="rcm-act", success=11),
            make_record(tmp_path, "e", row="RCM-ACT w. Encoder", row_id="encoder", success=2,
                        runtime="paper-encoder", runtime_config={"name": "paper", "latent": "sample"}),
            make_record(tmp_path, "o", row="online", row_id="online", success=12,
                        runtime="paper-online", runtime_config={"name": "paper", "recalibrate": "online"})]
    pairs = {(r["row A"], r["runtime A"], r["row B"], r["runtime B"])
             for r in table(RR.record_tables(recs), "comparisons-paper")}
    assert pairs == {("RCM-ACT", "paper", "RCM-ACT w. Encoder", "paper")}
    # a file that changes the deployment itself is its own runtime: differing in row and runtime,
    # the online cell pairs with nothing


def test_one_row_under_two_runtimes_is_a_comparison_of_the_runtimes(tmp_path):
    # the drift experiment's files: the rcmact preset with `drift` set beside it, and online re-fitting
    recs = [make_record(tmp_path, "s", row="RCM-ACT", success=14, runtime="rcmact-nodrift", experiment="drift",
                        runtime_config={"name": "rcmact"}, rollout_config={"drift": False}),
            make_record(tmp_path, "d", row="RCM-ACT", success=4, runtime="rcmact-drift", experiment="drift",
                        runtime_config={"name": "rcmact"}, rollout_config={"drift": True}),
            make_record(tmp_path, "o", row="RCM-ACT", success=15, runtime="rcmact-online-drift", experiment="drift",
                        runtime_config={"name": "rcmact", "recalibrate": "online"}, rollout_config={"drift": True})]
    cmps = table(RR.record_tables(recs), "comparisons-paper")
    got = {(c["runtime A"], c["runtime B"]): (c["A full task"].split(" ")[0], c["B full task"].split(" ")[0],
                                            c["intervals"]) for c in cmps}
    assert got == {("rcmact-nodrift", "rcmact-drift"): ("14/20", "4/20", "separate"),
                   ("rcmact-nodrift", "rcmact-online-drift"): ("14/20", "15/20",
                                                               "overlap: not separable at this sample size"),
                   ("rcmact-drift", "rcmact-online-drift"): ("4/20", "15/20", "separate")}


def test_table2_table3_and_the_chunk_sweep(tmp_path):
    from tests.test_records import deployment_file, offline_file

    def rec(exp, cell, row_id, label, config=None, calibration=None, **files):
        cfg = {"row": row_id, "seed": 0, "runtime": "paper", "scenes": 1000, **(config or {})}
        return R.build_record(exp, cell, label, cfg, rig="paper", commands=[], calibration=calibration, **files)

    cal = tmp_path / "calibration.json"
    F.write_json(cal, {"format": R.CALIBRATION_FORMAT, "format_version": 1, "config": {"fiducials": 2},
                       "episodes": [{"episode_id": "e0", "offset_mm": 1.0, "offset_deg": 2.0, "fre_rms_mm": 0.1,
                                     "loo_mm": [0.2]}],
                       "holdout": {"2": {"median": 0.25, "p95": 0.5, "median_mm": 0.2, "p95_mm": 0.4,
                                         "episodes": 1, "frames": 600, "paper_median": 0.192, "paper_p95": 0.389},
                                   "3": {"episodes": 0, "frames": 0, "paper_median": 0.105, "paper_p95": 0.207}}})
    off = offline_file(tmp_path / "o.json", [0.01, 0.03])
    dep = deployment_file(tmp_path / "d.json", 5, 6, 4, 20)
    recs = [rec("table2", "f2--s0", "f2", "2 fiducials", calibration=cal, offline=off, deployment=dep),
            rec("table3", "m0.6-n3--s0", "m0.6-n3", "m = 0.6, N = 3", offline=off, deployment=dep)]
    for c, vals in ((30, [0.01, 0.01]), (90, [0.02, 0.04]), (150, [0.03, 0.03])):
        recs.append(rec("chunk", f"c{c}--s0", f"c{c}", f"chunk {c}",
                        config={"runtime": None, "train_args": [] if c == 90 else ["--chunk", str(c)]},
                        offline=offline_file(tmp_path / f"o{c}.json", vals)))
    tables = RR.record_tables(recs)
    (t2,) = table(tables, "table2-paper")
    assert t2["N_fid"] == "2" and t2["hold-out residual median / p95 (fraction of baseline)"] == "0.250 / 0.500"
    assert t2["paper's"] == f"{76.3 * 0.207 / 82.4:.3f} / {154.9 * 0.207 / 82.4:.3f}"
    (t3,) = table(tables, "table3-paper")
    assert t3["buffer"] == "m = 0.6, N = 3" and t3["latency frames"] is None and t3["full task"].startswith("4/20")
    (fig3,) = table(tables, "calibration-paper")  # the count without a held-out touch is left out
    assert (fig3["hold-out with N fiducials"], fig3["residual median / p95 (fraction of baseline)"],
            fig3["paper's"], fig3["start offset mm median / p95"], fig3["frames"]) == \
        ("2", "0.250 / 0.500", "0.192 / 0.389", "1.000 / 1.000", 600)
    chunk = table(tables, "chunk-paper")
    assert [r["chunk"] for r in chunk] == [30, 90, 150]
    assert [r["MSE norm"] for r in chunk] == [0.0, 1.0, 1.0]  # means 0.01, 0.03, 0.03


def test_stage_writes_every_format_and_the_chunk_figure(tmp_path):
    root, _ = write_grid(tmp_path)
    for fmt, name in (("markdown", "report.md"), ("csv", "report.csv"), ("latex", "report.tex")):
        res = report.run(report.ReportConfig(results=root, format=fmt, out=tmp_path / fmt))
        assert (tmp_path / fmt / name).read_text() == res.text and "RCM-ACT" in res.text
    doc = json.loads((tmp_path / "markdown" / "report.json").read_text())
    assert doc["results"] == [str(root)] and len(doc["inputs"]) == 6
    assert {t["name"] for t in doc["tables"]} >= {"table1-paper", "comparisons-paper"}


def test_bad_results_input(tmp_path):
    with pytest.raises(InputError, match="results directory not found"):
        report.run(report.ReportConfig(results=tmp_path / "none", out=tmp_path / "o"))
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="no records"):
        report.run(report.ReportConfig(results=tmp_path / "empty", out=tmp_path / "o"))
    with pytest.raises(ConfigError, match="not both"):
        report.ReportConfig(runs=(tmp_path,), results=tmp_path)
    root, recs = write_grid(tmp_path)
    p = root / "paper" / "table1" / f"{recs[0].cell}.json"
    d = json.loads(p.read_text())
    d["metrics"]["deployment"]["success"]["k"] = 20
    d["config"]["seed"] = 7  # an edited record no longer matches its hash
    p.write_text(json.dumps(d))
    with pytest.raises(InputError, match="config_hash"):
        report.run(report.ReportConfig(results=root, out=tmp_path / "o"))


def test_cli_report_results(tmp_path):
    root, _ = write_grid(tmp_path)
    res = CliRunner().invoke(app, ["report", "--results", str(root), "--format", "markdown",
                                   "--out", str(tmp_path / "r")])
    assert res.exit_code == 0, res.output
    assert "### Table I: deployment pooled" in res.output and "paper: RCM-ACT" in res.output
    res = CliRunner().invoke(app, ["report", "--results", str(tmp_path / "missing")])
    assert res.exit_code == 2 and "results directory not found" in res.output


def test_docs_tables_are_the_committed_records_rendered(tmp_path):
    """docs/tables/report.md is `make results` over results/: regenerated, never typed."""
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    committed = root / "docs" / "tables" / "report.md"
    has_records = (root / "results").is_dir() and bool(R.record_paths(root / "results"))
    if not has_records:
        assert not committed.exists(), "docs/tables/report.md without records in results/"
        return
    res = report.run(report.ReportConfig(results=root / "results", format="markdown", out=tmp_path,
                                         figures=False))
    assert committed.read_text() == res.text, "docs/tables/report.md is stale: run `make results`"


def test_the_safety_table_pools_contacts_clearance_and_interventions(tmp_path):
    recs = [make_record(tmp_path, f"off{s}", success=9, runtime="rcmact", scenes=s, experiment="safety",
                        contacts=c) for s, c in ((1000, 12), (2000, 8))]
    recs += [make_record(tmp_path, f"on{s}", success=8, runtime="rcmact-safety", scenes=s, experiment="safety",
                         runtime_config={"name": "rcmact", "safety": True}, contacts=0, interventions=iv)
             for s, iv in ((1000, 30), (2000, 50))]
    tables = RR.record_tables(recs)
    off, on = table(tables, "safety-paper")
    assert (off["runtime"], off["full task"].split(" ")[0], off["trials with retina contact"].split(" ")[0]) == \
        ("rcmact", "18/40", "20/40")
    assert off["least clearance mm: median (least)"] == "0.075 (-0.050)"  # 20 of 40 at -0.05, 20 at 0.2
    assert off["interventions / trial"] is None  # the filter was off
    assert (on["trials with retina contact"].split(" ")[0], on["least clearance mm: median (least)"],
            on["interventions / trial"]) == ("0/40", "0.200 (0.200)", "40.0")
    (cmp,) = table(tables, "comparisons-paper")  # the filter on is its own runtime
    assert (cmp["runtime A"], cmp["runtime B"]) == ("rcmact", "rcmact-safety")
    assert not [t for t in tables if t["name"] == "safety-ideal"]


def test_rows_that_each_have_their_own_runtime_pair_with_each_other(tmp_path):
    # Table III: the buffer is both the row and the runtime
    recs = [make_record(tmp_path, f"{b}", row=b, row_id=b, success=k, runtime=b, experiment="table3")
            for b, k in (("m0.6-n3", 1), ("m0.8-n3", 3), ("m0.8-n5", 14))]
    got = {(c["row A"], c["row B"]): c["intervals"] for c in table(RR.record_tables(recs), "comparisons-paper")}
    assert got == {("m0.6-n3", "m0.8-n3"): "overlap: not separable at this sample size",
                   ("m0.6-n3", "m0.8-n5"): "separate", ("m0.8-n3", "m0.8-n5"): "separate"}


def test_the_paper_s_orderings_are_reproduced_reversed_not_separable_or_not_run(tmp_path):
    recs = [make_record(tmp_path, "rcm-act--s0--paper", success=15),
            make_record(tmp_path, "act--s0--paper", row="ACT", row_id="act", success=0),
            make_record(tmp_path, "m0.8-n3", row="m = 0.8, N = 3", row_id="m0.8-n3", experiment="table3", success=2),
            make_record(tmp_path, "m0.6-n3", row="m = 0.6, N = 3", row_id="m0.6-n3", experiment="table3",
                        runtime="m0.6-n3", success=19),
            make_record(tmp_path, "m0.8-n5", row="m = 0.8, N = 5", row_id="m0.8-n5", experiment="table3",
                        runtime="m0.8-n5", success=4)]
    rows = {(r["the paper's claim"], r["runtime"]): r for r in table(RR.record_tables(recs), "orderings-paper")}
    act = rows[("RCM-ACT completes more than ACT", "paper")]
    assert (act["better row"].split()[0], act["other row"].split()[0], act["ours"]) == ("15/20", "0/20", "reproduced")
    assert act["paper's (its 20 trials)"] == "11/20 vs 0/20: separate"
    assert rows[("(0.8, 3) completes more than (0.6, 3)", "each row's own")]["ours"] == "reversed"
    n5 = rows[("(0.8, 3) completes more than (0.8, 5)", "each row's own")]
    assert n5["ours"] == "not separable at this sample size; ours points the other way"
    assert n5["paper's (its 20 trials)"] == "11/20 vs 9/20: not separable at this sample size"
    assert rows[("RCM-ACT completes more than w/o Resample", None)]["ours"] == "not run"
    dev = rows[("RCM-ACT's grasp deviation below ACT's", "offline")]  # equal means: no direction
    assert dev["ours"] == "not separable at this sample size" and dev["better row"].startswith("0.0")
    assert rows[("3 fiducials complete more than 2", None)]["ours"] == "not run"
    # no record of an experiment the paper orders: no table
    other = [make_record(tmp_path, "d", experiment="drift")]
    assert not [t for t in RR.record_tables(other) if t["name"].startswith("orderings")]
