"""Stage `train`: fit the RCM-ACT policy to synced or calibrated episodes (paper Alg. 1, phase 2).

Writes into the run directory RUN:
  RUN/config.json             resolved config, method, episodes with SHA-256, the train/val/test split
  RUN/metrics.jsonl           one JSON line per log interval and per validation
  RUN/checkpoints/last.pt     everything needed to resume exactly (weights, optimiser, scheduler, step)
  RUN/checkpoints/best.pt     lowest validation loss (deployable; no optimiser state)
  RUN/cache/                  uint8 frame caches keyed by episode SHA-256 and image size
With --ema-decay, "model" in both checkpoints is the weight average (what validation scored and what is
deployed) and last.pt keeps the raw training weights as "train_model" for --resume.

Exact resume needs no saved RNG state: the data order and the torch seed of every step are
pure functions of (seed, step, rank), so step s of a resumed run sees what it would have seen.
Calibrated inputs give "RCM-ACT"; synced inputs give the "ACT" baseline through the same code.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Optional

import numpy as np
import torch
import torch.distributed as dist

from rcmact_cli import __version__
from rcmact_cli.core import formats as F
from rcmact_cli.core.config import doc, to_jsonable
from rcmact_cli.core.errors import ConfigError, InputError
from rcmact_cli.policy import data as D
from rcmact_cli.policy.checkpoint import load_checkpoint, save_checkpoint
from rcmact_cli.policy.configuration import PRESET_STEPS, PRESETS, PolicyConfig
from rcmact_cli.policy.modeling import ACTModel, act_loss, count_parameters

RUN_FORMAT = "rcmact-train-run"
N_FOLDS = 5


@dataclass(frozen=True)
class TrainConfig:
    """Options of `rcmact train`."""

    episodes: Path = doc(help="Directory of synced/calibrated episode files (or one file).")
    out: Path = doc(help="Run directory for config.json, metrics.jsonl, checkpoints/ and cache/.")
    policy: PolicyConfig = doc(default_factory=PolicyConfig, help="Model and optimisation settings (a preset plus overrides).")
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
    cache_dir: Optional[Path] = doc(None, help="Frame cache directory (default RUN/cache).")
    threads: Optional[int] = doc(None, help="torch CPU threads per process (default: all cores / processes).")
    shift_scene_auto: bool = doc(False, help="Set the policy's shift_scene from the episodes' camera matrices "
                                             "(attr P of each camera's frames; docs/formats.md): the floor's mm "
                                             "per pixel at the policy's image size, recorded in the run.")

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
        if self.shift_scene_auto and self.policy.shift_scene:
            raise ConfigError("shift_scene", self.policy.shift_scene, "give a number or auto, not both")

    @property
    def effective_split_seed(self) -> int:
        return self.seed if self.split_seed is None else self.split_seed

    @property
    def fold(self) -> Optional[int]:
        return None if self.split is None else parse_split(self.split)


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


def aim_loss(aim: torch.Tensor, tip: torch.Tensor, grasp: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Mean squared error of the tip estimate aim[:, 0] (B, 2) against the state's x, y on every
    row plus that of the grasp point estimate aim[:, 1] over the rows where `valid` (B,) holds."""
    v = valid.to(aim.dtype)[:, None]  # (B, 1)
    tip_err = ((aim[:, 0] - tip) ** 2).mean()
    return tip_err + (((aim[:, 1] - grasp) ** 2) * v).sum() / (2 * v.sum()).clamp(min=1.0)


def to_tensors(b: dict[str, np.ndarray], device: torch.device) -> dict[str, torch.Tensor]:
    return {k: torch.from_numpy(v).to(device, non_blocking=True) for k, v in b.items()}


@torch.no_grad()
def validate(model: torch.nn.Module, ds: D.ChunkDataset, idx: np.ndarray, cfg: PolicyConfig,
             device: torch.device) -> float:
    """Reconstruction loss at z = 0 (as deployed) over fixed validation samples."""
    was = model.training
    model.eval()
    num = den = 0.0
    for s in range(0, len(idx), 64):
        b = to_tensors(ds.batch(idx[s:s + 64]), device)
        pred = model(b["qpos"], b["images"])[0]  # (B, K, A)
        n_valid = float((~b["is_pad"]).sum()) * pred.shape[-1]
        num += float(act_loss(pred, b["action"], b["is_pad"], None, None, cfg.loss)["recon"]) * n_valid
        den += n_valid
    model.train(was)
    return num / max(den, 1.0)


def run(config: TrainConfig, progress: Optional[Callable[..., None]] = None) -> TrainResult:
    """Train; returns a summary. Raises InputError on unusable inputs, never prints."""
    t_start = time.perf_counter()
    report = progress or (lambda *a, **k: None)
    world, rank = int(os.environ.get("WORLD_SIZE", "1")), int(os.environ.get("RANK", "0"))
    use_cuda = config.device == "cuda" or (config.device == "auto" and torch.cuda.is_available())
    if config.device == "cuda" and not torch.cuda.is_available():
        raise InputError("--device cuda but no CUDA device is available", field="--device")
    device = torch.device(f"cuda:{int(os.environ.get('LOCAL_RANK', '0'))}" if use_cuda else "cpu")
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if use_cuda else "gloo")
    if not use_cuda:
        torch.set_num_threads(config.threads or max(1, (os.cpu_count() or 1) // world))
    cfg, out = config.policy, Path(config.out)
    ckpt_dir = out / "checkpoints"
    last_path, best_path = ckpt_dir / "last.pt", ckpt_dir / "best.pt"

    # --- inputs, split, checks before anything is written
    infos = D.scan_episodes(F.list_h5(config.episodes))
    by_id = {e.episode_id: e for e in infos}
    if config.shift_scene_auto:
        cfg = dataclasses.replace(cfg, shift_scene=round(D.scene_mm_per_px(infos, cfg.image_size), 6))
    train_ids, val_ids, test_ids = split_episodes(list(by_id), config.fold, config.val_fraction,
                                                   config.effective_split_seed)
    longest = max(e.task_rows for e in infos)
    if cfg.chunk > longest:
        raise InputError(f"--chunk {cfg.chunk} is longer than every episode (longest has {longest} task rows)",
                         field="--chunk")
    if config.resume and not last_path.is_file():
        raise InputError("--resume but the run has no checkpoints/last.pt", last_path)
    if not config.resume and (last_path.exists() or best_path.exists()):
        raise InputError("run directory already holds a training run; pass --resume or choose another --out", out)
    resume_data = load_checkpoint(last_path) if config.resume else None
    if resume_data is not None and resume_data["policy_config"] != to_jsonable(cfg):
        old = resume_data["policy_config"]
        diff = sorted(k for k, v in to_jsonable(cfg).items() if old.get(k) != v)
        raise InputError(f"--resume with a different policy config ({', '.join(diff)}); use the run's settings",
                         last_path, diff[0])

    # --- data (rank 0 builds the frame caches, the others wait and map them)
    cache_dir = Path(config.cache_dir) if config.cache_dir else out / "cache"
    if rank == 0:
        for i, e in enumerate(infos):
            D.build_cache(e, cfg.image_size, cache_dir)
            report("cache frames", i + 1, len(infos), loss=float("nan"), lr=0.0, sps=0.0)
    if world > 1:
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

    # --- model and optimiser
    torch.manual_seed(config.seed)
    ref = infos[0]
    model = ACTModel(cfg, ref.state_dim, ref.action_dim, len(ref.cameras), tuple(stats["image_mean"]),
                     tuple(stats["image_std"])).to(device)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, betas=(cfg.beta1, cfg.beta2),
                            weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: lr_factor(s, total, cfg.warmup_steps, cfg.lr_min_ratio))
    start, best_val = 0, None
    ema = copy.deepcopy(model).requires_grad_(False) if cfg.ema_decay > 0 else None
    deployable = ema if ema is not None else model  # what is validated, saved as "model" and deployed
    if resume_data is not None:
        model.load_state_dict(resume_data["train_model" if ema is not None else "model"])
        if ema is not None:
            ema.load_state_dict(resume_data["model"])
        opt.load_state_dict(resume_data["optimizer"])
        sched.load_state_dict(resume_data["scheduler"])
        start, best_val = int(resume_data["step"]), resume_data.get("best_val_loss")
    net = torch.nn.parallel.DistributedDataParallel(model) if world > 1 else model
    method = D.method_name(infos)
    meta = {"policy_config": to_jsonable(cfg), "stats": stats, "cameras": list(ref.cameras), "rate_hz": ref.rate_hz,
            "state_dim": ref.state_dim, "action_dim": ref.action_dim, "method": method,
            "train_episodes": train_ids, "seed": config.seed}
    if rank == 0:
        write_run_config(out, config, cfg, method, infos, train_ids, val_ids, test_ids, total, ref)
        trim_metrics(out / "metrics.jsonl", start)

    # --- the loop
    net.train()
    local = cfg.batch_size // world if world > 1 else cfg.batch_size
    loss_val, window_t, window_n = float("nan"), time.perf_counter(), 0
    data_s = model_s = 0.0
    sps = 0.0
    for step in range(start, total):
        torch.manual_seed(config.seed * 1_000_003 + step * 97 + rank)  # dropout and z noise of this step
        t0 = time.perf_counter()
        idx = batch_indices(step, len(train_ds), cfg.batch_size, config.seed)
        idx = idx[rank::world][:local]
        batch = train_ds.batch(idx)
        if cfg.image_rotate:  # before the shift; seeded by (seed, step, rank) as well
            train_ds.rotate(batch, cfg.image_rotate, np.random.default_rng([config.seed, step, rank, 11]))
        if cfg.image_shift:  # seeded by (seed, step, rank): resume stays exact
            batch["images"], batch["shift"] = D.shift_images(batch["images"], cfg.image_shift,
                                                             np.random.default_rng([config.seed, step, rank, 7]),
                                                             cfg.image_shift_independent, return_shift=True)
            if cfg.shift_scene:  # the scene moved in C0: its labels move with the frames, none to undo
                train_ds.move_scene(batch, batch.pop("shift"), cfg.shift_scene)
        b = to_tensors(batch, device)
        t1 = time.perf_counter()
        q_in = b["qpos"]
        if cfg.state_noise > 0:  # drawn after the step's seed: resume stays exact
            q_in = q_in + cfg.state_noise * torch.randn_like(q_in)  # (B, S)
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=cfg.precision == "bf16"):
            pred, mu, logvar, aim = net(q_in, b["images"], b["action"], b["is_pad"], return_aim=True,
                                        shift=b.get("shift"))  # (B, K, A), (B, 2, 2) or None
        losses = act_loss(pred.float(), b["action"], b["is_pad"], mu.float(), logvar.float(), cfg.loss,
                          cfg.kl_weight)
        if aim is not None:  # the auxiliary aim loss: the tip on every row, the grasp point before it
            losses["aim"] = aim_loss(aim.float(), b["qpos"][:, :2], b["aim"], b["aim_valid"])
            losses["loss"] = losses["loss"] + cfg.aim_aux * losses["aim"]
        opt.zero_grad(set_to_none=True)
        losses["loss"].backward()
        if cfg.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
        opt.step()
        sched.step()
        if ema is not None:
            update_ema(ema, model, cfg.ema_decay, step)
        t2 = time.perf_counter()
        data_s, model_s, window_n = data_s + (t1 - t0), model_s + (t2 - t1), window_n + len(idx) * world
        loss_val = float(losses["loss"].detach())
        done = step + 1
        if done % config.log_every == 0 or done == total:
            now = time.perf_counter()
            sps = window_n / max(now - window_t, 1e-9)
            if rank == 0:
                append_metrics(out / "metrics.jsonl", {
                    "step": done, "epoch": done / per_epoch, "loss": loss_val, "recon": float(losses["recon"].detach()),
                    "kl": float(losses["kl"].detach()), "lr": sched.get_last_lr()[0], "samples_per_s": sps,
                    "data_s": data_s, "model_s": model_s,
                    **({"aim": float(losses["aim"].detach())} if "aim" in losses else {})})
            window_t, window_n, data_s, model_s = now, 0, 0.0, 0.0
        if done % config.eval_every == 0 or done == total:
            val = validate(deployable, val_ds, val_idx, cfg, device) if val_ds else loss_val
            if rank == 0:
                append_metrics(out / "metrics.jsonl", {"step": done, "val_loss": val if val_ds else None})
            if best_val is None or val < best_val:
                best_val = val
                if rank == 0:
                    save_checkpoint(best_path, {**meta, "model": deployable.state_dict(), "step": done,
                                                "val_loss": val if val_ds else None, "best_val_loss": best_val})
        if done % config.checkpoint_every == 0 or done == total:
            if rank == 0:
                weights = {"model": deployable.state_dict()}
                if ema is not None:
                    weights["train_model"] = model.state_dict()  # the raw weights, for --resume
                save_checkpoint(last_path, {**meta, **weights, "optimizer": opt.state_dict(),
                                            "scheduler": sched.state_dict(), "step": done, "total_steps": total,
                                            "best_val_loss": best_val})
        report("train", done, total, loss=loss_val, lr=sched.get_last_lr()[0], sps=sps)
    if world > 1:
        dist.barrier()
    return TrainResult(out=out, method=method, steps=total, total_steps=total, epochs=total / per_epoch,
                       n_train=len(train_ids), n_val=len(val_ids), n_test=len(test_ids),
                       parameters=count_parameters(model), final_loss=loss_val,
                       best_val_loss=best_val if val_ds else None, samples_per_s=sps,
                       seconds=time.perf_counter() - t_start, resumed_from=start if config.resume else None,
                       best_checkpoint=best_path, last_checkpoint=last_path)


def update_ema(ema: torch.nn.Module, model: torch.nn.Module, decay: float, step: int) -> None:
    """ema <- d * ema + (1 - d) * model, d = min(decay, (1 + step) / (10 + step)) (the warm-up keeps
    the first steps' random weights from lingering); buffers are copied."""
    d = min(decay, (1 + step) / (10 + step))
    with torch.no_grad():
        e, m = list(ema.parameters()), list(model.parameters())
        torch._foreach_lerp_(e, m, 1.0 - d)
        for be, bm in zip(ema.buffers(), model.buffers()):
            be.copy_(bm)


def write_run_config(out: Path, config: TrainConfig, cfg: PolicyConfig, method: str, infos: list[D.EpisodeInfo],
                     train: list[str], val: list[str], test: list[str], total: int, ref: D.EpisodeInfo) -> None:
    """RUN/config.json: what later stages (evaluate, report) read instead of re-asking for flags."""
    by_id = {e.episode_id: e for e in infos}
    F.write_json(out / "config.json", {
        F.A_FORMAT: RUN_FORMAT, F.A_VERSION: F.FORMAT_VERSION, F.A_STAGE: "train", F.A_RCMACT_VERSION: __version__,
        "method": method, "input_format": ref.format, "rate_hz": ref.rate_hz, "cameras": list(ref.cameras),
        "total_steps": total, "policy": dataclasses.asdict(cfg), "train": {**to_jsonable(config), "policy": None},
        "episodes": [{"episode_id": e.episode_id, "path": str(e.path.resolve()), "sha256": e.sha256,
                      "rows": e.rows, "task_start_index": e.task_start} for e in sorted(infos, key=lambda e: e.episode_id)],
        "split": {"fold": config.fold, "n_folds": N_FOLDS, "seed": config.effective_split_seed, "train": train, "val": val,
                  "test": test, "test_paths": [str(by_id[i].path.resolve()) for i in test]},
        "checkpoints": {"best": "checkpoints/best.pt", "last": "checkpoints/last.pt"},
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
