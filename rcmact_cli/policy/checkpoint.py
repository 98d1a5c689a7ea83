"""Policy checkpoints: one torch file holding weights, config, normalisation and training state.

The file is enough to deploy (STYLE.md rule 9): `policy_config`, `stats`, `cameras`,
`rate_hz` and `method` travel with the weights. It is written atomically and read with
`weights_only=True`, so loading a checkpoint never executes code.
"""

from __future__ import annotations

import sys
import warnings
from pathlib import Path
from typing import TYPE_CHECKING, Any

from rcmact_cli import __version__
from rcmact_cli.core.errors import InputError
from rcmact_cli.core.formats import atomic_path, require
from rcmact_cli.core.runs import CHECKPOINT_FORMAT, CHECKPOINT_VERSION

if TYPE_CHECKING:
    import torch  # imported by the two functions that read and write: not with the CLI

REQUIRED_KEYS = ("policy_config", "model", "stats", "cameras", "rate_hz", "state_dim", "action_dim")


def save_checkpoint(path: str | Path, payload: dict[str, Any]) -> None:
    """Write `payload` (plus format stamps) to `path` atomically."""
    import torch

    data = {"format": CHECKPOINT_FORMAT, "format_version": CHECKPOINT_VERSION, "rcmact_version": __version__}
    data.update(payload)
    # Saved through a file object: torch names the zip's root folder after a path it is given
    # (here a random temp name), after nothing for a stream. And every string interned: pickle
    # shares a string object seen twice, so whether two equal keys were one object (the code's
    # literals) or two (read back on --resume) would otherwise change the bytes of equal payloads.
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        torch.save(_interned(data), fh)


def _interned(obj: Any) -> Any:
    """A copy of a payload's containers with every string interned (tensors untouched)."""
    if isinstance(obj, str):
        return sys.intern(obj)
    if isinstance(obj, dict):
        out = type(obj)((_interned(k), _interned(v)) for k, v in obj.items())
        if hasattr(obj, "_metadata"):  # a state dict's module versions
            out._metadata = _interned(obj._metadata)
        return out
    if isinstance(obj, (list, tuple)):
        return type(obj)(_interned(v) for v in obj)
    return obj


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Read a checkpoint, refusing other formats, versions and damaged files with one InputError."""
    import torch

    path = Path(path)
    if path.is_dir():  # a run directory: take its best checkpoint
        path = path / "checkpoints" / "best.pt"
    if not path.is_file():
        raise InputError("checkpoint not found", path)
    try:
        with warnings.catch_warnings():  # torch's own warnings are not the user's business
            warnings.simplefilter("ignore")
            data = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # noqa: BLE001 - whatever torch raises, the file is not a checkpoint
        raise InputError(f"not a readable checkpoint (corrupted, truncated or not a torch file: "
                         f"{type(e).__name__}: {first_words(str(e))})", path) from None
    if not isinstance(data, dict) or data.get("format") != CHECKPOINT_FORMAT:
        got = data.get("format") if isinstance(data, dict) else type(data).__name__
        raise InputError(f"format is {got!r}, expected {CHECKPOINT_FORMAT!r}", path, "format")
    if data.get("format_version") != CHECKPOINT_VERSION:
        raise InputError(f"checkpoint format_version {data.get('format_version')!r} is not supported (this "
                         f"rcmact {__version__} reads {CHECKPOINT_VERSION})", path, "format_version")
    missing = [k for k in REQUIRED_KEYS if k not in data]
    if missing:
        raise InputError(f"checkpoint lacks {', '.join(missing)}", path, missing[0])
    require(data, path, {"policy_config": dict, "model": dict, "stats": dict, "cameras": list,
                         "rate_hz": (int, float), "state_dim": int, "action_dim": int})
    return data


def first_words(text: str, limit: int = 120) -> str:
    """The first line of a message, cut at a word boundary (never mid-word) if longer than limit."""
    line = (text.strip().splitlines() or [""])[0]
    if len(line) <= limit:
        return line
    return line[:limit].rsplit(" ", 1)[0] + " ..."
