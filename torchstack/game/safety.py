"""The keep-viable set and the shield's masks (SPEC 19: an announcement she can ignore; docs/safety.md).

Keep (action 0) is the answer of a driver who does not decide; after any action the assistant announces,
her keep must not crash. Shapes: S states, mL leader actions, mF her answers; a road with traffic has
K + 1 steps of masks (:func:`static_step`), the last standing for every step from K on.

* :func:`crash_cells` -- C_k ``[S]``: the obstacle cells, and the cells of the vehicles of step k;
* :func:`crash_moves` -- ``[S, mL, mF]``: the move (x, a, b) from step k crashes: it ends in an obstacle
  cell (``next_state``, so SPEC 2's jumps and, under ``lane_change = "swept"``, the cells a lane change
  sweeps are in), it leaves the road (SPEC 3's raw next state: y' off the lanes, or p' past the last
  position unless ``past_end=False``), or it meets a vehicle of step k (:func:`~torchstack.game.traffic.collisions`);
* :func:`viable_fixed_point`, :func:`viable_before` -- V, the greatest fixed point of
  V = {x not in C : some a has f(x, a, keep) in V by a move that does not crash}, and one step back,
  V_k from V_{k+1};
* :func:`keep_safe_actions` -- A_safe(x) = {a : (x, a, keep) does not crash and f(x, a, keep) is in V};
* :func:`fewest_crashes`, :func:`shield_mask` -- where A_safe(x) is empty, the actions with the fewest of
  her answers b that crash; the shield's mask, ``allowed``;
* :func:`keep_viable` -- all of it for a scenario, every step: :class:`KeepViable`, whose
  :meth:`KeepViable.plan` is the ``[T, S, mL]`` mask of a plan made at episode step k (its stage tau sees
  step k + tau, as SPEC 14's stage tables), the ``allowed`` argument of :func:`~torchstack.game.fse.fse_dp`.

Pure tensor functions; the loops run over fixed-point iterations and episode steps, never over states.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from ..config import KEEP, ScenarioConfig
from .lanes import on_road
from .scenario import all_states, move, next_state_table, obstacle_cells
from .traffic import collisions, ego_moves, vehicles_at


def static_step(config: ScenarioConfig) -> int:
    """K: the first episode step at which every moving vehicle has left the road (SPEC 14: past the last
    position); from K on only the standing vehicles remain and the road is static. 0 without traffic."""
    K = 0
    for p, y, v in config.traffic:
        if v > 0:
            K = max(K, -(-(config.lane_extent(y)[1] + 1 - p) // v))  # the first k with p + k v past its lane's end
    return K


def crash_cells(config: ScenarioConfig, step: int | None = None, states: torch.Tensor | None = None) -> torch.Tensor:
    """C (``step`` None) or C_k ``[S]`` bool (SPEC 19): the states in an obstacle cell, and at step k in the
    cell of a vehicle (standing or moving) still on the road."""
    states = all_states(config) if states is None else states
    cells = obstacle_cells(config, states)
    if step is not None:
        for q, y, _ in vehicles_at(config, step).tolist():
            cells = cells | ((states[:, 0] == q) & (states[:, 1] == y))
    return cells


def crash_moves(config: ScenarioConfig, next_state: torch.Tensor | None = None, step: int | None = None,
                past_end: bool = True, states: torch.Tensor | None = None) -> torch.Tensor:
    """``[S, mL, mF]`` bool: the move (x, a, b) from episode step ``step`` crashes (module docstring). From
    an obstacle cell nothing crashes any more (the car does not move; as ``drive.information.unsafe_outcomes``).

    Leaving the road is SPEC 3's raw next state off it: a lane y' below 0 or above the last (the game clips
    it, f3 pays c3), and with ``past_end`` a position p' past the last one (the game caps it, f3 pays c3;
    ``past_end=False`` treats the road's end as an exit instead, as for the vehicles of SPEC 14).
    ``step`` None: no vehicles (the static road)."""
    states = all_states(config) if states is None else states
    next_state = next_state_table(config, states) if next_state is None else next_state
    p2, y2, _ = move(config, states, raw=True)  # SPEC 3's raw next state (a jump or a sweep ends in a cell)
    off = ~on_road(config, p2 if past_end else p2.clamp(max=config.positions - 1), y2)  # a missing lane's cells too
    at = obstacle_cells(config, states)
    crash = off | at[next_state]
    if step is not None and config.traffic:
        crash = crash | collisions(config, step, states)
    return crash & ~at.view(-1, 1, 1)


def _step_viable(next_keep, safe_keep, free, viable, goal):
    """free & (some a: safe_keep and viable[next_keep]), and the goal (mask ``[S]``) where free (arrival: the
    drive ends)."""
    step = free & (safe_keep & viable[next_keep]).any(-1)
    return step if goal is None else torch.where(goal, free, step)


def viable_fixed_point(next_keep: torch.Tensor, safe_keep: torch.Tensor, free: torch.Tensor,
                       goal: torch.Tensor | None = None) -> torch.Tensor:
    """V ``[S]`` bool, the greatest fixed point of V = {x free : some a with ``safe_keep [S, mL]`` (the move
    (x, a, keep) does not crash) and ``next_keep [S, mL]`` = f(x, a, keep) in V} (SPEC 19), from V = ``free``
    (``[S]``: x not in C) down, at most S iterations. ``goal`` (arrival, SPEC 4a): the drive ends there, so
    it is in V wherever it is free."""
    viable = free.clone()
    for _ in range(free.numel() + 1):
        step = _step_viable(next_keep, safe_keep, free, viable, goal)
        if torch.equal(step, viable):
            return viable
        viable = step
    raise RuntimeError("viable_fixed_point: no fixed point after S iterations")  # pragma: no cover - monotone


def viable_before(next_keep: torch.Tensor, safe_keep: torch.Tensor, free: torch.Tensor, viable_next: torch.Tensor,
                  goal: torch.Tensor | None = None) -> torch.Tensor:
    """V_k ``[S]`` from V_{k+1} = ``viable_next [S]``: the free states of step k (``free``) with some action
    whose keep move from step k (``safe_keep [S, mL]``, ``next_keep [S, mL]``) does not crash and ends in V_{k+1}."""
    return _step_viable(next_keep, safe_keep, free, viable_next, goal)


def keep_safe_actions(next_keep: torch.Tensor, safe_keep: torch.Tensor, viable_next: torch.Tensor) -> torch.Tensor:
    """A_safe ``[S, mL]`` bool: the actions after which her keep does not crash and ends in ``viable_next [S]``
    (V_{k+1}; V itself on a static road). Empty where x is not viable."""
    return safe_keep & viable_next[next_keep]


def fewest_crashes(crash: torch.Tensor) -> torch.Tensor:
    """``[S, mL]`` bool: the leader actions that minimise the number of her answers b whose move (x, a, b)
    crashes (``crash [S, mL, mF]``): the shield's fallback where A_safe(x) is empty (SPEC 19)."""
    count = crash.sum(-1)
    return count == count.amin(-1, keepdim=True)


def shield_mask(safe: torch.Tensor, crash: torch.Tensor) -> torch.Tensor:
    """The shield ``[S, mL]`` bool: A_safe (``safe``) where it is not empty, else :func:`fewest_crashes`;
    never empty."""
    return torch.where(safe.any(-1, keepdim=True), safe, fewest_crashes(crash))


@dataclass(frozen=True)
class KeepViable:
    """The keep-viable sets and the shield of a scenario (:func:`keep_viable`), per episode step 0..K; row K
    stands for every step from K on (the road is static then; K = 0 without traffic)."""

    viable: torch.Tensor
    """``[K+1, S]`` bool: V_k."""
    keep_safe: torch.Tensor
    """``[K+1, S, mL]`` bool: A_safe at step k, {a : (x, a, keep) from step k does not crash, f(x, a, keep) in
    V_{k+1}}."""
    allowed: torch.Tensor
    """``[K+1, S, mL]`` bool: the shield's mask at step k (A_safe, or the fallback where it is empty)."""
    crash: torch.Tensor
    """``[K+1, S, mL, mF]`` bool: :func:`crash_moves` from step k."""
    free: torch.Tensor
    """``[K+1, S]`` bool: x not in C_k."""

    @property
    def static_step(self) -> int:
        return self.viable.shape[0] - 1

    def row(self, step: int) -> int:
        """The row of episode step ``step`` (K from K on)."""
        return min(int(step), self.static_step)

    def at(self, step: int) -> torch.Tensor:
        """``[S, mL]`` the shield's mask at episode step ``step``."""
        return self.allowed[self.row(step)]

    def plan(self, step: int, horizon: int) -> torch.Tensor:
        """``[T, S, mL]``: the mask of a plan made at episode step ``step``, its stage tau that of step
        step + tau (SPEC 14's time)."""
        return self.allowed[[self.row(step + tau) for tau in range(horizon)]]


def keep_viable(config: ScenarioConfig, next_state: torch.Tensor | None = None, past_end: bool = True,
                arrival_goal: torch.Tensor | None = None) -> KeepViable:
    """The keep-viable sets V_k and the shield's masks of a scenario (SPEC 19), with its traffic (SPEC 14).

    From step K (:func:`static_step`: only standing vehicles left) the road is static: V_K is the greatest
    fixed point there; then backwards, V_k = {x not in C_k : some a, the move (x, a, keep) from step k
    does not crash (:func:`crash_moves`, with the vehicles of step k) and f(x, a, keep) is in V_{k+1}}.
    ``next_state [S, mL, mF]``: the scenario's (built if None); ``past_end``: :func:`crash_moves`';
    ``arrival_goal``: the goal mask ``[S]`` under ``arrival`` (``Tables.arrival_goal``): the drive ends there, so
    the goal is viable wherever it is free, and the shield allows every action at it.
    """
    states = all_states(config)
    next_state = next_state_table(config, states) if next_state is None else next_state
    next_keep = next_state[:, :, KEEP]
    K = static_step(config)
    traffic = bool(config.traffic)
    rows = {}
    viable_next = None
    still = crash_moves(config, next_state, None, past_end, states)  # the road's own crashes, the same every step
    moves = ego_moves(config, states) if traffic else None
    for k in range(K, -1, -1):
        crash = still | collisions(config, k, moves=moves) if traffic else still  # as crash_moves at step k
        free = ~crash_cells(config, k if traffic else None, states)
        safe_keep = ~crash[:, :, KEEP]
        if viable_next is None:  # step K: the static road
            viable = viable_fixed_point(next_keep, safe_keep, free, arrival_goal)
            viable_next = viable
        else:
            viable = viable_before(next_keep, safe_keep, free, viable_next, arrival_goal)
        safe = keep_safe_actions(next_keep, safe_keep, viable_next)
        if arrival_goal is not None:
            safe = safe | arrival_goal.unsqueeze(-1)
        rows[k] = (viable, safe, shield_mask(safe, crash), crash, free)
        viable_next = viable
    stack = [torch.stack([rows[k][i] for k in range(K + 1)]) for i in range(5)]
    return KeepViable(*stack)
