"""CLI tests of ingest/sync/calibrate: defaults, --json, tables, --help."""

from __future__ import annotations

import json
import os

from typer.testing import CliRunner

from rcmact_cli.cli import app

runner = CliRunner()


def test_default_directories_chain(tmp_path, raw_dir):
    cwd = os.getcwd()
    os.chdir(tmp_path)
    try:
        r = runner.invoke(app, ["ingest", "raw"])
        assert r.exit_code == 0, r.output
        assert "ep000" in r.output
        r = runner.invoke(app, ["sync"])
        assert r.exit_code == 0, r.output
        r = runner.invoke(app, ["calibrate"])
        assert r.exit_code == 0, r.output
        assert "offset mm" in r.output and "C0 = the episodes' /phantom/fiducials_ref" in r.output
        r = runner.invoke(app, ["calibrate", "synced", "--out", "c2", "--json"])
        res = json.loads(r.stdout)
        assert len(res["episodes"]) == 3 and res["episodes"][1]["offset_mm"] > 0
    finally:
        os.chdir(cwd)


def test_help_lists_every_stage():
    r = runner.invoke(app, ["--help"])
    assert r.exit_code == 0
    for cmd in ("ingest", "sync", "calibrate", "train", "evaluate", "select", "failure-classify",
                "simulate", "report", "demo"):
        assert cmd in r.output
    r = runner.invoke(app, ["sync", "--help"])
    assert "--no-resample" in r.output and "--rate" in r.output


def test_the_cli_starts_without_torch():
    """torch is most of the start-up: importing the CLI (every command's --help, the data stages)
    must not load it; the stages that build or run a model import it themselves."""
    import subprocess
    import sys

    code = ("import sys, rcmact_cli.cli; from rcmact_cli.stages import train, rollout, evaluate, serve; "
            "print(sorted(m for m in sys.modules if m == 'torch' or m.startswith('rcmact_cli.policy.modeling')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == "[]"


def test_no_option_help_holds_text_that_rich_markup_would_swallow():
    """`--help` renders through rich, which drops any [word ...] segment as a markup tag."""
    import re

    import typer.main

    def commands(cmd, path=()):
        yield path, cmd
        for name, sub in getattr(cmd, "commands", {}).items():
            yield from commands(sub, path + (name,))

    swallowed = [(" ".join(path), p.name, p.help) for path, cmd in commands(typer.main.get_command(app))
                 for p in cmd.params if re.search(r"\[[^\]]*\]", getattr(p, "help", None) or "")]
    assert len(list(commands(typer.main.get_command(app)))) > 10
    assert not swallowed, swallowed
