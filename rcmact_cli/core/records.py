"""Results records: one small JSON file per measured cell of the experiment grid.

A record is what a results table is rendered from (STYLE.md 14): the cell's resolved config
and its hash, the code version and rig profile that produced it, the metrics with their
intervals, the commands that ran, and the evaluation files it summarises with their SHA-256.
`workflow/Snakefile` writes one per cell at results/<rig>/<experiment>/<cell>.json; a grid can be
completed over several sittings and machines because a record never depends on the files
of another. The layout is documented in docs/formats.md ("Results record").

Intervals: success counts carry the Wilson 95 % interval, offline metrics the percentile
bootstrap of the mean over episodes (core/stats.py), drawn from a generator seeded by the
config hash, so a record rewritten from the same evaluations is byte-identical.
"""

from __future__ import annotations

import hashlib
import json
import subprocess
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional, Sequence

import numpy as np

from rcmact_cli import __version__
from rcmact_cli.core import formats as F
from rcmact_cli.core.config import to_jsonable
from rcmact_cli.core.errors import InputError
from rcmact_cli.core.stats import bootstrap_interval, wilson_interval

RECORD_FORMAT = "rcmact-record"
STAGE = "record"
# The files a record summarises, by the format names their stages write.
OFFLINE_FORMAT = "rcmact-eval-offline"  # rcmact evaluate --episodes
DEPLOYMENT_FORMAT = "rcmact-eval-deployment"  # rcmact evaluate --rollouts
FAILURES_FORMAT = "rcmact-failures"  # rcmact failure-classify
CALIBRATION_FORMAT = "rcmact-calibration"  # rcmact calibrate (DIR/calibration.json)
COUNTS = ("grasp", "reach", "success")  # deployment totals that get a Wilson interval
MISREACH = "lateral_misreach"  # failure-classify's mis-reach label
REQUIRED = ("experiment", "cell", "row", "config", "config_hash", "code_version", "rig", "metrics",
            "commands", F.A_INPUTS)


def config_hash(config: dict[str, Any]) -> str:
    """SHA-256 of a config's canonical JSON (sorted keys, no whitespace)."""
    blob = json.dumps(to_jsonable(config), sort_keys=True, separators=(",", ":")).encode()
    return hashlib.sha256(blob).hexdigest()


def code_version() -> str:
    """`git describe --always --dirty` of the checkout rcmact runs from, else the package version."""
    repo = Path(__file__).resolve().parents[2]
    try:
        out = subprocess.run(["git", "-C", str(repo), "describe", "--always", "--dirty", "--tags"],
                             capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.TimeoutExpired):
        return __version__
    return f"{__version__}+git.{out.stdout.strip()}" if out.returncode == 0 and out.stdout.strip() else __version__


@dataclass(frozen=True)
class Record:
    """One measured cell. `metrics` holds `offline`, `deployment` and `failures` where measured."""

    experiment: str
    cell: str
    row: str  # the table row the cell belongs to; cells of one row differ in seed and scene set
    config: dict[str, Any]
    rig: str
    code_version: str
    metrics: dict[str, Any]
    commands: tuple[str, ...] = ()
    inputs: tuple[dict[str, str], ...] = ()
    config_hash: str = field(default="")

    def __post_init__(self):
        if not self.config_hash:
            object.__setattr__(self, "config_hash", config_hash(self.config))

    def to_json(self) -> dict[str, Any]:
        return {F.A_FORMAT: RECORD_FORMAT, F.A_VERSION: F.FORMAT_VERSION, F.A_STAGE: STAGE,
                F.A_RCMACT_VERSION: __version__, "experiment": self.experiment, "cell": self.cell,
                "row": self.row, "config": to_jsonable(self.config), "config_hash": self.config_hash,
                "code_version": self.code_version, "rig": self.rig, "metrics": to_jsonable(self.metrics),
                "commands": list(self.commands), F.A_INPUTS: [dict(i) for i in self.inputs]}


def write_record(path: str | Path, record: Record) -> None:
    """Write a record atomically (sorted keys: a rewrite from the same inputs is byte-identical)."""
    F.write_json(path, record.to_json())


def read_record(path: str | Path) -> Record:
    """Read and check one record; a one-line error names the file and the field."""
    d = F.read_json(path, "results record")
    if not isinstance(d, dict) or d.get(F.A_FORMAT) != RECORD_FORMAT:
        got = d.get(F.A_FORMAT) if isinstance(d, dict) else type(d).__name__
        raise InputError(f"format is {got!r}, expected {RECORD_FORMAT!r}", path, F.A_FORMAT)
    if d.get(F.A_VERSION) != F.FORMAT_VERSION:
        raise InputError(f"format_version {d.get(F.A_VERSION)!r} is not supported (this rcmact "
                         f"reads {F.FORMAT_VERSION})", path, F.A_VERSION)
    for key in REQUIRED:
        if key not in d:
            raise InputError("field missing", path, key)
    if not isinstance(d["config"], dict) or not isinstance(d["metrics"], dict):
        raise InputError("config and metrics must be JSON objects", path, "config")
    if config_hash(d["config"]) != d["config_hash"]:
        raise InputError("does not match the hash of the record's config (edited by hand?)", path,
                         "config_hash")
    return Record(experiment=d["experiment"], cell=d["cell"], row=d["row"], config=d["config"],
                  rig=d["rig"], code_version=d["code_version"], metrics=d["metrics"],
                  commands=tuple(d["commands"]), inputs=tuple(d[F.A_INPUTS]),
                  config_hash=d["config_hash"])


def record_paths(root: str | Path) -> list[Path]:
    """The record files under `root` (results/<rig>/<experiment>/<cell>.json), sorted."""
    root = Path(root)
    if not root.is_dir():
        raise InputError("results directory not found", root)
    return sorted(p for p in root.glob("*/*/*.json") if not p.name.startswith("."))


def read_records(root: str | Path) -> list[Record]:
    """Every record under `root`, sorted by rig, experiment and cell."""
    recs = [read_record(p) for p in record_paths(root)]
    return sorted(recs, key=lambda r: (r.rig, r.experiment, r.cell))


# --- metrics from the stages' evaluation files ---------------------------------------
def _load(path: Path, fmt: str) -> dict[str, Any]:
    d = F.read_json(path, f"{fmt} file")
    if not isinstance(d, dict) or d.get(F.A_FORMAT) != fmt:
        got = d.get(F.A_FORMAT) if isinstance(d, dict) else type(d).__name__
        raise InputError(f"format is {got!r}, expected {fmt!r}", path, F.A_FORMAT)
    return d


def success_count(k: int, n: int) -> dict[str, Any]:
    """k of n with its rate and Wilson 95 % interval."""
    ci = wilson_interval(k, n)
    return {"k": int(k), "n": int(n), "rate": k / n if n else None, "ci95": None if ci is None else list(ci)}


def offline_metrics(offline: dict[str, Any], rng: np.random.Generator) -> dict[str, Any]:
    """Mean, median and bootstrap 95 % interval over episodes of every aggregated metric."""
    rows = offline["episodes"]
    out: dict[str, Any] = {"n_episodes": len(rows), "in_sample": bool(offline.get("in_sample")),
                           "n_no_grasp": offline.get("n_no_grasp")}
    for name in sorted(offline["aggregate"]):
        values = [r.get(name) for r in rows]
        v = [x for x in values if x is not None]
        ci = bootstrap_interval(v, rng)
        out[name] = {"mean": float(np.mean(v)) if v else None, "median": float(np.median(v)) if v else None,
                     "n": len(v), "ci95": None if ci is None else list(ci)}
    return out


def deployment_metrics(deployment: dict[str, Any]) -> dict[str, Any]:
    """Grasp, reach and full-task counts with Wilson intervals; completion time over successes;
    the trials that touched the retina (Wilson interval), each trial's least tool-retina clearance
    (mm; negative is into the surface) and the safety filter's interventions (None where it was off)."""
    t = deployment["totals"]
    out: dict[str, Any] = {k: success_count(t[k], t["n"]) for k in COUNTS}
    out["n"] = int(t["n"])
    out["completion_time_s"] = deployment.get("completion_time_s")
    trials = deployment.get("trials") or []
    out["retina_contact"] = success_count(t["retina_contact_trials"], t["n"])
    out["min_clearance_mm"] = [x.get("min_clearance_mm") for x in trials]
    out["interventions"] = [x.get("interventions") for x in trials]
    return out


def failure_metrics(failures: dict[str, Any]) -> dict[str, Any]:
    """Label counts, and the RCM drift at the closing of every mis-reach trial (mm)."""
    drift = [t["evidence"]["closures"][-1]["drift_at_closure_mm"] for t in failures["trials"]
             if t["label"] == MISREACH and t.get("evidence", {}).get("closures")]
    return {"counts": dict(failures["counts"]), "n_trials": failures["n_trials"],
            "misreach_drift_mm": drift}


def _spread(values: Sequence[float]) -> dict[str, Any]:
    v = np.asarray(values, float)
    if len(v) == 0:
        return {"median": None, "p95": None, "n": 0}
    return {"median": float(np.median(v)), "p95": float(np.percentile(v, 95)), "n": int(len(v))}


def calibration_metrics(calibration: dict[str, Any]) -> dict[str, Any]:
    """The training data's realignment (paper Fig. 3, Table II): episode-start offsets, the fit
    residual (FRE) and the leave-one-out residual of every held-out fiducial, median and p95;
    calibrate's hold-out residual per fiducial count, in mm and as a fraction of the marker
    baseline beside the paper's (`holdout`, as calibration.json has it); and per episode."""
    eps = calibration["episodes"]
    keys = ("episode_id", "offset_mm", "offset_deg", "fre_rms_mm", "loo_mm")
    return {"n_episodes": len(eps), "fiducials": calibration[F.A_CONFIG]["fiducials"],
            "offset_mm": _spread([e["offset_mm"] for e in eps]),
            "offset_deg": _spread([e["offset_deg"] for e in eps]),
            "fre_rms_mm": _spread([e["fre_rms_mm"] for e in eps]),
            "loo_mm": _spread([x for e in eps for x in e["loo_mm"]]),
            "holdout": calibration.get("holdout"),
            "episodes": [{k: e.get(k) for k in keys} for e in eps]}


def build_record(experiment: str, cell: str, row: str, config: dict[str, Any], rig: str,
                 commands: Sequence[str], offline: Optional[Path] = None,
                 deployment: Optional[Path] = None, failures: Optional[Path] = None,
                 calibration: Optional[Path] = None) -> Record:
    """The record of one cell from its evaluation files (any of them may be absent, not all)."""
    if offline is None and deployment is None and failures is None and calibration is None:
        raise InputError("a record needs at least one evaluation file", field="offline")
    h = config_hash(config)
    rng = np.random.default_rng(int(h[:16], 16))
    metrics: dict[str, Any] = {}
    inputs = []
    for key, path, fmt, fn in (("offline", offline, OFFLINE_FORMAT, lambda d: offline_metrics(d, rng)),
                               ("deployment", deployment, DEPLOYMENT_FORMAT, deployment_metrics),
                               ("failures", failures, FAILURES_FORMAT, failure_metrics),
                               ("calibration", calibration, CALIBRATION_FORMAT, calibration_metrics)):
        if path is None:
            continue
        path = Path(path)
        try:
            metrics[key] = fn(_load(path, fmt))
        except (KeyError, TypeError, IndexError) as e:
            raise InputError(f"lacks what a record reads ({type(e).__name__}: {e})", path, key) from None
        inputs.append(F.input_record(path))
    return Record(experiment=experiment, cell=cell, row=row, config=config, rig=rig,
                  code_version=code_version(), metrics=metrics, commands=tuple(commands),
                  inputs=tuple(inputs), config_hash=h)

