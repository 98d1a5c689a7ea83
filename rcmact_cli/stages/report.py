"""Report: the paper's tables and figures from trained, evaluated runs (Sec. IV-B/C).

For each RUN it reads RUN/config.json (method, policy.chunk, episodes), RUN/eval/offline.json
and every RUN/eval/deploy-*.json (`rcmact evaluate`; either kind may be missing, not both), the
calibrated episodes listed in config.json and, where present, each rollouts folder's failures.json.
Each deployment is one entry, named by the runtime it ran under. It builds:
  table1       one row per deployment (a run without one: one row): the runtime, deployment
               counts (grasp, reach, full-task /N), offline MSE,
               grasp deviation (3-D, xy, z; mm, mean over episodes), grasping latency (frames,
               mean), completion time (median, IQR over successes)
  fiducials    when runs differ in fiducial count: residual of every touched fiducial under
               the episode's fit (mm), grasp deviation, success (paper Table II)
  buffer       when runs differ in the action buffer (weighting, m, N) (paper Table III)
  chunk        when runs differ in chunk size, plus chunk_sensitivity.png (metrics min-max
               normalised to [0, 1] against chunk, paper Fig. 6)
  calibration  per run: episode-start offsets, fit and leave-one-out residuals, the spread
               of expert grasp keyframes; figures calibration_offsets.png (paper Fig. 3a),
               fiducial_residuals.png (Fig. 3b) and grasp_keyframes.png (Fig. 5)
  failures     when failures.json exists: the failure modes of `rcmact failure-classify`
  safety       when the rollouts recorded them: per trial, the safety filter's interventions
               (by reason), the least true tool-retina clearance and the retina contact steps
  recalibration  when the rollouts ran online re-calibration: per trial, the RMS tip-position
               error of the online estimate and of the episode-start fit against the truth, and
               online_transform.png (estimate vs truth over the trial)
With --results DIR it reads the experiment grid's records instead (results/<rig>/<experiment>/
<cell>.json, workflow/Snakefile) and builds the paper's Tables I-III, the chunk sweep, the
comparisons and failure modes from them, the paper's values beside ours (report/records.py),
plus chunk_sensitivity.png where the chunk sweep has records.
With `video`, one rollout trial is drawn as rollout.mp4, rollout_still.png and keyframes.png
(report/video.py), recorded in report.json as `media`.
Numbers are rounded once, here, so every output format carries the same digits.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

import numpy as np

from rcmact_cli import __version__
from rcmact_cli.core import formats as F
from rcmact_cli.core import geometry as G
from rcmact_cli.core import runs as RN
from rcmact_cli.core.config import ProgressFn, doc, progress_or_default, to_jsonable
from rcmact_cli.core.errors import ConfigError, InputError
from rcmact_cli.policy.data import grasp_frame
from rcmact_cli.report import formats as RF

STAGE = "report"


@dataclass(frozen=True)
class ReportConfig:
    """Options of `rcmact report`."""

    runs: tuple[Path, ...] = doc((), help="Training run directories (each with config.json and eval/).")
    format: str = doc("table", help="table (terminal only), markdown, csv, latex or json (also written to --out).")
    out: Optional[Path] = doc(None, help="Output directory for figures and the report file "
                                         "(default RUN/report for one run, ./report for several).")
    figures: bool = doc(True, help="Draw the PNG figures.")
    selection: Optional[Path] = doc(None, help="A select.json (rcmact select) whose ranking is added "
                                               "as the model-selection table.")
    results: Optional[Path] = doc(None, help="A results directory of the experiment grid "
                                             "(workflow/Snakefile): report its records instead of runs.")
    video: Optional[Path] = doc(None, help="A rollout trial file, or a rollouts folder (its first "
                                           "successful trial, else its first), drawn as rollout.mp4, "
                                           "rollout_still.png and keyframes.png.")

    def __post_init__(self) -> None:
        if self.results is not None:
            if self.runs or self.selection is not None:
                raise ConfigError("results", str(self.results), "give run directories or --results, not both")
            if self.video is not None:
                raise ConfigError("video", str(self.video), "draws a rollout of runs, not of --results records")
        elif not self.runs:
            raise ConfigError("runs", self.runs, "give at least one run directory")
        if self.format not in RF.FORMATS:
            raise ConfigError("format", self.format, f"use one of {', '.join(RF.FORMATS)}")
        if len({Path(r).resolve() for r in self.runs}) != len(self.runs):
            raise ConfigError("runs", [str(r) for r in self.runs], "a run is given twice")

    @property
    def out_dir(self) -> Path:
        if self.out is not None:
            return self.out
        return self.runs[0] / "report" if len(self.runs) == 1 and self.results is None else Path("report")


@dataclass
class ReportResult:
    out: Path
    format: str
    tables: list[dict[str, Any]]
    figures: list[Path] = field(default_factory=list)
    written: list[Path] = field(default_factory=list)
    text: Optional[str] = None  # the report file's text (markdown/csv/latex/json)
    notes: list[str] = field(default_factory=list)
    media: Optional[dict[str, Any]] = None  # the rollout video's record (report/video.py)


# --- reading ----------------------------------------------------------------------------
def load_run(run: Path) -> dict[str, Any]:
    """A finished run's config, its offline evaluation and every deployment evaluation, checked."""
    cfg = RN.read_run_config(run)
    manifest = RN.verify_run(run)
    offline = RN.read_eval(RN.offline_path(run), RN.OFFLINE_FORMAT)
    deployments = [RN.read_eval(p, RN.DEPLOYMENT_FORMAT) for p in RN.deployment_paths(run)]
    if offline is None and not deployments:
        raise InputError("no evaluation results (eval/offline.json or eval/deploy-*.json); "
                         "run `rcmact evaluate` first", run)
    inputs = [F.input_record(p) for p in [run / RN.RUN_CONFIG, RN.offline_path(run),
                                          *RN.deployment_paths(run)] if p.is_file()]
    return {"run": run, "name": run.name, "config": cfg, "offline": offline, "exported": RN.is_exported(manifest),
            "deployments": deployments, "inputs": inputs,
            "method": cfg.get("method", "?"), "chunk": (cfg.get("policy") or {}).get("chunk")}


def entries_of(r: dict[str, Any]) -> list[dict[str, Any]]:
    """One report entry per deployment of a run (one without a deployment if it has none), each
    with the runtime it ran under and the failures.json of its rollouts, where there is one."""
    out = []
    for dep in r["deployments"] or [None]:
        failures, inputs = None, []
        fpath = Path(dep["rollouts"]) / RN.FAILURES_FILE if dep and dep.get("rollouts") else None
        if fpath is not None and fpath.is_file():
            failures = RN.read_failures(fpath)
            inputs.append(F.input_record(fpath))
        out.append({**r, "deployment": dep, "failures": failures, "inputs": inputs,
                    "runtime": RN.runtime_label((dep or {}).get("runtime"))
                    or _legacy_runtime(dep)})
    return out


def _legacy_runtime(dep: Optional[dict[str, Any]]) -> Optional[str]:
    """The runtime of a deployment evaluation without a `runtime` record: its buffer."""
    b = (dep or {}).get("buffer")
    return RN.runtime_label({"weighting": b.get("weighting"), "m": b.get("m"),
                             "n_chunks": b.get("n_chunks")}) if b else None


def read_calibrated_episode(path: Path) -> Optional[dict[str, Any]]:
    """Calibration and expert grasp keyframe of one calibrated episode (None if not calibrated)."""
    if not path.is_file():
        return None
    with F.open_h5(path) as f:
        if F.attr_str(f.attrs.get(F.A_FORMAT, "")) != F.CALIBRATED_FORMAT or F.S_CALIB not in f:
            return None
        c = f[F.S_CALIB]
        R, d = c["R"][()], c["d"][()]
        out = {"episode_id": F.episode_id(f), "path": str(path), "R": R, "d": d,
               "n_fiducials": int(c.attrs.get("n_fiducials", len(c["residuals"]))),
               "offset_mm": float(np.linalg.norm(d)), "offset_deg": G.rotation_angle_deg(R),
               "fre_mm": np.linalg.norm(c["residuals"][()], axis=1).tolist(), "all_residual_mm": []}
        # Every touched fiducial under the fit, used or not: with fewer than 3 in the fit the
        # others are held out, which is what the fiducial ablation compares (paper Table II).
        if F.FID_IDS in f and "reference_ids" in c:
            meas = dict(zip(f[F.FID_IDS][()].tolist(), f[F.FID_P][()]))
            ref = dict(zip(c["reference_ids"][()].tolist(), c["reference_p"][()]))
            out["all_residual_mm"] = [float(np.linalg.norm(G.apply(R, d, ref[i]) - meas[i]))
                                      for i in sorted(set(meas) & set(ref))]
        action = f[F.S_ACTION][()]
        first = grasp_frame(action[:, 4])
        out["grasp_keyframe"], out["keyframe_relative_to"] = None, None
        if first is not None:
            kf = action[first, :3]
            # Where the simulator recorded the ring, the keyframe is taken relative to it: the
            # rings lie somewhere new each episode, and the spread that matters is the grasp's.
            if "truth/rings/black/pos" in f and "truth/t_ns" in f and F.S_T_NS in f:
                tt = f["truth/t_ns"][()]
                j = min(int(np.searchsorted(tt, f[F.S_T_NS][first])), len(tt) - 1)
                kf = kf - f["truth/rings/black/pos"][j]
                out["keyframe_relative_to"] = "black ring centre"
            out["grasp_keyframe"] = kf.tolist()
    loo = []
    summary = path.parent / F.CALIBRATION_SUMMARY
    if summary.is_file():
        for e in F.read_json(summary, "calibration summary").get("episodes", []):
            if e.get("episode_id") == out["episode_id"]:
                loo = list(e.get("loo_mm") or [])
    out["loo_mm"] = loo
    return out


def calibration_of_run(r: dict[str, Any], cache: dict[str, Any]) -> list[dict[str, Any]]:
    eps = []
    for e in r["config"].get("episodes", []):
        p = str(e.get("path", ""))
        if p not in cache:
            cache[p] = read_calibrated_episode(Path(p)) if p else None
        if cache[p] is not None:
            eps.append(cache[p])
    return eps


# --- numbers ----------------------------------------------------------------------------
def rnd(v: Any, digits: int) -> Optional[float]:
    """Round once for every format (None stays None)."""
    if v is None or not np.isfinite(v):
        return None
    return round(float(v), digits)


def _agg(r: dict[str, Any], metric: str, stat: str = "mean") -> Optional[float]:
    off = r["offline"]
    if off is None:
        return None
    return ((off.get("aggregate") or {}).get(metric) or {}).get(stat)


def _count(r: dict[str, Any], key: str) -> Optional[str]:
    dep = r["deployment"]
    if dep is None:
        return None
    t = dep.get("totals") or {}
    return f"{t.get(key, 0)}/{t.get('n', dep.get('n_trials', 0))}"


def _fiducials(r: dict[str, Any], eps: list[dict[str, Any]]) -> Optional[int]:
    for src in (r["offline"], r["deployment"]):
        if src and src.get("fiducials") is not None:
            return int(src["fiducials"])
    return eps[0]["n_fiducials"] if eps else None


def _buffer_of(src: Optional[dict[str, Any]]) -> Optional[tuple]:
    if src and src.get("buffer"):
        b = src["buffer"]
        return (b.get("weighting", "exp"), b.get("m"), b.get("n_chunks"))
    return None


def _buffer_rows(lab: str, r: dict[str, Any]) -> list[list[Any]]:
    """One buffer-ablation row per buffer the run was measured with: offline columns beside the
    offline evaluation's buffer, the success count beside the deployment's (one row if they agree)."""
    off, dep = _buffer_of(r["offline"]), _buffer_of(r["deployment"])
    dev, lat = rnd(_agg(r, "grasp_deviation_mm"), 3), rnd(_agg(r, "grasping_latency_frames"), 2)
    if off is None or dep is None or off == dep:
        b = off or dep
        return [[*b, lab, dev, lat, _count(r, "success")]] if b else []
    return [[*off, lab, dev, lat, None], [*dep, lab, None, None, _count(r, "success")]]


def _pct(v: list[float], q: float, scale: float = 1.0) -> Optional[float]:
    return float(np.percentile(np.asarray(v) * scale, q)) if len(v) else None


def labels_of(entries: list[dict[str, Any]]) -> list[str]:
    """Method names, with the run directory added where two runs share a method."""
    runs_of = {}
    for e in entries:
        runs_of.setdefault(e["method"], set()).add(str(e["run"]))
    return [f"{e['method']} ({e['name']})" if len(runs_of[e["method"]]) > 1 else e["method"] for e in entries]


def tags_of(entries: list[dict[str, Any]]) -> list[str]:
    """labels_of, with the runtime added where a run has several deployments."""
    per_run = [sum(str(o["run"]) == str(e["run"]) for o in entries) for e in entries]
    return [f"{lab} [{e['runtime']}]" if n > 1 else lab for lab, e, n in zip(labels_of(entries), entries, per_run)]


def build_tables(runs: list[dict[str, Any]], cals: list[list[dict[str, Any]]]) -> list[dict[str, Any]]:
    """The report's tables from its entries (`entries_of`: one per deployment) and their runs'
    calibrated episodes."""
    labels, tags = labels_of(runs), tags_of(runs)
    tables = []
    rows = []
    for lab, r in zip(labels, runs):
        ct = (r["deployment"] or {}).get("completion_time_s") or {}
        iqr = (f"{ct['q1']:.1f}-{ct['q3']:.1f}" if ct.get("q1") is not None and ct.get("q3") is not None
               else None)
        rows.append([lab, r["name"], r["runtime"], _count(r, "grasp"), _count(r, "reach"), _count(r, "success"),
                     rnd(_agg(r, "mse"), 6), rnd(_agg(r, "grasp_deviation_mm"), 3),
                     rnd(_agg(r, "grasp_deviation_xy_mm"), 3), rnd(_agg(r, "grasp_deviation_z_mm"), 3),
                     rnd(_agg(r, "grasping_latency_frames"), 2), rnd(ct.get("median"), 1), iqr])
    tables.append({"name": "table1", "title": "Table I: deployment and offline evaluation",
                   "columns": ["Method", "run", "runtime", "grasp", "reach", "full-task", "MSE",
                               "grasp dev mm", "dev xy mm", "dev z mm", "latency frames",
                               "completion s", "IQR s"], "rows": rows})
    fids = [_fiducials(r, c) for r, c in zip(runs, cals)]
    if len({f for f in fids if f is not None}) > 1:
        rows = []
        for lab, r, f, c in sorted(zip(tags, runs, fids, cals), key=lambda x: (x[2] is None, x[2] or 0)):
            res = [v for e in c for v in e["all_residual_mm"]]
            rows.append([f, lab, rnd(_pct(res, 50), 4), rnd(_pct(res, 95), 4),
                         rnd(_agg(r, "grasp_deviation_mm"), 3), _count(r, "success")])
        tables.append({"name": "fiducials", "title": "Ablation: fiducials used for the per-episode realignment",
                       "columns": ["N_fid", "Method", "residual median mm", "residual p95 mm",
                                   "grasp dev mm", "success"], "rows": rows})
    rows = [row for lab, r in zip(tags, runs) for row in _buffer_rows(lab, r)]
    if len({tuple(row[:3]) for row in rows}) > 1:
        tables.append({"name": "buffer", "title": "Ablation: action buffer (weighting, decay m, window N)",
                       "columns": ["weighting", "m", "N", "Method", "grasp dev mm", "latency frames",
                                   "success"], "rows": rows})
    chunks = [r["chunk"] for r in runs]
    if len({c for c in chunks if c is not None}) > 1:
        rows = sorted(([c, lab, rnd(_agg(r, "mse"), 6), rnd(_agg(r, "grasp_deviation_mm"), 3),
                        rnd(_agg(r, "grasping_latency_frames"), 2), _success_rate(r)]
                       for lab, r, c in zip(tags, runs, chunks) if c is not None), key=lambda x: x[0])
        tables.append({"name": "chunk", "title": "Chunk-size sensitivity",
                       "columns": ["chunk", "Method", "MSE", "grasp dev mm", "latency frames",
                                   "success rate"], "rows": rows})
    rows = []
    seen_runs = set()
    for lab, r, c in zip(labels, runs, cals):
        if not c or str(r["run"]) in seen_runs:
            continue
        seen_runs.add(str(r["run"]))
        off = [e["offset_mm"] for e in c]
        ang = [e["offset_deg"] for e in c]
        fre = [v for e in c for v in e["fre_mm"]]
        loo = [v for e in c for v in e["loo_mm"]]
        kf = np.array([e["grasp_keyframe"] for e in c if e["grasp_keyframe"] is not None]).reshape(-1, 3)
        spread = kf - kf.mean(0) if len(kf) else kf
        rows.append([lab, len(c), rnd(np.median(off), 3), rnd(max(off), 3), rnd(np.median(ang), 2),
                     rnd(max(ang), 2), rnd(_pct(fre, 50, 1000), 1), rnd(_pct(fre, 95, 1000), 1),
                     rnd(_pct(loo, 50, 1000), 1), rnd(_pct(loo, 95, 1000), 1), len(kf),
                     rnd(np.sqrt((spread[:, :2] ** 2).sum(1).mean()) if len(kf) else None, 3),
                     rnd(spread[:, 2].std() if len(kf) else None, 3)])
    if rows:
        tables.append({"name": "calibration", "title": "Calibration and expert grasp keyframes (calibrated episodes)",
                       "columns": ["Method", "episodes", "offset median mm", "offset max mm", "angle median deg",
                                   "angle max deg", "FRE median um", "FRE p95 um", "LOO median um",
                                   "LOO p95 um", "keyframes", "keyframe xy rms mm", "keyframe z std mm"],
                       "rows": rows})
    rows = []
    for lab, r in zip(tags, runs):
        fl = r["failures"]
        if fl:
            c = fl.get("counts", {})
            rows.append([lab, f"{fl.get('n_failed')}/{fl.get('n_trials')}", c.get("grasp_slippage"),
                         c.get("lateral_misreach"), c.get("post_grasp_drop"), c.get("other"),
                         rnd((fl.get("confusion") or {}).get("agreement"), 3)])
    if rows:
        tables.append({"name": "failures", "title": "Failure modes (rcmact failure-classify)",
                       "columns": ["Method", "failed", "slippage", "mis-reach", "drop", "other",
                                   "agreement with truth"], "rows": rows})
    rows = []
    for lab, r in zip(labels, runs):
        for t in (r["deployment"] or {}).get("trials", []):
            if t.get("min_clearance_mm") is None and t.get("interventions") is None:
                continue
            counts = t.get("safety_counts") or {}
            rows.append([lab, t["trial"], t["success"], t.get("interventions"),
                         " ".join(f"{k}:{v}" for k, v in sorted(counts.items())) or None,
                         rnd(t.get("min_clearance_mm"), 3), t.get("retina_contact_steps"), t.get("safety_stop")])
    if rows:
        tables.append({"name": "safety", "title": "Safety: filter interventions and tool-retina clearance per trial",
                       "columns": ["Method", "trial", "success", "interventions", "by reason",
                                   "min clearance mm", "retina contact steps", "stop"], "rows": rows})
    rows = [[lab, t["trial"], t["success"], rnd(t["recalibration"]["tip_error_rms_mm"], 3),
             rnd(t["recalibration"]["start_error_rms_mm"], 3)]
            for lab, t in _recalibrated_trials(runs, labels)]
    if rows:
        tables.append({"name": "recalibration", "title": "Online re-calibration: RMS tip-position error "
                                                         "against the truth per trial",
                       "columns": ["Method", "trial", "success", "online estimate mm", "episode-start fit mm"],
                       "rows": rows})
    return tables


def _recalibrated_trials(runs, labels) -> list[tuple[str, dict[str, Any]]]:
    """(label, trial) of every deployed trial that ran online re-calibration."""
    return [(lab, t) for lab, r in zip(labels, runs) for t in (r["deployment"] or {}).get("trials", [])
            if (t.get("recalibration") or {}).get("series")]


def selection_table(sel: dict[str, Any]) -> dict[str, Any]:
    """The ranking of a select.json: which run was deployed, and how clearly it won."""
    rule = sel.get("rule", {})
    rows = [[c.get("rank"), c.get("run"), c.get("fold"), c.get("seed"), rnd(c.get("value"), 4),
             rnd(c.get("standard_error"), 4), c.get("within_noise"), c.get("missed_grasps"),
             rnd(c.get("mse"), 6)] for c in sel.get("candidates", [])]
    return {"name": "selection",
            "title": f"Model selection: lowest {rule.get('statistic')} {rule.get('metric')} on the "
                     f"held-out episodes; deployed {sel.get('selected')}",
            "columns": ["rank", "run", "fold", "seed", "value", "s.e.", "within noise of the winner",
                        "missed grasps", "MSE"], "rows": rows}


def _success_rate(r: dict[str, Any]) -> Optional[float]:
    t = (r["deployment"] or {}).get("totals")
    return rnd(t["success"] / t["n"], 3) if t and t.get("n") else None


def check_common(runs: list[dict[str, Any]]) -> None:
    """Runs are comparable only if they share offline or deployment results."""
    if len(runs) < 2:
        return
    if all(r["offline"] for r in runs) or all(r["deployments"] for r in runs):
        return
    have = "; ".join(f"{r['run']}: {'offline' if r['offline'] else 'deployment'} only" for r in runs)
    raise InputError(f"the runs have no evaluation in common ({have}); evaluate them the same way",
                     field="RUN")


# --- figures -------------------------------------------------------------------------------
def draw_figures(out: Path, runs, cals, labels) -> list[Path]:
    from rcmact_cli.report import plots

    figs = []
    seen, groups, fre, loo, kf = set(), {}, [], [], []
    for lab, c in zip(labels, cals):
        fresh = [e for e in c if e["path"] not in seen]
        seen.update(e["path"] for e in fresh)
        if not fresh:
            continue
        groups[lab] = {"offset_mm": [e["offset_mm"] for e in fresh],
                       "offset_deg": [e["offset_deg"] for e in fresh], "d": [e["d"] for e in fresh]}
        fre += [v for e in fresh for v in e["fre_mm"]]
        loo += [v for e in fresh for v in e["loo_mm"]]
        kf += [e["grasp_keyframe"] for e in fresh if e["grasp_keyframe"] is not None]
    if groups:
        figs.append(plots.frame_offsets(out / "calibration_offsets.png", groups))
        figs.append(plots.fiducial_residuals(out / "fiducial_residuals.png", fre, loo))
    if len(kf) >= 2:
        figs.append(plots.grasp_keyframes(out / "grasp_keyframes.png", np.asarray(kf)))
    online = {f"{lab} #{t['trial']}": t["recalibration"]["series"] for lab, t in _recalibrated_trials(runs, labels)}
    if online:
        figs.append(plots.online_transform(out / "online_transform.png", online))
    chunks = [r["chunk"] for r in runs]
    if len({c for c in chunks if c is not None}) > 1:
        keep = [i for i, c in enumerate(chunks) if c is not None]
        figs.append(plots.chunk_sensitivity(out / "chunk_sensitivity.png", [chunks[i] for i in keep], {
            "MSE": [_agg(runs[i], "mse") for i in keep],
            "grasp deviation": [_agg(runs[i], "grasp_deviation_mm") for i in keep],
            "grasping latency": [_agg(runs[i], "grasping_latency_frames") for i in keep],
            "success rate": [_success_rate(runs[i]) for i in keep]}))
    return figs


# --- the stage --------------------------------------------------------------------------
def run_records(cfg: ReportConfig, progress: ProgressFn) -> tuple[ReportResult, list, list[str]]:
    """The tables of a results directory's records, the records as inputs, the chunk figure."""
    from rcmact_cli.core import records as REC
    from rcmact_cli.report import records as RR

    paths = REC.record_paths(cfg.results)
    if not paths:
        raise InputError("no records (results/<rig>/<experiment>/<cell>.json); run the workflow first",
                         cfg.results)
    recs = []
    for k, p in enumerate(paths):
        progress("reading records", k, len(paths))
        recs.append(REC.read_record(p))
    progress("reading records", len(paths), len(paths))
    recs.sort(key=lambda r: (r.rig, r.experiment, r.cell))
    result = ReportResult(out=cfg.out_dir, format=cfg.format, tables=RR.record_tables(recs))
    if cfg.figures:
        for rig in sorted({r.rig for r in recs}):
            chunk = [r for r in recs if r.rig == rig and r.experiment == "chunk"]
            chunks, series = RR.chunk_series(chunk)
            if len(chunks) > 1:
                from rcmact_cli.report import plots

                result.figures.append(plots.chunk_sensitivity(
                    cfg.out_dir / f"chunk_sensitivity-{rig}.png", chunks,
                    {"MSE": series["mse"], "grasp deviation": series["grasp_deviation_mm"],
                     "grasping latency": series["grasping_latency_frames"]}))
    return result, [F.input_record(p) for p in paths], [str(cfg.results)]


def run(cfg: ReportConfig, progress: Optional[ProgressFn] = None) -> ReportResult:
    """Build the report tables (and figures) of cfg.runs, or of cfg.results' records; write
    them into cfg.out_dir."""
    progress = progress_or_default(progress)
    if cfg.results is not None:
        result, inputs, sources = run_records(cfg, progress)
        return write_report(cfg, result, inputs, sources)
    trial = None
    if cfg.video is not None:
        from rcmact_cli.report import video as V

        trial = V.choose_trial(cfg.video)  # before any work: a bad --video fails first
    loaded = []
    for k, r in enumerate(cfg.runs):
        progress("reading runs", k, len(cfg.runs))
        loaded.append(load_run(Path(r)))
    progress("reading runs", len(cfg.runs), len(cfg.runs))
    check_common(loaded)
    runs = [e for r in loaded for e in entries_of(r)]
    cache: dict[str, Any] = {}
    cals = [calibration_of_run(r, cache) for r in runs]
    tables = build_tables(runs, cals)
    inputs = [i for r in loaded for i in r["inputs"]] + [i for e in runs for i in e["inputs"]]
    out = cfg.out_dir
    result = ReportResult(out=out, format=cfg.format, tables=tables)
    for r in loaded:
        # an exported policy ships without its episodes: nothing to note
        if not calibration_of_run(r, cache) and r["config"].get("input_format") == F.CALIBRATED_FORMAT \
                and not r["exported"]:
            result.notes.append(f"{r['run']}: calibrated episodes listed in config.json not found")
    if cfg.selection is not None:
        sel = RN.read_selection(cfg.selection)
        tables.append(selection_table(sel))
        inputs.append(F.input_record(cfg.selection))
        result.notes.extend(sel.get("notes", []))
    if cfg.figures:
        progress("drawing figures", 0, 1)
        result.figures = draw_figures(out, runs, cals, tags_of(runs))
        progress("drawing figures", 1, 1)
    if trial is not None:
        progress("drawing the rollout video", 0, 1)
        result.media = V.write_media(trial, out)
        inputs.append(result.media["trial"])
        result.figures += [out / result.media["still"], out / result.media["keyframes_png"]]
        result.written.append(out / result.media["video"])
        progress("drawing the rollout video", 1, 1)
    return write_report(cfg, result, inputs, [str(r["run"]) for r in loaded])


def write_report(cfg: ReportConfig, result: ReportResult, inputs: list, sources: list[str]) -> ReportResult:
    """report.json (tables and provenance) and, for a text format, the report file."""
    out = cfg.out_dir
    docu = {F.A_FORMAT: RN.REPORT_FORMAT, F.A_VERSION: F.FORMAT_VERSION, F.A_STAGE: STAGE,
            F.A_RCMACT_VERSION: __version__, F.A_CONFIG: to_jsonable(cfg), F.A_INPUTS: inputs,
            "runs" if cfg.results is None else "results": sources, "tables": result.tables,
            "figures": [p.name for p in result.figures], **({"media": result.media} if result.media else {})}
    docu = json.loads(json.dumps(to_jsonable(docu)))
    F.write_json(out / "report.json", docu)
    result.written.append(out / "report.json")
    if cfg.format != "table":
        text = RF.render(cfg.format, docu)
        if cfg.format != "json":
            path = out / f"report.{RF.EXTENSIONS[cfg.format]}"
            with F.atomic_path(path) as tmp:
                tmp.write_text(text)
            result.written.append(path)
        result.text = text
    return result
