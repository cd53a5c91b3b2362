"""Alg. 4 among traffic (SPEC 14): a new plan at every episode step, with the vehicles where they will be.

At episode step k the planner builds the per-stage utilities of its model for stages tau = 0..T-1
(the vehicles of step k + tau, :func:`torchstack.game.traffic.stage_tables`), solves the FSE with
them and announces its plan; she answers with her own per-stage utility; the car moves; a move
that meets a vehicle ends the drive, ``crashed``. The vehicles' part of a utility comes from cost
coefficients w: the model's own (a structured model's w), her true ones for the oracle and for her
own answer, and the leader's (``leader_costs``) for a model or a driver without coefficients
(the tabular model, a driver given by her utility table).
"""
from __future__ import annotations

import torch

from ..config import KEEP
from ..game.distributed import LOCAL
from ..game.fse import driver_best_response, fse_dp
from ..game.solver import LeaderSolverOptions
from ..game.layouts import Road, driver_coefficients, leader_coefficients  # noqa: F401 (the commands' names)
from .planning import Episode, Plan, forced, pick, planner_terminal, unforced


def reachable(next_state: torch.Tensor, x: int, steps: int) -> torch.Tensor:
    """``[n]`` int64, sorted: the states reachable from ``x`` in at most ``steps`` steps (SPEC 8's X_set)."""
    seen = torch.zeros(next_state.shape[0], dtype=torch.bool, device=next_state.device)
    seen[x] = True
    frontier = seen.clone()
    for _ in range(steps):
        nxt = torch.zeros_like(seen)
        nxt[next_state[frontier].flatten()] = True
        frontier = nxt & ~seen
        seen |= nxt
    return seen.nonzero().flatten()


class XSet:
    """SPEC 8's X_set of state ``at`` (:func:`reachable` within the horizon) as a game of its own: its states,
    then one absorbing state of value 0 for what leaves it. A plan on it announces, and her answer answers,
    at every (stage t, state t moves from ``at``) as the plan on every state does; its other states get
    keep (:meth:`full`)."""

    def __init__(self, tables, alive: torch.Tensor, at: int):
        ns = tables.next_state
        S, mL, mF = ns.shape
        self.X, self.S = reachable(ns, at, tables.config.horizon), S
        n = self.X.numel()
        local = torch.full((S,), n, dtype=torch.long, device=ns.device)
        local[self.X] = torch.arange(n, device=ns.device)
        self.next_state = torch.cat([local[ns[self.X]], torch.full((1, mL, mF), n, device=ns.device)])
        self.alive = torch.cat([alive[:, self.X], torch.ones_like(alive[:, :1])], 1)
        goal = tables.arrival_goal
        self.goal = int(local[goal]) if goal is not None and int(local[goal]) < n else None

    def cut(self, t: torch.Tensor) -> torch.Tensor:
        """``[..., S, mL, mF]`` -> ``[..., n + 1, mL, mF]`` (the absorbing state's row 0)."""
        return torch.cat([t[..., self.X, :, :], torch.zeros_like(t[..., :1, :, :])], -3)

    def cut_values(self, v: torch.Tensor) -> torch.Tensor:
        """``[S]`` -> ``[n + 1]``."""
        return torch.cat([v[self.X], torch.zeros_like(v[:1])])

    def full(self, x: torch.Tensor) -> torch.Tensor:
        """On every state: ``[T, n + 1, m]`` (a policy or an answer: keep elsewhere) or ``[T, n + 1]`` (values: 0)."""
        out = torch.zeros(x.shape[0], self.S, *x.shape[2:], dtype=x.dtype, device=x.device)
        if x.dim() == 3:
            out[..., KEEP] = 1.0
        out[:, self.X] = x[:, :-1]
        return out


def traffic_plan(road: Road, model: torch.Tensor | None, w_model: torch.Tensor | None, true_type: int | None, step: int,
                 options: LeaderSolverOptions = LeaderSolverOptions(), parallel=LOCAL, terminal: str = "none",
                 terminal_stages: int = 0, at: int | None = None, sigma=None) -> Plan:
    """:func:`~torchstack.drive.planning.make_plan` at episode ``step`` among traffic: the planner's model
    ``model [S, mL, mF]`` with coefficients ``w_model [6]`` for the vehicles (None: driver-only, keep
    everywhere), and the answer of driver ``true_type`` with her own utility among them.

    ``true_type`` None: no answer is computed (the plan's response is keep; an assistant that only announces).
    ``at``: solve only on the states reachable from state ``at`` within the horizon (SPEC 8's X_set,
    :class:`XSet`; the plan and her answer at ``at`` are the same, and its cost no longer grows with the road);
    the plan's other states then announce keep. ``sigma``: the decision indicator the planner assumes
    (default the scenario's); she answers with her own (SPEC 17)."""
    tables = road.tables
    cfg, ns, q = tables.config, tables.next_state, tables.terminal_reward
    alive = road.stages(step).alive
    mL, mF = ns.shape[1:]
    her = None if true_type is None else road.her_utility(true_type, step)
    VT = q if model is None else planner_terminal(tables, model, terminal, terminal_stages)
    g = None if model is None else road.utility(model, w_model, step)
    goal, q_s, sub = tables.arrival_goal, q, None
    if at is not None:  # the sub-game on X_set
        sub = XSet(tables, alive, at)
        ns, alive, goal = sub.next_state, sub.alive, sub.goal
        q_s, VT = sub.cut_values(q), sub.cut_values(VT)
        her = None if her is None else tuple(sub.cut(h) for h in her)
        g = None if g is None else tuple(sub.cut(h) for h in g)
    n = ns.shape[0]
    if g is None:
        policy = torch.zeros(cfg.horizon, n, mL, dtype=q.dtype, device=q.device)
        policy[..., KEEP] = 1.0
    else:
        policy = fse_dp(ns, g, g, VT, cfg.sigma if sigma is None else sigma, cfg.lam, cfg.gamma, goal, options,
                        parallel, alive=alive).leader_policy
    if her is None:
        response = torch.zeros(cfg.horizon, n, mF, dtype=q.dtype, device=q.device)
        response[..., KEEP] = 1.0
    else:
        _, response = driver_best_response(ns, her, q_s, policy, cfg.driver_sigma(true_type), cfg.lam, cfg.gamma, goal,
                                           alive=alive)
    if sub is None:
        return Plan(policy, response)
    return Plan(sub.full(policy), sub.full(response))


def traffic_planner(road: Road, model: torch.Tensor | None, w_model: torch.Tensor | None, true_type: int,
                    options: LeaderSolverOptions = LeaderSolverOptions(), parallel=LOCAL, terminal: str = "none",
                    terminal_stages: int = 0, local: bool = False, sigma=None):
    """``(step, x) -> Plan``: :func:`traffic_plan` of one planner model and one driver. By default each
    step's plan is made once, over every state (the vehicles of step k are where they are in every
    drive, so every drive from every start shares it: what an evaluation over many starts wants);
    ``local``: a plan on the states reachable from x at every step (one drive: its cost does not grow
    with the road)."""
    plans = {}

    def plan(step: int, x: int) -> Plan:
        if local:
            return traffic_plan(road, model, w_model, true_type, step, options, parallel, terminal, terminal_stages, x,
                                sigma)
        if step not in plans:
            plans[step] = traffic_plan(road, model, w_model, true_type, step, options, parallel, terminal,
                                       terminal_stages, sigma=sigma)
        return plans[step]
    return plan


def run_traffic_episode(road: Road, planner, true_type: int, start: int, max_steps: int,
                        planner_action: str = "argmax", driver_action: str = "argmax",
                        generator: torch.Generator | None = None, force=None) -> Episode:
    """Drive from flat state ``start`` among the traffic (Alg. 4 with a new plan every step):
    ``planner(step, x) -> Plan`` (:func:`traffic_planner`); ends at the goal, at a collision with a vehicle (``crashed``) or after
    ``max_steps``. Her reward at each step is her stage-0 utility among the vehicles (plus q at the goal).
    ``force``: forced driver actions, as :func:`~torchstack.drive.planning.run_episode`'s."""
    tables = road.tables
    x = int(start)
    ep = Episode([x], [], [], [], reached=(x == tables.goal_index))
    pending = [dict(f) for f in (force or [])]
    for step in range(max_steps):
        if ep.reached or ep.crashed:
            break
        plan = planner(step, x)
        a = pick(plan.leader_policy[0, x], planner_action, generator)
        b = forced(pending, ep, x, step, pick(plan.driver_response[0, x], driver_action, generator))
        hit = bool(road.stages(step).collide[0, x, a, b])
        x = ep.step(tables, road.her_utility(true_type, step)[0], x, a, b)
        ep.crashed = ep.crashed or hit
    return unforced(pending, ep)
