"""Stage `train`: fit the RCM-ACT policy to synced or calibrated episodes (paper Alg. 1, phase 2).

Writes into the run directory RUN:
  RUN/config.json             resolved config, method, episodes with SHA-256, the train/val/test split
  RUN/metrics.jsonl           one JSON line per log interval and per validation
  RUN/checkpoints/last.pt     everything needed to resume exactly (weights, optimiser, scheduler, step)
  RUN/checkpoints/best.pt     lowest validation loss (deployable; no optimiser state)
  RUN/cache/                  uint8 frame caches keyed by episode SHA-256 and image size

With no options it trains the reproduction's recipe (docs/results.md): the `cpu` preset, chunk 90,
3500 steps, in-plane targets relative to the tip, a shared 3-px image shift read as a move of the
scene at the floor scale of the recordings' camera matrices. `--config FILE.toml` applies a file of
overrides (top-level keys: TrainConfig fields; a [policy] table: PolicyConfig fields) over the
preset, and command-line options apply over the file.

Exact resume needs no saved RNG state: the data order and the torch seed of every step are
pure functions of (seed, step, rank), so step s of a resumed run sees what it would have seen.
Calibrated inputs give "RCM-ACT"; synced inputs give the "ACT" baseline through the same code.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Optional

import numpy as np

from rcmact_cli import __version__
from rcmact_cli.core import folders as FD
from rcmact_cli.core import formats as F
from rcmact_cli.core import runs as RN
from rcmact_cli.core.config import apply_overrides, doc, read_toml, replace_given, to_jsonable
from rcmact_cli.core.errors import ConfigError, InputError
from rcmact_cli.policy import data as D
from rcmact_cli.policy.configuration import PRESET_STEPS, PRESETS, PolicyConfig, preset as policy_preset

if TYPE_CHECKING:
    import torch

# torch (and the model, and checkpoints, which need it) are imported where training starts, not
# with this module: TrainConfig is what `rcmact --help` and the workflow's checks read.

N_FOLDS = 5


@dataclass(frozen=True)
class TrainConfig:
    """Options of `rcmact train`."""

    episodes: Path = doc(help="Directory of synced/calibrated episode files (or one file).")
    out: Path = doc(help="Run directory for config.json, metrics.jsonl, checkpoints/ and cache/.")
    policy: PolicyConfig = doc(default_factory=lambda: PRESETS["cpu"],
                               help="Model and optimisation settings (a preset plus overrides).")
    preset: str = doc("cpu", help="Preset the policy config started from: 'cpu' (2-core CPU) or 'paper' (GPU).")
    steps: Optional[int] = doc(None, help="Training budget in optimiser steps (default: the preset's).")
    epochs: Optional[int] = doc(None, help="Training budget in epochs, one epoch = every training frame once.")
    split: Optional[str] = doc(None, help="K/5: hold out fold K of five seeded episode folds as the test set.")
    val_fraction: float = doc(0.1, help="Fraction of training episodes held out for validation (>= 1 if any).")
    seed: int = doc(0, help="Seed of the split, the initial weights, the data order and dropout.")
    split_seed: Optional[int] = doc(None, help="Seed of the split alone (default: --seed): several training "
                                               "seeds on the same train/val/test episodes.")
    resume: bool = doc(False, help="Continue RUN from checkpoints/last.pt, exactly where it stopped.")
    device: str = doc("auto", help="auto | cpu | cuda (torchrun sets one process per GPU).")
    log_every: int = doc(25, help="Steps between metrics.jsonl lines.")
    eval_every: int = doc(500, help="Steps between validations (and best.pt updates).")
    checkpoint_every: int = doc(500, help="Steps between last.pt writes.")
    val_samples: int = doc(512, help="Validation samples per evaluation (evenly spaced over the val episodes).")
    cache_dir: Optional[Path] = doc(None, help="Frame cache directory, kept for other trainings (default RUN/cache, "
                                               "removed when the training completes).")
    threads: Optional[int] = doc(None, help="torch CPU threads per process (default: all cores / processes).")
    shift_scene: str = doc("auto", help="The image shift as a move of the scene: 'auto' reads the floor's mm "
                                        "per pixel at the policy's image size from the episodes' camera "
                                        "matrices (attr P of each camera's frames; docs/formats.md; 0, the "
                                        "frames moving alone, where they have none); or a number in mm per "
                                        "pixel (0 = off). Recorded in the run as the policy's shift_scene.")

    def __post_init__(self) -> None:
        if self.preset not in PRESETS:
            raise ConfigError("preset", self.preset, f"must be one of {', '.join(PRESETS)}")
        if self.steps is not None and self.epochs is not None:
            raise ConfigError("steps", self.steps, "give --steps or --epochs, not both")
        for name in ("steps", "epochs", "log_every", "eval_every", "checkpoint_every", "val_samples", "threads"):
            v = getattr(self, name)
            if v is not None and v <= 0:
                raise ConfigError(name, v, "must be positive")
        if not 0 <= self.val_fraction < 1:
            raise ConfigError("val_fraction", self.val_fraction, "must be in [0, 1)")
        if self.device not in ("auto", "cpu", "cuda"):
            raise ConfigError("device", self.device, "must be auto, cpu or cuda")
        if self.split is not None:
            parse_split(self.split)
        if self.shift_scene != "auto":
            try:
                value = float(self.shift_scene)
            except ValueError:
                raise ConfigError("shift_scene", self.shift_scene, "expected auto or a number of mm per pixel") from None
            if not value >= 0:
                raise ConfigError("shift_scene", self.shift_scene, "must be >= 0 mm per pixel")
            if value > 0 and not self.policy.image_shift:
                raise ConfigError("shift_scene", self.shift_scene, "needs the policy's image_shift > 0")
        if self.policy.shift_scene:
            raise ConfigError("policy.shift_scene", self.policy.shift_scene,
                              "is set by train's own shift_scene (auto or mm per pixel)")

    @property
    def effective_split_seed(self) -> int:
        return self.seed if self.split_seed is None else self.split_seed

    @property
    def fold(self) -> Optional[int]:
        return None if self.split is None else parse_split(self.split)


def resolve_config(episodes: Path, out: Path, config_file: Optional[Path] = None, preset: Optional[str] = None,
                   policy: Optional[dict[str, Any]] = None, **options: Any) -> TrainConfig:
    """The TrainConfig of a command line: the preset (`preset`, else the file's, else cpu), the
    file's overrides over it, then the options given (None = not given) and `policy` field values."""
    data = read_toml(config_file) if config_file is not None else {}
    name = preset or data.get("preset", "cpu")
    base = TrainConfig(episodes=episodes, out=out, preset=name, policy=policy_preset(name))
    if data:
        base = apply_overrides(base, {k: v for k, v in data.items() if k != "preset"}, Path(config_file),
                               skip=("episodes", "out"))
    return replace_given(base, policy=base.policy.replace(**(policy or {})), **options)


def parse_split(text: str) -> int:
    """'K/5' -> K (1..5)."""
    try:
        k, n = (int(v) for v in text.split("/"))
    except ValueError:
        raise ConfigError("split", text, "expected K/5, e.g. 2/5") from None
    if n != N_FOLDS or not 1 <= k <= N_FOLDS:
        raise ConfigError("split", text, f"expected K/{N_FOLDS} with K in 1..{N_FOLDS}")
    return k


@dataclass(frozen=True)
class TrainResult:
    out: Path
    method: str
    steps: int
    total_steps: int
    epochs: float
    n_train: int
    n_val: int
    n_test: int
    parameters: int
    final_loss: float
    best_val_loss: Optional[float]
    samples_per_s: float
    seconds: float
    resumed_from: Optional[int]
    best_checkpoint: Path
    last_checkpoint: Path


def split_episodes(ids: list[str], fold: Optional[int], val_fraction: float,
                   seed: int) -> tuple[list[str], list[str], list[str]]:
    """(train, val, test) episode ids; folds come from a seeded permutation of the sorted ids."""
    ids = sorted(ids)
    test: list[str] = []
    if fold is not None:
        if len(ids) < N_FOLDS:
            raise InputError(f"--split needs at least {N_FOLDS} episodes, got {len(ids)}", field="--split")
        perm = np.random.default_rng(seed).permutation(len(ids))
        test = sorted(ids[i] for i in np.array_split(perm, N_FOLDS)[fold - 1])
    rest = [i for i in ids if i not in test]
    n_val = max(1, round(val_fraction * len(rest))) if val_fraction > 0 and len(rest) >= 2 else 0
    val = sorted(rest[i] for i in np.random.default_rng([seed, 1]).permutation(len(rest))[:n_val])
    return [i for i in rest if i not in val], val, test


def lr_factor(step: int, total: int, warmup: int, min_ratio: float) -> float:
    """Linear warm-up, then cosine decay from 1 to min_ratio (paper: cosine decay)."""
    if step < warmup:
        return (step + 1) / warmup
    p = min(1.0, (step - warmup) / max(1, total - warmup))
    return min_ratio + (1 - min_ratio) * 0.5 * (1 + math.cos(math.pi * p))


def batch_indices(step: int, n: int, batch: int, seed: int) -> np.ndarray:
    """The global batch of `step`: epoch e is one seeded permutation of all n samples."""
    per_epoch = max(1, n // batch)
    epoch, j = divmod(step, per_epoch)
    perm = np.random.default_rng([seed, epoch]).permutation(n)
    return perm[j * batch:(j + 1) * batch]


def to_tensors(b: dict[str, np.ndarray], device: torch.device) -> dict[str, torch.Tensor]:
    import torch

    return {k: torch.from_numpy(v).to(device, non_blocking=True) for k, v in b.items()}


def validate(model: torch.nn.Module, ds: D.ChunkDataset, idx: np.ndarray, cfg: PolicyConfig,
             device: torch.device) -> float:
    """Reconstruction loss at z = 0 (as deployed) over fixed validation samples."""
    import torch

    from rcmact_cli.policy.modeling import act_loss

    was = model.training
    model.eval()
    num = den = 0.0
    for s in range(0, len(idx), 64):
        b = to_tensors(ds.batch(idx[s:s + 64]), device)
        with torch.no_grad():
            pred = model(b["qpos"], b["images"])[0]  # (B, K, A)
        n_valid = float((~b["is_pad"]).sum()) * pred.shape[-1]
        num += float(act_loss(pred, b["action"], b["is_pad"], None, None, cfg.loss)["recon"]) * n_valid
        den += n_valid
    model.train(was)
    return num / max(den, 1.0)


@dataclass
class Setup:
    """What every step of a training needs: where, on what device, with which rank."""

    config: TrainConfig
    device: torch.device
    world: int
    rank: int

    @property
    def out(self) -> Path:
        return Path(self.config.out)

    @property
    def last_path(self) -> Path:
        return RN.checkpoint_path(self.out, "last")

    @property
    def best_path(self) -> Path:
        return RN.checkpoint_path(self.out, "best")


@dataclass
class Data:
    """The episodes split and loaded, their normalisation and the resolved policy config."""

    cfg: PolicyConfig
    infos: list[D.EpisodeInfo]
    train_ids: list[str]
    val_ids: list[str]
    test_ids: list[str]
    stats: dict[str, list[float]]
    train_ds: D.ChunkDataset
    val_ds: Optional[D.ChunkDataset]
    val_idx: Optional[np.ndarray]
    per_epoch: int
    total: int


def is_main_process() -> bool:
    """Rank 0 of a torchrun job, or a plain process: the one that writes files and reports."""
    return int(os.environ.get("RANK", "0")) == 0


def start(config: TrainConfig) -> Setup:
    """The device, the process group under torchrun, and the CPU threads."""
    import torch
    import torch.distributed as dist

    world, rank = int(os.environ.get("WORLD_SIZE", "1")), int(os.environ.get("RANK", "0"))
    use_cuda = config.device == "cuda" or (config.device == "auto" and torch.cuda.is_available())
    if config.device == "cuda" and not torch.cuda.is_available():
        raise InputError("--device cuda but no CUDA device is available", field="--device")
    device = torch.device(f"cuda:{int(os.environ.get('LOCAL_RANK', '0'))}" if use_cuda else "cpu")
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if use_cuda else "gloo")
    if not use_cuda:
        torch.set_num_threads(config.threads or max(1, (os.cpu_count() or 1) // world))
    return Setup(config, device, world, rank)


def resolve_policy(config: TrainConfig, infos: list[D.EpisodeInfo]) -> PolicyConfig:
    """The policy config with shift_scene resolved: from the camera matrices ('auto'), or as given."""
    cfg = config.policy
    if not cfg.image_shift:
        return cfg
    if config.shift_scene == "auto":
        if not D.has_camera_matrices(infos):
            return cfg  # no camera model: the frames move alone
        return dataclasses.replace(cfg, shift_scene=round(D.scene_mm_per_px(infos, cfg.image_size), 6))
    return dataclasses.replace(cfg, shift_scene=float(config.shift_scene))


def load_data(s: Setup, report: Callable[..., None]) -> tuple[Data, Optional[dict[str, Any]]]:
    """Scan and split the episodes, check them before anything is written, build the frame caches
    (rank 0; the others wait and map them) and the datasets; the resume checkpoint if resuming."""
    import torch.distributed as dist

    from rcmact_cli.policy.checkpoint import load_checkpoint

    config = s.config
    infos = D.scan_episodes(F.list_h5(config.episodes))
    by_id = {e.episode_id: e for e in infos}
    cfg = resolve_policy(config, infos)
    train_ids, val_ids, test_ids = split_episodes(list(by_id), config.fold, config.val_fraction,
                                                   config.effective_split_seed)
    longest = max(e.task_rows for e in infos)
    if cfg.chunk > longest:
        raise InputError(f"--chunk {cfg.chunk} is longer than every episode (longest has {longest} task rows)",
                         field="--chunk")
    if config.resume and not s.last_path.is_file():
        raise InputError("--resume but the run has no checkpoints/last.pt", s.last_path)
    if not config.resume and (s.last_path.exists() or s.best_path.exists()):
        raise InputError("run directory already holds a training run; pass --resume or choose another --out", s.out)
    resume_data = load_checkpoint(s.last_path) if config.resume else None
    if resume_data is not None and resume_data["policy_config"] != to_jsonable(cfg):
        old = resume_data["policy_config"]
        diff = sorted(k for k, v in to_jsonable(cfg).items() if old.get(k) != v)
        raise InputError(f"--resume with a different policy config ({', '.join(diff)}); use the run's settings",
                         s.last_path, diff[0])
    if resume_data is not None and not config.epochs:  # a finished run is refused before anything is written
        refuse_finished(resume_data, config.steps or PRESET_STEPS[config.preset], s.last_path)
    cache_dir = Path(config.cache_dir) if config.cache_dir else s.out / RN.CACHE_DIR
    made_cache = config.cache_dir is None and not cache_dir.exists()
    if s.rank == 0:
        for i, e in enumerate(infos):
            D.build_cache(e, cfg.image_size, cache_dir)
            report("cache frames", i + 1, len(infos), loss=float("nan"), lr=0.0, sps=0.0)
    if s.world > 1:
        dist.barrier()
    episodes = {i: D.load_episode(by_id[i], cfg.image_size, cache_dir) for i in train_ids + val_ids}
    stats = resume_data["stats"] if resume_data else D.compute_stats(
        [episodes[i] for i in train_ids], chunk=cfg.chunk, action_mode=cfg.action_mode)
    train_ds = D.ChunkDataset([episodes[i] for i in train_ids], cfg.chunk, stats, cfg.action_mode)
    val_ds = D.ChunkDataset([episodes[i] for i in val_ids], cfg.chunk, stats, cfg.action_mode) if val_ids else None
    val_idx = (np.unique(np.linspace(0, len(val_ds) - 1, min(config.val_samples, len(val_ds))).round().astype(int))
               if val_ds else None)
    per_epoch = max(1, len(train_ds) // cfg.batch_size)
    total = config.steps or (config.epochs * per_epoch if config.epochs else PRESET_STEPS[config.preset])
    if resume_data is not None:
        try:
            refuse_finished(resume_data, total, s.last_path)
        except InputError:
            if made_cache and s.rank == 0:  # the run's own cache, built for nothing: the run left as it was
                shutil.rmtree(cache_dir, ignore_errors=True)
            raise
    return Data(cfg, infos, train_ids, val_ids, test_ids, stats, train_ds, val_ds, val_idx, per_epoch,
                total), resume_data


def refuse_finished(resume_data: dict[str, Any], total: int, path: Path) -> None:
    if int(resume_data["step"]) >= total:
        raise InputError(f"the run finished at step {int(resume_data['step'])} of {total}: nothing to "
                         "resume", path, "step")


def build_model(s: Setup, d: Data, resume_data: Optional[dict[str, Any]]):
    """The seeded model, AdamW and the cosine schedule, restored from `resume_data` if resuming;
    returns them with the first step and the best validation loss so far."""
    import torch

    from rcmact_cli.policy.modeling import ACTModel

    cfg, ref = d.cfg, d.infos[0]
    torch.manual_seed(s.config.seed)
    model = ACTModel(cfg, D.state_input_dim(ref.state_dim, cfg.action_mode), ref.action_dim, len(ref.cameras),
                     tuple(d.stats["image_mean"]), tuple(d.stats["image_std"])).to(s.device)
    # fused: one kernel for the whole update instead of ~10 small ops per parameter tensor, 7.5 ->
    # 1.8 ms a cpu-preset step on one thread (~2 % of it), the same weights within 5e-7 after 60 steps.
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, betas=(cfg.beta1, cfg.beta2),
                            weight_decay=cfg.weight_decay, fused=True)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda step: lr_factor(step, d.total, cfg.warmup_steps, cfg.lr_min_ratio))
    first, best_val = 0, None
    if resume_data is not None:
        model.load_state_dict(resume_data["model"])
        opt.load_state_dict(resume_data["optimizer"])
        sched.load_state_dict(resume_data["scheduler"])
        first, best_val = int(resume_data["step"]), resume_data.get("best_val_loss")
    return model, opt, sched, first, best_val


def train_step(s: Setup, d: Data, net: torch.nn.Module, model: torch.nn.Module, opt, sched,
               step: int) -> tuple[dict[str, torch.Tensor], int, float]:
    """One optimiser step; returns the losses, the samples seen and the seconds spent on data.

    Exact resume needs no saved RNG state: the data order, the image shift and the torch seed
    of every step are pure functions of (seed, step, rank)."""
    import torch

    from rcmact_cli.policy.modeling import act_loss

    cfg, seed = d.cfg, s.config.seed
    torch.manual_seed(seed * 1_000_003 + step * 97 + s.rank)  # dropout and z noise of this step
    t0 = time.perf_counter()
    idx = batch_indices(step, len(d.train_ds), cfg.batch_size, seed)
    local = cfg.batch_size // s.world if s.world > 1 else cfg.batch_size
    idx = idx[s.rank::s.world][:local]
    batch = d.train_ds.batch(idx)
    if cfg.image_shift:
        batch["images"], shift = D.shift_images(batch["images"], cfg.image_shift,
                                                np.random.default_rng([seed, step, s.rank, 7]))
        if cfg.shift_scene:  # the scene moved in C0: its labels move with the frames
            d.train_ds.move_scene(batch, shift, cfg.shift_scene)
    b = to_tensors(batch, s.device)
    data_s = time.perf_counter() - t0
    with torch.autocast(s.device.type, dtype=torch.bfloat16, enabled=cfg.precision == "bf16"):
        pred, mu, logvar = net(b["qpos"], b["images"], b["action"], b["is_pad"])  # (B, K, A), (B, L), (B, L)
    losses = act_loss(pred.float(), b["action"], b["is_pad"], mu.float(), logvar.float(), cfg.loss,
                      cfg.kl_weight)
    opt.zero_grad(set_to_none=True)
    losses["loss"].backward()
    if cfg.grad_clip > 0:
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
    opt.step()
    sched.step()
    return losses, len(idx) * s.world, data_s


def run(config: TrainConfig, progress: Optional[Callable[..., None]] = None) -> TrainResult:
    """Train; returns a summary. Raises InputError on unusable inputs, never prints."""
    import torch
    import torch.distributed as dist

    from rcmact_cli.policy.checkpoint import save_checkpoint
    from rcmact_cli.policy.modeling import count_parameters

    t_start = time.perf_counter()
    report = progress or (lambda *a, **k: None)
    s = start(config)
    folder, source = FD.input_folder(config.episodes, ("sync", "calibrate"))  # a complete folder only
    d, resume_data = load_data(s, report)
    model, opt, sched, first, best_val = build_model(s, d, resume_data)
    net = torch.nn.parallel.DistributedDataParallel(model) if s.world > 1 else model
    ref = d.infos[0]
    method = D.method_name(d.infos)
    meta = {"policy_config": to_jsonable(d.cfg), "stats": d.stats, "cameras": list(ref.cameras),
            "rate_hz": ref.rate_hz, "state_dim": ref.state_dim, "action_dim": ref.action_dim, "method": method,
            "train_episodes": d.train_ids, "seed": config.seed,
            F.A_STAGE: "train", F.A_CONFIG: run_provenance_config(config, d.cfg),
            F.A_INPUTS: [FD.manifest_record(folder)]}
    metrics = s.out / RN.METRICS
    if s.rank == 0:
        RN.open_run(s.out)
        write_run_config(s.out, config, d.cfg, method, d.infos, d.train_ids, d.val_ids, d.test_ids, d.total, ref,
                         folder, source)
        trim_metrics(metrics, first)

    net.train()
    loss_val, window_t, window_n, data_s, model_s, sps = float("nan"), time.perf_counter(), 0, 0.0, 0.0, 0.0
    for step in range(first, d.total):
        t0 = time.perf_counter()
        losses, n, step_data_s = train_step(s, d, net, model, opt, sched, step)
        data_s, model_s = data_s + step_data_s, model_s + (time.perf_counter() - t0 - step_data_s)
        window_n += n
        loss_val = float(losses["loss"].detach())
        done = step + 1
        if done % config.log_every == 0 or done == d.total:
            now = time.perf_counter()
            sps = window_n / max(now - window_t, 1e-9)
            if s.rank == 0:
                append_metrics(metrics, {
                    "step": done, "epoch": done / d.per_epoch, "loss": loss_val,
                    "recon": float(losses["recon"].detach()), "kl": float(losses["kl"].detach()),
                    "lr": sched.get_last_lr()[0], "samples_per_s": sps, "data_s": data_s, "model_s": model_s})
            window_t, window_n, data_s, model_s = now, 0, 0.0, 0.0
        if done % config.eval_every == 0 or done == d.total:
            val = validate(model, d.val_ds, d.val_idx, d.cfg, s.device) if d.val_ds else loss_val
            if s.rank == 0:
                append_metrics(metrics, {"step": done, "val_loss": val if d.val_ds else None})
            if best_val is None or val < best_val:
                best_val = val
                if s.rank == 0:
                    save_checkpoint(s.best_path, {**meta, "model": model.state_dict(), "step": done,
                                                  "val_loss": val if d.val_ds else None, "best_val_loss": best_val})
        if (done % config.checkpoint_every == 0 or done == d.total) and s.rank == 0:
            save_checkpoint(s.last_path, {**meta, "model": model.state_dict(), "optimizer": opt.state_dict(),
                                          "scheduler": sched.state_dict(), "step": done, "total_steps": d.total,
                                          "best_val_loss": best_val})
        report("train", done, d.total, loss=loss_val, lr=sched.get_last_lr()[0], sps=sps)
    if s.rank == 0:
        RN.seal_run(s.out, meta[F.A_CONFIG], meta[F.A_INPUTS])
        if config.cache_dir is None:  # the run's own frame cache: derived, outside the manifest, and as
            shutil.rmtree(s.out / RN.CACHE_DIR, ignore_errors=True)  # large as the episodes' frames
    if s.world > 1:
        dist.barrier()
    return TrainResult(out=s.out, method=method, steps=d.total, total_steps=d.total, epochs=d.total / d.per_epoch,
                       n_train=len(d.train_ids), n_val=len(d.val_ids), n_test=len(d.test_ids),
                       parameters=count_parameters(model), final_loss=loss_val,
                       best_val_loss=best_val if d.val_ds else None, samples_per_s=sps,
                       seconds=time.perf_counter() - t_start, resumed_from=first if config.resume else None,
                       best_checkpoint=s.best_path, last_checkpoint=s.last_path)


def run_provenance_config(config: TrainConfig, cfg: PolicyConfig) -> dict[str, Any]:
    """The resolved training config as checkpoints and the run manifest record it: without --out and
    --resume, so a resumed run's checkpoints are the uninterrupted run's bytes, wherever it lies."""
    return {**{k: v for k, v in to_jsonable(config).items() if k not in ("out", "resume")},
            "policy": to_jsonable(cfg)}


def write_run_config(out: Path, config: TrainConfig, cfg: PolicyConfig, method: str, infos: list[D.EpisodeInfo],
                     train: list[str], val: list[str], test: list[str], total: int, ref: D.EpisodeInfo,
                     folder: Path, source: dict[str, Any]) -> None:
    """RUN/config.json: what later stages (evaluate, report) read instead of re-asking for flags;
    `source` is the verified manifest of the episode folder, whose C0 deployment must solve against."""
    by_id = {e.episode_id: e for e in infos}
    calibration = ({"c0": source.get("c0"), "fiducials": (source.get(F.A_CONFIG) or {}).get("fiducials")}
                   if ref.format == F.CALIBRATED_FORMAT else None)
    F.write_json(out / RN.RUN_CONFIG, {
        F.A_CONFIG: run_provenance_config(config, cfg), F.A_INPUTS: [FD.manifest_record(folder)],
        "calibration": calibration, "phantom_id": F.phantom_id_of([e.path for e in infos]),
        F.A_FORMAT: RN.RUN_FORMAT, F.A_VERSION: F.FORMAT_VERSION, F.A_STAGE: "train", F.A_RCMACT_VERSION: __version__,
        "method": method, "input_format": ref.format, "rate_hz": ref.rate_hz, "cameras": list(ref.cameras),
        "total_steps": total, "policy": dataclasses.asdict(cfg), "train": {**to_jsonable(config), "policy": None},
        "episodes": [{"episode_id": e.episode_id, "path": str(e.path.resolve()), "sha256": e.sha256,
                      "rows": e.rows, "task_start_index": e.task_start} for e in sorted(infos, key=lambda e: e.episode_id)],
        "split": {"fold": config.fold, "n_folds": N_FOLDS, "seed": config.effective_split_seed, "train": train, "val": val,
                  "test": test, "test_paths": [str(by_id[i].path.resolve()) for i in test]},
        "checkpoints": {k: str(RN.checkpoint_path(Path(), k)) for k in RN.CHECKPOINTS},
    })


def append_metrics(path: Path, row: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as f:
        f.write(json.dumps(to_jsonable(row), sort_keys=True) + "\n")


def trim_metrics(path: Path, step: int) -> None:
    """On resume, drop lines a stopped run logged after its last checkpoint (they are re-run)."""
    if not path.exists():
        return
    keep = [ln for ln in path.read_text().splitlines() if ln.strip() and json.loads(ln).get("step", 0) <= step]
    with F.atomic_path(path) as tmp:
        tmp.write_text("".join(ln + "\n" for ln in keep))
