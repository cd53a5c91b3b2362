"""SPEC 15's lane-change rules for the game (``lane_change = "swept"``, ``"swept_own"``): what a car in a simulator
sweeps.

SPEC 2 checks a lane change only at its next cell. A car in highway-env sweeps more (measured with one
obstacle at each cell around a lane change, docs/highway.md): the rule here is the conservative union
of what crashed there. It is applied inside the game's move (:func:`torchstack.game.scenario.move`),
on tensors ``[S, mL, mF]`` of every (x, a, b):

* :func:`at_most_one_lane_per_cell` -- a car changes at most one lane per cell it moves (none standing
  still: it cannot drive sideways; at 5 m/s it does not cross two lanes in a second);
* :func:`combined_targets` -- the lane and speed one (x, a, b) asks of a car in a simulator (the targets a
  world's ego is commanded to: highway-env's, SUMO's), under the first rule;
* :func:`wish_utility` -- a simulator's driver as a stage utility: what she wants of the lane and speed at each
  state, scored at the combined targets of every (a, b) (highway-env's and SUMO's drivers as driver types);
* :func:`swept_lane_change` -- a lane change from p to p' meets the first obstacle, nearest first (by
  position, then by lane from its own), among the target lane's and the crossed lanes' cells
  p <= q <= p' and its own lane's p < q < p' -- from standstill (v = 0) p < q <= p' -- and stops there at
  speed 0. (From standstill: a car that has just stopped stands up to a metre past its cell's centre in
  highway-env, and a lane change from there clips an obstacle in its own lane's next cell,
  ``experiments/swept_standstill.py``; SPEC 19.) Under ``swept_own`` its own lane's p < q <= p' at every speed:
  SUMO's car keeps to its own lane for the first half of a lane change, and at 5 m/s its front reaches an
  obstacle in its own lane's next cell before that (``experiments/sumo_swept.py``, SPEC 21).

The vehicles' part (SPEC 14's collisions) is :func:`torchstack.game.traffic.collisions`'.
"""
from __future__ import annotations

import torch

from ..config import STOP, ScenarioConfig

_DV = (0, 1, -1, 0, 0, 0)
_DY = (0, 0, 0, 1, -1, 0)


def combined_targets(scenario: ScenarioConfig, y: int, v: int, a: int, b: int) -> tuple:
    """``(y', v')``: the lane and speed index that SPEC 2 gives (x, a, b) before the car moves (steps 2-3):
    dy and dv of both actions added, the lane clipped to the road and the speed to its levels; under a
    stop (either player's) the same lane and speed 0. A car changes at most one lane per cell it moves
    (standing still it cannot drive sideways, and at 5 m/s it does not cross two lanes in a second):
    the rule of ``lane_change = "swept"``."""
    if a == STOP or b == STOP:
        return y, 0
    v2 = min(max(v + _DV[a] + _DV[b], 0), scenario.velocities - 1)
    dy = max(-v2, min(v2, _DY[a] + _DY[b]))
    return min(max(y + dy, 0), scenario.lanes - 1), v2


def wish_utility(tables, wish, crash: float) -> torch.Tensor:
    """``[S, mL, mF]`` float64: her stage utility from what she wants at each state. ``wish(s, p, y, v)`` is called
    at every state off the obstacles and gives the function ``u(y', v')`` of the combined targets
    (:func:`combined_targets`) that scores each pair (a, b) there; a move the game sends into an obstacle cell, and
    every step in one, costs ``crash``. ``tables``: the game's (:class:`~torchstack.game.scenario.Tables`)."""
    from .scenario import all_states
    sc = tables.config
    S, mL, mF = tables.next_state.shape
    g = torch.full((S, mL, mF), -crash, dtype=torch.float64)
    obstacles = {tuple(o) for o in sc.obstacles}
    for s, (p, y, v) in enumerate(all_states(sc).tolist()):
        if (p, y) in obstacles:
            continue
        u = wish(s, p, y, v)
        for a in range(mL):
            for b in range(mF):
                if int(tables.next_state[s, a, b]) not in tables.crash_states:
                    g[s, a, b] = u(*combined_targets(sc, y, v, a, b))
    return g


def at_most_one_lane_per_cell(dy: torch.Tensor, v2: torch.Tensor) -> torch.Tensor:
    """``dy`` clipped to [-v', v'] (broadcast): the lanes a car that moves v' cells can change."""
    return torch.minimum(torch.maximum(dy, -v2), v2)


def swept_lane_change(config: ScenarioConfig, p, y, v, p2, y2, hp, hy, hit):
    """``(hp, hy, hit)``: the cell each move ends in (``hp``, ``hy``: where SPEC 2's step 4 left it) and
    whether it was stopped short of (p', y'), with the first obstacle a lane change sweeps (module
    docstring) for the moves that met none before. All ``[S, mL, mF]`` (``v``: the speed before the move)."""
    lo, hi = torch.minimum(y, y2), torch.maximum(y, y2)
    best = torch.full_like(p2, config.positions * (config.lanes + 1))  # rank of the obstacle met: p first, then lane
    # its own lane up to p' (exclusive); from standstill p' too, and under swept_own at every speed
    own_end = p2 + 1 if config.lane_change == "swept_own" else torch.where(v == 0, p2 + 1, p2)
    for op, oy in config.obstacles:
        rank = op * (config.lanes + 1) + (y - oy).abs()
        ahead = torch.where(oy == y, (p < op) & (op < own_end), (p <= op) & (op <= p2))
        met = ~hit & (y2 != y) & ahead & (lo <= oy) & (oy <= hi) & (rank < best)
        best = torch.where(met, rank, best)
        hp = torch.where(met, torch.full_like(hp, op), hp)
        hy = torch.where(met, torch.full_like(hy, oy), hy)
    return hp, hy, hit | (hp != p2) | (hy != y2)  # met before the next cell: the car stops there
