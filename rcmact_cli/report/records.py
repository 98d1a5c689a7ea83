"""The paper's tables from results records (workflow/Snakefile), the paper's values beside ours.

`record_tables(records)` turns the records of a results directory (core/records.py) into the
report's tables ({"name", "title", "columns", "rows"}, rendered by report/formats.py in every
format). Per rig profile:
  table1        Table I, one line per row and runtime pooled over seeds and scene sets, the
                paper's row beside it; `table1-seeds` the same per training seed
  comparisons   each pair of cells differing in row or runtime: do the pooled full-task intervals separate
  table2        Table II: the hold-out residual (fraction of the marker baseline, and mm) of the
                fiducial count, grasp deviation, success
  table3        Table III: the buffer (m, N): grasp deviation, latency, success
  chunk         Fig. 6: MSE, grasp deviation and latency against chunk, min-max normalised
  safety        the safety filter on and off: success, the trials that touched the retina, the
                least tool-retina clearance, the filter's interventions
  calibration   Fig. 3: each calibrated episode set's start offsets and hold-out residuals
  orderings     each ordering the paper claims (ORDERINGS): reproduced, reversed, not separable
                at our sample size, or not run, with the paper's own counts beside it
  failures      the failure modes of each deployed row, with the RCM drift of the mis-reaches
Counts read k/n [Wilson 95 % interval, in trials]. Offline means read mean [bootstrap 95 % over
episodes] for one seed; pooled over seeds, the mean of the seeds' means [their min, max].
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Iterable, Optional, Sequence

import numpy as np

from rcmact_cli.core.records import COUNTS, Record, success_count
from rcmact_cli.core.stats import intervals_separate

# The paper's numbers (rcm-act.tex), by experiment and the grid's row id (workflow/config/paper.yaml).
# Table I: grasp, reach, full task of 20; MSE, grasp deviation mm, grasping latency frames.
_ACT = {"grasp": 2, "reach": 5, "success": 0, "mse": 0.019876, "grasp_deviation_mm": 1.182,
        "grasping_latency_frames": 48.50}
PAPER: dict[str, dict[str, dict[str, Any]]] = {
    "table1": {
        "act": _ACT, "act-absolute": _ACT,
        "encoder": {"mse": 0.017307, "grasping_latency_frames": 102.00},
        "wo-resample": {"grasp": 3, "reach": 8, "success": 0, "mse": 0.022512,
                        "grasp_deviation_mm": 1.386, "grasping_latency_frames": 94.25},
        "rcm-act": {"grasp": 11, "reach": 15, "success": 11, "mse": 0.014988,
                    "grasp_deviation_mm": 0.686, "grasping_latency_frames": 17.50,
                    "completion": "18.6 (17.4–20.1)"},
    },
    # Table II: the residual in px, as a fraction of the marker baseline (82.4 px = 20.7 %).
    "table2": {
        "f1": {"median_px": 138.6, "p95_px": 271.4, "grasp_deviation_mm": 1.624, "success": 2},
        "f2": {"median_px": 76.3, "p95_px": 154.9, "grasp_deviation_mm": 0.987, "success": 5},
        "f3": {"median_px": 41.7, "p95_px": 82.4, "grasp_deviation_mm": 0.686, "success": 11},
    },
    "table3": {
        "m0.6-n3": {"grasp_deviation_mm": 0.842, "grasping_latency_frames": 31.25, "success": 7},
        "m0.8-n3": {"grasp_deviation_mm": 0.686, "grasping_latency_frames": 17.50, "success": 11},
        "m0.9-n3": {"grasp_deviation_mm": 0.913, "grasping_latency_frames": 14.75, "success": 6},
        "m0.8-n5": {"grasp_deviation_mm": 0.731, "grasping_latency_frames": 25.80, "success": 9},
    },
}
PAPER_TRIALS = 20
PAPER_BASELINE_PX = 82.4 / 0.207  # Sec. IV-B: the 95th percentile 82.4 px is 20.7 % of the baseline
OFFLINE = ("mse", "grasp_deviation_mm", "grasp_deviation_xy_mm", "grasp_deviation_z_mm",
           "grasping_latency_frames")
DIGITS = {"mse": 5, "grasping_latency_frames": 1}


# The orderings the paper states (Sec. IV), as (source, claim, experiment, better row, worse row,
# measure): a deployment count (higher is better) or an offline metric (lower is better).
ORDERINGS: tuple[tuple[str, str, str, str, str, str], ...] = (
    ("Table I", "RCM-ACT completes more than ACT", "table1", "rcm-act", "act", "success"),
    ("Table I", "RCM-ACT completes more than w/o Resample", "table1", "rcm-act", "wo-resample", "success"),
    ("Table I", "w/o Resample grasps more than ACT", "table1", "wo-resample", "act", "grasp"),
    ("Table I", "w/o Resample reaches more than ACT", "table1", "wo-resample", "act", "reach"),
    ("Table I", "RCM-ACT's grasp deviation below ACT's", "table1", "rcm-act", "act", "grasp_deviation_mm"),
    ("Table I", "RCM-ACT's grasp deviation below w/o Resample's", "table1", "rcm-act", "wo-resample",
     "grasp_deviation_mm"),
    ("Table I", "RCM-ACT's MSE below ACT's", "table1", "rcm-act", "act", "mse"),
    ("Table II", "2 fiducials complete more than 1", "table2", "f2", "f1", "success"),
    ("Table II", "3 fiducials complete more than 2", "table2", "f3", "f2", "success"),
    ("Table II", "2 fiducials' grasp deviation below 1's", "table2", "f2", "f1", "grasp_deviation_mm"),
    ("Table II", "3 fiducials' grasp deviation below 2's", "table2", "f3", "f2", "grasp_deviation_mm"),
    ("Table III", "(0.8, 3) completes more than (0.6, 3)", "table3", "m0.8-n3", "m0.6-n3", "success"),
    ("Table III", "(0.8, 3) completes more than (0.9, 3)", "table3", "m0.8-n3", "m0.9-n3", "success"),
    ("Table III", "(0.8, 3) completes more than (0.8, 5)", "table3", "m0.8-n3", "m0.8-n5", "success"),
    ("Table III", "m = 0.9's latency below m = 0.8's", "table3", "m0.9-n3", "m0.8-n3", "grasping_latency_frames"),
    ("Table III", "m = 0.8's latency below m = 0.6's", "table3", "m0.8-n3", "m0.6-n3", "grasping_latency_frames"),
    ("Fig. 6", "chunk 90's MSE below chunk 120's", "chunk", "c90", "c120", "mse"),
    ("Fig. 6", "chunk 90's MSE below chunk 150's", "chunk", "c90", "c150", "mse"),
    ("Fig. 6", "chunk 30's grasp deviation below chunk 90's", "chunk", "c30", "c90", "grasp_deviation_mm"),
)


# --- cells ---------------------------------------------------------------------------------
def count(c: Optional[dict[str, Any]]) -> Optional[str]:
    """k/n [Wilson 95 % interval in trials]."""
    if not c or not c.get("n"):
        return None
    lo, hi = c["ci95"]
    return f"{c['k']}/{c['n']} [{lo * c['n']:.1f}, {hi * c['n']:.1f}]"


def paper_count(k: Optional[int]) -> Optional[str]:
    return None if k is None else count(success_count(k, PAPER_TRIALS))


def _num(v: Optional[float], digits: int) -> str:
    return f"{v:.{digits}f}"


def mean_cell(metrics: Sequence[dict[str, Any]], name: str) -> Optional[str]:
    """One seed: mean [bootstrap 95 %]; several: mean of the seeds' means [min, max]."""
    ms = [m[name] for m in metrics if m.get(name) and m[name].get("mean") is not None]
    if not ms:
        return None
    d = DIGITS.get(name, 3)
    if len(ms) == 1:
        ci = ms[0].get("ci95")
        return _num(ms[0]["mean"], d) + (f" [{_num(ci[0], d)}, {_num(ci[1], d)}]" if ci else "")
    v = [m["mean"] for m in ms]
    return f"{_num(float(np.mean(v)), d)} [{_num(min(v), d)}, {_num(max(v), d)}]"


def seed_means(metrics: Sequence[dict[str, Any]], name: str) -> Optional[float]:
    v = [m[name]["mean"] for m in metrics if m.get(name) and m[name].get("mean") is not None]
    return float(np.mean(v)) if v else None


def paper_value(v: Any, name: str) -> Optional[str]:
    return None if v is None else _num(float(v), DIGITS.get(name, 3))


def completion(deps: Sequence[dict[str, Any]]) -> Optional[str]:
    """Median (IQR) over successes; pooled over cells, the median of the cells' medians."""
    ms = [d["completion_time_s"] for d in deps if (d.get("completion_time_s") or {}).get("median") is not None]
    if not ms:
        return None
    if len(ms) == 1:
        c = ms[0]
        return f"{c['median']:.1f} ({c['q1']:.1f}–{c['q3']:.1f})"
    return f"{float(np.median([c['median'] for c in ms])):.1f} (cell medians {min(c['median'] for c in ms):.1f}–" \
           f"{max(c['median'] for c in ms):.1f})"


# --- groups ---------------------------------------------------------------------------------
def _row_id(r: Record) -> str:
    return str(r.config.get("row", r.row))


def _runtime(r: Record) -> str:
    return str(r.config.get("runtime") or "offline")


def _deployed_as(r: Record) -> str:
    """The runtime a row is compared under: a runtime file that differs from its named preset only
    in the latent (the encoder row's `paper-encoder`) compares with that preset, because sampling
    the latent is the row's method, not its deployment setting."""
    content = (r.config.get("runtime_config") or {}).get("content") or {}
    rt = dict(content.get("runtime") or {})
    rt.pop("latent", None)
    if set(content) == {"runtime"} and set(rt) == {"name"} and not r.config.get("runtime_args"):
        return str(rt["name"])
    return _runtime(r)


def group(records: Iterable[Record], *keys) -> dict[tuple, list[Record]]:
    out: dict[tuple, list[Record]] = {}
    for r in records:
        out.setdefault(tuple(k(r) for k in keys), []).append(r)
    return out


def pooled(records: Sequence[Record]) -> dict[str, Any]:
    """Deployment counts summed over cells, with their Wilson interval."""
    dep = [r.metrics["deployment"] for r in records if "deployment" in r.metrics]
    return {k: success_count(sum(d[k]["k"] for d in dep), sum(d[k]["n"] for d in dep)) for k in COUNTS}


def offline_by_seed(records: Sequence[Record]) -> list[dict[str, Any]]:
    """One offline evaluation per training seed (the cells of a seed share its deployed run)."""
    seen: dict[Any, dict[str, Any]] = {}
    for r in sorted(records, key=lambda r: r.cell):
        if "offline" in r.metrics:
            seen.setdefault(r.config.get("seed"), r.metrics["offline"])
    return list(seen.values())


def _seeds(records: Sequence[Record]) -> str:
    return ", ".join(str(s) for s in sorted({r.config.get("seed") for r in records}, key=str))


def _scenes(records: Sequence[Record]) -> str:
    return ", ".join(str(s) for s in sorted({r.config.get("scenes") for r in records if r.config.get("scenes")}))


def _chunk(r: Record) -> int:
    from rcmact_cli.policy.configuration import PolicyConfig

    args = [str(a) for a in r.config.get("train_args", [])]
    return int(args[args.index("--chunk") + 1]) if "--chunk" in args else PolicyConfig().chunk


# --- tables ---------------------------------------------------------------------------------
def _table(name: str, rig: str, title: str, columns: list[str], rows: list[list[Any]]) -> dict[str, Any]:
    return {"name": f"{name}-{rig}", "title": f"{title} (rig: {rig})", "columns": columns, "rows": rows}


def _order(recs: Sequence[Record]) -> list[str]:
    """Row ids in the order their experiment lists them (the records' cell order otherwise)."""
    ids: list[str] = []
    for r in recs:
        if _row_id(r) not in ids:
            ids.append(_row_id(r))
    return ids


def table1(rig: str, recs: list[Record], exp: str = "table1") -> list[dict[str, Any]]:
    cols = ["Method", "runtime", "cells (seeds; scene sets)", "grasp", "reach", "full task",
            "completion s median (IQR)", "MSE", "grasp dev mm", "xy mm", "z mm", "latency frames"]
    by = group(recs, _row_id, _runtime)
    rows, seed_rows = [], []
    for rid in _order(recs):
        keys = [k for k in by if k[0] == rid]
        for k in keys:
            members = by[k]
            p, deps = pooled(members), [m.metrics["deployment"] for m in members if "deployment" in m.metrics]
            off = offline_by_seed(members)
            rows.append([members[0].row, k[1], f"{len(members)} ({_seeds(members)}; {_scenes(members)})",
                         *(count(p[c]) for c in COUNTS), completion(deps), *(mean_cell(off, m) for m in OFFLINE)])
            for seed, ms in sorted(group(members, lambda r: r.config.get("seed")).items(), key=str):
                sp = pooled(ms)
                seed_rows.append([members[0].row, k[1], seed[0], _scenes(ms), *(count(sp[c]) for c in COUNTS),
                                  *(mean_cell(offline_by_seed(ms), m) for m in OFFLINE)])
        ref = PAPER.get(exp, {}).get(rid) if exp == "table1" else None
        if ref:
            rows.append([f"paper: {members[0].row}", "paper (m 0.8, N 3)", "20 trials",
                         *(paper_count(ref.get(c)) for c in COUNTS), ref.get("completion"),
                         paper_value(ref.get("mse"), "mse"), paper_value(ref.get("grasp_deviation_mm"), ""),
                         None, None, paper_value(ref.get("grasping_latency_frames"), "grasping_latency_frames")])
    title = "Table I" if exp == "table1" else exp
    out = [_table(exp, rig, f"{title}: deployment pooled over seeds and scene sets, offline over seeds",
                  cols, rows),
           _table(f"{exp}-seeds", rig, f"{title} per training seed (deployment pooled over scene sets)",
                  ["Method", "runtime", "seed", "scene sets", "grasp", "reach", "full task", "MSE",
                   "grasp dev mm", "xy mm", "z mm", "latency frames"], seed_rows)]
    return out


def comparisons(rig: str, recs: list[Record]) -> Optional[dict[str, Any]]:
    """Every pair of deployed cells of an experiment that differ in one thing, the row or the
    runtime it is deployed under, pooled full task: do their Wilson intervals separate? In an
    experiment whose every row is deployed under one runtime of its own (Table III: the buffer is
    the row), the runtime is part of the row, and every two rows pair."""
    rows = []
    for (exp,), members in sorted(group(recs, lambda r: r.experiment).items()):
        by = {k: pooled(v) for k, v in group(members, lambda r: r.row, _deployed_as).items()
              if any("deployment" in r.metrics for r in v)}
        keys = list(by)
        own = len({k[0] for k in keys}) == len(keys) > 1 and len({k[1] for k in keys}) == len(keys)
        for i, a in enumerate(keys):
            for b in keys[i + 1:]:
                if (a[0] == b[0]) == (a[1] == b[1]) and not own:
                    continue
                sep = intervals_separate(by[a]["success"]["ci95"], by[b]["success"]["ci95"])
                rows.append([exp, a[0], a[1], count(by[a]["success"]), b[0], b[1], count(by[b]["success"]),
                             {True: "separate", False: "overlap: not separable at this sample size",
                              None: "no trials"}[sep]])
    if not rows:
        return None
    return _table("comparisons", rig, "Pairs of cells that differ in the row or the runtime: do the pooled "
                  "full-task 95 % intervals separate?",
                  ["experiment", "row A", "runtime A", "A full task", "row B", "runtime B", "B full task",
                   "intervals"], rows)


def table2(rig: str, recs: list[Record]) -> dict[str, Any]:
    rows = []
    for rid in _order(recs):
        members = [r for r in recs if _row_id(r) == rid]
        cal = next((r.metrics["calibration"] for r in members if "calibration" in r.metrics), None)
        n = str(cal["fiducials"]) if cal else None
        h = ((cal or {}).get("holdout") or {}).get(n) or {}
        p, off = pooled(members), offline_by_seed(members)
        ref = PAPER["table2"].get(rid, {})
        frac = (f"{h['median']:.3f} / {h['p95']:.3f}" if h.get("median") is not None else None)
        mm = (f"{h['median_mm']:.3f} / {h['p95_mm']:.3f}" if h.get("median_mm") is not None else None)
        paper = (f"{ref['median_px'] / PAPER_BASELINE_PX:.3f} / {ref['p95_px'] / PAPER_BASELINE_PX:.3f}"
                 if ref else None)
        rows.append([members[0].row, n, frac, paper, mm, mean_cell(off, "grasp_deviation_mm"),
                     paper_value(ref.get("grasp_deviation_mm"), ""), count(p["success"]),
                     paper_count(ref.get("success")), f"{len(members)} ({_seeds(members)})"])
    return _table("table2", rig, "Table II: fiducials for the per-episode realignment",
                  ["Method", "N_fid", "hold-out residual median / p95 (fraction of baseline)",
                   "paper's", "same, mm", "grasp dev mm", "paper's dev", "full task", "paper's full task",
                   "cells (seeds)"], rows)


def table3(rig: str, recs: list[Record]) -> dict[str, Any]:
    rows = []
    for rid in _order(recs):
        members = [r for r in recs if _row_id(r) == rid]
        p, off, ref = pooled(members), offline_by_seed(members), PAPER["table3"].get(rid, {})
        rows.append([members[0].row, mean_cell(off, "grasp_deviation_mm"),
                     paper_value(ref.get("grasp_deviation_mm"), ""),
                     mean_cell(off, "grasping_latency_frames"),
                     paper_value(ref.get("grasping_latency_frames"), "grasping_latency_frames"),
                     count(p["success"]), paper_count(ref.get("success")), f"{len(members)} ({_seeds(members)})"])
    return _table("table3", rig, "Table III: the action buffer (offline replay and deployment with the same m, N)",
                  ["buffer", "grasp dev mm", "paper's dev", "latency frames", "paper's latency", "full task",
                   "paper's full task", "cells (seeds)"], rows)


def chunk_series(recs: list[Record]) -> tuple[list[int], dict[str, list[Optional[float]]]]:
    """Chunk sizes and, per metric, the mean over seeds (the figure's input)."""
    by = group(recs, _chunk)
    chunks = sorted(c for (c,) in by)
    series = {m: [seed_means(offline_by_seed(by[(c,)]), m) for c in chunks]
              for m in ("mse", "grasp_deviation_mm", "grasping_latency_frames")}
    return chunks, series


def _normalise(v: list[Optional[float]]) -> list[Optional[float]]:
    x = [a for a in v if a is not None]
    if not x:
        return [None] * len(v)
    lo, hi = min(x), max(x)
    return [None if a is None else (round((a - lo) / (hi - lo), 3) if hi > lo else 0.0) for a in v]


def chunk_table(rig: str, recs: list[Record]) -> dict[str, Any]:
    chunks, series = chunk_series(recs)
    by = group(recs, _chunk)
    norm = {m: _normalise(v) for m, v in series.items()}
    rows = [[c, mean_cell(offline_by_seed(by[(c,)]), "mse"), mean_cell(offline_by_seed(by[(c,)]), "grasp_deviation_mm"),
             mean_cell(offline_by_seed(by[(c,)]), "grasping_latency_frames"),
             norm["mse"][i], norm["grasp_deviation_mm"][i], norm["grasping_latency_frames"][i],
             f"{len(by[(c,)])} ({_seeds(by[(c,)])})"] for i, c in enumerate(chunks)]
    return _table("chunk", rig, "Chunk size (paper Fig. 6): offline, and normalised to [0, 1] over the sweep",
                  ["chunk", "MSE", "grasp dev mm", "latency frames", "MSE norm", "grasp dev norm",
                   "latency norm", "cells (seeds)"], rows)


def distinct_trials(members: list[Record]) -> list[Record]:
    """One record per set of trials: a cell that two experiments share (Table I's and the safety
    experiment's filter-off cells are the same rollouts) is recorded twice from the same files."""
    seen, out = set(), []
    for r in members:
        key = tuple(sorted((i.get("path", ""), i.get("sha256", "")) for i in r.inputs)) or (r.experiment, r.cell)
        if key not in seen:
            seen.add(key)
            out.append(r)
    return out


def failures(rig: str, recs: list[Record]) -> Optional[dict[str, Any]]:
    rows = []
    for (row, rt), members in group(recs, lambda r: r.row, _runtime).items():
        fl = [r.metrics["failures"] for r in distinct_trials(members) if "failures" in r.metrics]
        if not fl:
            continue
        c = {}
        for f in fl:
            for k, v in f["counts"].items():
                c[k] = c.get(k, 0) + v
        n = sum(f["n_trials"] for f in fl)
        drift = sorted(d for f in fl for d in f.get("misreach_drift_mm", []))
        rows.append([row, rt, f"{n - c.get('success', 0)}/{n}", c.get("grasp_slippage", 0),
                     c.get("lateral_misreach", 0), c.get("post_grasp_drop", 0), c.get("other", 0),
                     " ".join(f"{d:.2f}" for d in drift) or None])
    if not rows:
        return None
    return _table("failures", rig, "Failure modes, summed over cells (paper: 9 failed: 5 slippage, 3 mis-reach "
                  "with drift > 0.2 mm, 1 drop)",
                  ["Method", "runtime", "failed", "slippage", "mis-reach", "drop", "other",
                   "mis-reach drift at closing mm"], rows)


def safety(rig: str, recs: list[Record]) -> dict[str, Any]:
    """One line per row and runtime, pooled over seeds and scene sets: full task and grasps, the
    trials with retina contact [Wilson 95 %], each trial's least clearance (median, and the least
    of all) and the filter's interventions per trial (the mean; none where it was off)."""
    rows = []
    for (rid, rt), members in group(recs, _row_id, _runtime).items():
        deps = [m.metrics["deployment"] for m in members if "retina_contact" in m.metrics.get("deployment", {})]
        if not deps:
            continue
        p = pooled(members)
        contact = success_count(sum(d["retina_contact"]["k"] for d in deps), sum(d["retina_contact"]["n"] for d in deps))
        clear = [c for d in deps for c in d["min_clearance_mm"] if c is not None]
        iv = [i for d in deps for i in d["interventions"] if i is not None]
        rows.append([members[0].row, rt, f"{len(members)} ({_seeds(members)}; {_scenes(members)})",
                     count(p["success"]), count(p["grasp"]), count(contact),
                     f"{np.median(clear):.3f} ({min(clear):.3f})" if clear else None,
                     f"{np.mean(iv):.1f}" if iv else None])
    return _table("safety", rig, "The safety filter: success, retina contact and clearance, pooled over cells",
                  ["Method", "runtime", "cells (seeds; scene sets)", "full task", "grasp",
                   "trials with retina contact", "least clearance mm: median (least)", "interventions / trial"],
                  rows)


def calibration(rig: str, recs: Sequence[Record]) -> Optional[dict[str, Any]]:
    """Fig. 3 from the records' training data: per calibrated episode set, the episode-start
    offsets (3a) and calibrate's hold-out residual with 1, 2 and 3 fiducials (3b, as a fraction of
    the marker baseline beside the paper's, and in mm). Each set once, by its calibration file."""
    seen: dict[str, dict[str, Any]] = {}
    for r in recs:
        cal = r.metrics.get("calibration")
        path = next((i["path"] for i in r.inputs if str(i["path"]).endswith("calibration.json")), None)
        if cal and path and path not in seen:
            seen[path] = cal
    rows = []
    for path, cal in sorted(seen.items()):
        spread = lambda m, d=3: f"{cal[m]['median']:.{d}f} / {cal[m]['p95']:.{d}f}"  # noqa: E731
        for n, h in sorted((cal.get("holdout") or {}).items()):
            if not h.get("episodes"):
                continue  # no held-out touch for this count (the ideal rig's three)
            rows.append([str(Path(path).parent.name), cal["fiducials"], cal["n_episodes"], spread("offset_mm"),
                         spread("offset_deg", 2), spread("fre_rms_mm"), n, f"{h['median']:.3f} / {h['p95']:.3f}",
                         f"{h['paper_median']:.3f} / {h['paper_p95']:.3f}", f"{h['median_mm']:.3f} / {h['p95_mm']:.3f}",
                         h["frames"]])
    if not rows:
        return None
    return _table("calibration", rig, "Fig. 3: the training episodes' start offsets (a) and hold-out residuals (b)",
                  ["episode set", "fiducials fitted", "episodes", "start offset mm median / p95",
                   "start offset deg median / p95", "FRE mm median / p95", "hold-out with N fiducials",
                   "residual median / p95 (fraction of baseline)", "paper's", "residual mm", "frames"], rows)


def _offline_interval(members: Sequence[Record], name: str) -> Optional[tuple[float, float, float]]:
    """(mean, lo, hi) of an offline metric: one seed's bootstrap interval; over seeds, the mean of
    the seeds' means and the envelope of their intervals."""
    ms = [m[name] for m in offline_by_seed(members) if (m.get(name) or {}).get("mean") is not None]
    if not ms:
        return None
    return (float(np.mean([m["mean"] for m in ms])), min(m["ci95"][0] for m in ms), max(m["ci95"][1] for m in ms))


def _verdict(better: Sequence[float], worse: Sequence[float], higher: bool) -> str:
    """better/worse: (point, lo, hi). Reproduced or reversed when the intervals separate."""
    if not intervals_separate(better[1:], worse[1:]):
        same_way = better[0] == worse[0] or (better[0] > worse[0]) == higher
        return "not separable at this sample size" + ("" if same_way else "; ours points the other way")
    return "reproduced" if (better[1] > worse[2]) == higher else "reversed"


def _count_point(c: dict[str, Any]) -> tuple[float, float, float]:
    return (c["k"] / c["n"], c["ci95"][0], c["ci95"][1])


def orderings(rig: str, recs: list[Record]) -> Optional[dict[str, Any]]:
    """Each ordering of ORDERINGS with our measure of both rows: deployment counts pooled per
    shared runtime (or each row's own, when the runtime is the row: Table III), offline metrics
    with their intervals. The paper's own counts come with their verdict at its 20 trials."""
    by_exp = group(recs, lambda r: r.experiment)
    if not any((exp,) in by_exp for _, _, exp, _, _, _ in ORDERINGS):
        return None
    rows = []
    for source, claim, exp, hi_id, lo_id, measure in ORDERINGS:
        members = by_exp.get((exp,), [])
        a = [r for r in members if _row_id(r) == hi_id]
        b = [r for r in members if _row_id(r) == lo_id]
        ref_a, ref_b = PAPER.get(exp, {}).get(hi_id, {}), PAPER.get(exp, {}).get(lo_id, {})
        if measure in COUNTS:
            pa, pb = ref_a.get(measure), ref_b.get(measure)
            paper = None
            if pa is not None and pb is not None:
                wa, wb = success_count(pa, PAPER_TRIALS), success_count(pb, PAPER_TRIALS)
                sep = intervals_separate(wa["ci95"], wb["ci95"])
                paper = f"{pa}/{PAPER_TRIALS} vs {pb}/{PAPER_TRIALS}: " + \
                    ("separate" if sep else "not separable at this sample size")
            da = group([r for r in a if "deployment" in r.metrics], _deployed_as)
            db = group([r for r in b if "deployment" in r.metrics], _deployed_as)
            shared = [k for k in da if k in db]
            pairs = ([(k[0], da[k], db[k]) for k in shared] if shared else
                     [("each row's own", sum(da.values(), []), sum(db.values(), []))] if da and db else [])
            if not pairs:
                rows.append([source, claim, measure, None, None, None, "not run", paper])
            for runtime, ra, rb in pairs:
                ca, cb = pooled(ra)[measure], pooled(rb)[measure]
                rows.append([source, claim, measure, runtime, count(ca), count(cb),
                             _verdict(_count_point(ca), _count_point(cb), True), paper])
        else:
            va, vb = _offline_interval(a, measure), _offline_interval(b, measure)
            pa, pb = ref_a.get(measure), ref_b.get(measure)
            paper = (f"{paper_value(pa, measure)} vs {paper_value(pb, measure)}: no interval given"
                     if pa is not None and pb is not None else None)
            d = DIGITS.get(measure, 3)
            fmt = (lambda v: f"{v[0]:.{d}f} [{v[1]:.{d}f}, {v[2]:.{d}f}]")
            if va and vb:
                rows.append([source, claim, measure, "offline", fmt(va), fmt(vb), _verdict(va, vb, False), paper])
            else:
                rows.append([source, claim, measure, "offline", None, None, "not run", paper])
    return _table("orderings", rig, "The paper's orderings: does the better row's 95 % interval lie "
                  "wholly on the better side of the other's?",
                  ["source", "the paper's claim", "measure", "runtime", "better row", "other row",
                   "ours", "paper's (its 20 trials)"], rows)


BUILDERS = {"table1": table1, "table2": table2, "table3": table3, "chunk": chunk_table, "safety": safety}


def record_tables(records: Sequence[Record]) -> list[dict[str, Any]]:
    """Every table of the records, per rig profile and experiment."""
    tables: list[dict[str, Any]] = []
    for (rig,), recs in sorted(group(records, lambda r: r.rig).items()):
        by_exp = group(recs, lambda r: r.experiment)
        for exp in [e for e in BUILDERS if (e,) in by_exp] + sorted(e for (e,) in by_exp if e not in BUILDERS):
            if exp in BUILDERS:
                out = BUILDERS[exp](rig, by_exp[(exp,)])
            else:  # an experiment of another grid: Table I's layout, without the paper's values
                out = table1(rig, by_exp[(exp,)], exp)
            tables += out if isinstance(out, list) else [out]
        for extra in (comparisons(rig, recs), orderings(rig, recs), calibration(rig, recs),
                      failures(rig, recs)):
            if extra:
                tables.append(extra)
    return tables
