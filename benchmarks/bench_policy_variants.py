"""Training-step throughput of cpu-preset variants (synthetic batch, model only, batch 32).

    python benchmarks/bench_policy_variants.py [THREADS] [VARIANT ...]

Each variant: 2 warm-up steps, then the mean of 6 AdamW steps of forward + backward.
Variants ending in `_bf16` run the step under CPU bfloat16 autocast (weights stay float32).
"""
import dataclasses
import sys
import time

import torch

from rcmact_cli.policy.configuration import PRESETS
from rcmact_cli.policy.modeling import ACTModel, act_loss, count_parameters

VARIANTS = {
    "cpu": {},
    "cpu_bf16": {},
    "cpu_grid": dict(keypoints=0),
    "s8_64x48": dict(backbone_stride=8, image_width=64, image_height=48),
    "s16_64x48": dict(backbone_stride=16, image_width=64, image_height=48),
    "s16_128x96": dict(backbone_stride=16, image_width=128, image_height=96),
    "d64": dict(dim_model=64, dim_feedforward=128, n_heads=4),
    "d96": dict(dim_model=96, dim_feedforward=192, n_heads=4),
    "d64_1dec": dict(dim_model=64, dim_feedforward=128, n_heads=4, n_decoder_layers=1),
    "1dec": dict(n_decoder_layers=1),
    "1dec_bf16": dict(n_decoder_layers=1),
}


def measure(name: str, kw: dict, batch: int = 32, n: int = 6) -> float:
    cfg = dataclasses.replace(PRESETS["cpu"], **kw)
    torch.manual_seed(0)
    m = ACTModel(cfg, 5, 5, 2)
    opt = torch.optim.AdamW(m.parameters(), 3e-4)
    q = torch.randn(batch, 5)
    img = torch.randint(0, 255, (batch, 2, cfg.image_height, cfg.image_width, 3), dtype=torch.uint8)
    a = torch.randn(batch, cfg.chunk, 5)
    pad = torch.zeros(batch, cfg.chunk, dtype=torch.bool)
    bf16 = name.endswith("_bf16")

    def step():
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            pred, mu, lv = m(q, img, a, pad)
        loss = act_loss(pred.float(), a, pad, mu.float(), lv.float())["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()

    for _ in range(2):
        step()
    t = time.perf_counter()
    for _ in range(n):
        step()
    sps = batch * n / (time.perf_counter() - t)
    print(f"{name}: {count_parameters(m) / 1e6:.2f}M params, {sps:.0f} samples/s", flush=True)
    return sps


if __name__ == "__main__":
    torch.set_num_threads(int(sys.argv[1]) if len(sys.argv) > 1 else 2)
    for name in sys.argv[2:] or list(VARIANTS):
        measure(name, VARIANTS[name])
