"""The error histogram the audit's 95th percentile comes from: log-spaced bins, metres.

:data:`HIST_BINS_PER_DECADE` bins per decade from :data:`HIST_MIN_M` to :data:`HIST_MAX_M`, plus bin 0
for the errors below :data:`HIST_MIN_M`; a percentile is log-interpolated inside its bin.
"""
from __future__ import annotations

import math
from typing import Final

import numpy as np

from nusc_flowgt._types import NDArrayF64, NDArrayInt

#: Error histogram (for the 95th percentile): log-spaced bins between these bounds (metres).
HIST_MIN_M: Final[float] = 1e-9
HIST_MAX_M: Final[float] = 1e2
HIST_BINS_PER_DECADE: Final[int] = 200
_N_DECADES: Final[int] = int(round(math.log10(HIST_MAX_M / HIST_MIN_M)))
#: Bin 0 holds errors below HIST_MIN_M; bin b >= 1 holds [MIN * 10^((b-1)/bpd), MIN * 10^(b/bpd)).
N_HIST_BINS: Final[int] = 1 + _N_DECADES * HIST_BINS_PER_DECADE


def hist_bin(err: NDArrayF64) -> NDArrayInt:
    """Histogram bin (``0 .. N_HIST_BINS - 1``) of each error (metres); see :data:`N_HIST_BINS`."""
    with np.errstate(divide="ignore"):
        b = np.floor(np.log10(np.maximum(err, 1e-300) / HIST_MIN_M) * HIST_BINS_PER_DECADE).astype(np.int64) + 1
    return np.clip(np.where(err < HIST_MIN_M, 0, b), 0, N_HIST_BINS - 1)


def hist_edges() -> NDArrayF64:
    """``(N_HIST_BINS + 1,)`` bin edges, metres (bin 0 from 0)."""
    return np.concatenate([[0.0], HIST_MIN_M * 10.0 ** (np.arange(N_HIST_BINS) / HIST_BINS_PER_DECADE)])


def hist_percentile(hist: NDArrayInt, q: float) -> float:
    """The ``q``-th percentile (0-100) of the errors in an audit histogram (NaN if empty).

    The rank ``q/100 * n`` falls in some bin; inside it the value is interpolated log-linearly.
    In bin 0 (below :data:`HIST_MIN_M`) the bin's upper edge is returned (an upper bound).
    """
    h = np.asarray(hist, dtype=np.float64)
    n = h.sum()
    if n <= 0:
        return math.nan
    rank = q / 100.0 * n
    cum = np.cumsum(h)
    b = int(np.searchsorted(cum, rank, side="left"))
    b = min(b, h.size - 1)
    before = cum[b - 1] if b > 0 else 0.0
    frac = 0.0 if h[b] == 0 else float(np.clip((rank - before) / h[b], 0.0, 1.0))
    edges = hist_edges()
    lo, hi = edges[b], edges[b + 1]
    return float(hi) if b == 0 else float(lo * (hi / lo) ** frac)
