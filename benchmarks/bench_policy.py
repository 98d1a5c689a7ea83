"""Policy benchmarks: parameters, inference latency, training throughput, ring localisation.

    python benchmarks/bench_policy.py params
    python benchmarks/bench_policy.py latency [--preset cpu]
    python benchmarks/bench_policy.py throughput [--preset cpu] [--steps 40] [--procs 2]
    python benchmarks/bench_policy.py share [--steps 60] [--calls 300]
    python benchmarks/bench_policy.py curve --save FILE | --against FILE [--steps 100]
    python benchmarks/bench_policy.py localise [--steps 1500] [--size 64x48]

`throughput` trains through the real data path (ChunkDataset over memory-mapped caches of
on-disk episodes) and splits the time into data and model; `--procs 2` runs the same
training as two DistributedDataParallel processes (gloo, one thread each, each taking half
of every global batch), the way `torchrun --nproc-per-node 2 -m rcmact_cli train` does. `localise` trains the cpu preset
on 30 synthetic 128x96 stereo episodes whose tool goes to a 1.5 mm dark ring at a random
place, then reports the held-out error of the predicted final target in mm.
`share` states one-thread training throughput of the cpu preset at the recipe's configuration
(chunk 90, relative-xy targets, image shift 3, scene shift 0.126 mm/px: `rcmact train`'s defaults) and
batch-1 chunk latency as a share of this machine's fp32 matmul peak, measured in the same run:
the model's FLOPs come from torch.utils.flop_counter, and the peak is the GFLOP/s of the very
matrix products the step does (every mm/addmm/bmm at its own shape, each convolution as its
im2col GEMM, attention as its batched products), replayed back to back with torch.mm/bmm and
nothing else. Every training step (the real `train.run`, data path included, timed through its
progress callback) and every batch-1 chunk is followed by one replay of its own products, so
share of peak = replay time / step time is taken pair by pair under the same background load;
it is reported as median (p10-p90) over the pairs, in wall time and in thread CPU time (which
leaves out the time other processes hold the core).
`curve` trains the same configuration from seed 0 and writes (`--save`) or checks (`--against`;
benchmarks/reference/loss_curve_cpu_recipe.json holds the curve of the code before the speed work)
the loss of every step: a speed change must leave the curve where it was, within float tolerance.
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
from policy_helpers import make_episode, seal_episodes  # noqa: E402

from rcmact_cli.policy.configuration import PRESETS, preset  # noqa: E402
from rcmact_cli.policy.modeling import ACTModel, act_loss, count_parameters  # noqa: E402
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


def throughput_episodes(directory: Path) -> None:
    """Six synthetic 150-row stereo episodes at 128x96, the training data of `throughput` and `share`."""
    rng = np.random.default_rng(0)
    directory.mkdir()
    for i in range(6):
        make_episode(directory / f"e{i}.h5", rng, f"e{i}", rows=150, hw=(96, 128))
    seal_episodes(directory)  # the manifest train requires of its episodes folder


def throughput(name: str, steps: int, procs: int = 1) -> None:
    cfg = preset(name)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        throughput_episodes(tmp / "eps")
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


# --- share of the matmul peak ----------------------------------------------------------
# The recipe (`rcmact train`'s defaults): chunk 90, relative-xy targets, 3-px image shift, read as
# a move of the scene at the simulated rig's 0.126 mm/px (the synthetic episodes carry no camera
# matrices for `auto` to read it from).
RECIPE = dict(chunk=90, action_mode="relative-xy", image_shift=3)
SHIFT_SCENE = "0.126"
ATEN = torch.ops.aten
SDPA_CPU = {ATEN._scaled_dot_product_flash_attention_for_cpu.default,
            ATEN._scaled_dot_product_flash_attention_for_cpu_backward.default}


def _flop_mapping() -> dict:
    """flop_counter formulas for CPU flash attention, which torch's own table leaves out."""
    from torch.utils import flop_counter as FC
    return {ATEN._scaled_dot_product_flash_attention_for_cpu:
            lambda q, k, v, *a, out_shape=None, **kw: FC.sdpa_flop_count(q, k, v),
            ATEN._scaled_dot_product_flash_attention_for_cpu_backward:
            lambda g, q, k, v, *a, out_shape=None, **kw: FC.sdpa_backward_flop_count(g, q, k, v)}


def gemm_shapes(fn) -> tuple[list[tuple[int, int, int, int]], int]:
    """Run `fn` once; return the (batch, M, K, N) matrix products it does and its FLOPs.

    mm/addmm/bmm as they are; a convolution as its im2col GEMM (M = N*Ho*Wo, K = C*kh*kw, N = O),
    its backward as the grad-input and grad-weight GEMMs it computes; attention as the batched
    products of torch's flop_counter formulas (2 forward, 5 backward)."""
    from torch.utils.flop_counter import FlopCounterMode
    from torch.utils._python_dispatch import TorchDispatchMode

    shapes: list[tuple[int, int, int, int]] = []

    class Record(TorchDispatchMode):
        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            out = func(*args, **(kwargs or {}))
            pk = func.overloadpacket
            if pk in (ATEN.mm, ATEN.addmm):
                a, b = args[-2], args[-1]
                shapes.append((1, a.shape[0], a.shape[1], b.shape[1]))
            elif pk is ATEN.bmm:
                shapes.append((args[0].shape[0], args[0].shape[1], args[0].shape[2], args[1].shape[2]))
            elif pk is ATEN.convolution:
                w, o = args[1], out  # weight (O, C, kh, kw), output (N, O, Ho, Wo)
                shapes.append((1, o.shape[0] * o.shape[2] * o.shape[3], w[0].numel(), w.shape[0]))
            elif pk is ATEN.convolution_backward:
                g, w, mask = args[0], args[2], args[-1]
                m, k, n = g.shape[0] * g.shape[2] * g.shape[3], w[0].numel(), w.shape[0]
                if mask[0]:
                    shapes.append((1, m, n, k))  # grad input (before col2im)
                if mask[1]:
                    shapes.append((1, n, m, k))  # grad weight
            elif func in SDPA_CPU:
                fwd = func is ATEN._scaled_dot_product_flash_attention_for_cpu.default
                q, k = (args[0], args[1]) if fwd else (args[1], args[2])
                b, h, sq, d = q.shape
                sk = k.shape[2]
                bh = b * h
                shapes.extend([(bh, sq, d, sk), (bh, sq, sk, d)] if fwd else
                              [(bh, sq, d, sk), (bh, sq, d, sk), (bh, sk, sq, d), (bh, sq, sk, d), (bh, d, sq, sk)])
            return out

    with FlopCounterMode(display=False, custom_mapping=_flop_mapping()) as fc, Record():
        fn()
    return shapes, fc.get_total_flops()


class Replay:
    """The given matrix products (batch, M, K, N) on preallocated fp32 operands, run back to back
    with torch.mm/bmm and nothing else: the machine's matmul speed at exactly those sizes."""

    def __init__(self, shapes: list[tuple[int, int, int, int]]):
        g = torch.Generator().manual_seed(0)
        self.ops = []
        for bt, m, k, n in shapes:
            a, b, c = torch.randn(bt, m, k, generator=g), torch.randn(bt, k, n, generator=g), torch.empty(bt, m, n)
            self.ops.append((torch.mm, a[0], b[0], c[0]) if bt == 1 else (torch.bmm, a, b, c))
        self.flops = 2 * sum(bt * m * k * n for bt, m, k, n in shapes)
        self()  # warm-up

    def __call__(self) -> tuple[float, float]:
        """One pass: (wall s, thread CPU s)."""
        t, c = time.perf_counter(), time.thread_time()
        for mm, a, b, out in self.ops:
            mm(a, b, out=out)
        return time.perf_counter() - t, time.thread_time() - c


def _train_shapes(cfg) -> tuple[list, float]:
    """The matrix products of one training step (forward + backward) at batch_size and its FLOPs per sample."""
    torch.manual_seed(0)
    m = ACTModel(cfg, 5, 5, 2).train()
    b, k = cfg.batch_size, cfg.chunk
    q, a = torch.randn(b, 5), torch.randn(b, k, 5)
    img = torch.randint(0, 256, (b, 2, cfg.image_height, cfg.image_width, 3), dtype=torch.uint8)
    pad = torch.zeros(b, k, dtype=torch.bool)

    def step() -> None:
        pred, mu, logvar = m(q, img, a, pad)[:3]
        act_loss(pred, a, pad, mu, logvar, cfg.loss, cfg.kl_weight)["loss"].backward()

    shapes, flops = gemm_shapes(step)
    return shapes, flops / b


def _inference(cfg) -> dict:
    """Batch-1 chunk predictions of one eval-mode model: eager, and frozen as deployment runs it."""
    from rcmact_cli.policy.runtime import frozen_chunk
    torch.manual_seed(0)
    m = ACTModel(cfg, 5, 5, 2).eval().requires_grad_(False)
    q = torch.zeros(1, 5)
    img = torch.zeros(1, 2, cfg.image_height, cfg.image_width, 3, dtype=torch.uint8)
    z = torch.zeros(1, cfg.latent_dim)
    frozen = frozen_chunk(m)
    return {"eager model": lambda: m(q, img), "frozen (runtime.frozen_chunk)": lambda: frozen(q, img, z)}


def _spread(x: list[float], scale: float = 1.0, fmt: str = ".0f") -> str:
    """median (p10-p90) of x * scale."""
    p10, med, p90 = np.percentile(np.asarray(x) * scale, [10, 50, 90])
    return f"{med:{fmt}} ({p10:{fmt}}-{p90:{fmt}})"


def _rate(flops: int, seconds: list[float]) -> str:
    """GFLOP/s of `flops` done in each of `seconds`, as median (p10-p90)."""
    return _spread([flops / x / 1e9 for x in seconds], fmt=".1f")


def share(steps: int, calls: int, warmup: int = 5) -> None:
    """Training steps and batch-1 chunks of the recipe, each followed by one replay of its own matrix
    products; share of peak = replay time / step time, pair by pair, in wall and in thread CPU time."""
    torch.set_num_threads(1)
    cfg = preset("cpu", **RECIPE)
    train_shapes, train_flops = _train_shapes(cfg)
    infer = _inference(cfg)
    with torch.no_grad():
        infer_shapes, infer_flops = gemm_shapes(infer["eager model"])
    train_replay, infer_replay = Replay(train_shapes), Replay(infer_shapes)
    print(f"cpu preset at the recipe (chunk {cfg.chunk}, {cfg.action_mode}, shift {cfg.image_shift} px, scene "
          f"{SHIFT_SCENE} mm/px), 1 thread, torch {torch.__version__}: {train_flops / 1e9:.3f} GFLOP per "
          f"training sample ({len(train_shapes)} matrix products a step of batch {cfg.batch_size}), "
          f"{infer_flops / 1e9:.3f} GFLOP per batch-1 chunk ({len(infer_shapes)} products)", flush=True)
    pairs: list[tuple[float, float, float, float]] = []  # step wall, step cpu, replay wall, replay cpu
    mark: list[tuple[float, float]] = []

    def progress(what: str, done: int, total: int, **_) -> None:
        """Called by train.run after every step: time the step since the last return, then one replay."""
        if what != "train":
            return
        t, c = time.perf_counter(), time.thread_time()
        if mark and done > warmup:
            pairs.append((t - mark[0][0], c - mark[0][1], *train_replay()))
        mark[:] = [(time.perf_counter(), time.thread_time())]

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        throughput_episodes(tmp / "eps")
        T.run(T.TrainConfig(episodes=tmp / "eps", out=tmp / "run", policy=cfg, steps=steps + warmup,
                            log_every=10 ** 6, eval_every=10 ** 6, checkpoint_every=10 ** 6, val_fraction=0,
                            device="cpu", threads=1, shift_scene=SHIFT_SCENE), progress)
        import json
        last = [r for r in map(json.loads, (tmp / "run/metrics.jsonl").read_text().splitlines()) if "data_s" in r][-1]
    b = cfg.batch_size
    sw, sc, rw, rc = (list(v) for v in zip(*pairs))
    print(f"training, {len(pairs)} steps (real data path, train.run), each paired with one replay:")
    print(f"  samples/s: wall {_spread([b / x for x in sw], fmt='.1f')}, CPU {_spread([b / x for x in sc], fmt='.1f')}")
    print(f"  matmul peak at the step's sizes, GFLOP/s: wall {_rate(train_replay.flops, rw)}, "
          f"CPU {_rate(train_replay.flops, rc)}")
    print(f"  share of peak, %: wall {_spread([r / s for r, s in zip(rw, sw)], 100)}, "
          f"CPU {_spread([r / s for r, s in zip(rc, sc)], 100)}", flush=True)
    print(f"  data path (batch gather, shift, scene move, to tensors): {last['data_s']:.2f} s of "
          f"{last['data_s'] + last['model_s']:.1f} s in the loop (wall)")
    times = {name: ([], [], [], []) for name in infer}  # call wall, call cpu, replay wall, replay cpu
    with torch.no_grad():
        for f in infer.values():
            for _ in range(10):
                f()
        for _ in range(calls):
            for name, f in infer.items():  # alternating: eager, frozen, eager, ...
                t, c = time.perf_counter(), time.thread_time()
                f()
                lw, lc, iw, ic = times[name]
                lw.append(time.perf_counter() - t)
                lc.append(time.thread_time() - c)
                w, cc = infer_replay()
                iw.append(w)
                ic.append(cc)
    for name, (lw, lc, iw, ic) in times.items():
        print(f"batch-1 chunk, {name}, {calls} calls, each paired with one replay:")
        print(f"  latency, ms: wall {_spread(lw, 1e3, '.2f')}, CPU {_spread(lc, 1e3, '.2f')}")
        print(f"  matmul peak at its sizes, GFLOP/s: wall {_rate(infer_replay.flops, iw)}, "
              f"CPU {_rate(infer_replay.flops, ic)}")
        print(f"  share of peak, %: wall {_spread([r / s for r, s in zip(iw, lw)], 100)}, "
              f"CPU {_spread([r / s for r, s in zip(ic, lc)], 100)}")
    square = Replay([(1, 1024, 1024, 1024)])
    w, c = zip(*(square() for _ in range(5)))
    print(f"reference, 1024^3 matmul: {_rate(square.flops, w)} GFLOP/s wall, {_rate(square.flops, c)} CPU")


def curve(steps: int, save: Path | None, against: Path | None, rtol: float = 1e-3) -> None:
    """The per-step loss of a seeded one-thread training of the cpu preset at the recipe."""
    import json
    cfg = preset("cpu", **RECIPE)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        throughput_episodes(tmp / "eps")
        T.run(T.TrainConfig(episodes=tmp / "eps", out=tmp / "run", policy=cfg, steps=steps, log_every=1,
                            eval_every=10 ** 6, checkpoint_every=10 ** 6, val_fraction=0, device="cpu", threads=1,
                            shift_scene=SHIFT_SCENE))
        losses = [json.loads(ln)["loss"] for ln in (tmp / "run/metrics.jsonl").read_text().splitlines()
                  if "loss" in json.loads(ln)]
    if save:
        import subprocess
        commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                                cwd=Path(__file__).parent).stdout.strip()
        save.write_text(json.dumps({"benchmark": "bench_policy curve", "steps": steps, "seed": 0,
                                    "policy": dataclasses.asdict(cfg), "shift_scene": SHIFT_SCENE,
                                    "torch": torch.__version__, "commit": commit, "losses": losses}) + "\n")
        print(f"{steps} losses written to {save}: first {losses[0]:.6f}, last {losses[-1]:.6f}")
    if against:
        ref = json.loads(against.read_text())["losses"]
        rel = np.abs(np.asarray(losses) - ref[:len(losses)]) / np.abs(ref[:len(losses)])
        ok = rel.max() <= rtol
        print(f"against {against}: max relative difference {rel.max():.2e} over {len(losses)} steps "
              f"(step {int(rel.argmax()) + 1}; tolerance {rtol:g}): {'same curve' if ok else 'DIFFERENT'}")
        if not ok:
            sys.exit(1)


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
        seal_episodes(train_dir)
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
    ap.add_argument("what", choices=["params", "latency", "throughput", "share", "curve", "localise"])
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--steps", type=int, default=None)
    ap.add_argument("--size", default="64x48")
    ap.add_argument("--calls", type=int, default=300, help="share: batch-1 chunk predictions timed")
    ap.add_argument("--save", type=Path, default=None, help="curve: write the loss curve here")
    ap.add_argument("--against", type=Path, default=None, help="curve: compare with this saved curve")
    ap.add_argument("--procs", type=int, default=1, help="throughput: DDP processes (gloo, 1 thread each)")
    a = ap.parse_args()
    if a.what == "params":
        params()
    elif a.what == "latency":
        latency(a.preset)
    elif a.what == "throughput":
        throughput(a.preset, a.steps or 40, a.procs)
    elif a.what == "share":
        share(a.steps or 60, a.calls)
    elif a.what == "curve":
        curve(a.steps or 100, a.save, a.against)
    else:
        w, h = (int(v) for v in a.size.split("x"))
        localise(a.steps or 1500, (w, h))


if __name__ == "__main__":
    main()
