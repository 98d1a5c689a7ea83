"""Evaluated run directories for report tests: real calibrated episodes, fixture eval JSONs.

The calibrated episodes come from the real data stages (synthetic raw -> ingest -> sync ->
calibrate); config.json and eval/*.json follow the formats train and evaluate write.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Optional

from rcmact_cli.core import folders as FD
from rcmact_cli.core import formats as F
from rcmact_cli.core import runs as RN
from rcmact_cli.stages import calibrate, ingest, sync
from conftest import make_raw_dir


def calibrated_dir(root: Path, n_episodes: int = 4, fiducials: int = 3) -> Path:
    """Synthetic raw episodes through ingest, sync and calibrate; returns the calibrated dir."""
    raw = make_raw_dir(root, n=n_episodes)
    ingest.run(ingest.IngestConfig(inputs=(raw,), out=root / "ingested"))
    sync.run(sync.SyncConfig(episodes=root / "ingested", out=root / "synced", rate=30.0))
    out = root / f"calibrated{fiducials}"
    calibrate.run(calibrate.CalibrateConfig(episodes=root / "synced", out=out, fiducials=fiducials))
    return out


def stat(v: Optional[float], n: int = 4) -> dict[str, Any]:
    return {"mean": v, "median": v, "std": 0.0 if v is not None else None, "min": v, "max": v, "n": n}


def make_run(root: Path, name: str, method: str = "RCM-ACT", chunk: int = 90,
             episodes_dir: Optional[Path] = None, offline: Optional[dict] = None,
             deployment: Optional[dict] = None, fiducials: Optional[int] = 3,
             buffer: tuple = ("exp", 0.8, 3), deploy_buffer: Optional[tuple] = None) -> Path:
    """A run directory with config.json and the eval JSONs given (None: that file is absent).

    offline: {"mse", "dev", "dev_xy", "dev_z", "latency"}; deployment: {"grasp", "reach",
    "success", "n", "median", "q1", "q3"}. deploy_buffer: the deployment's buffer when it
    differs from the offline evaluation's.
    """
    run = root / name
    eps = []
    if episodes_dir is not None:
        for p in F.list_h5(episodes_dir):
            with F.open_h5(p) as f:
                eps.append({"episode_id": F.episode_id(f), "path": str(p.resolve()), "sha256": "0" * 64})
    F.write_json(run / "config.json", {
        "format": "rcmact-train-run", "format_version": 1, "stage": "train", "method": method,
        "input_format": F.CALIBRATED_FORMAT if method.startswith("RCM") else F.SYNCED_FORMAT,
        "policy": {"chunk": chunk}, "episodes": eps,
        "split": {"fold": 0, "test": [e["episode_id"] for e in eps[:1]]}})
    buf = {"weighting": buffer[0], "m": buffer[1], "n_chunks": buffer[2]}
    if offline is not None:
        F.write_json(run / "eval" / "offline.json", {
            "format": "rcmact-eval-offline", "format_version": 1, "stage": "evaluate", "run": str(run),
            "checkpoint": {"path": "checkpoints/best.pt", "sha256": "0" * 64}, "buffer": buf,
            "fiducials": fiducials, "episodes": [],
            "aggregate": {"mse": stat(offline["mse"]), "grasp_deviation_mm": stat(offline["dev"]),
                          "grasp_deviation_xy_mm": stat(offline["dev_xy"]),
                          "grasp_deviation_z_mm": stat(offline["dev_z"]),
                          "grasping_latency_frames": stat(offline["latency"])}})
    if deployment is not None:
        add_deployment(run, root / f"{name}_rollouts", deployment,
                       buf if deploy_buffer is None else dict(zip(("weighting", "m", "n_chunks"), deploy_buffer)),
                       fiducials)
    FD.write_manifest(run, RN.TRAIN_STAGE, {}, [], RN.RUN_EXTRAS)  # a finished run
    return run


def add_deployment(run: Path, rollouts: Path, d: dict, buffer: dict, fiducials: Optional[int] = 3,
                   runtime: Optional[dict] = None) -> Path:
    """RUN/eval/deploy-<rollouts name>.json as evaluate writes it; `runtime` is the rollouts'
    runtime record (default: a continuous-gripper runtime with `buffer`, unnamed)."""
    runtime = runtime or {"runtime": None, "gripper": "continuous", **buffer}
    path = run / "eval" / f"deploy-{rollouts.name}.json"
    F.write_json(path, {
        "format": "rcmact-eval-deployment", "format_version": 1, "stage": "evaluate", "run": str(run),
        "rollouts": str(rollouts), "fiducials": fiducials, "runtime": runtime, "buffer": buffer,
        "drift": False, "n_trials": d["n"], "trials": [],
        "totals": {"grasp": d["grasp"], "reach": d["reach"], "success": d["success"], "n": d["n"]},
        "completion_time_s": {"median": d.get("median"), "q1": d.get("q1"), "q3": d.get("q3"),
                              "n": d["success"]}})
    return path
