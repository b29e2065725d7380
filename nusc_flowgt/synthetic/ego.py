"""The ego's drive through a synthetic scene: cruise, brake to the stop line, wait, pull away.

The ego origin (rear axle, on the ground) follows the main road's forward lane to the
intersection, then turns left or right through a circular fillet or goes straight on. All in
the scene's local frame ``L``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from nusc_flowgt.synthetic.paths import Path, SpeedProfile
from nusc_flowgt.synthetic.roads import Lanes
from nusc_flowgt.synthetic.state import EGO_CENTER_AHEAD, EGO_SIZE, LANE_OFFSET, STOP_LINE


@dataclass(frozen=True)
class EgoDrive:
    """The ego's path and schedule.

    Attributes:
        lane: the main road's forward lane (``"M_fwd"``), where the drive starts.
        path, s0, profile: the ego origin is at ``path.pose(s0 + profile.at(t)[0])`` at time ``t``.
        cruise_speed: speed before braking (m/s).
        turn: ``"left"``, ``"right"`` or ``"straight"`` at the intersection.
    """

    lane: Path
    path: Path
    s0: float
    profile: SpeedProfile
    cruise_speed: float
    turn: str


def ego_drive(rng: np.random.Generator, lanes: Lanes, duration: float) -> EgoDrive:
    """The ego cruises at 7-10 m/s, brakes (2-3 m/s2) to stop with its front at the stop line, waits
    until at least mid-scene and pulls away (1.2-2 m/s2) to 6-9 m/s through its turn.

    Braking starts at 0.3 ``duration`` at the latest, earlier so that the stop is over 40 m past the
    start. Draws, in order: cruise speed, braking, acceleration, final speed, the turn, the wait,
    then (when turning) the fillet radius.

    Args:
        rng: the scene's generator.
        lanes: the roads.
        duration: scene length (s).
    """
    v_c = rng.uniform(7.0, 10.0)
    a_b = rng.uniform(2.0, 3.0)
    a_a = rng.uniform(1.2, 2.0)
    v_2 = rng.uniform(6.0, 9.0)
    turn = str(rng.choice(["left", "right", "straight"], p=[0.4, 0.4, 0.2]))
    ego_lane = lanes.lanes["M_fwd"]
    si = lanes.s_int["M_fwd"]
    s_stop = si - STOP_LINE - (EGO_CENTER_AHEAD + EGO_SIZE[1] / 2)
    t_b = 0.3 * duration
    t_b = min(t_b, max(0.0, (s_stop - 40.0 - v_c * v_c / (2 * a_b)) / v_c))
    u_stop = v_c * t_b + v_c * v_c / (2 * a_b)
    t_stop = t_b + v_c / a_b
    t_go = max(t_stop + rng.uniform(1.0, 2.5), 0.5 * duration)
    ego_profile = SpeedProfile(v_c, (t_b, v_c / a_b, t_go - t_stop, v_2 / a_a), (0.0, -a_b, 0.0, a_a))
    ego_s0 = s_stop - u_stop
    if turn == "right":
        ego_path = ego_lane.turn_at(si - LANE_OFFSET, -math.pi / 2, rng.uniform(5.5, 6.5), 300.0)
    elif turn == "left":
        ego_path = ego_lane.turn_at(si + LANE_OFFSET, math.pi / 2, rng.uniform(8.0, 9.5), 300.0)
    else:
        ego_path = ego_lane
    return EgoDrive(lane=ego_lane, path=ego_path, s0=float(ego_s0), profile=ego_profile, cruise_speed=v_c, turn=turn)
