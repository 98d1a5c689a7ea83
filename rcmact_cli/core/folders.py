"""Folder transactions: a stage's output folder is complete or absent.

A stage builds its output in a hidden folder beside the final one (`.<name>.build-<random>`),
writes `manifest.json` last (every file with its SHA-256, the stage, its config and its
inputs) and then moves the folder into place. An existing output is replaced whole: it is
first renamed aside (`.<name>.old-<pid>`), the new folder renamed in, the old one deleted; a
stage killed at any point leaves either the old folder, the new one, or no folder, and the
hidden leftovers are removed the next time a stage writes there. Stages read an input folder
only through `verify_folder`, which refuses a folder without a complete manifest or whose files
differ from it (missing, extra or changed), with one line naming the folder and what is wrong.

Fault-injection points (core/faults.py): `manifest` (the manifest written, the folder not yet
moved) and `swap` (the old folder moved aside, the new one not yet in place).
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any, Iterable, Iterator, Optional

from rcmact_cli import __version__
from rcmact_cli.core import formats as F
from rcmact_cli.core.config import to_jsonable
from rcmact_cli.core.errors import InputError
from rcmact_cli.core.faults import pause_point

BUILD, OLD = ".build-", ".old-"


# --- leftovers ---------------------------------------------------------------------------
def leftovers(final: Path) -> list[Path]:
    """Hidden build and old folders that a killed stage left beside `final`."""
    final = Path(final)
    if not final.parent.is_dir():
        return []
    return sorted(p for p in final.parent.iterdir()
                  if p.name.startswith(f".{final.name}{BUILD}") or p.name.startswith(f".{final.name}{OLD}"))


def remove_temp_files(directory: Path, names: Iterable[str] = ()) -> None:
    """Delete `.<name>.<random>.tmp` files an interrupted atomic write of `names` left in
    `directory` (all of them when `names` is empty)."""
    directory = Path(directory)
    if not directory.is_dir():
        return
    names = tuple(names)
    for p in directory.glob(".*.tmp"):
        if not names or any(p.name.startswith(f".{n}.") for n in names):
            p.unlink(missing_ok=True)


def _remove(p: Path) -> None:
    if p.is_dir() and not p.is_symlink():
        shutil.rmtree(p, ignore_errors=True)
    else:
        p.unlink(missing_ok=True)


# --- listing and hashing --------------------------------------------------------------------
# Markers a workflow engine puts into the folders it tracks (Snakemake's directory outputs),
# not part of a stage's output: never listed, never a stale or foreign file.
ENGINE_MARKERS = (".snakemake_timestamp",)


def folder_files(root: Path, ignore: Iterable[str] = ()) -> list[str]:
    """Relative paths (posix) of every file under root but the manifest and `ignore`d top-level
    names; an ignored name also covers the temp files of its interrupted atomic writes."""
    root = Path(root)
    ignore = tuple(ignore)
    out = []
    for p in sorted(root.rglob("*")):
        rel = p.relative_to(root)
        top = rel.parts[0]
        if top == F.MANIFEST or top in ENGINE_MARKERS or top in ignore or any(top.startswith(f".{n}.") and top.endswith(".tmp")
                                                      for n in ignore):
            continue
        if p.is_file() or p.is_symlink():
            out.append(rel.as_posix())
    return out


def file_records(root: Path, ignore: Iterable[str] = ()) -> list[dict[str, Any]]:
    """{path, sha256, bytes} of every file folder_files lists."""
    root = Path(root)
    return [{"path": rel, "sha256": F.sha256_file(root / rel), "bytes": (root / rel).stat().st_size}
            for rel in folder_files(root, ignore)]


def manifest_record(folder: Path) -> dict[str, str]:
    """The provenance row of an input folder: its manifest with the manifest's SHA-256."""
    return F.input_record(Path(folder) / F.MANIFEST)


def write_manifest(root: Path, stage: str, config: Any, inputs: list[dict[str, str]],
                   ignore: Iterable[str] = (), **extra: Any) -> dict[str, Any]:
    """Write root/manifest.json listing every file under root; returns it."""
    doc = {F.A_FORMAT: F.MANIFEST_FORMAT, F.A_VERSION: F.FORMAT_VERSION, F.A_STAGE: stage,
           F.A_RCMACT_VERSION: __version__, F.A_CONFIG: to_jsonable(config), F.A_INPUTS: inputs,
           "files": file_records(root, ignore), **extra}
    F.write_json(Path(root) / F.MANIFEST, doc)
    return doc


# --- reading a folder ---------------------------------------------------------------------
def read_manifest(folder: Path, stages: Iterable[str]) -> dict[str, Any]:
    """folder/manifest.json, checked for its format, version, stage and file list."""
    folder, stages = Path(folder), tuple(stages)
    path = folder / F.MANIFEST
    wanted = " or ".join(f"`rcmact {s}`" for s in stages)
    if not folder.is_dir():
        raise InputError("directory not found", folder)
    if not path.is_file():
        raise InputError(f"no {F.MANIFEST}: not a complete output of {wanted} (interrupted? run it "
                         "again)", folder)
    m = F.read_record(path, F.MANIFEST_FORMAT, "folder manifest")
    if m.get(F.A_STAGE) not in stages:
        raise InputError(f"written by `rcmact {m.get(F.A_STAGE)}`, expected {wanted}", path, F.A_STAGE)
    files = m.get("files")
    if not isinstance(files, list) or not all(isinstance(r, dict) and isinstance(r.get("path"), str)
                                              and isinstance(r.get("sha256"), str) for r in files):
        raise InputError("must be a list of {path, sha256}", path, "files")
    return m


def verify_folder(folder: Path, stages: Iterable[str], ignore: Iterable[str] = ()) -> dict[str, Any]:
    """The manifest of a complete stage output; refuses missing, extra and changed files.

    Returns the manifest with `sha256` added: {relative path: SHA-256} of the verified files,
    which stages use as their inputs' provenance instead of hashing them again."""
    folder = Path(folder)
    m = read_manifest(folder, stages)
    listed = {r["path"]: r["sha256"] for r in m["files"]}
    present = folder_files(folder, ignore)
    missing = sorted(set(listed) - set(present))
    extra = sorted(set(present) - set(listed))

    def more(names: list[str]) -> str:
        return f" (and {len(names) - 1} more)" if len(names) > 1 else ""

    if missing:
        raise InputError(f"{missing[0]}{more(missing)} listed in {F.MANIFEST} is missing", folder)
    if extra:
        raise InputError(f"{extra[0]}{more(extra)} is not in {F.MANIFEST} (a stale or foreign file; "
                         "re-run the stage that wrote the folder)", folder)
    for rel, sha in listed.items():
        if F.sha256_file(folder / rel) != sha:
            raise InputError(f"{rel} differs from its SHA-256 in {F.MANIFEST} (changed since it was "
                             "written)", folder)
    m["sha256"] = listed
    return m


def input_folder(path: Path, stages: Iterable[str], ignore: Iterable[str] = ()) -> tuple[Path, dict[str, Any]]:
    """(folder, verified manifest) of an input given as a folder or as one file inside one."""
    path = Path(path)
    folder = path.parent if path.is_file() else path
    return folder, verify_folder(folder, stages, ignore)


# --- writing a folder ---------------------------------------------------------------------
class FolderOutput:
    """A stage output folder built beside its final place and published in one step.

        with FolderOutput(cfg.out, STAGE, cfg.force) as out:
            ... write files under out.path ...
            out.publish(config, inputs)

    An existing folder at the final place is replaced whole if it is a complete output of
    the same stage or empty; anything else is refused unless `force`.
    """

    def __init__(self, final: Path, stage: str, force: bool = False, ignore: Iterable[str] = ()):
        self.final, self.stage, self.force, self.ignore = Path(final), stage, force, tuple(ignore)
        self.path: Optional[Path] = None
        self.manifest: Optional[dict[str, Any]] = None

    def __enter__(self) -> "FolderOutput":
        for p in leftovers(self.final):
            _remove(p)
        self._check_replaceable()
        self.final.parent.mkdir(parents=True, exist_ok=True)
        self.path = Path(tempfile.mkdtemp(prefix=f".{self.final.name}{BUILD}", dir=self.final.parent))
        os.chmod(self.path, 0o777 & ~_umask())
        return self

    def __exit__(self, *exc) -> None:
        if self.path is not None and self.path.exists():
            _remove(self.path)  # not published: nothing of this run stays

    def _check_replaceable(self) -> None:
        f = self.final
        if not f.exists() and not f.is_symlink():
            return
        if not f.is_dir():
            raise InputError("exists and is not a directory; choose another --out", f)
        if self.force or not any(f.iterdir()):
            return
        try:
            read_manifest(f, (self.stage,))
        except InputError:
            raise InputError(f"holds files that are not a complete `rcmact {self.stage}` output; "
                             "pass --force to replace it, or choose another --out", f) from None

    def publish(self, config: Any, inputs: list[dict[str, str]], **extra: Any) -> dict[str, Any]:
        """Write the manifest (last) and move the folder into place."""
        assert self.path is not None
        self.manifest = write_manifest(self.path, self.stage, config, inputs, self.ignore, **extra)
        pause_point("manifest")
        old = None
        if self.final.exists() or self.final.is_symlink():
            old = self.final.parent / f".{self.final.name}{OLD}{os.getpid()}"
            _remove(old)
            os.rename(self.final, old)
            pause_point("swap")
        os.rename(self.path, self.final)
        self.path = None
        if old is not None:
            _remove(old)
        return self.manifest


def _umask() -> int:
    u = os.umask(0)
    os.umask(u)
    return u


@contextlib.contextmanager
def scratch_folder(final: Path) -> Iterator[Path]:
    """A temporary folder beside `final` for intermediate files, removed afterwards (and, if
    the stage is killed, as a leftover the next time a stage writes `final`)."""
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}{BUILD}scratch-", dir=final.parent))
    try:
        yield tmp
    finally:
        _remove(tmp)
