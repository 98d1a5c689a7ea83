"""`rcmact train`: real (tiny) torch training on synthetic episodes, resume, splits, DDP, bad input."""

import dataclasses
import json
import os
import socket

import numpy as np
import pytest
import torch
import torch.multiprocessing as mp
from typer.testing import CliRunner

from policy_helpers import TINY, make_episode, make_episodes, seal_episodes
from rcmact_cli.cli import app
from rcmact_cli.core import formats as F
from rcmact_cli.core.errors import InputError
from rcmact_cli.policy.checkpoint import load_checkpoint
from rcmact_cli.policy.runtime import Policy
from rcmact_cli.stages import train as T


def cfg(eps, out, **kw):
    base = dict(episodes=eps, out=out, policy=TINY, steps=12, eval_every=6, checkpoint_every=6, log_every=3,
                threads=1, val_fraction=0.25)
    base.update(kw)
    return T.TrainConfig(**base)


@pytest.fixture(scope="module")
def eps(tmp_path_factory):
    return make_episodes(tmp_path_factory.mktemp("cal"), n=5)


def weights(path):
    return load_checkpoint(path)["model"]


class Stop(Exception):
    """Raised by `interrupted_run` to kill a training mid-way."""


def interrupted_run(config, at: int) -> None:
    """Run a training and kill it when its progress reaches step `at` (the steps after the
    last checkpoint before it are lost), as a crash would."""
    def stop(task, done, total, **_):
        if task == "train" and done == at:
            raise Stop

    with pytest.raises(Stop):
        T.run(config, progress=stop)


def test_train_writes_run_and_learns(eps, tmp_path):
    res = T.run(cfg(eps, tmp_path / "run", steps=60, eval_every=30, checkpoint_every=30,
                    policy=dataclasses.replace(TINY, lr=2e-3)))
    assert res.method == "RCM-ACT" and res.n_train + res.n_val == 5 and res.n_val == 1
    run = tmp_path / "run"
    conf = json.loads((run / "config.json").read_text())
    assert conf["method"] == "RCM-ACT" and conf["total_steps"] == 60 and conf["policy"]["chunk"] == 8
    assert len(conf["episodes"]) == 5 and all(len(e["sha256"]) == 64 for e in conf["episodes"])
    assert conf["episodes"][0]["sha256"] == F.sha256_file(conf["episodes"][0]["path"])
    assert sorted(conf["split"]["train"] + conf["split"]["val"]) == [f"ep_{i:03d}" for i in range(5)]
    rows = [json.loads(ln) for ln in (run / "metrics.jsonl").read_text().splitlines()]
    losses = [r["loss"] for r in rows if "loss" in r]
    assert np.mean(losses[-4:]) < 0.5 * np.mean(losses[:2])  # it learns
    assert any(r.get("val_loss") is not None for r in rows)
    assert all(r["samples_per_s"] > 0 for r in rows if "samples_per_s" in r)
    ck = load_checkpoint(run / "checkpoints" / "best.pt")
    assert ck["rate_hz"] == 15.0 and ck["cameras"] == ["left", "right"] and ck["method"] == "RCM-ACT"
    assert min(ck["stats"]["qpos_std"]) >= 1e-2  # clipped, theta/gripper vary little
    assert not (run / "cache").exists()  # the run's own frame cache goes when the training completes
    T.run(cfg(eps, tmp_path / "run2", steps=2, cache_dir=tmp_path / "frames"))  # a given one stays
    assert list((tmp_path / "frames").glob("*_left_32x24.npy"))  # frames cached once, uint8
    cache = np.load(next((tmp_path / "frames").glob("*_left_32x24.npy")), mmap_mode="r")
    assert cache.dtype == np.uint8 and cache.shape == (40, 24, 32, 3)
    # the runtime loads the run and acts in the robot frame
    pol = Policy.load(run)
    obs = {"qpos": np.array([5.0, 4.0, 6.0, 0.0, 0.0]),
           "images": {"left": np.zeros((48, 64, 3), np.uint8), "right": np.zeros((48, 64, 3), np.uint8)}}
    assert pol.act(obs, 0.0).shape == (5,)


def test_same_seed_same_weights_and_stop_resume_is_exact(eps, tmp_path):
    T.run(cfg(eps, tmp_path / "a"))
    T.run(cfg(eps, tmp_path / "b"))
    wa, wb = weights(tmp_path / "a/checkpoints/last.pt"), weights(tmp_path / "b/checkpoints/last.pt")
    assert all(torch.equal(wa[k], wb[k]) for k in wa)

    interrupted_run(cfg(eps, tmp_path / "c"), at=7)  # after the step-6 checkpoint: steps 7.. are lost
    assert load_checkpoint(tmp_path / "c/checkpoints/last.pt")["step"] == 6
    res = T.run(cfg(eps, tmp_path / "c", resume=True))
    assert res.resumed_from == 6
    wc = weights(tmp_path / "c/checkpoints/last.pt")
    assert all(torch.equal(wa[k], wc[k]) for k in wa), "resumed run differs from the uninterrupted one"
    steps = [json.loads(ln)["step"] for ln in (tmp_path / "c/metrics.jsonl").read_text().splitlines()]
    assert steps == sorted(steps) and len(steps) == len(set((s, i) for i, s in enumerate(steps)))
    # different seed -> different weights
    T.run(cfg(eps, tmp_path / "d", seed=1))
    wd = weights(tmp_path / "d/checkpoints/last.pt")
    assert not all(torch.equal(wa[k], wd[k]) for k in wa)


def test_split_is_seeded_and_recorded(tmp_path):
    eps = make_episodes(tmp_path / "ten", n=10, rows=20)
    T.run(cfg(eps, tmp_path / "s2", split="2/5", steps=2))
    conf = json.loads((tmp_path / "s2/config.json").read_text())["split"]
    assert conf["fold"] == 2 and len(conf["test"]) == 2 and len(conf["test_paths"]) == 2
    assert not set(conf["test"]) & set(conf["train"] + conf["val"])
    folds = [T.split_episodes([f"ep_{i:03d}" for i in range(10)], k, 0.1, 0)[2] for k in range(1, 6)]
    assert sorted(sum(folds, [])) == [f"ep_{i:03d}" for i in range(10)]  # five folds partition the set
    assert folds[1] == conf["test"]
    assert T.split_episodes([f"ep_{i:03d}" for i in range(10)], 2, 0.1, 1)[2] != conf["test"]


def test_split_seed_keeps_the_split_and_changes_the_training(tmp_path):
    eps = make_episodes(tmp_path / "ten", n=10, rows=20)
    runs = {"s0": dict(seed=0), "s1": dict(seed=1), "s1_split0": dict(seed=1, split_seed=0)}
    for name, kw in runs.items():
        T.run(cfg(eps, tmp_path / name, split="2/5", steps=2, **kw))
    split = {n: json.loads((tmp_path / n / "config.json").read_text())["split"] for n in runs}
    weights = {n: load_checkpoint(tmp_path / n / "checkpoints/last.pt")["model"] for n in runs}
    pick = lambda c: (c["train"], c["val"], c["test"], c["seed"])  # noqa: E731
    assert pick(split["s1_split0"]) == pick(split["s0"]) != pick(split["s1"])
    assert any(not torch.equal(weights["s0"][k], weights["s1_split0"][k]) for k in weights["s0"])
    r = CliRunner().invoke(app, ["train", str(eps), "--out", str(tmp_path / "cli"), "--chunk", "8", "--steps", "1",
                                 "--split", "2/5", "--seed", "1", "--split-seed", "0", "--json"])
    assert r.exit_code == 0, r.output
    assert json.loads((tmp_path / "cli/config.json").read_text())["split"]["test"] == split["s0"]["test"]


def test_method_names(tmp_path):
    rng = np.random.default_rng(0)
    for name, fmt, resampled in (("ACT", F.SYNCED_FORMAT, True), ("RCM-ACT w/o resample", F.CALIBRATED_FORMAT, False)):
        d = tmp_path / name.replace(" ", "_").replace("/", "")
        d.mkdir()
        for i in range(2):
            make_episode(d / f"e{i}.h5", rng, f"e{i}", fmt=fmt, resampled=resampled)
        seal_episodes(d, fmt)
        assert T.run(cfg(d, tmp_path / f"run_{d.name}", steps=1, val_fraction=0)).method == name


def test_bad_inputs_give_one_clear_error_and_write_nothing(tmp_path):
    rng = np.random.default_rng(0)
    mixed = tmp_path / "dims"
    mixed.mkdir()
    make_episode(mixed / "a.h5", rng, "a")
    make_episode(mixed / "b.h5", rng, "b", dim=4)
    seal_episodes(mixed)
    with pytest.raises(InputError, match="action dimension"):
        T.run(cfg(mixed, tmp_path / "r1"))
    cams = tmp_path / "cams"
    cams.mkdir()
    make_episode(cams / "a.h5", rng, "a")
    make_episode(cams / "b.h5", rng, "b", cameras=("left",))
    seal_episodes(cams)
    with pytest.raises(InputError, match="camera set"):
        T.run(cfg(cams, tmp_path / "r2"))
    (tmp_path / "empty").mkdir()
    seal_episodes(tmp_path / "empty")
    with pytest.raises(InputError, match="no episode files"):
        T.run(cfg(tmp_path / "empty", tmp_path / "r3"))
    with pytest.raises(InputError, match="longer than every episode"):
        T.run(cfg(make_episodes(tmp_path / "good", n=2), tmp_path / "r4", policy=dataclasses.replace(TINY, chunk=500)))
    with pytest.raises(InputError, match="at least 5 episodes"):
        T.run(cfg(tmp_path / "good", tmp_path / "r5", split="1/5"))
    for r in ("r1", "r2", "r3", "r4", "r5"):
        assert not (tmp_path / r).exists()
    good = tmp_path / "good"
    T.run(cfg(good, tmp_path / "r6", steps=2))
    before = (tmp_path / "r6/checkpoints/last.pt").read_bytes()
    with pytest.raises(InputError, match="already holds a training run"):
        T.run(cfg(good, tmp_path / "r6", steps=2))
    with pytest.raises(InputError, match="different policy config"):
        T.run(cfg(good, tmp_path / "r6", steps=4, resume=True, policy=dataclasses.replace(TINY, chunk=6)))
    assert (tmp_path / "r6/checkpoints/last.pt").read_bytes() == before
    with pytest.raises(InputError, match="no checkpoints/last.pt"):
        T.run(cfg(good, tmp_path / "r7", resume=True))


def test_cli_train_json_and_error_exit(tmp_path):
    eps = make_episodes(tmp_path / "eps", n=2)
    conf = tmp_path / "small.toml"
    conf.write_text('[policy]\nimage_width = 32\nimage_height = 24\ndim_model = 32\nbatch_size = 4\nloss = "l1"\n')
    r = CliRunner().invoke(app, ["train", str(eps), "--out", str(tmp_path / "run"), "--steps", "2",
                                 "--chunk", "8", "--config", str(conf), "--threads", "1", "--json"])
    assert r.exit_code == 0, r.output
    out = json.loads(r.stdout)
    assert out["steps"] == 2 and out["method"] == "RCM-ACT" and out["parameters"] > 0
    policy = json.loads((tmp_path / "run/config.json").read_text())["policy"]
    assert (policy["loss"], policy["dim_model"], policy["image_width"], policy["chunk"]) == ("l1", 32, 32, 8)
    r = CliRunner().invoke(app, ["train", str(tmp_path / "nowhere"), "--out", str(tmp_path / "x")])
    assert r.exit_code == 2 and "directory not found" in r.output
    r = CliRunner().invoke(app, ["train", str(eps), "--out", str(tmp_path / "y"), "--split", "7/5"])
    assert r.exit_code == 2 and "--split" in r.output
    for text, where in (("[policy]\ndropout = 1.5\n", "policy.dropout"), ("stepz = 3\n", "stepz"),
                        ("[policy]\nchunk = \"big\"\n", "policy.chunk"), ("steps = [\n", "not valid TOML")):
        conf.write_text(text)
        r = CliRunner().invoke(app, ["train", str(eps), "--out", str(tmp_path / "z"), "--config", str(conf)])
        assert r.exit_code == 2 and where in r.output and "small.toml" in r.output, r.output
        assert not (tmp_path / "z").exists()
    r = CliRunner().invoke(app, ["train", str(eps), "--out", str(tmp_path / "z"), "--config", str(tmp_path / "no.toml")])
    assert r.exit_code == 2 and "config file not found" in r.output
    assert "--resume" in CliRunner().invoke(app, ["train", "--help"]).output


def _ddp_worker(rank, world, port, eps, out, q):
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world),
                      LOCAL_RANK=str(rank))
    res = T.run(cfg(eps, out, steps=4, device="cpu"))
    import torch.distributed as dist
    w = torch.cat([p.detach().flatten() for p in
                   __import__("rcmact_cli.policy.runtime", fromlist=["x"]).Policy.load(out / "checkpoints/last.pt").model.parameters()])
    q.put((rank, res.steps, float(w.sum())))
    dist.destroy_process_group()


def test_ddp_two_cpu_processes_gloo(eps, tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    procs = [ctx.Process(target=_ddp_worker, args=(r, 2, port, eps, tmp_path / "ddp", q)) for r in range(2)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(120)
    assert all(p.exitcode == 0 for p in procs)
    got = sorted(q.get(timeout=5) for _ in range(2))
    assert [g[1] for g in got] == [4, 4]
    assert load_checkpoint(tmp_path / "ddp/checkpoints/last.pt")["step"] == 4


def test_resume_stays_exact_with_the_scene_shift(eps, tmp_path):
    aug = dataclasses.replace(TINY, image_shift=2, action_mode="relative-xy")
    T.run(cfg(eps, tmp_path / "a", policy=aug, shift_scene="0.126"))

    interrupted_run(cfg(eps, tmp_path / "c", policy=aug, shift_scene="0.126"), at=7)
    T.run(cfg(eps, tmp_path / "c", policy=aug, shift_scene="0.126", resume=True))
    wa, wc = weights(tmp_path / "a/checkpoints/last.pt"), weights(tmp_path / "c/checkpoints/last.pt")
    assert all(torch.equal(wa[k], wc[k]) for k in wa), "resumed run differs from the uninterrupted one"


def test_golden_loss_curve_of_a_fixed_seed_run(eps, tmp_path):
    """Pins the loss of every step of a short seeded training through the keypoint path with the
    recipe's augmentation, so a speed change that alters what training computes shows up here
    (float reassociation moves these by far less than the tolerance).

    Regenerate (only after an intended change to the model, the data or the optimiser) by printing
    the "loss" of every line of the run's metrics.jsonl."""
    pol = dataclasses.replace(TINY, keypoints=4, action_mode="relative-xy", image_shift=2)
    T.run(cfg(eps, tmp_path / "run", steps=10, log_every=1, eval_every=10 ** 6, checkpoint_every=10 ** 6,
              policy=pol, shift_scene="0.126"))
    rows = [json.loads(ln) for ln in (tmp_path / "run/metrics.jsonl").read_text().splitlines()]
    losses = [r["loss"] for r in rows if "loss" in r]
    np.testing.assert_allclose(losses, [3.40589, 2.835395, 2.84492, 2.804477, 3.432353, 2.756184, 2.674397,
                                        2.577662, 2.589258, 2.560969], rtol=1e-4)


def test_index_paired_episodes_train_and_replay_on_the_nominal_clock(tmp_path):
    """`sync --no-resample` on synthetic recordings (each episode's proprio at its own measured
    rate) -> calibrate -> train -> offline replay: one clock, the nominal 60 Hz."""
    from conftest import make_raw_dir
    from rcmact_cli.stages import calibrate, evaluate, ingest, sync

    raw = make_raw_dir(tmp_path, n=3)
    ingest.run(ingest.IngestConfig(inputs=(raw,), out=tmp_path / "ing"))
    sync.run(sync.SyncConfig(episodes=tmp_path / "ing", out=tmp_path / "syn", resample=False,
                             image_size=(32, 24)))
    calibrate.run(calibrate.CalibrateConfig(episodes=tmp_path / "syn", out=tmp_path / "cal"))
    res = T.run(cfg(tmp_path / "cal", tmp_path / "run", steps=2, val_fraction=0.5))
    assert res.method == "RCM-ACT w/o resample"
    assert json.loads((tmp_path / "run" / "config.json").read_text())["rate_hz"] == 60.0
    assert Policy.load(tmp_path / "run" / "checkpoints" / "last.pt").rate_hz == 60.0
    ev = evaluate.run(evaluate.EvaluateConfig(run=tmp_path / "run", episodes=tmp_path / "cal"))
    assert ev.offline["episodes"] and all(e["frames"] > 0 for e in ev.offline["episodes"])


def test_a_finished_run_is_refused_on_resume_and_left_as_it_was(eps, tmp_path):
    """By steps (refused before any frame is cached) and by epochs (the total needs the dataset: the
    frames cached for it are removed with the refusal)."""
    for name, kw in (("steps", dict(steps=4)), ("epochs", dict(steps=None, epochs=1))):
        run = tmp_path / name
        T.run(cfg(eps, run, **kw))
        before = sorted(p.relative_to(run) for p in run.rglob("*"))
        with pytest.raises(InputError, match="nothing to resume"):
            T.run(cfg(eps, run, resume=True, **kw))
        assert sorted(p.relative_to(run) for p in run.rglob("*")) == before and not (run / "cache").exists()
