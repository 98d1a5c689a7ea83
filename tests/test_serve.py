"""serve: the policy over a websocket gives the in-process rollout's trials; protocol errors; CLI."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

import h5py
import numpy as np
import pytest
from typer.testing import CliRunner

from rcmact_cli.cli import app
from rcmact_cli.core import formats as F
from rcmact_cli.core.errors import InputError
from rcmact_cli.policy import wire as W
from rcmact_cli.policy.runtime import RUNTIMES
from rcmact_cli.stages import rollout, serve
from tests.test_evaluate import chain  # noqa: F401 - the fixture: sim demos -> data stages -> tiny run

ROLL = dict(trials=2, time_limit_s=1.5, image_size=(32, 24))


@pytest.fixture
def server(chain):  # noqa: F811
    """`rcmact serve` of the chain's run on a free port, in a thread; yields its URL."""
    srv = serve.make_server(serve.ServeConfig(run=chain / "run", port=0))
    thread = threading.Thread(target=srv.serve_forever, daemon=True)
    thread.start()
    host, port = srv.socket.getsockname()[:2]
    yield f"ws://{host}:{port}"
    srv.shutdown()
    thread.join(10)


def test_rollout_through_server_equals_in_process(chain, server):  # noqa: F811
    local = rollout.run(rollout.RolloutConfig(run=chain / "run", out=chain / "local", **ROLL))
    remote = rollout.run(rollout.RolloutConfig(run=chain / "run", out=chain / "remote", server=server, **ROLL))
    assert not any(t["crashed"] for t in local.trials + remote.trials), remote.trials
    for a, b in zip(local.trials, remote.trials):
        assert a["seed"] == b["seed"] and a["outcome"] == b["outcome"]
        np.testing.assert_array_equal(a["calibration"]["R"], b["calibration"]["R"])
        assert a["calibration"]["fre_rms_mm"] == b["calibration"]["fre_rms_mm"]
        with h5py.File(chain / "local" / a["file"]) as fa, h5py.File(chain / "remote" / b["file"]) as fb:
            qa, qb = fa[f"{F.COMMAND}/{F.Q}"][()], fb[f"{F.COMMAND}/{F.Q}"][()]
            assert len(qa) > 20 and np.ptp(qa[:, :3], axis=0).max() > 0  # the policy moved the tool
            np.testing.assert_array_equal(qa, qb)  # every target the same, bit for bit
            np.testing.assert_array_equal(fa["truth/tip"][()], fb["truth/tip"][()])


def test_a_sampled_latent_through_the_server_equals_in_process(chain):  # noqa: F811
    sample = dataclasses.replace(RUNTIMES["rcmact"], latent="sample")
    srv = serve.make_server(serve.ServeConfig(run=chain / "run", port=0, runtime=sample))
    thread = threading.Thread(target=srv.serve_forever, daemon=True)
    thread.start()
    host, port = srv.socket.getsockname()[:2]
    url = f"ws://{host}:{port}"
    try:
        runs = {name: rollout.run(rollout.RolloutConfig(run=chain / "run", out=chain / f"latent-{name}", **opts, **ROLL))
                for name, opts in (("local", {"runtime": sample}), ("remote", {"runtime": sample, "server": url}),
                                   ("zero", {}))}
        with pytest.raises(InputError, match="latent 'sample' .here 'zero'."):
            rollout.run(rollout.RolloutConfig(run=chain / "run", out=chain / "x", server=url, **ROLL))
        with W.PolicyClient(url) as c:
            assert c.hello["runtime"]["latent"] == "sample"
            with pytest.raises(InputError, match="reset.seed must be an integer"):
                c.request({"type": W.RESET, "transform": {"R": np.eye(3), "d": np.zeros(3)}, "seed": "s"})
    finally:
        srv.shutdown()
        thread.join(10)
    index = json.loads((chain / "latent-local" / "rollouts.json").read_text())
    assert index["runtime"] == "rcmact (latent sample)" and index["config"]["runtime"]["latent"] == "sample"
    moved = False
    for a, b, z in zip(*(runs[n].trials for n in ("local", "remote", "zero"))):
        assert not (a["crashed"] or b["crashed"]), b
        assert a["seed"] == b["seed"] and a["outcome"] == b["outcome"]
        with h5py.File(chain / "latent-local" / a["file"]) as fa, h5py.File(chain / "latent-remote" / b["file"]) as fb, \
                h5py.File(chain / "latent-zero" / z["file"]) as fz:
            qa, qb, qz = (f[f"{F.COMMAND}/{F.Q}"][()] for f in (fa, fb, fz))
            np.testing.assert_array_equal(qa, qb)  # the trial's seed reached the server: the same draws
            np.testing.assert_array_equal(fa["truth/tip"][()], fb["truth/tip"][()])
            moved |= qa.shape != qz.shape or not np.array_equal(qa, qz)
    assert moved  # the sampled latent changed what was sent


def test_protocol_hello_and_errors(chain, server):  # noqa: F811
    with W.PolicyClient(server) as c:
        h = c.hello
        assert h["cameras"] == ["left", "right"] and h["calibrated"] and h["state_dim"] == 5
        assert h["reference"]["p"].shape == (3, 3) and h["runtime"]["query_hz"] == 5.0
        obs = {"qpos": np.zeros(5), "images": {cam: np.zeros((24, 32, 3), np.uint8) for cam in h["cameras"]}}
        with pytest.raises(InputError, match="send 'reset'"):
            c.act(obs, 0.0)
        with pytest.raises(InputError, match="fiducial touches"):
            c.reset()
        with pytest.raises(InputError, match="unknown message type 'nope'"):
            c.request({"type": "nope"})
        touches = {int(i): p for i, p in zip(h["reference"]["ids"], h["reference"]["p"])}
        calib = c.reset(fiducials=touches)  # touches at the reference: the identity
        np.testing.assert_allclose(calib["R"], np.eye(3), atol=1e-9)
        with pytest.raises(InputError, match="missing field 't'"):
            c.request({"type": W.ACT})
        with pytest.raises(InputError, match="qpos must have shape"):
            c.act({**obs, "qpos": np.zeros(3)}, 0.0)
        with pytest.raises(InputError, match="lacks camera"):
            c.act({**obs, "images": {"left": obs["images"]["left"]}}, 0.0)
        first = c.act(obs, 0.0)  # still serving after every error
        assert first.shape == (5,) and np.isfinite(first).all()
        reply = c.request({"type": W.ACT, "t": 1 / 15, **obs})
        assert reply["type"] == W.ACTION and reply["queried"] is False
        c._ws.send("not msgpack")  # a text frame
        assert W.unpack(c._ws.recv(timeout=10))["type"] == W.ERROR


def test_pack_round_trips_arrays():
    msg = {"type": "x", "a": np.arange(12, dtype=np.float32).reshape(3, 4), "b": np.uint8(7),
           "nested": {"c": np.zeros((2, 2, 3), np.uint8)}, "s": "text"}
    back = W.unpack(W.pack(msg))
    np.testing.assert_array_equal(back["a"], msg["a"])
    assert back["a"].dtype == np.float32 and back["b"] == 7 and back["nested"]["c"].shape == (2, 2, 3)
    with pytest.raises(ValueError, match="'type'"):
        W.unpack(W.pack([1, 2]))


def test_rollout_refuses_a_mismatched_or_missing_server(chain, server):  # noqa: F811
    faster = dataclasses.replace(RUNTIMES["rcmact"], query_hz=10.0)
    with pytest.raises(InputError, match="query_hz 5.0 .here 10.0."):
        rollout.run(rollout.RolloutConfig(run=chain / "run", out=chain / "x", server=server,
                                          runtime=faster, **ROLL))
    with pytest.raises(InputError, match="--server: cannot reach"):
        rollout.run(rollout.RolloutConfig(run=chain / "run", out=chain / "x", server="ws://127.0.0.1:9", **ROLL))


def test_cli_serve(chain):  # noqa: F811
    runner = CliRunner()
    r = runner.invoke(app, ["serve", str(chain / "missing")])
    assert r.exit_code == 2 and "run directory not found" in r.output
    r = runner.invoke(app, ["serve", str(chain / "run"), "--port", "70000"])
    assert r.exit_code == 2 and "--port" in r.output
    r = runner.invoke(app, ["simulate", "rollout", str(chain / "run"), "--server", "ws://127.0.0.1:9"])
    assert r.exit_code == 2 and "--server" in r.output
    # the real command in its own process: it prints its URL, answers hello, stops on Ctrl-C
    # SIGINT at its default in the child: a test run started in the background (`make test &`)
    # ignores it, the child would inherit that, and Python leaves an ignored SIGINT ignored.
    proc = subprocess.Popen([sys.executable, "-m", "rcmact_cli", "serve", str(chain / "run"), "--port", "0"],
                            stdout=subprocess.PIPE, text=True, env={**os.environ, "COLUMNS": "200"},
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        line = proc.stdout.readline()
        assert line.startswith("serving") and "ws://127.0.0.1:" in line, line
        with W.PolicyClient(line.split(" on ")[1].split()[0]) as c:
            assert c.hello["checkpoint"]["path"].endswith("best.pt")
    finally:
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=60)
    assert proc.returncode == 0 and "stopped" in out
