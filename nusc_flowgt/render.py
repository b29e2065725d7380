"""The paper's Figure 1 as a picture: the shadow effect and its rectification, in bird's-eye view.

Matplotlib (Agg backend), numpy only; torch-free (the model's predicted flow and BEV feature images
come in as arrays, see ``flowdet.visualize``). Frames: everything is in W, the keyframe LIDAR_TOP
frame (docs/design.md section 2); BEV panels show ``x`` to the right and ``y`` up, the ego at the origin.

Layout (top to bottom):

* one large panel per *variant* of the points: the EMC input ``p`` coloured by time lag, the same
  points after GT rectification ``p + o_gt``, and (given a prediction) after predicted
  rectification ``p + o_pred``; keyframe GT boxes on top (dynamic red, static grey);
* zoom panels on the fastest dynamic objects (two objects per row, one panel per variant), with
  the object's box at the oldest sweep dashed and the spread of its points along its heading
  (:func:`heading_spread`) before / after rectification in the panel title;
* optionally the BEV feature images (e.g. ``I0``, ``I1``, fused) as heat maps.

The figure has a fixed size (:func:`figure_size`), independent of the content.
"""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import numpy as np

from nusc_flowgt._types import NDArrayBool, NDArrayF64, NDArrayFloat
from nusc_flowgt.constants import Segment
from nusc_flowgt.geometry import box_corners_bev
from nusc_flowgt.gt import center_displacement
from nusc_flowgt.sample import Sample

#: Inches of a main BEV panel (square) and of a zoom panel.
MAIN_PANEL_IN: Final[float] = 6.0
ZOOM_PANEL_IN: Final[float] = MAIN_PANEL_IN / 2
TITLE_IN: Final[float] = 0.7
PAD_IN: Final[float] = 0.08
FEATURE_ROW_IN: Final[float] = 4.0
DPI: Final[int] = 100
#: Half size (m) of the main panels' square view around the ego.
VIEW_RANGE_M: Final[float] = 40.0
#: Zoom on at most this many objects (two per row).
MAX_ZOOM: Final[int] = 4
#: Zoomed objects need at least this many points over the window.
MIN_ZOOM_POINTS: Final[int] = 30
TIME_LAG_CMAP: Final[str] = "turbo"
BACKGROUND_COLOR: Final[str] = "0.72"


@dataclass(frozen=True)
class Variant:
    """One version of the points to show: a title and ``(N, 3)`` positions in W."""

    title: str
    xyz: NDArrayF64


@dataclass(frozen=True)
class RenderResult:
    """What :func:`render_sample` wrote.

    Attributes:
        path: the PNG. width_px, height_px: its size.
        zoom_instances: indices (into the sample's instances) of the zoomed objects, fastest first.
        spreads: per zoomed object, the spread (m) of its points along its heading in each variant.
    """

    path: Path
    width_px: int
    height_px: int
    zoom_instances: list[int]
    spreads: list[list[float]]


def figure_size(n_variants: int, n_zoom: int, with_features: bool, dpi: int = DPI) -> tuple[int, int]:
    """``(width, height)`` in pixels of the figure :func:`render_sample` draws.

    Width: one main panel per variant. Height: the title band, the main row, one zoom row per two
    zoomed objects (each zoom panel is half a main panel), and the feature row if any.
    """
    w = n_variants * MAIN_PANEL_IN
    h = TITLE_IN + MAIN_PANEL_IN + math.ceil(n_zoom / 2) * ZOOM_PANEL_IN + (FEATURE_ROW_IN if with_features else 0.0)
    return int(round(w * dpi)), int(round(h * dpi))


def instance_displacement(sample: Sample) -> NDArrayF64:
    """``(M,)`` metres each instance's box center moves from the oldest sweep with a box to the keyframe.

    The dynamic flag's measure (:func:`nusc_flowgt.gt.motion.center_displacement`, docs/design.md
    section 3) on ``boxes_sweep``, NaN where the instance has no keyframe box or no earlier box.
    """
    c = sample.boxes_sweep[..., :3]
    return center_displacement(c, np.isfinite(c).all(axis=2), missing=np.nan)


def pick_zoom_instances(sample: Sample, n: int = MAX_ZOOM, min_points: int = MIN_ZOOM_POINTS,
                        view_range: float = VIEW_RANGE_M) -> list[int]:
    """The up to ``n`` dynamic annotated instances that move most over the window, fastest first.

    Only instances with at least ``min_points`` points and a keyframe center inside the view.
    """
    disp = instance_displacement(sample)
    npts = np.bincount(sample.instance[sample.instance >= 0], minlength=len(sample.instance_tokens))
    inside = np.all(np.abs(sample.boxes[:, :2]) <= view_range, axis=1) if len(disp) else np.zeros(0, bool)
    ok = sample.instance_dynamic & sample.instance_annotated & (npts >= min_points) & np.isfinite(disp) & inside
    idx = np.flatnonzero(ok)
    return [int(i) for i in idx[np.argsort(-disp[idx], kind="stable")][:n]]


def pick_sample(reader: Any, split: str | None = None) -> str:
    """The token of the sample of ``split`` with the most points on dynamic objects (from the infos only).

    Args:
        reader: a :class:`nusc_flowgt.io.BuildReader`.
        split: a split of the build (default: ``val``, ``mini_val``, or the build's first split).
    """
    from nusc_flowgt.errors import FlowGTError

    splits = list(reader.splits)
    if split is None:
        split = next((s for s in ("val", "mini_val") if s in splits), splits[0] if splits else None)
    if split not in splits:
        raise FlowGTError(f"split {split!r} is not in the build {reader.out}: it has {splits}")
    t = reader.infos(split).select(["token", "instance_dynamic", "instance_annotated",
                                    "instance_num_points"]).to_pydict()
    if not t["token"]:
        raise FlowGTError(f"split {split!r} of {reader.out} has no samples; pass --sample")
    score = [sum(n for d, a, n in zip(dyn, ann, npts) if d and a)
             for dyn, ann, npts in zip(t["instance_dynamic"], t["instance_annotated"], t["instance_num_points"])]
    return str(t["token"][int(np.argmax(score))])


def heading_spread(xyz: NDArrayFloat, yaw: float) -> float:
    """Extent (m) of ``(P, 3)`` points along the heading ``yaw`` (max - min of the projection).

    For a rigid object's points gathered over a window it is the object's length plus the shadow;
    after exact rectification it is at most the length (plus the membership margin).
    """
    p = np.asarray(xyz, dtype=np.float64)
    if p.shape[0] == 0:
        return math.nan
    s = p[:, 0] * math.cos(yaw) + p[:, 1] * math.sin(yaw)
    return float(s.max() - s.min())


def sample_variants(sample: Sample, predicted_flow: NDArrayFloat | None = None) -> list[Variant]:
    """The EMC points, the GT-rectified points and (optionally) the predicted-rectified points.

    Args:
        sample: the sample (points in W).
        predicted_flow: ``(N, 3)`` predicted offsets in W (0 where the model predicts no motion).
    """
    p = sample.points[:, :3].astype(np.float64)
    out = [Variant("EMC input: points colored by time lag", p),
           Variant("after GT rectification  p + o_gt", p + sample.flow.astype(np.float64))]
    if predicted_flow is not None:
        f = np.asarray(predicted_flow, dtype=np.float64)
        if f.shape != p.shape:
            raise ValueError(f"predicted_flow must be {p.shape}, got {f.shape}")
        out.append(Variant("after predicted rectification  p + o_pred", p + f))
    return out


def _draw_boxes(ax: Any, boxes: NDArrayFloat, dynamic: NDArrayBool, lw: float, style: str = "-",
                alpha: float = 1.0) -> None:
    from matplotlib.collections import LineCollection

    if len(boxes) == 0:
        return
    corners = box_corners_bev(boxes)                                  # (M, 4, 2) CCW from (+l, -w)
    loops = np.concatenate([corners, corners[:, :1]], axis=1)
    front = corners[:, [0, 1]].mean(axis=1)
    heads = np.stack([np.asarray(boxes)[:, :2], front], axis=1)
    colors = np.where(np.asarray(dynamic, dtype=bool)[:, None], np.array([[0.85, 0.1, 0.1, alpha]]),
                      np.array([[0.25, 0.25, 0.25, alpha]]))
    ax.add_collection(LineCollection(list(loops), colors=colors, linewidths=lw, linestyles=style, zorder=4))
    ax.add_collection(LineCollection(list(heads), colors=colors, linewidths=lw, linestyles=style, zorder=4))


def _scatter(ax: Any, xyz: NDArrayF64, lag: NDArrayF64, fg: NDArrayBool, window: tuple[float, float, float, float],
             vmax: float, sizes: tuple[float, float], cmap: str) -> Any:
    """Background points small and light grey; object points larger, on top, coloured by time lag."""
    x0, x1, y0, y1 = window
    inside = (xyz[:, 0] >= x0) & (xyz[:, 0] <= x1) & (xyz[:, 1] >= y0) & (xyz[:, 1] <= y1)
    bg = inside & ~fg
    ax.scatter(xyz[bg, 0], xyz[bg, 1], c=BACKGROUND_COLOR, s=sizes[0], linewidths=0, zorder=1, rasterized=True)
    sel = inside & fg
    order = np.flatnonzero(sel)[np.argsort(-lag[sel], kind="stable")]   # keyframe points drawn last
    return ax.scatter(xyz[order, 0], xyz[order, 1], c=lag[order], s=sizes[1], cmap=cmap, vmin=0.0, vmax=vmax,
                      linewidths=0, zorder=2, rasterized=True)


@dataclass
class _Canvas:
    """A figure and its size in inches; ``cell`` places a square axes in a cell of the layout."""

    fig: Any
    w_in: float
    h_in: float

    def cell(self, x: float, top: float, w: float, h: float, title_in: float) -> Any:
        """A square axes centred in the cell (inches from the left / top), below a title band."""
        side = min(w - 2 * PAD_IN, h - title_in - PAD_IN)
        x0 = x + (w - side) / 2
        y0 = self.h_in - top - title_in - side
        return self.fig.add_axes((x0 / self.w_in, y0 / self.h_in, side / self.w_in, side / self.h_in))


@dataclass
class _Colouring:
    """What every panel colours by: per point ``(N,)`` time lag (s) and object membership, the colour
    scale's top, and per instance ``(M,)`` annotated / dynamic flags."""

    lag: NDArrayF64
    fg: NDArrayBool
    vmax: float
    ann: NDArrayBool
    dyn: NDArrayBool

    @classmethod
    def of(cls, sample: Sample) -> "_Colouring":
        lag = sample.points[:, 4].astype(np.float64)
        return cls(lag, sample.instance >= 0, max(float(lag.max()) if lag.size else 0.0, 0.05),
                   sample.instance_annotated, sample.instance_dynamic)


def render_sample(sample: Sample, png: Path | str, *, predicted_flow: NDArrayFloat | None = None,
                  feature_images: Mapping[str, NDArrayFloat] | None = None,
                  feature_extent: Sequence[float] | None = None, view_range: float = VIEW_RANGE_M,
                  n_zoom: int = MAX_ZOOM, title: str | None = None, dpi: int = DPI) -> RenderResult:
    """Draw the sample's Figure 1 (see the module docstring) into ``png``.

    Args:
        sample: a built sample (points, flows, boxes in W).
        png: output path (parents created).
        predicted_flow: ``(N, 3)`` predicted offsets in W, adds the "predicted" variant.
        feature_images: name -> ``(H, W)`` BEV image (row = y index from ``y_min``, column = x index).
        feature_extent: ``(x_min, x_max, y_min, y_max)`` of the feature images, metres in W.
        view_range: half size of the main panels' view, metres.
        n_zoom: at most this many zoomed objects (fastest dynamic ones; fewer if the sample has fewer).
        title: figure title (default: scene, token and counts).
        dpi: pixels per inch.

    Returns:
        :class:`RenderResult`.
    """
    from matplotlib.figure import Figure   # a bare Figure renders with Agg; no pyplot state

    variants = sample_variants(sample, predicted_flow)
    zoom = pick_zoom_instances(sample, n_zoom, view_range=view_range)
    feats = dict(feature_images or {})
    if feats and feature_extent is None:
        raise ValueError("feature_extent is needed with feature_images")
    w_px, h_px = figure_size(len(variants), len(zoom), bool(feats), dpi)
    canvas = _Canvas(Figure(figsize=(w_px / dpi, h_px / dpi), dpi=dpi), w_px / dpi, h_px / dpi)
    canvas.fig.patch.set_facecolor("white")
    col = _Colouring.of(sample)
    _draw_header(canvas, sample, title)
    _draw_main_panels(canvas, sample, variants, zoom, col, view_range, feature_extent)
    spreads = _draw_zooms(canvas, sample, variants, zoom, col)
    if feats:
        top = TITLE_IN + MAIN_PANEL_IN + math.ceil(len(zoom) / 2) * ZOOM_PANEL_IN
        _draw_features(canvas, sample, feats, [float(e) for e in feature_extent], top, col)  # type: ignore[union-attr]
    out = Path(png)
    out.parent.mkdir(parents=True, exist_ok=True)
    canvas.fig.savefig(out, dpi=dpi, facecolor="white")
    return RenderResult(path=out, width_px=w_px, height_px=h_px, zoom_instances=zoom, spreads=spreads)


def _draw_header(canvas: _Canvas, sample: Sample, title: str | None) -> None:
    """The title band: the sample's counts (or ``title``) and how to read the figure."""
    ann, dyn = sample.instance_annotated, sample.instance_dynamic
    n_dyn_pts = int(np.sum(sample.segment == Segment.DYNAMIC_FG))
    head = canvas.fig.add_axes((0.0, 1.0 - TITLE_IN / canvas.h_in, 1.0, TITLE_IN / canvas.h_in))
    head.axis("off")
    head.text(0.008, 0.72, title or (f"{sample.scene}, sample {sample.token[:12]}: {sample.num_sweeps} sweeps, "
                                     f"{len(sample.points):,} points, {int(ann.sum())} objects "
                                     f"({int((dyn & ann).sum())} dynamic, {n_dyn_pts:,} dynamic points)"),
              fontsize=11, fontweight="bold", va="center", transform=head.transAxes)
    head.text(0.008, 0.28, "BEV in W: x right, y up, ego at the origin (triangle). Object points colored by time "
                           "lag, background grey; keyframe boxes red = dynamic, grey = static.\nZooms: dashed = "
                           "box at the oldest sweep; spread = extent of the object's points along its heading "
                           "(at most its length l once the shadow is gone).",
              fontsize=8, va="center", transform=head.transAxes, color="0.2", linespacing=1.3)


def _draw_main_panels(canvas: _Canvas, sample: Sample, variants: Sequence[Variant], zoom: Sequence[int],
                      col: _Colouring, view_range: float, feature_extent: Sequence[float] | None) -> None:
    """One panel per variant over ``+-view_range`` m, the zoomed objects numbered; the time-lag colour bar."""
    fig, fig_w, fig_h = canvas.fig, canvas.w_in, canvas.h_in
    window = (-view_range, view_range, -view_range, view_range)
    sc = None
    for v, var in enumerate(variants):
        ax = canvas.cell(v * MAIN_PANEL_IN, TITLE_IN, MAIN_PANEL_IN, MAIN_PANEL_IN, 0.3)
        sc = _scatter(ax, var.xyz, col.lag, col.fg, window, col.vmax, (0.08, 0.8), TIME_LAG_CMAP)
        _draw_boxes(ax, sample.boxes[col.ann], col.dyn[col.ann], 0.8)
        ax.plot([0], [0], marker="^", color="k", markersize=7, zorder=5)
        if feature_extent is not None and v == len(variants) - 1:   # the model's BEV range
            e = [float(x) for x in feature_extent]
            ax.plot([e[0], e[1], e[1], e[0], e[0]], [e[2], e[2], e[3], e[3], e[2]], ls=":", lw=1.0, color="0.3")
            ax.text(e[0] + 0.5, e[3] - 0.5, "model range", fontsize=7, va="top", color="0.3")
        for i, j in enumerate(zoom):
            b = sample.boxes[j]
            ax.annotate(f"#{i + 1}", (b[0], b[1]), xytext=(7, 7), textcoords="offset points", fontsize=10,
                        fontweight="bold", color="0.05", zorder=6)
        ax.set_xlim(window[0], window[1])
        ax.set_ylim(window[2], window[3])
        ax.set_title(var.title, fontsize=11, pad=4)
        ax.tick_params(labelsize=7)
    if sc is not None:
        cax = fig.add_axes((1.0 - 2.2 / fig_w, 1.0 - 0.42 * TITLE_IN / fig_h, 2.0 / fig_w, 0.1 / fig_h))
        cb = fig.colorbar(sc, cax=cax, orientation="horizontal")
        cb.ax.set_title("time lag t_keyframe - t_sweep (s)", fontsize=8, pad=2)
        cb.ax.tick_params(labelsize=7)
        if cb.solids is not None:   # set by colorbar() for a scatter mappable
            cb.solids.set_alpha(1.0)


def _draw_zooms(canvas: _Canvas, sample: Sample, variants: Sequence[Variant], zoom: Sequence[int],
                col: _Colouring) -> list[list[float]]:
    """Two zoomed objects per row, each in every variant; returns the spreads, ``[zoom][variant]`` m."""
    nv = len(variants)
    disp = instance_displacement(sample)
    spreads: list[list[float]] = []
    top0 = TITLE_IN + MAIN_PANEL_IN
    for i, j in enumerate(zoom):
        b = sample.boxes[j]
        oldest = _oldest_box(sample, j)
        mid = b[:2] if oldest is None else (b[:2] + oldest[:2]) / 2
        half = max(4.0, 0.5 * max(b[3], b[4]) + 0.5 * float(np.nan_to_num(disp[j])) + 1.5)
        win = (mid[0] - half, mid[0] + half, mid[1] - half, mid[1] + half)
        mine = sample.instance == j
        sp = []
        for v, var in enumerate(variants):
            x = ((i % 2) * nv + v) * ZOOM_PANEL_IN
            ax = canvas.cell(x, top0 + (i // 2) * ZOOM_PANEL_IN, ZOOM_PANEL_IN, ZOOM_PANEL_IN, 0.42)
            _scatter(ax, var.xyz, col.lag, col.fg, win, col.vmax, (0.5, 4.0), TIME_LAG_CMAP)
            _draw_boxes(ax, sample.boxes[col.ann], col.dyn[col.ann], 1.3)
            if oldest is not None:
                _draw_boxes(ax, oldest[None], np.array([True]), 1.0, style="--", alpha=0.6)
            spread = heading_spread(var.xyz[mine], float(b[6]))
            sp.append(spread)
            ax.set_xlim(win[0], win[1])
            ax.set_ylim(win[2], win[3])
            ax.set_xticks([])
            ax.set_yticks([])
            name = ("EMC", "GT rectified", "predicted")[v]
            ax.set_title(f"#{i + 1} {sample.instance_class[j]}, moved {disp[j]:.1f} m\n{name}: spread "
                         f"{spread:.1f} m (l = {b[4]:.1f} m)", fontsize=7.5, pad=2, linespacing=1.1)
        spreads.append(sp)
    return spreads


def _draw_features(canvas: _Canvas, sample: Sample, feats: Mapping[str, NDArrayFloat], ext: list[float],
                   top: float, col: _Colouring) -> None:
    """One row of BEV feature images (extent ``ext`` = x_min, x_max, y_min, y_max in W) with the boxes."""
    width = canvas.w_in / len(feats)
    for f, (name, img) in enumerate(feats.items()):
        ax = canvas.cell(f * width, top, width, FEATURE_ROW_IN, 0.3)
        im = np.asarray(img, dtype=np.float64)
        hi = float(np.percentile(im, 99.5)) if im.size else 1.0
        ax.imshow(im, origin="lower", extent=ext, cmap="magma", vmin=0.0, vmax=hi if hi > 0 else 1.0,
                  interpolation="nearest")
        _draw_boxes(ax, sample.boxes[col.ann], col.dyn[col.ann], 0.6)
        ax.set_xlim(ext[0], ext[1])
        ax.set_ylim(ext[2], ext[3])
        ax.set_title(f"{name} (L2 norm over channels)", fontsize=10, pad=3)
        ax.set_xticks([])
        ax.set_yticks([])


def _oldest_box(sample: Sample, j: int) -> NDArrayF64 | None:
    """The instance's box at the oldest sweep that has one (None if only the keyframe has one)."""
    bs = sample.boxes_sweep[j]
    has = np.flatnonzero(np.isfinite(bs).all(axis=1))
    if has.size == 0 or has.max() == 0:
        return None
    result: NDArrayF64 = bs[has.max()]
    return result


__all__ = ["RenderResult", "Variant", "figure_size", "heading_spread", "instance_displacement", "pick_sample",
           "pick_zoom_instances", "render_sample", "sample_variants"]
