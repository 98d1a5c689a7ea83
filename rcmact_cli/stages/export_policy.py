"""Export policy: the deployable part of a finished run, as a small run folder of its own.

OUT holds what `simulate rollout`, `evaluate --rollouts` and `serve` read from a run:
  OUT/config.json               the run's resolved config, `checkpoints` naming the one exported
  OUT/checkpoints/<which>.pt    the checkpoint's weights, config and normalisation statistics;
                                the optimiser and scheduler state of a `last` checkpoint dropped
  OUT/metrics.jsonl             the run's training curve (when the run has one)
  OUT/manifest.json             stage `export-policy`; inputs: the run's manifest and the exported
                                checkpoint with their SHA-256; `source` and `command` (how to
                                write the folder again from the run)
Because OUT is a run folder, every command that takes RUN takes it, and loads its checkpoint
with `torch.load(weights_only=True)` (policy/checkpoint.py). The run's episodes are not
copied: OUT deploys, it does not train or evaluate offline.
"""

from __future__ import annotations

import shlex
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

from rcmact_cli.core import folders as FD
from rcmact_cli.core import formats as F
from rcmact_cli.core import runs as RN
from rcmact_cli.core.config import ProgressFn, doc, progress_or_default, to_jsonable
from rcmact_cli.core.errors import ConfigError, InputError
from rcmact_cli.policy.checkpoint import load_checkpoint, save_checkpoint

STAGE = RN.EXPORT_POLICY_STAGE
# Training state: what `train --resume` needs and deployment never reads.
TRAINING_STATE = ("optimizer", "scheduler")


@dataclass(frozen=True)
class ExportPolicyConfig:
    run: Path = doc(help="Finished training run (or exported policy) to export.")
    out: Path = doc(Path("policy"), help="Folder to write: a run folder holding only what deployment reads.")
    checkpoint: str = doc("best", help="Which checkpoint to export: best (lowest validation loss) or "
                                       "last (the end of training).")
    force: bool = doc(False, help="Replace an existing --out that is not a complete policy export.")

    def __post_init__(self):
        if self.checkpoint not in RN.CHECKPOINTS:
            raise ConfigError("checkpoint", self.checkpoint, f"use one of {', '.join(RN.CHECKPOINTS)}")


@dataclass
class ExportPolicyResult:
    out: Path
    run: Path
    method: str
    checkpoint: str
    sha256: str  # of the exported checkpoint file
    bytes: int  # of the exported folder
    command: str


def regenerate_command(cfg: ExportPolicyConfig) -> str:
    """The command line that writes the same folder again from the same run."""
    args = ["rcmact", "export", "policy", str(cfg.run), "--out", str(cfg.out)]
    if cfg.checkpoint != "best":
        args += ["--checkpoint", cfg.checkpoint]
    return shlex.join(args)


def run(cfg: ExportPolicyConfig, progress: Optional[ProgressFn] = None) -> ExportPolicyResult:
    """Write cfg.out from cfg.run; the run is read (verified against its manifest), never changed."""
    progress = progress_or_default(progress)
    info = RN.read_run(cfg.run, cfg.checkpoint)
    if Path(cfg.out).resolve() == Path(cfg.run).resolve():
        raise InputError("is the run being exported; choose another --out", cfg.out)
    progress("export policy", 0, 1)
    data = load_checkpoint(info["checkpoint"])
    payload = {k: v for k, v in data.items() if k not in TRAINING_STATE}
    run_config = dict(info["config"])
    rel = RN.checkpoint_path(Path(), cfg.checkpoint)
    run_config["checkpoints"] = {cfg.checkpoint: rel.as_posix()}
    source = {"run": str(Path(cfg.run).resolve()), "run_manifest": FD.manifest_record(cfg.run),
              "checkpoint": F.input_record(info["checkpoint"], info["checkpoint_sha256"]),
              "which": cfg.checkpoint}
    command = regenerate_command(cfg)
    with FD.FolderOutput(cfg.out, STAGE, cfg.force, RN.RUN_EXTRAS) as out:
        F.write_json(out.path / RN.RUN_CONFIG, run_config)
        save_checkpoint(out.path / rel, payload)
        if (Path(cfg.run) / RN.METRICS).is_file():
            shutil.copyfile(Path(cfg.run) / RN.METRICS, out.path / RN.METRICS)
        config = {k: v for k, v in to_jsonable(cfg).items() if k not in ("out", "force")}
        manifest = out.publish(config, [source["run_manifest"], source["checkpoint"]],
                               source=source, command=command)
    progress("export policy", 1, 1)
    files = {r["path"]: r for r in manifest["files"]}
    return ExportPolicyResult(out=cfg.out, run=cfg.run, method=run_config.get("method", "?"),
                              checkpoint=cfg.checkpoint, sha256=files[rel.as_posix()]["sha256"],
                              bytes=sum(r["bytes"] for r in files.values()), command=command)

