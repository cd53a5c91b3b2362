"""Traffic: other vehicles on the road, and the per-stage tables of a plan among them (SPEC 14).

A vehicle (p, y, v) is at cell [p + k v, y] at episode step k. A plan made at episode step k sees,
at its stage tau, the vehicles of step k + tau (exact for constant-speed vehicles). What that adds
to the game, for every (x, a, b) of one stage (``[S, mL, mF]``; the stage axis first: ``[T, ...]``):

* :func:`collisions` -- the move from step k to k + 1 meets a vehicle: the ego goes from [p, y] to
  [p', y'] (SPEC 2, steps 2-3), the vehicle from q to q + v in its lane; they collide where y' is its
  lane and [min(p, p'), max(p, p')] meets [q, q + v] (she drives into it, it drives into her, or
  they pass through each other), or where she crosses its lane sideways within [q, q + v] (under
  ``lane_change = "swept"`` also where she leaves its lane and it is ahead of p up to p', SPEC 15: a car
  4 m long parked in the cell ahead is clipped in highway-env by a lane change at every speed, an
  obstacle 2 m long only by one from standstill, :mod:`torchstack.game.swept`). A
  collision ends the episode (the DP's continuation there is 0: ``alive`` False).
* :func:`traffic_utility` -- what the vehicles cost at a stage under coefficients w: the obstacle
  term f2 of SPEC 3 at each vehicle's next position q + v, and at a collision c3 plus the value of
  a crash ever after, gamma / (1 - gamma) (c3 + c11 |p' - p_goal| + c12 |y' - y_goal|) (1000 for gamma = 1): what a
  crash in an obstacle cell costs under ``crash_cost = "distance"`` (SPEC 14: a crash is never
  cheaper than driving on).

:func:`stage_tables` puts them together for one plan. A scenario without traffic has no stage
tables: its DP is exactly the one of SPEC 4.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import torch

from ..config import ScenarioConfig
from .lanes import lane_bounds
from .scenario import FAR, CostTerms, all_states, move, obstacle_cells, obstacle_jacobian, obstacle_term


def lane_ends(config: ScenarioConfig, lanes: torch.Tensor) -> torch.Tensor:
    """The last position of each lane of ``lanes`` (int64): a vehicle past it has left the road (the road's last
    position, or where its lane ends, SPEC 20)."""
    return lane_bounds(config, lanes.device)[1][lanes]


def vehicles_at(config: ScenarioConfig, k: int) -> torch.Tensor:
    """``[n, 3]`` int64 (q, y, v) of the vehicles at episode step ``k`` that are still on the road."""
    if not config.traffic:
        return torch.zeros(0, 3, dtype=torch.long)
    c = torch.tensor(config.traffic, dtype=torch.long).view(-1, 3)
    q = c[:, 0] + k * c[:, 2]
    on = q <= lane_ends(config, c[:, 1])
    return torch.stack([q, c[:, 1], c[:, 2]], 1)[on]


def ego_moves(config: ScenarioConfig, states: torch.Tensor | None = None) -> tuple:
    """``(states [N, 3], p' [N, mL, mF], y' [N, mL, mF], first [N], last [N])``: where the ego's move of each
    (x, a, b) ends (SPEC 2, steps 2-3) and the span [min(p, p'), max(p, p')] of each state's moves, what
    :func:`collisions` checks against the vehicles of any step (computed once for many steps)."""
    states = all_states(config) if states is None else states
    p2, y2, _ = move(config, states, raw=False, jumps=False)
    first = torch.minimum(p2.amin((1, 2)), states[:, 0])
    last = torch.maximum(p2.amax((1, 2)), states[:, 0])
    return states, p2, y2, first, last


def collisions(config: ScenarioConfig, k: int, states: torch.Tensor | None = None, moves: tuple | None = None
               ) -> torch.Tensor:
    """``[S, mL, mF]`` bool: the move of (x, a, b) from episode step ``k`` to k + 1 meets a vehicle
    (module docstring); False from an obstacle cell (the car does not move there). ``moves``: :func:`ego_moves` of
    ``states``, where the caller has it. Each vehicle is checked only on the states some move of which spans a cell
    of [q, q + v] (on a long road most states' moves cannot meet it)."""
    states, p2, y2, first, last = ego_moves(config, states) if moves is None else moves
    hit = torch.zeros_like(p2, dtype=torch.bool)
    vehicles = vehicles_at(config, k)
    if not len(vehicles):
        return hit
    p_all, y_all = states[:, 0], states[:, 1]
    swept = config.lane_change != "paper"  # SPEC 15: a lane change sweeps its own lane too (swept, swept_own)
    for q, yj, v in vehicles.tolist():
        rows = ((first <= q + v) & (last >= q)).nonzero().squeeze(1)  # no move of the others meets [q, q + v]
        if not len(rows):
            continue
        q2, z2 = p2[rows], y2[rows]
        p, y = p_all[rows].view(-1, 1, 1), y_all[rows].view(-1, 1, 1)
        lo, hi = torch.minimum(p, q2), torch.maximum(p, q2)
        meets = (lo <= q + v) & (hi >= q)
        across = ((y < yj) & (yj < z2)) | ((y > yj) & (yj > z2))
        if swept:  # it leaves its own lane over the cells ahead of p up to p' (a car is longer than an obstacle)
            across = across | ((y == yj) & (z2 != y) & (lo + 1 <= q + v) & (hi >= q) & (hi > lo))
        hit[rows] |= meets & ((z2 == yj) | across)
    return hit & ~obstacle_cells(config, states).view(-1, 1, 1)


@dataclass(frozen=True)
class StageTables:
    """What traffic adds to the T stages of a plan made at episode step ``step`` (or, stacked by
    :func:`stack_stages`, of several plans: a leading dimension on ``collide`` and ``cells``)."""

    step: int
    collide: torch.Tensor
    """``[T, S, mL, mF]`` bool: the move collides with a vehicle (the episode ends)."""
    vehicles: tuple
    """Per stage, ``[n, 2]`` float64: the vehicles' next cells (q + v, y), where f2 looks for them."""
    cells: torch.Tensor = None
    """``[T, M, 2]`` float64: the same cells, one row per vehicle of the scenario (M of them), a vehicle
    that has left the road at a :data:`~torchstack.game.scenario.FAR` cell: one tensor for every stage."""

    @property
    def alive(self) -> torch.Tensor:
        """``[T, S, mL, mF]`` bool: the episode goes on after the move."""
        return ~self.collide

    def at(self, states: torch.Tensor) -> "StageTables":
        """The tables of the rows of some ``states [N]`` (``collide [T, N, mL, mF]``), as ``CostTerms.at``."""
        return StageTables(self.step, self.collide[..., states, :, :], self.vehicles, self.cells)

    def to(self, device) -> "StageTables":
        return StageTables(self.step, self.collide.to(device), tuple(v.to(device) for v in self.vehicles),
                           self.cells.to(device))


def stack_stages(stages: list) -> StageTables:
    """Several plans' stage tables as one (``collide [K, T, S, mL, mF]``, ``cells [K, T, M, 2]``): what
    :func:`traffic_utility` takes to give all their utilities in one pass (``step``: the first's). Plans
    that see different numbers of vehicles (a simulator's, SPEC 15) are padded with :data:`FAR` cells."""
    M = max(s.cells.shape[-2] for s in stages)
    pad = lambda c: torch.cat([c, c.new_full((*c.shape[:-2], M - c.shape[-2], 2), FAR)], -2)  # noqa: E731
    return StageTables(stages[0].step, torch.stack([s.collide for s in stages]), (),
                       torch.stack([pad(s.cells) for s in stages]))


def stage_tables(config: ScenarioConfig, step: int, states: torch.Tensor | None = None) -> StageTables | None:
    """The traffic of a plan made at episode step ``step`` (stage tau: the vehicles of step + tau);
    None for a scenario without traffic."""
    if not config.traffic:
        return None
    states = all_states(config) if states is None else states
    T = config.horizon
    moves = ego_moves(config, states)
    collide = torch.stack([collisions(config, step + tau, moves=moves) for tau in range(T)])
    vehicles = []
    c = torch.tensor(config.traffic, dtype=torch.long).view(-1, 3)
    cells = torch.full((T, c.shape[0], 2), FAR, dtype=torch.float64)
    for tau in range(T):
        now = vehicles_at(config, step + tau)
        vehicles.append(torch.stack([(now[:, 0] + now[:, 2]).double(), now[:, 1].double()], 1))
        q = c[:, 0] + (step + tau) * c[:, 2]
        on = q <= lane_ends(config, c[:, 1])
        cells[tau, on, 0] = (q + c[:, 2])[on].double()
        cells[tau, on, 1] = c[on, 1].double()
    return StageTables(step, collide, tuple(vehicles), cells)


def _crash_future(gamma: float) -> float:
    return gamma / (1 - gamma) if gamma < 1 else 1e3  # the discounted steps after a crash (gamma = 1: many)


def _crash(terms: CostTerms, collide: torch.Tensor, c11, c12, c3: float, gamma: float) -> torch.Tensor:
    crash = c3 + _crash_future(gamma) * (c3 + c11 * terms.distance_p + c12 * terms.distance_y)
    return -torch.where(collide & ~terms.at_obstacle, crash, torch.zeros_like(crash))


def crash_utility(terms: CostTerms, collide: torch.Tensor, w: torch.Tensor, c3: float, gamma: float) -> torch.Tensor:
    """Minus what a collision with a vehicle costs where ``collide`` (``[..., S, mL, mF]`` bool): c3 and a
    crash's future (module docstring), 0 elsewhere and in an obstacle cell; differentiable in ``w``."""
    c = w.unsqueeze(-1).unsqueeze(-1).unsqueeze(-1)
    c11, c12 = c.unbind(-4)[:2]
    return _crash(terms, collide, c11, c12, c3, gamma)


class PositionGrid(NamedTuple):
    """The distinct raw next positions (p', y') of a scenario's moves: the vehicles' obstacle term depends
    on (x, a, b) only through them, so :func:`traffic_utility` computes it once per cell (a few hundred)
    and gathers it to every move (S x mL x mF of them). Named as :class:`CostTerms`' fields, so that
    :func:`~torchstack.game.scenario.obstacle_term` takes it for a scenario's terms."""

    index: torch.Tensor
    """``[..., S, mL, mF]`` int64: the cell of each move's raw next position."""
    next_p: torch.Tensor
    """``[G]`` float64: each cell's p'."""
    next_y: torch.Tensor
    """``[G]`` float64: each cell's y'."""

    def at(self, states: torch.Tensor) -> "PositionGrid":
        """The grid of the rows of some ``states`` (``index`` only), as ``CostTerms.at``."""
        return PositionGrid(self.index[states], self.next_p, self.next_y)


def position_grid(terms: CostTerms) -> PositionGrid:
    """The :class:`PositionGrid` of a scenario's cost terms (computed once per road)."""
    cells, index = torch.unique(torch.stack([terms.next_p, terms.next_y], -1).reshape(-1, 2), dim=0,
                                return_inverse=True)
    return PositionGrid(index.view(terms.next_p.shape), cells[:, 0].contiguous(), cells[:, 1].contiguous())


def _on_moves(on_grid: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """``on_grid [..., G]`` at each move's cell, ``index [I..., S, mL, mF]`` (I broadcast to on_grid's leading
    dimensions): ``[..., S, mL, mF]``."""
    flat = index.flatten(-3)
    lead = torch.broadcast_shapes(on_grid.shape[:-1], flat.shape[:-1])
    out = on_grid.expand(*lead, on_grid.shape[-1]).gather(-1, flat.expand(*lead, flat.shape[-1]))
    return out.view(*lead, *index.shape[-3:])


def traffic_utility(terms: CostTerms, stages: StageTables, w: torch.Tensor, c3: float, gamma: float,
                    grid: PositionGrid | None = None) -> torch.Tensor:
    """``[T, S, mL, mF]``: minus what the vehicles cost at each stage (module docstring), differentiable
    in w = (c11, c12, c21, c22, c23, c4); ``[..., K..., T, S, mL, mF]`` for ``w [..., 6]`` and stacked
    stage tables ``collide [K..., T, S, mL, mF]`` (:func:`stack_stages`). One pass over the scenario's
    vehicles (:func:`~torchstack.game.scenario.obstacle_term` at their next cells, every stage at once):
    on every move, or with ``grid`` (:func:`position_grid` of the same rows as ``terms``) once per cell of
    the moves' raw next positions and gathered (the same values; issue 28's online step)."""
    lead = stages.collide.dim() - 4
    c = w.reshape(*w.shape[:-1], *(1,) * lead, 6, 1, 1, 1, 1)  # [..., K..., 6, T, S, mL, mF] broadcast
    c11, c12, c21, c22, c23, _ = c.unbind(-5)
    if grid is None:
        cost = obstacle_term(terms, c21, c22, c23, c3, stages.cells.unsqueeze(-3))  # cells [K..., T, 1, M, 2]
    else:  # once per distinct set of the vehicles' cells (plans made at one step share theirs), on the grid
        sets, which = torch.unique(stages.cells.flatten(0, -3), dim=0, return_inverse=True)  # [U, M, 2]
        g21, g22, g23 = w.reshape(*w.shape[:-1], 6, 1, 1, 1).unbind(-4)[2:5]  # [..., 1, 1, 1]: d is [..., U, 1, G]
        on_grid = obstacle_term(grid, g21, g22, g23, c3, sets)[..., 0, :][..., which, :]  # [..., K... T, G]
        cost = _on_moves(on_grid.view(*on_grid.shape[:-2], *stages.cells.shape[:-2], -1), grid.index)
    cost = torch.where(terms.at_obstacle, torch.zeros_like(cost), cost)  # a crashed car meets no one
    return _crash(terms, stages.collide, c11, c12, c3, gamma) - cost


def traffic_jacobian(terms: CostTerms, stages: StageTables, w: torch.Tensor, gamma: float,
                     tau: int = 0) -> torch.Tensor:
    """d/dw ``[S, mL, mF, 6]`` of :func:`traffic_utility` at stage ``tau`` at one ``w [6]``, in closed form:
    the obstacle term's (:func:`~torchstack.game.scenario.obstacle_jacobian`) at the vehicles' next
    cells, and -gamma / (1 - gamma) (|p' - p_goal|, |y' - y_goal|) for c11, c12 where the move meets a
    vehicle; 0 from an obstacle cell."""
    d21, d22, d23 = obstacle_jacobian(terms, w, stages.cells[tau])
    zero = torch.zeros_like(d21)
    hit = stages.collide[tau] & ~terms.at_obstacle
    future = _crash_future(gamma)
    d11 = torch.where(hit, -future * terms.distance_p, zero)
    d12 = torch.where(hit, -future * terms.distance_y, zero)
    J = torch.stack([d11, d12, d21, d22, d23, zero], -1)
    return torch.where(terms.at_obstacle.unsqueeze(-1), torch.zeros_like(J), J)
