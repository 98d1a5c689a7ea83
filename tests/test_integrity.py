"""Folders that are complete or absent: every stage killed (SIGKILL) inside its write window.

For each stage and each fault point (core/faults.py: an atomic write's temp file complete but
not renamed, a file just renamed into place, the manifest written but the folder not moved,
the old folder moved aside but the new one not in), the stage runs as the `rcmact` command in
a child process that pauses there and is killed. Then: the output folder is absent (never a
part of one), the next stage refuses it with exit status 2, running the stage again gives the
uninterrupted run's bytes, and no temp file or hidden folder remains. The kill count and the
incomplete folders accepted downstream are printed at the end (`pytest -s`).
"""

from __future__ import annotations

import dataclasses
import json
import os
import pickle
import shutil
import signal
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import h5py
import pytest
import torch
from typer.testing import CliRunner

from conftest import reseal
from rcmact_cli.cli import app
from rcmact_cli.core import formats as F
from rcmact_cli.core.errors import InputError
from rcmact_cli.core.faults import PAUSE_ENV, PAUSE_FILE_ENV
from rcmact_cli.stages import calibrate, evaluate, ingest, rollout, simulate, sync, train
from policy_helpers import TINY

TALLY = {"kills": 0, "accepted_downstream": 0}
POLICY = dataclasses.replace(TINY, chunk=6)
SIM = dict(episodes=2, seed=3, image_width=32, image_height=24, camera_hz=10.0)


def digest(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): F.sha256_file(p) for p in sorted(folder.rglob("*")) if p.is_file()}


def leftovers(folder: Path) -> list[Path]:
    """Hidden build/old folders beside `folder` and temp files inside it."""
    beside = [p for p in folder.parent.iterdir() if p.name.startswith(f".{folder.name}.")]
    return beside + (list(folder.rglob("*.tmp")) if folder.exists() else [])


def kill_at(args: list[str], point: str, tmp: Path) -> None:
    """Run `rcmact ARGS` (or, for a list starting with "-c", that Python code) in a child process,
    SIGKILL it where it pauses at `point`."""
    flag = tmp / f"paused-{point.replace(':', '-')}-{TALLY['kills']}"
    env = {**os.environ, PAUSE_ENV: point, PAUSE_FILE_ENV: str(flag), "MUJOCO_GL": "egl"}
    argv = [sys.executable, *args] if args[0] == "-c" else [sys.executable, "-m", "rcmact_cli", *args]
    proc = subprocess.Popen(argv, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 300
    while not flag.exists():
        if proc.poll() is not None:
            raise AssertionError(f"rcmact {args[0]} ended ({proc.returncode}) before reaching {point}: "
                                 f"{proc.stderr.read().decode()[-400:]}")
        if time.monotonic() > deadline:
            proc.kill()
            raise AssertionError(f"rcmact {args[0]} never reached {point}")
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    proc.stderr.close()
    TALLY["kills"] += 1


def refused(downstream) -> bool:
    """True if the next stage refuses (an InputError, the CLI's exit 2); counts an acceptance."""
    try:
        downstream()
    except InputError:
        return True
    TALLY["accepted_downstream"] += 1
    return False


@pytest.fixture(scope="module")
def chain(tmp_path_factory):
    """The uninterrupted chain every killed stage is compared with."""
    t = tmp_path_factory.mktemp("ref")
    simulate.run(simulate.DemosConfig(out=t / "raw", **SIM))
    ingest.run(ingest.IngestConfig(inputs=(t / "raw",), out=t / "ing", strict=True))
    sync.run(sync.SyncConfig(episodes=t / "ing", out=t / "syn", rate=10.0))
    calibrate.run(calibrate.CalibrateConfig(episodes=t / "syn", out=t / "cal"))
    train.run(train.TrainConfig(episodes=t / "cal", out=t / "run", policy=POLICY, steps=4, eval_every=2,
                                checkpoint_every=2, val_fraction=0, threads=1))
    rollout.run(rollout.RolloutConfig(run=t / "run", out=t / "roll", trials=1, time_limit_s=0.5,
                                      image_size=(32, 24)))
    return t


def stage_cases(t: Path):
    """(name, CLI args for out=Y, in-process rerun into Y, downstream of Y, reference folder)."""
    sim_args = ["--episodes", "2", "--seed", "3", "--image-size", "32x24", "--camera-hz", "10"]
    return [
        ("simulate", lambda y: ["simulate", "demos", *sim_args, "--out", str(y)],
         lambda y: simulate.run(simulate.DemosConfig(out=y, **SIM)),
         lambda y: ingest.run(ingest.IngestConfig(inputs=(y,), out=y.parent / (y.name + "-next"))),
         t / "raw"),
        ("ingest", lambda y: ["ingest", str(t / "raw"), "--strict", "--out", str(y)],
         lambda y: ingest.run(ingest.IngestConfig(inputs=(t / "raw",), out=y, strict=True)),
         lambda y: sync.run(sync.SyncConfig(episodes=y, out=y.parent / (y.name + "-next"), rate=10.0)),
         t / "ing"),
        ("sync", lambda y: ["sync", str(t / "ing"), "--rate", "10", "--out", str(y)],
         lambda y: sync.run(sync.SyncConfig(episodes=t / "ing", out=y, rate=10.0)),
         lambda y: calibrate.run(calibrate.CalibrateConfig(episodes=y, out=y.parent / (y.name + "-next"))),
         t / "syn"),
        ("calibrate", lambda y: ["calibrate", str(t / "syn"), "--out", str(y)],
         lambda y: calibrate.run(calibrate.CalibrateConfig(episodes=t / "syn", out=y)),
         lambda y: train.run(train.TrainConfig(episodes=y, out=y.parent / (y.name + "-next"), policy=POLICY,
                                               steps=1, val_fraction=0, threads=1)),
         t / "cal"),
        ("rollout", lambda y: ["simulate", "rollout", str(t / "run"), "--trials", "1", "--time-limit", "0.5",
                               "--config", str(small_frames(t)), "--out", str(y)],
         lambda y: rollout.run(rollout.RolloutConfig(run=t / "run", out=y, trials=1, time_limit_s=0.5,
                                                     image_size=(32, 24))),
         lambda y: evaluate.run(evaluate.EvaluateConfig(run=t / "run", rollouts=y)),
         t / "roll"),
    ]


def small_frames(t: Path) -> Path:
    """A rollout config file rendering the chain's 32x24 frames."""
    path = t / "small.toml"
    path.write_text("image_size = [32, 24]\n")
    return path


POINTS = ("file:1", "written:2", "manifest", "swap")


@pytest.mark.parametrize("name", ["simulate", "ingest", "sync", "calibrate", "rollout"])
def test_a_killed_stage_leaves_its_folder_complete_or_absent(chain, tmp_path, name):
    _, args, rerun, downstream, reference = next(c for c in stage_cases(chain) if c[0] == name)
    want = digest(reference)
    for point in POINTS:
        y = tmp_path / f"{name}-{point.replace(':', '')}"
        if point == "swap":  # a complete earlier output is being replaced
            rerun(y)
        kill_at(args(y), point, tmp_path)
        assert not y.exists(), f"{name} killed at {point} left {y}"
        assert refused(lambda: downstream(y)), f"{name} killed at {point}: the next stage accepted {y}"
        rerun(y)
        assert digest(y) == want, f"{name} re-run after a kill at {point} differs from the uninterrupted run"
        assert not leftovers(y), leftovers(y)


def test_a_killed_training_is_refused_until_resumed_to_the_same_bytes(chain, tmp_path):
    """The training stage itself (its TINY test model has no CLI flags) in a child process. Its
    atomic writes: 4 frame caches (2 episodes x 2 cameras), config.json, then best.pt and last.pt
    every 2 steps, the manifest last; killed in a cache write, in best.pt's, after last.pt's."""
    ref = chain / "run"
    for point in ("file:2", "file:6", "written:7"):
        run_dir = tmp_path / f"run-{point.replace(':', '')}"
        cfg = train.TrainConfig(episodes=chain / "cal", out=run_dir, policy=POLICY, steps=4, eval_every=2,
                                checkpoint_every=2, val_fraction=0, threads=1)
        code = ("import pickle, sys; from rcmact_cli.stages import train; "
                "train.run(pickle.loads(bytes.fromhex(sys.argv[1])))")
        kill_at(["-c", code, pickle.dumps(cfg).hex()], point, tmp_path)
        assert refused(lambda: evaluate.run(evaluate.EvaluateConfig(run=run_dir, episodes=chain / "cal",
                                                                    all_episodes=True)))
        assert refused(lambda: rollout.run(rollout.RolloutConfig(run=run_dir, out=tmp_path / "r", trials=1)))
        resume = (run_dir / "checkpoints" / "last.pt").is_file()
        train.run(dataclasses.replace(cfg, resume=resume))
        for ck in ("best.pt", "last.pt"):
            assert F.sha256_file(run_dir / "checkpoints" / ck) == F.sha256_file(ref / "checkpoints" / ck), \
                f"{ck} after a kill at {point} and {'--resume' if resume else 'a fresh start'}"
        assert not list(run_dir.rglob("*.tmp"))
        evaluate.run(evaluate.EvaluateConfig(run=run_dir, episodes=chain / "cal", all_episodes=True))


def test_tally(chain):
    """Printed last: kills tried and incomplete folders accepted downstream (target 0)."""
    print(f"\nfault injection: {TALLY['kills']} kills, {TALLY['accepted_downstream']} incomplete folders "
          "accepted downstream")
    assert TALLY["accepted_downstream"] == 0


# --- bad inputs: each refused with exit 2 and one line naming the file and what is wrong --------
BAD = {"tried": 0, "refused": 0}
runner = CliRunner()


def refuses(args: list[str], *expected: str) -> None:
    """`rcmact ARGS` exits 2 with one error line containing every `expected` text."""
    BAD["tried"] += 1
    r = runner.invoke(app, args)
    out = " ".join(r.output.split())
    assert r.exit_code == 2, f"rcmact {' '.join(args)} -> {r.exit_code}: {r.output[-500:]}"
    assert len(r.output.strip().splitlines()) == 1 or out.startswith("error:"), r.output
    for e in expected:
        assert e in out, f"{e!r} not in {out!r}"
    BAD["refused"] += 1


def copy_run(chain: Path, dst: Path) -> Path:
    shutil.copytree(chain / "run", dst, ignore=shutil.ignore_patterns("eval", "report"))
    return dst


def bad_checkpoints(tmp: Path) -> dict[str, tuple[callable, str]]:
    def junk_zip(p):
        with zipfile.ZipFile(p, "w") as z:
            z.writestr("archive/data.pkl", b"not a pickle")

    def wrong_format(p):
        torch.save({"format": "something-else", "format_version": 1}, p)

    return {"text": (lambda p: p.write_text("a checkpoint, honestly\n"), "not a readable checkpoint"),
            "empty": (lambda p: p.write_bytes(b""), "not a readable checkpoint"),
            "junk zip": (junk_zip, "not a readable checkpoint"),
            "truncated": (lambda p: p.write_bytes(p.read_bytes()[:3000]), "not a readable checkpoint"),
            "wrong format": (wrong_format, "format: format is 'something-else', expected 'rcmact-policy'")}


def test_a_checkpoint_that_cannot_load_is_exit_2_everywhere(chain, tmp_path):
    for kind, (spoil, msg) in bad_checkpoints(tmp_path).items():
        run = copy_run(chain, tmp_path / kind.replace(" ", "_"))
        for ck in ("best.pt", "last.pt"):
            spoil(run / "checkpoints" / ck)
        refuses(["evaluate", str(run), "--episodes", str(chain / "cal"), "--all-episodes"],
                "best.pt differs from its SHA-256 in manifest.json")
        reseal(run)
        refuses(["evaluate", str(run), "--episodes", str(chain / "cal"), "--all-episodes"], "best.pt", msg)
        out = tmp_path / f"roll-{run.name}"
        refuses(["simulate", "rollout", str(run), "--trials", "1", "--out", str(out)], "best.pt", msg)
        assert not out.exists()  # no trial is scored: the load failure is the command's error
        refuses(["train", str(chain / "cal"), "--out", str(run), "--resume", "--chunk", "6", "--steps", "6"],
                "last.pt", msg)
    text = bad_checkpoints(tmp_path)["text"][1]
    assert "..." not in text  # torch's message is quoted whole or cut at a word, never mid-word


def test_bad_run_configs_are_exit_2_naming_file_and_key(chain, tmp_path):
    cases = {"list": ([1, 2, 3], "config.json: not a run config: the top level is a JSON list"),
             "policy": (None, "config.json: policy: must be a JSON object, got str"),
             "version": (None, "config.json: format_version: format_version 99 is not supported")}
    for name, (doc, msg) in cases.items():
        run = copy_run(chain, tmp_path / name)
        cfg = json.loads((run / "config.json").read_text())
        if name == "policy":
            cfg["policy"] = "fast please"
        if name == "version":
            cfg["format_version"] = 99
        (run / "config.json").write_text(json.dumps(doc if doc is not None else cfg))
        reseal(run)
        refuses(["evaluate", str(run), "--episodes", str(chain / "cal"), "--all-episodes"], msg)
        refuses(["simulate", "rollout", str(run), "--trials", "1", "--out", str(tmp_path / f"r-{name}")], msg)
        refuses(["report", str(run), "--out", str(tmp_path / f"rep-{name}")], msg)


def test_resuming_a_finished_run_is_refused(chain, tmp_path):
    run = copy_run(chain, tmp_path / "done")
    before = digest(run)
    # the stage itself: the TINY test model has no CLI flags (an InputError is the CLI's exit 2)
    BAD["tried"] += 1
    with pytest.raises(InputError, match="last.pt: step: the run finished at step 4 of 4: nothing to resume"):
        train.run(train.TrainConfig(episodes=chain / "cal", out=run, policy=POLICY, steps=4, resume=True,
                                    val_fraction=0, threads=1))
    BAD["refused"] += 1
    assert digest(run) == before


def test_stale_and_foreign_folders(chain, tmp_path):
    """A re-run replaces its folder whole; a folder that is not the stage's own is refused."""
    out = tmp_path / "ing"
    ingest.run(ingest.IngestConfig(inputs=(chain / "raw",), out=out))
    ingest.run(ingest.IngestConfig(inputs=(chain / "raw" / "ep_000.h5",), out=out))
    assert sorted(p.name for p in out.iterdir()) == ["manifest.json", "phantom.json", "sim-s3-e000.h5"]
    assert len(sync.run(sync.SyncConfig(episodes=out, out=tmp_path / "syn", rate=10.0)).episodes) == 1
    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("keep me")
    refuses(["ingest", str(chain / "raw"), "--out", str(foreign)], "mine: holds files that are not a complete "
            "`rcmact ingest` output; pass --force")
    assert (foreign / "notes.txt").read_text() == "keep me"
    (out / "extra.h5").write_bytes(b"stale")
    refuses(["sync", str(out), "--out", str(tmp_path / "s2")], "extra.h5 is not in manifest.json")


def test_rollouts_of_another_run_are_refused(chain, tmp_path):
    other = copy_run(chain, tmp_path / "other")
    cfg = json.loads((other / "config.json").read_text())
    cfg["train"]["seed"] = 1  # another run (its manifest differs), the same checkpoint bytes
    (other / "config.json").write_text(json.dumps(cfg))
    reseal(other)
    refuses(["evaluate", str(other), "--rollouts", str(chain / "roll")],
            "rollouts.json: run_manifest: rollouts were made from run")
    assert not (other / "eval").exists()


def test_missing_camera_and_c0_problems(chain, tmp_path):
    syn = tmp_path / "syn"
    shutil.copytree(chain / "syn", syn)
    with h5py.File(syn / "sim-s3-e001.h5", "r+") as f:
        del f["observations/images/right"]
    refuses(["calibrate", str(syn), "--out", str(tmp_path / "c1")], "sim-s3-e001.h5 differs from its SHA-256")
    reseal(syn)
    refuses(["calibrate", str(syn), "--out", str(tmp_path / "c1")],
            "sim-s3-e001.h5: /observations/images/right: camera 'right' listed in attr cameras has no frames")
    cal = tmp_path / "cal"
    shutil.copytree(chain / "cal", cal)
    with h5py.File(cal / "sim-s3-e000.h5", "r+") as f:
        del f["observations/images/right"]
    reseal(cal)
    refuses(["evaluate", str(chain / "run"), "--episodes", str(cal), "--all-episodes"],
            "sim-s3-e000.h5: cameras: episode lacks camera(s) ['right']")
    # a phantom.json whose phantom_id is not its geometry's
    ph = tmp_path / "ph"
    shutil.copytree(chain / "syn", ph)
    doc = json.loads((ph / "phantom.json").read_text())
    (ph / "phantom.json").write_text(json.dumps({**doc, "phantom_id": "0123456789ab"}))
    reseal(ph)
    refuses(["calibrate", str(ph), "--out", str(tmp_path / "c2")], "phantom.json: phantom_id: is not the hash")
    # no reference anywhere: C0 is not taken from whichever episode comes first
    bare = tmp_path / "bare"
    shutil.copytree(chain / "syn", bare)
    (bare / "phantom.json").unlink()
    for p in bare.glob("*.h5"):
        with h5py.File(p, "r+") as f:
            del f[F.PHANTOM_REF]
    reseal(bare)
    refuses(["calibrate", str(bare), "--out", str(tmp_path / "c3")], "no C0 reference", "--reference-episode")
    calibrate.run(calibrate.CalibrateConfig(episodes=bare, out=tmp_path / "c3", reference_episode="sim-s3-e001"))
    # episodes calibrated against another C0 than the run's training data
    refuses(["evaluate", str(chain / "run"), "--episodes", str(tmp_path / "c3"), "--all-episodes"],
            "c0: calibrated against another C0")


def test_bad_input_tally():
    print(f"\nbad inputs: {BAD['refused']} of {BAD['tried']} refused with exit 2")
    assert BAD["refused"] == BAD["tried"] > 0
