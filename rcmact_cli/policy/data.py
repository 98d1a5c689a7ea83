"""Training data: synced/calibrated episode files -> normalised (q_t, o_t, a_{t:t+k}) batches.

Frames are decoded and resized once per episode into a uint8 .npy cache (memory-mapped,
keyed by the episode's SHA-256 and the model image size), so a batch is a gather from
the page cache, never a per-sample HDF5 read or resize.

Only rows from the episode's `task_start_index` on are used: the fiducial touches before
it are calibration, not task, and deployment starts the policy right after them.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from rcmact_cli.core import formats as F
from rcmact_cli.core import geometry as G
from rcmact_cli.core.errors import GeometryError, InputError
from rcmact_cli.core.images import resize

STD_MIN = 1e-2  # std clip of the original ACT (act.md section 1): near-constant axes stay finite
GRIP_CLOSED = 0.5  # a grasp keyframe: the first row whose gripper command exceeds this
INPUT_FORMATS = (F.SYNCED_FORMAT, F.CALIBRATED_FORMAT)


@dataclass(frozen=True)
class EpisodeInfo:
    """What training needs to know about one episode file, read from its attrs and shapes."""

    path: Path
    sha256: str
    episode_id: str
    format: str
    resampled: bool
    rate_hz: float
    cameras: tuple[str, ...]
    frame_hw: tuple[int, int]  # (H, W) of the stored frames
    rows: int  # all rows of the file
    task_start: int  # first task row
    state_dim: int
    action_dim: int

    @property
    def task_rows(self) -> int:
        return self.rows - self.task_start


def read_episode_info(path: Path) -> EpisodeInfo:
    """Validate one synced/calibrated file's layout and return its summary."""
    with F.open_h5(path, INPUT_FORMATS) as f:
        fmt = F.attr_str(f.attrs[F.A_FORMAT])
        for key in (F.S_QPOS, F.S_ACTION):
            if key not in f:
                raise InputError("dataset missing", path, key)
        q, a = f[F.S_QPOS], f[F.S_ACTION]
        if q.ndim != 2 or a.ndim != 2 or q.shape[0] != a.shape[0]:
            raise InputError(f"qpos {q.shape} and action {a.shape} must be (T, D) with equal T", path, F.S_ACTION)
        try:
            cameras = tuple(json.loads(F.attr_str(f.attrs[F.A_CAMERAS])))
        except (KeyError, json.JSONDecodeError):
            raise InputError("root attr must be a JSON list of camera names", path, F.A_CAMERAS) from None
        if not cameras:
            raise InputError("no cameras listed", path, F.A_CAMERAS)
        hw = None
        for cam in cameras:
            key = F.image_key(cam)
            if key not in f:
                raise InputError("camera listed in attrs but its frames are missing", path, key)
            ds = f[key]
            if ds.ndim != 4 or ds.shape[0] != q.shape[0] or ds.shape[3] != 3 or ds.dtype != np.uint8:
                raise InputError(f"frames must be (T, H, W, 3) uint8 with T={q.shape[0]}, got {ds.shape} "
                                 f"{ds.dtype}", path, key)
            if hw is not None and ds.shape[1:3] != hw:
                raise InputError(f"cameras differ in image size ({hw} vs {ds.shape[1:3]})", path, key)
            hw = tuple(ds.shape[1:3])
        if F.A_RATE_HZ not in f.attrs or not float(f.attrs[F.A_RATE_HZ]) > 0:
            raise InputError("root attr rate_hz missing or not positive", path, F.A_RATE_HZ)
        start = int(f.attrs.get(F.A_TASK_START, 0))
        if not 0 <= start < q.shape[0]:
            raise InputError(f"task_start_index {start} outside 0..{q.shape[0] - 1}", path, F.A_TASK_START)
        return EpisodeInfo(path=Path(path), sha256=F.sha256_file(path), episode_id=F.episode_id(f), format=fmt,
                           resampled=bool(f.attrs.get(F.A_RESAMPLED, True)),
                           rate_hz=float(f.attrs[F.A_RATE_HZ]), cameras=cameras, frame_hw=hw,
                           rows=int(q.shape[0]), task_start=start, state_dim=int(q.shape[1]),
                           action_dim=int(a.shape[1]))


def scan_episodes(paths: Sequence[Path]) -> list[EpisodeInfo]:
    """Read and cross-check a set of episodes: one format, cameras, image size, dims and rate."""
    if not paths:
        raise InputError("no episode files given")
    infos = [read_episode_info(Path(p)) for p in paths]
    ref = infos[0]
    for e in infos[1:]:
        for name, what in (("format", "file format"), ("cameras", "camera set"), ("frame_hw", "image size"),
                           ("action_dim", "action dimension"), ("state_dim", "state dimension"),
                           ("rate_hz", "rate_hz")):
            if getattr(e, name) != getattr(ref, name):
                raise InputError(f"{what} {getattr(e, name)!r} differs from {getattr(ref, name)!r} of "
                                 f"{ref.path.name}; all episodes must agree", e.path, name)
    ids = [e.episode_id for e in infos]
    if len(set(ids)) != len(ids):
        dup = sorted({i for i in ids if ids.count(i) > 1})
        raise InputError(f"duplicate episode_id {dup[0]!r}", infos[ids.index(dup[0])].path, F.A_EPISODE_ID)
    return infos


def has_camera_matrices(infos: Sequence[EpisodeInfo]) -> bool:
    """Whether any camera of any episode carries its camera matrix P."""
    for e in infos:
        with F.open_h5(e.path) as f:
            if any(F.A_P in f[F.image_key(cam)].attrs for cam in e.cameras):
                return True
    return False


def scene_mm_per_px(infos: Sequence[EpisodeInfo], size: tuple[int, int], tolerance: float = 0.02) -> float:
    """The floor scale (mm per pixel at `size` (W, H)) that `move_scene` needs, read from every
    episode's camera matrices P (`/observations/images/<cam>` attr, C0 mm to pixels of the
    stored frames) at the floor point each camera sees at its image centre. Refuses, naming
    the file, a camera without P, one whose image axes are not image x = C0 x and image down =
    C0 -y (the scene shift's convention), and scales that differ by more than `tolerance`."""
    scales = []
    for e in infos:
        with F.open_h5(e.path) as f:
            for cam in e.cameras:
                key = F.image_key(cam)
                if F.A_P not in f[key].attrs:
                    raise InputError("no camera matrix P to read the scene scale from; give "
                                     "--shift-scene MM_PER_PX", e.path, f"{key}@{F.A_P}")
                P = G.scale_projection(f[key].attrs[F.A_P], (e.frame_hw[1], e.frame_hw[0]), size)
                try:
                    M = G.floor_mm_per_px(P, size)
                except GeometryError as err:
                    raise InputError(str(err), e.path, f"{key}@{F.A_P}") from None
                s = (M[0, 0] - M[1, 1]) / 2
                if not s > 0 or np.abs(M - np.diag([s, -s])).max() > tolerance * s:
                    raise InputError(f"image axes are not C0 x and -y (mm per px {np.round(M, 4).tolist()}); "
                                     "the scene shift needs a microscope with image x = C0 x, image down = "
                                     "C0 -y", e.path, f"{key}@{F.A_P}")
                scales.append(s)
    lo, hi = min(scales), max(scales)
    if hi - lo > tolerance * lo:
        raise InputError(f"the cameras' floor scales differ ({lo:.4g} to {hi:.4g} mm per px); give "
                         "--shift-scene MM_PER_PX", infos[0].path, F.A_P)
    return float(np.mean(scales))


def method_name(infos: Sequence[EpisodeInfo]) -> str:
    """The paper's name of the method these inputs make (Table I)."""
    base = "RCM-ACT" if infos[0].format == F.CALIBRATED_FORMAT else "ACT"
    return base if all(e.resampled for e in infos) else f"{base} w/o resample"


def grasp_frame(gripper: np.ndarray) -> int | None:
    """The first frame the gripper command closes (> 0.5), None if it never does."""
    idx = np.flatnonzero(np.asarray(gripper) > GRIP_CLOSED)
    return int(idx[0]) if len(idx) else None


# --- frame cache -----------------------------------------------------------------------------
def cache_path(cache_dir: Path, info: EpisodeInfo, cam: str, size: tuple[int, int]) -> Path:
    return Path(cache_dir) / f"{info.sha256[:20]}_{cam}_{size[0]}x{size[1]}.npy"


def build_cache(info: EpisodeInfo, size: tuple[int, int], cache_dir: Path,
                progress: Callable[[int, int], None] | None = None) -> dict[str, Path]:
    """Decode and resize an episode's frames once into uint8 .npy files; reuse them when present."""
    out = {}
    for cam in info.cameras:
        path = cache_path(cache_dir, info, cam, size)
        out[cam] = path
        if path.exists():
            continue
        with F.open_h5(info.path) as f, F.atomic_path(path) as tmp:
            ds = f[F.image_key(cam)]
            mm = np.lib.format.open_memmap(tmp, mode="w+", dtype=np.uint8, shape=(info.rows, size[1], size[0], 3))
            for start in range(0, info.rows, 64):
                block = ds[start:start + 64]  # (b, H, W, 3)
                mm[start:start + len(block)] = np.stack([resize(im, size) for im in block])
                if progress:
                    progress(start + len(block), info.rows)
            mm.flush()
            del mm
    return out


@dataclass
class Episode:
    """One episode's task rows in memory (qpos, action) with memory-mapped frames."""

    info: EpisodeInfo
    qpos: np.ndarray  # (T, S) float64, task rows only
    action: np.ndarray  # (T, A) float64
    frames: list[np.ndarray]  # per camera: (T_all, H, W, 3) uint8 memmap over all rows of the file
    offset: int  # row of the first task row inside the cached frames

    def __len__(self) -> int:
        return len(self.qpos)


def load_episode(info: EpisodeInfo, size: tuple[int, int], cache_dir: Path) -> Episode:
    paths = build_cache(info, size, cache_dir)
    with F.open_h5(info.path) as f:
        qpos = f[F.S_QPOS][info.task_start:].astype(np.float64)
        action = f[F.S_ACTION][info.task_start:].astype(np.float64)
    frames = [np.load(paths[c], mmap_mode="r") for c in info.cameras]
    return Episode(info, qpos, action, frames, info.task_start)


# --- targets and state input -----------------------------------------------------------------
# State and action layout (docs/policy.md): x, y, z (mm), theta (rad), gripper (0 open .. 1 closed).
XY, POSE, THETA, GRIPPER = slice(0, 2), slice(0, 4), 3, 4
# The action entries each mode predicts as offsets from q_t (the rest stay absolute):
# `relative-xy` the in-plane position, where the ring's place varies between scenes (grasp
# height and gripper are the same in every scene). `relative-tool` is not listed: its
# offsets are also rotated into the tool's frame (`tool_offsets`).
RELATIVE = {"relative-xy": XY}
TOOL = "relative-tool"
# The state entries the model is fed, per mode (all of them where a mode is not listed):
# `relative-tool` feeds only the gripper opening, the one entry no choice of robot frame
# changes; x, y, z and theta would carry the frame the targets were made free of.
STATE_INPUT = {TOOL: (GRIPPER,)}


def tool_offsets(actions: np.ndarray, qpos_t: np.ndarray) -> np.ndarray:
    """Actions (..., K, A) as offsets from the tool pose q_t (..., S) in the tool's own frame
    (Kim et al. 2024, SRT): (x, y) of a_{t+i} - q_t rotated by -theta_t, z and theta as
    differences, the gripper absolute. With pose T = (Rz(theta), p), this is T_t^-1 T_{t+i}:
    unchanged by any change of robot frame p -> Rz(phi) p + d, theta -> theta + phi."""
    q = np.asarray(qpos_t, dtype=np.float64)[..., None, :]  # (..., 1, S)
    out = np.array(actions, dtype=np.float64)
    out[..., POSE] -= q[..., POSE]
    out[..., XY] = G.rotate_xy(out[..., XY], -q[..., THETA])
    return out


def tool_offsets_inverse(targets: np.ndarray, qpos_t: np.ndarray) -> np.ndarray:
    """Inverse of `tool_offsets`: tool-frame offsets (..., K, A) back to absolute actions."""
    q = np.asarray(qpos_t, dtype=np.float64)[..., None, :]  # (..., 1, S)
    out = np.array(targets, dtype=np.float64)
    out[..., XY] = G.rotate_xy(out[..., XY], q[..., THETA])
    out[..., POSE] += q[..., POSE]
    return out


def to_targets(actions: np.ndarray, qpos_t: np.ndarray, mode: str) -> np.ndarray:
    """Chunk rows (..., K, A) of absolute actions as the model's targets for state q_t (..., S)."""
    if mode == "absolute":
        return actions
    if mode == TOOL:
        return tool_offsets(actions, qpos_t)
    out = np.array(actions, dtype=np.float64)
    rel = RELATIVE[mode]
    out[..., rel] -= np.asarray(qpos_t, dtype=np.float64)[..., None, rel]
    return out


def from_targets(targets: np.ndarray, qpos_t: np.ndarray, mode: str) -> np.ndarray:
    """Inverse of `to_targets`: model targets (..., K, A) back to absolute actions."""
    if mode == "absolute":
        return targets
    if mode == TOOL:
        return tool_offsets_inverse(targets, qpos_t)
    out = np.array(targets, dtype=np.float64)
    rel = RELATIVE[mode]
    out[..., rel] += np.asarray(qpos_t, dtype=np.float64)[..., None, rel]
    return out


def state_input(qpos: np.ndarray, mode: str) -> np.ndarray:
    """The entries (..., S_in) of states (..., S) that the model of `mode` is fed."""
    cols = STATE_INPUT.get(mode)
    return qpos if cols is None else np.asarray(qpos)[..., list(cols)]


def state_input_dim(state_dim: int, mode: str) -> int:
    """S_in, the width of the model's state input, for a state of `state_dim` entries."""
    return len(STATE_INPUT.get(mode, range(state_dim)))


# --- normalisation ---------------------------------------------------------------------------
def compute_stats(episodes: Sequence[Episode], max_frames: int = 2000, chunk: int = 1,
                  action_mode: str = "absolute") -> dict[str, list[float]]:
    """Per-dimension mean/std of qpos and of the model's action targets over the training frames
    (std >= 1e-2), and per-channel image mean/std over an even subsample (pixels in [0, 1]).

    Absolute mode: the targets are the actions. Relative mode: they are the offsets
    a_{t+i} - q_t over every valid chunk entry of an even subsample of rows t. The
    absolute action statistics are kept as `abs_action_mean/std` either way (evaluation
    reports MSE in those units, whatever the model predicts)."""
    q = np.concatenate([e.qpos for e in episodes])  # (sum T, S)
    a = np.concatenate([e.action for e in episodes])  # (sum T, A)
    total = sum(len(e) for e in episodes)
    every = max(1, total // max_frames)
    s1 = np.zeros(3)
    s2 = np.zeros(3)
    n = 0
    for e in episodes:
        for cam_frames in e.frames:
            px = cam_frames[e.offset::every].reshape(-1, 3).astype(np.float64) / 255.0  # (P, 3)
            s1 += px.sum(0)
            s2 += (px ** 2).sum(0)
            n += len(px)
    img_mean = s1 / n
    img_std = np.sqrt(np.maximum(s2 / n - img_mean ** 2, 0.0))
    ddof = 1 if len(q) > 1 else 0  # unbiased, as the original ACT's torch.std
    if action_mode == "absolute":
        targets = a
    else:
        targets = np.concatenate([to_targets(e.action[t:t + chunk][None], e.qpos[t][None], action_mode)[0]
                                  for e in episodes for t in range(0, len(e), every)])  # (M, A)
    abs_std = np.maximum(a.std(0, ddof=ddof), STD_MIN)
    return {"qpos_mean": q.mean(0).tolist(), "qpos_std": np.maximum(q.std(0, ddof=ddof), STD_MIN).tolist(),
            "action_mean": targets.mean(0).tolist(),
            "action_std": np.maximum(targets.std(0, ddof=ddof), STD_MIN).tolist(),
            "abs_action_mean": a.mean(0).tolist(), "abs_action_std": abs_std.tolist(),
            "image_mean": img_mean.tolist(), "image_std": np.maximum(img_std, STD_MIN).tolist()}


def shift_images(images: np.ndarray, max_px: int,
                 rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Translate each sample's frames (B, N, H, W, 3) by integers in [-max_px, max_px], replicating
    the edge; every camera of a sample moves alike, as the views of near-parallel microscope
    cameras do when the scene moves sideways, so stereo disparity (depth) is kept and only the
    absolute in-plane place is spoiled. Returns the frames and the content's move (B, N, 2) in
    pixels (+x right, +y down)."""
    if max_px <= 0:
        return images, np.zeros((*images.shape[:2], 2), np.float32)
    b, n, h, w, _ = images.shape
    padded = np.pad(images, ((0, 0), (0, 0), (max_px, max_px), (max_px, max_px), (0, 0)), mode="edge")
    dy, dx = rng.integers(0, 2 * max_px + 1, size=(2, b, 1))
    dy, dx = np.repeat(dy, n, axis=1), np.repeat(dx, n, axis=1)  # (B, N)
    out = np.empty_like(images)
    for i in range(b):
        for c in range(n):
            out[i, c] = padded[i, c, dy[i, c]:dy[i, c] + h, dx[i, c]:dx[i, c] + w]
    return out, np.stack([max_px - dx, max_px - dy], axis=-1).astype(np.float32)  # (B, N, 2)


class ChunkDataset:
    """Every (episode, task row) pair as a sample; `batch(indices)` gathers normalised arrays."""

    def __init__(self, episodes: Sequence[Episode], chunk: int, stats: dict[str, list[float]],
                 action_mode: str = "absolute"):
        self.episodes, self.chunk, self.action_mode = list(episodes), chunk, action_mode
        self.q_mean, self.q_std = np.asarray(stats["qpos_mean"]), np.asarray(stats["qpos_std"])
        self.a_mean, self.a_std = np.asarray(stats["action_mean"]), np.asarray(stats["action_std"])
        self.index = np.concatenate([np.stack([np.full(len(e), i), np.arange(len(e))], 1)
                                     for i, e in enumerate(self.episodes)]) if self.episodes else np.zeros((0, 2), int)

    def __len__(self) -> int:
        return len(self.index)

    def batch(self, indices: Sequence[int]) -> dict[str, np.ndarray]:
        """qpos (B, S_in) f32 (the state input, `state_input`), images (B, N, H, W, 3) u8, action
        (B, K, A) f32, is_pad (B, K) bool."""
        b, k = len(indices), self.chunk
        e0 = self.episodes[0]
        n_cam = len(e0.frames)
        h, w = e0.frames[0].shape[1:3]
        qpos = np.empty((b, state_input_dim(e0.qpos.shape[1], self.action_mode)), np.float32)
        images = np.empty((b, n_cam, h, w, 3), np.uint8)
        action = np.zeros((b, k, e0.action.shape[1]), np.float32)  # padded entries stay 0 (normalised mean)
        is_pad = np.ones((b, k), bool)
        for j, s in enumerate(indices):
            ei, t = self.index[s]
            e = self.episodes[ei]
            qpos[j] = state_input((e.qpos[t] - self.q_mean) / self.q_std, self.action_mode)
            for c in range(n_cam):
                images[j, c] = e.frames[c][e.offset + t]
            a = to_targets(e.action[t:t + k][None], e.qpos[t][None], self.action_mode)[0]  # (k', A), k' <= k
            action[j, :len(a)] = (a - self.a_mean) / self.a_std
            is_pad[j, :len(a)] = False
        return {"qpos": qpos, "images": images, "action": action, "is_pad": is_pad}

    def move_scene(self, batch: dict[str, np.ndarray], shift_px: np.ndarray, mm_per_px: float) -> np.ndarray:
        """Augment a batch in place to match frames shifted by `shift_px` (B, N, 2) (pixels, +x right,
        +y down; every camera alike, as `shift_images` draws them): the task scene moved in C0 under
        a fixed microscope by t = (dx, -dy) * mm_per_px (image x = C0 x, image up = C0 y). The state's
        x, y move by t, absolute in-plane targets too; offsets from the tip ('relative-xy') and
        height, roll and gripper stay. A state input without x, y ('relative-tool': offsets in the
        tool frame, which a translation leaves as they are) is not changed. Returns t (B, 2) in mm."""
        t = np.stack([shift_px[:, 0, 0], -shift_px[:, 0, 1]], axis=-1) * mm_per_px  # (B, 2)
        qs, ast = self.q_std[:2], self.a_std[:2]
        if self.action_mode not in STATE_INPUT:  # the full state: its x, y move with the scene
            batch["qpos"][:, :2] += (t / qs).astype(np.float32)
        if self.action_mode == "absolute":
            act = batch["action"][..., :2] + (t / ast)[:, None, :]
            batch["action"][..., :2] = np.where(batch["is_pad"][..., None], batch["action"][..., :2], act)
        return t
