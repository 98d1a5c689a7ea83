"""The `rcmact` command line: one thin command per stage.

A command turns options into the stage's frozen config, calls `run(config)` with a
progress callback, and renders the result (a rich table, or JSON with --json).
Exit status: 0 done, 2 bad input or usage, 1 internal error.
"""

from __future__ import annotations

import functools
import logging
import os
import sys
from pathlib import Path
from typing import Any, Callable, List, Optional

import typer

from rcmact_cli import __version__
from rcmact_cli import demo as demo_stage
from rcmact_cli.console import console, error, print_json, progress_bar, table, warn
from rcmact_cli.core.config import field_help as fh, load_overrides, replace_given
from rcmact_cli.core.errors import ConfigError, RcmactError
from rcmact_cli.policy.configuration import PolicyConfig as PC
from rcmact_cli.stages import calibrate as calibrate_stage
from rcmact_cli.stages import evaluate as evaluate_stage
from rcmact_cli.stages import export as export_stage
from rcmact_cli.stages import export_policy as export_policy_stage
from rcmact_cli.stages import failure_classify as failure_stage
from rcmact_cli.stages import ingest as ingest_stage
from rcmact_cli.stages import report as report_stage
from rcmact_cli.stages import rollout as rollout_stage
from rcmact_cli.stages import select as select_stage
from rcmact_cli.stages import serve as serve_stage
from rcmact_cli.stages import simulate as simulate_stage
from rcmact_cli.stages import sync as sync_stage
from rcmact_cli.stages import train as train_stage
from rcmact_cli.stages.train import TrainConfig as TC

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="RCM-ACT: imitation learning with dynamic RCM calibration, "
                       "from raw recordings to a deployed, evaluated policy.")
simulate_app = typer.Typer(no_args_is_help=True, help="Simulate the eye-phantom rig: "
                           "expert demonstrations or closed-loop policy rollouts.")
app.add_typer(simulate_app, name="simulate")

JSON_OPT = typer.Option(False, "--json", help="Print the result as JSON (for scripts).")
FORCE_OPT = typer.Option(False, "--force", help="Replace an existing --out that is not a complete "
                         "output of this command.")
CONFIG_HELP = ("A TOML file of overrides applied over the preset (keys: the stage's config fields, "
               "docs/formats.md); options given on the command line apply over it.")


def command(fn: Callable) -> Callable:
    """Map RcmactError to one red line and exit 2; anything else to exit 1, no traceback."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except RcmactError as e:
            error(str(e))
            raise typer.Exit(e.exit_code)
        except KeyboardInterrupt:
            error("interrupted; no partial output was kept")
            raise typer.Exit(130)
        except typer.Exit:
            raise
        except Exception as e:  # noqa: BLE001 - last line of defence
            logging.getLogger("rcmact").debug("internal error", exc_info=True)
            error(f"internal error: {type(e).__name__}: {e} (set RCMACT_DEBUG=1 for a traceback)")
            if os.environ.get("RCMACT_DEBUG"):
                raise
            raise typer.Exit(1)

    return wrapper


def version_callback(value: bool) -> None:
    if value:
        console.print(f"rcmact {__version__}")
        raise typer.Exit()


@app.callback()
def main_callback(
    version: bool = typer.Option(False, "--version", callback=version_callback, is_eager=True,
                                 help="Show the version and exit."),
    verbose: bool = typer.Option(False, "--verbose", "-v", help="Log diagnostics to stderr."),
) -> None:
    logging.basicConfig(level=logging.DEBUG if verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")


def run_stage(stage_run: Callable, cfg: Any, json_out: bool, render: Callable[[Any], None]) -> Any:
    """Run a stage under a progress bar; print its result as JSON or render it."""
    with progress_bar(not json_out) as bar:
        res = stage_run(cfg, bar)
    if json_out:
        print_json(res)
    else:
        render(res)
    return res


def parse_size(text: Optional[str]) -> Optional[tuple[int, int]]:
    """'WxH' -> (W, H)."""
    if text is None:
        return None
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ConfigError("image_size", text, "expected WxH such as 128x96") from None
    if w <= 0 or h <= 0:
        raise ConfigError("image_size", text, "width and height must be positive")
    return w, h


def parse_number(name: str, text: Optional[str]) -> Optional[float]:
    if text is None:
        return None
    try:
        return float(text)
    except ValueError:
        raise ConfigError(name, text, "expected a number") from None


# ==== ingest / sync / calibrate ======================================================
# (data stages)

IC, SC, CC = ingest_stage.IngestConfig, sync_stage.SyncConfig, calibrate_stage.CalibrateConfig


@app.command()
@command
def ingest(
    inputs: List[Path] = typer.Argument(..., help=fh(IC, "inputs"), show_default=False),
    out: Path = typer.Option(Path("ingested"), "--out", "-o", help=fh(IC, "out")),
    strict: bool = typer.Option(False, "--strict", help=fh(IC, "strict")),
    topic_map: Optional[Path] = typer.Option(None, "--topic-map", help=fh(IC, "topic_map")),
    force: bool = FORCE_OPT,
    json_out: bool = JSON_OPT,
) -> None:
    """Validate raw recordings (HDF5 or ROS bags) and write canonical episode files."""
    cfg = IC(inputs=tuple(inputs), out=out, strict=strict, topic_map=topic_map, force=force)
    with progress_bar(not json_out) as bar:
        res = ingest_stage.run(cfg, bar)
    if json_out:
        return print_json(res)
    console.print(table(f"ingested {len(res.episodes)} episode(s) into {res.out}",
                        ["episode", "duration s", "proprio Hz", "left Hz", "right Hz",
                         "frame gaps", "jitter ms", "fiducials"],
                        [[e["episode_id"], e["duration_s"], e["streams"]["proprio"]["rate_hz"],
                          e["streams"]["left"]["rate_hz"], e["streams"]["right"]["rate_hz"],
                          e["streams"]["left"]["gaps"] + e["streams"]["right"]["gaps"],
                          e["streams"]["proprio"]["jitter_ms"], e["n_fiducials"]]
                         for e in res.episodes]))
    for r in res.rejected:
        warn(f"skipped {r['error']}")


@app.command()
@command
def sync(
    episodes: Path = typer.Argument(Path("ingested"), help=fh(SC, "episodes")),
    out: Path = typer.Option(Path("synced"), "--out", "-o", help=fh(SC, "out")),
    rate: float = typer.Option(30.0, "--rate", help=fh(SC, "rate")),
    image_size: Optional[str] = typer.Option(None, "--image-size", metavar="WxH",
                                             help=fh(SC, "image_size")),
    no_resample: bool = typer.Option(False, "--no-resample", help="Pair streams by index as "
                                     "if aligned (the paper's w/o-resample ablation)."),
    slop_ms: Optional[float] = typer.Option(None, "--slop-ms", help=fh(SC, "slop_ms")),
    force: bool = FORCE_OPT,
    index_rate: float = typer.Option(60.0, "--index-rate", help=fh(SC, "index_rate")),
    json_out: bool = JSON_OPT,
) -> None:
    """Put all streams of every episode on one clock."""
    cfg = SC(episodes=episodes, out=out, rate=rate, image_size=parse_size(image_size),
             resample=not no_resample, slop_ms=slop_ms, index_rate=index_rate, force=force)
    with progress_bar(not json_out) as bar:
        res = sync_stage.run(cfg, bar)
    if json_out:
        return print_json(res)
    rows = []
    for e in res.episodes:
        te = e["time_error_ms"]
        so = e["stream_offsets"]
        rows.append([e["episode_id"], e["rows"], sum(e["rejected_rows"].values()),
                     sum(e["source_frame_gaps"].values()), te["left"]["p50"], te["left"]["p95"],
                     te["right"]["p95"], te["left-right"]["p95"], so["left_minus_right_ms"],
                     max(st["longest_drop_run"] for st in so["streams"].values())])
    console.print(table(f"synced {len(res.episodes)} episode(s) into {res.out} "
                        f"({'resampled at %g Hz' % cfg.rate if cfg.resample else 'paired by index, rows at %g Hz' % cfg.index_rate})",
                        ["episode", "rows", "rejected", "source gaps", "left p50 ms",
                         "left p95 ms", "right p95 ms", "L-R p95 ms", "L-R offset ms",
                         "longest drop run"], rows))


@app.command()
@command
def calibrate(
    episodes: Path = typer.Argument(Path("synced"), help=fh(CC, "episodes")),
    out: Path = typer.Option(Path("calibrated"), "--out", "-o", help=fh(CC, "out")),
    reference: Optional[Path] = typer.Option(None, "--reference", help=fh(CC, "reference")),
    reference_episode: Optional[str] = typer.Option(None, "--reference-episode",
                                                    help=fh(CC, "reference_episode")),
    fiducials: int = typer.Option(3, "--fiducials", help=fh(CC, "fiducials")),
    force: bool = FORCE_OPT,
    json_out: bool = JSON_OPT,
) -> None:
    """Realign every episode into the common frame C0 from its fiducials."""
    cfg = CC(episodes=episodes, out=out, reference=reference,
             reference_episode=reference_episode, fiducials=fiducials, force=force)
    run_stage(calibrate_stage.run, cfg, json_out, print_calibration)


def print_calibration(res) -> None:
    rows = [[e["episode_id"], e["offset_mm"], e["offset_deg"], e["fre_rms_mm"] * 1000,
             max(e["loo_mm"]) if e["loo_mm"] else None,
             max(e["distance_mismatch_mm"]) * 1000 if e["distance_mismatch_mm"] else None,
             (e["truth_error"] or {}).get("translation_error_mm")]
            for e in res.episodes]
    console.print(table(f"calibrated {len(res.episodes)} episode(s) into {res.out}; C0 = {res.reference}",
                        ["episode", "offset mm", "offset deg", "FRE rms um", "LOO max mm",
                         "dist mismatch um", "vs truth mm"], rows))
    console.print(f"[dim]{res.note}[/]")
    hold = [[n, h["episodes"], h.get("median"), h.get("p95"), h["paper_median"], h["paper_p95"],
             h.get("median_mm"), h.get("p95_mm")] for n, h in res.holdout.items() if h["episodes"]]
    if hold:
        console.print(table("hold-out residual, fraction of the marker baseline (paper: Table II)",
                            ["fiducials", "episodes", "median", "p95", "paper median", "paper p95",
                             "median mm", "p95 mm"], hold))

# ==== simulate =======================================================================
# (simulator commands)

SIM_DC = simulate_stage.DemosConfig


@simulate_app.command("demos")
@command
def simulate_demos(
    episodes: Optional[int] = typer.Option(None, "--episodes", "-n", help=fh(SIM_DC, "episodes", True)),
    seed: Optional[int] = typer.Option(None, "--seed", help=fh(SIM_DC, "seed", True)),
    out: Optional[Path] = typer.Option(None, "--out", "-o", help=fh(SIM_DC, "out", True)),
    workers: Optional[int] = typer.Option(None, "--workers", "-j", help=fh(SIM_DC, "workers", True)),
    first_index: Optional[int] = typer.Option(None, "--first-index", help=fh(SIM_DC, "first_index", True)),
    image_size: Optional[str] = typer.Option(None, "--image-size", metavar="WxH",
                                             help="Rendered image size, width x height (px). Default: 128x96."),
    encoding: Optional[str] = typer.Option(None, "--encoding", help=fh(SIM_DC, "encoding", True)),
    jpeg_quality: Optional[int] = typer.Option(None, "--jpeg-quality", help=fh(SIM_DC, "jpeg_quality", True)),
    camera_hz: Optional[float] = typer.Option(None, "--camera-hz", help=fh(SIM_DC, "camera_hz", True)),
    rig: Optional[str] = typer.Option(None, "--rig", help=fh(SIM_DC, "rig", True)),
    rcm_translation: Optional[float] = typer.Option(None, "--rcm-translation", help=fh(SIM_DC, "rcm_translation_mm", True)),
    rcm_rotation: Optional[float] = typer.Option(None, "--rcm-rotation", help=fh(SIM_DC, "rcm_rotation_deg", True)),
    drift: Optional[bool] = typer.Option(None, "--drift/--no-drift", help=fh(SIM_DC, "drift", True)),
    dart_noise: Optional[float] = typer.Option(None, "--dart-noise", help=fh(SIM_DC, "dart_noise_mm", True)),
    config_file: Optional[Path] = typer.Option(None, "--config", metavar="FILE.toml", help=CONFIG_HELP),
    force: bool = FORCE_OPT,
    json_out: bool = JSON_OPT,
) -> None:
    """Record scripted-expert demonstrations on the simulated eye phantom (raw format + phantom.json)."""
    size = parse_size(image_size)
    cfg = replace_given(load_overrides(SIM_DC(), config_file), out=out, episodes=episodes, seed=seed,
                        first_index=first_index, workers=workers, image_width=size and size[0],
                        image_height=size and size[1], encoding=encoding, jpeg_quality=jpeg_quality,
                        camera_hz=camera_hz, rig=rig, rcm_translation_mm=rcm_translation, rcm_rotation_deg=rcm_rotation,
                        drift=drift, dart_noise_mm=dart_noise, force=force or None)
    with progress_bar(not json_out) as bar:
        res = simulate_stage.run(cfg, bar)
    if json_out:
        return print_json(res)
    console.print(table(f"simulated {len(res.episodes)} episode(s) into {res.out} "
                        f"(expert success {res.success_rate:.0%})",
                        ["episode", "outcome", "task s", "left frames", "right frames",
                         "motion scale", "MB"],
                        [[r["episode_id"], r["cause"], r["task_s"], r["frames"]["left"],
                          r["frames"]["right"], r["motion_scale"], r["size_mb"]]
                         for r in res.episodes]))

# ==== train ==========================================================================
# (policy commands)


@app.command()
@command
def train(
    episodes: Path = typer.Argument(Path("calibrated"), help=fh(TC, "episodes")),
    out: Path = typer.Option(..., "--out", "-o", help=fh(TC, "out")),
    config_file: Optional[Path] = typer.Option(None, "--config", metavar="FILE.toml", help=CONFIG_HELP),
    preset: Optional[str] = typer.Option(None, "--preset", help=fh(TC, "preset") + " Default: cpu."),
    chunk: Optional[int] = typer.Option(None, "--chunk", help=fh(PC, "chunk")),
    steps: Optional[int] = typer.Option(None, "--steps", help=fh(TC, "steps")),
    epochs: Optional[int] = typer.Option(None, "--epochs", help=fh(TC, "epochs")),
    split: Optional[str] = typer.Option(None, "--split", help=fh(TC, "split")),
    seed: Optional[int] = typer.Option(None, "--seed", help=fh(TC, "seed") + " Default: 0."),
    split_seed: Optional[int] = typer.Option(None, "--split-seed", help=fh(TC, "split_seed")),
    resume: Optional[bool] = typer.Option(None, "--resume", help=fh(TC, "resume")),
    device: Optional[str] = typer.Option(None, "--device", help=fh(TC, "device") + " Default: auto."),
    threads: Optional[int] = typer.Option(None, "--threads", help=fh(TC, "threads")),
    json_out: bool = JSON_OPT,
) -> None:
    """Train the RCM-ACT policy (calibrated inputs) or the ACT baseline (synced inputs).

    With no options: the reproduction's recipe (docs/policy.md). Every other setting of
    TrainConfig and PolicyConfig is set through --config FILE.toml (docs/policy.md)."""
    cfg = train_stage.resolve_config(episodes, out, config_file, preset, policy={"chunk": chunk}, steps=steps,
                                     epochs=epochs, split=split, seed=seed, split_seed=split_seed, resume=resume, device=device,
                                     threads=threads)
    extra = "loss {task.fields[loss]:.4f}  lr {task.fields[lr]:.1e}  {task.fields[sps]:.0f} samples/s"
    show = not json_out and train_stage.is_main_process()
    with progress_bar(show, extra=extra) as bar:
        res = train_stage.run(cfg, bar if show else None)
    if not train_stage.is_main_process():  # under torchrun only rank 0 reports
        return
    if json_out:
        return print_json(res)
    console.print(table(f"trained {res.method} into {res.out}",
                        ["steps", "epochs", "train eps", "val eps", "test eps", "params", "final loss",
                         "best val loss", "samples/s", "minutes"],
                        [[res.steps, res.epochs, res.n_train, res.n_val, res.n_test, res.parameters,
                          res.final_loss, res.best_val_loss, res.samples_per_s, res.seconds / 60]]))
    console.print(f"best checkpoint: {res.best_checkpoint}")


# ==== evaluate / failure-classify / report / demo ====================================
# (evaluation commands)

RC, EC = rollout_stage.RolloutConfig, evaluate_stage.EvaluateConfig


@simulate_app.command("rollout")
@command
def simulate_rollout(
    run: Path = typer.Argument(..., help=fh(RC, "run"), show_default=False),
    out: Optional[Path] = typer.Option(None, "--out", "-o", help=fh(RC, "out") + " Default: rollouts."),
    config_file: Optional[Path] = typer.Option(None, "--config", metavar="FILE.toml", help=CONFIG_HELP),
    runtime: Optional[str] = typer.Option(None, "--runtime", help="Deployment runtime preset: rcmact (the "
                                          "reproduction's, default) or paper (Sec. III-D); docs/policy.md."),
    trials: Optional[int] = typer.Option(None, "--trials", "-n", help=fh(RC, "trials") + " Default: 20."),
    seed: Optional[int] = typer.Option(None, "--seed", help=fh(RC, "seed") + " Default: 1000."),
    workers: Optional[int] = typer.Option(None, "--workers", "-j", help=fh(RC, "workers") + " Default: 1."),
    rig: Optional[str] = typer.Option(None, "--rig", help=fh(RC, "rig") + " Default: paper."),
    drift: Optional[bool] = typer.Option(None, "--drift/--no-drift", help=fh(RC, "drift")),
    time_limit: Optional[float] = typer.Option(None, "--time-limit", help=fh(RC, "time_limit_s") + " Default: 25."),
    fiducials: Optional[int] = typer.Option(None, "--fiducials", help=fh(RC, "fiducials")),
    checkpoint: Optional[str] = typer.Option(None, "--checkpoint", help=fh(RC, "checkpoint") + " Default: best."),
    video: Optional[bool] = typer.Option(None, "--video", help=fh(RC, "video")),
    server: Optional[str] = typer.Option(None, "--server", metavar="URL", help=fh(RC, "server")),
    force: bool = FORCE_OPT,
    safety: Optional[str] = typer.Option(None, "--safety", metavar="on|off",
                                         help=fh(rollout_stage.RuntimeConfig, "safety")
                                         + " Default: the runtime preset's (rcmact on, paper off)."),
    recalibrate: Optional[str] = typer.Option(None, "--recalibrate", metavar="off|online",
                                              help=fh(rollout_stage.RuntimeConfig, "recalibrate") + " Default: off."),
    json_out: bool = JSON_OPT,
) -> None:
    """Deploy a trained policy in closed loop on the simulated rig, recording every trial.

    Runtime settings (buffer m and N, gripper thresholds, rates) and the rest of RolloutConfig
    are set through --config FILE.toml, e.g. a [runtime] table with m = 0.6."""
    if safety not in (None, "on", "off"):
        raise ConfigError("safety", safety, "use on or off")
    cfg = rollout_stage.resolve_config(run, config_file, runtime, out=out, trials=trials, seed=seed,
                                       workers=workers, rig=rig, drift=drift, time_limit_s=time_limit,
                                       fiducials=fiducials, checkpoint=checkpoint, video=video,
                                       server=server, force=force or None)
    if safety is not None:
        cfg = replace_given(cfg, runtime=replace_given(cfg.runtime, safety=safety == "on"))
    if recalibrate is not None:
        cfg = replace_given(cfg, runtime=replace_given(cfg.runtime, recalibrate=recalibrate))
    with progress_bar(not json_out) as bar:
        res = rollout_stage.run(cfg, bar)
    if json_out:
        return print_json(res)
    rows = [[t["trial"], t["outcome"].get("success", False), t["outcome"].get("grasped", False),
             t["outcome"].get("cause") or t.get("reason") or (t.get("safety") or {}).get("stop"),
             t["outcome"].get("completion_time_s"), (t.get("safety") or {}).get("interventions")]
            for t in res.trials]
    console.print(table(f"{res.method}: {res.successes}/{len(res.trials)} full-task successes "
                        f"-> {res.out}", ["trial", "success", "grasped", "outcome", "time s",
                                          "safety interventions"], rows))


@app.command()
@command
def evaluate(
    run: Path = typer.Argument(..., help=fh(EC, "run"), show_default=False),
    episodes: Optional[Path] = typer.Option(None, "--episodes", help=fh(EC, "episodes")),
    rollouts: Optional[Path] = typer.Option(None, "--rollouts", help=fh(EC, "rollouts")),
    config_file: Optional[Path] = typer.Option(None, "--config", metavar="FILE.toml", help=CONFIG_HELP),
    query_hz: Optional[float] = typer.Option(None, "--query-hz", help=fh(EC, "query_hz", True)),
    weighting: Optional[str] = typer.Option(None, "--weighting", help=fh(EC, "weighting", True)),
    m: Optional[float] = typer.Option(None, "--buffer-m", help=fh(EC, "m", True)),
    n_chunks: Optional[int] = typer.Option(None, "--buffer-n", help=fh(EC, "n_chunks", True)),
    all_episodes: bool = typer.Option(False, "--all-episodes", help=fh(EC, "all_episodes")),
    checkpoint: Optional[str] = typer.Option(None, "--checkpoint", help=fh(EC, "checkpoint", True)),
    out: Optional[Path] = typer.Option(None, "--out", "-o", help=fh(EC, "out")),
    json_out: bool = JSON_OPT,
) -> None:
    """Score a run offline against held-out expert episodes and/or its closed-loop rollouts.

    The replay's other settings (`latent = "sample"`, its `seed`) are set through --config FILE.toml."""
    base = EC(run=run, episodes=episodes, rollouts=rollouts, out=out)
    cfg = replace_given(load_overrides(base, config_file, skip=("run", "episodes", "rollouts", "out")),
                        query_hz=query_hz, weighting=weighting, m=m, n_chunks=n_chunks,
                        all_episodes=all_episodes or None, checkpoint=checkpoint)
    run_stage(evaluate_stage.run, cfg, json_out, print_evaluation)


def print_evaluation(res) -> None:
    if res.offline:
        a = res.offline["aggregate"]
        rows = [[e["episode_id"], e["mse"], e["grasp_deviation_mm"], e["grasp_deviation_xy_mm"],
                 e["grasp_deviation_z_mm"], e["grasping_latency_frames"]] for e in res.offline["episodes"]]
        rows.append(["mean", a["mse"]["mean"], a["grasp_deviation_mm"]["mean"],
                     a["grasp_deviation_xy_mm"]["mean"], a["grasp_deviation_z_mm"]["mean"],
                     a["grasping_latency_frames"]["mean"]])
        title = f"{res.method}: offline evaluation" + (" (IN-SAMPLE)" if res.offline["in_sample"] else "")
        console.print(table(title, ["episode", "MSE", "grasp dev mm", "xy mm", "z mm", "latency frames"], rows))
        tr = res.offline["first_frame_endpoint_mm_training_episodes"]
        ev = a["first_frame_endpoint_mm"]
        if ev["n"]:
            console.print(f"first-frame chunk endpoint error (generalisation probe): median "
                          f"{ev['median']:.2f} mm on these episodes"
                          + (f", {tr['median']:.2f} mm on {tr['n']} training episodes" if tr["n"] else ""))
    if res.deployment:
        t, ct = res.deployment["totals"], res.deployment["completion_time_s"]
        console.print(table(f"{res.method}: deployment over {t['n']} trials",
                            ["grasp", "reach", "full-task", "time median s", "IQR s"],
                            [[f"{t['grasp']}/{t['n']}", f"{t['reach']}/{t['n']}", f"{t['success']}/{t['n']}",
                              ct["median"], None if ct["q1"] is None else f"{ct['q1']:.1f}-{ct['q3']:.1f}"]]))
    for p in res.written:
        console.print(f"[dim]wrote {p}[/]")


# -- select (stages/select.py) --

SLC = select_stage.SelectConfig


@app.command()
@command
def select(
    runs: List[Path] = typer.Argument(..., help=fh(SLC, "runs"), show_default=False),
    metric: str = typer.Option("grasp_deviation_mm", "--metric", help=fh(SLC, "metric")),
    statistic: str = typer.Option("mean", "--statistic", help=fh(SLC, "statistic")),
    out: Path = typer.Option(Path("select.json"), "--out", "-o", help=fh(SLC, "out")),
    link: Optional[Path] = typer.Option(None, "--link", help=fh(SLC, "link")),
    json_out: bool = JSON_OPT,
) -> None:
    """Pick the run to deploy among several (e.g. the five --split folds) by offline score."""
    cfg = SLC(runs=tuple(runs), metric=metric, statistic=statistic, out=out, link=link)
    res = select_stage.run(cfg)
    if json_out:
        return print_json(res)
    console.print(table(f"selected {res.selected} (lowest {statistic} {metric} on its held-out episodes)",
                        ["rank", "run", "fold", "seed", f"{statistic} {metric}", "missed grasps", "mean MSE"],
                        [[c["rank"], c["run"], c["fold"], c["seed"], c["value"], c["missed_grasps"], c["mse"]]
                         for c in res.candidates]))
    for note in res.notes:
        warn(note)
    for p in res.written:
        console.print(f"[dim]wrote {p}[/]")


# -- failure-classify and report (stages/failure_classify.py, stages/report.py) --

FC = failure_stage.FailureConfig


@app.command("failure-classify")
@command
def failure_classify(
    rollouts: Path = typer.Argument(..., help=fh(FC, "rollouts"), show_default=False),
    out: Optional[Path] = typer.Option(None, "--out", "-o", help=fh(FC, "out")),
    config_file: Optional[Path] = typer.Option(None, "--config", metavar="FILE.toml",
                                               help=CONFIG_HELP + " The thresholds are the paper's (Sec. IV-B)."),
    json_out: bool = JSON_OPT,
) -> None:
    """Label every failed rollout trial (slippage, mis-reach, drop, other) from its recorded data."""
    cfg = replace_given(load_overrides(FC(rollouts=rollouts), config_file, skip=("rollouts",)), out=out)
    with progress_bar(not json_out) as bar:
        res = failure_stage.run(cfg, bar)
    if json_out:
        return print_json(res)
    console.print(table(f"{res.n_failed} failed of {res.n_trials} trials ({res.n_success} successes)",
                        ["trial", "label", "evidence", "simulator cause", "agree"],
                        [[t["trial"], t["label"], t["summary"], t["true_cause"], t["agree"]]
                         for t in res.trials]))
    conf = res.confusion
    console.print(table(f"classifier vs simulator truth: agreement {conf['agreement']:.0%} "
                        f"(rows: true class, columns: label)",
                        ["true \\ label", *(failure_stage.SHORT[lab] for lab in conf["labels"])],
                        [[failure_stage.SHORT[lab], *row] for lab, row in zip(conf["labels"], conf["matrix"])]))
    console.print(f"[dim]wrote {res.out}[/]")



RPC = report_stage.ReportConfig


@app.command()
@command
def report(
    runs: Optional[List[Path]] = typer.Argument(None, help=fh(RPC, "runs") + " Default: every "
                                                 "run under ./runs/.", show_default=False),
    fmt: str = typer.Option("table", "--format", "-f", help=fh(RPC, "format")),
    out: Optional[Path] = typer.Option(None, "--out", "-o", help=fh(RPC, "out")),
    no_figures: bool = typer.Option(False, "--no-figures", help="Skip the PNG figures."),
    selection: Optional[Path] = typer.Option(None, "--selection", help=fh(RPC, "selection")),
    results: Optional[Path] = typer.Option(None, "--results", help=fh(RPC, "results")),
    video: Optional[Path] = typer.Option(None, "--video", metavar="ROLLOUTS[/trial_XXX.h5]", help=fh(RPC, "video")),
    json_out: bool = JSON_OPT,
) -> None:
    """Print the paper's tables (Table I, ablations, calibration) for evaluated runs, or for the
    experiment grid's records (--results); draw the figures, and with --video one rollout trial
    as a video and a keyframe strip."""
    if not runs and results is None:
        runs = sorted(p.parent for p in Path("runs").glob("*/config.json"))
        if not runs:
            raise ConfigError("runs", "runs/*", "no run directories given and none under ./runs/")
    cfg = RPC(runs=tuple(runs or ()), format="json" if json_out else fmt, out=out, figures=not no_figures,
              selection=selection, results=results, video=video)
    with progress_bar(not json_out) as bar:
        res = report_stage.run(cfg, bar)
    if json_out or fmt == "json":
        sys.stdout.write(res.text)
        return
    if fmt != "table":
        sys.stdout.write(res.text)
    else:
        print_report_tables(res)
    for note in res.notes:
        warn(note)
    for p in res.figures + res.written:
        console.print(f"[dim]wrote {p}[/]")


def print_report_tables(res) -> None:
    for t in res.tables:
        rt = table(t["title"], t["columns"], t["rows"])
        for col in rt.columns:
            col.overflow = "fold"  # wrap, never cut a number short
        console.print(rt)



DC = demo_stage.DemoConfig


@app.command()
@command
def demo(
    raw: Optional[Path] = typer.Argument(None, help=fh(DC, "raw")),
    out: Path = typer.Option(Path("demo_out"), "--out", "-o", help=fh(DC, "out")),
    preset: str = typer.Option("quick", "--preset", help=fh(DC, "preset")),
    workers: int = typer.Option(2, "--workers", "-j", help=fh(DC, "workers")),
    seed: int = typer.Option(0, "--seed", help=fh(DC, "seed")),
    steps: Optional[int] = typer.Option(None, "--steps", help=fh(DC, "steps")),
    trials: Optional[int] = typer.Option(None, "--trials", help=fh(DC, "trials")),
    episodes: Optional[int] = typer.Option(None, "--episodes", "-n", help=fh(DC, "episodes")),
    shipped: Optional[Path] = typer.Option(None, "--shipped", help=fh(DC, "shipped")),
    json_out: bool = JSON_OPT,
) -> None:
    """Run the whole chain (ingest ... report), keeping every stage's files under --out; deploy the
    shipped policy beside the chain's own."""
    cfg = DC(raw=raw, out=out, preset=preset, workers=workers, seed=seed, steps=steps, trials=trials,
             episodes=episodes, shipped=shipped)
    with progress_bar(not json_out) as bar:
        res = demo_stage.run(cfg, bar)
    if json_out:
        return print_json({"out": res.out, "preset": res.preset, "seconds": res.seconds,
                           "report": res.report.tables, "shipped": res.shipped, "media": res.media,
                           "notes": res.notes})
    for note in res.notes:
        warn(note)
    console.print(table(f"demo ({res.preset}) in {sum(res.seconds.values()):.0f} s -> {res.out}",
                        ["stage", "seconds"], list(res.seconds.items())))
    if res.selection is not None:
        best = res.selection.candidates[0]
        console.print(f"deployed {res.selection.selected}: the lowest held-out grasp deviation "
                      f"({best['value']} mm) of {len(res.selection.candidates)} folds "
                      f"({res.out / 'runs' / 'select.json'})")
    print_report_tables(res.report)
    if res.media:
        console.print(f"[dim]trial {res.media['trial']['path']} drawn as {res.report.out / res.media['video']} "
                      f"and {res.report.out / res.media['keyframes_png']}[/]", soft_wrap=True)


# ==== export =========================================================================
# (datasets for other tools: stages/export.py; a policy to ship: stages/export_policy.py)

XC = export_stage.ExportConfig
export_app = typer.Typer(no_args_is_help=True, help="Write episodes in other tools' dataset formats, "
                         "or a trained policy as a small folder to ship.")
app.add_typer(export_app, name="export")


@export_app.command("lerobot")
@command
def export_lerobot(
    episodes: Path = typer.Argument(Path("calibrated"), help=fh(XC, "episodes")),
    out: Path = typer.Option(Path("lerobot"), "--out", "-o", help=fh(XC, "out")),
    repo_id: Optional[str] = typer.Option(None, "--repo-id", help=fh(XC, "repo_id")),
    task: str = typer.Option(export_stage.DEFAULT_TASK, "--task", help=fh(XC, "task")),
    all_rows: bool = typer.Option(False, "--all-rows", help=fh(XC, "all_rows")),
    crf: int = typer.Option(18, "--crf", help=fh(XC, "crf")),
    json_out: bool = JSON_OPT,
) -> None:
    """Write synced or calibrated episodes as a LeRobot dataset (v3.0: parquet + H.264 videos)."""
    cfg = XC(episodes=episodes, out=out, repo_id=repo_id, task=task, all_rows=all_rows, crf=crf)
    run_stage(export_stage.run, cfg, json_out, print_export)


def print_export(res) -> None:
    console.print(table(f"exported {len(res.episodes)} episode(s), {res.total_frames} frames at "
                        f"{res.fps} fps, as LeRobot dataset {res.repo_id} -> {res.out}",
                        ["index", "episode", "first row", "frames", "skipped grid steps"],
                        [[e["episode_index"], e["episode_id"], e["first_row"], e["frames"],
                          e["skipped_grid_steps"]] for e in res.episodes]))


XPC = export_policy_stage.ExportPolicyConfig


@export_app.command("policy")
@command
def export_policy(
    run: Path = typer.Argument(..., help=fh(XPC, "run"), show_default=False),
    out: Path = typer.Option(Path("policy"), "--out", "-o", help=fh(XPC, "out")),
    checkpoint: str = typer.Option("best", "--checkpoint", help=fh(XPC, "checkpoint")),
    force: bool = FORCE_OPT,
    json_out: bool = JSON_OPT,
) -> None:
    """Write a run's deployable part (weights, resolved config, provenance) as a run folder."""
    cfg = XPC(run=run, out=out, checkpoint=checkpoint, force=force)
    run_stage(export_policy_stage.run, cfg, json_out, lambda res: console.print(
        f"exported {res.method} ({res.checkpoint} checkpoint of {res.run}, {res.bytes / 1e6:.1f} MB) -> "
        f"{res.out}; deploy it with `rcmact simulate rollout {res.out}`", soft_wrap=True))


# ==== serve ==========================================================================
# (the policy for a rig: stages/serve.py, protocol in policy/wire.py)

SVC = serve_stage.ServeConfig


@app.command()
@command
def serve(
    run: Path = typer.Argument(..., help=fh(SVC, "run"), show_default=False),
    host: str = typer.Option("127.0.0.1", "--host", help=fh(SVC, "host")),
    port: int = typer.Option(8765, "--port", help=fh(SVC, "port")),
    config_file: Optional[Path] = typer.Option(None, "--config", metavar="FILE.toml",
                                               help="A TOML file whose runtime table overrides the preset, as for simulate rollout."),
    runtime: Optional[str] = typer.Option(None, "--runtime", help="Deployment runtime preset: rcmact (the "
                                          "reproduction's, default) or paper (Sec. III-D); docs/policy.md."),
    checkpoint: Optional[str] = typer.Option(None, "--checkpoint", help=fh(SVC, "checkpoint") + " Default: best."),
) -> None:
    """Serve a trained policy over a websocket (msgpack): a rig sends observations, gets targets."""
    deploy = rollout_stage.resolve_config(run, config_file, runtime, checkpoint=checkpoint)
    cfg = SVC(run=run, host=host, port=port, checkpoint=deploy.checkpoint, runtime=deploy.runtime)
    try:
        serve_stage.run(cfg, lambda url: console.print(f"serving {run} ({cfg.runtime.label()}) on {url} "
                                                       "(Ctrl-C stops)", soft_wrap=True))
    except KeyboardInterrupt:
        console.print("stopped")


def main() -> None:
    """Console-script entry point."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    app()


if __name__ == "__main__":
    main()
