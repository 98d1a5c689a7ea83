"""The report's matplotlib figures (Agg backend, imported only when a figure is drawn).

Each function takes plain arrays, writes one PNG atomically and returns its path, so the
figures are reproducible from the report JSON's numbers.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import numpy as np

from rcmact_cli.core import formats as F


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> Path:
    with F.atomic_path(path) as tmp:
        # metadata None: no timestamp or version in the file, so reruns give identical bytes
        fig.savefig(tmp, format="png", dpi=120, bbox_inches="tight", metadata={"Software": None})
    _plt().close(fig)
    return path


def covariance_ellipse(points: np.ndarray, n_std: float = 2.0) -> tuple[float, float, float]:
    """(width, height, angle deg) of the n_std covariance ellipse of (n, 2) points."""
    cov = np.cov(points.T) if len(points) > 1 else np.zeros((2, 2))
    vals, vecs = np.linalg.eigh(cov)
    vals = np.clip(vals, 0, None)
    angle = float(np.degrees(np.arctan2(vecs[1, 1], vecs[0, 1])))
    return 2 * n_std * float(np.sqrt(vals[1])), 2 * n_std * float(np.sqrt(vals[0])), angle


def frame_offsets(path: Path, groups: dict[str, dict[str, Sequence[float]]]) -> Path:
    """Episode-start frame offsets, |d| (mm) against rotation angle (deg), one colour per run group."""
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.6))
    for name, g in groups.items():
        axes[0].scatter(g["offset_mm"], g["offset_deg"], s=18, label=name)
        d = np.asarray(g["d"], float).reshape(-1, 3)
        axes[1].scatter(d[:, 0] - d[:, 0].mean(), d[:, 1] - d[:, 1].mean(), s=18, label=name)
    axes[0].set_xlabel("|d| (mm)")
    axes[0].set_ylabel("rotation angle (deg)")
    axes[0].set_title("(a) episode-start frame offsets")
    axes[1].set_xlabel("d_x - mean (mm)")
    axes[1].set_ylabel("d_y - mean (mm)")
    axes[1].set_title("translation after centring")
    axes[1].set_aspect("equal", adjustable="datalim")
    for ax in axes:
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    return _save(fig, path)


def fiducial_residuals(path: Path, fre_mm: Sequence[float], loo_mm: Sequence[float]) -> Path:
    """Distribution of per-fiducial fit residuals (FRE) and leave-one-out prediction errors (mm)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5, 3.6))
    data, labels = [], []
    if len(fre_mm):
        data.append(np.asarray(fre_mm) * 1000)
        labels.append(f"fit residual (n={len(fre_mm)})")
    if len(loo_mm):
        data.append(np.asarray(loo_mm) * 1000)
        labels.append(f"leave-one-out (n={len(loo_mm)})")
    for d, lab in zip(data, labels):
        ax.hist(d, bins=20, alpha=0.6, label=f"{lab}: median {np.median(d):.1f}, p95 "
                                             f"{np.percentile(d, 95):.1f} um")
    ax.set_xlabel("residual (um)")
    ax.set_ylabel("fiducials")
    ax.set_title("(b) fiducial residuals after realignment")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    return _save(fig, path)


def grasp_keyframes(path: Path, points: np.ndarray) -> Path:
    """Expert grasp keyframes (n, 3) in C0: planar offsets with 1 and 2 sigma ellipses, depth offsets."""
    from matplotlib.patches import Ellipse

    plt = _plt()
    off = points - points.mean(0)  # (n, 3)
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.8), gridspec_kw={"width_ratios": [1.4, 1]})
    ax = axes[0]
    ax.scatter(off[:, 0], off[:, 1], s=16, color="k")
    for k, ls in ((1, "-"), (2, "--")):
        w, h, a = covariance_ellipse(off[:, :2], k)
        ax.add_patch(Ellipse((0, 0), w, h, angle=a, fill=False, ls=ls, color="tab:red",
                             label=f"{k} sigma"))
    w2 = covariance_ellipse(off[:, :2], 2)[0]
    lim = max(1e-3, float(np.abs(off[:, :2]).max()), w2 / 2) * 1.15
    ax.set_xlim(-lim, lim)
    ax.set_ylim(-lim, lim)
    ax.set_aspect("equal")
    ax.set_xlabel("x offset (mm)")
    ax.set_ylabel("y offset (mm)")
    ax.set_title(f"planar grasp keyframe offsets (n={len(off)})")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    ax = axes[1]
    ax.boxplot(off[:, 2], widths=0.4)
    ax.scatter(np.ones(len(off)) + np.linspace(-0.08, 0.08, len(off)), off[:, 2], s=12, color="k")
    ax.set_xticks([1], ["grasp"])
    ax.set_ylabel("z offset (mm)")
    ax.set_title("depth offsets")
    ax.grid(alpha=0.3)
    return _save(fig, path)


def chunk_sensitivity(path: Path, chunks: Sequence[int], metrics: dict[str, Sequence[Any]]) -> Path:
    """Metrics normalised to [0, 1] (min-max over the runs) against chunk size."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.5, 3.6))
    order = np.argsort(chunks)
    x = np.asarray(chunks)[order]
    for name, vals in metrics.items():
        v = np.array([np.nan if vals[i] is None else float(vals[i]) for i in order])
        if np.isfinite(v).sum() < 1:
            continue
        lo, hi = np.nanmin(v), np.nanmax(v)
        ax.plot(x, (v - lo) / (hi - lo) if hi > lo else np.zeros_like(v), marker="o", label=name)
    ax.set_xlabel("chunk size")
    ax.set_ylabel("normalised value")
    ax.set_ylim(-0.05, 1.05)
    ax.set_title("chunk-size sensitivity")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    return _save(fig, path)


def online_transform(path: Path, trials: dict[str, dict[str, Any]]) -> Path:
    """Online re-calibration against the truth: the first trial's translation d, estimated and
    true, per axis (top), and every trial's tip-position error, the online estimate's and the
    episode-start fit's, with the estimate's own sigma (bottom). `trials`: label -> series of
    policy/online.summary."""
    plt = _plt()
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(6.0, 5.6), sharex=True)
    first = next(iter(trials.values()))
    t = np.asarray(first["t_s"])
    d, d_true = np.asarray(first["d"]), np.asarray(first["d_true"])  # (n, 3) mm
    for k, axis in enumerate("xyz"):
        line, = top.plot(t, d[:, k] - d_true[0, k], label=f"d{axis} estimate")
        top.plot(t, d_true[:, k] - d_true[0, k], ls="--", color=line.get_color(), label=f"d{axis} truth")
    top.set_ylabel("d - d_true(0) (mm)")
    top.set_title(f"online estimate vs truth ({next(iter(trials))})")
    top.legend(fontsize=6, ncol=3)
    top.grid(alpha=0.3)
    for i, (label, s) in enumerate(trials.items()):
        colour = f"C{i % 10}"
        bottom.plot(s["t_s"], s["error_mm"], color=colour, lw=1, label=f"{label} online" if i < 6 else None)
        bottom.plot(s["t_s"], s["start_error_mm"], color=colour, lw=1, ls=":",
                    label=f"{label} start fit" if i < 6 else None)
        if i == 0:
            bottom.fill_between(s["t_s"], 0, s["sigma_mm"], color=colour, alpha=0.15, label=f"{label} sigma")
    bottom.set_xlabel("time in trial (s)")
    bottom.set_ylabel("tip-position error (mm)")
    bottom.legend(fontsize=6, ncol=2)
    bottom.grid(alpha=0.3)
    return _save(fig, path)
