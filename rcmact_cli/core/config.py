"""Frozen stage configs: one-line field docs that also feed `--help`."""

from __future__ import annotations

import dataclasses
import tomllib
import types
import typing
from pathlib import Path
from typing import Any, Callable, Optional

from rcmact_cli.core.errors import InputError


def doc(default: Any = dataclasses.MISSING, help: str = "", **kw) -> Any:
    """A dataclass field carrying its one-line description."""
    meta = {"help": help}
    if default is dataclasses.MISSING and "default_factory" not in kw:
        return dataclasses.field(metadata=meta, **kw)
    if default is dataclasses.MISSING:
        return dataclasses.field(metadata=meta, **kw)
    return dataclasses.field(default=default, metadata=meta, **kw)


def field_help(cls: type, name: str, with_default: bool = False) -> str:
    """The description of field `name` of config class `cls`; `with_default` appends its default
    (for options whose unset value is None, so that a --config file can set them)."""
    for f in dataclasses.fields(cls):
        if f.name == name:
            text = f.metadata.get("help", "")
            if with_default and f.default is not dataclasses.MISSING and f.default is not None:
                value = f.default
                text += f" Default: {'on' if value is True else 'off' if value is False else value}."
            return text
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
ProgressFn = Callable[..., None]


def no_progress(task: str, done: int, total: int, **fields) -> None:
    """The default progress callback: report nothing."""


def progress_or_default(progress: Optional[ProgressFn]) -> ProgressFn:
    return progress if progress is not None else no_progress


# --- experiments as files: a TOML file of overrides applied over a stage's preset config ----------
def _coerce(value: Any, hint: Any, where: str, path: Path) -> Any:
    """`value` from TOML as the field type `hint` (int, float, str, bool, Path, Optional, tuple)."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        errors = []
        for a in inner:
            try:
                return _coerce(value, a, where, path)
            except InputError as e:
                errors.append(e.reason)
        raise InputError(errors[0] if errors else f"cannot read {value!r}", path, where)
    if origin is tuple:
        if not isinstance(value, list):
            raise InputError(f"expected a list, got {value!r}", path, where)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], where, path) for v in value)
        if len(args) != len(value):
            raise InputError(f"expected {len(args)} values, got {value!r}", path, where)
        return tuple(_coerce(v, a, where, path) for v, a in zip(value, args))
    if hint is bool:
        if not isinstance(value, bool):
            raise InputError(f"expected true or false, got {value!r}", path, where)
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise InputError(f"expected an integer, got {value!r}", path, where)
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise InputError(f"expected a number, got {value!r}", path, where)
        return float(value)
    if hint is str:
        if isinstance(value, bool) or not isinstance(value, (str, int, float)):
            raise InputError(f"expected a string, got {value!r}", path, where)
        return str(value)
    if hint is Path:
        if not isinstance(value, str):
            raise InputError(f"expected a path string, got {value!r}", path, where)
        return Path(value)
    raise InputError(f"cannot be set from a file (type {hint})", path, where)


def apply_overrides(base: Any, data: dict[str, Any], path: Path, skip: tuple[str, ...] = (),
                    prefix: str = "") -> Any:
    """A copy of the frozen dataclass `base` with the values of `data` (one TOML document) applied:
    a nested dataclass field takes a table applied over its current value. Unknown keys, keys in
    `skip` (those a command takes as arguments) and values of the wrong type are errors naming
    the file and the key; the field's own checks run on the result."""
    hints = typing.get_type_hints(type(base))
    names = {f.name for f in dataclasses.fields(base)}
    changes: dict[str, Any] = {}
    for key, value in data.items():
        where = prefix + key
        if key not in names or key in skip:
            known = ", ".join(sorted(names - set(skip)))
            raise InputError(f"unknown key (this file may set: {known})", path, where)
        current = getattr(base, key)
        if dataclasses.is_dataclass(current):
            if not isinstance(value, dict):
                raise InputError("expected a table of settings", path, where)
            changes[key] = apply_overrides(current, value, path, prefix=where + ".")
        else:
            changes[key] = _coerce(value, hints[key], where, path)
    try:
        return dataclasses.replace(base, **changes)
    except InputError as e:
        raise InputError(e.reason, path, (prefix + e.field.lstrip("-").replace("-", "_")) if e.field else None) from None


def read_toml(path: Path) -> dict[str, Any]:
    """One TOML document; a missing, unreadable or malformed file is an InputError naming it."""
    path = Path(path)
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError("config file not found", path) from None
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"cannot read config file ({e})", path) from None
    except tomllib.TOMLDecodeError as e:
        raise InputError(f"not valid TOML ({e})", path) from None


def load_overrides(base: Any, path: Optional[Path], skip: tuple[str, ...] = ()) -> Any:
    """`base` with the TOML file at `path` applied (`apply_overrides`); `base` itself for None."""
    if path is None:
        return base
    return apply_overrides(base, read_toml(path), Path(path), skip)


def replace_given(base: Any, **changes: Any) -> Any:
    """`base` with the given `changes`, None values ignored (so unset command-line flags pass through)."""
    return dataclasses.replace(base, **{k: v for k, v in changes.items() if v is not None})
