"""Demo: the whole chain, each stage's files kept under one output folder.

  quick (default, `make demo`): ingest -> sync -> calibrate -> train (the recipe, a short
        budget) -> evaluate offline -> closed-loop rollouts (the rcmact runtime) ->
        failure-classify -> report, on the raw episodes given (sample_data/); minutes on a
        2-core CPU. The policy is undertrained: the quick preset shows the chain, not the
        paper's numbers.
  full: first simulates 30 expert demonstrations (`simulate demos` defaults; `episodes`
        overrides the count), then trains the recipe (`rcmact train` defaults) on each of the
        five splits 1/5 .. 5/5, evaluates each on its held-out fold, deploys the one with the
        lowest held-out grasp deviation (the paper's model selection, `rcmact select`;
        runs/rcm-act links to it) for 20 closed-loop trials with the rcmact runtime: the
        reproduction of docs/results.md.

The quick preset also deploys the shipped policy (`rcmact export policy`, default
RAW/policy: sample_data/policy) for 10 closed-loop trials beside the chain's own, so the
report's Table I shows both: that the chain runs, and what the method achieves. The policy is
deployed from a copy under OUT/runs/shipped (evaluate writes into the run it scores, and the
shipped folder stays as shipped); without a shipped policy the demo says so and goes on. The
report draws one trial of the shipped policy (the chain's without one) as a video and a
keyframe strip (report/video.py).

Both presets train and deploy with the commands' defaults; they differ only in the budget.
Every stage is called through its own `run(config)`, exactly as its command would. The demo
sits above the stages, beside cli.py: it is the one module that runs others (no stage imports
a stage).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

from rcmact_cli.core import runs as RN
from rcmact_cli.core.config import ProgressFn, doc, progress_or_default
from rcmact_cli.core.errors import ConfigError

STAGES = ("simulate", "ingest", "sync", "calibrate", "train", "evaluate-offline", "select", "rollout",
          "evaluate-deployment", "failure-classify", "shipped-policy", "report")
SHIPPED = "policy"  # the shipped policy's folder inside the raw data folder (sample_data/policy)


@dataclass(frozen=True)
class Preset:
    simulate_episodes: int  # 0: use the given raw episodes
    train_steps: Optional[int]  # None: the policy preset's budget
    split: Optional[str]
    trials: int
    time_limit_s: float
    # Model selection (stages/select.py): train on splits 1/5 .. folds/5 and deploy the run with
    # the lowest held-out grasp deviation; 1 trains `split` alone.
    folds: int = 1
    # Closed-loop trials of the shipped policy (0: not deployed), with the rollout's own time
    # limit: a trained policy places the ring in about 18 s (docs/results.md).
    shipped_trials: int = 0
    shipped_time_limit_s: float = 25.0


PRESETS = {
    "quick": Preset(simulate_episodes=0, train_steps=150, split=None, trials=2, time_limit_s=12.0, shipped_trials=10),
    "full": Preset(simulate_episodes=30, train_steps=None, split="1/5", trials=20, time_limit_s=25.0, folds=5),
}


@dataclass(frozen=True)
class DemoConfig:
    raw: Optional[Path] = doc(None, help="Raw episodes to start from (quick preset; default sample_data).")
    out: Path = doc(Path("demo_out"), help="Output folder; one sub-folder per stage.")
    preset: str = doc("quick", help="quick (minutes, sample data) or full (the paper-scale reproduction).")
    workers: int = doc(2, help="Processes for simulation and rollouts.")
    seed: int = doc(0, help="Seed of the simulated demonstrations and of training.")
    steps: Optional[int] = doc(None, help="Override the preset's training steps.")
    trials: Optional[int] = doc(None, help="Override the preset's closed-loop trials (of each deployed policy).")
    episodes: Optional[int] = doc(None, help="Override the number of simulated demonstrations (full preset).")
    time_limit_s: Optional[float] = doc(None, help="Override the preset's trial time limit (s).")
    shipped: Optional[Path] = doc(None, help="Shipped policy deployed beside the chain's (quick preset; "
                                             "default RAW/policy, skipped with a note when absent).")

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
    shipped: Optional[Path] = None  # the deployed copy of the shipped policy, when there is one
    media: Optional[dict[str, Any]] = None  # the report's video record (report/video.py)
    notes: list[str] = field(default_factory=list)


def run(cfg: DemoConfig, progress: Optional[ProgressFn] = None) -> DemoResult:
    """Run every stage in order; returns timings and the final report."""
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
    shipped = cfg.shipped or raw / SHIPPED
    deploy_shipped = bool(p.shipped_trials) and (cfg.shipped is not None or shipped.exists())
    if deploy_shipped:
        RN.verify_run(shipped)  # a damaged or foreign folder fails now, not after the chain
    elif p.shipped_trials:
        res.notes.append(f"no shipped policy at {shipped} (`rcmact export policy RUN --out {shipped}` "
                         "writes one): deployed the chain's policy only")
    if p.simulate_episodes:
        raw = out / "raw"
        simulate.run(simulate.DemosConfig(out=raw, episodes=cfg.episodes or p.simulate_episodes, seed=cfg.seed,
                                          workers=cfg.workers), progress)
    done("simulate")
    ingest.run(ingest.IngestConfig(inputs=(raw,), out=out / "ingested", strict=True), progress)
    done("ingest")
    sync.run(sync.SyncConfig(episodes=out / "ingested", out=out / "synced"), progress)
    done("sync")
    calibrate.run(calibrate.CalibrateConfig(episodes=out / "synced", out=out / "calibrated"), progress)
    done("calibrate")
    run_dir = out / "runs" / "rcm-act"
    folds = ([(run_dir, p.split)] if p.folds == 1 else
             [(out / "runs" / f"fold{k}", f"{k}/5") for k in range(1, p.folds + 1)])
    for fold_dir, split in folds:
        train.run(train.TrainConfig(episodes=out / "calibrated", out=fold_dir, steps=cfg.steps or p.train_steps,
                                    split=split, seed=cfg.seed), progress)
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
                                      time_limit_s=cfg.time_limit_s or p.time_limit_s), progress)
    done("rollout")
    res.evaluation = evaluate.run(evaluate.EvaluateConfig(run=run_dir, rollouts=out / "rollouts"),
                                  progress)
    done("evaluate-deployment")
    res.failures = failure_classify.run(failure_classify.FailureConfig(
        rollouts=out / "rollouts", out=out / "rollouts" / "failures.json"), progress)
    done("failure-classify")
    video = out / "rollouts"
    if deploy_shipped:
        res.shipped = RN.copy_run(shipped, out / "runs" / "shipped")
        video = out / "rollouts-shipped"
        rollout.run(rollout.RolloutConfig(run=res.shipped, out=video, trials=cfg.trials or p.shipped_trials,
                                          workers=cfg.workers,
                                          time_limit_s=cfg.time_limit_s or p.shipped_time_limit_s), progress)
        evaluate.run(evaluate.EvaluateConfig(run=res.shipped, rollouts=video), progress)
        failure_classify.run(failure_classify.FailureConfig(rollouts=video, out=video / "failures.json"), progress)
    done("shipped-policy")
    runs = (run_dir,) if res.shipped is None else (run_dir, res.shipped)
    res.report = report.run(report.ReportConfig(runs=runs, out=out / "report", selection=selection,
                                                video=video), progress)
    res.media = res.report.media
    done("report")
    return res
