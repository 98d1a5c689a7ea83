"""Policy checkpoints: one torch file holding weights, config, normalisation and training state.

The file is enough to deploy (STYLE.md rule 9): `policy_config`, `stats`, `cameras`,
`rate_hz` and `method` travel with the weights. It is written atomically and read with
`weights_only=True`, so loading a checkpoint never executes code.
"""

from __future__ import annotations

import pickle
import zipfile
from pathlib import Path
from typing import Any

import torch

from rcmact_cli import __version__
from rcmact_cli.core.errors import InputError
from rcmact_cli.core.formats import atomic_path
from rcmact_cli.core.runs import CHECKPOINT_FORMAT, CHECKPOINT_VERSION

REQUIRED_KEYS = ("policy_config", "model", "stats", "cameras", "rate_hz", "state_dim", "action_dim")


def save_checkpoint(path: str | Path, payload: dict[str, Any]) -> None:
    """Write `payload` (plus format stamps) to `path` atomically."""
    data = {"format": CHECKPOINT_FORMAT, "format_version": CHECKPOINT_VERSION, "rcmact_version": __version__}
    data.update(payload)
    with atomic_path(path) as tmp:
        torch.save(data, tmp)


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Read a checkpoint, refusing other formats, versions and damaged files with one InputError."""
    path = Path(path)
    if path.is_dir():  # a run directory: take its best checkpoint
        path = path / "checkpoints" / "best.pt"
    if not path.is_file():
        raise InputError("checkpoint not found", path)
    try:
        data = torch.load(path, map_location=map_location, weights_only=True)
    except (RuntimeError, EOFError, pickle.UnpicklingError, zipfile.BadZipFile, ValueError, OSError) as e:
        raise InputError(f"not a readable checkpoint (corrupted or truncated: {str(e).splitlines()[0][:80]})",
                         path) from None
    if not isinstance(data, dict) or data.get("format") != CHECKPOINT_FORMAT:
        got = data.get("format") if isinstance(data, dict) else type(data).__name__
        raise InputError(f"format is {got!r}, expected {CHECKPOINT_FORMAT!r}", path, "format")
    if data.get("format_version") != CHECKPOINT_VERSION:
        raise InputError(f"checkpoint format_version {data.get('format_version')!r} is not supported (this "
                         f"rcmact {__version__} reads {CHECKPOINT_VERSION})", path, "format_version")
    missing = [k for k in REQUIRED_KEYS if k not in data]
    if missing:
        raise InputError(f"checkpoint lacks {', '.join(missing)}", path, missing[0])
    return data
