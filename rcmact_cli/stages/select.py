"""Select: pick one of several trained runs by their offline evaluation (paper Sec. IV-A).

The paper's "model selection used five independent train/test splits derived from the 30
demonstration episodes": one recipe is trained once per split (`rcmact train --split K/5`,
K = 1..5), each run is evaluated offline on its own held-out fold (`rcmact evaluate RUN
--episodes DIR`), and the run with the best offline score is the one deployed. Closed-loop
results never enter the choice, so deploying the selected run is still a fair test.

Rule: the lowest `statistic` (mean by default) of `metric` over the run's held-out
episodes, grasp deviation by default (the paper's headline offline number); ties go to the
lower MSE, then to the run path. Grasp deviation and latency exist only for episodes on which
the policy closed the gripper, so for those metrics a run that missed fewer grasps always
ranks above one that missed more (a policy that never closes has no score and ranks last).
With the mean, a runner-up within one standard error of the difference from the winner is
flagged (`within_noise`, and a note): six held-out episodes often cannot separate two runs
whose closed loops differ widely (docs/results.md). Candidates must be comparable: trained from the same
demonstrations (same episode files by SHA-256), evaluated out of sample, with the same
replay buffer, query rate and latent, on the checkpoint the run holds now. Recipes that differ in
anything but split and seed are allowed (the paper chose the chunk size this way) but listed
in the notes.

Output: `--out` (default select.json), format rcmact-select: the rule, every candidate's
scores in rank order, the selected run and the evaluations read (path, SHA-256).
`--link PATH` also points a symlink at the selected run, for scripts.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

from rcmact_cli.core import formats as F
from rcmact_cli import __version__
from rcmact_cli.core.config import doc, to_jsonable
from rcmact_cli.core.errors import ConfigError, InputError
from rcmact_cli.core import runs as RN

STAGE = "select"
METRICS = ("grasp_deviation_mm", "mse", "grasping_latency_frames", "first_frame_endpoint_mm")
GRASP_METRICS = ("grasp_deviation_mm", "grasping_latency_frames")  # defined only where the policy closes
STATISTICS = ("mean", "median")
# Training options that may differ between candidates without a note.
_FREE_TRAIN_KEYS = {"out", "split", "seed", "split_seed", "resume", "threads", "cache_dir", "device"}


@dataclass(frozen=True)
class SelectConfig:
    runs: tuple[Path, ...] = doc(help="Evaluated training runs (rcmact evaluate RUN --episodes DIR).")
    metric: str = doc("grasp_deviation_mm", help="Offline metric to minimise: " + ", ".join(METRICS) + ".")
    statistic: str = doc("mean", help="Statistic over the held-out episodes: mean or median.")
    out: Path = doc(Path("select.json"), help="Where the ranking is written.")
    link: Optional[Path] = doc(None, help="Also make this path a symlink to the selected run.")

    def __post_init__(self):
        if len(self.runs) < 1:
            raise ConfigError("runs", list(self.runs), "give at least one run directory")
        if len(set(map(Path.resolve, map(Path, self.runs)))) != len(self.runs):
            raise ConfigError("runs", [str(r) for r in self.runs], "a run is given twice")
        if self.metric not in METRICS:
            raise ConfigError("metric", self.metric, f"use one of {', '.join(METRICS)}")
        if self.statistic not in STATISTICS:
            raise ConfigError("statistic", self.statistic, f"use one of {', '.join(STATISTICS)}")


@dataclass
class SelectResult:
    selected: Path
    candidates: list[dict[str, Any]]
    notes: list[str] = field(default_factory=list)
    written: list[Path] = field(default_factory=list)


def _candidate(run: Path, cfg: SelectConfig) -> dict[str, Any]:
    conf = RN.read_run_config(run)
    RN.verify_run(run)
    path = RN.offline_path(run)
    ev = RN.read_eval(path, RN.OFFLINE_FORMAT)
    if ev is None:
        raise InputError(f"run has no offline evaluation: run `rcmact evaluate {run} --episodes DIR` first",
                         path)
    if ev.get("in_sample"):
        raise InputError("evaluated in-sample (--all-episodes): selecting on training episodes "
                         "would reward memorising them", path)
    ck = ev.get("checkpoint", {})
    ck_path = Path(ck.get("path", ""))
    if not ck_path.is_absolute() and not ck_path.is_file():
        ck_path = run / RN.CHECKPOINT_DIR / ck_path.name
    if not ck_path.is_file() or F.sha256_file(ck_path) != ck.get("sha256"):
        raise InputError("the evaluated checkpoint is gone or has changed since (re-run "
                         f"`rcmact evaluate {run} --episodes DIR`)", path)
    agg = ev.get("aggregate", {})
    if cfg.metric not in agg:
        raise InputError(f"no {cfg.metric} in the evaluation (written by an older rcmact? re-run "
                         f"`rcmact evaluate {run} --episodes DIR`)", path)
    value = agg[cfg.metric].get(cfg.statistic)  # None: the policy closed on no held-out episode
    misses = int(ev.get("n_no_grasp") or 0) if cfg.metric in GRASP_METRICS else 0
    split, train = conf.get("split", {}), conf.get("train", {})
    return {"run": str(run), "method": conf.get("method"), "fold": split.get("fold"),
            "seed": train.get("seed"), "split_seed": split.get("seed"),
            "test_episodes": list(split.get("test") or []),
            "value": None if value is None else float(value), "missed_grasps": misses,
            "standard_error": _standard_error(agg[cfg.metric]) if cfg.statistic == "mean" else None,
            "mse": agg.get("mse", {}).get("mean"),
            "grasp_deviation_mm": agg.get("grasp_deviation_mm", {}).get("mean"),
            "grasping_latency_frames": agg.get("grasping_latency_frames", {}).get("mean"),
            "n_episodes": agg.get(cfg.metric, {}).get("n"), "n_no_grasp": ev.get("n_no_grasp"),
            "checkpoint": ck_path.stem, "evaluation": F.input_record(path),
            "_episodes": sorted(e["sha256"] for e in conf.get("episodes", [])),
            "_replay": (ev.get("buffer"), ev.get("query_hz"), ev.get("latent", "zero")),
            "_recipe": ({k: v for k, v in train.items() if k not in _FREE_TRAIN_KEYS},
                        conf.get("policy"))}


def _standard_error(st: dict) -> Optional[float]:
    """Standard error of a mean from evaluate's statistics (std there is the population std)."""
    n, sd = st.get("n") or 0, st.get("std")
    return None if n < 2 or sd is None else float(sd) / (n - 1) ** 0.5


def _differences(a: dict, b: dict) -> list[str]:
    return sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))


def run(cfg: SelectConfig) -> SelectResult:
    """Rank the runs, write the ranking (and the link); raise on anything not comparable."""
    runs = [Path(r) for r in cfg.runs]
    cands = [_candidate(r, cfg) for r in runs]
    first = cands[0]
    notes: list[str] = []
    for c in cands[1:]:
        if c["_episodes"] != first["_episodes"]:
            raise InputError(f"trained from other demonstrations than {first['run']}: candidates "
                             "must share one episode set", c["run"])
        if c["_replay"] != first["_replay"]:
            raise InputError(f"evaluated with another buffer, query rate or latent than {first['run']} "
                             f"({c['_replay']} vs {first['_replay']}): the scores are not comparable",
                             c["run"])
        diff = (_differences(c["_recipe"][0], first["_recipe"][0])
                + [f"policy.{k}" for k in _differences(c["_recipe"][1] or {}, first["_recipe"][1] or {})])
        if diff:
            notes.append(f"{c['run']} differs from {first['run']} in {', '.join(diff)}: "
                         "the choice is between recipes, not only splits or seeds")
    folds = [c["fold"] for c in cands]
    if len(cands) > 1 and len({tuple(c["test_episodes"]) for c in cands}) == 1:
        notes.append("every candidate was scored on the same held-out episodes")
    elif None in folds:
        notes.append("some candidates have no test fold (trained without --split): they were "
                     "scored on their validation episodes")
    inf = float("inf")
    ranked = sorted(cands, key=lambda c: (c["missed_grasps"], inf if c["value"] is None else c["value"],
                                          inf if c["mse"] is None else c["mse"], c["run"]))
    for c in ranked:
        if c["missed_grasps"]:
            notes.append(f"{c['run']}: the policy never closed on {c['missed_grasps']} of its held-out "
                         f"episodes; ranked below every run that grasped more often")
    best = ranked[0]
    for c in ranked[1:]:
        # A runner-up within one standard error of the difference: the held-out episodes do
        # not tell the two apart, and the choice between them is a coin flip.
        ses = (best["standard_error"], c["standard_error"])
        se = None if None in ses else (ses[0] ** 2 + ses[1] ** 2) ** 0.5
        c["within_noise"] = bool(
            se is not None and c["value"] is not None and best["value"] is not None
            and c["missed_grasps"] == best["missed_grasps"] and c["value"] - best["value"] <= se)
        if c["within_noise"]:
            notes.append(f"{c['run']} scores within one standard error of {best['run']} "
                         f"({c['value']:.4g} vs {best['value']:.4g}, s.e. of the difference "
                         f"{se:.2g}): its held-out episodes cannot separate the two")
    best["within_noise"] = None
    for rank, c in enumerate(ranked, 1):
        c["rank"] = rank
        for k in [k for k in c if k.startswith("_")]:
            del c[k]
    selected = Path(ranked[0]["run"])
    doc_ = {F.A_FORMAT: RN.SELECT_FORMAT, F.A_VERSION: F.FORMAT_VERSION, F.A_STAGE: STAGE,
            F.A_RCMACT_VERSION: __version__, F.A_CONFIG: to_jsonable(cfg),
            "rule": {"metric": cfg.metric, "statistic": cfg.statistic, "minimise": True,
                     "order": (["missed_grasps"] if cfg.metric in GRASP_METRICS else [])
                     + [cfg.metric, "mse", "run"]},
            "selected": str(selected), "candidates": ranked, "notes": notes,
            "inputs": [c["evaluation"] for c in ranked]}
    F.write_json(cfg.out, doc_)
    res = SelectResult(selected, ranked, notes, [cfg.out])
    if cfg.link is not None:
        _link(cfg.link, selected)
        res.written.append(cfg.link)
    return res


def _link(link: Path, target: Path) -> None:
    """Point `link` at `target` (relative), replacing an old link but never a real file."""
    if link.exists() and not link.is_symlink():
        raise InputError("exists and is not a symlink; not replacing it", link, "--link")
    link.parent.mkdir(parents=True, exist_ok=True)
    tmp = link.with_name(f".{link.name}.tmp")
    if tmp.is_symlink():
        tmp.unlink()
    os.symlink(os.path.relpath(target.resolve(), link.parent.resolve()), tmp, target_is_directory=True)
    os.replace(tmp, link)
