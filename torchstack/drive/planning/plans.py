"""The planner's announcement (SPEC 8, paper Alg. 4): the FSE with its driver model, and her answer to it.

At every step the planner solves the FSE over the next T steps with its driver model g_hat
as both its own utility and the driver's (Alg. 4 sets g^L = g^F_theta), announces y^L and
plays from y^L_{0, x_t}; the driver best-responds to the announced y^L with her true utility
and plays from her y^F_{0, x_t}.

The DP runs over all states at once, which gives the same y^L_{0, x_t} as a DP restricted to
the states reachable from x_t (X_set of Alg. 4 is only a saving: :class:`XSet`). On a still road
the announced policy does not depend on the step, so one plan serves every step of every episode
with the same driver model (:func:`make_plan`). Among traffic (SPEC 14) a plan is made at every
episode step with the vehicles where they will be (:func:`traffic_plan`): at episode step k the
planner builds the per-stage utilities of its model for stages tau = 0..T-1 (the vehicles of step
k + tau, :func:`torchstack.game.traffic.stage_tables`), solves the FSE with them and announces its
plan; she answers with her own per-stage utility. The vehicles' part of a utility comes from cost
coefficients w: the model's own (a structured model's w), her true ones for the oracle and for her
own answer, and the leader's (``leader_costs``) for a model or a driver without coefficients.
The planner's value beyond its horizon (``plan.terminal_value``, SPEC 14) is :func:`planner_terminal`'s.

:class:`Planner` is what a scheme plans with (a utility, the coefficients it sees vehicles with, what it
assumes of her decisions); :class:`Plans` makes a planner's plans for one driver on one road as a drive
asks for them. :func:`plan_of` is the FSE of an online assistant's model (with its lambda-hat, SPEC 12),
:func:`reaches` and :func:`progresses` what its guard asks of a plan, :func:`continuation` and
:func:`true_continuation` her continuation under a plan.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import torch

from ...config import KEEP
from ...game.distributed import LOCAL
from ...game.fse import driver_best_response, fse_dp
from ...game.goal import goal_offsets
from ...game.horizon import terminal_value
from ...game.layouts import Road, driver_coefficients, leader_coefficients
from ...game.scenario import Tables
from ...game.solver import LeaderSolverOptions
from ...learn.reach import among


@dataclass(frozen=True)
class Plan:
    """What the planner announces and what the driver answers, for every state."""

    leader_policy: torch.Tensor
    """``[T, S, mL]`` the announced y^L."""
    driver_response: torch.Tensor
    """``[T, S, mF]`` the true driver's best response y^F to it."""
    her_value: torch.Tensor | None = None
    """``[T+1, S]`` her V^F against it, with her own utility (what her answers weigh the future with)."""
    predicted: torch.Tensor | None = None
    """``[T, S, mF]`` her answer as the planner's model predicts it (the FSE's y^F; None for driver-only)."""


def planner_terminal(tables: Tables, model: torch.Tensor, terminal: str = "none", stages: int = 0) -> torch.Tensor:
    """V_T ``[S]`` of the planner whose driver model (and own utility, Alg. 4) is ``model [S, mL, mF]``:
    q (``none``) or an estimate of the value beyond the horizon (``plan.terminal_value``, SPEC 14;
    ``stages`` 0: twice the road's positions)."""
    cfg = tables.config
    return terminal_value(terminal, tables.next_state, model, tables.terminal_reward, cfg.gamma, tables.goal_mask,
                          stages or 2 * cfg.positions, tables.arrival_goal)


def make_plan(tables: Tables, model: torch.Tensor | None, true_type: int,
              options: LeaderSolverOptions = LeaderSolverOptions(), parallel=LOCAL, terminal: str = "none",
              terminal_stages: int = 0, sigma=None, allowed: torch.Tensor | None = None, tremble: float = 0.0) -> Plan:
    """The planner's announcement with driver model ``model [S, mL, mF]`` (None: driver-only,
    the planner announces keep everywhere) and the answer of the driver of 0-based ``true_type``
    (with her own sigma, SPEC 17). ``terminal``: the planner's value beyond its horizon
    (:func:`planner_terminal`); she answers with the scenario's q (SPEC 8). ``sigma``: the decision
    indicator the planner assumes (default the scenario's; the oracle that knows her: hers). ``allowed``
    ``[T, S, mL]`` or ``[S, mL]``: the shield's mask (SPEC 19, :meth:`~torchstack.game.layouts.Road.shield`);
    ``tremble``: the trembling hand the plan prices (SPEC 19)."""
    cfg = tables.config
    ns, q = tables.next_state, tables.terminal_reward
    S, mL, _ = ns.shape
    arrival = tables.arrival_goal
    predicted = None
    if model is None:
        policy = torch.zeros(cfg.horizon, S, mL, dtype=q.dtype, device=q.device)
        policy[..., KEEP] = 1.0
    else:
        VT = planner_terminal(tables, model, terminal, terminal_stages)
        fse = fse_dp(ns, model, model, VT, cfg.sigma if sigma is None else sigma, cfg.lam, cfg.gamma, arrival, options,
                     parallel, allowed=allowed, tremble=tremble)
        policy, predicted = fse.leader_policy, fse.driver_response
    V, response = driver_best_response(ns, tables.driver_reward[true_type], q, policy, cfg.driver_sigma(true_type),
                                       cfg.lam, cfg.gamma, arrival)
    return Plan(policy, response, V, predicted)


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
        goal = tables.arrival_goal  # the goal mask on X_set (the absorbing state is not in it)
        self.goal = None if goal is None else torch.cat([goal[self.X], goal.new_zeros(1)])

    def cut(self, t: torch.Tensor) -> torch.Tensor:
        """``[..., S, mL, mF]`` -> ``[..., n + 1, mL, mF]`` (the absorbing state's row 0)."""
        return torch.cat([t[..., self.X, :, :], torch.zeros_like(t[..., :1, :, :])], -3)

    def cut_values(self, v: torch.Tensor) -> torch.Tensor:
        """``[S]`` -> ``[n + 1]``."""
        return torch.cat([v[self.X], torch.zeros_like(v[:1])])

    def cut_mask(self, m: torch.Tensor | None) -> torch.Tensor | None:
        """A shield's mask ``[T, S, mL]`` -> ``[T, n + 1, mL]`` (every action allowed at the absorbing state)."""
        if m is None:
            return None
        return torch.cat([m[:, self.X], torch.ones_like(m[:, :1])], 1)

    def full(self, x: torch.Tensor) -> torch.Tensor:
        """On every state: ``[T, n + 1, m]`` (a policy or an answer: keep elsewhere) or ``[T, n + 1]`` (values: 0)."""
        out = torch.zeros(x.shape[0], self.S, *x.shape[2:], dtype=x.dtype, device=x.device)
        if x.dim() == 3:
            out[..., KEEP] = 1.0
        out[:, self.X] = x[:, :-1]
        return out


def traffic_plan(road: Road, model: torch.Tensor | None, w_model: torch.Tensor | None, true_type: int | None, step: int,
                 options: LeaderSolverOptions = LeaderSolverOptions(), parallel=LOCAL, terminal: str = "none",
                 terminal_stages: int = 0, at: int | None = None, sigma=None, shield: bool = False,
                 tremble: float = 0.0) -> Plan:
    """:func:`~torchstack.drive.planning.make_plan` at episode ``step`` among traffic: the planner's model
    ``model [S, mL, mF]`` with coefficients ``w_model [6]`` for the vehicles (None: driver-only, keep
    everywhere), and the answer of driver ``true_type`` with her own utility among them.

    ``true_type`` None: no answer is computed (the plan's response is keep; an assistant that only announces).
    ``at``: solve only on the states reachable from state ``at`` within the horizon (SPEC 8's X_set,
    :class:`XSet`; the plan and her answer at ``at`` are the same, and its cost no longer grows with the road);
    the plan's other states then announce keep. ``sigma``: the decision indicator the planner assumes
    (default the scenario's); she answers with her own (SPEC 17). ``shield``: within the road's shield of this
    step (SPEC 19, :meth:`~torchstack.game.layouts.Road.shield`); ``tremble``: her trembling hand priced."""
    tables = road.tables
    allowed = road.shield(step) if shield and model is not None else None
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
        allowed = sub.cut_mask(allowed)
    n = ns.shape[0]
    predicted, V = None, None
    if g is None:
        policy = torch.zeros(cfg.horizon, n, mL, dtype=q.dtype, device=q.device)
        policy[..., KEEP] = 1.0
    else:
        fse = fse_dp(ns, g, g, VT, cfg.sigma if sigma is None else sigma, cfg.lam, cfg.gamma, goal, options,
                     parallel, alive=alive, allowed=allowed, tremble=tremble)
        policy, predicted = fse.leader_policy, fse.driver_response
    if her is None:
        response = torch.zeros(cfg.horizon, n, mF, dtype=q.dtype, device=q.device)
        response[..., KEEP] = 1.0
    else:
        V, response = driver_best_response(ns, her, q_s, policy, cfg.driver_sigma(true_type), cfg.lam, cfg.gamma, goal,
                                           alive=alive)
    if sub is None:
        return Plan(policy, response, V, predicted)
    full = lambda t: None if t is None else sub.full(t)  # noqa: E731
    return Plan(full(policy), full(response), full(V), full(predicted))


def traffic_planner(road: Road, model: torch.Tensor | None, w_model: torch.Tensor | None, true_type: int,
                    options: LeaderSolverOptions = LeaderSolverOptions(), parallel=LOCAL, terminal: str = "none",
                    terminal_stages: int = 0, local: bool = False, sigma=None, shield: bool = False,
                    tremble: float = 0.0):
    """``(step, x) -> Plan``: :func:`traffic_plan` of one planner model and one driver. By default each
    step's plan is made once, over every state (the vehicles of step k are where they are in every
    drive, so every drive from every start shares it: what an evaluation over many starts wants);
    ``local``: a plan on the states reachable from x at every step (one drive: its cost does not grow
    with the road). ``shield``, ``tremble``: :class:`Plans`' (``plan.shield = "keep"``, ``plan.tremble``)."""
    return Plans(Planner(model, w_model, sigma), true_type, road, options, parallel, terminal, terminal_stages, local,
                 shield, tremble)


def plan_of(tables: Tables, utility: torch.Tensor, lam: float, options: LeaderSolverOptions = LeaderSolverOptions(),
            parallel=LOCAL, terminal: str = "none", terminal_stages: int = 0, road: Road | None = None,
            w: torch.Tensor | None = None, step: int = 0, at: int | None = None, sigma=None,
            allowed: torch.Tensor | None = None, tremble: float = 0.0):
    """The planner's FSE with driver model ``utility [S, mL, mF]`` as both players' utility (Alg. 4)
    and rationality ``lam``: ``(announced y^L [T, S, mL], her V^F under the model [T+1, S], her
    predicted response y^F [T, S, mF])``; ``terminal``: its value beyond the horizon
    (:func:`~torchstack.drive.planning.planner_terminal`). Among traffic (``road``): the plan made at
    episode ``step``, the model seeing the vehicles with coefficients ``w [6]``; with ``at``, on X_set of that
    state (:class:`~torchstack.drive.planning.plans.XSet`: the same where its rows and the drive look; keep, 0
    elsewhere).
    ``sigma``: what the model assumes of her decisions (its learned engagement s_t, SPEC 17; default the scenario's).
    ``allowed`` ``[T, S, mL]``: the shield's mask of this step (SPEC 19, :meth:`~torchstack.game.layouts.Road.shield`);
    ``tremble``: her trembling hand priced."""
    cfg = tables.config
    VT = planner_terminal(tables, utility, terminal, terminal_stages)
    g, alive = (road.utility(utility, w, step), road.alive(step)) if among(road) else (utility, None)
    ns, goal, sub = tables.next_state, tables.arrival_goal, None
    if among(road) and at is not None:
        sub = XSet(tables, alive, at)
        ns, alive, goal, VT, g = sub.next_state, sub.alive, sub.goal, sub.cut_values(VT), tuple(sub.cut(h) for h in g)
        allowed = sub.cut_mask(allowed)
    fse = fse_dp(ns, g, g, VT, cfg.sigma if sigma is None else sigma, lam, cfg.gamma, goal, options, parallel,
                 alive=alive, allowed=allowed, tremble=tremble)
    if sub is None:
        return fse.leader_policy, fse.driver_value, fse.driver_response
    return sub.full(fse.leader_policy), sub.full(fse.driver_value), sub.full(fse.driver_response)


def reaches(tables: Tables, policy: torch.Tensor, response: torch.Tensor, x: int, steps: int) -> bool:
    """Whether the drive from ``x`` that a plan predicts (both players' first maxima at stage 0 of
    ``policy [T, S, mL]`` and ``response [T, S, mF]``) reaches the goal within ``steps`` steps."""
    goal = tables.goal_mask
    lead, her = policy[0].argmax(-1), response[0].argmax(-1)
    for _ in range(steps):
        if goal[x]:
            return True
        x = int(tables.next_state[x, lead[x], her[x]])
    return bool(goal[x])


def progresses(road: Road, step: int, policy: torch.Tensor, response: torch.Tensor, x: int, steps: int) -> bool:
    """Among traffic, what a plan made at ``step`` predicts over its horizon (stage tau at step + tau,
    both players' first maxima, at most ``steps`` steps): the drive meets no vehicle, and it reaches
    the goal or ends nearer to it than ``x`` (a plan is remade at every step, so that is all it says)."""
    tables = road.tables
    goal, collide = tables.goal_mask, road.stages(step).collide
    x0 = x
    for tau in range(min(steps, policy.shape[0])):
        if goal[x]:
            return True
        a, b = int(policy[tau, x].argmax()), int(response[tau, x].argmax())
        if bool(collide[tau, x, a, b]):
            return False
        x = int(tables.next_state[x, a, b])
    if goal[x]:
        return True
    ends = tables.states[[x, x0]]  # nearer: fewer positions from the goal's nearest cell
    far, far0 = goal_offsets(tables.config, ends[:, 0], ends[:, 1])[0].tolist()
    return far < far0


def continuation(tables: Tables, VF1: torch.Tensor, alive: torch.Tensor | None = None) -> torch.Tensor:
    """gamma V^F_1(f(x, a, b)) ``[S, mL, mF]`` from her values at stage 1 ``[S]``; 0 where ``alive [S, mL, mF]``
    is False (a move that meets a vehicle ends the drive)."""
    V = tables.config.gamma * VF1[tables.next_state]
    return V if alive is None else torch.where(alive, V, torch.zeros_like(V))


def true_continuation(tables: Tables, k: int, policy: torch.Tensor, road: Road | None = None,
                      step: int = 0) -> torch.Tensor:
    """Her own gamma V^F_1(f(x, ., .)) ``[S, mL, mF]``: driver ``k`` (0-based) best-responding to the
    announced ``policy [T, S, mL]`` with her true utility and the scenario's lambda (among traffic:
    her own per-stage utilities for a plan made at ``step``)."""
    cfg = tables.config
    g, alive = (road.her_utility(k, step), road.alive(step)) if among(road) else (tables.driver_reward[k], None)
    V, _ = driver_best_response(tables.next_state, g, tables.terminal_reward, policy,
                                cfg.driver_sigma(k), cfg.lam, cfg.gamma, tables.arrival_goal, alive=alive)
    return continuation(tables, V[1], None if alive is None else alive[0])


# --------------------------------------------------------------------------- a scheme's planner and its plans


class Planner(NamedTuple):
    """What a scheme plans with (:func:`planner_of`)."""

    utility: torch.Tensor | None
    """``[S, mL, mF]`` the planner's driver model on the world's tables (None: driver-only, keep everywhere)."""
    w: torch.Tensor
    """``[6]`` the coefficients it sees the vehicles with."""
    sigma: tuple | None = None
    """What it assumes of her decisions: a model's learned engagement s_t or her own sigma (SPEC 17); None: the
    scenario's."""


def planner_of(scheme: str, tables: Tables, k: int, model=None, params=None, utility: torch.Tensor | None = None
               ) -> Planner:
    """The :class:`Planner` of ``scheme`` for driver ``k`` (0-based) on ``tables``: ``oracle`` her own utility,
    coefficients and sigma; ``driver-only`` none; ``identifiable`` the given ``utility`` with her coefficients;
    any other the driver ``model`` (on these tables) at ``params``: its utility, the coefficients it sees the
    vehicles with and its s_t (SPEC 17)."""
    if scheme == "oracle":
        return Planner(tables.driver_reward[k], driver_coefficients(tables, k), tables.config.driver_sigma(k))
    if scheme == "driver-only":
        return Planner(None, leader_coefficients(tables))
    if scheme == "identifiable":
        return Planner(utility, driver_coefficients(tables, k))
    return Planner(model.utility(params).detach(), model.coefficients(params), model.sigma(params))


class Plans:
    """A :class:`Planner`'s plans for driver ``k`` (0-based, her answer computed with each) on ``road``, made as a
    drive asks for them: ``plans(key, x)``; with ``shield`` within the road's shield (SPEC 19), pricing her
    ``tremble``. On a still road one plan serves every step of every drive (made
    once, :func:`make_plan`); among traffic one per key (:func:`traffic_plan`): over every state and kept, where
    the key's stage tables are the same in every drive (``road.steps_shared``: an evaluation from many starts
    shares them), else (``local``, or a simulator's observations) on the states reachable from her state."""

    def __init__(self, planner: Planner, k: int, road: Road, options: LeaderSolverOptions = LeaderSolverOptions(),
                 parallel=LOCAL, terminal: str = "none", terminal_stages: int = 0, local: bool = False,
                 shield: bool = False, tremble: float = 0.0):
        self.planner, self.k, self.road, self.options, self.parallel = planner, k, road, options, parallel
        self.terminal, self.terminal_stages = terminal, terminal_stages
        self.local = local or not road.steps_shared
        self.shield, self.tremble = shield, tremble
        self._made: dict = {}

    @classmethod
    def of(cls, planner: Planner, k: int, world, config, parallel=LOCAL, local: bool = False) -> "Plans":
        """``planner``'s plans for driver ``k`` on ``world``'s road, under ``config``'s ``plan`` table (its value
        beyond the horizon) and its ``solver`` table."""
        pc = config.plan
        return cls(planner, k, world.road, LeaderSolverOptions.from_config(config.solver), parallel, pc.terminal_value,
                   pc.terminal_stages, local, pc.shield == "keep", pc.tremble)

    def __call__(self, key: int, x: int) -> Plan:
        g, w, sigma = self.planner
        args = (self.options, self.parallel, self.terminal, self.terminal_stages)
        safety = {"tremble": self.tremble}
        if not self.road.has_traffic:
            if None not in self._made:
                allowed = self.road.shield(0) if self.shield and g is not None else None
                self._made[None] = make_plan(self.road.tables, g, self.k, *args, sigma=sigma, allowed=allowed, **safety)
            return self._made[None]
        if self.local:
            return traffic_plan(self.road, g, w, self.k, key, *args, at=x, sigma=sigma, shield=self.shield, **safety)
        if key not in self._made:
            self._made[key] = traffic_plan(self.road, g, w, self.k, key, *args, sigma=sigma, shield=self.shield,
                                           **safety)
        return self._made[key]
