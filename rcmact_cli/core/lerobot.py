"""The LeRobot dataset format v3.0 (read by lerobot 0.4 and later), written without lerobot.

Layout of a dataset root as `LeRobotDataset(repo_id, root=DIR)` reads it (lerobot 0.4.4,
`lerobot/datasets/utils.py` and `lerobot_dataset.py`; docs/formats.md):

    meta/info.json                              codebase_version, fps, features, totals, path templates
    meta/stats.json                             per feature: min max mean std count q01 q10 q50 q90 q99
    meta/tasks.parquet                          task text (a pandas index) -> task_index
    meta/episodes/chunk-CCC/file-FFF.parquet    one row per episode: length, where its rows and frames sit, stats
    data/chunk-CCC/file-FFF.parquet             one row per frame, episodes one after another
    videos/<video_key>/chunk-CCC/file-FFF.mp4   one camera's frames, episodes one after another

Statistics follow lerobot's `compute_stats.py`: vectors over every frame of an episode, images
per channel over frames sampled by its heuristic, in [0, 1] with shape (3, 1, 1); the dataset's
figures pool the episodes' (count-weighted means, pooled variance, count-weighted quantiles).
Quantiles are exact here, where lerobot approximates them from histograms.

pyarrow and PyAV are imported inside the functions that use them, so importing this module
(and starting the CLI) stays cheap.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Sequence

import numpy as np

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000  # files per chunk folder
INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
CHUNK_FILE = "chunk-{chunk_index:03d}/file-{file_index:03d}"
EPISODES_PATH = "meta/episodes/" + CHUNK_FILE + ".parquet"
DATA_PATH = "data/" + CHUNK_FILE + ".parquet"
VIDEO_PATH = "videos/{video_key}/" + CHUNK_FILE + ".mp4"

OBS_STATE = "observation.state"
ACTION = "action"
TIMESTAMP = "timestamp"
FRAME_INDEX = "frame_index"
EPISODE_INDEX = "episode_index"
INDEX = "index"
TASK_INDEX = "task_index"
BOOKKEEPING = {TIMESTAMP: "float32", FRAME_INDEX: "int64", EPISODE_INDEX: "int64", INDEX: "int64",
               TASK_INDEX: "int64"}
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
STAT_NAMES = ("min", "max", "mean", "std", "count") + tuple(f"q{round(q * 100):02d}" for q in QUANTILES)

# H.264 in yuv420p: decoded by torchcodec and PyAV (lerobot's two backends) and by browsers.
# A keyframe every 2 frames, as lerobot encodes, so a random frame costs at most two decodes.
VIDEO_CODEC = "h264"
VIDEO_ENCODER = "libx264"
PIX_FMT = "yuv420p"


def video_key(cam: str) -> str:
    """The feature key of camera `cam`'s frames."""
    return f"observation.images.{cam}"


def chunk_file(n: int) -> dict[str, int]:
    """Chunk and file index of the n-th file of one kind (CHUNKS_SIZE files per chunk)."""
    return {"chunk_index": n // CHUNKS_SIZE, "file_index": n % CHUNKS_SIZE}


# --- features and info.json ------------------------------------------------------------
def vector_feature(names: Sequence[str]) -> dict[str, Any]:
    return {"dtype": "float32", "shape": [len(names)], "names": list(names)}


def video_feature(height: int, width: int, fps: int) -> dict[str, Any]:
    return {"dtype": "video", "shape": [height, width, 3], "names": ["height", "width", "channels"],
            "info": {"video.height": height, "video.width": width, "video.codec": VIDEO_CODEC,
                     "video.pix_fmt": PIX_FMT, "video.is_depth_map": False, "video.fps": fps,
                     "video.channels": 3, "has_audio": False}}


def with_bookkeeping(features: dict[str, dict]) -> dict[str, dict]:
    """`features` plus the per-frame columns every LeRobot dataset carries."""
    return {**features, **{k: {"dtype": d, "shape": [1], "names": None} for k, d in BOOKKEEPING.items()}}


def info(fps: int, features: dict[str, dict], robot_type: str, episodes: int, frames: int,
         tasks: int, data_file_mb: float, video_file_mb: float) -> dict[str, Any]:
    """meta/info.json."""
    return {"codebase_version": CODEBASE_VERSION, "robot_type": robot_type,
            "total_episodes": episodes, "total_frames": frames, "total_tasks": tasks,
            "chunks_size": CHUNKS_SIZE, "data_files_size_in_mb": data_file_mb,
            "video_files_size_in_mb": video_file_mb, "fps": fps,
            "splits": {"train": f"0:{episodes}"}, "data_path": DATA_PATH, "video_path": VIDEO_PATH,
            "features": features}


# --- statistics ------------------------------------------------------------------------
def vector_stats(x: np.ndarray) -> dict[str, np.ndarray]:
    """Stats of a (T,) or (T, D) feature over its T frames; (1,) or (D,) arrays."""
    x2 = x.reshape(len(x), -1)
    out = {"min": x2.min(0), "max": x2.max(0), "mean": x2.mean(0, dtype=np.float64),
           "std": x2.std(0, dtype=np.float64), "count": np.array([len(x)], np.int64)}
    for name, q in zip(STAT_NAMES[5:], QUANTILES):
        out[name] = np.quantile(x2.astype(np.float64), q, axis=0)
    return out


def sample_indices(n: int) -> np.ndarray:
    """The frames lerobot samples for image stats: n**0.75 of them, 100 to 10,000."""
    k = max(min(n, 100), min(int(n ** 0.75), 10_000))
    return np.round(np.linspace(0, n - 1, k)).astype(int)


def stats_frame(img: np.ndarray) -> np.ndarray:
    """A (H, W, 3) frame as lerobot's image stats see it: every k-th pixel of frames 300 px or
    larger, so about 150 px remain."""
    h, w = img.shape[:2]
    if max(h, w) < 300:
        return img
    step = int(max(h, w) / 150)
    return img[::step, ::step]


def image_stats(frames: np.ndarray) -> dict[str, np.ndarray]:
    """Per-channel stats of (N, h, w, 3) uint8 frames (each through `stats_frame`) in [0, 1],
    shape (3, 1, 1); count N."""
    px = frames.reshape(-1, 3).astype(np.float64) / 255.0  # (N·h·w, 3)
    out = {"min": px.min(0), "max": px.max(0), "mean": px.mean(0), "std": px.std(0)}
    for name, q in zip(STAT_NAMES[5:], QUANTILES):
        out[name] = np.quantile(px, q, axis=0)
    out = {k: v.reshape(3, 1, 1) for k, v in out.items()}
    out["count"] = np.array([len(frames)], np.int64)
    return out


def aggregate_stats(per_episode: Sequence[dict[str, dict[str, np.ndarray]]]) -> dict[str, dict[str, np.ndarray]]:
    """Pool episode stats as lerobot's `aggregate_stats` does."""
    out = {}
    for key in per_episode[0]:
        s = [e[key] for e in per_episode]
        counts = np.stack([e["count"] for e in s]).astype(np.float64)  # (E, 1)
        means = np.stack([e["mean"] for e in s])
        w = counts.reshape((-1,) + (1,) * (means.ndim - 1))
        total = counts.sum()
        mean = (means * w).sum(0) / total
        var = ((np.stack([e["std"] for e in s]) ** 2 + (means - mean) ** 2) * w).sum(0) / total
        agg = {"min": np.min(np.stack([e["min"] for e in s]), 0),
               "max": np.max(np.stack([e["max"] for e in s]), 0),
               "mean": mean, "std": np.sqrt(var), "count": np.array([int(total)], np.int64)}
        for name in STAT_NAMES[5:]:
            agg[name] = (np.stack([e[name] for e in s]) * w).sum(0) / total
        out[key] = agg
    return out


def stats_json(stats: dict[str, dict[str, np.ndarray]]) -> dict[str, dict[str, Any]]:
    return {k: {s: v.tolist() for s, v in d.items()} for k, d in stats.items()}


def stats_columns(stats: dict[str, dict[str, np.ndarray]]) -> dict[str, Any]:
    """One episode's stats as the `stats/<feature>/<stat>` columns of its episodes row."""
    return {f"stats/{k}/{s}": v.tolist() for k, d in stats.items() for s, v in d.items()}


# --- parquet ---------------------------------------------------------------------------
def hf_features(features: dict[str, dict]) -> dict[str, Any]:
    """The `datasets.Features` JSON of the data files' non-video columns (stored in their schema
    metadata, as the `datasets` library writes it)."""
    out = {}
    for k, ft in features.items():
        if ft["dtype"] == "video":
            continue
        value = {"dtype": ft["dtype"], "_type": "Value"}
        out[k] = value if ft["shape"] == [1] else {"feature": value, "length": ft["shape"][0], "_type": "List"}
    return out


def data_schema(features: dict[str, dict]):
    """The arrow schema of data/*.parquet: fixed-size float32 lists for vectors, scalars otherwise."""
    import pyarrow as pa

    fields = []
    for k, ft in features.items():
        if ft["dtype"] == "video":
            continue
        t = pa.from_numpy_dtype(np.dtype(ft["dtype"]))
        fields.append(pa.field(k, t if ft["shape"] == [1] else pa.list_(t, ft["shape"][0])))
    meta = {"huggingface": json.dumps({"info": {"features": hf_features(features)}})}
    return pa.schema(fields, metadata=meta)


def data_table(columns: dict[str, np.ndarray], features: dict[str, dict]):
    """A data table from per-frame arrays, (T,) scalars and (T, D) vectors, in `features`' dtypes."""
    import pyarrow as pa

    schema = data_schema(features)
    arrays = []
    for f in schema:
        x = np.ascontiguousarray(columns[f.name], dtype=features[f.name]["dtype"])
        arrays.append(pa.FixedSizeListArray.from_arrays(pa.array(x.ravel()), x.shape[1])
                      if x.ndim == 2 else pa.array(x))
    return pa.Table.from_arrays(arrays, schema=schema)


def write_parquet_rows(path: Path, rows: list[dict[str, Any]]) -> None:
    """Write dict rows (one schema) to a parquet file, snappy-compressed as lerobot writes."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pylist(rows), path, compression="snappy")


def write_tasks(path: Path, tasks: Sequence[str]) -> None:
    """meta/tasks.parquet: a `task_index` column indexed by the task text. The pandas metadata
    makes `pandas.read_parquet` restore the text as the index, as lerobot's loader expects."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    pandas_meta = {
        "index_columns": ["__index_level_0__"],
        "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode",
                            "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
        "columns": [{"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
                     "numpy_type": "int64", "metadata": None},
                    {"name": None, "field_name": "__index_level_0__", "pandas_type": "unicode",
                     "numpy_type": "object", "metadata": None}],
        "attributes": {}, "creator": {"library": "pyarrow", "version": pa.__version__},
    }
    schema = pa.schema([pa.field("task_index", pa.int64()), pa.field("__index_level_0__", pa.string())],
                       metadata={"pandas": json.dumps(pandas_meta)})
    table = pa.Table.from_arrays([pa.array(range(len(tasks)), pa.int64()), pa.array(list(tasks))],
                                 schema=schema)
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, path, compression="snappy")


# --- video -----------------------------------------------------------------------------
class VideoWriter:
    """One camera's mp4 file, frames appended episode after episode at a constant `fps`."""

    def __init__(self, path: Path, width: int, height: int, fps: int, crf: int, gop: int):
        import av

        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self.frames = 0
        self._container = av.open(str(path), "w")
        self._stream = self._container.add_stream(VIDEO_ENCODER, rate=fps)
        self._stream.width, self._stream.height, self._stream.pix_fmt = width, height, PIX_FMT
        # No B-frames: every frame's presentation time is its index / fps from the first packet.
        self._stream.options = {"crf": str(crf), "g": str(gop), "bf": "0"}
        self._av = av

    def write(self, frames: np.ndarray) -> None:
        """Append (N, H, W, 3) uint8 RGB frames."""
        for img in frames:
            frame = self._av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")
            self._container.mux(self._stream.encode(frame))
        self.frames += len(frames)

    def size_mb(self) -> float:
        return self.path.stat().st_size / 2 ** 20

    def close(self) -> None:
        self._container.mux(self._stream.encode())
        self._container.close()


def read_video(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Every frame of an mp4 file as (N, H, W, 3) uint8 RGB, and their times in s."""
    import av

    with av.open(str(path)) as c:
        s = c.streams.video[0]
        frames, times = [], []
        for f in c.decode(s):
            frames.append(f.to_ndarray(format="rgb24"))
            times.append(float(f.pts * f.time_base))
    return np.stack(frames), np.asarray(times)
