"""How the ground truth of a build is derived (:class:`GTConfig`, recorded in its manifest)."""
from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from nusc_flowgt.errors import FlowGTError
from nusc_flowgt.gt.interp import check_interp_options


@dataclass(frozen=True)
class GTConfig:
    """How the ground truth is derived (recorded in a build's manifest).

    Attributes:
        interp: box interpolator between keyframes, ``"linear"`` (center lerp + quaternion slerp,
            equal to the devkit's ``get_boxes``) or ``"cubic"`` (cubic Hermite centers through the
            neighbouring keyframes + slerp); see :mod:`nusc_flowgt.gt.interp`.
        outside: policy before the first / after the last annotation: ``"extrapolate"`` (constant
            velocity and turn rate from the 2 nearest annotations; 1 annotation -> hold) or ``"hold"``
            (what ``get_boxes`` does). Under ``"hold"`` an instance that appeared between keyframes
            does not move before its first annotation: flows 0 there and no displacement from them.
        box_margin: m, the side faces and the top face of every box are pushed out by this much for
            membership. 0.1 m covers the HDL-32E range noise (about 2 cm), annotation looseness of a
            few cm and the sub-decimetre error of interpolating between 2 Hz keyframes at urban
            speeds, while staying well under the gap between parked cars and taking in only a thin
            ring of ground around a box's footprint.
        box_margin_below: m, the bottom face is pushed down by this much (docs/design.md section 3).
            0 by default: a box's bottom sits on the ground, so any margin below takes in the ground
            returns under the whole footprint (measured with ``flowgt audit``: docs/design.md).
            Builds recorded before this option used ``box_margin`` below too
            (:meth:`from_dict` reads them so).
        dynamic_threshold: m, an instance is dynamic if its box center moves more than this between
            the oldest sweep of the window where it has a box and the keyframe.
        extrapolated_valid: whether motions (and flows) from EXTRAPOLATED / HELD boxes of annotated
            instances count as valid.
    """

    interp: str = "linear"
    outside: str = "extrapolate"
    box_margin: float = 0.1
    box_margin_below: float = 0.0
    dynamic_threshold: float = 0.5
    extrapolated_valid: bool = True

    def __post_init__(self) -> None:
        check_interp_options(self.interp, self.outside)
        if not (math.isfinite(self.box_margin) and self.box_margin >= 0):
            raise FlowGTError(f"--box-margin must be a finite number of metres >= 0, got {self.box_margin}")
        if not (math.isfinite(self.box_margin_below) and self.box_margin_below >= 0):
            raise FlowGTError(
                f"--box-margin-below must be a finite number of metres >= 0, got {self.box_margin_below}")
        if not (math.isfinite(self.dynamic_threshold) and self.dynamic_threshold >= 0):
            raise FlowGTError(
                f"--dynamic-threshold must be a finite number of metres >= 0, got {self.dynamic_threshold}")

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> GTConfig:
        """The config as recorded in a manifest (``dataclasses.asdict`` form). A record without
        ``box_margin_below`` (builds from before that option) enlarged the bottom face by ``box_margin``
        too, and is read so."""
        fields = dict(d)
        if "box_margin_below" not in fields and "box_margin" in fields:
            fields["box_margin_below"] = fields["box_margin"]
        return cls(**fields)
