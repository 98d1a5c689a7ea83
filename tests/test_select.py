"""Select: ranking real offline evaluations of runs trained on different --split folds."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import pytest
from typer.testing import CliRunner

from rcmact_cli.cli import app
from rcmact_cli.core import formats as F
from rcmact_cli.core.errors import InputError
from rcmact_cli.stages import evaluate, select, train
from tests.policy_helpers import TINY, make_episodes

runner = CliRunner()


@pytest.fixture(scope="module")
def folds(tmp_path_factory):
    """Three tiny runs on folds 1-3 of six synthetic episodes, each evaluated offline."""
    tmp = tmp_path_factory.mktemp("select")
    eps = make_episodes(tmp / "eps", n=6, fmt=F.SYNCED_FORMAT)
    runs = []
    for k in (1, 2, 3):
        run = tmp / f"fold{k}"
        train.run(train.TrainConfig(episodes=eps, out=run, policy=TINY, steps=4, split=f"{k}/5",
                                    eval_every=2, val_samples=8))
        evaluate.run(evaluate.EvaluateConfig(run=run, episodes=eps))
        runs.append(run)
    return tmp, eps, runs


def offline(run: Path) -> dict:
    return json.loads((run / "eval" / "offline.json").read_text())


def test_ranks_by_the_held_out_metric_and_writes_the_ranking(folds, tmp_path):
    _, _, runs = folds
    res = select.run(select.SelectConfig(runs=tuple(runs), metric="mse", out=tmp_path / "s.json",
                                         link=tmp_path / "best"))
    values = {str(r): offline(r)["aggregate"]["mse"]["mean"] for r in runs}
    expect = sorted(values, key=lambda r: (values[r], r))
    assert [c["run"] for c in res.candidates] == expect
    assert [c["value"] for c in res.candidates] == [values[r] for r in expect]
    assert str(res.selected) == expect[0]
    saved = json.loads((tmp_path / "s.json").read_text())
    assert saved["format"] == "rcmact-select" and saved["selected"] == expect[0]
    assert saved["rule"]["order"] == ["mse", "mse", "run"]
    assert [c["rank"] for c in saved["candidates"]] == [1, 2, 3]
    assert [c["fold"] for c in saved["candidates"]] == [int(Path(r).name[-1]) for r in expect]
    # provenance: the evaluations read, by hash
    assert {i["sha256"] for i in saved["inputs"]} == {F.sha256_file(r / "eval" / "offline.json") for r in runs}
    # the link points at the selected run
    assert (tmp_path / "best").resolve() == Path(expect[0]).resolve()


def with_grasp_scores(run: Path, dest: Path, dev, missed: int = 0, mse: float = 0.1) -> Path:
    """A copy of a real evaluated run whose offline scores are set by hand."""
    shutil.copytree(run, dest)
    ev = offline(dest)
    ev["checkpoint"]["path"] = str(dest / "checkpoints" / Path(ev["checkpoint"]["path"]).name)
    ev["aggregate"]["grasp_deviation_mm"].update(mean=dev, median=dev)
    ev["aggregate"]["mse"].update(mean=mse)
    ev["n_no_grasp"] = missed
    F.write_json(dest / "eval" / "offline.json", ev)
    return dest


def test_grasp_deviation_ranking_ties_and_missed_grasps(folds, tmp_path):
    _, _, runs = folds
    a = with_grasp_scores(runs[0], tmp_path / "a", 0.20)
    b = with_grasp_scores(runs[1], tmp_path / "b", 0.10, missed=1)  # best score, but missed a grasp
    c = with_grasp_scores(runs[2], tmp_path / "c", 0.20, mse=0.05)  # ties a, lower MSE
    d = with_grasp_scores(runs[2], tmp_path / "d", None, missed=6)  # never closed
    res = select.run(select.SelectConfig(runs=(a, b, c, d), out=tmp_path / "s.json", link=tmp_path / "best"))
    assert [Path(x["run"]).name for x in res.candidates] == ["c", "a", "b", "d"]
    assert res.selected == c and (tmp_path / "best").resolve() == c.resolve()
    assert any("never closed on 1" in n for n in res.notes) and any("never closed on 6" in n for n in res.notes)
    # a second selection replaces the link rather than stacking one inside it
    select.run(select.SelectConfig(runs=(a, b), out=tmp_path / "s2.json", link=tmp_path / "best"))
    assert (tmp_path / "best").resolve() == a.resolve()


def test_runner_up_within_the_standard_error_is_flagged(folds, tmp_path):
    _, _, runs = folds
    a = with_grasp_scores(runs[0], tmp_path / "a", 0.088)
    b = with_grasp_scores(runs[1], tmp_path / "b", 0.089)
    c = with_grasp_scores(runs[2], tmp_path / "c", 0.300)
    for run, sd in ((a, 0.03), (b, 0.03), (c, 0.03)):
        ev = offline(run)
        ev["aggregate"]["grasp_deviation_mm"].update(std=sd, n=6)
        F.write_json(run / "eval" / "offline.json", ev)
    res = select.run(select.SelectConfig(runs=(a, b, c), out=tmp_path / "s.json"))
    by = {Path(x["run"]).name: x for x in res.candidates}
    se = 0.03 / 5 ** 0.5  # population std over 6 episodes -> standard error of the mean
    assert by["a"]["standard_error"] == pytest.approx(se)
    assert by["a"]["within_noise"] is None  # the winner
    assert by["b"]["within_noise"] is True and by["c"]["within_noise"] is False
    assert any("cannot separate" in n and str(b) in n for n in res.notes)
    assert not any("cannot separate" in n and str(c) in n for n in res.notes)
    # the median has no standard error here: nothing is flagged
    med = select.run(select.SelectConfig(runs=(a, b, c), statistic="median", out=tmp_path / "m.json"))
    assert all(x["standard_error"] is None and not x["within_noise"] for x in med.candidates)


def test_other_statistics_and_metrics(folds, tmp_path):
    _, _, runs = folds
    res = select.run(select.SelectConfig(runs=tuple(runs), metric="first_frame_endpoint_mm",
                                         statistic="median", out=tmp_path / "s.json"))
    for c in res.candidates:
        assert c["value"] == offline(Path(c["run"]))["aggregate"]["first_frame_endpoint_mm"]["median"]
    assert all(a["value"] <= b["value"] for a, b in zip(res.candidates, res.candidates[1:]))


def test_refuses_what_cannot_be_compared(folds, tmp_path):
    tmp, eps, runs = folds
    # no offline evaluation
    bare = tmp_path / "bare"
    shutil.copytree(runs[0], bare)
    shutil.rmtree(bare / "eval")
    with pytest.raises(InputError, match="no offline evaluation"):
        select.run(select.SelectConfig(runs=(runs[1], bare), out=tmp_path / "s.json"))
    # evaluated in-sample
    ins = tmp_path / "insample"
    shutil.copytree(runs[0], ins)
    evaluate.run(evaluate.EvaluateConfig(run=ins, episodes=eps, all_episodes=True))
    with pytest.raises(InputError, match="in-sample"):
        select.run(select.SelectConfig(runs=(runs[1], ins), out=tmp_path / "s.json"))
    # the checkpoint was replaced after the evaluation
    stale = tmp_path / "stale"
    shutil.copytree(runs[0], stale)
    ev = offline(stale)
    ev["checkpoint"]["path"] = str(stale / "checkpoints" / "best.pt")
    F.write_json(stale / "eval" / "offline.json", ev)
    with open(stale / "checkpoints" / "best.pt", "ab") as f:
        f.write(b"\0")
    with pytest.raises(InputError, match="changed since"):
        select.run(select.SelectConfig(runs=(runs[1], stale), out=tmp_path / "s.json"))
    # another buffer in the offline replay
    buf = tmp_path / "buf"
    shutil.copytree(runs[0], buf)
    evaluate.run(evaluate.EvaluateConfig(run=buf, episodes=eps, weighting="act", n_chunks=5))
    with pytest.raises(InputError, match="not comparable"):
        select.run(select.SelectConfig(runs=(runs[1], buf), out=tmp_path / "s.json"))
    evaluate.run(evaluate.EvaluateConfig(run=buf, episodes=eps, latent="sample"))  # the buffer, z sampled
    with pytest.raises(InputError, match="latent than .*'sample'"):
        select.run(select.SelectConfig(runs=(runs[1], buf), out=tmp_path / "s.json"))
    # trained from other demonstrations
    other_eps = make_episodes(tmp_path / "other_eps", n=6, seed=5, fmt=F.SYNCED_FORMAT)
    other = tmp_path / "other"
    train.run(train.TrainConfig(episodes=other_eps, out=other, policy=TINY, steps=2, split="1/5",
                                eval_every=2, val_samples=8))
    evaluate.run(evaluate.EvaluateConfig(run=other, episodes=other_eps))
    with pytest.raises(InputError, match="other demonstrations"):
        select.run(select.SelectConfig(runs=(runs[0], other), out=tmp_path / "s.json"))
    # a link path that is a real directory is never replaced
    with pytest.raises(InputError, match="not a symlink"):
        select.run(select.SelectConfig(runs=tuple(runs), out=tmp_path / "s.json", link=tmp_path / "bare"))
    assert (bare / "config.json").is_file()
    # not a training run
    with pytest.raises(InputError, match="run directory not found"):
        select.run(select.SelectConfig(runs=(tmp_path / "nowhere",), out=tmp_path / "s.json"))
    (tmp_path / "plain").mkdir()
    with pytest.raises(InputError, match="no config.json"):
        select.run(select.SelectConfig(runs=(tmp_path / "plain",), out=tmp_path / "s.json"))
    with pytest.raises(InputError, match="--metric"):
        select.SelectConfig(runs=tuple(runs), metric="success")
    with pytest.raises(InputError, match="twice"):
        select.SelectConfig(runs=(runs[0], runs[0]))


def test_recipe_differences_are_noted(folds, tmp_path):
    tmp, eps, runs = folds
    longer = tmp_path / "longer"
    train.run(train.TrainConfig(episodes=eps, out=longer, policy=TINY, steps=6, split="1/5",
                                eval_every=3, val_samples=8))
    evaluate.run(evaluate.EvaluateConfig(run=longer, episodes=eps))
    res = select.run(select.SelectConfig(runs=(runs[0], longer), metric="mse", out=tmp_path / "s.json"))
    assert any("differs" in n and "steps" in n for n in res.notes)
    assert any("same held-out episodes" in n for n in res.notes)
    plain = select.run(select.SelectConfig(runs=tuple(runs), metric="mse", out=tmp_path / "s2.json"))
    assert not [n for n in plain.notes if "cannot separate" not in n]


def test_cli(folds, tmp_path):
    _, _, runs = folds
    cwd = os.getcwd()
    os.chdir(tmp_path)
    try:
        r = runner.invoke(app, ["select", *map(str, runs), "--metric", "mse", "--link", "chosen"])
        assert r.exit_code == 0, r.output
        assert "selected" in r.output and Path("select.json").is_file() and Path("chosen").is_symlink()
        r = runner.invoke(app, ["select", *map(str, runs), "--metric", "mse", "--json", "--out", "x.json"])
        assert r.exit_code == 0, r.output
        assert json.loads(r.output)["selected"] == json.loads(Path("x.json").read_text())["selected"]
        r = runner.invoke(app, ["select", str(tmp_path)])
        assert r.exit_code == 2 and "config.json" in r.output
        r = runner.invoke(app, ["select", str(runs[0]), "--statistic", "max"])
        assert r.exit_code == 2 and "--statistic" in r.output
    finally:
        os.chdir(cwd)


def test_report_shows_the_selection(folds, tmp_path):
    from rcmact_cli.stages import report

    _, _, runs = folds
    sel = select.run(select.SelectConfig(runs=tuple(runs), metric="mse", out=tmp_path / "s.json"))
    res = report.run(report.ReportConfig(runs=tuple(runs), selection=tmp_path / "s.json", figures=False,
                                         format="markdown", out=tmp_path / "rep"))
    table = next(t for t in res.tables if t["name"] == "selection")
    assert [row[1] for row in table["rows"]] == [c["run"] for c in sel.candidates]
    assert str(sel.selected) in table["title"]
    assert "Model selection" in res.text and str(sel.selected) in res.text
    saved = json.loads((tmp_path / "rep" / "report.json").read_text())
    assert F.sha256_file(tmp_path / "s.json") in {i["sha256"] for i in saved["inputs"]}
    (tmp_path / "bad.json").write_text(json.dumps({"format": "rcmact-report"}))
    with pytest.raises(InputError, match="bad.json: format: format is 'rcmact-report', expected 'rcmact-select'"):
        report.run(report.ReportConfig(runs=tuple(runs), selection=tmp_path / "bad.json", figures=False))
    r = runner.invoke(app, ["report", *map(str, runs), "--selection", str(tmp_path / "nope.json"),
                            "--no-figures", "--out", str(tmp_path / "r2")])
    assert r.exit_code == 2 and "nope.json" in r.output
