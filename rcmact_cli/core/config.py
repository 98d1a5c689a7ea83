"""Frozen stage configs: one-line field docs that also feed `--help`."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any


def doc(default: Any = dataclasses.MISSING, help: str = "", **kw) -> Any:
    """A dataclass field carrying its one-line description."""
    meta = {"help": help}
    if default is dataclasses.MISSING and "default_factory" not in kw:
        return dataclasses.field(metadata=meta, **kw)
    if default is dataclasses.MISSING:
        return dataclasses.field(metadata=meta, **kw)
    return dataclasses.field(default=default, metadata=meta, **kw)


def field_help(cls: type, name: str) -> str:
    """The description of field `name` of config class `cls`."""
    for f in dataclasses.fields(cls):
        if f.name == name:
            return f.metadata.get("help", "")
    raise KeyError(name)


def to_jsonable(obj: Any) -> Any:
    """Turn dataclasses, paths, numpy values and tuples into JSON-ready values."""
    import numpy as np

    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, float) and obj != obj:  # NaN is not JSON
        return None
    return obj


# A stage reports progress through this callback: (task description, done, total, **fields);
# fields (e.g. loss=...) are extra columns. The command layer supplies a rich progress bar;
# tests pass nothing.
from typing import Callable, Optional  # noqa: E402

ProgressFn = Callable[..., None]


def no_progress(task: str, done: int, total: int, **fields) -> None:
    """The default progress callback: report nothing."""


def progress_or_default(progress: Optional[ProgressFn]) -> ProgressFn:
    return progress if progress is not None else no_progress
