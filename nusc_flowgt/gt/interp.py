"""Boxes of an instance at arbitrary times (the 20 Hz sweep times) from its 2 Hz keyframe annotations.

docs/design.md section 3, "Box at sweep time". Everything here is in the GLOBAL frame and pure numpy.

Interpolators (``method``), for a query time strictly between two annotations ``(t0, t1)``
with ``a = (t - t0) / (t1 - t0)``:

* ``"linear"`` (default): ``c(t) = c0 + a (c1 - c0)`` and ``q(t) = slerp(q0, q1, a)``; this is what
  the devkit's ``NuScenes.get_boxes`` and the paper do.
* ``"cubic"``: the center follows a cubic Hermite curve through the keyframes, with tangents from
  the parabola through each annotation and its neighbours (three-point derivative on the
  non-uniform time grid, one-sided three-point at a track's ends). It reproduces
  constant-acceleration motion exactly and turns along a smooth curve instead of the chord;
  with only two annotations it equals ``"linear"``. Rotation is still ``slerp`` (constant turn
  rate between keyframes).

The size is the later annotation's size ``s1`` (as ``get_boxes`` does).

Policy outside the annotated span (``outside``), for a query before the first or after the last
annotation of the track:

* ``"extrapolate"`` (default): constant velocity and constant turn rate from the two nearest
  annotations, i.e. the linear formula above with ``a < 0`` or ``a > 1``
  (``c = c0 + a (c1 - c0)``, ``q = slerp(q0, q1, a)`` along the same great circle);
  source ``EXTRAPOLATED``. A track with a single annotation is held (source ``HELD``).
* ``"hold"``: the nearest annotation, unchanged; source ``HELD``. Before the first annotation
  this is what ``get_boxes`` does for an instance that just appeared.

The size outside the span is the nearest annotation's size. A query equal to an annotation time
returns that annotation (source ``EXACT``), whatever the method.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Final, NamedTuple, Sequence

import numpy as np

from nusc_flowgt._types import NDArrayF64, NDArrayI64, NDArrayInt, NDArrayU8
from nusc_flowgt.constants import BoxSource
from nusc_flowgt.errors import FlowGTError
from nusc_flowgt.geometry import slerp

#: Interpolators accepted by :func:`boxes_at_times` (``--interp``).
INTERP_METHODS: Final[tuple[str, ...]] = ("linear", "cubic")
#: Policies before the first / after the last annotation (``outside``).
OUTSIDE_POLICIES: Final[tuple[str, ...]] = ("extrapolate", "hold")

_US: Final[float] = 1e-6  # seconds per microsecond


@dataclass(frozen=True)
class Track:
    """One instance's keyframe annotations, in the GLOBAL frame.

    Attributes:
        times_us: ``(K,)`` int64 annotation timestamps (the samples' timestamps), microseconds,
            strictly ascending, ``K >= 1``.
        centers: ``(K, 3)`` float64 box centers, m.
        quats: ``(K, 4)`` float64 orientations ``(w, x, y, z)`` (``global_R_box``).
        sizes: ``(K, 3)`` float64 ``(w, l, h)`` in nuScenes order, m.
    """

    times_us: NDArrayI64
    centers: NDArrayF64
    quats: NDArrayF64
    sizes: NDArrayF64

    def __post_init__(self) -> None:
        times = np.asarray(self.times_us, dtype=np.int64).reshape(-1)
        k = times.shape[0]
        centers = np.asarray(self.centers, dtype=np.float64)
        quats = np.asarray(self.quats, dtype=np.float64)
        sizes = np.asarray(self.sizes, dtype=np.float64)
        if k < 1:
            raise ValueError("a Track needs at least one annotation, got times_us of shape (0,)")
        for name, arr, width in (("centers", centers, 3), ("quats", quats, 4), ("sizes", sizes, 3)):
            if arr.shape != (k, width):
                raise ValueError(f"Track.{name} must be ({k}, {width}), got {arr.shape}")
        if k > 1 and np.any(np.diff(times) <= 0):
            raise ValueError(f"Track.times_us must be strictly ascending, got {times.tolist()}")
        object.__setattr__(self, "times_us", times)
        object.__setattr__(self, "centers", centers)
        object.__setattr__(self, "quats", quats)
        object.__setattr__(self, "sizes", sizes)

    def __len__(self) -> int:
        return int(self.times_us.shape[0])


def check_interp_options(method: str, outside: str) -> None:
    """Raise :class:`FlowGTError` if ``method`` / ``outside`` is not a known interpolator / policy."""
    if method not in INTERP_METHODS:
        raise FlowGTError(f"unknown interpolator --interp {method!r}; use one of {', '.join(INTERP_METHODS)}")
    if outside not in OUTSIDE_POLICIES:
        raise FlowGTError(
            f"unknown policy outside the annotations {outside!r}; use one of {', '.join(OUTSIDE_POLICIES)}")


def boxes_at_times(track: Track, query_us: NDArrayI64, method: str = "linear", outside: str = "extrapolate"
                   ) -> tuple[NDArrayF64, NDArrayF64, NDArrayF64, NDArrayU8]:
    """Box of one instance at each query time, in the GLOBAL frame (see the module docstring).

    Args:
        track: the instance's annotations.
        query_us: ``(S,)`` int64 query timestamps, microseconds (any order).
        method: interpolator, one of :data:`INTERP_METHODS`.
        outside: policy outside the annotated span, one of :data:`OUTSIDE_POLICIES`.

    Returns:
        centers ``(S, 3)`` float64, quats ``(S, 4)`` float64 ``(w, x, y, z)``, sizes ``(S, 3)`` float64
        ``(w, l, h)``, source ``(S,)`` uint8 :class:`~nusc_flowgt.constants.BoxSource` codes.
    """
    packed = PackedTracks.from_tracks([track], method)
    c, q, s, src = packed.boxes_at(np.asarray(query_us, dtype=np.int64).reshape(-1), method, outside)
    return c[0], q[0], s[0], src[0]


class SweepBoxes(NamedTuple):
    """Boxes of ``M`` tracks at ``S`` query times, in the tracks' frame (global for nuScenes).

    Attributes:
        centers: ``(M, S, 3)`` float64 m. quats: ``(M, S, 4)`` float64 ``(w, x, y, z)``.
        sizes: ``(M, S, 3)`` float64 ``(w, l, h)`` m. source: ``(M, S)`` uint8 :class:`BoxSource`.
    """

    centers: NDArrayF64
    quats: NDArrayF64
    sizes: NDArrayF64
    source: NDArrayU8

    def take(self, rows: NDArrayInt, cols: NDArrayInt) -> "SweepBoxes":
        """The boxes of tracks ``rows`` ``(M',)`` at query times ``cols`` ``(S',)``, in those orders
        (the same values as querying those tracks at those times anew: every box depends only on
        its own track and time)."""
        r = np.asarray(rows, dtype=np.intp)[:, None]
        c = np.asarray(cols, dtype=np.intp)[None, :]
        return SweepBoxes(self.centers[r, c], self.quats[r, c], self.sizes[r, c], self.source[r, c])


@dataclass(frozen=True)
class PackedTracks:
    """``M`` tracks padded to a common length ``Kmax``, so boxes for all of them come in one pass.

    Padding repeats each track's last annotation (never selected; keeps the arrays finite).

    Attributes:
        times_us: ``(M, Kmax)`` int64. counts: ``(M,)`` int64 annotations per track.
        centers: ``(M, Kmax, 3)``. quats: ``(M, Kmax, 4)``. sizes: ``(M, Kmax, 3)``.
        tangents: ``(M, Kmax, 3)`` center velocities in m/s for ``"cubic"`` (zeros otherwise).
    """

    times_us: NDArrayI64
    counts: NDArrayI64
    centers: NDArrayF64
    quats: NDArrayF64
    sizes: NDArrayF64
    tangents: NDArrayF64

    @classmethod
    def from_tracks(cls, tracks: Sequence[Track], method: str = "linear") -> "PackedTracks":
        """Pack ``tracks``; ``method`` decides whether the cubic tangents are computed."""
        m = len(tracks)
        counts = np.array([len(t) for t in tracks], dtype=np.int64)
        kmax = int(counts.max()) if m else 1
        times = np.empty((m, kmax), dtype=np.int64)
        centers = np.empty((m, kmax, 3))
        quats = np.empty((m, kmax, 4))
        sizes = np.empty((m, kmax, 3))
        tangents = np.zeros((m, kmax, 3))
        for i, t in enumerate(tracks):
            k = len(t)
            times[i, :k], times[i, k:] = t.times_us, t.times_us[-1]
            centers[i, :k], centers[i, k:] = t.centers, t.centers[-1]
            quats[i, :k], quats[i, k:] = t.quats, t.quats[-1]
            sizes[i, :k], sizes[i, k:] = t.sizes, t.sizes[-1]
            if method == "cubic":
                tangents[i, :k] = center_tangents(t.times_us, t.centers)
        return cls(times, counts, centers, quats, sizes, tangents)

    def boxes_at(self, query_us: NDArrayInt, method: str, outside: str) -> SweepBoxes:
        """Boxes of every track at every query time ``(S,)`` int64 us (e.g. all sweeps of a scene,
        then :meth:`SweepBoxes.take` per sample)."""
        check_interp_options(method, outside)
        query = np.asarray(query_us, dtype=np.int64).reshape(-1)
        m, kmax = self.times_us.shape
        s = query.shape[0]
        n = self.counts[:, None]                                              # (M, 1)
        real = np.arange(kmax)[None, :] < n                                   # (M, Kmax)
        # cnt[m, s]: annotations at or before the query.
        cnt = np.sum((self.times_us[:, None, :] <= query[None, :, None]) & real[:, None, :], axis=2)
        rows = np.arange(m)[:, None]
        t_le = self.times_us[rows, np.maximum(cnt - 1, 0)]
        exact = (cnt > 0) & (t_le == query[None, :])
        before = cnt == 0
        after = (cnt == n) & ~exact
        inside = ~(exact | before | after)
        extrap = outside == "extrapolate"
        two = n >= 2

        i0 = np.maximum(cnt - 1, 0)
        i1 = i0.copy()
        i1[inside] = cnt[inside]
        src = np.full((m, s), BoxSource.EXACT, dtype=np.uint8)
        src[inside] = BoxSource.INTERPOLATED
        size_idx = i1.copy()
        # Before the first annotation.
        sel = before & two & extrap
        i0[sel], i1[sel] = 0, 1
        size_idx[before] = 0
        src[before] = BoxSource.HELD
        src[sel] = BoxSource.EXTRAPOLATED
        # After the last annotation.
        last = np.broadcast_to(n - 1, (m, s))
        i0[after], i1[after] = last[after], last[after]
        sel = after & two & extrap
        i0[sel] = last[sel] - 1
        size_idx[after] = last[after]
        src[after] = BoxSource.HELD
        src[sel] = BoxSource.EXTRAPOLATED

        t0 = self.times_us[rows, i0]
        t1 = self.times_us[rows, i1]
        span = t1 - t0
        a = np.where(span > 0, (query[None, :] - t0) / np.where(span > 0, span, 1), 0.0)  # (M, S)
        c0, c1 = self.centers[rows, i0], self.centers[rows, i1]
        centers = c0 + a[..., None] * (c1 - c0)
        if method == "cubic" and np.any(inside):
            h = span[inside] * _US
            centers[inside] = hermite(c0[inside], c1[inside], self.tangents[rows, i0][inside] * h[:, None],
                                      self.tangents[rows, i1][inside] * h[:, None], a[inside])
        quats = slerp(self.quats[rows, i0], self.quats[rows, i1], a)
        sizes = self.sizes[rows, size_idx]
        return SweepBoxes(centers, quats, sizes, src)


def hermite(p0: NDArrayF64, p1: NDArrayF64, m0: NDArrayF64, m1: NDArrayF64, a: NDArrayF64) -> NDArrayF64:
    """Cubic Hermite curve on the unit interval.

    ``p(a) = (2a^3 - 3a^2 + 1) p0 + (a^3 - 2a^2 + a) m0 + (-2a^3 + 3a^2) p1 + (a^3 - a^2) m1``.

    Args:
        p0, p1: ``(P, 3)`` end points. m0, m1: ``(P, 3)`` end tangents scaled by the interval length
            (``dp/da``). a: ``(P,)`` fractions.

    Returns:
        ``(P, 3)`` points.
    """
    a = np.asarray(a, dtype=np.float64)[:, None]
    a2, a3 = a * a, a * a * a
    result: NDArrayF64 = ((2 * a3 - 3 * a2 + 1) * p0 + (a3 - 2 * a2 + a) * m0 + (-2 * a3 + 3 * a2) * p1
                          + (a3 - a2) * m1)
    return result


def center_tangents(times_us: NDArrayI64, centers: NDArrayF64) -> NDArrayF64:
    """Center velocities (m/s) at each annotation for the ``"cubic"`` interpolator.

    Derivative at ``t_i`` of the parabola through annotations ``i-1, i, i+1`` (at a track's
    ends: through the first / last three); with two annotations the secant, with one zero.
    Exact for constant-acceleration motion.

    Args:
        times_us: ``(K,)`` int64 ascending times, microseconds. centers: ``(K, 3)``.

    Returns:
        ``(K, 3)`` float64 velocities, m/s.
    """
    t = (np.asarray(times_us, dtype=np.int64) - int(times_us[0])) * _US
    c = np.asarray(centers, dtype=np.float64)
    k = t.shape[0]
    if k == 1:
        return np.zeros((1, 3))
    if k == 2:
        v = (c[1] - c[0]) / (t[1] - t[0])
        return np.stack([v, v])
    # numpy's second-order non-uniform gradient is exactly the three-point parabola derivative.
    result: NDArrayF64 = np.gradient(c, t, axis=0, edge_order=2)
    return result
