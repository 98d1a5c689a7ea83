"""The action buffer: temporal ensembling of overlapping action chunks, indexed by time.

A chunk predicted from the observation at time t_q holds the actions for times
t_q, t_q + 1/rate_hz, ...: the action for time t is entry round((t - t_q) * rate_hz).
The buffer keeps the last `n_chunks` usable chunks (FIFO; a chunk becomes usable
`delay_s` after its query, modelling inference latency) and executes

    a_t = sum_i w_i B[t][i] / sum_i w_i        over the chunks that cover t,

with one of three weightings:

* "exp"  (paper Sec. III-D, m = 0.8, N = 3): w_i = m^i, i = 0 the most recent chunk.
* "act"  (original ACT `--temporal_agg`): w_i = exp(-k i), i = 0 the *oldest* chunk, so with
         k = 0.01 > 0 older predictions weigh slightly more (act.md section 2).
* "none" the most recent chunk only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

WEIGHTINGS = ("exp", "act", "none")


def chunk_index(t: float, t_q: float, rate_hz: float) -> int:
    """Entry of a chunk queried at t_q that holds the action for time t (round half up)."""
    return int(math.floor((t - t_q) * rate_hz + 0.5))


def ensemble_weights(n: int, weighting: str, m: float = 0.8, k: float = 0.01) -> np.ndarray:
    """Normalised weights of n chunks ordered most recent first."""
    if weighting == "none":
        w = np.zeros(n)
        w[0] = 1.0
    elif weighting == "exp":
        w = m ** np.arange(n, dtype=np.float64)
    elif weighting == "act":
        w = np.exp(-k * np.arange(n, dtype=np.float64))[::-1]  # ACT's i = 0 is the oldest
    else:
        raise ValueError(f"weighting must be one of {WEIGHTINGS}, got {weighting!r}")
    return w / w.sum()


@dataclass
class _Chunk:
    t_q: float  # query time (s)
    actions: np.ndarray  # (K, A)


class ActionBuffer:
    """FIFO of predicted chunks; `action(t)` returns the ensembled action for time t."""

    def __init__(self, rate_hz: float, n_chunks: int = 3, weighting: str = "exp", m: float = 0.8,
                 k: float = 0.01, delay_s: float = 0.0):
        if weighting not in WEIGHTINGS:
            raise ValueError(f"weighting must be one of {WEIGHTINGS}, got {weighting!r}")
        if rate_hz <= 0 or n_chunks < 1 or delay_s < 0 or not 0 < m:
            raise ValueError("need rate_hz > 0, n_chunks >= 1, delay_s >= 0, m > 0")
        self.rate_hz, self.n_chunks, self.weighting = rate_hz, n_chunks, weighting
        self.m, self.k, self.delay_s = m, k, delay_s
        self.chunks: list[_Chunk] = []  # oldest first

    def reset(self) -> None:
        self.chunks = []

    def add(self, actions: np.ndarray, t_q: float) -> None:
        """Append a chunk (K, A) predicted from the observation at time t_q (s)."""
        actions = np.asarray(actions, dtype=np.float64)
        if actions.ndim != 2:
            raise ValueError(f"a chunk is (K, A), got shape {actions.shape}")
        if self.chunks and t_q < self.chunks[-1].t_q:
            raise ValueError("chunks must be added in time order")
        self.chunks.append(_Chunk(float(t_q), actions.copy()))

    def usable(self, t: float) -> list[_Chunk]:
        """Chunks usable at time t (query time + delay reached), most recent first, at most n_chunks."""
        ready = [c for c in reversed(self.chunks) if t + 1e-9 >= c.t_q + self.delay_s]
        return ready[: self.n_chunks]

    def newest_usable_s(self, t: float) -> float | None:
        """When the newest chunk usable at time t became usable (s); None before the first."""
        ready = self.usable(t)
        return ready[0].t_q + self.delay_s if ready else None

    def action(self, t: float) -> np.ndarray | None:
        """The executed action at time t (s); None while no chunk is usable yet."""
        ready = self.usable(t)
        if not ready:
            return None
        # Forget chunks older than the N usable ones (pending, not-yet-usable chunks stay).
        oldest = ready[-1]
        self.chunks = [c for c in self.chunks if c.t_q >= oldest.t_q]
        rows = []
        for c in ready:
            i = chunk_index(t, c.t_q, self.rate_hz)
            if 0 <= i < len(c.actions):
                rows.append(c.actions[i])
        if not rows:  # past the end of every chunk: hold the newest chunk's last target
            newest = ready[0]
            return newest.actions[min(max(chunk_index(t, newest.t_q, self.rate_hz), 0),
                                      len(newest.actions) - 1)].copy()
        w = ensemble_weights(len(rows), self.weighting, self.m, self.k)  # (n,)
        return (w[:, None] * np.stack(rows)).sum(axis=0)  # (A,)
