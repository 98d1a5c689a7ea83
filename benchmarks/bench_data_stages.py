"""Throughput and peak memory of ingest, sync and calibrate on a multi-GB raw episode.

Writes one raw episode with uncompressed full-size frames (default about 2 GB), then times
a plain sequential h5py read of the same file and each stage, each in its own process so
that peak RSS (ru_maxrss) is the stage's own. Throughput = the stage's input bytes / wall
time. Two baselines: a plain sequential h5py read, and a plain file copy (read + write of
the same bytes), since every stage writes an output and writes are this VM's bottleneck. The file is in the page cache for every measurement alike (24 GB RAM machine).

    python benchmarks/bench_data_stages.py [--gb 2] [--width 960 --height 540] [--keep DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import h5py
import numpy as np

CHILD = r"""
import json, resource, sys, time
from pathlib import Path
stage, args = sys.argv[1], json.loads(sys.argv[2])
t = time.perf_counter()
if stage == "read":
    import h5py, numpy as np
    n = 0
    with h5py.File(args["path"], "r") as f:
        def visit(name, obj):
            global n
            if isinstance(obj, h5py.Dataset):
                step = obj.chunks[0] if obj.chunks else len(obj)
                for s in range(0, len(obj), max(1, step)):
                    n += obj[s:s + step].nbytes
        f.visititems(visit)
elif stage == "copy":
    import shutil
    shutil.copyfile(args["path"], args["out"])
elif stage == "ingest":
    from rcmact_cli.stages import ingest
    ingest.run(ingest.IngestConfig(inputs=(Path(args["path"]),), out=Path(args["out"])))
elif stage == "sync":
    from rcmact_cli.stages import sync
    size = tuple(args["size"]) if args.get("size") else None
    sync.run(sync.SyncConfig(episodes=Path(args["path"]), out=Path(args["out"]), image_size=size))
elif stage == "calibrate":
    from rcmact_cli.stages import calibrate
    calibrate.run(calibrate.CalibrateConfig(episodes=Path(args["path"]), out=Path(args["out"])))
wall = time.perf_counter() - t
print(json.dumps({"wall_s": wall, "maxrss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""


def make_episode(path: Path, gb: float, w: int, h: int) -> None:
    from rcmact_cli.core import formats as F
    from rcmact_cli.io.synthetic import REFERENCE_FIDUCIALS

    frame = w * h * 3
    m = max(4, int(gb * 1e9 / (2 * frame)))  # frames per camera
    rng = np.random.default_rng(0)
    t0 = 1_700_000_000_000_000_000
    dur_ns = int(m / 30 * 1e9)
    with h5py.File(path, "w") as f:
        f.attrs.update({F.A_FORMAT: F.RAW_FORMAT, F.A_VERSION: 1, F.A_EPISODE_ID: "big",
                        F.A_LENGTH_UNIT: "mm"})
        n = int(dur_ns / 1e9 * 60)
        f["proprio/t_ns"] = t0 + np.arange(n, dtype=np.int64) * (10**9 // 60)
        f["proprio/q"] = rng.normal(size=(n, 5))
        base = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
        for i, cam in enumerate(("left", "right")):
            f[f"camera/{cam}/t_ns"] = t0 + 1000 * (i + 1) + np.arange(m, dtype=np.int64) * (10**9 // 30)
            ds = f.create_dataset(f"camera/{cam}/frames", (m, h, w, 3), np.uint8, chunks=(1, h, w, 3))
            for j in range(m):
                ds[j] = np.roll(base, j, axis=1)
        ids = np.array(sorted(REFERENCE_FIDUCIALS))
        f["fiducials/ids"] = ids
        f["fiducials/p"] = np.stack([REFERENCE_FIDUCIALS[k] for k in ids]) + 0.5
        f["fiducials/t_ns"] = t0 + np.arange(3, dtype=np.int64) * 10**8
        f[F.PHANTOM_REF] = np.stack([REFERENCE_FIDUCIALS[k] for k in ids])  # C0, which calibrate requires


def child(stage: str, **args) -> dict:
    out = subprocess.run([sys.executable, "-c", CHILD, stage, json.dumps(args)],
                         capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def size_of(p: Path) -> int:
    return sum(x.stat().st_size for x in p.rglob("*.h5")) if p.is_dir() else p.stat().st_size


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--gb", type=float, default=2.0)
    ap.add_argument("--width", type=int, default=960)
    ap.add_argument("--height", type=int, default=540)
    ap.add_argument("--sync-size", default=None, help="WxH for sync's --image-size (default: keep)")
    ap.add_argument("--keep", type=Path, default=None, help="work directory to keep")
    a = ap.parse_args()
    work = a.keep or Path(tempfile.mkdtemp(prefix="rcmact-bench-"))
    (work / "raw").mkdir(parents=True, exist_ok=True)
    raw = work / "raw" / "big.h5"
    t = time.perf_counter()
    make_episode(raw, a.gb, a.width, a.height)
    print(f"wrote {size_of(raw) / 1e9:.2f} GB raw episode in {time.perf_counter() - t:.0f} s")
    size = [int(v) for v in a.sync_size.split("x")] if a.sync_size else None
    rows = []
    for stage, src, kwargs in [
        ("read", raw, {}),
        ("copy", raw, {"out": str(work / "copy.h5")}),
        ("ingest", raw, {"out": str(work / "ingested")}),
        ("sync", work / "ingested", {"out": str(work / "synced"), "size": size}),
        ("calibrate", work / "synced", {"out": str(work / "calibrated")}),
    ]:
        os.sync()  # start every measurement with no dirty pages from the previous one
        r = child(stage, path=str(src), **kwargs)
        mb = size_of(src) / 1e6
        rows.append({"stage": stage, "input_MB": round(mb), "wall_s": round(r["wall_s"], 2),
                     "MB_per_s": round(mb / r["wall_s"]), "peak_rss_MB": round(r["maxrss_mb"])})
    ref, cp = rows[0]["MB_per_s"], rows[1]["MB_per_s"]
    print(f"{'stage':10} {'input MB':>9} {'wall s':>8} {'MB/s':>7} {'x read':>7} {'x copy':>7} "
          f"{'peak RSS MB':>12}")
    for r in rows:
        print(f"{r['stage']:10} {r['input_MB']:9} {r['wall_s']:8} {r['MB_per_s']:7} "
              f"{ref / r['MB_per_s']:7.2f} {cp / r['MB_per_s']:7.2f} {r['peak_rss_MB']:12}")
    if a.keep is None:
        shutil.rmtree(work)


if __name__ == "__main__":
    main()
