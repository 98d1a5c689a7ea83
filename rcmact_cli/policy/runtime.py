"""Deploying a trained policy: realign, normalise, query, ensemble, map back (paper Alg. 2).

    policy = Policy.load("runs/rcm/checkpoints/best.pt")
    policy.reset(transform=(R, d))        # this episode's calibration, p_robot = R p_C0 + d
    for t, obs in stream:                  # obs = {"qpos": (5,) robot frame, "images": {cam: HxWx3 RGB}}
        target = policy.act(obs, t)        # (5,) target state in the robot frame

`act` may be called at any rate: the model is queried every 1/query_hz s (paper: 5 Hz)
and the action buffer indexes chunks by time, so the control rate (paper: 15 Hz) is the
caller's choice. Offline evaluation uses `predict_chunk` on batches in frame C0.

`Policy.load(ckpt, ensemble=[ckpt2, ...])` deploys several trained models as one policy: each
predicts its chunk with its own normalisation, and the chunks (in C0 units) are averaged
before the action buffer, e.g. training seeds of one recipe on the same episodes.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import torch

from rcmact_cli.core.errors import InputError
from rcmact_cli.policy.buffer import ActionBuffer
from rcmact_cli.policy.checkpoint import load_checkpoint
from rcmact_cli.policy.configuration import PolicyConfig, policy_config_from_dict
from rcmact_cli.policy.data import from_targets
from rcmact_cli.core.images import resize
from rcmact_cli.policy.modeling import ACTModel

POS = slice(0, 3)  # x, y, z (mm) are the entries the RCM transform acts on; theta, gripper pass through


def build_model(data: Mapping[str, Any]) -> tuple[ACTModel, PolicyConfig]:
    """The model of a loaded checkpoint dict, with its weights, in eval mode."""
    cfg = policy_config_from_dict(dict(data["policy_config"]))
    stats = data["stats"]
    model = ACTModel(cfg, int(data["state_dim"]), int(data["action_dim"]), len(data["cameras"]),
                     tuple(stats["image_mean"]), tuple(stats["image_std"]))
    model.load_state_dict(data["model"])
    return model.eval(), cfg


class Policy:
    """A trained RCM-ACT policy with its action buffer and the episode's RCM transform."""

    def __init__(self, data: Mapping[str, Any], device: str = "cpu", query_hz: float = 5.0,
                 weighting: str = "exp", m: float = 0.8, n_chunks: int = 3, act_k: float = 0.01,
                 inference_delay_s: float = 0.0, ensemble: Sequence[Mapping[str, Any]] = ()):
        self.device = torch.device(device)
        self.model, self.config = build_model(data)
        self.model.to(self.device)
        self.cameras: tuple[str, ...] = tuple(data["cameras"])
        self.rate_hz = float(data["rate_hz"])
        self.method = str(data.get("method", ""))
        s = data["stats"]
        self.q_mean, self.q_std = np.asarray(s["qpos_mean"]), np.asarray(s["qpos_std"])
        self.a_mean, self.a_std = np.asarray(s["action_mean"]), np.asarray(s["action_std"])
        # Absolute-action spread, the unit of evaluation's MSE (equal to a_std in absolute mode).
        self.abs_a_std = np.asarray(s.get("abs_action_std", s["action_std"]))
        self.members = [(self.model, self.config, self.q_mean, self.q_std, self.a_mean, self.a_std)]
        for k, other in enumerate(ensemble):
            model, cfg = build_model(other)
            same = {"cameras": tuple(other["cameras"]) == self.cameras,
                    "rate_hz": abs(float(other["rate_hz"]) - self.rate_hz) < 1e-9,
                    "chunk": cfg.chunk == self.config.chunk, "image size": cfg.image_size == self.config.image_size,
                    "state/action dims": (other["state_dim"], other["action_dim"]) == (data["state_dim"], data["action_dim"])}
            if not all(same.values()):
                raise InputError(f"ensemble member {k + 1} differs from the first policy in "
                                 f"{', '.join(n for n, ok in same.items() if not ok)}", field="ensemble")
            o = other["stats"]
            self.members.append((model.to(self.device), cfg, np.asarray(o["qpos_mean"]), np.asarray(o["qpos_std"]),
                                 np.asarray(o["action_mean"]), np.asarray(o["action_std"])))
        if query_hz <= 0:
            raise InputError(f"query_hz must be > 0, got {query_hz}", field="query_hz")
        self.query_hz = query_hz
        self.buffer = ActionBuffer(self.rate_hz, n_chunks, weighting, m, act_k, inference_delay_s)
        self.reset()

    @classmethod
    def load(cls, checkpoint: str | Path, device: str = "cpu", ensemble: Sequence[str | Path] = (),
             **runtime: Any) -> "Policy":
        """Load a checkpoint file (or a run directory: its best.pt), and any `ensemble` members'
        checkpoints to average with it; `runtime` sets query_hz, weighting, ..."""
        return cls(load_checkpoint(checkpoint, map_location=device), device=device,
                   ensemble=[load_checkpoint(c, map_location=device) for c in ensemble], **runtime)

    @property
    def chunk(self) -> int:
        return self.config.chunk

    @property
    def image_size(self) -> tuple[int, int]:
        return self.config.image_size

    def reset(self, transform: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        """Start an episode: empty the buffer; `transform` = (R, d) with p_robot = R p_C0 + d, None = identity."""
        if transform is None:
            self.R, self.d = np.eye(3), np.zeros(3)
        else:
            self.R = np.asarray(transform[0], dtype=np.float64).reshape(3, 3)
            self.d = np.asarray(transform[1], dtype=np.float64).reshape(3)
        self.buffer.reset()
        self.last_query_t: float | None = None
        self.n_calls = 0

    def to_c0(self, q: np.ndarray) -> np.ndarray:
        """Robot-frame state(s) (..., 5) into C0: p' = R^T (p - d)."""
        q = np.array(q, dtype=np.float64)
        q[..., POS] = (q[..., POS] - self.d) @ self.R  # row-vector form of R^T (p - d)
        return q

    def to_robot(self, q: np.ndarray) -> np.ndarray:
        """C0 state(s) (..., 5) into the robot frame: p = R p' + d."""
        q = np.array(q, dtype=np.float64)
        q[..., POS] = q[..., POS] @ self.R.T + self.d
        return q

    def _images(self, images: Mapping[str, np.ndarray], batched: bool) -> np.ndarray:
        missing = [c for c in self.cameras if c not in images]
        if missing:
            raise InputError(f"observation lacks camera(s) {missing}; the policy was trained on {list(self.cameras)}",
                             field="images")
        per_cam = []
        for c in self.cameras:
            im = np.asarray(images[c])
            frames = im if batched else im[None]
            if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
                raise InputError(f"camera {c!r} images must be HxWx3 uint8 RGB, got {im.shape} {im.dtype}",
                                 field="images")
            per_cam.append(np.stack([resize(f, self.image_size) for f in frames]))  # (B, H, W, 3)
        return np.stack(per_cam, axis=1)  # (B, N, H, W, 3)

    @torch.no_grad()
    def predict_chunk(self, qpos_c0: np.ndarray, images: Mapping[str, np.ndarray]) -> np.ndarray:
        """Batched chunk prediction in C0: qpos (B, 5), images {cam: (B, H, W, 3)} -> (B, K, 5), z = 0."""
        qpos_c0 = np.asarray(qpos_c0, dtype=np.float64)
        if qpos_c0.ndim != 2 or qpos_c0.shape[1] != len(self.q_mean):
            raise InputError(f"qpos must be (B, {len(self.q_mean)}), got {qpos_c0.shape}", field="qpos")
        img = torch.as_tensor(self._images(images, batched=True), device=self.device)  # (B, N, H, W, 3)
        out = 0.0
        for model, cfg, q_mean, q_std, a_mean, a_std in self.members:  # one, or an ensemble's models
            q = torch.as_tensor((qpos_c0 - q_mean) / q_std, dtype=torch.float32, device=self.device)  # (B, S)
            pred = model(q, img)[0].double().cpu().numpy()  # (B, K, A) normalised
            out = out + from_targets(pred * a_std + a_mean, qpos_c0, cfg.action_mode)  # (B, K, A) in C0
        return out / len(self.members)  # (B, K, A)

    def act(self, observation: Mapping[str, Any], t_s: float | None = None) -> np.ndarray:
        """The target state (5,) in the robot frame for time t_s (s; default: call count / 15 Hz)."""
        t = float(t_s) if t_s is not None else self.n_calls / 15.0
        self.n_calls += 1
        q_robot = np.asarray(observation["qpos"], dtype=np.float64)
        if self.last_query_t is None or t - self.last_query_t >= 1.0 / self.query_hz - 1e-9:
            q_c0 = self.to_c0(q_robot)
            images = {c: np.asarray(observation["images"][c])[None] for c in self.cameras
                      if c in observation["images"]}
            chunk = self.predict_chunk(q_c0[None], images)[0]  # (K, A) in C0
            self.buffer.add(chunk, t)
            self.last_query_t = t
        a_c0 = self.buffer.action(t)
        if a_c0 is None:  # the first chunk is still "in flight" (inference_delay_s): hold the pose
            return q_robot.copy()
        return self.to_robot(a_c0)
