"""report: Table I, ablations, calibration figures; every format carries the same numbers."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

import h5py
import numpy as np
import pytest
from typer.testing import CliRunner

from rcmact_cli.cli import app
from rcmact_cli.core import formats as F
from rcmact_cli.core.errors import ConfigError, InputError
from rcmact_cli.report.formats import cell
from rcmact_cli.stages import calibrate
from rcmact_cli.stages.report import ReportConfig, run
from report_helpers import add_deployment, calibrated_dir, make_run

RCM_OFF = dict(mse=0.014988, dev=0.686, dev_xy=0.12, dev_z=0.675, latency=17.5)
RCM_DEP = dict(grasp=11, reach=15, success=11, n=20, median=18.6, q1=17.4, q3=20.1)


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("report")
    cal3 = calibrated_dir(root, n_episodes=4, fiducials=3)
    cal2 = calibrate.run(calibrate.CalibrateConfig(episodes=root / "synced", out=root / "calibrated2",
                                                   fiducials=2)).out
    r = {
        "act": make_run(root, "act", method="ACT", episodes_dir=root / "synced", fiducials=None,
                        offline=dict(mse=0.019876, dev=1.182, dev_xy=0.5, dev_z=1.0, latency=48.5),
                        deployment=dict(grasp=2, reach=5, success=0, n=20)),
        "rcm": make_run(root, "rcm", episodes_dir=cal3, offline=RCM_OFF, deployment=RCM_DEP),
        "fid2": make_run(root, "fid2", episodes_dir=cal2, fiducials=2,
                         offline=dict(mse=0.016, dev=0.987, dev_xy=0.3, dev_z=0.9, latency=20.0),
                         deployment=dict(grasp=6, reach=9, success=5, n=20, median=19.0, q1=18.0, q3=21.0)),
        "m06": make_run(root, "m06", episodes_dir=cal3, buffer=("exp", 0.6, 3),
                        offline=dict(mse=0.015, dev=0.842, dev_xy=0.2, dev_z=0.8, latency=31.25),
                        deployment=dict(grasp=8, reach=10, success=7, n=20, median=19.5, q1=18.5, q3=20.5)),
        "c60": make_run(root, "c60", episodes_dir=cal3, chunk=60,
                        offline=dict(mse=0.017, dev=0.6, dev_xy=0.2, dev_z=0.55, latency=40.0),
                        deployment=dict(grasp=9, reach=12, success=8, n=20, median=20.0, q1=19.0, q3=22.0)),
        "offline_only": make_run(root, "offline_only", episodes_dir=cal3, offline=RCM_OFF),
        "deploy_only": make_run(root, "deploy_only", episodes_dir=cal3, deployment=RCM_DEP),
    }
    r["root"] = root
    return r


def table(res, name):
    return next(t for t in res.tables if t["name"] == name)


def row(t, label):
    return next(r for r in t["rows"] if r[0] == label or r[1] == label)


def test_table1_rows_carry_the_eval_numbers(runs, tmp_path):
    res = run(ReportConfig(runs=(runs["act"], runs["rcm"]), out=tmp_path, figures=False))
    t = table(res, "table1")
    assert [r[0] for r in t["rows"]] == ["ACT", "RCM-ACT"]
    assert row(t, "RCM-ACT")[2:] == ["continuous exp m0.8 N3", "11/20", "15/20", "11/20", 0.014988, 0.686, 0.12, 0.675, 17.5,
                                     18.6, "17.4-20.1"]
    assert row(t, "ACT")[5] == "0/20" and row(t, "ACT")[11] is None  # no successes: no time
    assert {t["name"] for t in res.tables} == {"table1", "calibration"}  # nothing to ablate


def test_one_row_per_deployment_named_by_its_runtime(runs, tmp_path):
    """A run scored under two runtimes gets a Table I row for each, named by the preset the
    rollouts recorded, or by a compact summary of the settings where they named none."""
    two = make_run(runs["root"], "two", episodes_dir=runs["root"] / "calibrated3", offline=RCM_OFF,
                   deployment=dict(grasp=6, reach=9, success=4, n=20))
    add_deployment(two, runs["root"] / "binary15", dict(grasp=15, reach=16, success=14, n=20),
                   {"weighting": "act", "m": 0.8, "n_chunks": 15},
                   runtime={"runtime": "rcmact", "gripper": "binary", "weighting": "act", "m": 0.8,
                            "n_chunks": 15})
    add_deployment(two, runs["root"] / "unnamed", dict(grasp=1, reach=2, success=0, n=20),
                   {"weighting": "none", "m": 0.8, "n_chunks": 1},
                   runtime={"gripper": "binary", "weighting": "none", "m": 0.8, "n_chunks": 1})
    res = run(ReportConfig(runs=(two,), out=tmp_path, figures=False, format="markdown"))
    rows = table(res, "table1")["rows"]
    assert [(r[1], r[2], r[5]) for r in rows] == [("two", "rcmact", "14/20"),
                                                  ("two", "continuous exp m0.8 N3", "4/20"),
                                                  ("two", "binary none m0.8 N1", "0/20")]
    assert all(r[6] == 0.014988 for r in rows)  # the run's offline numbers on each of its rows
    assert "| rcmact |" in res.text
    buf = table(res, "buffer")["rows"]
    assert ["act", 0.8, 15, "RCM-ACT [rcmact]", None, None, "14/20"] in buf


def test_missing_eval_file_shows_a_dash(runs, tmp_path):
    res = run(ReportConfig(runs=(runs["rcm"], runs["deploy_only"]), out=tmp_path, figures=False,
                           format="markdown"))
    r = row(table(res, "table1"), "deploy_only")
    assert r[3] == "11/20" and r[6] is None
    line = next(ln for ln in res.text.splitlines() if "| deploy_only |" in ln)
    assert "| – |" in line


def test_ablations_appear_when_runs_differ(runs, tmp_path):
    res = run(ReportConfig(runs=(runs["rcm"], runs["fid2"], runs["m06"], runs["c60"]), out=tmp_path))
    names = {t["name"] for t in res.tables}
    assert {"fiducials", "buffer", "chunk"} <= names
    fid = table(res, "fiducials")
    assert [r[0] for r in fid["rows"]] == [2, 3, 3, 3]
    two, three = fid["rows"][0], fid["rows"][1]
    # With two fiducials in the fit the third is held out: its residual is what grows.
    assert two[3] > three[3] and two[5] == "5/20"
    buf = table(res, "buffer")
    assert sorted({(r[1], r[2]) for r in buf["rows"]}) == [(0.6, 3), (0.8, 3)]
    ch = table(res, "chunk")
    assert [r[0] for r in ch["rows"]] == [60, 90, 90, 90] and ch["rows"][0][5] == 0.4
    pngs = {p.name for p in res.figures}
    assert pngs == {"calibration_offsets.png", "fiducial_residuals.png", "grasp_keyframes.png",
                    "chunk_sensitivity.png"}
    for p in res.figures:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 5000


def test_buffer_ablation_keeps_offline_and_deployment_buffers_apart(runs, tmp_path):
    """A run evaluated offline with one buffer and deployed with another gets a row for each,
    so no success count stands beside a buffer it was not measured with."""
    both = make_run(runs["root"], "act15", episodes_dir=runs["root"] / "calibrated3",
                    deploy_buffer=("act", 0.8, 15), offline=RCM_OFF,
                    deployment=dict(grasp=19, reach=10, success=9, n=20))
    res = run(ReportConfig(runs=(runs["rcm"], both), out=tmp_path, figures=False))
    rows = table(res, "buffer")["rows"]
    assert [r for r in rows if r[3] == "RCM-ACT (act15)"] == [
        ["exp", 0.8, 3, "RCM-ACT (act15)", 0.686, 17.5, None],
        ["act", 0.8, 15, "RCM-ACT (act15)", None, None, "9/20"]]
    assert ["exp", 0.8, 3, "RCM-ACT (rcm)", 0.686, 17.5, "11/20"] in rows


def test_calibration_numbers_come_from_the_calibrated_episodes(runs, tmp_path):
    res = run(ReportConfig(runs=(runs["rcm"],), out=tmp_path, figures=False))
    r = table(res, "calibration")["rows"][0]
    cfg = json.loads((runs["rcm"] / "config.json").read_text())
    offsets, keyframes = [], []
    for e in cfg["episodes"]:
        with h5py.File(e["path"]) as f:
            offsets.append(np.linalg.norm(f["calibration/d"][()]))
            a = f["action"][()]
            keyframes.append(a[np.flatnonzero(a[:, 4] > 0.5)[0], :3])
    kf = np.array(keyframes)
    assert r[1] == 4 and r[2] == round(float(np.median(offsets)), 3) and r[3] == round(max(offsets), 3)
    assert r[10] == 4
    assert r[12] == round(float((kf[:, 2] - kf[:, 2].mean()).std()), 3)
    assert r[8] is not None  # leave-one-out read from the calibrate stage's calibration.json


def _parse_markdown(text):
    tables, rows = [], None
    for ln in text.splitlines():
        if ln.startswith("### "):
            rows = []
            tables.append(rows)
        elif ln.startswith("|---"):
            continue
        elif ln.startswith("| ") and rows is not None:
            rows.append([c.replace("\\|", "|") for c in ln[2:-2].split(" | ")])
    return [t[1:] for t in tables]


def _parse_csv(text):
    tables = []
    for block in text.strip().split("\n\n"):
        lines = [ln for ln in block.splitlines() if not ln.startswith("# ")]
        tables.append(list(csv.reader(io.StringIO("\n".join(lines))))[1:])
    return tables


def _parse_latex(text):
    tables, rows, hlines = [], None, 0
    for ln in text.splitlines():
        if ln.startswith(r"\begin{tabular}"):
            rows, hlines = [], 0
            tables.append(rows)
        elif ln.startswith(r"\hline"):
            hlines += 1
        elif rows is not None and ln.endswith(r"\\") and hlines == 1:
            rows.append([c.strip() for c in ln[:-2].split(" & ")])
        elif ln.startswith(r"\end{tabular}"):
            rows = None
    return tables  # the header row ends with \\ \hline, so it is not collected


def test_every_format_carries_the_same_numbers(runs, tmp_path):
    sel = (runs["act"], runs["rcm"], runs["fid2"], runs["m06"], runs["c60"])
    texts = {fmt: run(ReportConfig(runs=sel, format=fmt, out=tmp_path / fmt, figures=False)).text
             for fmt in ("markdown", "csv", "latex", "json")}
    ref = json.loads(texts["json"])["tables"]
    parsed = {"markdown": _parse_markdown(texts["markdown"]), "csv": _parse_csv(texts["csv"]),
              "latex": _parse_latex(texts["latex"])}
    n_numbers = 0
    for fmt, tables in parsed.items():
        assert len(tables) == len(ref), fmt
        for t, got in zip(ref, tables):
            assert len(got) == len(t["rows"]), (fmt, t["name"])
            for want_row, got_row in zip(t["rows"], got):
                assert len(got_row) == len(want_row), (fmt, got_row)
                for want, g in zip(want_row, got_row):
                    if want is None:
                        assert g in ("–", "", "-"), (fmt, g)
                    elif isinstance(want, (int, float)) and not isinstance(want, bool):
                        assert float(g) == want, (fmt, t["name"], g, want)
                        n_numbers += 1
                    else:
                        assert g == cell(want), (fmt, g, want)
    assert n_numbers > 100
    assert (tmp_path / "markdown" / "report.md").read_text() == texts["markdown"]
    assert (tmp_path / "latex" / "report.tex").is_file() and (tmp_path / "csv" / "report.csv").is_file()


def test_same_inputs_give_identical_files(runs, tmp_path):
    sel = (runs["rcm"], runs["c60"])
    for _ in range(2):
        res = run(ReportConfig(runs=sel, out=tmp_path / "a", format="csv"))
        snap = {p.name: p.read_bytes() for p in sorted((tmp_path / "a").iterdir())}
        if _ == 0:
            first = snap
    assert snap == first and "chunk_sensitivity.png" in snap
    doc = json.loads(snap["report.json"])
    assert doc["format"] == "rcmact-report" and doc["stage"] == "report"
    assert {Path(i["path"]).name for i in doc["inputs"]} == {"config.json", "offline.json",
                                                        "deploy-rcm_rollouts.json",
                                                        "deploy-c60_rollouts.json"}


def test_failure_modes_table_from_failures_json(runs, tmp_path):
    dep = json.loads((runs["rcm"] / "eval" / "deploy-rcm_rollouts.json").read_text())
    F.write_json(Path(dep["rollouts"]) / "failures.json", {
        "format": "rcmact-failures", "format_version": 1, "n_trials": 20, "n_failed": 9,
        "counts": {"success": 11, "grasp_slippage": 5, "lateral_misreach": 3, "post_grasp_drop": 1,
                   "other": 0}, "confusion": {"agreement": 0.95}})
    try:
        res = run(ReportConfig(runs=(runs["rcm"],), out=tmp_path, figures=False))
        assert table(res, "failures")["rows"] == [["RCM-ACT", "9/20", 5, 3, 1, 0, 0.95]]
    finally:
        (Path(dep["rollouts"]) / "failures.json").unlink()


def test_bad_input(runs, tmp_path):
    with pytest.raises(InputError, match="run directory not found"):
        run(ReportConfig(runs=(tmp_path / "nope",)))
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="no config.json"):
        run(ReportConfig(runs=(tmp_path / "empty",)))
    bare = make_run(tmp_path, "bare")
    with pytest.raises(InputError, match="no evaluation results"):
        run(ReportConfig(runs=(bare,)))
    with pytest.raises(InputError, match="no evaluation in common"):
        run(ReportConfig(runs=(runs["offline_only"], runs["deploy_only"]), out=tmp_path / "x"))
    broken = make_run(tmp_path, "broken", offline=RCM_OFF)
    (broken / "eval" / "offline.json").write_text(json.dumps({"format": "something-else"}))
    with pytest.raises(InputError, match="expected 'rcmact-eval-offline'"):
        run(ReportConfig(runs=(broken,)))
    with pytest.raises(ConfigError, match="format"):
        ReportConfig(runs=(runs["rcm"],), format="xlsx")
    with pytest.raises(ConfigError, match="twice"):
        ReportConfig(runs=(runs["rcm"], runs["rcm"]))


def test_cli(runs, tmp_path):
    runner = CliRunner()
    r = runner.invoke(app, ["report", str(runs["act"]), str(runs["rcm"]), "--out", str(tmp_path / "t")])
    assert r.exit_code == 0, r.output
    assert "Table I" in r.stdout and "ACT" in r.stdout and (tmp_path / "t" / "grasp_keyframes.png").is_file()
    r = runner.invoke(app, ["report", str(runs["rcm"]), "--format", "markdown", "--out", str(tmp_path / "m"),
                            "--no-figures"])
    assert r.exit_code == 0 and "| RCM-ACT | rcm | continuous exp m0.8 N3 | 11/20 |" in r.stdout
    assert not (tmp_path / "m" / "grasp_keyframes.png").exists()
    r = runner.invoke(app, ["report", str(runs["rcm"]), "--json", "--out", str(tmp_path / "j")])
    assert r.exit_code == 0 and json.loads(r.stdout)["tables"][0]["rows"][0][3] == "11/20"
    r = runner.invoke(app, ["report", str(runs["offline_only"]), str(runs["deploy_only"])])
    assert r.exit_code == 2 and "no evaluation in common" in r.output
    assert len(r.output.strip().splitlines()) == 1


def test_piped_output_gets_a_page_wide_enough_for_table_i(monkeypatch):
    """Logged or piped output is not squeezed to rich's 80 columns, where Table I's numbers
    break across lines; a terminal or COLUMNS keeps rich's own width."""
    from rich.console import Console

    from rcmact_cli import console as C

    class Tty(io.StringIO):
        def isatty(self) -> bool:
            return True

    monkeypatch.delenv("COLUMNS", raising=False)
    assert C._width(io.StringIO()) == C.LOG_WIDTH
    assert C._width(Tty()) is None
    monkeypatch.setenv("COLUMNS", "100")
    assert C._width(io.StringIO()) is None
    header = ["Method", "run", "grasp", "reach", "full-task", "MSE", "grasp dev mm", "dev xy mm",
              "dev z mm", "latency frames", "completion s", "IQR s"]
    row = ["RCM-ACT", "rcm-act", "9/20", "9/20", "9/20", 0.081, 0.658, 0.328, 0.558, 12.4, 18.0, 1.7]
    out = io.StringIO()
    Console(file=out, width=C.LOG_WIDTH).print(C.table("Table I", header, [row]))
    text = out.getvalue()
    for v in ("0.658", "0.328", "0.558", "12.400", "latency frames", "completion s"):
        assert v in text
    squeezed = io.StringIO()
    Console(file=squeezed, width=80).print(C.table("Table I", header, [row]))
    assert "0.658" not in squeezed.getvalue()  # what the wide page prevents
