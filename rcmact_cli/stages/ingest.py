"""Ingest: validate raw recordings (HDF5 or ROS bags) and write canonical episode files.

Each valid input becomes `OUT/<episode_id>.h5` (format rcmact-episode: the raw layout,
copied object by object by HDF5 itself, plus provenance) and a row of `OUT/manifest.json`,
which also lists every file with its SHA-256; OUT is built beside its final place and
published whole (core/folders.py). Source files are opened read-only and never modified.
An input folder that carries a manifest (`rcmact simulate demos` or `simulate rollout`
output) must match it; folders recorded elsewhere (the rig, bags) carry none.
"""

from __future__ import annotations

import re
import shutil
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Optional

import h5py

from rcmact_cli.core import formats as F
from rcmact_cli.core import folders as FD
from rcmact_cli.core import runs as RN
from rcmact_cli.core.config import ProgressFn, doc, progress_or_default
from rcmact_cli.core.errors import ConfigError, InputError
from rcmact_cli.core.raw import RawInfo, validate_raw

STAGE = "ingest"
COPIED_GROUPS = (F.PROPRIO, F.COMMAND, F.CONTROLLER, F.CAMERA, F.FIDUCIALS, F.PHANTOM, F.TRUTH)
COPIED_ATTRS = (F.A_EPISODE_ID, F.A_LENGTH_UNIT, F.A_MOTION_SCALE, F.A_SOURCE)
BAG_SUFFIXES = (".bag", ".mcap")
RAW_STAGES = ("simulate demos", "rollout")  # stages whose folders ingest reads (with a manifest)


@dataclass(frozen=True)
class IngestConfig:
    inputs: tuple[Path, ...] = doc(help="Raw episode files (.h5), ROS bags (.bag, .mcap, bag "
                                        "folders) or directories of them.")
    out: Path = doc(Path("ingested"), help="Output directory for episode files and manifest.json.")
    strict: bool = doc(False, help="Fail the whole run on the first invalid input instead of "
                                   "skipping it.")
    topic_map: Optional[Path] = doc(None, help="TOML topic map for ROS bags (which topic "
                                               "holds what; see docs/rosbags.md).")
    force: bool = doc(False, help="Replace an existing --out that is not a complete ingest output.")

    def __post_init__(self):
        if not self.inputs:
            raise ConfigError("inputs", [], "give at least one raw file or directory")


@dataclass
class IngestResult:
    out: Path
    episodes: list[dict] = field(default_factory=list)  # manifest rows
    rejected: list[dict] = field(default_factory=list)  # {"source", "error"}


def _is_bag(p: Path) -> bool:
    return p.suffix in BAG_SUFFIXES or (p.is_dir() and (p / "metadata.yaml").exists())


def expand_inputs(inputs: tuple[Path, ...]) -> tuple[list[Path], list[dict[str, str]]]:
    """Files and bag folders named by the inputs, directories expanded, in sorted order; and the
    manifests of the input folders that carry one (each checked against its files)."""
    found: list[Path] = []
    manifests: list[dict[str, str]] = []
    for p in map(Path, inputs):
        if not p.exists():
            raise InputError("not found", p)
        folder = p if p.is_dir() else p.parent
        if (folder / F.MANIFEST).exists() and not _is_bag(p):
            FD.verify_folder(folder, RAW_STAGES, ignore=(RN.FAILURES_FILE,))
            manifests.append(FD.manifest_record(folder))
        if p.is_dir() and not _is_bag(p):
            kids = sorted(c for c in p.iterdir() if not c.name.startswith(".") and
                          (c.suffix in (".h5", ".hdf5") or _is_bag(c)))
            if not kids:
                raise InputError("no raw episodes (*.h5, *.bag, *.mcap) in directory", p)
            found.extend(kids)
        else:
            found.append(p)
    return found, list({m["path"]: m for m in manifests}.values())


def safe_name(episode_id: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", episode_id).strip("._") or "episode"


def manifest_row(info: RawInfo, source: Path, sha: str, out_name: str) -> dict:
    return {
        "episode_id": info.episode_id, "file": out_name, "source": str(source), "sha256": sha,
        "duration_s": round(info.streams["proprio"].duration_s, 6),
        "overlap_s": round(info.overlap_s, 6), "n_fiducials": info.n_fiducials,
        "streams": {k: {**asdict(v), "duration_s": v.duration_s} for k, v in info.streams.items()},
        "encoding": info.encoding, "image_size": info.image_size, "problems": info.problems,
    }


def _convert_bag(bag: Path, cfg: IngestConfig, tmpdir: Path) -> Path:
    if cfg.topic_map is None:
        raise InputError("ROS bags need --topic-map MAP.toml (see docs/rosbags.md)", bag)
    from rcmact_cli.io import rosbag  # imported lazily: only bag users pay for rosbags

    out = tmpdir / (bag.stem + ".raw.h5")
    rosbag.bag_to_raw(bag, rosbag.load_topic_map(cfg.topic_map), out)
    return out


def _write_episode(src: h5py.File, dst_path: Path, config_json: dict, source: Path,
                   digest) -> str:
    """Copy the streams object by object; provenance last, once the source hash is known."""
    with F.create_h5(dst_path) as dst:
        F.copy_attrs(src.attrs, dst.attrs, COPIED_ATTRS)
        for g in COPIED_GROUPS:
            if g in src:
                src.copy(src[g], dst, name=g)
        sha = digest.result()
        F.write_provenance(dst, F.Provenance(format=F.EPISODE_FORMAT, stage=STAGE,
                                             config=config_json,
                                             inputs=[F.input_record(source, sha)]))
    return sha


def run(cfg: IngestConfig, progress: Optional[ProgressFn] = None) -> IngestResult:
    """Validate every input, then write the valid ones and the manifest."""
    progress = progress_or_default(progress)
    sources, manifests = expand_inputs(cfg.inputs)
    if any(cfg.out.resolve() == (s if s.is_dir() else s.parent).resolve() for s in map(Path, cfg.inputs)):
        raise InputError("output directory is an input directory; choose another --out", cfg.out)
    result = IngestResult(out=cfg.out)
    config_json = {"strict": cfg.strict, "topic_map": cfg.topic_map}
    with FD.FolderOutput(cfg.out, STAGE, cfg.force) as out:
        _ingest(cfg, sources, result, progress, out.path)
        _carry_phantom(sources, out.path)
        inputs = manifests + [F.input_record(e["source"], e["sha256"]) for e in result.episodes]
        out.publish(config_json, inputs, episodes=result.episodes, rejected=result.rejected)
    return result


def _ingest(cfg: IngestConfig, sources: list[Path], result: IngestResult,
            progress: ProgressFn, dest: Path) -> None:
    seen: dict[str, Path] = {}
    config_json = {"strict": cfg.strict, "topic_map": cfg.topic_map}
    with FD.scratch_folder(cfg.out) as tmp:
        valid: list[tuple[Path, Path, RawInfo, str]] = []
        for i, src in enumerate(sources):
            progress("validate", i, len(sources))
            try:
                h5path = _convert_bag(src, cfg, Path(tmp)) if _is_bag(src) else src
                with F.open_h5(h5path) as f:
                    info = validate_raw(f, src)
                if info.episode_id in seen:
                    raise InputError(f"episode_id {info.episode_id!r} already used by "
                                     f"{seen[info.episode_id]}", src, F.A_EPISODE_ID)
                seen[info.episode_id] = src
                valid.append((src, h5path, info, F.sha256_async(src)))
            except InputError as e:
                if cfg.strict:
                    raise
                result.rejected.append({"source": str(src), "error": str(e)})
        progress("validate", len(sources), len(sources))
        if not valid:
            raise InputError(f"no valid episodes among {len(sources)} input(s); first problem: "
                             f"{result.rejected[0]['error']}")
        for i, (src, h5path, info, digest) in enumerate(valid):
            progress("write", i, len(valid))
            name = safe_name(info.episode_id) + ".h5"
            with F.open_h5(h5path) as f:
                sha = _write_episode(f, dest / name, config_json, src, digest)
            result.episodes.append(manifest_row(info, src, sha, name))
        progress("write", len(valid), len(valid))


def _carry_phantom(sources: list[Path], out: Path) -> None:
    """Copy a phantom.json lying beside the inputs, so calibrate finds C0 downstream."""
    for d in dict.fromkeys(s.parent for s in sources):
        ph = d / F.PHANTOM_FILE
        if ph.is_file():
            F.read_phantom(ph)  # refuse a malformed one here, not three stages later
            with F.atomic_path(out / F.PHANTOM_FILE) as tmp:
                shutil.copyfile(ph, tmp)
            return
