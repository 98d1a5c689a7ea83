"""Policy benchmarks: parameters, inference latency, training throughput, ring localisation.

    python benchmarks/bench_policy.py params
    python benchmarks/bench_policy.py latency [--preset cpu]
    python benchmarks/bench_policy.py throughput [--preset cpu] [--steps 40] [--procs 2]
    python benchmarks/bench_policy.py localise [--steps 1500] [--size 64x48]

`throughput` trains through the real data path (ChunkDataset over memory-mapped caches of
on-disk episodes) and splits the time into data and model; `--procs 2` runs the same
training as two DistributedDataParallel processes (gloo, one thread each, each taking half
of every global batch), the way `torchrun --nproc-per-node 2 -m rcmact_cli train` does. `localise` trains the cpu preset
on 30 synthetic 128x96 stereo episodes whose tool goes to a 1.5 mm dark ring at a random
place, then reports the held-out error of the predicted final target in mm.
Figures go to docs/performance.md (Policy section).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
from policy_helpers import make_episode  # noqa: E402

from rcmact_cli.policy.configuration import PRESETS, preset  # noqa: E402
from rcmact_cli.policy.modeling import ACTModel, count_parameters  # noqa: E402
from rcmact_cli.stages import train as T  # noqa: E402


def params() -> None:
    for name, cfg in PRESETS.items():
        m = ACTModel(cfg, 5, 5, 2)
        bb = sum(p.numel() for p in m.backbone.parameters())
        print(f"{name}: {count_parameters(m) / 1e6:.2f} M parameters (backbone {bb / 1e6:.2f} M), "
              f"image {cfg.image_width}x{cfg.image_height}, chunk {cfg.chunk}")


def latency(name: str) -> None:
    cfg = preset(name)
    torch.manual_seed(0)
    m = ACTModel(cfg, 5, 5, 2).eval()
    q = torch.zeros(1, 5)
    img = torch.zeros(1, 2, cfg.image_height, cfg.image_width, 3, dtype=torch.uint8)
    for threads in (1, torch.get_num_threads()):
        torch.set_num_threads(threads)
        with torch.no_grad():
            for _ in range(5):
                m(q, img)
            ts = []
            for _ in range(30):
                t = time.perf_counter()
                m(q, img)
                ts.append(time.perf_counter() - t)
        print(f"{name}: batch-1 chunk inference {np.median(ts) * 1e3:.1f} ms median "
              f"(p90 {np.percentile(ts, 90) * 1e3:.1f}) with {threads} thread(s)")


def _throughput_rank(rank: int, procs: int, port: int, cfg_kwargs: dict) -> None:
    import os
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(procs),
                      LOCAL_RANK=str(rank))
    T.run(T.TrainConfig(**cfg_kwargs))
    import torch.distributed as dist
    dist.destroy_process_group()


def throughput(name: str, steps: int, procs: int = 1) -> None:
    cfg = preset(name)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        rng = np.random.default_rng(0)
        (tmp / "eps").mkdir()
        for i in range(6):
            make_episode(tmp / "eps" / f"e{i}.h5", rng, f"e{i}", rows=150, hw=(96, 128))
        kwargs = dict(episodes=tmp / "eps", out=tmp / "run", policy=cfg, steps=steps, log_every=steps,
                      eval_every=10 ** 6, checkpoint_every=10 ** 6, val_fraction=0, device="cpu")
        t = time.perf_counter()
        if procs == 1:
            T.run(T.TrainConfig(**kwargs))
        else:
            import socket
            import torch.multiprocessing as mp
            with socket.socket() as s:
                s.bind(("127.0.0.1", 0))
                port = s.getsockname()[1]
            mp.start_processes(_throughput_rank, args=(procs, port, kwargs), nprocs=procs, start_method="spawn")
        wall = time.perf_counter() - t
        import json
        row = [json.loads(ln) for ln in (tmp / "run/metrics.jsonl").read_text().splitlines() if "samples_per_s" in ln][-1]
        print(f"{name}, {procs} process(es): {row['samples_per_s']:.0f} samples/s over {steps} steps of batch "
              f"{cfg.batch_size} (rank 0: data {row['data_s']:.2f} s, model {row['model_s']:.2f} s; "
              f"run incl. cache build {wall:.1f} s)")


def localise(steps: int, size: tuple[int, int]) -> None:
    cfg = preset("cpu", image_width=size[0], image_height=size[1])
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        rng = np.random.default_rng(0)
        (tmp / "eps").mkdir()
        for i in range(36):
            make_episode(tmp / "eps" / f"e{i:02d}.h5", rng, f"e{i:02d}", rows=120, hw=(96, 128), task_start=0,
                         ring_px=3.0)
        files = sorted((tmp / "eps").glob("*.h5"))
        train_dir = tmp / "train"
        train_dir.mkdir()
        for f in files[:30]:
            (train_dir / f.name).symlink_to(f)
        t = time.perf_counter()
        res = T.run(T.TrainConfig(episodes=train_dir, out=tmp / "run", policy=cfg, steps=steps, val_fraction=0,
                                  eval_every=10 ** 6, checkpoint_every=10 ** 6, log_every=100))
        wall = time.perf_counter() - t
        from rcmact_cli.core import formats as F
        from rcmact_cli.policy.runtime import Policy
        pol = Policy.load(tmp / "run/checkpoints/last.pt")
        errs = []
        for f in files[30:]:
            with F.open_h5(f) as h:
                q, a = h[F.S_QPOS][:], h[F.S_ACTION][:]
                ims = {c: h[F.image_key(c)][:] for c in ("left", "right")}
            for t0 in (0, 20, 40):
                pred = pol.predict_chunk(q[t0:t0 + 1], {c: v[t0:t0 + 1] for c, v in ims.items()})[0]
                k = min(cfg.chunk, len(a) - t0) - 1
                errs.append(np.linalg.norm(pred[k, :3] - a[t0 + k, :3]))
        print(f"localise {size[0]}x{size[1]}: {steps} steps in {wall / 60:.1f} min ({res.samples_per_s:.0f} samples/s); "
              f"held-out final-target error {np.mean(errs):.3f} mm mean, {np.max(errs):.3f} mm max "
              f"(ring 1.5 mm, scene 10x8 mm in 128x96 px)")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("what", choices=["params", "latency", "throughput", "localise"])
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--steps", type=int, default=None)
    ap.add_argument("--size", default="64x48")
    ap.add_argument("--procs", type=int, default=1, help="throughput: DDP processes (gloo, 1 thread each)")
    a = ap.parse_args()
    if a.what == "params":
        params()
    elif a.what == "latency":
        latency(a.preset)
    elif a.what == "throughput":
        throughput(a.preset, a.steps or 40, a.procs)
    else:
        w, h = (int(v) for v in a.size.split("x"))
        localise(a.steps or 1500, (w, h))


if __name__ == "__main__":
    main()
