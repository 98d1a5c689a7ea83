"""Where the chunk-start offset comes from: the demonstrations' targets against their states, and
the deployed policy's chunk starts on held-out episodes and on recorded closed-loop trials.

    .venv/bin/python benchmarks/chunk_offsets.py \\
        --run /work/grid/work/ideal/runs/rcm-act/s0/fold5 \\
        --rollouts /work/grid/work/ideal/rollouts/rcm-act/s0/paper-scenes{1000,2000,3000} \\
        --rollouts /work/grid/work/ideal/rollouts/rcm-act/s0/rcmact-scenes{1000,2000,3000}

The run's `config.json` names its calibrated episodes and the held-out split; the ingested
episodes (the 60 Hz proprio and command streams) and the raw recordings (the simulator's config:
the DART noise) are looked up beside them (`--ingested`, `--raw`; default: the `ingested/` and
`raw/` folders next to the episodes' folder).

Phases are the same for demonstrations and trials, from the simulator's truth (C0) and the
gripper state: before the gripper starts to close (state > 0.05) by the tip's height h above
the black ring's centre, `approach` h > 2.0 mm (hover height 2.5 mm above the floor), `descent`
0.45 < h <= 2.0, `near-grasp` h <= 0.45 (the last of the descent and the dwell before closing;
the grasp is at h = 0.15); then `closing` until the jaws stop (state > 0.3, rising less than
0.005 a row; about 0.67 on the wire), `transfer` (lift, carry, lower) until the state falls
below half of that, `release` after. Demonstrations take h from their target (the true tip
carries the DART push, and cutting phases on it would select rows by the push), trials from
the true tip.

Printed, in mm (C0), median [p10, p90] over frames:

1. Demonstrations, target(t) - state(t) on the 30 Hz grid, z and |xy|, with its exact split
   (the three terms sum to it) into
   * sync: the target is the command in force at t (the last 60 Hz sample at or before t),
     the state is interpolated at t;
   * DART: minus the expert's injected push (the recorded command is the clean intended path,
     the executed target and so the state carry the push; the push is regenerated from the
     episode's seed and checked against the 60 Hz streams);
   * controller: executed target minus state (the controller's 10 mm/s rate limit).
   The lag: the frame shift k (30 Hz) minimising the RMS of target(t) - state(t + k), with and
   without the DART push in the state; how far the target's z follows the state's z (the
   least-squares slope a regressor of the target would give the state input); the sync
   report's stamp statistics.
2. The deployed policy (`--runtime`, default paper: first executed entry at the first 15 Hz
   control tick after the 80 ms delay, entry 4 at 30 Hz) on held-out and training episodes
   replayed offline (every `--every` rows) and on the trials' recorded queries (every
   `--trial-every`-th 5 Hz query, the frames the policy had then): entry 0 and the executed
   entry minus the current pose, the demonstrations' own a(t + i) - q(t) at the same rows, the
   model's error against them, and how far the chunk follows the state input's z (the state's z
   moved by +-0.1 mm, the frames kept, on every `--probe-every`-th query); for the queries before
   closing, split into tool at rest and moving, also the slope of the chunk's start height on the
   pose's height across queries (frames and state both differ there), and the target each
   preset's buffer holds when all its chunks are that query's chunk (`held_targets`: the tool
   at rest, every query seeing the same scene): near 0, the tool stays. How faithful the trial
   replay is: each group's first trial run again through its runtime at the control rate, its
   targets against the recorded ones (the frames the policy had before the first recorded
   exposures are not in the file, so the first second can differ).

One CPU thread; about 4,900 queries and 2 x 1,200 probes with the defaults, about 1 min on the
grid's machine beside the running trainings.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import h5py
import numpy as np
import torch

from rcmact_cli.core import formats as F
from rcmact_cli.core.errors import InputError
from rcmact_cli.core.images import frames_encoding, read_frame
from rcmact_cli.policy.buffer import ActionBuffer, chunk_index
from rcmact_cli.policy.runtime import RUNTIMES, Policy
from rcmact_cli.sim.expert import ExpertConfig, dart_offsets
from rcmact_cli.stages.sync import interpolate_state, previous_index

PHASES = ("approach", "descent", "near-grasp", "closing", "transfer", "release")
H_HOVER, H_NEAR = 2.0, 0.45  # mm above the black ring's centre (module docstring)
XYZ = slice(0, 3)
CTRL_DT = 1 / 60.0  # the simulator's control period (s), the rate of proprio and command
LAGS = range(-3, 7)  # frame shifts k of the lag scan (30 Hz)
BATCH = 64
PROBE_MM = 0.1  # the state-z probe's step (mm)


def phase_labels(h: np.ndarray, grip: np.ndarray) -> np.ndarray:
    """Phase index (into PHASES) per row from the tip's height above the ring h (mm) and the
    gripper state (0 open .. 1 shut; it stops at about 0.67 on the wire)."""
    n = len(h)
    above = np.flatnonzero(grip > 0.05)
    start = int(above[0]) if len(above) else n
    step = np.diff(grip, append=grip[-1:])
    stopped = np.flatnonzero((grip[start:] > 0.3) & (step[start:] < 0.005))  # the jaws have stopped
    closed = start + int(stopped[0]) if len(stopped) else n
    opened = np.flatnonzero(grip[closed:] < 0.5 * grip[closed]) if closed < n else []
    reopen = closed + int(opened[0]) if len(opened) else n
    lab = np.full(n, 5)
    lab[:start] = np.where(h[:start] > H_HOVER, 0, np.where(h[:start] > H_NEAR, 1, 2))
    lab[start:closed], lab[closed:reopen] = 3, 4
    return lab


def height_above_ring(f: h5py.File, t_ns: np.ndarray, tip_z: np.ndarray | None = None) -> np.ndarray:
    """Height (mm, C0) above the black ring's centre (/truth) at times t_ns of `tip_z`, by default
    of the true tip. Demonstrations pass their target's z: the true tip carries the DART push,
    and phases cut on it would select rows by the push."""
    tt = f[f"{F.TRUTH}/t_ns"][()].astype(np.float64)
    t = t_ns.astype(np.float64)
    ring = np.interp(t, tt, f[f"{F.TRUTH}/rings/black/pos"][:, 2])
    return (np.interp(t, tt, f[f"{F.TRUTH}/tip"][:, 2]) if tip_z is None else tip_z) - ring


def q3(x: np.ndarray) -> tuple[float, float, float]:
    x = np.asarray(x, dtype=np.float64)
    if len(x) == 0:
        return (math.nan,) * 3
    return tuple(float(v) for v in np.percentile(x, [50, 10, 90]))


def cell(x: np.ndarray, signed: bool = True) -> str:
    m, lo, hi = q3(x)
    if math.isnan(m):
        return "-"
    fmt = "{:+.3f}" if signed else "{:.3f}"
    return f"{fmt.format(m)} [{fmt.format(lo)}, {fmt.format(hi)}]"


def table(title: str, header: list[str], rows: list[list[str]]) -> None:
    print(f"\n{title}\n")
    print("| " + " | ".join(header) + " |")
    print("|" + "---|" * len(header))
    for r in rows:
        print("| " + " | ".join(r) + " |")


def sibling(episodes: Path, given: Path | None, name: str) -> Path:
    return given if given is not None else episodes.parent / name


def raw_config(ingested: h5py.File, raw_dir: Path) -> dict:
    """The simulator's config of the raw recording an ingested episode came from."""
    src = Path(json.loads(F.attr_str(ingested.attrs[F.A_INPUTS]))[0]["path"])
    with F.open_h5(raw_dir / src.name) as raw:
        return json.loads(F.attr_str(raw.attrs[F.A_CONFIG]))


# --- 1. demonstrations ------------------------------------------------------------------------
def demo_terms(calibrated: Path, ingested_dir: Path, raw_dir: Path) -> dict[str, np.ndarray]:
    """One episode's grid rows: phase, total offset and its sync / DART / controller terms (C0, mm),
    the DART-free state, and the reconstruction check of the push at 60 Hz."""
    with F.open_h5(calibrated, [F.CALIBRATED_FORMAT]) as f:
        eid = F.episode_id(f)
        g = f[F.S_T_NS][()]
        q, a = f[F.S_QPOS][()], f[F.S_ACTION][()]
        a_robot = f[F.S_ROBOT_ACTION][()]
        R = f[f"{F.S_CALIB}/R"][()]
        h = height_above_ring(f, g, a[:, 2])
        lab = phase_labels(h, q[:, 4])
    with F.open_h5(ingested_dir / f"{eid}.h5") as f:
        tp, qp = f[f"{F.PROPRIO}/{F.T_NS}"][()], f[f"{F.PROPRIO}/{F.Q}"][()]
        tc, qc = f[f"{F.COMMAND}/{F.T_NS}"][()], f[f"{F.COMMAND}/{F.Q}"][()]
        seed = json.loads(F.attr_str(f[F.TRUTH].attrs["seed"]))
        t_true = f[f"{F.TRUTH}/t_ns"][()]
        sim = raw_config(f, raw_dir)
    noise = float(sim.get("dart_noise_mm", 0.0))
    if sim.get("dart_axes", "xyz") != "xyz" or sim.get("descent_lead_s", 0.0):
        raise InputError("recorded with DART on some axes or a descent lead: read it with this benchmark at "
                         "tag stall-tests", raw_dir, "dart_axes")
    expert = ExpertConfig(dart_noise_mm=noise)
    push = (dart_offsets(qc, CTRL_DT, expert, np.random.default_rng([*seed, 7]))
            if noise > 0 else np.zeros((len(qc), 3)))  # (N, 3) robot frame, as run_expert_episode adds it
    # The push is exact where the controller's rate limit did not clip the step.
    resid = np.abs(qp[:, XYZ] - qc[:, XYZ] - push).max(axis=1)
    executed = qc.copy()
    executed[:, XYZ] += push

    def at_grid(x):  # (N, 5) on the proprio stamps -> (T, 3) at the grid times, as sync interpolates the state
        return interpolate_state(tp, x, g)[:, XYZ]

    cmd_now, exec_now, state_now = at_grid(qc), at_grid(executed), at_grid(qp)
    if not np.allclose(a_robot[:, XYZ], qc[previous_index(tc, g), XYZ]):
        raise InputError("the action is not the command in force at the row (sync with /command)", calibrated,
                         F.S_ROBOT_ACTION)
    to_c0 = lambda v: v @ R  # noqa: E731 - a robot-frame difference in C0: R^T v, row form
    terms = {"sync": to_c0(qc[previous_index(tc, g), XYZ] - cmd_now), "DART": to_c0(cmd_now - exec_now),
             "controller": to_c0(exec_now - state_now)}
    total = a[:, XYZ] - q[:, XYZ]
    if not np.allclose(total, sum(terms.values()), atol=1e-9):
        raise InputError("the sync, DART and controller terms do not sum to action - qpos (another ingested "
                         "file?)", ingested_dir / f"{eid}.h5", F.PROPRIO)
    clean = q[:, XYZ] + terms["DART"] + terms["controller"]  # the state without the push and the rate limit
    before = np.flatnonzero(lab == 0)
    # The hover: where the descent starts from rest, the highest target in the 1.5 s before it leaves approach.
    h_hover = float(h[max(0, before[-1] - 45):before[-1] + 1].max()) if len(before) else math.nan
    return {"phase": lab, "total": total, **terms, "action": a[:, XYZ], "state": q[:, XYZ], "clean": clean,
            "exact": resid < 1e-6, "noise": noise, "h_hover": h_hover,
            "stamp_jitter_ms": (tp - t_true) / 1e6}


def follow_slope(eps: list[dict], key: str, phase: int) -> float:
    """Least-squares slope of the target's z on <key>'s z over the phase's rows of all episodes: the
    weight a regressor of the target gives the state's z (the data's counterpart of `z_follow`)."""
    a = np.concatenate([e["action"][e["phase"] == phase, 2] for e in eps])
    x = np.concatenate([e[key][e["phase"] == phase, 2] for e in eps])
    if len(a) < 2:
        return math.nan
    x = x - x.mean()
    return float(x @ (a - a.mean()) / (x @ x))


def lag_scan(eps: list[dict], key: str, phase: int) -> tuple[int, float, float]:
    """(k, RMS z, median z) of action(t) - <key>(t + k) over the phase's rows, k minimising the RMS z."""
    best = None
    for k in LAGS:
        d = []
        for e in eps:
            n = len(e["phase"])
            t = np.arange(max(0, -k), min(n, n - k))
            t = t[e["phase"][t] == phase]
            d.append(e["action"][t, 2] - e[key][t + k, 2])
        d = np.concatenate(d)
        if len(d) == 0:
            return (0, math.nan, math.nan)
        rms = float(np.sqrt(np.mean(d ** 2)))
        if best is None or rms < best[1]:
            best = (k, rms, float(np.median(d)))
    return best


def report_demos(eps: list[dict], sync_report: Path | None) -> None:
    noise = {e["noise"] for e in eps}
    exact = np.concatenate([e["exact"] for e in eps])
    print(f"\n{len(eps)} demonstrations, DART noise {sorted(noise)} mm; the regenerated push reproduces the "
          f"60 Hz state to 1e-6 mm on {exact.mean():.1%} of steps (the rest: steps the 10 mm/s limit clipped)")
    rows = []
    for p, name in enumerate(PHASES):
        sel = [e["phase"] == p for e in eps]
        n = int(sum(s.sum() for s in sel))
        line = [name, str(n)]
        for key in ("total", "sync", "DART", "controller"):
            v = np.concatenate([e[key][s] for e, s in zip(eps, sel)])
            line += [cell(v[:, 2]), cell(np.hypot(v[:, 0], v[:, 1]), signed=False)]
        rows.append(line)
    table("Demonstrations: target(t) - state(t) = sync + DART + controller (mm, C0; median [p10, p90])",
          ["phase", "rows", "total z", "total xy", "sync z", "sync xy", "DART z", "DART xy",
           "controller z", "controller xy"], rows)
    rows = []
    for p, name in enumerate(PHASES):
        k, rms, med = lag_scan(eps, "state", p)
        kc, rmsc, medc = lag_scan(eps, "clean", p)
        z0 = np.concatenate([e["total"][e["phase"] == p, 2] for e in eps])
        if len(z0) == 0:
            continue
        rows.append([name, f"{np.sqrt(np.mean(z0 ** 2)):.3f}", f"{k:+d}", f"{rms:.3f}", f"{med:+.4f}",
                     f"{kc:+d}", f"{rmsc:.4f}", f"{medc:+.4f}", f"{follow_slope(eps, 'state', p):.2f}",
                     f"{follow_slope(eps, 'clean', p):.2f}"])
    table("Lag: the shift k (30 Hz frames) minimising RMS z of target(t) - state(t + k); how far the target's z "
          "follows the state's (least-squares slope over the phase's rows)",
          ["phase", "RMS z at k=0", "k (state)", "RMS z", "median z", "k (state without push)", "RMS z",
           "median z", "target z follows state z", "follows push-free state z"], rows)
    hover = [e["h_hover"] for e in eps if not math.isnan(e["h_hover"])]
    print(f"\nthe target's height above the ring where the descent starts (the hover): median {np.median(hover):.3f} mm "
          f"[{np.percentile(hover, 10):.3f}, {np.percentile(hover, 90):.3f}] over {len(hover)} episodes")
    tot = np.concatenate([e["total"] for e in eps])
    on = np.linalg.norm(np.concatenate([e["DART"] for e in eps]), axis=1) > 1e-3
    for name, sel in (("a push (|push| > 0.001 mm)", on), ("no push", ~on)):
        print(f"rows with {name}: {sel.sum()}, target - state z {cell(tot[sel, 2])}, "
              f"|xy| {cell(np.hypot(*tot[sel, :2].T), signed=False)}")
    jit = np.concatenate([e["stamp_jitter_ms"] for e in eps])
    print(f"\nproprio stamps minus true times: sd {jit.std():.2f} ms, |p95| {np.percentile(np.abs(jit), 95):.2f} ms")
    if sync_report is not None and sync_report.exists():
        rep = json.loads(sync_report.read_text())
        per = [v for v in rep["episodes"].values()] if isinstance(rep.get("episodes"), dict) else rep["episodes"]
        te = {c: [r["time_error_ms"][c]["p50"] for r in per] for c in ("left", "right", "left-right")}
        off = [r["stream_offsets"]["left_minus_right_ms"] for r in per]
        print(f"sync report ({sync_report}): per-episode median |frame - row| {np.median(te['left']):.2f} ms "
              f"(left), {np.median(te['right']):.2f} ms (right), |left - right| {np.median(te['left-right']):.2f} "
              f"ms; left - right stream offset median {np.median(off):+.2f} ms over {len(per)} episodes")


# --- 2. the policy ----------------------------------------------------------------------------
def held_targets(chunks: np.ndarray, rate_hz: float) -> dict[str, np.ndarray]:
    """Per runtime preset, the target (B, 3) its buffer sends over one query period when every chunk
    in it is the same chunk (B, K, 3) relative to the pose (the tool at rest, each 5 Hz query seeing
    the same scene): the mean of the buffer's action at the control ticks between the newest
    chunk's becoming usable and the next one's. Zero means the tool stays where it is."""
    out = {}
    for name, rt in sorted(RUNTIMES.items()):
        period = 1.0 / rt.query_hz
        ticks = np.arange(0.0, period * (rt.n_chunks + 2), 1.0 / rt.control_hz)
        delay = rt.inference_delay_ms / 1000.0
        use = ticks[(ticks + 1e-9 >= delay) & (ticks < period + delay - 1e-9)]  # newest chunk is the one at 0
        held = np.empty((len(chunks), 3))
        for j, c in enumerate(chunks):
            buf = ActionBuffer(rate_hz, rt.n_chunks, rt.weighting, rt.m, 0.01, delay)
            for k in range(rt.n_chunks + 1, -1, -1):  # the same chunk queried at -k periods, oldest first
                buf.add(c, -k * period)
            held[j] = np.mean([buf.action(t) for t in use], axis=0)
        out[name] = held
    return out


def executed_entry(policy: Policy) -> int:
    """The first chunk entry the runtime sends: at the first control tick after the inference delay."""
    rt = policy.runtime
    ticks = math.ceil(rt.inference_delay_ms / 1000.0 * rt.control_hz - 1e-9)
    return chunk_index(ticks / rt.control_hz, 0.0, policy.rate_hz)


def predict(policy: Policy, q_c0: np.ndarray, images: dict[str, np.ndarray]) -> np.ndarray:
    out = [policy.predict_chunk(q_c0[i:i + BATCH], {c: v[i:i + BATCH] for c, v in images.items()})
           for i in range(0, len(q_c0), BATCH)]
    return np.concatenate(out)  # (B, K, 5) C0


def z_follow(policy: Policy, q_c0: np.ndarray, images: dict[str, np.ndarray], entry: int,
             probe_every: int) -> np.ndarray:
    """How far the chunk follows the state input's z, d(entry z)/d(state z), at every `probe_every`-th
    query (NaN elsewhere): the state's z moved by +-PROBE_MM, the frames kept. 1: the chunk starts
    from the pose it is given; 0: at a height of its own, whatever pose it is given. (K = 2: entry 0
    and the executed entry.)"""
    out = np.full((len(q_c0), 2), np.nan)
    if probe_every <= 0:
        return out
    sel = np.arange(0, len(q_c0), probe_every)
    if len(sel) == 0:
        return out
    ims = {c: v[sel] for c, v in images.items()}
    up, down = q_c0[sel].copy(), q_c0[sel].copy()
    up[:, 2] += PROBE_MM
    down[:, 2] -= PROBE_MM
    d = (predict(policy, up, ims) - predict(policy, down, ims))[:, [0, entry], 2] / (2 * PROBE_MM)  # (n, 2)
    out[sel] = d
    return out


def replay_offline(policy: Policy, path: Path, every: int, entry: int, probe_every: int) -> dict[str, np.ndarray]:
    """Chunks from an episode's rows 0, every, 2*every, ...: offsets from the state and the data's own."""
    with F.open_h5(path, [F.CALIBRATED_FORMAT]) as f:
        g = f[F.S_T_NS][()]
        q, a = f[F.S_QPOS][()], f[F.S_ACTION][()]
        h = height_above_ring(f, g, a[:, 2])
        lab = phase_labels(h, q[:, 4])
        rows = np.arange(0, len(q) - entry, every)
        images = {c: f[F.image_key(c)][rows] for c in policy.cameras}
    pred = predict(policy, q[rows], images)
    # The target's speed over 0.2 s (the state carries the push).
    w = round(0.1 * policy.rate_hz)
    speed = np.linalg.norm(a[np.minimum(rows + w, len(a) - 1), XYZ] - a[np.maximum(rows - w, 0), XYZ],
                           axis=1) * policy.rate_hz / (2 * w)
    return {"phase": lab[rows], "h": h[rows], "speed": speed,
            "follow": z_follow(policy, q[rows], images, entry, probe_every),
            "b0": pred[:, 0, XYZ] - q[rows, XYZ], "b": pred[:, entry, XYZ] - q[rows, XYZ],
            **{f"held_{k}": v for k, v in held_targets(pred[..., XYZ] - q[rows, None, XYZ], policy.rate_hz).items()},
            "data0": a[rows, XYZ] - q[rows, XYZ], "data": a[rows + entry, XYZ] - q[rows, XYZ]}


def frames_then(f: h5py.File, cameras: tuple[str, ...], t_ns: np.ndarray) -> dict[str, np.ndarray]:
    """Each camera's frame (B, H, W, 3) that a policy had at times t_ns of a trial: the last one
    exposed by then (the ideal rig has no camera latency; a stamp's 1.5 ms jitter can move one
    frame across)."""
    out = {}
    for c in cameras:
        ds = f[F.camera_key(c, F.FRAMES)]
        enc = frames_encoding(ds)
        idx = np.maximum(np.searchsorted(f[F.camera_key(c, F.T_NS)][()], t_ns, side="right") - 1, 0)
        out[c] = np.stack([read_frame(ds, int(i), enc) for i in idx])
    return out


def replay_fidelity(checkpoint: Path, path: Path, runtime: str, seconds: float = 20.0) -> np.ndarray:
    """The trial's runtime run again over its recorded states and frames at the control rate: the
    largest |x, y, z| difference (mm, robot frame) from the target it recorded, per control tick."""
    rt = RUNTIMES[runtime]
    policy = Policy.load(checkpoint, rt)
    every = round(1 / (CTRL_DT * rt.control_hz))
    with F.open_h5(path, [F.RAW_FORMAT]) as f:
        q, sent = f[f"{F.PROPRIO}/{F.Q}"][()], f[f"{F.COMMAND}/{F.Q}"][()]
        tt = f[f"{F.TRUTH}/t_ns"][()]
        cal = json.loads(F.attr_str(f[F.TRUTH].attrs["calibration"]))
        ticks = np.arange(0, min(len(q) - 1, round(seconds / CTRL_DT)), every)
        images = frames_then(f, policy.cameras, tt[ticks])
    policy.reset((np.asarray(cal["R"]), np.asarray(cal["d"])))
    # Record k + 1 holds the target sent after observation k (stages/rollout.py).
    return np.array([np.abs(policy.act({"qpos": q[k], "images": {c: v[j] for c, v in images.items()}},
                                       k * CTRL_DT)[XYZ] - sent[k + 1, XYZ]).max() for j, k in enumerate(ticks)])


def replay_trial(policy: Policy, path: Path, every: int, entry: int, probe_every: int) -> dict[str, np.ndarray]:
    """Chunks from a trial's recorded 5 Hz queries (every `every`-th): state, frames then, its calibration."""
    rt = policy.runtime
    with F.open_h5(path, [F.RAW_FORMAT]) as f:
        q = f[f"{F.PROPRIO}/{F.Q}"][()]
        tt = f[f"{F.TRUTH}/t_ns"][()]
        cal = json.loads(F.attr_str(f[F.TRUTH].attrs["calibration"]))
        steps = round(1 / (CTRL_DT * rt.query_hz))  # control steps between queries
        rows = np.arange(0, len(q) - 1, steps * every)
        h = height_above_ring(f, tt)
        lab = phase_labels(h, q[:, 4])[rows]
        images = frames_then(f, policy.cameras, tt[rows])
    policy.reset((np.asarray(cal["R"]), np.asarray(cal["d"])))
    q_c0 = policy.to_c0(q[rows])
    pred = predict(policy, q_c0, images)
    speed = np.linalg.norm(q[np.minimum(rows + 6, len(q) - 1), XYZ] - q[np.maximum(rows - 6, 0), XYZ],
                           axis=1) / (12 * CTRL_DT)  # the state's, over 0.2 s
    return {"phase": lab, "h": h[rows], "speed": speed, "follow": z_follow(policy, q_c0, images, entry, probe_every),
            "b0": pred[:, 0, XYZ] - q_c0[:, XYZ], "b": pred[:, entry, XYZ] - q_c0[:, XYZ],
            **{f"held_{k}": v for k, v in held_targets(pred[..., XYZ] - q_c0[:, None, XYZ], policy.rate_hz).items()}}


def across_slope(h: np.ndarray, b0_z: np.ndarray) -> float:
    """Least-squares slope of the chunk's start height (h + b0) on the pose's height h across queries:
    the state input and the frames both move, unlike `z_follow`'s probe."""
    if len(h) < 3 or np.ptp(h) < 1e-6:
        return math.nan
    x = h - h.mean()
    return float(x @ (h + b0_z - (h + b0_z).mean()) / (x @ x))


def follow_cell(f: np.ndarray) -> str:
    """Median d(entry z)/d(state z) of entry 0 and the executed entry over the probed queries."""
    f = f[~np.isnan(f[:, 0])]
    return "-" if len(f) == 0 else f"{np.median(f[:, 0]):.2f}, {np.median(f[:, 1]):.2f} (n {len(f)})"


def report_policy(sources: list[tuple[str, list[dict]]], entry: int) -> None:
    rows = []
    for name, reps in sources:
        for p, ph in enumerate(PHASES):
            sel = [r["phase"] == p for r in reps]
            n = int(sum(s.sum() for s in sel))
            if n == 0:
                continue
            cat = lambda k: np.concatenate([r[k][s] for r, s in zip(reps, sel)])  # noqa: E731
            b0, b = cat("b0"), cat("b")
            line = [name, ph, str(n), f"{np.median(cat('h')):.2f}", cell(b0[:, 2]), cell(b[:, 2]),
                    cell(np.hypot(*b[:, :2].T), signed=False), follow_cell(cat("follow"))]
            if "data" in reps[0]:
                d0, d = cat("data0"), cat("data")
                line += [cell(d0[:, 2]), cell(d[:, 2]), cell(b[:, 2] - d[:, 2]),
                         cell(np.hypot(*(b - d)[:, :2].T), signed=False)]
            else:
                line += ["-"] * 4
            rows.append(line)
    table(f"The policy's chunk starts minus the current pose (mm, C0; median [p10, p90]); executed entry {entry}",
          ["source", "phase", "queries", "h", "entry 0 z", f"entry {entry} z", f"entry {entry} xy",
           "follows state z (entry 0, " f"{entry})", "data a(t)-q(t) z",
           f"data a(t+{entry})-q(t) z", "model - data z", "model - data xy"], rows)


def report_rest(sources: list[tuple[str, list[dict]]], entry: int) -> None:
    """Queries before closing with the tool at rest (trials: the state's speed; demonstrations: the
    target's, as the state carries the push) below 0.05 mm/s, or moving: the stall."""
    rows = []
    for name, reps in sources:
        for p in (0, 1, 2):
            for rest in (True, False):
                sel = [(r["phase"] == p) & ((r["speed"] < 0.05) == rest) for r in reps]
                n = int(sum(s.sum() for s in sel))
                if n == 0:
                    continue
                cat = lambda k: np.concatenate([r[k][s] for r, s in zip(reps, sel)])  # noqa: E731
                b0, b = cat("b0"), cat("b")
                rows.append([name, PHASES[p], "at rest" if rest else "moving", str(n), cell(cat("h"), signed=False),
                             cell(b0[:, 2]), cell(b[:, 2]), cell(np.hypot(*b[:, :2].T), signed=False),
                             follow_cell(cat("follow")), f"{across_slope(cat('h'), cat('b0')[:, 2]):.2f}",
                             *[cell(cat(f"held_{k}")[:, 2]) for k in sorted(RUNTIMES)],
                             cell(cat("data0")[:, 2]) if "data0" in reps[0] else "-"])
    table("Before closing, at rest (tip speed < 0.05 mm/s over 0.2 s; demonstrations: the target's) or moving",
          ["source", "phase", "tool", "queries", "h", "entry 0 z", f"entry {entry} z", f"entry {entry} xy",
           f"follows state z (entry 0, {entry})", "entry 0 height on pose height",
           *[f"held target z, {k} buffer" for k in sorted(RUNTIMES)], "data a(t)-q(t) z"], rows)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", type=Path, required=True, help="Run directory (config.json, checkpoints/best.pt).")
    ap.add_argument("--checkpoint", default="best.pt")
    ap.add_argument("--episodes", type=Path, default=None, help="Calibrated episodes (default: the run's).")
    ap.add_argument("--ingested", type=Path, default=None)
    ap.add_argument("--raw", type=Path, default=None)
    ap.add_argument("--rollouts", type=Path, nargs="+", action="append", default=[],
                    help="Rollout folders of one runtime (repeat the option for another runtime).")
    ap.add_argument("--runtime", default="paper", choices=sorted(RUNTIMES))
    ap.add_argument("--every", type=int, default=6, help="Offline: a query every N rows (6 = 5 Hz at 30 Hz).")
    ap.add_argument("--train-episodes", type=int, default=6, help="Training episodes replayed offline too.")
    ap.add_argument("--trial-every", type=int, default=4, help="Trials: every N-th recorded 5 Hz query.")
    ap.add_argument("--probe-every", type=int, default=4, help="The state-z probe on every N-th query (0: off).")
    args = ap.parse_args()
    torch.set_num_threads(1)
    t_start = time.perf_counter()
    cfg = json.loads((args.run / "config.json").read_text())
    split = cfg["split"]
    episodes = args.episodes or Path(cfg["config"]["episodes"])
    if not episodes.is_absolute() and not episodes.exists():
        episodes = Path(split["test_paths"][0]).parent
    ingested, raw = sibling(episodes, args.ingested, "ingested"), sibling(episodes, args.raw, "raw")
    files = sorted(episodes.glob("*.h5"))
    eps = [demo_terms(p, ingested, raw) for p in files]
    synced = json.loads(F.attr_str(h5py.File(files[0], "r").attrs[F.A_INPUTS]))[0]["path"]
    report_demos(eps, episodes.parent / Path(synced).parent.name / "sync_report.json")

    policy = Policy.load(args.run / "checkpoints" / args.checkpoint, RUNTIMES[args.runtime])
    entry = executed_entry(policy)
    by_id = {p.stem: p for p in files}
    test = [by_id[e] for e in split["test"]]
    train = [by_id[e] for e in split["train"][: args.train_episodes]]
    sources = [(f"{what} ({len(paths)})", [replay_offline(policy, p, args.every, entry, args.probe_every)
                                            for p in paths]) for what, paths in (("held-out", test), ("training", train))]
    for group in args.rollouts:
        index = [json.loads((d / "rollouts.json").read_text()) for d in group]
        trials = [(d / t["file"], t["outcome"].get("cause")) for d, ix in zip(group, index) for t in ix["trials"]
                  if t["file"]]
        reps = [replay_trial(policy, p, args.trial_every, entry, args.probe_every) for p, _ in trials]
        runtime = index[0]["runtime"]
        if runtime in RUNTIMES:
            err = replay_fidelity(args.run / "checkpoints" / args.checkpoint, trials[0][0], runtime)
            late = err[round(RUNTIMES[runtime].control_hz):]  # the frames of the first second are not all recorded
            print(f"{runtime} runtime run again over {trials[0][0]}'s first 20 s of recorded states and frames: "
                  f"its targets equal the recorded ones to 1e-4 mm at {(err < 1e-4).mean():.0%} of "
                  f"{len(err)} control ticks, max {err.max():.4f} mm, after the first second {late.max():.4f} mm")
        sources.append((f"{runtime} trials ({len(reps)})", reps))
        stalled = [r for r, (_, cause) in zip(reps, trials) if cause == "no_closure"]
        if stalled:
            sources.append((f"{runtime} no_closure ({len(stalled)})", stalled))
    report_policy(sources, entry)
    report_rest(sources, entry)
    n_q = sum(len(r["phase"]) for name, reps in sources if "no_closure" not in name for r in reps)
    print(f"\n{n_q} policy queries ({args.runtime} runtime's executed entry), {time.perf_counter() - t_start:.0f} s")


if __name__ == "__main__":
    main()
