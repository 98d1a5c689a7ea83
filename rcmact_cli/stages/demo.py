"""Demo: the whole chain, each stage's files kept under one output folder.

  quick (default, `make demo`): ingest -> sync -> calibrate -> train (a short budget) ->
        evaluate offline -> closed-loop rollouts -> failure-classify -> report, on the raw
        episodes given (sample_data/); minutes on a 2-core CPU. The policy is undertrained:
        the quick preset shows the chain, not the paper's numbers.
  full: first simulates 30 expert demonstrations (DART noise 0.3 mm; `episodes` overrides the
        count), then trains RCM-ACT (cpu preset, chunk 90, relative-xy targets, 3-px shared
        image shift read as a move of the scene at 0.126 mm/px, 3500 steps) on each of the
        five splits 1/5 .. 5/5, evaluates each on its held-out fold, deploys the one with the
        lowest held-out grasp deviation (the paper's model selection, `rcmact select`;
        runs/rcm-act links to it) and runs 20 closed-loop trials with the binary gripper and
        ACT ensembling over 15 chunks: the reproduction recorded in docs/results.md (docs/reproduce.sh runs it two trainings at a time, plus
        the paper-runtime deployment and a second set of fresh scenes).

Both presets train with the recipe docs/results.md arrived at (in-plane offsets as targets,
shifted frames); the quick preset's sample_data episodes were recorded without DART noise.

Every stage is called through its own `run(config)`, exactly as its command would.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

from rcmact_cli.core.config import ProgressFn, doc, progress_or_default
from rcmact_cli.core.errors import ConfigError

STAGES = ("simulate", "ingest", "sync", "calibrate", "train", "evaluate-offline", "select", "rollout",
          "evaluate-deployment", "failure-classify", "report")


@dataclass(frozen=True)
class Preset:
    simulate_episodes: int  # 0: use the given raw episodes
    train_steps: Optional[int]  # None: the policy preset's budget
    chunk: int
    split: Optional[str]
    trials: int
    time_limit_s: float
    dart_noise_mm: float = 0.0  # of the simulated demonstrations
    action_mode: str = "relative-xy"
    image_shift: int = 3
    # The shift read as a move of the scene in C0 (policy.shift_scene, mm per px): the value the
    # measured runs used (train --shift-scene auto reads 0.1263 from the simulated cameras).
    shift_scene: float = 0.0
    # The deployment runtime (rollout.RolloutConfig); None keeps the paper's (continuous gripper,
    # exp weighting, m 0.8, N 3).
    runtime: Optional[dict[str, Any]] = None
    # Model selection (stages/select.py): train on splits 1/5 .. folds/5 and deploy the run with
    # the lowest held-out grasp deviation; 1 trains `split` alone.
    folds: int = 1


# Binary gripper (early close, armed release) + ACT ensembling over 15 chunks: the deployment
# runtime docs/results.md measured the full task with.
BINARY_ACT15 = dict(gripper="binary", gripper_close_above=0.15, gripper_open_below=0.5, weighting="act",
                    n_chunks=15)


PRESETS = {
    "quick": Preset(simulate_episodes=0, train_steps=150, chunk=90, split=None, trials=2,
                    time_limit_s=12.0),
    "full": Preset(simulate_episodes=30, train_steps=3500, chunk=90, split="1/5", trials=20,
                   time_limit_s=25.0, dart_noise_mm=0.3, runtime=BINARY_ACT15, folds=5, shift_scene=0.126),
}


@dataclass(frozen=True)
class DemoConfig:
    raw: Optional[Path] = doc(None, help="Raw episodes to start from (quick preset; default sample_data).")
    out: Path = doc(Path("demo_out"), help="Output folder; one sub-folder per stage.")
    preset: str = doc("quick", help="quick (minutes, sample data) or full (the paper-scale reproduction).")
    workers: int = doc(2, help="Processes for simulation and rollouts.")
    seed: int = doc(0, help="Seed of the simulated demonstrations and of training.")
    steps: Optional[int] = doc(None, help="Override the preset's training steps.")
    trials: Optional[int] = doc(None, help="Override the preset's closed-loop trials.")
    episodes: Optional[int] = doc(None, help="Override the number of simulated demonstrations (full preset).")
    time_limit_s: Optional[float] = doc(None, help="Override the preset's trial time limit (s).")

    def __post_init__(self):
        if self.preset not in PRESETS:
            raise ConfigError("preset", self.preset, f"use one of {', '.join(PRESETS)}")
        if self.workers < 1:
            raise ConfigError("workers", self.workers, "need at least one worker")
        if self.episodes is not None:
            if not PRESETS[self.preset].simulate_episodes:
                raise ConfigError("episodes", self.episodes, "the quick preset uses the given raw "
                                  "episodes; --episodes applies to --preset full")
            if self.episodes < 5:
                raise ConfigError("episodes", self.episodes, "need at least 5 to split 1/5")


@dataclass
class DemoResult:
    out: Path
    preset: str
    seconds: dict[str, float] = field(default_factory=dict)
    report: Any = None
    failures: Any = None
    evaluation: Any = None
    selection: Any = None  # select.SelectResult when the preset trains several folds


def run(cfg: DemoConfig, progress: Optional[ProgressFn] = None) -> DemoResult:
    """Run every stage in order; returns timings and the final report."""
    from rcmact_cli.policy.configuration import PRESETS as POLICY_PRESETS
    from rcmact_cli.stages import (calibrate, evaluate, failure_classify, ingest, report, rollout,
                                   select, simulate, sync, train)

    progress = progress_or_default(progress)
    p = PRESETS[cfg.preset]
    out = cfg.out
    res = DemoResult(out=out, preset=cfg.preset)
    clock = time.perf_counter()

    def done(stage: str) -> None:
        nonlocal clock
        now = time.perf_counter()
        res.seconds[stage] = round(now - clock, 2)
        clock = now
        progress("demo", STAGES.index(stage) + 1, len(STAGES))

    raw = cfg.raw or Path("sample_data")
    if p.simulate_episodes:
        raw = out / "raw"
        simulate.run(simulate.DemosConfig(out=raw, episodes=cfg.episodes or p.simulate_episodes, seed=cfg.seed,
                                          workers=cfg.workers, dart_noise_mm=p.dart_noise_mm), progress)
    done("simulate")
    ingest.run(ingest.IngestConfig(inputs=(raw,), out=out / "ingested", strict=True), progress)
    done("ingest")
    sync.run(sync.SyncConfig(episodes=out / "ingested", out=out / "synced"), progress)
    done("sync")
    calibrate.run(calibrate.CalibrateConfig(episodes=out / "synced", out=out / "calibrated"), progress)
    done("calibrate")
    run_dir = out / "runs" / "rcm-act"
    policy = dataclasses.replace(POLICY_PRESETS["cpu"], chunk=p.chunk, action_mode=p.action_mode,
                                 image_shift=p.image_shift, shift_scene=p.shift_scene)
    folds = ([(run_dir, p.split)] if p.folds == 1 else
             [(out / "runs" / f"fold{k}", f"{k}/5") for k in range(1, p.folds + 1)])
    for fold_dir, split in folds:
        train.run(train.TrainConfig(episodes=out / "calibrated", out=fold_dir, policy=policy,
                                    steps=cfg.steps or p.train_steps, split=split, seed=cfg.seed,
                                    eval_every=min(500, max(50, (cfg.steps or p.train_steps or 6000) // 10))),
                  progress)
    done("train")
    held_out_all = p.split is None  # no split: nothing is held out, say so (in-sample)
    for fold_dir, _ in folds:
        evaluate.run(evaluate.EvaluateConfig(run=fold_dir, episodes=out / "calibrated",
                                             all_episodes=held_out_all), progress)
    done("evaluate-offline")
    selection = out / "runs" / "select.json" if p.folds > 1 else None
    if selection is not None:
        res.selection = select.run(select.SelectConfig(runs=tuple(d for d, _ in folds),
                                                       out=selection, link=run_dir))
    done("select")
    rollout.run(rollout.RolloutConfig(run=run_dir, out=out / "rollouts", trials=cfg.trials or p.trials,
                                      workers=cfg.workers,
                                      time_limit_s=cfg.time_limit_s or p.time_limit_s,
                                      **(p.runtime or {})), progress)
    done("rollout")
    res.evaluation = evaluate.run(evaluate.EvaluateConfig(run=run_dir, rollouts=out / "rollouts"),
                                  progress)
    done("evaluate-deployment")
    res.failures = failure_classify.run(failure_classify.FailureConfig(
        rollouts=out / "rollouts", out=out / "rollouts" / "failures.json"), progress)
    done("failure-classify")
    res.report = report.run(report.ReportConfig(runs=(run_dir,), out=out / "report", selection=selection),
                            progress)
    done("report")
    return res
