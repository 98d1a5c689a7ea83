"""Deploying a trained policy: realign, normalise, query, buffer, map back (paper Alg. 2).

    policy = Policy.load("runs/rcm/checkpoints/best.pt", RUNTIMES["paper"])
    policy.reset(transform=(R, d))        # this episode's calibration, p_robot = R p_C0 + d
    for t, obs in stream:                  # obs = {"qpos": (5,) robot frame, "images": {cam: HxWx3 RGB}}
        target = policy.act(obs, t)        # (5,) target state in the robot frame

`act` may be called at any rate: the model is queried every 1/query_hz s (paper: 5 Hz)
and the action buffer indexes chunks by time, so the control rate (paper: 15 Hz) is the
caller's choice. Offline evaluation uses `predict_chunk` on batches in frame C0.

How the policy is deployed is a `RuntimeConfig`, named presets in `RUNTIMES`:

* `paper`  the paper's runtime (Sec. III-D, IV-A.4): queries at 5 Hz, targets at 15 Hz, 80 ms
           inference delay, exponential weighting w_i = m^i with m = 0.8 over N = 3 chunks, the
           gripper entry sent as a jaw position.
* `rcmact` the reproduction's (docs/results.md): the same rates and delay, ACT's weighting over
           the 15 chunks that cover each time, and the gripper sent as an open/close state with
           an early close (above 0.15) and an armed release (below 0.5, `gripper_state`).

Both presets query the model at z = 0, the CVAE latent's prior mean (paper Alg. 2); `latent =
"sample"` draws z ~ N(0, I) at every query instead (the paper's "RCM-ACT w. Encoder", Table I),
from a generator seeded by `reset(seed=...)`, so a seeded episode is the same wherever it runs.

The safety filter (policy/safety.py; the caller runs it) is on in `rcmact` and off in `paper`,
whose targets stay bit for bit the paper's: on the ideal rig it keeps the recipe's policy off the
retina at no measured cost, on the paper rig it lowers retina contact without removing it
(docs/safety.md); `safety = false` sends the policy's targets as they are.
Online re-calibration (policy/online.py; the caller runs it and calls `set_transform`) is off
in both presets, as in the paper: `recalibrate = "online"` keeps (R, d) current during the
trial from the instrument tip seen by both cameras.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Mapping, Sequence

import numpy as np

from rcmact_cli.core.config import doc
from rcmact_cli.core.errors import ConfigError, InputError
from rcmact_cli.policy.buffer import WEIGHTINGS, ActionBuffer
from rcmact_cli.policy.configuration import PolicyConfig, policy_config_from_dict
from rcmact_cli.policy.data import from_targets, state_input, state_input_dim
from rcmact_cli.core.images import resize

if TYPE_CHECKING:
    import torch

    from rcmact_cli.policy.modeling import ACTModel

# torch is imported where a model is built or run, not with this module: the runtime's settings
# (RuntimeConfig, RUNTIMES) are what every command's --help and the data stages need, and torch
# is most of the CLI's start-up.

POS = slice(0, 3)  # x, y, z (mm) are the entries the RCM transform acts on; theta, gripper pass through
GRIPPER_MODES = ("binary", "continuous")
RECALIBRATE_MODES = ("off", "online")
GRIPPER_SHUT = ("closed", "armed")  # binary gripper states in which the jaws are sent shut
LATENTS = ("zero", "sample")
# The latent draws' own stream of an episode seed (numpy SeedSequence spawn key): the simulator
# seeds its scene with the same (seed, trial), and the draws must not repeat its numbers.
LATENT_STREAM = 1


@dataclass(frozen=True)
class RuntimeConfig:
    """How a trained policy is deployed: rates, the action buffer and how the gripper is sent."""

    name: str = doc("rcmact", help="The preset these settings started from (RUNTIMES): paper or rcmact.")
    query_hz: float = doc(5.0, help="Policy query rate (paper: 5 Hz).")
    control_hz: float = doc(15.0, help="Rate at which buffered targets are sent (paper: 15 Hz).")
    inference_delay_ms: float = doc(80.0, help="Delay before a queried chunk can be used (paper: <= 80 ms).")
    weighting: str = doc("act", help="Buffer weighting: exp (w_i = m^i, newest first; paper), act "
                                     "(original ACT exp(-k i), oldest first), none (latest chunk).")
    m: float = doc(0.8, help="Buffer decay m of the exp weighting (paper: 0.8).")
    n_chunks: int = doc(15, help="Chunks kept in the buffer, N (paper: 3).")
    gripper: str = doc("binary", help="How the gripper entry of a target is sent: continuous (a jaw position; "
                                      "paper) or binary (an open/close state, `gripper_state`).")
    gripper_close_above: float = doc(0.15, help="Binary gripper: the commanded opening above which the jaws "
                                                "are sent shut (0 open .. 1 closed).")
    gripper_open_below: float = doc(0.5, help="Binary gripper: shut jaws open again once the command, having "
                                              "been at or above this while shut, falls below it.")
    safety: bool = doc(True, help="Pass every target through the safety filter (policy/safety.py: retina no-go "
                                  "zone, workspace, speed and acceleration limits, watchdog); the paper has none.")
    latent: str = doc("zero", help="The CVAE latent z of each query: zero (z = 0, the prior's mean; ACT, paper "
                                   "Alg. 2) or sample (z ~ N(0, I) drawn per query, the paper's 'w. Encoder'; "
                                   "seeded per episode from its seed).")
    recalibrate: str = doc("off", help="The robot/eye transform during the trial: off (the episode-start fit; paper) "
                                       "or online (re-fitted every control period from the tip detected in both "
                                       "cameras and the kinematics, policy/online.py).")

    def __post_init__(self) -> None:
        if self.name not in ("paper", "rcmact"):
            raise ConfigError("runtime", self.name, "use paper or rcmact")
        for name in ("query_hz", "control_hz"):
            if getattr(self, name) <= 0:
                raise ConfigError(name, getattr(self, name), "must be positive")
        if self.inference_delay_ms < 0:
            raise ConfigError("inference_delay_ms", self.inference_delay_ms, "must be >= 0")
        if self.weighting not in WEIGHTINGS:
            raise ConfigError("weighting", self.weighting, f"use one of {', '.join(WEIGHTINGS)}")
        if not 0 < self.m <= 1:
            raise ConfigError("m", self.m, "must be in (0, 1]")
        if self.n_chunks < 1:
            raise ConfigError("n_chunks", self.n_chunks, "must be at least 1")
        if self.gripper not in GRIPPER_MODES:
            raise ConfigError("gripper", self.gripper, f"use one of {', '.join(GRIPPER_MODES)}")
        for name in ("gripper_close_above", "gripper_open_below"):
            if not 0 <= getattr(self, name) <= 1:
                raise ConfigError(name, getattr(self, name), "must be in 0..1")
        if self.latent not in LATENTS:
            raise ConfigError("latent", self.latent, f"use one of {', '.join(LATENTS)}")
        if self.recalibrate not in RECALIBRATE_MODES:
            raise ConfigError("recalibrate", self.recalibrate, f"use one of {', '.join(RECALIBRATE_MODES)}")

    def label(self) -> str:
        """The preset's name, with the settings that differ from it: 'paper', 'paper (m 0.6, n_chunks 5)',
        'rcmact (safety off)'."""
        base = RUNTIMES[self.name]

        def text(v: Any) -> str:
            return ("on" if v else "off") if isinstance(v, bool) else f"{v:g}" if isinstance(v, float) else f"{v}"

        diff = [f"{f} {text(getattr(self, f))}" for f in RuntimeConfig.__dataclass_fields__
                if getattr(self, f) != getattr(base, f)]
        return self.name + (f" ({', '.join(diff)})" if diff else "")


RUNTIMES: dict[str, RuntimeConfig] = {
    "paper": RuntimeConfig(name="paper", weighting="exp", m=0.8, n_chunks=3, gripper="continuous",
                           gripper_close_above=0.5, gripper_open_below=0.3, safety=False,
                           recalibrate="off"),
    "rcmact": RuntimeConfig(),
}


def gripper_state(command: float, state: str, close_above: float = 0.5, open_below: float = 0.3) -> str:
    """The next state of the binary gripper: "open", "closed", "armed" or "released".

    A blended chunk ramps the gripper entry through intermediate values; sent as a jaw
    position, that slow partial closure narrows the jaws before the wire is between them.
    The controller instead receives a state: it shuts once the command exceeds close_above;
    once the command has been at or above open_below while shut ("armed"), it opens when the
    command falls below open_below ("released"), and may close again only after the command
    has come down to close_above. With open_below <= close_above this is a plain hysteresis;
    with open_below > close_above an early closing decision (a low close_above) still lets
    the release wait for a clear opening command, and the opening ramp cannot re-close it.
    """
    if state == "open":
        return "closed" if command > close_above else "open"
    if state == "closed":
        return "armed" if command >= open_below else "closed"
    if state == "armed" and command >= open_below:
        return "armed"
    return "open" if command <= close_above else "released"  # armed and let go, or released


def build_model(data: Mapping[str, Any]) -> tuple[ACTModel, PolicyConfig]:
    """The model of a loaded checkpoint dict, with its weights, in eval mode."""
    from rcmact_cli.policy.modeling import ACTModel

    cfg = policy_config_from_dict(dict(data["policy_config"]))
    stats = data["stats"]
    model = ACTModel(cfg, state_input_dim(int(data["state_dim"]), cfg.action_mode), int(data["action_dim"]),
                     len(data["cameras"]), tuple(stats["image_mean"]), tuple(stats["image_std"]))
    model.load_state_dict(data["model"])
    return model.eval(), cfg


def frozen_chunk(model: ACTModel, device: torch.device | str = "cpu") -> torch.jit.ScriptModule:
    """`model`'s chunk prediction traced and frozen as TorchScript, for deployment.

    The same numbers as the eager model for any batch size (tests/test_policy_runtime.py), in
    about three quarters of its batch-1 time on one CPU thread: the weights become constants and
    the Python of the forward and of its module calls is gone (docs/performance.md). Traced once,
    on a batch of one; the inference config takes no data-dependent branch, so the trace is the
    model. The latent z is an input (0 unless the runtime samples it). Costs ~1-2 s at load,
    including two warm-up calls of TorchScript's profiling executor."""
    import torch

    class Chunk(torch.nn.Module):
        """The eval-mode model's chunk alone: (state input (B, S_in), images (B, N, H, W, 3), z (B, L)) -> (B, K, A)."""

        def __init__(self, model: ACTModel):
            super().__init__()
            self.model = model

        def forward(self, qpos: torch.Tensor, images: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
            return self.model(qpos, images, latent=z)[0]

    cfg = model.cfg
    q = torch.zeros(1, model.state_dim, device=device)
    img = torch.zeros(1, model.n_cameras, cfg.image_height, cfg.image_width, 3, dtype=torch.uint8, device=device)
    z = torch.zeros(1, cfg.latent_dim, device=device)
    with torch.no_grad(), warnings.catch_warnings():
        # The trace warns of values it records as constants (sizes fixed by the config's image size),
        # and torch 2.x marks TorchScript deprecated; the pinned torch has it and it pays here.
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        warnings.filterwarnings("ignore", r"`torch\.jit\.\w+` is deprecated", DeprecationWarning)
        frozen = torch.jit.freeze(torch.jit.trace(Chunk(model.eval()).eval(), (q, img, z), check_trace=False))
        for _ in range(2):
            frozen(q, img, z)
    return frozen


class Policy:
    """A trained RCM-ACT policy with its action buffer and the episode's RCM transform."""

    def __init__(self, data: Mapping[str, Any], runtime: RuntimeConfig | None = None, device: str = "cpu",
                 act_k: float = 0.01):
        import torch

        self.device = torch.device(device)
        self.model, self.config = build_model(data)
        self.model.to(self.device)
        self.chunk_fn = frozen_chunk(self.model, self.device)  # what predict_chunk calls: the same numbers, faster
        self.cameras: tuple[str, ...] = tuple(data["cameras"])
        self.rate_hz = float(data["rate_hz"])
        self.state_dim = int(data["state_dim"])  # the robot state's entries (the model may be fed fewer)
        self.method = str(data.get("method", ""))
        s = data["stats"]
        self.q_mean, self.q_std = np.asarray(s["qpos_mean"]), np.asarray(s["qpos_std"])
        self.a_mean, self.a_std = np.asarray(s["action_mean"]), np.asarray(s["action_std"])
        # Absolute-action spread, the unit of evaluation's MSE (equal to a_std in absolute mode).
        self.abs_a_std = np.asarray(s.get("abs_action_std", s["action_std"]))
        self.runtime = runtime or RUNTIMES["rcmact"]
        rt = self.runtime
        self.query_hz = rt.query_hz
        self.buffer = ActionBuffer(self.rate_hz, rt.n_chunks, rt.weighting, rt.m, act_k, rt.inference_delay_ms / 1000.0)
        self.gripper = "open"
        self.reset()

    @classmethod
    def load(cls, checkpoint: str | Path, runtime: RuntimeConfig | None = None, device: str = "cpu") -> "Policy":
        """Load a checkpoint file (or a run directory: its best.pt) to deploy with `runtime`."""
        from rcmact_cli.policy.checkpoint import first_words, load_checkpoint

        data = load_checkpoint(checkpoint, map_location=device)
        try:
            return cls(data, runtime, device=device)
        except (RuntimeError, KeyError, TypeError, ValueError) as e:  # weights that do not fit their config
            raise InputError(f"the weights do not load into the model the checkpoint describes "
                             f"({type(e).__name__}: {first_words(str(e))})", checkpoint, "model") from None

    @property
    def chunk(self) -> int:
        return self.config.chunk

    @property
    def image_size(self) -> tuple[int, int]:
        return self.config.image_size

    def reset(self, transform: tuple[np.ndarray, np.ndarray] | None = None,
              seed: int | Sequence[int] | None = None) -> None:
        """Start an episode: empty the buffer; `transform` = (R, d) with p_robot = R p_C0 + d, None = identity;
        `seed` (an int or a list of ints: a rollout's (seed, trial)) seeds the latent draws of
        `latent = "sample"` (None: seed 0)."""
        self.set_transform((np.eye(3), np.zeros(3)) if transform is None else transform)
        self.buffer.reset()
        self.gripper = "open"
        self.last_query_t: float | None = None
        self.n_calls = 0
        self.latent_rng = latent_generator(seed) if self.runtime.latent == "sample" else None

    def set_transform(self, transform: tuple[np.ndarray, np.ndarray]) -> None:
        """Map targets and observations with a newer (R, d) from now on, the buffer kept (its chunks are in C0)."""
        self.R = np.asarray(transform[0], dtype=np.float64).reshape(3, 3)
        self.d = np.asarray(transform[1], dtype=np.float64).reshape(3)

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

    def predict_chunk(self, qpos_c0: np.ndarray, images: Mapping[str, np.ndarray],
                      z: np.ndarray | None = None) -> np.ndarray:
        """Batched chunk prediction in C0: qpos (B, 5), images {cam: (B, H, W, 3)}, latent z (B, L)
        (None: z = 0) -> (B, K, 5)."""
        import torch

        qpos_c0 = np.asarray(qpos_c0, dtype=np.float64)
        if qpos_c0.ndim != 2 or qpos_c0.shape[1] != self.state_dim:
            raise InputError(f"qpos must be (B, {self.state_dim}), got {qpos_c0.shape}", field="qpos")
        img = torch.as_tensor(self._images(images, batched=True), device=self.device)  # (B, N, H, W, 3)
        q = state_input((qpos_c0 - self.q_mean) / self.q_std, self.config.action_mode)  # (B, S_in)
        q = torch.as_tensor(q, dtype=torch.float32, device=self.device)
        latent = (torch.zeros(len(q), self.config.latent_dim, device=self.device) if z is None else
                  torch.as_tensor(z, dtype=torch.float32, device=self.device))  # (B, L)
        with torch.no_grad():
            pred = self.chunk_fn(q, img, latent).double().cpu().numpy()  # (B, K, A) normalised
        return from_targets(pred * self.a_std + self.a_mean, qpos_c0, self.config.action_mode)  # (B, K, A) in C0

    def act(self, observation: Mapping[str, Any], t_s: float | None = None) -> np.ndarray:
        """The target state (5,) in the robot frame for time t_s (s; default: call count / 15 Hz), its
        gripper entry as the runtime sends it (a jaw position, or 0/1 for the binary gripper)."""
        target = self.blended(observation, t_s)
        rt = self.runtime
        if rt.gripper == "binary":
            self.gripper = gripper_state(float(target[4]), self.gripper, rt.gripper_close_above,
                                         rt.gripper_open_below)
            target[4] = 1.0 if self.gripper in GRIPPER_SHUT else 0.0
        return target

    def blended(self, observation: Mapping[str, Any], t_s: float | None = None) -> np.ndarray:
        """The buffer's blended target (5,) in the robot frame for time t_s, before the gripper rule."""
        t = float(t_s) if t_s is not None else self.n_calls / 15.0
        self.n_calls += 1
        q_robot = np.asarray(observation["qpos"], dtype=np.float64)
        if self.last_query_t is None or t - self.last_query_t >= 1.0 / self.query_hz - 1e-9:
            q_c0 = self.to_c0(q_robot)
            images = {c: np.asarray(observation["images"][c])[None] for c in self.cameras
                      if c in observation["images"]}
            z = None if self.latent_rng is None else self.latent_rng.standard_normal((1, self.config.latent_dim))
            chunk = self.predict_chunk(q_c0[None], images, z)[0]  # (K, A) in C0
            self.buffer.add(chunk, t)
            self.last_query_t = t
        a_c0 = self.buffer.action(t)
        if a_c0 is None:  # the first chunk is still "in flight" (inference_delay_s): hold the pose
            return q_robot.copy()
        return self.to_robot(a_c0)


def latent_generator(seed: int | Sequence[int] | None) -> np.random.Generator:
    """The generator of an episode's latent draws: `seed`'s own stream (LATENT_STREAM), seed 0 for None."""
    entropy = 0 if seed is None else ([int(v) for v in seed] if isinstance(seed, (list, tuple, np.ndarray))
                                      else int(seed))
    return np.random.default_rng(np.random.SeedSequence(entropy, spawn_key=(LATENT_STREAM,)))
