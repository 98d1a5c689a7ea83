"""The files of a training run and what is measured on it: names, formats and readers.

A run directory RUN (`rcmact train`) holds `config.json`, `metrics.jsonl`,
`checkpoints/{best,last}.pt` and `eval/`; `eval/offline.json` is the offline evaluation and
`eval/deploy-<rollouts folder>.json` one deployment each (`rcmact evaluate`), so one run
can be scored under several runtimes. A rollout folder (`rcmact simulate rollout`) holds
`trial_XXX.h5`, `rollouts.json` and, after `rcmact failure-classify`, `failures.json`.
Field-by-field layouts: docs/formats.md. Stages name these files only through this module.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Optional

import numpy as np

from rcmact_cli.core import formats as F
from rcmact_cli.core import geometry as G
from rcmact_cli.core.errors import InputError

# --- format names -----------------------------------------------------------------------
RUN_FORMAT = "rcmact-train-run"  # RUN/config.json
CHECKPOINT_FORMAT = "rcmact-policy"  # RUN/checkpoints/*.pt
CHECKPOINT_VERSION = 1
ROLLOUTS_FORMAT = "rcmact-rollouts"  # ROLLOUTS/rollouts.json
OFFLINE_FORMAT = "rcmact-eval-offline"  # RUN/eval/offline.json
DEPLOYMENT_FORMAT = "rcmact-eval-deployment"  # RUN/eval/deploy-<name>.json
FAILURES_FORMAT = "rcmact-failures"  # ROLLOUTS/failures.json
SELECT_FORMAT = "rcmact-select"  # select.json
REPORT_FORMAT = "rcmact-report"  # report.json

# --- file names ---------------------------------------------------------------------------
RUN_CONFIG = "config.json"
METRICS = "metrics.jsonl"
CHECKPOINT_DIR = "checkpoints"
CHECKPOINTS = ("best", "last")  # best: lowest validation loss; last: the end of training
EVAL_DIR = "eval"
OFFLINE_FILE = "offline.json"
DEPLOY_PREFIX = "deploy-"
ROLLOUTS_INDEX = "rollouts.json"
FAILURES_FILE = "failures.json"


def checkpoint_path(run: Path, which: str = "best") -> Path:
    """RUN/checkpoints/<which>.pt."""
    return Path(run) / CHECKPOINT_DIR / f"{which}.pt"


def offline_path(run: Path) -> Path:
    return Path(run) / EVAL_DIR / OFFLINE_FILE


def deployment_path(run: Path, rollouts: Path) -> Path:
    """RUN/eval/deploy-<rollouts folder name>.json: one file per deployment of the run."""
    return Path(run) / EVAL_DIR / f"{DEPLOY_PREFIX}{Path(rollouts).resolve().name}.json"


def deployment_paths(run: Path) -> list[Path]:
    """Every deployment evaluation of a run, sorted by name."""
    d = Path(run) / EVAL_DIR
    return sorted(p for p in d.glob(f"{DEPLOY_PREFIX}*.json") if not p.name.startswith(".")) \
        if d.is_dir() else []


# --- readers ------------------------------------------------------------------------------
def read_record(path: Path, fmt: str, what: str) -> dict[str, Any]:
    """A JSON record of format `fmt`: refused, naming the file and key, if it is anything else."""
    d = F.read_json(path, what)
    if not isinstance(d, dict):
        raise InputError(f"not a {what}: the top level is a JSON {type(d).__name__}", path)
    if d.get(F.A_FORMAT) != fmt:
        raise InputError(f"format is {d.get(F.A_FORMAT)!r}, expected {fmt!r}", path, F.A_FORMAT)
    if d.get(F.A_VERSION) != F.FORMAT_VERSION:
        raise InputError(f"format_version {d.get(F.A_VERSION)!r} is not supported (this rcmact "
                         f"reads {F.FORMAT_VERSION})", path, F.A_VERSION)
    return d


def read_eval(path: Path, fmt: str) -> Optional[dict[str, Any]]:
    """An evaluation JSON checked for its format; None when the file is absent."""
    if not Path(path).is_file():
        return None
    return read_record(path, fmt, "evaluation file")


def read_run_config(run: Path) -> dict[str, Any]:
    """RUN/config.json, checked: the run's method, policy config, episodes and split."""
    run = Path(run)
    if not run.is_dir():
        raise InputError("run directory not found", run)
    path = run / RUN_CONFIG
    if not path.is_file():
        raise InputError("not a training run (no config.json)", run)
    return read_record(path, RUN_FORMAT, "run config")


def read_run(run: Path, checkpoint: str = "best") -> dict[str, Any]:
    """RUN/config.json plus the C0 reference and fiducial count of its calibrated episodes;
    `checkpoint` picks the run's best.pt (lowest validation loss) or last.pt (end of training)."""
    run = Path(run)
    if checkpoint not in CHECKPOINTS:
        raise InputError(f"checkpoint must be one of {', '.join(CHECKPOINTS)}, got {checkpoint!r}",
                         field="--checkpoint")
    cfg = read_run_config(run)
    ckpt = run / cfg.get("checkpoints", {}).get(checkpoint, f"{CHECKPOINT_DIR}/{checkpoint}.pt")
    if not ckpt.is_file():
        raise InputError("run has no checkpoint (train it first)", ckpt)
    info = {"config": cfg, "checkpoint": ckpt, "calibrated": cfg.get("input_format") == F.CALIBRATED_FORMAT,
            "reference": None, "fiducials": None, "phantom_id": None}
    if info["calibrated"]:
        for ep in cfg.get("episodes", []):
            p = Path(ep["path"])
            if not p.is_file():
                continue
            with F.open_h5(p, [F.CALIBRATED_FORMAT]) as f:
                c = f[F.S_CALIB]
                ids, ref = c["reference_ids"][()], c["reference_p"][()]
                info["reference"] = {int(i): ref[k] for k, i in enumerate(ids)}
                info["fiducials"] = int(c.attrs["n_fiducials"])
                if F.PHANTOM in f and "phantom_id" in f[F.PHANTOM].attrs:
                    info["phantom_id"] = F.attr_str(f[F.PHANTOM].attrs["phantom_id"])
            break
        if info["reference"] is None:
            raise InputError("none of the run's calibrated episodes can be read to find its C0 "
                             "reference (moved or deleted?)", run / RUN_CONFIG, "episodes")
    return info


def read_rollouts(rollouts: Path) -> dict[str, Any]:
    """ROLLOUTS/rollouts.json, checked, with at least one trial listed."""
    rollouts = Path(rollouts)
    if not rollouts.is_dir():
        raise InputError("rollout directory not found", rollouts)
    path = rollouts / ROLLOUTS_INDEX
    index = read_record(path, ROLLOUTS_FORMAT, "rollouts index (rollouts.json)")
    rows = index.get("trials")
    if not isinstance(rows, list) or not rows:
        raise InputError("no trials listed", path, "trials")
    return index


def read_failures(path: Path) -> dict[str, Any]:
    """A failures.json (`rcmact failure-classify`)."""
    return read_record(path, FAILURES_FORMAT, "failures file")


def read_selection(path: Path) -> dict[str, Any]:
    """A select.json (`rcmact select`)."""
    return read_record(path, SELECT_FORMAT, "model selection (select.json from rcmact select)")


def episode_calibration(run_info: dict[str, Any], touches: dict[int, np.ndarray], n_fiducials: Optional[int],
                        name: str) -> tuple[Optional[tuple[np.ndarray, np.ndarray]], Optional[dict]]:
    """(R, d) of one episode from its robot-frame fiducial touches {id: (3,) mm}, solved against the
    run's C0 reference as `rcmact calibrate` solves it, and the record of it; (None, None) for a run
    trained without calibration. `n_fiducials` None: as the run's training episodes were calibrated."""
    if not run_info["calibrated"]:
        return None, None
    n_fid = n_fiducials or run_info["fiducials"] or 3
    fit = G.calibrate_points(run_info["reference"], touches, n_fid, Path(name))
    return (fit["R"], fit["d"]), {"R": fit["R"], "d": fit["d"], "fre_rms_mm": fit["fre_rms_mm"],
                                  "fiducials": n_fid}


# --- the runtime a deployment ran under -----------------------------------------------------
RUNTIME_KEYS = ("runtime", "gripper", "weighting", "m", "n_chunks")


def runtime_of(index: dict[str, Any]) -> dict[str, Any]:
    """The deployment runtime a rollouts.json records: its preset label (`runtime`, e.g. 'rcmact'
    or 'paper (m 0.6)') and the settings that define it."""
    rt = (index.get(F.A_CONFIG) or {}).get("runtime") or {}
    return {"runtime": index.get("runtime"), **{k: rt.get(k) for k in RUNTIME_KEYS[1:]}}


def runtime_label(runtime: Optional[dict[str, Any]]) -> Optional[str]:
    """A runtime's preset name, else a compact summary such as 'binary act m0.8 N15'."""
    if not runtime:
        return None
    if runtime.get("runtime"):
        return str(runtime["runtime"])
    parts = [runtime.get("gripper"), runtime.get("weighting")]
    if runtime.get("m") is not None:
        parts.append(f"m{runtime['m']:g}")
    if runtime.get("n_chunks") is not None:
        parts.append(f"N{runtime['n_chunks']}")
    return " ".join(str(p) for p in parts if p is not None) or None
