"""Receding-horizon shared control (SPEC.md section 8, paper Alg. 4).

At every step the planner solves the FSE over the next T steps with its driver model g_hat
as both its own utility and the driver's (Alg. 4 sets g^L = g^F_theta), announces y^L and
plays from y^L_{0, x_t}; the driver best-responds to the announced y^L with her true utility
and plays from her y^F_{0, x_t}.

The DP runs over all states at once, which gives the same y^L_{0, x_t} as a DP restricted to
the states reachable from x_t (X_set of Alg. 4 is only a saving). Since the scenario is
time-invariant, the announced policy does not depend on the step, so one plan serves every
step of every episode with the same driver model: :func:`make_plan` computes it once (a road with
traffic is not time-invariant: :mod:`torchstack.drive.traffic` plans at every step). The planner's
value beyond its horizon (``plan.terminal_value``, SPEC 14) is :func:`planner_terminal`'s.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import torch

from ..config import KEEP, ScenarioConfig
from ..game.distributed import LOCAL
from ..game.fse import driver_best_response, fse_dp
from ..game.horizon import terminal_value
from ..game.solver import LeaderSolverOptions
from ..game.scenario import Tables

SCHEMES = ("adapted", "meta", "driver-only", "oracle", "scratch", "identifiable")
"""adapted: the adapted utility; meta: the meta utility; driver-only: the planner announces and
plays keep; oracle: the true utility; scratch: adapted from an uninformed (zero) utility;
identifiable: her true utility with its per-(x, a) row means (which no data identify, SPEC 10)
replaced by the adapted model's, the best that her choices can teach (issue 17)."""

PAPER_STARTS = {0: (0, 0, 0), 1: (0, 1, 0), 2: (0, 0, 0), 3: (0, 1, 0), 4: (0, 1, 0)}
"""Start state of each type in the paper's Fig. 3 (0-based type -> [p, y, v]; SPEC 9)."""

PAPER_FORCED = {2: [((3, 2, 2), 2), ((6, 0, 2), 3)], 4: [((2, 1, 2), 2)]}
"""The paper's forced deviations (SPEC 8): type 3 decelerates at [3,2,2] and turns left at
[6,0,2]; type 5 decelerates at [2,1,2]. 0-based type -> [(state, action)]."""


def is_paper_layout(scenario: ScenarioConfig) -> bool:
    """True where the road, obstacles, goal and the number of types are the paper's, so that its
    start states and forced deviations (:data:`PAPER_STARTS`, :data:`PAPER_FORCED`) mean something."""
    paper = ScenarioConfig()
    return all(getattr(scenario, k) == getattr(paper, k) for k in ("positions", "lanes", "velocities", "goal")) \
        and set(map(tuple, scenario.obstacles)) == set(map(tuple, paper.obstacles)) \
        and scenario.num_types == paper.num_types


def start_of(scenario: ScenarioConfig, k: int):
    """The start state [p, y, v] of 0-based type ``k``: her ``start`` in the config, else her start in
    the paper (paper layout only), else None."""
    own = scenario.driver_types[k].start
    if own is not None:
        return tuple(own)
    return PAPER_STARTS.get(k) if is_paper_layout(scenario) else None


def forced_deviations(scenario: ScenarioConfig) -> dict:
    """The paper's forced deviations where they apply (the paper's layout), else none."""
    return PAPER_FORCED if is_paper_layout(scenario) else {}


@dataclass(frozen=True)
class Plan:
    """What the planner announces and what the driver answers, for every state."""

    leader_policy: torch.Tensor
    """``[T, S, mL]`` the announced y^L."""
    driver_response: torch.Tensor
    """``[T, S, mF]`` the true driver's best response y^F to it."""


def planner_terminal(tables: Tables, model: torch.Tensor, terminal: str = "none", stages: int = 0) -> torch.Tensor:
    """V_T ``[S]`` of the planner whose driver model (and own utility, Alg. 4) is ``model [S, mL, mF]``:
    q (``none``) or an estimate of the value beyond the horizon (``plan.terminal_value``, SPEC 14;
    ``stages`` 0: twice the road's positions)."""
    cfg = tables.config
    return terminal_value(terminal, tables.next_state, model, tables.terminal_reward, cfg.gamma, tables.goal_index,
                          stages or 2 * cfg.positions, tables.arrival_goal)


def make_plan(tables: Tables, model: torch.Tensor | None, true_type: int,
              options: LeaderSolverOptions = LeaderSolverOptions(), parallel=LOCAL, terminal: str = "none",
              terminal_stages: int = 0, sigma=None) -> Plan:
    """The planner's announcement with driver model ``model [S, mL, mF]`` (None: driver-only,
    the planner announces keep everywhere) and the answer of the driver of 0-based ``true_type``
    (with her own sigma, SPEC 17). ``terminal``: the planner's value beyond its horizon
    (:func:`planner_terminal`); she answers with the scenario's q (SPEC 8). ``sigma``: the decision
    indicator the planner assumes (default the scenario's; the oracle that knows her: hers)."""
    cfg = tables.config
    ns, q = tables.next_state, tables.terminal_reward
    S, mL, _ = ns.shape
    arrival = tables.arrival_goal
    if model is None:
        policy = torch.zeros(cfg.horizon, S, mL, dtype=q.dtype, device=q.device)
        policy[..., KEEP] = 1.0
    else:
        VT = planner_terminal(tables, model, terminal, terminal_stages)
        policy = fse_dp(ns, model, model, VT, cfg.sigma if sigma is None else sigma, cfg.lam, cfg.gamma, arrival,
                        options, parallel).leader_policy
    _, response = driver_best_response(ns, tables.driver_reward[true_type], q, policy, cfg.driver_sigma(true_type), cfg.lam,
                                       cfg.gamma, arrival)
    return Plan(policy, response)


@dataclass
class Episode:
    """One drive: states x_0..x_n, both players' actions, the driver's accumulated reward."""

    states: list
    leader_actions: list
    driver_actions: list
    rewards: list
    reached: bool
    forced_applied: bool = False
    notes: list = field(default_factory=list)
    crashed: bool = False
    """The drive entered an obstacle cell (SPEC 2: a collision is absorbing)."""

    @property
    def steps(self) -> int:
        return len(self.leader_actions)

    @property
    def total_reward(self) -> float:
        return float(sum(self.rewards))

    def step(self, tables: Tables, driver_reward: torch.Tensor, x: int, a: int, b: int) -> int:
        """Add the step (x, a, b) with her reward g^F(x, a, b) (plus q on reaching the goal) from
        ``driver_reward [S, mL, mF]``; returns the next state f(x, a, b)."""
        x2 = int(tables.next_state[x, a, b])
        r = float(driver_reward[x, a, b])
        if x2 == tables.goal_index:
            r += float(tables.terminal_reward[x2])
            self.reached = True
        self.crashed = self.crashed or x2 in tables.crash_states
        self.leader_actions.append(a)
        self.driver_actions.append(b)
        self.rewards.append(r)
        self.states.append(x2)
        return x2


def pick(p: torch.Tensor, how: str, generator: torch.Generator | None) -> int:
    """An action from the distribution ``p [m]``: its first maximum (``argmax``) or a sample."""
    if how == "argmax":
        return int(p.argmax())
    return int(torch.multinomial(p, 1, generator=generator))


def run_episode(tables: Tables, plan: Plan, true_type: int, start: int, max_steps: int = 15,
                planner_action: str = "argmax", driver_action: str = "argmax",
                generator: torch.Generator | None = None, force=None) -> Episode:
    """Drive from flat state ``start`` until the goal or ``max_steps`` (Alg. 4).

    ``force``: a list of ``{"state": s, "action": b}`` or ``{"step": k, "action": b}``: the driver
    plays b instead of her own choice, once each, the first time the drive is at state s (or at
    step k). The driver's accumulated reward is the sum of g^F_theta(x_t, u^L_t, u^F_t), plus q
    at the goal.
    """
    g_true = tables.driver_reward[true_type]
    goal = tables.goal_index
    x = int(start)
    ep = Episode([x], [], [], [], reached=(x == goal))
    pending = [dict(f) for f in (force or [])]
    for step in range(max_steps):
        if ep.reached:
            break
        a = pick(plan.leader_policy[0, x], planner_action, generator)
        b = forced(pending, ep, x, step, pick(plan.driver_response[0, x], driver_action, generator))
        x = ep.step(tables, g_true, x, a, b)
    return unforced(pending, ep)


def forced(pending: list, ep: Episode, x: int, step: int, b: int) -> int:
    """Her action b, or the first pending forced action of state ``x`` or ``step`` (then no longer pending)."""
    for f in pending:
        if f.get("state") == x or f.get("step") == step:
            if b == f["action"]:
                ep.notes.append(f"forced action {f['action']} equals the driver's own choice at step {step}")
            ep.forced_applied = True
            pending.remove(f)
            return int(f["action"])
    return b


def unforced(pending: list, ep: Episode) -> Episode:
    """``ep``, with a note for each forced action that never applied."""
    for f in pending:
        ep.notes.append(f"forced action {f} never applied: the drive did not visit that state/step")
    return ep
