"""The goal as a set of states (SPEC 1, SPEC 20): one concept, read from the config in one place.

``config.goal`` is a state, a cell at any speed, a list of them or lane and position ranges
(:mod:`torchstack.config.goal`); the game sees it as :func:`goal_mask` ``[S]`` bool (``Tables.goal_mask``):
q is paid there, under ``arrival`` a drive ends there (SPEC 4a), and a drive has reached the goal when it
enters it. The distance term f1 of SPEC 3 is the distance to the goal's cells (0 inside; the road goes on
beyond them): :func:`goal_offsets`. For the paper's goal [9, 0, 0] both are SPEC 1's and SPEC 3's, to the bit.
"""
from __future__ import annotations

import torch

from ..config import ScenarioConfig


def goal_mask(config: ScenarioConfig, states: torch.Tensor) -> torch.Tensor:
    """``[S]`` bool: the states ``states [S, 3]`` ([p, y, v] each) that are in the goal."""
    mask = torch.zeros(states.shape[0], dtype=torch.bool, device=states.device)
    for p, y, v in config.goal_entries():
        here = (states[:, 0] == p) & (states[:, 1] == y)
        mask |= here if v is None else here & (states[:, 2] == v)
    return mask


def goal_offsets(config: ScenarioConfig, p: torch.Tensor, y: torch.Tensor) -> tuple:
    """``(|p - p_g|, |y - y_g|)``, each the shape of ``p`` (float): the offsets of cell [p, y] to the goal's
    nearest cell [p_g, y_g] (fewest position and lane steps; of equally near cells the one fewer positions
    away, then the first in position order): f1 = c11 |p - p_g| + c12 |y - y_g| is 0 inside the goal and
    linear in the coefficients. One cell: the offsets to it."""
    best_p = best_y = None
    for pg, yg in config.goal_cells():
        dp, dy = (p - pg).abs(), (y - yg).abs()
        if best_p is None:
            best_p, best_y = dp, dy
            continue
        d, best = dp + dy, best_p + best_y
        nearer = (d < best) | ((d == best) & (dp < best_p))
        best_p, best_y = torch.where(nearer, dp, best_p), torch.where(nearer, dy, best_y)
    return best_p, best_y
