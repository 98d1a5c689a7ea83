"""Check an `rcmact export lerobot` dataset with lerobot itself: load, compare, train ACT.

Runs in a separate environment that has lerobot (docs/lerobot.md says how to build it); rcmact
is not imported, so the dataset is judged by lerobot's reader alone. Steps:

1. `LeRobotDataset(repo_id, root=DATASET)` loads it (repo_id from meta/rcmact.json);
2. every frame's `observation.state`, `action`, episode and frame index and task equal the
   source episodes' rows (float32 of the HDF5 float64 values), and every camera frame, as
   lerobot's video decoder returns it, is compared with the HDF5 frame (mean and max absolute
   error in 0..255 levels, PSNR);
3. LeRobot's ACT (its `lerobot-train` entry point, CPU) trains a few steps on it.

    python benchmarks/check_lerobot_export.py DATASET EPISODES [--steps 5] [--batch-size 4]

DATASET: the export; EPISODES: the synced or calibrated episodes it was made from.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import torch

# The torchvision wheel that installs beside torch 2.13 is a CUDA build whose C++ ops fail to
# register with CPU torch, and its Python import then fails on the missing `torchvision::nms`
# schema. Defining the two schemas first lets the pure-Python parts import; ACT uses only
# torchvision's ResNet and FrozenBatchNorm2d, which need no C++ op.
try:
    import torchvision  # noqa: F401
except RuntimeError:
    _lib = torch.library.Library("torchvision", "DEF")
    _lib.define("nms(Tensor dets, Tensor scores, float iou_threshold) -> Tensor")
    _lib.define("qnms(Tensor dets, Tensor scores, float iou_threshold) -> Tensor")
    for _m in [m for m in sys.modules if m.startswith("torchvision")]:
        del sys.modules[_m]
    import torchvision  # noqa: F401

import h5py  # noqa: E402
import numpy as np  # noqa: E402
from lerobot.datasets.lerobot_dataset import LeRobotDataset  # noqa: E402


def compare(ds: LeRobotDataset, episodes: Path, prov: dict) -> dict:
    """Every frame of `ds` against its source row; returns the error summary."""
    cams = [k for k in ds.meta.video_keys]
    err = {k: {"sum": 0.0, "max": 0, "sq": 0.0, "n": 0} for k in cams}
    values_equal = True
    t = time.perf_counter()
    for rec in prov["episodes"]:
        ep = ds.meta.episodes[rec["episode_index"]]
        with h5py.File(episodes / rec["file"], "r") as f:
            rows = slice(rec["first_row"], rec["first_row"] + rec["frames"])
            qpos = f["observations/qpos"][rows].astype(np.float32)
            action = f["action"][rows].astype(np.float32)
            frames = {k: f[f"observations/images/{k.rsplit('.', 1)[1]}"][rows] for k in cams}
        for j in range(rec["frames"]):
            item = ds[ep["dataset_from_index"] + j]
            ok = (np.array_equal(item["observation.state"].numpy(), qpos[j])
                  and np.array_equal(item["action"].numpy(), action[j])
                  and item["episode_index"].item() == rec["episode_index"]
                  and item["frame_index"].item() == j and item["task"] == prov["config"]["task"])
            values_equal &= ok
            for k in cams:
                got = (item[k].permute(1, 2, 0).numpy() * 255).round().astype(np.int16)  # (H, W, 3)
                d = np.abs(got - frames[k][j].astype(np.int16))
                e = err[k]
                e["sum"] += d.sum()
                e["sq"] += (d.astype(np.float64) ** 2).sum()
                e["max"] = max(e["max"], int(d.max()))
                e["n"] += d.size
    out = {"values_equal": bool(values_equal), "frames_checked": len(ds),
           "seconds": round(time.perf_counter() - t, 1)}
    for k, e in err.items():
        mse = e["sq"] / e["n"]
        out[k] = {"mean_abs": round(e["sum"] / e["n"], 3), "max_abs": e["max"],
                  "psnr_db": round(10 * np.log10(255 ** 2 / mse), 2)}
    return out


def train_act(dataset: Path, repo_id: str, steps: int, batch_size: int) -> None:
    """LeRobot's own training script, ACT on CPU, no pretrained download, no checkpoint."""
    from lerobot.scripts import lerobot_train

    out = Path(tempfile.mkdtemp(prefix="act_")) / "train"
    sys.argv = ["lerobot-train", f"--dataset.repo_id={repo_id}", f"--dataset.root={dataset}",
                "--policy.type=act", "--policy.device=cpu", "--policy.push_to_hub=false",
                "--policy.pretrained_backbone_weights=null", f"--steps={steps}",
                f"--batch_size={batch_size}", "--num_workers=0", "--log_freq=1",
                "--save_checkpoint=false", "--eval_freq=0", "--wandb.enable=false",
                f"--output_dir={out}"]
    lerobot_train.main()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("dataset", type=Path)
    ap.add_argument("episodes", type=Path)
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--batch-size", type=int, default=4)
    args = ap.parse_args()
    prov = json.loads((args.dataset / "meta/rcmact.json").read_text())
    repo_id = prov["repo_id"]
    ds = LeRobotDataset(repo_id, root=args.dataset)
    print(f"loaded {repo_id}: {ds.num_episodes} episodes, {len(ds)} frames, fps {ds.fps}, "
          f"video backend {ds.video_backend}")
    print("features:", {k: (v["dtype"], list(v["shape"])) for k, v in ds.features.items()})
    res = compare(ds, args.episodes, prov)
    print("comparison:", json.dumps(res))
    if not res["values_equal"]:
        sys.exit("values differ from the source episodes")
    train_act(args.dataset, repo_id, args.steps, args.batch_size)


if __name__ == "__main__":
    main()
