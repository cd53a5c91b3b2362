"""A value beyond the horizon (SPEC 14, "Long roads", cause 3): V_T(x) in place of q off the goal.

A T-stage plan on a road longer than T steps sees no reason to move where the distance term is
weak: every state's value at T is 0 but the goal's. These functions give the planner an estimate
of the value to go at the end of its horizon, computed once per driver model (the dynamics are
deterministic; ``next_state [S, mL, mF]``, a utility ``g [S, mL, mF]``, values ``[S]``):

* :func:`team_value` -- the value of the best joint play, V(x) = max_{a,b} g(x, a, b) + gamma V(f(x, a, b)),
  over ``stages`` stages from q (an optimistic estimate: the driver is assumed to play along);
* :func:`steps_value` -- gamma^n(x) q, n(x) the fewest steps from x to the goal under any actions (a
  bound that ignores the costs on the way).
"""
from __future__ import annotations

import torch

from ..config import TERMINAL_VALUES
from .fse import apply_arrival


def team_value(next_state: torch.Tensor, g: torch.Tensor, terminal_reward: torch.Tensor, gamma: float,
               stages: int, arrival_goal: torch.Tensor | None = None) -> torch.Tensor:
    """``[..., S]``: ``stages`` steps of V_{k+1}(x) = max_{a,b} g(x, a, b) + gamma V_k(f(x, a, b)) from
    V_0 = q, for ``g [..., S, mL, mF]``; under ``arrival`` (``arrival_goal``: the goal mask ``[S]``, SPEC 4a)
    V_k = q at the goal."""
    V = terminal_reward.expand(*g.shape[:-3], g.shape[-3])
    for _ in range(stages):
        V = (g + gamma * V[..., next_state]).flatten(-2).amax(-1)
        V = apply_arrival(V, arrival_goal, terminal_reward)
    return V


def steps_to_goal(next_state: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
    """``[S]`` int64: the fewest steps from each state to the goal (``goal``: its mask ``[S]``) under any
    actions (-1: never)."""
    S = next_state.shape[0]
    n = torch.full((S,), -1, dtype=torch.long, device=next_state.device)
    n[goal] = 0
    reached = n >= 0
    k = 0
    while True:
        k += 1
        step = ~reached & reached[next_state].flatten(1).any(-1)  # one action pair leads to a reached state
        if not step.any():
            return n
        n[step] = k
        reached = reached | step


def steps_value(next_state: torch.Tensor, terminal_reward: torch.Tensor, gamma: float,
                goal: torch.Tensor) -> torch.Tensor:
    """``[S]``: gamma^n(x) q(goal) (:func:`steps_to_goal`; 0 where the goal cannot be reached)."""
    n = steps_to_goal(next_state, goal)
    q = terminal_reward[goal].amax()  # the same at every goal state
    return torch.where(n >= 0, q * gamma ** n.clamp(min=0).to(terminal_reward.dtype), torch.zeros_like(terminal_reward))


def terminal_value(kind: str, next_state: torch.Tensor, g: torch.Tensor, terminal_reward: torch.Tensor, gamma: float,
                   goal: torch.Tensor, stages: int, arrival_goal: torch.Tensor | None = None) -> torch.Tensor:
    """V_T ``[S]`` of ``kind`` (:data:`TERMINAL_VALUES`) for a planner whose model is ``g [S, mL, mF]``
    (``goal``: the goal mask ``[S]``; ``arrival_goal``: it under ``arrival``, else None): ``none`` is q itself."""
    if kind == "none":
        return terminal_reward
    if kind == "team":
        return team_value(next_state, g, terminal_reward, gamma, stages, arrival_goal)
    if kind == "steps":
        return steps_value(next_state, terminal_reward, gamma, goal)
    raise ValueError(f"terminal value {kind!r}: expected one of {', '.join(TERMINAL_VALUES)}")
