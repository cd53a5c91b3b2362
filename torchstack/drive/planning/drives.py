"""Drives (SPEC 8, paper Alg. 4): the receding-horizon loop of a planner's announcements and her answers.

:func:`run_episode` drives a plan on a still road; :func:`run_traffic_episode` among traffic, with a new
plan at every step (a move that meets a vehicle ends the drive, ``crashed``). A run may force her action
once at a given state or step (the paper's robustness cases, SPEC 8).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import torch

from ...game.layouts import Road
from ...game.scenario import Tables
from .plans import Plan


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
