"""Training-step throughput of cpu-preset variants (synthetic batch, model only, batch 32).

    python benchmarks/bench_policy_variants.py [THREADS]

Each variant: 2 warm-up steps, then the mean of 6 AdamW steps of forward + backward.
"""
import time, dataclasses, torch, sys
from rcmact_cli.policy.configuration import PRESETS
from rcmact_cli.policy.modeling import ACTModel, act_loss, count_parameters
torch.set_num_threads(int(sys.argv[1]) if len(sys.argv) > 1 else 2)
base = PRESETS["cpu"]
variants = {
 "cpu": {},
 "cpu_grid": dict(keypoints=0),
 "s8_64x48": dict(backbone_stride=8, image_width=64, image_height=48),
 "s16_64x48": dict(backbone_stride=16, image_width=64, image_height=48),
 "s16_128x96": dict(backbone_stride=16, image_width=128, image_height=96),
 "d64": dict(dim_model=64, dim_feedforward=128, n_heads=4),
 "d96": dict(dim_model=96, dim_feedforward=192, n_heads=4),
 "d64_1dec": dict(dim_model=64, dim_feedforward=128, n_heads=4, n_decoder_layers=1),
}
for name, kw in variants.items():
    cfg = dataclasses.replace(base, **kw)
    torch.manual_seed(0)
    m = ACTModel(cfg, 5, 5, 2); opt = torch.optim.AdamW(m.parameters(), 3e-4)
    B=32; q=torch.randn(B,5); img=torch.randint(0,255,(B,2,cfg.image_height,cfg.image_width,3),dtype=torch.uint8)
    a=torch.randn(B,cfg.chunk,5); pad=torch.zeros(B,cfg.chunk,dtype=torch.bool)
    def step():
        pred, mu, lv = m(q, img, a, pad)
        loss = act_loss(pred, a, pad, mu, lv)["loss"]
        opt.zero_grad(); loss.backward(); opt.step()
    for _ in range(2): step()
    t=time.perf_counter(); n=6
    for _ in range(n): step()
    dt=(time.perf_counter()-t)/n
    print(f"{name}: {count_parameters(m)/1e6:.2f}M params, {B/dt:.0f} samples/s", flush=True)
