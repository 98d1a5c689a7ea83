"""The files of a training run and what is measured on it: names, formats and readers.

A run directory RUN (`rcmact train`) holds `config.json`, `metrics.jsonl`,
`checkpoints/{best,last}.pt` and `eval/`; `eval/offline.json` is the offline evaluation and
`eval/deploy-<rollouts folder>.json` one deployment each (`rcmact evaluate`), so one run
can be scored under several runtimes. An exported policy (`rcmact export policy`) is a run
folder too, cut to what deployment reads: config.json and one checkpoint, without optimiser
state, under a manifest that names the run it came from. A rollout folder (`rcmact simulate rollout`) holds
`trial_XXX.h5`, `rollouts.json` and, after `rcmact failure-classify`, `failures.json`.
Field-by-field layouts: docs/formats.md. Stages name these files only through this module.
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any, Optional

import numpy as np

from rcmact_cli.core import folders as FD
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
CACHE_DIR = "cache"
REPORT_DIR = "report"
# Written into a finished run by later commands, each file self-describing: outside the run's manifest.
RUN_EXTRAS = (EVAL_DIR, CACHE_DIR, REPORT_DIR)
TRAIN_STAGE = "train"
EXPORT_POLICY_STAGE = "export-policy"  # a run folder written by `rcmact export policy`
RUN_STAGES = (TRAIN_STAGE, EXPORT_POLICY_STAGE)
ROLLOUT_STAGE = "rollout"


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
def read_eval(path: Path, fmt: str) -> Optional[dict[str, Any]]:
    """An evaluation JSON checked for its format; None when the file is absent."""
    if not Path(path).is_file():
        return None
    return F.read_record(path, fmt, "evaluation file")


def read_run_config(run: Path) -> dict[str, Any]:
    """RUN/config.json, checked: the run's method, policy config, episodes and split."""
    run = Path(run)
    if not run.is_dir():
        raise InputError("run directory not found", run)
    path = run / RUN_CONFIG
    if not path.is_file():
        raise InputError("not a training run (no config.json)", run)
    cfg = F.read_record(path, RUN_FORMAT, "run config")
    F.require(cfg, path, {"method": str, "policy": dict, "episodes": list, "split": dict})
    return cfg


# --- the run folder as a whole ------------------------------------------------------------
def open_run(run: Path) -> None:
    """Mark a run as being written: drop its manifest (a run without one is refused downstream)
    and the temp files of interrupted checkpoint writes."""
    run = Path(run)
    (run / F.MANIFEST).unlink(missing_ok=True)
    for d in (run, run / CHECKPOINT_DIR, run / CACHE_DIR):
        FD.remove_temp_files(d)


def seal_run(run: Path, config: Any, inputs: list[dict[str, str]]) -> dict[str, Any]:
    """Write RUN/manifest.json over config.json, metrics.jsonl and the checkpoints: the run is done."""
    return FD.write_manifest(run, TRAIN_STAGE, config, inputs, RUN_EXTRAS)


def verify_run(run: Path) -> dict[str, Any]:
    """The manifest of a finished run (or an exported policy) whose files are as written."""
    run = Path(run)
    if run.is_dir() and (run / RUN_CONFIG).is_file() and not (run / F.MANIFEST).is_file():
        raise InputError("training has not finished (no manifest.json): finish it with `rcmact train "
                         "--resume` before using the run", run)
    return FD.verify_folder(run, RUN_STAGES, RUN_EXTRAS)


def copy_run(run: Path, dest: Path) -> Path:
    """A copy of a finished run's manifest-listed files and manifest at `dest` (replacing it):
    the run itself stays untouched by what later stages write into a run (eval/, report/)."""
    manifest = verify_run(run)
    dest = Path(dest)
    if dest.exists() or dest.is_symlink():
        shutil.rmtree(dest) if dest.is_dir() and not dest.is_symlink() else dest.unlink()
    for rel in [*manifest["sha256"], F.MANIFEST]:
        (dest / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(Path(run) / rel, dest / rel)
    return dest


def is_exported(manifest: dict[str, Any]) -> bool:
    """Whether a run's verified manifest is an exported policy's (its episodes are not beside it)."""
    return manifest.get(F.A_STAGE) == EXPORT_POLICY_STAGE


_RUN_KEYS = {"method": str, "input_format": str, "policy": dict, "episodes": list, "split": dict,
             "train": dict, "checkpoints": dict, "rate_hz": (int, float), "cameras": list}


def read_run(run: Path, checkpoint: str = "best") -> dict[str, Any]:
    """A finished run: RUN/config.json (checked), the checkpoint `checkpoint` (best: lowest
    validation loss; last: end of training) with its SHA-256, and for calibrated inputs the C0
    and fiducial count the training episodes were calibrated with."""
    run = Path(run)
    if checkpoint not in CHECKPOINTS:
        raise InputError(f"checkpoint must be one of {', '.join(CHECKPOINTS)}, got {checkpoint!r}",
                         field="--checkpoint")
    if not run.is_dir():
        raise InputError("run directory not found", run)
    if not (run / RUN_CONFIG).is_file():
        raise InputError("not a training run (no config.json)", run)
    manifest = verify_run(run)
    cfg = read_run_config(run)
    path = run / RUN_CONFIG
    F.require(cfg, path, _RUN_KEYS)
    for k, e in enumerate(cfg["episodes"]):
        if not isinstance(e, dict):
            raise InputError("must be a JSON object", path, f"episodes[{k}]")
        F.require(e, path, {"episode_id": str, "path": str, "sha256": str}, f"episodes[{k}].")
    rel = cfg["checkpoints"].get(checkpoint)
    if not isinstance(rel, str) or rel not in manifest["sha256"]:
        raise InputError(f"names no {checkpoint} checkpoint that the run's manifest lists", path,
                         f"checkpoints.{checkpoint}")
    info = {"config": cfg, "checkpoint": run / rel, "checkpoint_sha256": manifest["sha256"][rel],
            "manifest": manifest, "calibrated": cfg["input_format"] == F.CALIBRATED_FORMAT,
            "reference": None, "fiducials": None, "c0": None, "phantom_id": cfg.get("phantom_id")}
    if info["calibrated"]:
        cal = cfg.get("calibration")
        if not isinstance(cal, dict) or not isinstance(cal.get("c0"), dict):
            raise InputError("missing: the C0 the training episodes were calibrated against", path,
                             "calibration.c0")
        info["c0"] = cal["c0"]
        info["reference"] = c0_fiducials(cal["c0"], path)
        info["fiducials"] = cal.get("fiducials")
    return info


def c0_fiducials(c0: dict[str, Any], path: Path) -> dict[int, np.ndarray]:
    """{id: (3,) mm} of a C0 record (formats.c0_record)."""
    try:
        ref = {int(i): np.asarray(p, dtype=np.float64) for i, p in c0["fiducials"]}
    except (KeyError, TypeError, ValueError):
        raise InputError("must be a list of [id, [x, y, z]]", path, "calibration.c0.fiducials") from None
    if not ref or any(p.shape != (3,) for p in ref.values()):
        raise InputError("must be a non-empty list of [id, [x, y, z]]", path, "calibration.c0.fiducials")
    return ref


def read_rollouts(rollouts: Path) -> dict[str, Any]:
    """ROLLOUTS/rollouts.json, checked, with at least one trial listed."""
    rollouts = Path(rollouts)
    if not rollouts.is_dir():
        raise InputError("rollout directory not found", rollouts)
    path = rollouts / ROLLOUTS_INDEX
    index = F.read_record(path, ROLLOUTS_FORMAT, "rollouts index (rollouts.json)")
    rows = index.get("trials")
    if not isinstance(rows, list) or not rows:
        raise InputError("no trials listed", path, "trials")
    return index


def verify_rollouts(rollouts: Path) -> dict[str, Any]:
    """The manifest of a complete rollout folder (failures.json, written into it later, aside)."""
    return FD.verify_folder(rollouts, (ROLLOUT_STAGE,), ignore=(FAILURES_FILE,))


def read_failures(path: Path) -> dict[str, Any]:
    """A failures.json (`rcmact failure-classify`)."""
    return F.read_record(path, FAILURES_FORMAT, "failures file")


def read_selection(path: Path) -> dict[str, Any]:
    """A select.json (`rcmact select`)."""
    return F.read_record(path, SELECT_FORMAT, "model selection (select.json from rcmact select)")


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
RUNTIME_KEYS = ("runtime", "gripper", "weighting", "m", "n_chunks", "latent")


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
