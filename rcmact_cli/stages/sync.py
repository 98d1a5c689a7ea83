"""Sync: put proprioception, commands and both cameras on one clock.

Default (resampling): a uniform grid at `rate` Hz over the span every stream covers. Each
grid time takes the nearest left and right frame; a row whose nearest frame in either
camera lies further than `slop` is rejected and counted. Proprio is interpolated at the
grid times (positions linearly, theta after unwrapping, the gripper as its previous
value); the action at t is the commanded target in force at t if /command exists, else
the state one grid step later.

`resample=False` is the paper's "w/o Resample" ablation: streams are paired by index as if
they were aligned; the time errors that pairing makes are still measured and reported. The
rows then advance one proprio sample each, and are declared to lie on the proprio stream's
nominal grid (`index_rate`, 60 Hz): every episode of a set carries the same `rate_hz`, so
training, offline evaluation and deployment read the chunk on one clock, and the rate each
episode actually ran at is kept beside it as `measured_rate_hz`.

Frames are decoded, resized and written in blocks, so memory is bounded by the block size.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import h5py
import numpy as np

from rcmact_cli.core import formats as F
from rcmact_cli.core import folders as FD
from rcmact_cli.core import geometry as G
from rcmact_cli.core.config import ProgressFn, doc, progress_or_default
from rcmact_cli.core.errors import ConfigError, InputError
from rcmact_cli.core.images import frames_encoding, read_frame, resize
from rcmact_cli.core.raw import stream_stats

STAGE = "sync"
INDEX_RATE_TOLERANCE = 0.05  # measured proprio rate vs index_rate: beyond this it is another rig
BLOCK_BYTES = 64 << 20  # frame bytes per write block, per camera
GRIP = 4  # index of the gripper in q
THETA = 3


@dataclass(frozen=True)
class SyncConfig:
    episodes: Path = doc(Path("ingested"), help="Directory of ingested episodes (rcmact ingest output).")
    out: Path = doc(Path("synced"), help="Output directory for synced episodes and sync_report.json.")
    rate: float = doc(30.0, help="Grid rate in Hz.")
    image_size: Optional[tuple[int, int]] = doc(None, help="Resize frames to WxH (default: keep).")
    resample: bool = doc(True, help="Resample onto a uniform grid; False pairs streams by index "
                                    "(the paper's w/o-resample ablation).")
    slop_ms: Optional[float] = doc(None, help="Largest frame-to-grid time error kept, in ms "
                                              "(default: 0.75 of a grid step).")
    force: bool = doc(False, help="Replace an existing --out that is not a complete sync output.")
    index_rate: float = doc(60.0, help="With resample=False: the proprio stream's nominal rate in Hz, "
                                       "the rate_hz the index-paired rows are declared on (the "
                                       "rig's 60 Hz ROS rate, paper Sec. IV).")

    def __post_init__(self):
        if not (0 < self.rate <= 1000):
            raise ConfigError("rate", self.rate, "rate must be in (0, 1000] Hz")
        if not (0 < self.index_rate <= 1000):
            raise ConfigError("index_rate", self.index_rate, "rate must be in (0, 1000] Hz")
        if self.slop_ms is not None and self.slop_ms <= 0:
            raise ConfigError("slop_ms", self.slop_ms, "slop must be positive")

    @property
    def slop_ns(self) -> int:
        return int((self.slop_ms if self.slop_ms is not None else 750.0 / self.rate) * 1e6)


@dataclass
class SyncResult:
    out: Path
    episodes: list[dict] = field(default_factory=list)


def nearest_index(t_src: np.ndarray, t_query: np.ndarray) -> np.ndarray:
    """Index of the nearest source stamp for each query (sources sorted)."""
    j = np.clip(np.searchsorted(t_src, t_query), 1, len(t_src) - 1)
    left_closer = (t_query - t_src[j - 1]) <= (t_src[j] - t_query)
    return np.where(left_closer, j - 1, j)


def previous_index(t_src: np.ndarray, t_query: np.ndarray) -> np.ndarray:
    """Index of the last source stamp at or before each query (clamped to 0)."""
    return np.clip(np.searchsorted(t_src, t_query, side="right") - 1, 0, len(t_src) - 1)


def interpolate_state(t_src: np.ndarray, q: np.ndarray, t_query: np.ndarray) -> np.ndarray:
    """q (N, 5) at t_query: xyz and unwrapped theta linearly, gripper zero-order hold."""
    ts = (t_src - t_src[0]).astype(np.float64)
    tq = (t_query - t_src[0]).astype(np.float64)
    out = np.empty((len(t_query), q.shape[1]))
    theta = np.unwrap(q[:, THETA])
    for k in range(q.shape[1]):
        if k == GRIP:
            out[:, k] = q[previous_index(t_src, t_query), k]
        else:
            out[:, k] = np.interp(tq, ts, theta if k == THETA else q[:, k])
    return out


def percentiles_ms(err_ns: np.ndarray) -> dict[str, float]:
    a = np.abs(err_ns.astype(np.float64)) / 1e6
    if len(a) == 0:
        return {"p50": None, "p95": None, "max": None}
    return {"p50": float(np.percentile(a, 50)), "p95": float(np.percentile(a, 95)),
            "max": float(a.max())}


def stream_timing(t: np.ndarray) -> dict[str, float]:
    """One stream's clock as its stamps show it: rate and jitter from a line fitted to the stamps
    against their sample numbers (missing samples counted), and its drops.

    The sample numbers come from the line itself, fitted on a span that doubles each round:
    a period estimated once would be off by enough, with jitter of a tenth of a period, to
    slip whole samples over a long stream.
    """
    x = (t.astype(np.int64) - int(t[0])).astype(np.float64)
    if len(x) < 3:  # too short to fit a clock
        return {"rate_hz": None, "jitter_ms": None, "dropped": 0, "longest_drop_run": 0}
    slope, icpt = float(np.median(np.diff(x))), 0.0
    n = min(len(x), 16)
    while True:
        k = np.round((x - icpt) / slope)
        slope, icpt = np.polyfit(k[:n], x[:n], 1) if n > 2 else (slope, icpt)
        if n == len(x):
            break
        n = min(len(x), 2 * n)
    k = np.round((x - icpt) / slope)
    missing = np.diff(k) - 1
    return {"rate_hz": 1e9 / slope, "jitter_ms": float(np.std(x - (icpt + slope * k)) / 1e6),
            "dropped": int(missing.sum()), "longest_drop_run": int(missing.max()) if len(missing) else 0}


def measured_offsets(tp: np.ndarray, tc: dict[str, np.ndarray]) -> dict:
    """The measured inter-stream offsets (ms): left minus right stamp of each left frame and its
    nearest right frame (the cameras' latency difference when they share a trigger, known only
    modulo one frame period: a difference beyond half a period pairs neighbouring exposures;
    with free-running cameras it also holds their phase), each camera's first stamp after the
    first proprio stamp, and every stream's rate, jitter and drops."""
    left, right = tc[F.CAMERAS[0]], tc[F.CAMERAS[1]]
    dlr = (left - right[nearest_index(right, left)]) / 1e6
    med = float(np.median(dlr))
    return {"left_minus_right_ms": med,
            "left_minus_right_modulo_ms": float(np.median(np.diff(left)) / 1e6),
            "left_minus_right_p95_dev_ms": float(np.percentile(np.abs(dlr - med), 95)),
            "camera_start_after_proprio_ms": {c: float((tc[c][0] - tp[0]) / 1e6) for c in F.CAMERAS},
            "streams": {"proprio": stream_timing(tp), **{c: stream_timing(tc[c]) for c in F.CAMERAS}}}


@dataclass
class Plan:
    """Which source sample feeds each output row."""

    t: np.ndarray  # (T,) int64 row times
    qpos: np.ndarray  # (T, 5)
    action: np.ndarray  # (T, 5)
    frame_idx: dict[str, np.ndarray]  # cam -> (T,) source frame index
    errors: dict[str, np.ndarray]  # "<cam>" (frame - row time), "left-right": (T,) int64 ns
    rejected: dict[str, int]  # rows dropped because a camera had no frame within slop
    grid_rows: int


def plan_resampled(f: h5py.File, cfg: SyncConfig, path: Path) -> Plan:
    tp = f[f"{F.PROPRIO}/{F.T_NS}"][()]
    q = f[f"{F.PROPRIO}/{F.Q}"][()]
    tc = {c: f[F.camera_key(c, F.T_NS)][()] for c in F.CAMERAS}
    lo = max([tp[0]] + [t[0] for t in tc.values()])
    hi = min([tp[-1]] + [t[-1] for t in tc.values()])
    step = 1e9 / cfg.rate
    grid = lo + np.round(np.arange(int(np.floor((hi - lo) / step)) + 1) * step).astype(np.int64)
    if len(grid) < 2:
        raise InputError(f"streams overlap for {(hi - lo) / 1e9:.3f} s, less than two grid steps "
                         f"at {cfg.rate} Hz", path, "/proprio/t_ns, /camera/*/t_ns")
    qpos = interpolate_state(tp, q, grid)
    if F.COMMAND in f:
        tcmd, qcmd = f[f"{F.COMMAND}/{F.T_NS}"][()], f[f"{F.COMMAND}/{F.Q}"][()]
        action = qcmd[previous_index(tcmd, grid)].copy()
        action[:, THETA] = np.unwrap(qcmd[:, THETA])[previous_index(tcmd, grid)]
        # Keep the action's theta on the same unwrapped branch as the state's.
        action[:, THETA] += 2 * np.pi * np.round((qpos[:, THETA] - action[:, THETA]) / (2 * np.pi))
    else:
        nxt = np.minimum(grid + int(round(step)), tp[-1])
        action = interpolate_state(tp, q, nxt)
    idx = {c: nearest_index(tc[c], grid) for c in F.CAMERAS}
    err = {c: tc[c][idx[c]] - grid for c in F.CAMERAS}
    keep = np.ones(len(grid), bool)
    rejected = {}
    for c in F.CAMERAS:
        bad = np.abs(err[c]) > cfg.slop_ns
        rejected[c] = int(bad.sum())
        keep &= ~bad
    if keep.sum() < 2:
        raise InputError(f"fewer than two grid rows have both frames within {cfg.slop_ns / 1e6:.1f} ms",
                         path, "/camera/*/t_ns")
    err["left-right"] = tc["left"][idx["left"]] - tc["right"][idx["right"]]
    return Plan(t=grid[keep], qpos=qpos[keep], action=action[keep],
                frame_idx={c: idx[c][keep] for c in F.CAMERAS},
                errors={k: v[keep] for k, v in err.items()}, rejected=rejected, grid_rows=len(grid))


def plan_by_index(f: h5py.File, path: Path) -> Plan:
    tp = f[f"{F.PROPRIO}/{F.T_NS}"][()]
    q = f[f"{F.PROPRIO}/{F.Q}"][()].copy()
    q[:, THETA] = np.unwrap(q[:, THETA])
    tc = {c: f[F.camera_key(c, F.T_NS)][()] for c in F.CAMERAS}
    n = min([len(tp) - 1] + [len(t) for t in tc.values()])  # -1: the last state has no next
    if F.COMMAND in f:
        qc = f[f"{F.COMMAND}/{F.Q}"][()].copy()
        n = min(n, len(qc))
        qc[:, THETA] = np.unwrap(qc[:, THETA])
        action = qc[:n]
    else:
        action = q[1:n + 1]
    rows = np.arange(n)
    err = {c: tc[c][rows] - tp[rows] for c in F.CAMERAS}
    err["left-right"] = tc["left"][rows] - tc["right"][rows]
    return Plan(t=tp[rows], qpos=q[:n], action=action, frame_idx={c: rows for c in F.CAMERAS},
                errors=err, rejected={c: 0 for c in F.CAMERAS}, grid_rows=n)


def _write_frames(src: h5py.Dataset, dst_group: h5py.Group, cam: str, idx: np.ndarray,
                  size: Optional[tuple[int, int]], path: Path, progress, task: str, done0: int,
                  total: int) -> tuple[int, int]:
    enc = frames_encoding(src)
    first = read_frame(src, int(idx[0]), enc)
    if first is None:
        raise InputError(f"frame {int(idx[0])} cannot be decoded", path, src.name)
    src_wh = first.shape[1], first.shape[0]
    first = resize(first, size)
    h, w = first.shape[:2]
    ds = F.new_frames_dataset(dst_group, cam, len(idx), h, w)
    for attr in (F.A_K, F.A_P):  # the camera model, in the pixels of the frames written
        if attr in src.parent.attrs:
            ds.attrs[attr] = G.scale_projection(src.parent.attrs[attr], src_wh, (w, h))
    block = max(1, BLOCK_BYTES // first.nbytes)
    last_j, last_img = -1, None
    for s in range(0, len(idx), block):
        out = np.empty((min(block, len(idx) - s), h, w, 3), np.uint8)
        for r, j in enumerate(idx[s:s + block]):
            j = int(j)
            if j != last_j:  # neighbouring rows often share a frame: decode it once
                img = read_frame(src, j, enc)
                if img is None:
                    raise InputError(f"frame {j} cannot be decoded", path, src.name)
                last_j, last_img = j, resize(img, size)
                if last_img.shape[:2] != (h, w):
                    raise InputError(f"frame {j} is {last_img.shape[1]}x{last_img.shape[0]}, "
                                     f"earlier frames {w}x{h}", path, src.name)
            out[r] = last_img
        ds[s:s + len(out)] = out
        progress(task, done0 + s + len(out), total)
    return w, h


def sync_episode(src_path: Path, dst_path: Path, cfg: SyncConfig, config_json: dict,
                 progress: ProgressFn, task: str) -> dict:
    digest = F.sha256_async(src_path)
    with F.open_h5(src_path, [F.EPISODE_FORMAT]) as f:
        plan = plan_resampled(f, cfg, src_path) if cfg.resample else plan_by_index(f, src_path)
        measured_hz = float(1e9 / np.median(np.diff(plan.t)))
        rate_hz = float(cfg.rate) if cfg.resample else float(cfg.index_rate)
        if not cfg.resample and abs(measured_hz / rate_hz - 1) > INDEX_RATE_TOLERANCE:
            raise InputError(f"proprio runs at {measured_hz:.2f} Hz, not near the nominal {rate_hz:g} Hz "
                             "the index-paired rows are declared on; give --index-rate", src_path,
                             f"{F.PROPRIO}/{F.T_NS}")
        fid_t = f[F.FID_T][()]
        task_start = int(np.searchsorted(plan.t, fid_t.max(), side="left"))
        n = len(plan.t)
        with F.create_h5(dst_path) as g:
            F.copy_attrs(f.attrs, g.attrs, (F.A_EPISODE_ID, F.A_LENGTH_UNIT, F.A_MOTION_SCALE,
                                            F.A_SOURCE))
            g.attrs[F.A_RATE_HZ] = rate_hz
            g.attrs[F.A_MEASURED_RATE_HZ] = measured_hz
            g.attrs[F.A_RESAMPLED] = bool(cfg.resample)
            g.attrs[F.A_CAMERAS] = json.dumps(list(F.CAMERAS))
            g.attrs[F.A_TASK_START] = min(task_start, n - 1)
            g[F.S_T_NS] = plan.t
            g[F.S_QPOS] = plan.qpos
            g[F.S_ACTION] = plan.action
            imgs = g.create_group(F.S_IMAGES)
            sizes = {}
            for ci, cam in enumerate(F.CAMERAS):
                sizes[cam] = _write_frames(f[F.camera_key(cam, F.FRAMES)], imgs, cam,
                                           plan.frame_idx[cam], cfg.image_size, src_path,
                                           progress, task, ci * n, 2 * n)
            if len(set(sizes.values())) != 1:
                raise InputError(f"cameras differ in frame size {sizes}; pass --image-size", src_path,
                                 "/camera/*/frames")
            g.attrs["image_size"] = list(sizes["left"])
            sg = g.create_group(F.S_SYNC)
            for k, v in plan.errors.items():
                sg[f"{k}_dt_ns"] = v
            for c in F.CAMERAS:
                sg[f"{c}_frame_index"] = plan.frame_idx[c]
            for grp in (F.FIDUCIALS, F.PHANTOM, F.TRUTH):
                if grp in f:
                    f.copy(f[grp], g, name=grp)
            report = {
                "episode_id": F.attr_str(f.attrs[F.A_EPISODE_ID]), "file": dst_path.name,
                "rows": n, "grid_rows": plan.grid_rows, "rate_hz": rate_hz,
                "measured_rate_hz": measured_hz, "rejected_rows": plan.rejected,
                "source_frame_gaps": {c: stream_stats(f[F.camera_key(c, F.T_NS)][()]).gaps
                                      for c in F.CAMERAS},
                "time_error_ms": {k: percentiles_ms(v) for k, v in plan.errors.items()},
                "stream_offsets": measured_offsets(f[f"{F.PROPRIO}/{F.T_NS}"][()],
                                                   {c: f[F.camera_key(c, F.T_NS)][()] for c in F.CAMERAS}),
                "task_start_index": int(g.attrs[F.A_TASK_START]),
                "image_size": list(sizes["left"]),
            }
            sg.attrs["report"] = json.dumps(report, sort_keys=True)
            F.write_provenance(g, F.Provenance(format=F.SYNCED_FORMAT, stage=STAGE, config=config_json,
                                               inputs=[F.input_record(src_path, digest.result())]))
    return report


def run(cfg: SyncConfig, progress: Optional[ProgressFn] = None) -> SyncResult:
    """Sync every episode of `cfg.episodes` into `cfg.out`."""
    progress = progress_or_default(progress)
    if cfg.out.resolve() == cfg.episodes.resolve():
        raise InputError("output directory is the input directory; choose another --out", cfg.out)
    FD.verify_folder(cfg.episodes, ("ingest",))
    files = F.list_h5(cfg.episodes, "ingested episodes")
    for p in files:  # check every input before writing anything
        with F.open_h5(p, [F.EPISODE_FORMAT]):
            pass
    config_json = {"rate": cfg.rate, "image_size": cfg.image_size, "resample": cfg.resample,
                   "slop_ms": cfg.slop_ns / 1e6}
    if not cfg.resample:
        config_json["index_rate"] = cfg.index_rate
    inputs = [FD.manifest_record(cfg.episodes)]
    result = SyncResult(out=cfg.out)
    with FD.FolderOutput(cfg.out, STAGE, cfg.force) as out:
        for i, p in enumerate(files):
            result.episodes.append(sync_episode(p, out.path / p.name, cfg, config_json, progress,
                                                f"sync {i + 1}/{len(files)} {p.stem}"))
        ph = cfg.episodes / F.PHANTOM_FILE
        if ph.is_file():
            with F.atomic_path(out.path / F.PHANTOM_FILE) as tmp:
                shutil.copyfile(ph, tmp)
        F.write_json(out.path / F.SYNC_REPORT, {
            **F.Provenance(F.SYNC_REPORT_FORMAT, STAGE, config_json, inputs).to_json(),
            "episodes": result.episodes})
        out.publish(config_json, inputs)
    return result
