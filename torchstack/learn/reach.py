"""The states her rows' continuations reach (issues 28 and 30): her DP against each plan on those alone.

Among traffic every row of hers was answered under its own plan (a plan per episode step), and her
continuation gamma V^F_1(f(x_n, a, b)) needs her values at stage 1 only at the states one move from
x_n, those at stage 2 only one move further, and so on to the horizon: on a road longer than the car
goes in T steps, a fraction of the road. :func:`local_states` gives each plan its own state space, the
goal's states first and then the states within ``T`` moves of its rows (padded to the largest set with states
whose values nothing needs), with the successor table in that space, so that
:func:`~torchstack.game.fse.driver_best_response` runs on ``[P, L]`` instead of ``[P, S]`` states with
the same arithmetic per state (``composite`` takes a per-plan successor table).

Tensors in, tensors out: ``next_state [S, mL, mF]``, ``rows [N]`` (flat states) and ``which [N]`` (each
row's plan, 0..P-1). :func:`row_plans` and :func:`local_continuations` are her continuations on them
among a road's traffic: the first does what does not depend on the model (once per adaptation), the
second the DP (at every evaluation of her loss).
"""
from __future__ import annotations

from typing import NamedTuple

import torch

from ..game.fse import driver_best_response
from ..game.layouts import Road
from ..game.scenario import CostTerms, Tables
from ..game.traffic import PositionGrid, StageTables, traffic_jacobian, traffic_utility


class LocalStates(NamedTuple):
    """Each plan's own state space."""

    index: torch.Tensor
    """``[P, L]`` int64: the flat state of each local slot; the goal's states first (slot 0: its first)."""
    local_of: torch.Tensor
    """``[P, S]`` int64: the local slot of each flat state (0, a goal state's, where the state is not in the set:
    only states whose values nothing needs have successors there)."""
    next_state: torch.Tensor
    """``[P, L, mL, mF]`` int64: the successor table in local slots."""


def local_states(next_state: torch.Tensor, goal: torch.Tensor, rows: torch.Tensor, which: torch.Tensor, plans: int,
                 stages: int) -> LocalStates:
    """:class:`LocalStates` of ``plans`` plans: for plan p the goal's states (``goal``: its mask ``[S]``) and every
    state within ``stages`` moves of the successors of its rows (``rows [N]`` with ``which [N] == p``), the
    states that her values at stages 1..``stages`` are needed at."""
    S = next_state.shape[0]
    dev = next_state.device
    step = torch.zeros(S, S, dtype=torch.float64, device=dev)  # step[x, y] = 1: one move goes from x to y
    step[torch.arange(S, device=dev)[:, None], next_state.flatten(1)] = 1.0
    seed = torch.zeros(plans, S, dtype=torch.float64, device=dev)
    seed[which, rows] = 1.0
    frontier = (seed @ step) > 0  # stage 1: one move from her rows
    reached = frontier.clone()
    for _ in range(stages - 1):
        frontier = (frontier.to(step.dtype) @ step) > 0
        reached |= frontier
    reached[:, goal] = True
    L = int(reached.sum(1).max())
    rank = torch.where(reached, 1, 2) - goal.long()  # the goal 0, reached 1, others 2
    index = torch.sort(rank, dim=1, stable=True).indices[:, :L]
    local_of = torch.zeros(plans, S, dtype=torch.long, device=dev)
    local_of.scatter_(1, index, torch.arange(L, device=dev).expand(plans, L))
    local_of = torch.where(reached, local_of, torch.zeros_like(local_of))
    nxt = local_of.gather(1, next_state[index].flatten(1)).view(plans, L, *next_state.shape[1:])
    return LocalStates(index, local_of, nxt)


def on_local(x: torch.Tensor, index: torch.Tensor, dim: int) -> torch.Tensor:
    """``x [P, ..., S (at dim), ...]`` at each plan's local states ``index [P, L]``: ``[P, ..., L, ...]``."""
    shape = [1] * x.dim()
    shape[0], shape[dim] = index.shape
    idx = index.view(shape).expand(*x.shape[:dim], index.shape[1], *x.shape[dim + 1:])
    return torch.gather(x, dim, idx)


class RowPlans(NamedTuple):
    """What her rows' continuations among traffic need of the plans they were answered under, the same
    for every value of the model's parameters (:func:`row_plans`)."""

    local: LocalStates
    stages: StageTables
    """Each plan's stages on its local states: ``collide [P, T, L, mL, mF]``, ``cells [P, T, M, 2]``."""
    alive: torch.Tensor
    """``[T, P, L, mL, mF]`` bool: no vehicle is met (her DP's continuation there)."""
    policy: torch.Tensor
    """``[P, T, L, mL]`` the plans on their local states."""
    terms: CostTerms
    """The road's cost terms at the local states (``[P, 1, L, mL, mF]`` each)."""
    grid: PositionGrid
    """Its position grid at the local states."""
    met: torch.Tensor
    """``[N, mL, mF]`` bool: a row's move meets a vehicle (her continuation is 0)."""


def row_plans(tables: Tables, road: Road, plans: torch.Tensor, which: torch.Tensor, states: torch.Tensor,
              steps: torch.Tensor) -> RowPlans:
    """:class:`RowPlans` of her rows at ``states [N]``, answered under ``plans [P, T, S, mL]`` (``which [N]``)
    made at episode ``steps [P]`` on ``road``."""
    loc = local_states(tables.next_state, tables.goal_mask, states, which, plans.shape[0], plans.shape[1])
    st, inv = road.stacked_stages(steps)
    collide = on_local(st.collide[inv], loc.index, 2)  # [P, T, L, mL, mF]
    at = loc.index[:, None]
    return RowPlans(loc, StageTables(0, collide, (), st.cells[inv]), (~collide).transpose(0, 1),
                    on_local(plans, loc.index, 2), road.terms.at(at), road.grid.at(at),
                    st.collide[inv][which, 0, states])


def local_continuations(tables: Tables, utility: torch.Tensor, w: torch.Tensor, lam, rp: RowPlans, which: torch.Tensor,
                        states: torch.Tensor, sigma=None) -> torch.Tensor:
    """gamma V^F_1(f(x_n, ., .)) ``[N, mL, mF]`` of her rows (``which [N]``, ``states [N]``) under the driver
    model ``utility [S, mL, mF]`` with coefficients ``w [6]`` (the vehicles' part) and rationality ``lam``:
    each plan's softmax DP on its local states (:class:`RowPlans`), differentiable in the model; ``sigma``: her
    engagement as the model has it (default the scenario's sigma)."""
    cfg, loc = tables.config, rp.local
    extra = traffic_utility(rp.terms, rp.stages, w, float(cfg.leader_costs.c3), cfg.gamma, rp.grid)  # [P, T, L, mL, mF]
    g = tuple(utility[loc.index] + extra[:, t] for t in range(extra.shape[1]))
    V, _ = driver_best_response(loc.next_state, g, tables.terminal_reward[loc.index], rp.policy,
                                cfg.sigma if sigma is None else sigma, lam,
                                cfg.gamma, None if tables.arrival_goal is None else tables.goal_mask[loc.index],
                                alive=rp.alive)  # [P, T+1, L]
    cont = cfg.gamma * V[:, 1][which[:, None, None], loc.local_of[which[:, None, None], tables.next_state[states]]]
    return torch.where(~rp.met, cont, torch.zeros_like(cont))


# --------------------------------------------------------------------------- her rows' stage 0 among the vehicles


def among(road: Road | None) -> bool:
    """Whether ``road`` has traffic (the functions below then take the vehicles into account)."""
    return road is not None and road.has_traffic


def vehicle_coefficients(model, params, tables: Tables) -> torch.Tensor:
    """``[6]``: what a driver model sees the vehicles with: a structured model's own w (differentiable
    in ``params``), the leader's coefficients for the tabular model (which has none)."""
    return model.coefficients(params)


def vehicle_rows(road: Road, w: torch.Tensor, steps: torch.Tensor, states: torch.Tensor,
                 row_stages: tuple | None = None) -> torch.Tensor:
    """``[..., N, mL, mF]`` what the vehicles add to each row's stage utility (stage 0 of a plan made at
    ``steps [N]``, at ``states [N]``) under coefficients ``w [..., 6]``: differentiable in w, and computed
    on the rows' states alone, in one pass (:func:`~torchstack.game.traffic.traffic_utility`).
    ``row_stages``: :func:`row_stages` of the same rows where the caller has them (they do not depend on w)."""
    collide, cells = row_stages_of(road, steps, states) if row_stages is None else row_stages
    rows = StageTables(0, collide[:, None, None], (), cells[:, None])  # [N, 1, 1, mL, mF]: N plans of one stage
    return road.vehicle_utility(rows, w, states[:, None, None])[..., 0, 0, :, :]


def row_stages_of(road: Road, steps: torch.Tensor, states: torch.Tensor) -> tuple:
    """``(collide [N, mL, mF], cells [N, M, 2])``: stage 0 of the plan made at ``steps [N]``, at ``states [N]``."""
    st, inv = road.stacked_stages(steps)
    return st.collide[inv, 0, states], st.cells[inv, 0]


def row_stages(rp: RowPlans, which: torch.Tensor) -> tuple:
    """:func:`row_stages_of` of her rows from their :class:`RowPlans` (``which [N]`` each row's plan), stacked once."""
    return rp.met, rp.stages.cells[which, 0]


def vehicle_part(model, tables: Tables, params, road: Road | None, steps: torch.Tensor, states: torch.Tensor):
    """``(extra [N, mL, mF], d extra / d w [N, mL, mF, 6])`` of :func:`vehicle_rows` under the model's
    coefficients (the derivative in closed form, :func:`~torchstack.game.traffic.traffic_jacobian`; the
    tabular model's coefficients are fixed: no derivative); ``(None, None)`` without traffic."""
    if not among(road):
        return None, None
    w = vehicle_coefficients(model, params, tables).detach()
    collide, cells = row_stages_of(road, steps, states)  # every row at once: stage 0 of its plan, at its state
    extra = vehicle_rows(road, w, steps, states, (collide, cells))
    if not model.learns_coefficients:
        return extra, None
    jac = traffic_jacobian(road.terms.at(states), StageTables(0, collide[None], (), cells[None]), w,
                           tables.config.gamma)
    return extra, jac
