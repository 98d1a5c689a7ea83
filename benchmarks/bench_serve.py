"""Round-trip latency of `rcmact serve` on one machine, against the in-process policy.

One closed-loop pattern as on the rig: `act` at 15 Hz with the stereo frames, the model queried
at 5 Hz (every third call). The same run is timed in one invocation, call by call in turn: in this
process (`Policy.act`) and through a server in its own process (`rcmact serve`, loopback
websocket, msgpack); a call's round trip is from sending the observation to holding the target. Calls
that query the model and calls answered from the action buffer are reported apart; the paper's
budget is 80 ms for inference plus communication.

    python benchmarks/bench_serve.py [--run RUN] [--calls 600] [--threads 1]

Without --run, a run of the recipe (`rcmact train`'s defaults: the `cpu` preset, 96x72 model
input) is trained for one step on synthetic 128x96 episodes (the simulator's frame size): its
weights do not matter for timing. Both sides deploy it with the recipe's runtime (`rcmact`).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from rcmact_cli.io.synthetic import SyntheticSpec, write_synthetic_episode
from rcmact_cli.policy.runtime import Policy
from rcmact_cli.policy.wire import PolicyClient
from rcmact_cli.stages import calibrate, ingest, sync, train
from rcmact_cli.stages.rollout import read_run

W, H = 128, 96  # frames as the simulated rig records them


def make_run(root: Path) -> Path:
    raw = root / "raw"
    raw.mkdir(parents=True)
    for i in range(3):
        write_synthetic_episode(raw / f"ep{i}.h5", np.random.default_rng(i), f"ep{i}",
                                SyntheticSpec(width=W, height=H, duration_s=6.0))
    ingest.run(ingest.IngestConfig(inputs=(raw,), out=root / "ing"))
    sync.run(sync.SyncConfig(episodes=root / "ing", out=root / "syn"))
    calibrate.run(calibrate.CalibrateConfig(episodes=root / "syn", out=root / "cal"))
    train.run(train.TrainConfig(episodes=root / "cal", out=root / "run", steps=1, eval_every=1, threads=1))
    return root / "run"


def observations(n: int, rng: np.random.Generator):
    for k in range(n):
        yield k / 15.0, {"qpos": rng.normal(size=5),
                         "images": {c: rng.integers(0, 255, (H, W, 3), np.uint8) for c in ("left", "right")}}


def timed(acts: dict, n: int) -> dict[str, dict[str, list[float]]]:
    """ms per call of each act(obs, t), the same observation to each in turn (so a change in the
    machine's load hits both alike), split into query calls (every third) and buffer calls."""
    out = {name: {"query": [], "buffer": []} for name in acts}
    for k, (t, obs) in enumerate(observations(n, np.random.default_rng(0))):
        for name, act in acts.items():
            t0 = time.perf_counter()
            act(obs, t)
            out[name]["query" if k % 3 == 0 else "buffer"].append((time.perf_counter() - t0) * 1e3)
    return out


def summary(ms: list[float]) -> str:
    a = np.asarray(ms[3:])  # the first calls warm the caches
    return f"median {np.median(a):6.2f} ms  p99 {np.percentile(a, 99):6.2f} ms  (n={len(a)})"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--run", type=Path)
    ap.add_argument("--calls", type=int, default=600)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    import torch

    torch.set_num_threads(args.threads)
    run = args.run or make_run(Path(tempfile.mkdtemp(prefix="bench_serve_")))
    info = read_run(run)
    fid = {i: p for i, p in info["reference"].items()}

    policy = Policy.load(info["checkpoint"])  # the recipe's runtime (rcmact), as the server's default
    policy.reset(None)
    env = {**os.environ, "OMP_NUM_THREADS": str(args.threads), "COLUMNS": "200"}
    proc = subprocess.Popen([sys.executable, "-m", "rcmact_cli", "serve", str(run), "--port", "0"],
                            stdout=subprocess.PIPE, text=True, env=env)
    try:
        url = proc.stdout.readline().split(" on ")[1].split()[0]
        with PolicyClient(url) as client:
            client.reset(fiducials=fid)
            ms = timed({"in-process": policy.act, "via server": client.act}, args.calls)
    finally:
        proc.terminate()
        proc.wait(30)
    local, remote = ms["in-process"], ms["via server"]
    print(f"run {run}, frames {W}x{H} x2, model input {policy.image_size[0]}x{policy.image_size[1]}, "
          f"torch threads {args.threads}, {args.calls} calls at 15 Hz (query every third)")
    for kind in ("query", "buffer"):
        print(f"{kind:6s} in-process  {summary(local[kind])}")
        print(f"{kind:6s} via server  {summary(remote[kind])}")
        print(f"{kind:6s} server / in-process median: "
              f"{np.median(remote[kind][3:]) / np.median(local[kind][3:]):.2f}x, "
              f"+{np.median(remote[kind][3:]) - np.median(local[kind][3:]):.2f} ms")


if __name__ == "__main__":
    main()
