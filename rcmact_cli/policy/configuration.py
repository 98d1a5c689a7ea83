"""The RCM-ACT policy configuration: model size, input size and optimisation, with presets.

Two presets share one dataclass (lerobot's `configuration_act.py` pattern):

* `cpu`   small CNN (stride 16) + 128-wide transformer on 96x72 stereo frames with
          spatial-softmax keypoint tokens (0.126 mm per pixel of the simulated microscope);
          what the reproduction trains on a 2-core CPU (docs/performance.md).
* `paper` ResNet-18-style backbone + 512-wide transformer (4 encoder / 7 decoder / 4 CVAE
          encoder layers, all decoder layers used), the ACT size the paper trains on a GPU.

Defaults that the paper fixes (Sec. IV-A "Training of Models"): chunk 90, beta 0.5,
AdamW lr 3e-4, betas (0.9, 0.95), cosine decay, dropout 0.1, batch 32. Defaults that the
reproduction adds (docs/results.md): in-plane targets as offsets from the tip ('relative-xy')
and a shared 3-px image shift read as a move of the scene (`shift_scene`, set from the
recordings' camera matrices by `rcmact train`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from rcmact_cli.core.config import doc
from rcmact_cli.core.errors import ConfigError

BACKBONES = ("small", "resnet18")
LOSSES = ("mse", "l1")
ACTION_MODES = ("relative-xy", "absolute", "relative-tool")
PRECISIONS = ("fp32", "bf16")


@dataclass(frozen=True)
class PolicyConfig:
    """Everything that shapes the network and its optimisation; stored in every checkpoint."""

    # --- inputs and outputs
    chunk: int = doc(90, "Actions predicted per query, in rows of the episodes' rate_hz grid (paper: 90).")
    image_width: int = doc(96, "Width the frames are resized to before the backbone (px, cv2.INTER_AREA).")
    image_height: int = doc(72, "Height the frames are resized to before the backbone (px).")
    # --- backbone
    backbone: str = doc("small", "Image backbone: 'small' (4-conv CNN, CPU) or 'resnet18' (written here, no weights).")
    backbone_width: int = doc(32, "Channels of the first backbone stage (small: doubles once; resnet18: 64).")
    backbone_stride: int = doc(16, "Total downsampling of the backbone (small: 4, 8 or 16; resnet18: 32).")
    keypoints: int = doc(0, "Image tokens: 0 = one token per backbone cell (ACT); K > 0 = K spatial-softmax "
                            "keypoints per camera, read at stride 4, plus one pooled token (small backbone).")
    # --- transformer
    dim_model: int = doc(128, "Transformer width.")
    n_heads: int = doc(4, "Attention heads.")
    dim_feedforward: int = doc(256, "Feed-forward width inside each transformer layer.")
    n_encoder_layers: int = doc(2, "Layers of the observation encoder over [z, q_t, image tokens].")
    n_decoder_layers: int = doc(2, "Decoder layers (all used: original ACT effectively used only the first, act#25).")
    n_vae_layers: int = doc(1, "Layers of the CVAE encoder over [CLS, q_t, a_1..a_k] (training only).")
    latent_dim: int = doc(32, "Size of the CVAE latent z (z = 0 at inference unless the runtime samples it).")
    dropout: float = doc(0.1, "Dropout on the residual and feed-forward paths of every transformer layer (paper: 0.1).")
    attn_dropout: float = doc(0.0, "Dropout on attention weights (ACT: 0.1); 0 lets CPU attention use the fused kernel, ~2x faster.")
    # --- optimisation
    lr: float = doc(3e-4, "AdamW peak learning rate (paper: 3e-4), cosine-decayed to lr_min_ratio x lr.")
    lr_min_ratio: float = doc(0.01, "Final learning rate of the cosine decay, as a fraction of lr.")
    warmup_steps: int = doc(100, "Linear learning-rate warm-up steps before the cosine decay.")
    beta1: float = doc(0.9, "AdamW beta1 (paper: 0.9).")
    beta2: float = doc(0.95, "AdamW beta2 (paper: 0.95).")
    weight_decay: float = doc(1e-4, "AdamW weight decay (ACT: 1e-4).")
    grad_clip: float = doc(10.0, "Gradient-norm clip (LeRobot ACT: 10); 0 disables.")
    batch_size: int = doc(32, "Samples per optimiser step, summed over DDP processes (paper: 32).")
    kl_weight: float = doc(0.5, "beta, the weight of the KL term (paper: 0.5).")
    precision: str = doc("fp32", "Training arithmetic: 'fp32', or 'bf16' autocast of the forward pass (weights, "
                                 "optimiser and loss stay float32; CPU with AVX-512 BF16 or a GPU). Inference is fp32.")
    loss: str = doc("mse", "Reconstruction loss over valid chunk entries: 'mse' (paper) or 'l1' (ACT code).")
    action_mode: str = doc("relative-xy", "Chunk targets: 'relative-xy' (the recipe) states a_{t+i} with x, y as "
                                          "offsets a_{t+i} - q_t from the current tip, so the approach is steered "
                                          "by where the ring is relative to the tip; 'absolute' states a_{t+i} "
                                          "(paper, ACT); 'relative-tool' states x, y, z and theta as offsets "
                                          "from the current tool pose in the tool's frame (xy rotated by "
                                          "-theta_t; Kim et al. 2024) and feeds the model the gripper alone "
                                          "as its state, so that no input or target depends on the robot frame.")
    image_shift: int = doc(3, "Training augmentation: shift each sample's frames by up to this many pixels "
                              "(edge-replicated; all cameras alike, keeping stereo disparity); 0 = off.")
    shift_scene: float = doc(0.0, "With image_shift: the frames' scale at the floor in mm per pixel (the simulated "
                                  "rig at 96x72: 0.126). > 0 makes the shift a move of the task scene in C0 "
                                  "under a fixed microscope: the state's x, y and absolute in-plane targets "
                                  "move with the frames (image x = C0 x, image down = C0 -y), so "
                                  "where the frames put the ring stays consistent with the calibrated state; "
                                  "0 = the frames move alone, as if the microscope had moved.")

    def __post_init__(self) -> None:
        positive = ("chunk", "image_width", "image_height", "backbone_width", "dim_model", "n_heads",
                    "dim_feedforward", "n_encoder_layers", "n_decoder_layers", "n_vae_layers",
                    "latent_dim", "batch_size")
        for name in positive:
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v <= 0:
                raise ConfigError(name, v, "must be a positive integer")
        if self.backbone not in BACKBONES:
            raise ConfigError("backbone", self.backbone, f"must be one of {', '.join(BACKBONES)}")
        if self.loss not in LOSSES:
            raise ConfigError("loss", self.loss, f"must be one of {', '.join(LOSSES)}")
        if self.keypoints < 0 or (self.keypoints and self.backbone != "small"):
            raise ConfigError("keypoints", self.keypoints, "must be >= 0, and 0 for the resnet18 backbone")
        allowed = (4, 8, 16) if self.backbone == "small" else (32,)
        if self.backbone_stride not in allowed:
            raise ConfigError("backbone_stride", self.backbone_stride,
                              f"must be one of {allowed} for backbone {self.backbone!r}")
        if self.image_width < self.backbone_stride or self.image_height < self.backbone_stride:
            raise ConfigError("image_width", (self.image_width, self.image_height),
                              f"image must be at least backbone_stride={self.backbone_stride} px per side")
        if self.dim_model % self.n_heads:
            raise ConfigError("n_heads", self.n_heads, f"must divide dim_model={self.dim_model}")
        if self.dim_model % 4:
            raise ConfigError("dim_model", self.dim_model, "must be a multiple of 4 (2-D sine positions)")
        for name in ("dropout", "attn_dropout"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise ConfigError(name, getattr(self, name), "must be in [0, 1)")
        for name in ("lr", "beta1", "beta2"):
            v = getattr(self, name)
            if not (v > 0 and (name == "lr" or v < 1)):
                raise ConfigError(name, v, "must be > 0" + ("" if name == "lr" else " and < 1"))
        for name in ("lr_min_ratio", "weight_decay", "grad_clip", "kl_weight"):
            if getattr(self, name) < 0:
                raise ConfigError(name, getattr(self, name), "must be >= 0")
        if self.precision not in PRECISIONS:
            raise ConfigError("precision", self.precision, f"must be one of {', '.join(PRECISIONS)}")
        if self.action_mode not in ACTION_MODES:
            raise ConfigError("action_mode", self.action_mode, f"must be one of {', '.join(ACTION_MODES)}")
        if not isinstance(self.image_shift, int) or self.image_shift < 0 or \
                2 * self.image_shift >= min(self.image_width, self.image_height):
            raise ConfigError("image_shift", self.image_shift, "must be an integer >= 0 and under half the image side")
        if self.shift_scene < 0:
            raise ConfigError("shift_scene", self.shift_scene, "must be >= 0 mm per pixel")
        if self.shift_scene > 0 and self.image_shift == 0:
            raise ConfigError("shift_scene", self.shift_scene,
                              "needs a shared image_shift > 0 (the scene moves alike in every camera)")
        if self.warmup_steps < 0:
            raise ConfigError("warmup_steps", self.warmup_steps, "must be >= 0")

    @property
    def image_size(self) -> tuple[int, int]:
        """(W, H) of the frames the model sees."""
        return self.image_width, self.image_height

    def replace(self, **changes: Any) -> "PolicyConfig":
        """A copy with `changes` applied (None values are ignored, so CLI defaults pass through)."""
        return dataclasses.replace(self, **{k: v for k, v in changes.items() if v is not None})


PRESETS: dict[str, PolicyConfig] = {
    # Keypoint tokens: with ~24 training scenes, grid tokens let the cpu model memorise each
    # scene (first-frame chunk endpoint error 0.01-0.36 mm on training episodes, 1-3.3 mm on
    # held-out ones; docs/results.md); spatial-softmax coordinates generalise over positions.
    "cpu": PolicyConfig(keypoints=16),
    "paper": PolicyConfig(image_width=320, image_height=240, backbone="resnet18", backbone_width=64,
                          backbone_stride=32, dim_model=512, n_heads=8, dim_feedforward=3200,
                          n_encoder_layers=4, n_decoder_layers=7, n_vae_layers=4, attn_dropout=0.1),
}

# Default training budget per preset when neither --steps nor --epochs is given. cpu: the
# reproduction's 3500 steps (docs/results.md); paper: a GPU run.
PRESET_STEPS: dict[str, int] = {"cpu": 3500, "paper": 20000}


def preset(name: str, **overrides: Any) -> PolicyConfig:
    """The named preset with `overrides` applied (None values ignored)."""
    if name not in PRESETS:
        raise ConfigError("preset", name, f"must be one of {', '.join(PRESETS)}")
    return PRESETS[name].replace(**overrides)


# Fields of options tried and not adopted (docs/results.md, tag experiments-archive), with the
# value at which each was off: a checkpoint written before they were removed still loads when
# it did not use them.
RETIRED: dict[str, Any] = {"keypoint_frame": "image", "pooled_token": True, "aim_aux": 0.0, "ema_decay": 0.0,
                           "state_noise": 0.0, "gripper_input": True, "roll_input": True, "xy_input": True,
                           "image_shift_independent": False, "image_rotate": 0.0}


def policy_config_from_dict(d: dict[str, Any]) -> PolicyConfig:
    """Rebuild a PolicyConfig from its JSON form (unknown keys are an error, not ignored)."""
    names = {f.name for f in dataclasses.fields(PolicyConfig)}
    used = sorted(k for k, off in RETIRED.items() if k in d and d[k] != off)
    if used:
        raise ConfigError("policy_config", used, "uses options retired from rcmact (tried, not adopted; "
                                                 "git tag experiments-archive has them)")
    d = {k: v for k, v in d.items() if k not in RETIRED}
    unknown = sorted(set(d) - names)
    if unknown:
        raise ConfigError("policy_config", unknown, "unknown policy config fields")
    return PolicyConfig(**d)
