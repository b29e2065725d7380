"""Motion primitives of the synthetic world: planar paths and speed profiles (exact, closed form).

A :class:`Path` is a chain of straight lines and circular arcs parameterised by arclength; a
:class:`SpeedProfile` is piecewise-constant acceleration. Together they give an object's pose,
velocity and yaw rate exactly at any time. Positions and headings are in the scene's local frame
``L`` (see :mod:`nusc_flowgt.synthetic.state`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from nusc_flowgt._types import NDArrayF64, NDArrayFloat


@dataclass(frozen=True)
class Path:
    """A planar curve of straight lines and circular arcs, parameterised by arclength ``s``.

    Beyond its ends (``s < 0`` or ``s > length``) it continues as a straight line along the end
    headings, so any ``s`` has a pose.

    Attributes:
        x0, y0, theta0: start pose in L (metres, radians).
        lengths: segment arclengths (metres, > 0).
        curvatures: segment curvatures (1/m; 0 for a line, > 0 turns left).
    """

    x0: float
    y0: float
    theta0: float
    lengths: tuple[float, ...]
    curvatures: tuple[float, ...]
    _cum: NDArrayF64 = field(init=False, repr=False, compare=False)
    _starts: NDArrayF64 = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if len(self.lengths) != len(self.curvatures) or not self.lengths:
            raise ValueError("a Path needs one curvature per segment and at least one segment")
        if min(self.lengths) <= 0:
            raise ValueError(f"segment lengths must be positive, got {self.lengths}")
        starts = np.empty((len(self.lengths) + 1, 3), dtype=np.float64)
        starts[0] = (self.x0, self.y0, self.theta0)
        for i, (ln, k) in enumerate(zip(self.lengths, self.curvatures)):
            starts[i + 1] = _advance(starts[i], ln, k)
        object.__setattr__(self, "_cum", np.concatenate([[0.0], np.cumsum(self.lengths)]))
        object.__setattr__(self, "_starts", starts)

    @property
    def length(self) -> float:
        """Total arclength (metres)."""
        return float(self._cum[-1])

    @property
    def end_pose(self) -> tuple[float, float, float]:
        """``(x, y, theta)`` at ``s = length``."""
        e = self._starts[-1]
        return float(e[0]), float(e[1]), float(e[2])

    def segment_end(self, i: int) -> float:
        """Arclength at the end of segment ``i``."""
        return float(self._cum[i + 1])

    def pose(self, s: NDArrayFloat | float) -> tuple[NDArrayF64, NDArrayF64, NDArrayF64, NDArrayF64]:
        """Pose at arclengths ``s``.

        Args:
            s: ``(...)`` arclengths (metres).

        Returns:
            ``x, y, theta, kappa``, each ``(...)`` float64: position in L, heading (radians) and
            signed curvature (0 on the straight extensions).
        """
        s = np.asarray(s, dtype=np.float64)
        n = len(self.lengths)
        idx = np.clip(np.searchsorted(self._cum, s, side="right") - 1, 0, n - 1)
        k = np.asarray(self.curvatures, dtype=np.float64)[idx]
        before, after = s < 0.0, s > self._cum[-1]
        k = np.where(before | after, 0.0, k)
        st = self._starts[idx]
        ds = s - self._cum[idx]
        # extensions: from the start pose backwards, from the end pose forwards
        st = np.where(after[..., None], self._starts[-1], st)
        ds = np.where(after, s - self._cum[-1], ds)
        xi, yi, ti = st[..., 0], st[..., 1], st[..., 2]
        theta = ti + k * ds
        line = np.abs(k) < 1e-12
        ksafe = np.where(line, 1.0, k)
        x = xi + np.where(line, ds * np.cos(ti), (np.sin(theta) - np.sin(ti)) / ksafe)
        y = yi + np.where(line, ds * np.sin(ti), (np.cos(ti) - np.cos(theta)) / ksafe)
        return x, y, theta, k

    def xy(self, s: NDArrayFloat | float) -> NDArrayF64:
        """``(..., 2)`` positions at arclengths ``s``."""
        x, y, _, _ = self.pose(s)
        return np.stack([x, y], axis=-1)

    def sample(self, step: float = 1.0) -> tuple[NDArrayF64, NDArrayF64]:
        """Arclengths ``(N,)`` every ``step`` metres (ends included) and their ``(N, 2)`` positions."""
        s = np.linspace(0.0, self.length, max(2, int(math.ceil(self.length / step)) + 1))
        return s, self.xy(s)

    def project(self, xy: NDArrayFloat) -> NDArrayF64:
        """Arclength of the nearest path point (1 cm grid) to each of ``(N, 2)`` points: ``(N,)``."""
        pts = np.atleast_2d(np.asarray(xy, dtype=np.float64))
        s, p = self.sample(0.5)
        d2 = ((pts[:, None, :] - p[None]) ** 2).sum(-1)
        s0 = s[np.argmin(d2, axis=1)]
        fine = s0[:, None] + np.linspace(-0.5, 0.5, 101)[None]
        d2f = ((self.xy(fine) - pts[:, None, :]) ** 2).sum(-1)
        result: NDArrayF64 = fine[np.arange(len(pts)), np.argmin(d2f, axis=1)]
        return result

    def offset(self, d: float) -> "Path":
        """The parallel curve at lateral offset ``d`` (metres, + left), parameterised by its own arclength."""
        lengths, curvs = [], []
        for ln, k in zip(self.lengths, self.curvatures):
            f = 1.0 - k * d
            if f <= 0:
                raise ValueError(f"offset {d} m exceeds an arc radius {1 / k:.2f} m")
            lengths.append(ln * f)
            curvs.append(k / f)
        return Path(self.x0 - d * math.sin(self.theta0), self.y0 + d * math.cos(self.theta0),
                    self.theta0, tuple(lengths), tuple(curvs))

    def reversed(self) -> "Path":
        """The same curve traversed from its end to its start."""
        x, y, t = self.end_pose
        return Path(x, y, t + math.pi, tuple(reversed(self.lengths)),
                    tuple(-k for k in reversed(self.curvatures)))

    def truncated(self, s_end: float) -> "Path":
        """The first ``s_end`` metres of the path (``0 < s_end <= length``)."""
        if not 0.0 < s_end <= self.length + 1e-9:
            raise ValueError(f"cannot truncate a {self.length:.1f} m path at {s_end:.1f} m")
        lengths, curvs = [], []
        for i, (ln, k) in enumerate(zip(self.lengths, self.curvatures)):
            start = float(self._cum[i])
            if start >= s_end - 1e-9:
                break
            lengths.append(min(ln, s_end - start))
            curvs.append(k)
        return Path(self.x0, self.y0, self.theta0, tuple(lengths), tuple(curvs))

    def extended(self, lengths: Sequence[float], curvatures: Sequence[float]) -> "Path":
        """This path followed by more segments."""
        return Path(self.x0, self.y0, self.theta0, self.lengths + tuple(lengths),
                    self.curvatures + tuple(curvatures))

    def turn_at(self, s_corner: float, angle: float, radius: float, out_length: float) -> "Path":
        """Leave this path with a circular fillet of ``radius`` turning by ``angle`` at ``s_corner``.

        The fillet is tangent to this (straight) path and to the line through the corner point
        ``xy(s_corner)`` with heading ``heading(s_corner) + angle``; ``out_length`` metres of that
        line follow.
        """
        s_a = s_corner - radius * math.tan(abs(angle) / 2.0)
        return self.truncated(s_a).extended([radius * abs(angle), out_length],
                                            [math.copysign(1.0 / radius, angle), 0.0])


def _advance(pose: NDArrayF64, length: float, k: float) -> NDArrayF64:
    """The ``(3,)`` pose ``(x, y, theta)`` reached from ``pose`` after ``length`` m of curvature ``k`` (1/m)."""
    x, y, t = pose
    if abs(k) < 1e-12:
        return np.array([x + length * math.cos(t), y + length * math.sin(t), t])
    t1 = t + k * length
    return np.array([x + (math.sin(t1) - math.sin(t)) / k, y + (math.cos(t) - math.cos(t1)) / k, t1])


@dataclass(frozen=True)
class SpeedProfile:
    """Speed along a path: piecewise-constant acceleration phases starting at ``t = 0``.

    Before 0 the speed is ``v0``; after the last phase it stays constant. Speeds never go negative.
    """

    v0: float
    durations: tuple[float, ...] = ()
    accels: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        if len(self.durations) != len(self.accels):
            raise ValueError("one acceleration per phase")
        v = self.v0
        for d, a in zip(self.durations, self.accels):
            if d < 0:
                raise ValueError(f"negative phase duration {d}")
            v += a * d
            if v < -1e-6:
                raise ValueError(f"speed profile goes negative ({v:.3f} m/s)")

    @staticmethod
    def constant(v: float) -> "SpeedProfile":
        """A constant speed (0 for a standing object)."""
        return SpeedProfile(v0=float(v))

    def at(self, t: NDArrayFloat | float) -> tuple[NDArrayF64, NDArrayF64]:
        """Distance travelled since ``t = 0`` and speed at times ``t`` (seconds): two ``(...)`` arrays."""
        t = np.asarray(t, dtype=np.float64)
        tk = np.concatenate([[0.0], np.cumsum(self.durations)])
        a = np.asarray(self.accels + (0.0,), dtype=np.float64)
        vk = np.empty(len(tk))
        uk = np.empty(len(tk))
        vk[0], uk[0] = self.v0, 0.0
        for i, d in enumerate(self.durations):
            vk[i + 1] = max(vk[i] + a[i] * d, 0.0)
            uk[i + 1] = uk[i] + vk[i] * d + 0.5 * a[i] * d * d
        idx = np.clip(np.searchsorted(tk, t, side="right") - 1, 0, len(tk) - 1)
        dt = t - tk[idx]
        ai = np.where(t < 0, 0.0, a[idx])
        v = np.maximum(vk[idx] + ai * dt, 0.0)
        u = uk[idx] + vk[idx] * dt + 0.5 * ai * dt * dt
        return u, v
