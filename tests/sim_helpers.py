"""Helpers for the simulator tests: a content digest of a recorded episode."""

from __future__ import annotations

import hashlib
from pathlib import Path

import h5py
import numpy as np

from rcmact_cli.core import formats as F


def digest(path: Path) -> str:
    """Hash of every dataset and attribute (HDF5 bytes themselves are not compared)."""
    h = hashlib.sha256()
    with h5py.File(path, "r") as f:
        def visit(name, obj):
            h.update(name.encode())
            for k in sorted(obj.attrs):
                if name == "/" and k == F.A_CONFIG:
                    continue  # holds the output directory, which differs on purpose
                v = obj.attrs[k]
                h.update(k.encode() + (v.encode() if isinstance(v, str) else np.asarray(v).tobytes()))
            if isinstance(obj, h5py.Dataset):
                data = obj[()]
                if obj.dtype.kind == "O":
                    for x in data:
                        h.update(np.asarray(x).tobytes())
                else:
                    h.update(np.ascontiguousarray(data).tobytes())
        visit("/", f)
        f.visititems(visit)
    return h.hexdigest()
