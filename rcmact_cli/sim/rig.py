"""Rig profiles: how far the simulated rig departs from an ideal one, in one frozen set of values.

`IDEAL` keeps the simulator's original values (near-perfect calibration, gentle timing, no
drift in deployment): files recorded with it are bit for bit what the simulator recorded
before profiles existed. `PAPER` sets each property to what the paper reports or implies;
the source of every value is beside it here and in docs/simulator.md ("Rig profiles").
`simulate demos --rig NAME` and `simulate rollout --rig NAME` pick one (default: paper), or
`--rig FILE.toml` a rig of one's own: `base = "paper"` (or "ideal"), then any RigProfile fields
over it, `name` (default: the file's stem) recorded with every file.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rcmact_cli.core.config import apply_overrides, doc, read_toml
from rcmact_cli.core.errors import ConfigError, InputError
from rcmact_cli.sim.scene import Retina

DRIFT_MODELS = ("walk", "creep")


@dataclass(frozen=True)
class RigProfile:
    """Every rig property the simulator draws per episode (mm, deg, ms)."""

    name: str = doc("paper", "Profile name, recorded with every file.")
    # --- episode-start robot/eye transform (paper Sec. III-B, Fig. 3a) ---------------------
    rcm_translation_mm: float = doc(1.0, "Scale of the per-episode robot/eye translation: random "
                                         "direction, length 0.5-1 x this (mm).")
    rcm_rotation_deg: float = doc(12.0, "Per-episode robot/eye rotation: with rcm_rotation_gaussian the "
                                        "std of the rotation vector's two horizontal components (the "
                                        "tilt), else the largest angle (uniform, random axis) (deg).")
    rcm_yaw_deg: float = doc(24.0, "With rcm_rotation_gaussian, the std of the rotation vector's vertical "
                                   "component (deg): a robot re-docked on a table turns about the vertical "
                                   "more than it tilts.")
    rcm_rotation_gaussian: bool = doc(True, "Draw the rotation vector N(0, diag(rcm_rotation_deg, "
                                            "rcm_rotation_deg, rcm_yaw_deg)^2) instead of a uniform angle "
                                            "about a random axis.")
    # --- fiducial touches (Sec. III-B; Fig. 3b and Table II fix their size) ------------------
    fiducial_noise_mm: float = doc(0.01, "Std of the touch's kinematic reading per axis (mm): encoder "
                                         "and forward-kinematics repeatability.")
    touch_lateral_mm: float = doc(0.9, "Std, per axis of the wall's tangent plane, of where the "
                                       "teleoperated tip ends up in the dimple (mm).")
    touch_compliance_mm: float = doc(0.3, "Scale of how far the tip presses into the compliant wall: "
                                          "|N(0, this)| along the wall's normal (mm).")
    fiducial_manufacturing_mm: float = doc(0.15, "Std per axis of each dimple's offset from its design "
                                                 "position, fixed for the phantom (mm); phantom.json "
                                                 "keeps the design positions.")
    check_touch: bool = doc(True, "After the three calibration touches, touch fiducial 3 again: the "
                                  "held-out touch of the hold-out residual (/fiducials/check_*).")
    # --- the retina under the rings (the paper's 7-DoF motion stage, Fig. 4) ---------
    retina_radius_mm: float = doc(11.5, "Radius of the spherical retina the rings rest on (mm; an eye's "
                                        "posterior wall, 24 mm eye); 0 = the flat floor z = 0.")
    retina_height_sd_mm: float = doc(0.2, "Std of the retina's lowest point's height per episode (mm).")
    retina_shift_sd_mm: float = doc(1.0, "Std per axis of the lowest point's sideways place per episode "
                                         "(mm): the stage tilts and shifts the eye.")
    # --- what the microscope shows (the policy needs vision, as on the rig) ---------
    microscope_looks: bool = doc(True, "Fundus texture with vessels, a spot light that falls off toward "
                                       "the field's edge, a specular steel instrument.")
    light_brightness_sd: float = doc(0.1, "Std of the light's brightness factor per episode (lamp setting "
                                          "and ageing from day to day).")
    light_colour_sd: float = doc(0.04, "Std of the light's colour-temperature shift per episode: red gain "
                                       "1 + c, blue gain 1 - c (a lamp between about 3000 and 4000 K).")
    # --- mid-episode drift of the robot/eye transform (Sec. IV-B) -----------------------------
    drift_in_deployment: bool = doc(True, "Drift is on by default in closed-loop rollouts "
                                          "(demonstrations stay drift-free unless asked).")
    drift_model: str = doc("creep", "'walk': a random walk at drift_mm_per_sqrt_s / drift_deg_per_sqrt_s; "
                                    "'creep': a constant-velocity translation, its size over "
                                    "drift_creep_ref_s drawn per trial from an exponential distribution.")
    drift_mm_per_sqrt_s: float = doc(0.06, "Random-walk scale of the drift's translation (mm/sqrt(s)).")
    drift_deg_per_sqrt_s: float = doc(0.1, "Random-walk scale of the drift's rotation (deg/sqrt(s)).")
    drift_creep_mean_mm: float = doc(0.105, "Mean creep over drift_creep_ref_s (mm): exp(-0.2/0.105) = 0.15, "
                                            "3 of 20 trials beyond 0.2 mm.")
    drift_creep_ref_s: float = doc(20.0, "Time over which the creep's drawn size is reached (s).")
    # --- ROS-like timing (Table I's resampling) ---------------------------------------------
    camera_jitter_ms: float = doc(2.0, "Std of each camera stamp's jitter (ms).")
    camera_latency_ms: float = doc(40.0, "Mean capture-to-stamp latency of a camera (ms).")
    camera_latency_sd_ms: float = doc(10.0, "Std of the latency between cameras and episodes; constant "
                                            "within an episode (ms).")
    camera_drop_prob: float = doc(0.03, "Fraction of camera frames dropped.")
    camera_drop_burst: float = doc(3.0, "Mean length of a run of dropped frames (frames; 1 = "
                                        "independent drops).")
    cameras_triggered: bool = doc(True, "Both cameras expose at the same instants (one trigger); else "
                                        "each runs on its own phase.")
    proprio_jitter_ms: float = doc(2.0, "Std of the proprioception stamps' jitter (ms).")
    clock_offset_sd_ms: float = doc(5.0, "Std of the camera computer's clock offset from the robot "
                                         "computer's, per episode (ms).")

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, float) and v < 0:
                raise ConfigError(f.name, v, "must be >= 0")
        if self.drift_model not in DRIFT_MODELS:
            raise ConfigError("drift_model", self.drift_model, f"use one of {', '.join(DRIFT_MODELS)}")
        if not 0 <= self.camera_drop_prob < 1:
            raise ConfigError("camera_drop_prob", self.camera_drop_prob, "must be in [0, 1)")
        if self.camera_drop_burst < 1:
            raise ConfigError("camera_drop_burst", self.camera_drop_burst, "must be >= 1 frame")
        if self.drift_creep_ref_s <= 0:
            raise ConfigError("drift_creep_ref_s", self.drift_creep_ref_s, "must be positive")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def phantom_retina(self) -> Retina:
        """The retina as the phantom model has it, which is all a deployment knows: the bowl of
        retina_radius_mm with its lowest point at C0's origin (the flat floor where the radius is 0).
        Each episode's own place is drawn around it (retina_shift_sd_mm, retina_height_sd_mm), the
        anatomical variation that only the images show."""
        return Retina(self.retina_radius_mm)


# The simulator's original values, kept so that files and results made with them stay reproducible.
IDEAL = RigProfile(
    name="ideal", rcm_translation_mm=1.0, rcm_rotation_deg=3.0, rcm_yaw_deg=0.0, rcm_rotation_gaussian=False,
    fiducial_noise_mm=0.01, touch_lateral_mm=0.0, touch_compliance_mm=0.0,
    fiducial_manufacturing_mm=0.0, check_touch=False,
    retina_radius_mm=0.0, retina_height_sd_mm=0.0, retina_shift_sd_mm=0.0,
    microscope_looks=False, light_brightness_sd=0.0, light_colour_sd=0.0,
    drift_in_deployment=False, drift_model="walk",
    camera_jitter_ms=1.5, camera_latency_ms=0.0, camera_latency_sd_ms=0.0, camera_drop_prob=0.01,
    camera_drop_burst=1.0, cameras_triggered=False, proprio_jitter_ms=0.8, clock_offset_sd_ms=0.0)

# As on the paper's rig; the defaults above are these values.
PAPER = RigProfile()

RIGS = {r.name: r for r in (IDEAL, PAPER)}


def rig_profile(spec: str) -> RigProfile:
    """The named profile ('paper' or 'ideal'), or the profile a TOML file describes: its `base`
    profile (default paper) with the file's fields over it, named after the file unless it says."""
    if spec in RIGS:
        return RIGS[spec]
    path = Path(spec)
    if path.suffix != ".toml":
        raise ConfigError("rig", spec, f"use one of {', '.join(RIGS)} or a rig file (.toml)")
    data = read_toml(path)
    base = data.pop("base", "paper")
    if base not in RIGS:
        raise InputError(f"unknown base profile {base!r} (use one of {', '.join(RIGS)})", path, "base")
    rig = apply_overrides(dataclasses.replace(RIGS[base], name=path.stem), data, path)
    if rig.name in RIGS:  # files and results are known by the name: it must say which rig made them
        raise InputError(f"a rig file's name must differ from the built-in profiles ({', '.join(RIGS)}); "
                         "rename the file or set name", path, "name")
    return rig
