"""The pooled audit statistics (:class:`AuditResult`) and the numbers of one group of points read from them.

:class:`AuditResult` holds per-group-key sums (:mod:`nusc_flowgt.audit.codes`); :meth:`AuditResult.group`
and :meth:`AuditResult.foreground` pool any set of keys into a :class:`GroupStats` / :class:`FgStats`,
and the table methods (summary, by class and motion, by box source, foreground by class) give the rows
of the report, as JSON (:meth:`AuditResult.to_dict`) or Markdown (:meth:`AuditResult.to_markdown`).
"""
from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from nusc_flowgt._types import NDArrayF64, NDArrayInt
from nusc_flowgt.audit.codes import (BACKGROUND_CLASS, CLASS_NAMES, IGNORE_CODES, N_CLASSES, N_KEYS, OBJECT_CODES,
                                     Motion, PolicySource, key_grid)
from nusc_flowgt.audit.histogram import hist_percentile
from nusc_flowgt.constants import DETECTION_CLASSES


@dataclass(frozen=True)
class GroupStats:
    """Audit numbers of one group of points.

    Attributes:
        points: all points of the group. valid: those with ``flow_valid`` GT.
        mean_true_flow: mean ``||o_true||`` over the valid points, m.
        mean_error, p95_error, max_error: of ``||o_gt - o_true||`` over the valid points, m.
        instance_ok, segment_ok: percent of all points with the true instance / true segment.
    """

    points: int
    valid: int
    mean_true_flow: float
    mean_error: float
    p95_error: float
    max_error: float
    instance_ok: float
    segment_ok: float

    @property
    def valid_pct(self) -> float:
        """Percent of the points with valid GT flow."""
        return 100.0 * self.valid / self.points if self.points else math.nan

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready (NaN -> None)."""
        return _json_ready({**dataclasses.asdict(self), "valid_pct": self.valid_pct})


@dataclass(frozen=True)
class FgStats:
    """Foreground precision / recall of one class (or of all objects), from :attr:`AuditResult.fg_matrix`.

    Attributes:
        gt_fg: points the GT assigns to instances of the class. true_pos: of those, truly foreground
            (an object of any class). true_fg: truly foreground points of the class. found: of
            those, GT foreground.
    """

    gt_fg: int
    true_pos: int
    true_fg: int
    found: int

    @property
    def false_ground(self) -> int:
        """GT foreground points (of the class's instances) that are truly ground or static structure
        (``background``): ``gt_fg - true_pos``."""
        return self.gt_fg - self.true_pos

    @property
    def precision(self) -> float:
        """Percent of ``gt_fg`` truly foreground (NaN if none)."""
        return 100.0 * self.true_pos / self.gt_fg if self.gt_fg else math.nan

    @property
    def recall(self) -> float:
        """Percent of ``true_fg`` the GT calls foreground (NaN if none)."""
        return 100.0 * self.found / self.true_fg if self.true_fg else math.nan

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready (NaN -> None)."""
        return _json_ready({**dataclasses.asdict(self), "false_ground": self.false_ground,
                            "precision": self.precision, "recall": self.recall})


def _json_ready(d: dict[str, Any]) -> dict[str, Any]:
    """``d`` with non-finite floats as None (JSON has no NaN)."""
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in d.items()}


def fmt_number(x: float, spec: str = ".4f") -> str:
    """``x`` formatted with ``spec``, ``-`` when not finite."""
    return "-" if not math.isfinite(x) else format(x, spec)


def fmt_error(x: float) -> str:
    """An error in metres, readable from micrometres to metres."""
    if not math.isfinite(x):
        return "-"
    return f"{x:.2e}" if 0 < x < 1e-3 else f"{x:.4f}"


@dataclass(frozen=True, eq=False)
class AuditResult:
    """Pooled audit statistics per group key (class, motion, source, valid); see :mod:`nusc_flowgt.audit`.

    Attributes:
        stats: ``(N_KEYS, 5)`` sums per key: points, error, ``||o_true||``, true instance, true segment.
        max_err: ``(N_KEYS,)`` maximum error per key (m).
        hist: ``(N_KEYS, N_HIST_BINS)`` error histogram per key.
        samples: samples audited.
        config: how the GT was built (the build's ``config.gt`` plus ``nsweeps``).
        fg_matrix: ``(C, C)`` int64 points by GT class (row; ``background`` = no instance) and true class
            (column), ``C`` = ``len(CLASS_NAMES)`` (:func:`~nusc_flowgt.audit.accumulate.fg_matrix`).
    """

    stats: NDArrayF64
    max_err: NDArrayF64
    hist: NDArrayInt
    samples: int
    config: dict[str, Any]
    fg_matrix: NDArrayInt = field(default_factory=lambda: np.zeros((N_CLASSES, N_CLASSES), dtype=np.int64))

    def group(self, classes: Iterable[int] | None = None, motions: Iterable[int] | None = None,
              sources: Iterable[int] | None = None) -> GroupStats:
        """Statistics of the points whose class, motion and source are in the given sets (None = any)."""
        cls, mot, src, valid = key_grid()
        sel = np.ones(N_KEYS, dtype=bool)
        for codes, arr in ((classes, cls), (motions, mot), (sources, src)):
            if codes is not None:
                sel &= np.isin(arr, np.fromiter((int(c) for c in codes), dtype=np.int64))
        s_all = self.stats[sel].sum(axis=0)
        v = sel & (valid == 1)
        s_val = self.stats[v].sum(axis=0)
        n, nv = int(s_all[0]), int(s_val[0])
        mx = float(self.max_err[v].max()) if nv else math.nan
        return GroupStats(
            points=n, valid=nv,
            mean_true_flow=float(s_val[2] / nv) if nv else math.nan,
            mean_error=float(s_val[1] / nv) if nv else math.nan,
            p95_error=min(hist_percentile(self.hist[v].sum(axis=0), 95.0), mx) if nv else math.nan,
            max_error=mx,
            instance_ok=100.0 * float(s_all[3]) / n if n else math.nan,
            segment_ok=100.0 * float(s_all[4]) / n if n else math.nan)

    def by_class_motion(self) -> list[tuple[str, str, GroupStats]]:
        """Rows ``(class, motion, stats)`` for every class and motion with points, class order."""
        rows = []
        for c, name in enumerate(CLASS_NAMES):
            for mo in Motion:
                g = self.group([c], [mo])
                if g.points:
                    rows.append((name, mo.name.lower(), g))
        return rows

    def foreground(self, classes: Iterable[int] | None = None) -> FgStats:
        """Foreground precision / recall of the points of the given classes (:data:`CLASS_NAMES` codes;
        None = every object class, the 10 detection classes and ``ignore``)."""
        sel = np.zeros(N_CLASSES, dtype=bool)
        sel[list(OBJECT_CODES) if classes is None else [int(c) for c in classes]] = True
        obj = np.zeros(N_CLASSES, dtype=bool)
        obj[list(OBJECT_CODES)] = True
        m = self.fg_matrix
        return FgStats(gt_fg=int(m[sel].sum()), true_pos=int(m[sel][:, obj].sum()), true_fg=int(m[:, sel].sum()),
                       found=int(m[obj][:, sel].sum()))

    def foreground_by_class(self) -> list[tuple[str, FgStats]]:
        """Rows ``(class, stats)``: each object class with points (GT or true), then ``all``."""
        rows = [(CLASS_NAMES[c], f) for c in OBJECT_CODES if (f := self.foreground([c])).gt_fg or f.true_fg]
        return rows + [("all", self.foreground())]

    def by_source(self) -> list[tuple[str, GroupStats]]:
        """Rows ``(source, stats)`` over the points of objects, any class (the policy's cost)."""
        return [(s.name.lower(), g) for s in PolicySource if (g := self.group(OBJECT_CODES, sources=[s])).points]

    def summary(self) -> dict[str, GroupStats]:
        """Headline groups: all points, background, objects (the 10 classes; ``ignore``), moving objects,
        and per motion type (10 classes)."""
        det = range(len(DETECTION_CLASSES))
        moving = (Motion.CONSTANT_VELOCITY, Motion.ACCELERATING, Motion.TURNING)
        out = {"all points": self.group(),
               "background": self.group([BACKGROUND_CLASS]),
               "objects (10 classes)": self.group(det),
               "objects without a detection class (ignore)": self.group(IGNORE_CODES),
               "moving ignore objects": self.group(IGNORE_CODES, moving),
               "moving objects": self.group(det, moving),
               "moving, interpolated boxes": self.group(det, moving, [PolicySource.INTERPOLATED]),
               "moving, extrapolated / held boxes": self.group(det, moving,
                                                               [PolicySource.EXTRAPOLATED, PolicySource.HELD])}
        for mo in (Motion.STATIC,) + moving:
            out[mo.name.lower()] = self.group(det, [mo])
        return out

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: config, samples, summary, by_class_motion, by_source, foreground (precision /
        recall by class, ``all`` last)."""
        return {
            "config": self.config, "samples": self.samples,
            "summary": {k: g.to_dict() for k, g in self.summary().items()},
            "by_class_motion": [{"class": c, "motion": m, **g.to_dict()} for c, m, g in self.by_class_motion()],
            "by_source": [{"source": s, **g.to_dict()} for s, g in self.by_source()],
            "foreground": [{"class": c, **f.to_dict()} for c, f in self.foreground_by_class()],
        }

    def to_markdown(self, title: str | None = None, full: bool = True) -> str:
        """Four Markdown tables: summary, by class and motion, by box source (the policy), foreground
        precision / recall by class; the summary alone with ``full=False``."""
        cfg = self.config
        out: list[str] = [f"### {title}", ""] if title else []
        if cfg:
            below = cfg.get("box_margin_below", cfg.get("box_margin"))
            out += [f"GT config: interp `{cfg.get('interp')}`, outside `{cfg.get('outside')}`, box margin "
                    f"{cfg.get('box_margin')} m (sides, top) / {below} m (below), dynamic threshold "
                    f"{cfg.get('dynamic_threshold')} m; "
                    f"{self.samples} samples. Errors `||o_gt - o_true||` in metres over flow-valid points.", ""]
        head = ("| points | valid % | mean true \\|o\\| (m) | mean err (m) | p95 err (m) | max err (m) | "
                "true inst. % | true seg. % |")
        sep = "|---:|---:|---:|---:|---:|---:|---:|---:|"

        def cells(g: GroupStats) -> str:
            return (f"{g.points} | {fmt_number(g.valid_pct, '.1f')} | {fmt_number(g.mean_true_flow)} | "
                    f"{fmt_error(g.mean_error)} | {fmt_error(g.p95_error)} | {fmt_error(g.max_error)} | "
                    f"{fmt_number(g.instance_ok, '.2f')} | {fmt_number(g.segment_ok, '.2f')} |")

        out += ["| group " + head, "|---" + sep]
        out += [f"| {name} | " + cells(g) for name, g in self.summary().items() if g.points]
        if not full:
            return "\n".join(out) + "\n"
        out += ["", "| class | motion " + head, "|---|---" + sep]
        out += [f"| {c} | {m} | " + cells(g) for c, m, g in self.by_class_motion()]
        out += ["", "Points of objects by where the GT box of their true object comes from "
                "(vanished: not annotated at the keyframe, flow invalid by policy; unlisted: not an instance "
                "of the sample, so GT background):", "",
                "| box source " + head, "|---" + sep]
        out += [f"| {s} | " + cells(g) for s, g in self.by_source()]
        out += ["", "Foreground (membership) by class: precision = % of the points the GT assigns to the class's "
                "instances that are truly foreground (false: ground / structure); recall = % of the class's "
                "truly foreground points the GT calls foreground:", "",
                "| class | GT fg points | precision % | false fg: ground | true fg points | recall % |",
                "|---|---:|---:|---:|---:|---:|"]
        out += [f"| {c} | {f.gt_fg} | {fmt_number(f.precision, '.2f')} | {f.false_ground} | {f.true_fg} | "
                f"{fmt_number(f.recall, '.2f')} |" for c, f in self.foreground_by_class()]
        return "\n".join(out) + "\n"

