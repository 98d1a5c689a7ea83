"""Export: synced or calibrated episodes as a LeRobot dataset (format v3.0, lerobot >= 0.4).

Each episode's rows become frames at the episode's grid rate: `observation.state` = qpos and
`action` = the target state (5-D, float32, mm / rad / 0..1, in C0 for calibrated input), both
cameras as H.264 videos `observation.images.<cam>`, one task text for every frame. The rows
exported are the ones training uses, from `task_start_index` on (the fiducial touches before
it calibrate the episode, they are not the task), unless `all_rows` is set.

A row's `timestamp` is its frame index / fps, which is where its frame sits in the video. A
synced grid can skip rows whose frames were missing (docs/formats.md); such a skip is kept
as consecutive frames, exactly as rcmact's own training reads the rows, and each episode's
count of skips is recorded in meta/rcmact.json.

The dataset is written into a temporary folder beside `out` and renamed into place when
complete; `out` may only be replaced if it holds an earlier rcmact export.
"""

from __future__ import annotations

import re
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np

from rcmact_cli.core import folders as FD
from rcmact_cli.core import formats as F
from rcmact_cli.core import lerobot as L
from rcmact_cli.core.config import ProgressFn, doc, progress_or_default
from rcmact_cli.core.errors import ConfigError, InputError
from rcmact_cli.policy.data import EpisodeInfo, scan_episodes

STAGE = "export"
EXPORT_FORMAT = "rcmact-lerobot-export"
PROVENANCE_FILE = "meta/rcmact.json"
DEFAULT_TASK = "grasp the black ring and place it onto the orange ring"  # the paper's task (Sec. III-A)
BLOCK_FRAMES = 64  # frames read, encoded and sampled per step, per camera
REPO_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*/[A-Za-z0-9][A-Za-z0-9._-]*$")


@dataclass(frozen=True)
class ExportConfig:
    episodes: Path = doc(Path("calibrated"), help="Synced or calibrated episodes: a directory of "
                                                  "*.h5 files or one file.")
    out: Path = doc(Path("lerobot"), help="Dataset root to write (LeRobotDataset(repo_id, root=OUT)).")
    repo_id: Optional[str] = doc(None, help="Dataset name as namespace/name, recorded in the "
                                            "dataset card (default: rcmact/<out folder name>).")
    task: str = doc(DEFAULT_TASK, help="Task text of every frame.")
    robot_type: str = doc("rcmact", help="robot_type recorded in meta/info.json.")
    all_rows: bool = doc(False, help="Export every row, the fiducial touches before "
                                     "task_start_index included.")
    crf: int = doc(18, help="H.264 constant rate factor, 0 (best) to 51.")
    gop: int = doc(2, help="Frames between video keyframes.")
    data_file_mb: float = doc(100.0, help="Start a new data file past this size, in MB.")
    video_file_mb: float = doc(200.0, help="Start a new video file past this size, in MB.")

    def __post_init__(self):
        if self.repo_id is not None and (not REPO_ID.match(self.repo_id) or len(self.repo_id) > 96):
            raise ConfigError("repo_id", self.repo_id, "expected namespace/name of letters, digits, "
                                                        "'.', '_' or '-' (at most 96 characters)")
        if not self.task.strip():
            raise ConfigError("task", self.task, "task text must not be empty")
        if not 0 <= self.crf <= 51:
            raise ConfigError("crf", self.crf, "crf must be in 0..51")
        if self.gop < 1:
            raise ConfigError("gop", self.gop, "gop must be at least 1")
        for name in ("data_file_mb", "video_file_mb"):
            if not getattr(self, name) > 0:
                raise ConfigError(name, getattr(self, name), "file size limit must be positive")

    @property
    def resolved_repo_id(self) -> str:
        return self.repo_id or f"rcmact/{self.out.resolve().name}"


@dataclass
class ExportResult:
    out: Path
    repo_id: str
    fps: int
    total_frames: int
    episodes: list[dict] = field(default_factory=list)
    files: list[str] = field(default_factory=list)  # relative to out


def integer_fps(info: EpisodeInfo) -> int:
    """The episode's grid rate as LeRobot's integer fps; refuses a fractional rate."""
    fps = round(info.rate_hz)
    if fps < 1 or abs(info.rate_hz - fps) > 1e-6:
        raise InputError(f"rate {info.rate_hz:g} Hz is not a whole number of frames per second, "
                         "which LeRobot's fps must be; sync with --rate N", info.path, F.A_RATE_HZ)
    return fps


def check_out(out: Path, inputs: Path) -> None:
    """Refuse an `out` that is the input, or a non-empty folder that is not an earlier export."""
    if out.resolve() == inputs.resolve() or inputs.resolve().is_relative_to(out.resolve()):
        raise InputError("output folder holds the input episodes; choose another --out", out)
    if out.is_file() or (out.is_dir() and any(out.iterdir()) and not (out / PROVENANCE_FILE).is_file()):
        raise InputError("exists and is not an rcmact LeRobot export; choose another --out", out)


def features(cameras: tuple[str, ...], hw: tuple[int, int], fps: int) -> dict[str, dict]:
    ft = {L.OBS_STATE: L.vector_feature(F.Q_LABELS), L.ACTION: L.vector_feature(F.Q_LABELS)}
    for cam in cameras:
        ft[L.video_key(cam)] = L.video_feature(hw[0], hw[1], fps)
    return L.with_bookkeeping(ft)


def export_episode(info: EpisodeInfo, index: int, first_frame: int, cfg: ExportConfig, fps: int,
                   ft: dict[str, dict], videos: dict[str, L.VideoWriter], progress: ProgressFn,
                   task: str) -> tuple[object, dict, dict]:
    """Append one episode's frames to the open videos; its data table, stats and record."""
    start = 0 if cfg.all_rows else info.task_start
    stats: dict[str, dict] = {}
    with F.open_h5(info.path) as f:
        qpos, action, t_ns = f[F.S_QPOS][start:], f[F.S_ACTION][start:], f[F.S_T_NS][start:]
        n = len(qpos)
        want = L.sample_indices(n)
        for ci, cam in enumerate(info.cameras):
            ds = f[F.image_key(cam)]
            for s in range(0, n, BLOCK_FRAMES):
                videos[cam].write(ds[start + s:start + min(n, s + BLOCK_FRAMES)])
                progress(task, ci * n + min(n, s + BLOCK_FRAMES), len(info.cameras) * n)
            # one sampled frame at a time, each subsampled first: memory stays small at any size
            stats[L.video_key(cam)] = L.image_stats(np.stack([L.stats_frame(ds[start + i]) for i in want]))
    frame_index = np.arange(n, dtype=np.int64)
    columns = {L.OBS_STATE: qpos, L.ACTION: action, L.TIMESTAMP: frame_index / fps,
               L.FRAME_INDEX: frame_index, L.EPISODE_INDEX: np.full(n, index, np.int64),
               L.INDEX: first_frame + frame_index, L.TASK_INDEX: np.zeros(n, np.int64)}
    for k, x in columns.items():  # the stats of the values as stored (float32 where the feature is)
        stats[k] = L.vector_stats(np.asarray(x, dtype=ft[k]["dtype"]))
    record = {"episode_index": index, "episode_id": info.episode_id, "file": info.path.name,
              "sha256": info.sha256, "first_row": start, "frames": n,
              "skipped_grid_steps": int(np.maximum(np.round(np.diff(t_ns) * fps / 1e9) - 1, 0).sum())}
    return L.data_table(columns, ft), stats, record


class Files:
    """The data file and each camera's video file being written, numbered in order; the next
    episode starts a new file once the current one has reached its size limit, as lerobot's
    writer does, so a file ends at most one episode past the limit."""

    def __init__(self, root: Path, cfg: ExportConfig, ft: dict[str, dict], cameras: tuple[str, ...],
                 size: tuple[int, int], fps: int):
        self.root, self.cfg, self.ft, self.size, self.fps = root, cfg, ft, size, fps
        self.written: list[str] = []
        self.data_n, self.data = 0, self._open_data(0)
        self.video_n = {c: 0 for c in cameras}
        self.videos = {c: self._open_video(c, 0) for c in cameras}

    def _open_data(self, n: int):
        import pyarrow.parquet as pq

        rel = L.DATA_PATH.format(**L.chunk_file(n))
        self.written.append(rel)
        (self.root / rel).parent.mkdir(parents=True, exist_ok=True)
        self.data_path = self.root / rel
        return pq.ParquetWriter(self.data_path, L.data_schema(self.ft), compression="snappy")

    def _open_video(self, cam: str, n: int) -> L.VideoWriter:
        rel = L.VIDEO_PATH.format(video_key=L.video_key(cam), **L.chunk_file(n))
        self.written.append(rel)
        return L.VideoWriter(self.root / rel, *self.size, self.fps, self.cfg.crf, self.cfg.gop)

    def roll(self) -> None:
        """Start the next file of each kind whose current file has reached its limit."""
        if self.data_path.stat().st_size / 2 ** 20 >= self.cfg.data_file_mb:
            self.data.close()
            self.data_n += 1
            self.data = self._open_data(self.data_n)
        for cam, vw in self.videos.items():
            if vw.size_mb() >= self.cfg.video_file_mb:
                vw.close()
                self.video_n[cam] += 1
                self.videos[cam] = self._open_video(cam, self.video_n[cam])

    def episode_row(self, index: int, n: int, first_frame: int, task: str) -> dict:
        """The episode's row of meta/episodes: where its rows and frames are, before writing them."""
        row = {"episode_index": index, "tasks": [task], "length": n,
               **{f"data/{k}": v for k, v in L.chunk_file(self.data_n).items()},
               "dataset_from_index": first_frame, "dataset_to_index": first_frame + n}
        for cam, vw in self.videos.items():
            key = L.video_key(cam)
            row.update({f"videos/{key}/{k}": v for k, v in L.chunk_file(self.video_n[cam]).items()})
            row[f"videos/{key}/from_timestamp"] = vw.frames / self.fps
            row[f"videos/{key}/to_timestamp"] = (vw.frames + n) / self.fps
        return row

    def close(self) -> None:
        self.data.close()
        for vw in self.videos.values():
            vw.close()


def run(cfg: ExportConfig, progress: Optional[ProgressFn] = None) -> ExportResult:
    """Export every episode of `cfg.episodes` into the LeRobot dataset `cfg.out`."""
    progress = progress_or_default(progress)
    check_out(cfg.out, cfg.episodes)
    FD.input_folder(cfg.episodes, ("sync", "calibrate"))  # a complete sync or calibrate output only
    infos = scan_episodes(F.list_h5(cfg.episodes, "synced or calibrated episodes"))
    fps = integer_fps(infos[0])
    h, w = infos[0].frame_hw
    if h % 2 or w % 2:
        raise InputError(f"frames are {w}x{h}; H.264 in yuv420p needs an even width and height "
                         "(sync with --image-size)", infos[0].path, F.image_key(infos[0].cameras[0]))
    ft = features(infos[0].cameras, (h, w), fps)
    parent = cfg.out.resolve().parent
    parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{cfg.out.name}.", suffix=".tmp", dir=parent))
    try:
        result = ExportResult(out=cfg.out, repo_id=cfg.resolved_repo_id, fps=fps, total_frames=0)
        files = Files(tmp, cfg, ft, infos[0].cameras, (w, h), fps)
        rows, ep_stats = [], []
        for i, info in enumerate(infos):
            if i:
                files.roll()
            n = info.rows - (0 if cfg.all_rows else info.task_start)
            row = files.episode_row(i, n, result.total_frames, cfg.task)
            table, stats, record = export_episode(info, i, result.total_frames, cfg, fps, ft, files.videos,
                                                  progress, f"export {i + 1}/{len(infos)} {info.episode_id}")
            files.data.write_table(table)
            row.update(L.stats_columns(stats))
            row.update({"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0})
            rows.append(row)
            ep_stats.append(stats)
            result.episodes.append(record)
            result.total_frames += n
        files.close()
        result.files = files.written + [L.EPISODES_PATH.format(**L.chunk_file(0)), L.TASKS_PATH,
                                        L.INFO_PATH, L.STATS_PATH, PROVENANCE_FILE, CARD_FILE]
        L.write_parquet_rows(tmp / L.EPISODES_PATH.format(**L.chunk_file(0)), rows)
        L.write_tasks(tmp / L.TASKS_PATH, [cfg.task])
        F.write_json(tmp / L.INFO_PATH, L.info(fps, ft, cfg.robot_type, len(infos), result.total_frames, 1,
                                               cfg.data_file_mb, cfg.video_file_mb))
        F.write_json(tmp / L.STATS_PATH, L.stats_json(L.aggregate_stats(ep_stats)))
        prov = F.Provenance(format=EXPORT_FORMAT, stage=STAGE, config=config_json(cfg),
                            inputs=[F.input_record(e.path, e.sha256) for e in infos])
        F.write_json(tmp / PROVENANCE_FILE, {**prov.to_json(), "repo_id": result.repo_id,
                                             "lerobot_codebase_version": L.CODEBASE_VERSION,
                                             "units": UNITS, "episodes": result.episodes})
        (tmp / CARD_FILE).write_text(card(result, infos[0]))
        replace_dir(tmp, cfg.out)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)
    return result


CARD_FILE = "README.md"
UNITS = {"x": "mm", "y": "mm", "z": "mm", "theta": "rad (instrument roll, unwrapped)",
         "gripper": "0 open .. 1 closed"}


def config_json(cfg: ExportConfig) -> dict:
    return {"repo_id": cfg.resolved_repo_id, "task": cfg.task, "robot_type": cfg.robot_type,
            "all_rows": cfg.all_rows, "crf": cfg.crf, "gop": cfg.gop,
            "data_file_mb": cfg.data_file_mb, "video_file_mb": cfg.video_file_mb}


def card(res: ExportResult, first: EpisodeInfo) -> str:
    """A short dataset card: what the dataset is and how to load it."""
    frame = "C0 (calibrated)" if first.format == F.CALIBRATED_FORMAT else "the robot frame of each episode"
    return (f"# {res.repo_id}\n\nLeRobot dataset (codebase {L.CODEBASE_VERSION}) exported by rcmact "
            f"from {len(res.episodes)} {first.format} episode(s): {res.total_frames} frames at "
            f"{res.fps} fps, cameras {', '.join(first.cameras)}.\n\n`observation.state` and `action` "
            f"are x, y, z (mm, in {frame}), theta (rad) and gripper (0 open .. 1 closed). "
            f"Provenance: `{PROVENANCE_FILE}`.\n\n```python\nfrom lerobot.datasets.lerobot_dataset import "
            f"LeRobotDataset\nds = LeRobotDataset(\"{res.repo_id}\", root=\"{res.out}\")\n```\n")


def replace_dir(tmp: Path, out: Path) -> None:
    """Move the finished dataset onto `out`, removing an earlier export there."""
    if out.exists():
        old = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".old", dir=out.resolve().parent))
        old.rmdir()
        out.rename(old)
        tmp.rename(out)
        shutil.rmtree(old)
    else:
        tmp.rename(out)
