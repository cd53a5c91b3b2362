"""Where the road is (SPEC 2, SPEC 20): lanes that exist over a stretch of positions.

``lane_extents`` gives each lane its first and last position (an exit lane, a merge lane that ends); by
default every lane spans the whole road. A cell where its lane does not exist is not road, by SPEC 2's
off-road rule, exactly as a cell past the road's edge: the move caps a position past its lane's last one,
as it caps one past the road's last position, and clips a lane change into a lane that has not begun yet
(or ended behind the car) back toward the lane it came from, as it clips one past the outer lane
(:func:`onto_lanes`); the cost of SPEC 3 sees the raw next
cell off the road there (:func:`on_road`). Without ``lane_extents`` both are exactly the edges' rules.

Tensors of any shape in, the same shape out: ``p``, ``y`` positions and lanes (integers or floats).
"""
from __future__ import annotations

import torch

from ..config import ScenarioConfig


def lane_bounds(config: ScenarioConfig, device=None) -> tuple:
    """``(first [L], last [L])`` int64: the first and last position of each lane."""
    ext = torch.tensor([config.lane_extent(y) for y in range(config.lanes)], dtype=torch.long, device=device)
    return ext[:, 0], ext[:, 1]


def on_road(config: ScenarioConfig, p: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """bool, the shape of ``p``: cell [p, y] is road (inside the edges, and its lane exists at p)."""
    inside = (y >= 0) & (y < config.lanes) & (p >= 0) & (p < config.positions)
    if not config.lane_extents:
        return inside
    first, last = lane_bounds(config, p.device)
    lane = y.clamp(0, config.lanes - 1).long()
    return inside & (p >= first[lane]) & (p <= last[lane])


def onto_lanes(config: ScenarioConfig, p: torch.Tensor, y: torch.Tensor, p2: torch.Tensor, y2: torch.Tensor) -> tuple:
    """``(p2, y2)`` of a move from [p, y] to [p2, y2] (inside the road's edges already) on the lanes that exist: a
    lane change into a lane that has not begun by p2, or has ended before p, falls back one lane at a time toward
    y (as a change past the outer lane is clipped); then p2 is capped at the last position of its lane (as at the
    road's last position). Unchanged without ``lane_extents``."""
    if not config.lane_extents:
        return p2, y2
    first, last = lane_bounds(config, p2.device)
    p, y = p.expand_as(p2), y.expand_as(y2)
    for _ in range(2):  # a move changes at most two lanes (both players' contributions)
        lane = y2.long()
        gone = (y2 != y) & ((p2 < first[lane]) | (last[lane] < p))
        y2 = torch.where(gone, y2 - torch.sign(y2 - y), y2)
    return torch.minimum(p2, last[y2.long()].to(p2.dtype)), y2
