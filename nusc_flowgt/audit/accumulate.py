"""Pooling per-point audit statistics over samples: the build's GT of a sample against its truth.

Sums, never means of means: per group key (:mod:`nusc_flowgt.audit.codes`) the point count, the error
sum, the true-flow sum, the true-instance and true-segment counts, the maximum error and the error
histogram (:mod:`nusc_flowgt.audit.histogram`); plus the foreground matrix (:func:`fg_matrix`).
"""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Final

import numpy as np

from nusc_flowgt._types import NDArrayF64, NDArrayI64, NDArrayInt
from nusc_flowgt.audit.codes import BACKGROUND_CLASS, N_CLASSES, N_KEYS, N_MOTIONS, N_SOURCES, class_code
from nusc_flowgt.audit.histogram import N_HIST_BINS, hist_bin
from nusc_flowgt.audit.result import AuditResult
from nusc_flowgt.audit.truth import PointTruth
from nusc_flowgt.sample import Sample

# Per-key sums: count, sum error, sum |true flow|, true instance, true segment.
_N_STATS: Final[int] = 5


@dataclass(eq=False)
class AuditAccumulator:
    """Pools per-point audit statistics over samples (add samples, then :meth:`result`)."""

    stats: NDArrayF64 = field(default_factory=lambda: np.zeros((N_KEYS, _N_STATS)))
    max_err: NDArrayF64 = field(default_factory=lambda: np.zeros(N_KEYS))
    hist: NDArrayI64 = field(default_factory=lambda: np.zeros((N_KEYS, N_HIST_BINS), dtype=np.int64))
    fg_matrix: NDArrayI64 = field(default_factory=lambda: np.zeros((N_CLASSES, N_CLASSES), dtype=np.int64))
    samples: int = 0

    def add(self, sample: Sample, truth: PointTruth) -> None:
        """Add one sample's points (its GT against the truth computed by
        :func:`~nusc_flowgt.audit.truth.sample_truth`)."""
        err = np.linalg.norm(sample.flow.astype(np.float64) - truth.flow, axis=1)
        key = (((truth.class_code.astype(np.int64) * N_MOTIONS + truth.motion) * N_SOURCES + truth.source) * 2
               + sample.flow_valid.astype(np.int64))
        cols = (np.ones_like(err), err, np.linalg.norm(truth.flow, axis=1), truth.instance_ok,
                sample.segment == truth.segment)
        for j, w in enumerate(cols):
            self.stats[:, j] += np.bincount(key, weights=np.asarray(w, dtype=np.float64), minlength=N_KEYS)
        np.maximum.at(self.max_err, key, err)
        self.hist += np.bincount(key * N_HIST_BINS + hist_bin(err),
                                 minlength=N_KEYS * N_HIST_BINS).reshape(N_KEYS, N_HIST_BINS)
        self.fg_matrix += fg_matrix(sample, truth)
        self.samples += 1

    def result(self, config: Mapping[str, Any] | None = None) -> AuditResult:
        """The audit over every sample added so far; ``config`` records how the GT was built."""
        return AuditResult(stats=self.stats.copy(), max_err=self.max_err.copy(), hist=self.hist.copy(),
                           samples=self.samples, config=dict(config or {}), fg_matrix=self.fg_matrix.copy())


def fg_matrix(sample: Sample, truth: PointTruth) -> NDArrayInt:
    """``(C, C)`` int64 point counts (``C`` = ``len(CLASS_NAMES)``) of one sample: row = the class of the
    point's GT instance (:func:`class_code` of its class and category; ``background`` for none), column
    = its true class (``truth.class_code``)."""
    codes = np.array([class_code(c, cat) for c, cat in zip(sample.instance_class, sample.instance_category)]
                     + [BACKGROUND_CLASS], dtype=np.int64)
    m = len(sample.instance_class)
    gt = codes[np.where(sample.instance >= 0, sample.instance, m)]
    key = gt * N_CLASSES + truth.class_code.astype(np.int64)
    return np.bincount(key, minlength=N_CLASSES * N_CLASSES).reshape(N_CLASSES, N_CLASSES).astype(np.int64)

