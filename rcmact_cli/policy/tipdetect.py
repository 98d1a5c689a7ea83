"""The instrument tip in a microscope image, without simulator truth: the moving fiducial of
online re-calibration (policy/recalibrate.py).

    uv = detect_tip(image, hint_uv, hint_dir)        # (2,) px, NaN where the tool is not found

Classical image processing: the instrument is grey metal against a saturated orange retina, so
a pixel belongs to it where its colour spread max(R, G, B) - min(R, G, B) is small and it is not
dark (the black ring, the vessels). The kinematics and the current (R, d) through P give where
the tip should be (`hint_uv`) and the image direction of the shaft towards the tip (`hint_dir`):
the detector searches a disc around the hint, and the distal end of the jaws is the farthest
tool pixel along the shaft, its lateral position the mean of the tool pixels near that end.
What it returns is the image of the jaws' distal end (the FK tip point + pad_length / 2 along
the shaft, `jaw_end`), the point whose outline the image shows; its error against the truth
projected through P is measured in benchmarks/tip_detector.py.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from rcmact_cli.core.config import doc
from rcmact_cli.core.errors import ConfigError
from rcmact_cli.policy.recalibrate import project


@dataclass(frozen=True)
class DetectorConfig:
    """The grey-tool detector; pixel sizes are at 128 px image width and scale with it."""

    radius_px: float = doc(12.0, "Search disc around the hint (px at 128 wide).")
    spread_max: int = doc(40, "Largest colour spread max - min (0..255) of a tool pixel.")
    value_min: int = doc(70, "Least brightness max(R, G, B) of a tool pixel (the black ring, vessels are darker).")
    end_band_px: float = doc(1.5, "Tool pixels within this of the farthest one along the shaft give the "
                                  "end's lateral position (px at 128 wide).")
    width_px: float = doc(4.0, "Half-width across the shaft within which tool pixels count (px at 128 wide).")
    min_pixels: int = doc(6, "Fewer tool pixels in the disc: not found.")

    def __post_init__(self) -> None:
        for name in ("radius_px", "end_band_px", "width_px"):
            if not getattr(self, name) > 0:
                raise ConfigError(name, getattr(self, name), "must be positive")
        if not 0 < self.spread_max <= 255:
            raise ConfigError("spread_max", self.spread_max, "must be in 1..255")
        if not 0 <= self.value_min < 255:
            raise ConfigError("value_min", self.value_min, "must be in 0..254")
        if self.min_pixels < 1:
            raise ConfigError("min_pixels", self.min_pixels, "must be at least 1")


def shaft_axis(tip_robot: np.ndarray, rcm_robot: np.ndarray) -> np.ndarray:
    """Unit shaft direction (3,) towards the tip, robot frame: the shaft passes through the RCM."""
    s = np.asarray(tip_robot, float)[:3] - np.asarray(rcm_robot, float)
    return s / np.linalg.norm(s)


def jaw_end(tip_robot: np.ndarray, rcm_robot: np.ndarray, half_length_mm: float) -> np.ndarray:
    """The jaws' distal end (3,), robot frame: the FK tip point half a pad length further along the shaft."""
    return np.asarray(tip_robot, float)[:3] + half_length_mm * shaft_axis(tip_robot, rcm_robot)


def hint(P: np.ndarray, R: np.ndarray, d: np.ndarray, point_robot: np.ndarray,
         axis_robot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Where camera P should see a robot-frame point with the transform (R, d), p_robot = R p_C0 + d,
    and the image direction (2,) of the robot-frame axis there: detect_tip's hint."""
    p = (np.asarray(point_robot, float) - d) @ R
    uv = project(P, p)
    return uv, project(P, p + np.asarray(axis_robot, float) @ R) - uv


def tool_mask(image: np.ndarray, config: DetectorConfig) -> np.ndarray:
    """(H, W) bool: the pixels of an RGB image (H, W, 3) uint8 that look like the grey instrument."""
    im = np.asarray(image).astype(np.int16)
    hi, lo = im.max(axis=2), im.min(axis=2)
    return (hi - lo <= config.spread_max) & (hi >= config.value_min)


def detect_tip(image: np.ndarray, hint_uv: np.ndarray, hint_dir: np.ndarray,
               config: DetectorConfig = DetectorConfig()) -> np.ndarray:
    """Pixel (u, v) of the jaws' distal end (pixel-centre coordinates as P: the pixel (i, j) covers
    u in [j, j + 1)), or NaN (2,) where fewer than min_pixels tool pixels lie near the hint."""
    h, w = image.shape[:2]
    s = w / 128.0
    c = config
    hint_uv = np.asarray(hint_uv, float)
    a = np.asarray(hint_dir, float)
    a = a / np.linalg.norm(a)
    n = np.array([-a[1], a[0]])
    r = c.radius_px * s
    u0, u1 = max(0, int(hint_uv[0] - r)), min(w, int(hint_uv[0] + r) + 1)
    v0, v1 = max(0, int(hint_uv[1] - r)), min(h, int(hint_uv[1] + r) + 1)
    if u0 >= u1 or v0 >= v1:
        return np.full(2, np.nan)
    mask = tool_mask(image[v0:v1, u0:u1], c)
    vv, uu = np.mgrid[v0:v1, u0:u1]
    p = np.stack([uu + 0.5, vv + 0.5], axis=-1) - hint_uv  # (h', w', 2) pixel centres, from the hint
    along, across = p @ a, p @ n
    mask &= (np.hypot(along, across) <= r) & (np.abs(across) <= c.width_px * s)
    # The tool is the region joined to the shaft behind the hint: grey pixels elsewhere (the black
    # ring's highlights) are not it.
    count, labels = cv2.connectedComponents(mask.astype(np.uint8), connectivity=8)
    behind = labels[mask & (along < -c.end_band_px * s)]
    if count < 2 or not len(behind):
        return np.full(2, np.nan)
    tool = labels == np.bincount(behind).argmax()
    if tool.sum() < c.min_pixels:
        return np.full(2, np.nan)
    along, across = along[tool], across[tool]
    end = along.max()
    band = along >= end - c.end_band_px * s
    # the farthest pixel centre, not its outer edge: the outline's last pixels are partly covered
    # (on 6 rendered scripted episodes, the edge lands +0.86 px beyond the truth, the centre +0.36)
    return hint_uv + a * end + n * float(across[band].mean())
