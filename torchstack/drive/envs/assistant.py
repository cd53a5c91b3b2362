"""The Stackelberg assistant: the planner of Alg. 4 as an agent of the gymnasium env (SPEC 13).

It announces its plan and plays argmax y^L_{0,x}; with the argmax driver its episodes equal
:func:`torchstack.drive.planning.run_episode`'s step for step. Among traffic (SPEC 14) it plans again at
every step, on the states reachable from where the car is, with the vehicles where they will be
(:func:`torchstack.drive.planning.plans.traffic_plan`), and its episodes equal
:func:`~torchstack.drive.planning.drives.run_traffic_episode`'s. One built from a checkpoint (its
driver model, optionally adapted to one type): :func:`torchstack.assistants.load_assistant`.
"""
from __future__ import annotations

import torch

from ...game.layouts import Road, leader_coefficients
from ...game.scenario import Tables, state_index
from ...game.solver import LeaderSolverOptions
from ..planning.drives import Episode
from ..planning.plans import make_plan, traffic_plan
from .responses import DRIVERS


class StackelbergAssistant:
    """The planner of Alg. 4 as an agent of :class:`AssistiveDrivingEnv`.

    It plans the FSE once with its driver model ``utility [S, mL, mF]`` (as :func:`make_plan`; None:
    driver-only, keep everywhere), announces ``leader_policy [T, S, mL]`` to the env and plays
    argmax y^L_{0,x} (``action="sample"``: a draw, from its own ``generator``). Among traffic it sees the
    vehicles with ``coefficients [6]`` (a structured model's w; default the leader's) and must announce
    before every step (:meth:`drive` does). ``sigma``: what it assumes of her decisions (a model's
    learned engagement s_t, SPEC 17; default the scenario's sigma). ``shield``: its plans keep to SPEC 19's
    shield on her keep (an assistant from a checkpoint, :func:`torchstack.assistants.load_assistant`, takes
    ``plan.shield`` of its config, on by default); ``tremble``: the trembling hand its plans price.
    """

    def __init__(self, tables: Tables, utility: torch.Tensor | None, action: str = "argmax",
                 options: LeaderSolverOptions = LeaderSolverOptions(), generator: torch.Generator | None = None,
                 coefficients: torch.Tensor | None = None, sigma=None, shield: bool = False, tremble: float = 0.0):
        if action not in DRIVERS:
            raise ValueError(f"action {action!r}: expected one of {', '.join(DRIVERS)}")
        self.tables, self.action, self.generator, self.options = tables, action, generator, options
        self.utility, self.sigma, self.shield, self.tremble = utility, sigma, shield, tremble
        self.road = Road(tables) if tables.config.traffic else None
        self.coefficients = leader_coefficients(tables) if coefficients is None else coefficients
        if self.road is None:  # only the announcement is used
            allowed = Road(tables).shield(0) if shield and utility is not None else None
            self._plan(make_plan(tables, utility, 0, options, sigma=sigma, allowed=allowed,
                                 tremble=tremble).leader_policy)

    def _plan(self, leader_policy: torch.Tensor) -> None:
        self.leader_policy = leader_policy
        self.actions = self.leader_policy[0].argmax(-1).tolist()
        """argmax y^L_{0,x} at every flat state x: what it plays (``action="argmax"``)."""

    def announce(self, env) -> None:
        """Announce the plan to ``env`` (any wrapper of an :class:`AssistiveDrivingEnv`); among traffic the
        plan of the env's episode step from its state."""
        u = env.unwrapped
        if self.road is not None:
            self._plan(traffic_plan(self.road, self.utility, self.coefficients, None, u.episode_step, self.options,
                                    at=u.state, sigma=self.sigma, shield=self.shield,
                                    tremble=self.tremble).leader_policy)
        u.announce(self.leader_policy)

    def act(self, observation) -> int:
        """The action at observation [p, y, v, ...]."""
        x = state_index(self.tables.config, observation[:3])
        if self.action == "argmax":
            return self.actions[x]
        return int(torch.multinomial(self.leader_policy[0, x], 1, generator=self.generator))

    def drive(self, env, seed: int | None = None, options: dict | None = None) -> Episode:
        """Announce, reset and drive one episode; returns it as a :class:`~torchstack.drive.planning.Episode`."""
        if self.road is None:
            self.announce(env)
        obs, _ = env.reset(seed=seed, options=options)
        x = state_index(self.tables.config, obs[:3])
        ep = Episode([x], [], [], [], reached=False)
        done = False
        while not done:
            if self.road is not None:
                self.announce(env)
            a = self.act(obs)
            obs, r, terminated, truncated, info = env.step(a)
            ep.leader_actions.append(a)
            ep.driver_actions.append(int(info["driver_action"]))
            ep.rewards.append(float(r))
            ep.states.append(state_index(self.tables.config, obs[:3]))
            ep.reached = bool(info["reached"])
            ep.crashed = ep.crashed or bool(info["crashed"])
            done = terminated or truncated
        return ep


def adaptation_rows(pool, adapt, generator: torch.Generator) -> int:
    """How many of the driver's decision-tree rows Alg. 3 looks at (the distinct trees its C
    iterations draw, as :func:`~torchstack.learn.adaptation.adapt_parameters` draws them with a generator in
    this state; the generator itself is not advanced)."""
    trees = torch.unique(pool.tree)
    gen = torch.Generator().set_state(generator.get_state())
    k = min(adapt.trees, trees.numel())
    used = set()
    for _ in range(adapt.iterations):
        used.update(trees[torch.randperm(trees.numel(), generator=gen)[:k]].tolist())
    return int(torch.isin(pool.tree, torch.tensor(sorted(used), dtype=pool.tree.dtype)).sum())
