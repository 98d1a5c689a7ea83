"""Frame decoding and resizing shared by every stage that touches images (RGB uint8)."""

from __future__ import annotations

import cv2
import h5py
import numpy as np

from rcmact_cli.core.formats import A_ENCODING, attr_str

JPEG_MAGIC = b"\xff\xd8"
PNG_MAGIC = b"\x89PNG"


def frames_encoding(ds: h5py.Dataset) -> str | None:
    """'jpeg' | 'png' for encoded frame datasets, None for raw (M, H, W, 3) uint8."""
    return attr_str(ds.attrs[A_ENCODING]) if A_ENCODING in ds.attrs else None


def decode(buf: np.ndarray) -> np.ndarray | None:
    """Decode JPEG/PNG bytes to (H, W, 3) RGB uint8; None if undecodable."""
    img = cv2.imdecode(np.asarray(buf, dtype=np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        return None
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def encode_jpeg(img: np.ndarray, quality: int = 90) -> np.ndarray:
    """Encode an RGB uint8 image as JPEG bytes (1-D uint8)."""
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR),
                           [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError("JPEG encoding failed")
    return buf.ravel()


def read_frame(ds: h5py.Dataset, i: int, encoding: str | None) -> np.ndarray | None:
    """Frame i of a raw/ingested frames dataset as RGB uint8 (None if undecodable)."""
    if encoding is None:
        return ds[i]
    return decode(ds[i])


def resize(img: np.ndarray, size: tuple[int, int] | None) -> np.ndarray:
    """Resize to (W, H) with area interpolation (the right filter for downscaling).

    Used alike by sync, the training frame cache and the runtime, so a policy sees frames
    resized exactly as in training."""
    if size is None or (img.shape[1], img.shape[0]) == tuple(size):
        return np.ascontiguousarray(img)
    return cv2.resize(img, tuple(size), interpolation=cv2.INTER_AREA)
