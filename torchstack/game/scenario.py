"""The scenario as tensors: dynamics and stage utilities (SPEC.md sections 2-3).

:func:`build_tables` turns a :class:`~torchstack.config.ScenarioConfig` into

* ``next_state``  ``[S, mL, mF]`` int64: the deterministic dynamics f(x, a, b) as flat indices
  (never a dense ``[S, S, mL, mF]`` transition tensor: expectations are gathers);
* ``leader_reward`` ``[S, mL, mF]`` and ``driver_reward`` ``[N, S, mL, mF]`` (type 1 at index 0):
  the stage utilities g = -cost of the paper's Sec. 5;
* ``terminal_reward`` ``[S]``: q(x), q at the goal's states (``Tables.goal_mask [S]``, :mod:`torchstack.game.goal`);
* ``states`` ``[S, 3]``: the [p, y, v] of each flat index ``s = (p * lanes + y) * velocities + v``.

A cell where its lane does not exist (``lane_extents``, SPEC 20) has its states too; it is not road, and
no move from the road enters it (:mod:`torchstack.game.lanes`).

Everything is vectorized over (s, a, b); memory is linear in S.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import NamedTuple

import torch

from ..config import ACCEL, ACTIONS, DECEL, LEFT, RIGHT, STOP, Costs, ScenarioConfig, load_utility_file
from .goal import goal_mask, goal_offsets
from .lanes import on_road, onto_lanes
from .swept import at_most_one_lane_per_cell, swept_lane_change

# Per-action contributions to velocity and lane (SPEC 2, step 3).
_DV = torch.tensor([0, 1, -1, 0, 0, 0])
_DY = torch.tensor([0, 0, 0, 1, -1, 0])
NUM_ACTIONS = len(ACTIONS)


@dataclass(frozen=True)
class Tables:
    """The scenario's tensors (see the module docstring for shapes)."""

    config: ScenarioConfig
    next_state: torch.Tensor
    leader_reward: torch.Tensor
    driver_reward: torch.Tensor
    terminal_reward: torch.Tensor
    states: torch.Tensor

    @property
    def num_states(self) -> int:
        return self.next_state.shape[0]

    @cached_property
    def goal_mask(self) -> torch.Tensor:
        """``[S]`` bool: the goal's states (:func:`~torchstack.game.goal.goal_mask`); a drive has reached the goal
        when it enters one."""
        return goal_mask(self.config, self.states)

    @property
    def arrival_goal(self) -> torch.Tensor | None:
        """The goal mask ``[S]`` under ``arrival`` goal semantics (SPEC 4a), None under ``terminal``:
        the ``arrival_goal`` argument of the DP functions."""
        return self.goal_mask if self.config.goal_reward == "arrival" else None

    @property
    def arrival_reward(self) -> float:
        """q paid on reaching the goal (the same at each of its states)."""
        return float(self.config.terminal_reward)

    def road_mask(self) -> torch.Tensor:
        """``[S]`` bool: True at states whose cell is road (False where its lane does not exist, SPEC 20)."""
        return on_road(self.config, self.states[:, 0], self.states[:, 1])

    def obstacle_mask(self) -> torch.Tensor:
        """``[S]`` bool: True at states whose (p, y) is an obstacle cell."""
        return obstacle_cells(self.config, self.states)

    @cached_property
    def crash_states(self) -> frozenset:
        """The flat states in an obstacle cell (a drive that enters one has crashed; SPEC 2, step 1)."""
        return frozenset(self.obstacle_mask().nonzero().flatten().tolist())

    def to(self, device) -> "Tables":
        return Tables(self.config, *(t.to(device) for t in (
            self.next_state, self.leader_reward, self.driver_reward, self.terminal_reward, self.states)))


def state_index(config: ScenarioConfig, pyv) -> int:
    """Flat index of a state [p, y, v]."""
    p, y, v = (int(c) for c in pyv)
    if not (0 <= p < config.positions and 0 <= y < config.lanes and 0 <= v < config.velocities):
        raise ValueError(f"state {[p, y, v]} is off the road (p in 0..{config.positions - 1}, "
                         f"y in 0..{config.lanes - 1}, v in 0..{config.velocities - 1})")
    return (p * config.lanes + y) * config.velocities + v


def state_of(config: ScenarioConfig, index: int) -> tuple:
    """[p, y, v] of a flat index, as a tuple."""
    index = int(index)
    v = index % config.velocities
    y = (index // config.velocities) % config.lanes
    p = index // (config.velocities * config.lanes)
    return (p, y, v)


def action_name(a: int) -> str:
    """Name of an action index (0 keep, 1 accelerate, 2 decelerate, 3 left, 4 right, 5 stop)."""
    return ACTIONS[int(a)]


def all_states(config: ScenarioConfig) -> torch.Tensor:
    """``[S, 3]`` int64: [p, y, v] of every flat index (v fastest, then y, then p)."""
    p, y, v = torch.meshgrid(torch.arange(config.positions), torch.arange(config.lanes),
                             torch.arange(config.velocities), indexing="ij")
    return torch.stack([p.reshape(-1), y.reshape(-1), v.reshape(-1)], dim=1)


def obstacle_cells(config: ScenarioConfig, states: torch.Tensor) -> torch.Tensor:
    mask = torch.zeros(states.shape[0], dtype=torch.bool)
    for op, oy in config.obstacles:
        mask |= (states[:, 0] == op) & (states[:, 1] == oy)
    return mask


def move(config: ScenarioConfig, states: torch.Tensor, raw: bool, jumps: bool = True):
    """Steps 2-4 of SPEC 2 for every (s, a, b): returns p', y', v' each ``[S, mL, mF]``.

    With ``raw`` the lane is not clipped and p' is not capped (the state that costs see); without
    ``jumps``, steps 2-3 only (the move that traffic collisions look at, SPEC 14).
    """
    p, y, v = (states[:, i].view(-1, 1, 1) for i in range(3))
    a = torch.arange(NUM_ACTIONS).view(1, -1, 1)
    b = torch.arange(NUM_ACTIONS).view(1, 1, -1)
    stop = (a == STOP) | (b == STOP)
    dy = _DY.view(1, -1, 1) + _DY.view(1, 1, -1)
    dv = _DV.view(1, -1, 1) + _DV.view(1, 1, -1)
    v2 = (v + dv).clamp(0, config.velocities - 1)
    if config.lane_change != "paper":  # swept, swept_own
        dy = at_most_one_lane_per_cell(dy, v2)
    y2, p2 = y + dy, p + v2
    if not raw:
        y2, p2 = y2.clamp(0, config.lanes - 1), p2.clamp(max=config.positions - 1)
        p2, y2 = onto_lanes(config, p, y, p2, y2)  # a lane over a stretch: its missing cells as the edges (SPEC 20)
    shape = stop.shape[1:]
    p2 = torch.where(stop, p.expand(-1, *shape), p2)
    y2 = torch.where(stop, y.expand(-1, *shape), y2)
    v2 = torch.where(stop, torch.zeros_like(v2), v2)
    p, y, v = (t.expand_as(p2) for t in (p, y, v))
    if not jumps:
        return p2, y2, v2
    # Step 4: no jumping over an obstacle, forward (nearest obstacle first) or sideways.
    fast = (v >= 2) | (v2 >= 2)
    hit = torch.zeros_like(stop.expand_as(p2))
    hp, hy = p2.clone(), y2.clone()
    for op, oy in sorted(config.obstacles, key=lambda o: -o[0]):  # nearest last, so it wins
        jump = fast & (y == oy) & (y2 == oy) & (p < op) & (op < p2)
        hit |= jump
        hp = torch.where(jump, torch.full_like(hp, op), hp)
        hy = torch.where(jump, torch.full_like(hy, oy), hy)
    for op, oy in config.obstacles:
        side = ~hit & (p == op) & (p2 == op) & (y < oy) & (oy < y2)
        hit |= side
        hp = torch.where(side, torch.full_like(hp, op), hp)
        hy = torch.where(side, torch.full_like(hy, oy), hy)
    if config.lane_change != "paper":  # SPEC 15, 21: the cells a lane change sweeps (measured in highway-env, SUMO)
        hp, hy, hit = swept_lane_change(config, p, y, v, p2, y2, hp, hy, hit)
    v2 = torch.where(hit, torch.zeros_like(v2), v2)
    return hp, hy, v2


def next_state_table(config: ScenarioConfig, states: torch.Tensor | None = None) -> torch.Tensor:
    """``[S, mL, mF]`` int64 flat next states f(x, a, b) (SPEC 2); obstacle cells are absorbing."""
    states = all_states(config) if states is None else states
    p2, y2, v2 = move(config, states, raw=False)
    nxt = (p2 * config.lanes + y2) * config.velocities + v2
    own = torch.arange(states.shape[0]).view(-1, 1, 1)
    at_obstacle = obstacle_cells(config, states).view(-1, 1, 1)
    absorbed = (own - states[:, 2].view(-1, 1, 1)).expand_as(nxt)  # [p, y, 0]
    return torch.where(at_obstacle, absorbed, nxt)


COEFFICIENTS = ("c11", "c12", "c21", "c22", "c23", "c4")
"""The cost coefficients a structured driver model learns (SPEC 10), in the order of a vector w."""


def coefficient_vector(costs: Costs, dtype=torch.float64) -> torch.Tensor:
    """``[6]`` the learnable coefficients (c11, c12, c21, c22, c23, c4) of ``costs``."""
    return torch.tensor([*costs.c1, *costs.c2, costs.c4], dtype=dtype)


class CostTerms(NamedTuple):
    """What SPEC 3's cost needs of the raw next states, computed once per scenario.

    Every field is ``[S, mL, mF]`` (``here_p``, ``here_y``: ``[S, 1, 1]``). The cost is linear in the
    coefficients except the obstacle term, which :func:`utility_from_coefficients` evaluates from the
    raw next position, one obstacle at a time (memory O(S), not O(S x obstacles)). A NamedTuple, so that ``torch.func``
    transforms take it as a tree of tensors; ``terms.at(states)`` keeps the rows of some states
    (any leading shape).
    """

    distance_p: torch.Tensor
    """|p' - p_goal| on the road, else 0 ([p_goal, y_goal]: the goal's nearest cell,
    :func:`~torchstack.game.goal.goal_offsets`)."""
    distance_y: torch.Tensor
    """|y' - y_goal| on the road, else 0."""
    next_p: torch.Tensor
    """p' of the raw next state (float64), for the obstacle term."""
    next_y: torch.Tensor
    """y' of the raw next state (float64), for the obstacle term."""
    off_road: torch.Tensor
    """1 where the raw next state is off the road (f3 pays c3 there)."""
    turning: torch.Tensor
    """1 where a or b is left or right (f4 pays c4)."""
    penalty: torch.Tensor
    """The +1 speed and stop penalties, summed."""
    at_obstacle: torch.Tensor
    """bool: x is an obstacle cell (cost c3, except (stop, stop) under ``crash_cost = "paper"``)."""
    both_stop: torch.Tensor
    """bool: a = b = stop, where that costs 0 in an obstacle cell (``crash_cost = "paper"``; else False)."""
    here_p: torch.Tensor
    """``[S, 1, 1]``: |p - p_goal| at x itself where x is an obstacle cell and ``crash_cost = "distance"`` (a crash pays
    the distance term too), else 0."""
    here_y: torch.Tensor
    """|y - y_goal|, likewise."""

    def at(self, states: torch.Tensor) -> "CostTerms":
        return CostTerms(*(t[states] for t in self))

    def to(self, device) -> "CostTerms":
        return CostTerms(*(t.to(device) for t in self))


def cost_terms(config: ScenarioConfig, states: torch.Tensor | None = None) -> CostTerms:
    """The coefficient-free parts of SPEC 3's cost for every (s, a, b) of the scenario."""
    states = all_states(config) if states is None else states
    p2, y2, _ = move(config, states, raw=True)
    p2, y2 = p2.double(), y2.double()
    road = on_road(config, p2, y2)
    zero = torch.zeros_like(p2)
    at_obstacle = obstacle_cells(config, states).view(-1, 1, 1).expand_as(p2)
    if config.crash_cost == "distance":  # SPEC 14: off the road at the clipped position; a crash at its cell
        here_p, here_y = (states[:, i].view(-1, 1, 1).double() for i in range(2))
        clip_p, clip_y = onto_lanes(config, here_p, here_y, p2.clamp(0, config.positions - 1),
                                    y2.clamp(0, config.lanes - 1))
        dist_p, dist_y = goal_offsets(config, clip_p, clip_y)
        here = at_obstacle.double()
        here_p, here_y = goal_offsets(config, here_p, here_y)
        here_p, here_y = here * here_p, here * here_y
        free_stop = torch.zeros_like(at_obstacle)
    else:  # SPEC 3 as written
        dist_p, dist_y = goal_offsets(config, p2, y2)
        dist_p, dist_y = torch.where(road, dist_p, zero), torch.where(road, dist_y, zero)
        here_p = here_y = torch.zeros(states.shape[0], 1, 1, dtype=p2.dtype)
        free_stop = None
    a = torch.arange(NUM_ACTIONS).view(1, -1, 1)
    b = torch.arange(NUM_ACTIONS).view(1, 1, -1)
    turning = ((a == LEFT) | (a == RIGHT) | (b == LEFT) | (b == RIGHT)).double().expand_as(p2)
    v = states[:, 2].view(-1, 1, 1)
    penalty = (((v == config.velocities - 1) & ((a == ACCEL) | (b == ACCEL))).double()
               + ((v == 0) & ((a == DECEL) | (b == DECEL))).double()
               + ((a == STOP) | (b == STOP)).double()).expand_as(p2)
    return CostTerms(
        distance_p=dist_p, distance_y=dist_y,
        next_p=p2, next_y=y2,
        off_road=(~road).double(),
        turning=turning.contiguous(), penalty=penalty.contiguous(),
        at_obstacle=at_obstacle,
        both_stop=((a == STOP) & (b == STOP)).expand_as(p2) if free_stop is None else free_stop,
        here_p=here_p, here_y=here_y,
    )


FAR = -1.0e4  # a padding cell's coordinates: so far off the road that its obstacle term is 0 for every w in range


def cells_of(obstacles):
    """The (p, y) of each obstacle: the cells of a tuple, or of a tensor ``[..., M, 2]`` (one set per row;
    each coordinate then ``[..., 1, 1]``, broadcast over (a, b))."""
    if isinstance(obstacles, torch.Tensor):
        return [(obstacles[..., m, 0, None, None], obstacles[..., m, 1, None,
                                                             None]) for m in range(obstacles.shape[-2])]
    return obstacles


def obstacle_term(terms: CostTerms, c21, c22, c23, c3, obstacles, cost=None) -> torch.Tensor:
    """``cost`` (default 0) plus f2 of SPEC 3 for each of ``obstacles`` (:func:`cells_of`) in turn: at the
    raw next position, -c23 log d where 0 < d < 1, c3 where d = 0 (on the cell), d = c21 dp^2 + c22 dy^2."""
    cost = torch.zeros_like(c21 * terms.next_p) if cost is None else cost
    for op, oy in cells_of(obstacles):
        d = c21 * (terms.next_p - op) ** 2 + c22 * (terms.next_y - oy) ** 2
        near = (d > 0) & (d < 1)
        log_d = torch.log(torch.where(near, d, torch.ones_like(d)))
        cost = cost + torch.where(near, -c23 * log_d, torch.where(d == 0, torch.full_like(d, c3), torch.zeros_like(d)))
    return cost


def utility_from_coefficients(terms: CostTerms, w: torch.Tensor, c3, obstacles) -> torch.Tensor:
    """g_w = -cost(x, a, b; w) of SPEC 3 for coefficients ``w [..., 6]`` = (c11, c12, c21, c22, c23, c4).

    The one implementation of SPEC 3's cost: :func:`utility_table` calls it with a player's fixed
    coefficients, the structured driver model (SPEC 10) with a learned, differentiable ``w``.
    ``c3`` (collision cost) is fixed; ``obstacles``: the scenario's (p, y) cells, or a tensor ``[..., M, 2]``
    of cells per row of ``terms`` (rows drawn on different layouts; pad with :data:`FAR` cells). Returns
    ``[..., S, mL, mF]``. The obstacle term c23 (-log d) is differentiated only where 0 < d < 1 (the d >= 1 and d = 0
    branches are constants); the log is taken of a safe argument there, so no branch that is
    not chosen feeds an infinite derivative into a higher-order gradient.
    """
    c = w.unsqueeze(-1).unsqueeze(-1).unsqueeze(-1)  # [..., 6, 1, 1, 1]
    c11, c12, c21, c22, c23, c4 = c.unbind(-4)
    cost = c11 * terms.distance_p + c12 * terms.distance_y
    cost = obstacle_term(terms, c21, c22, c23, c3, obstacles, cost)
    cost = cost + c3 * terms.off_road + c4 * terms.turning + terms.penalty
    obstacle_cost = torch.where(terms.both_stop, torch.zeros_like(terms.penalty), torch.full_like(terms.penalty, c3))
    obstacle_cost = obstacle_cost + c11 * terms.here_p + c12 * terms.here_y  # 0 under crash_cost = "paper"
    return -torch.where(terms.at_obstacle, obstacle_cost, cost)


def obstacle_jacobian(terms: CostTerms, w: torch.Tensor, obstacles) -> tuple:
    """d/d(c21, c22, c23) of minus f2 for each of ``obstacles`` at one ``w [6]``, each ``[..., S, mL, mF]``:
    c23 dp^2 / d, c23 dy^2 / d and log d where 0 < d < 1, else 0 (:func:`obstacle_term`'s constants)."""
    zero = torch.zeros_like(terms.next_p)
    d21, d22, d23 = zero, zero, zero
    for op, oy in cells_of(obstacles):
        dp2, dy2 = (terms.next_p - op) ** 2, (terms.next_y - oy) ** 2
        d = w[2] * dp2 + w[3] * dy2
        near = (d > 0) & (d < 1)
        safe_d = torch.where(near, d, torch.ones_like(d))
        d21 = d21 + torch.where(near, w[4] * dp2 / safe_d, zero)
        d22 = d22 + torch.where(near, w[4] * dy2 / safe_d, zero)
        d23 = d23 + torch.where(near, torch.log(safe_d), zero)
    return d21, d22, d23


def coefficient_jacobian(terms: CostTerms, w: torch.Tensor, obstacles) -> torch.Tensor:
    """d g_w / d w ``[..., S, mL, mF, 6]`` of :func:`utility_from_coefficients` at one ``w [6]``, in closed
    form: -(|p' - p_goal|, |y' - y_goal|, ., ., ., turning) and :func:`obstacle_jacobian` (constant rows at an obstacle
    cell)."""
    zero = torch.zeros_like(terms.penalty)
    J = torch.stack([-terms.distance_p, -terms.distance_y, *obstacle_jacobian(terms, w, obstacles), -terms.turning], -1)
    here = torch.stack([zero - terms.here_p, zero - terms.here_y, zero, zero, zero, zero], -1)  # an obstacle cell's row
    return torch.where(terms.at_obstacle.unsqueeze(-1), here, J)


def utility_table(config: ScenarioConfig, costs: Costs, states: torch.Tensor | None = None,
                  terms: CostTerms | None = None) -> torch.Tensor:
    """``[S, mL, mF]`` float64 stage utility g(x, a, b) = -cost of one player (SPEC 3)."""
    terms = cost_terms(config, states) if terms is None else terms
    return utility_from_coefficients(terms, coefficient_vector(costs), float(costs.c3), config.obstacles)


def driver_utility(config: ScenarioConfig, driver, terms: CostTerms | None = None) -> torch.Tensor:
    """``[S, mL, mF]`` the true stage utility g^F_theta of one driver type: from her coefficients
    (SPEC 3), or her own table for a driver given by a utility file (SPEC 11)."""
    if not driver.has_coefficients:
        return load_utility_file(driver.utility, (config.num_states, NUM_ACTIONS, NUM_ACTIONS))
    return utility_table(config, driver.costs, terms=terms)


def build_tables(config: ScenarioConfig | None = None) -> Tables:
    """All tensors of a scenario (SPEC 2-3); the paper's scenario by default."""
    config = (config or ScenarioConfig()).validate()
    states = all_states(config)
    q = torch.zeros(states.shape[0], dtype=torch.float64)
    q[goal_mask(config, states)] = config.terminal_reward
    terms = cost_terms(config, states)
    return Tables(
        config=config,
        next_state=next_state_table(config, states),
        leader_reward=utility_table(config, config.leader_costs, terms=terms),
        driver_reward=torch.stack([driver_utility(config, d, terms) for d in config.driver_types]),
        terminal_reward=q,
        states=states,
    )
