"""The assistant in highway-env (SPEC 15, issue 27): Alg. 4 on the abstraction of each simulator state.

At every step the assistant reads the abstraction of the highway-env state (:meth:`~torchstack.drive.
highway.TorchstackHighwayEnv.abstract`: the ego's [p, y, v] and every other car as a traffic entry
[p, y, v] with its current speed), makes a plan on the game of that abstraction (its planning tables:
the scenario under ``highway.lane_change``; among cars, the plan of SPEC 14 made at step 0 of their
abstraction, on the states reachable within the horizon), announces it, and plays its action; the
driver answers on the same abstraction (a torchstack type: her quantal response to the announcement,
her own utility among the cars); highway-env moves every car, checks collisions and the assistant
reads the next state.

Per step the drive records what the game predicted for (x, a, b) and what highway-env did: the
abstraction's **mismatch**, by cause (``position``, ``lane``, ``speed`` of the next state, ``crash``:
highway-env says crashed and the game did not predict it, ``no crash``: the game predicted a crash that
highway-env did not see). Her reward at a step is her stage utility on the abstraction (plus q at the goal).
"""
from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from typing import NamedTuple

import gymnasium
import torch

from ..config import KEEP, Config
from ..drive.envs.highway import HIGHWAY_ID, combined_targets, highway_config
from ..drive.online.assistant import OnlineEpisode
from ..drive.planning.drives import Episode, pick
from ..drive.planning.plans import make_plan, traffic_plan
from ..game.distributed import LOCAL
from ..game.layouts import ObservedRoad, Road, driver_coefficients, leader_coefficients
from ..game.scenario import build_tables, state_index, state_of
from ..game.solver import LeaderSolverOptions
from ..learn.models import driver_model


@dataclass
class HighwayEpisode(Episode):
    """A drive in highway-env (:class:`~torchstack.drive.planning.Episode`: the abstract states and both
    players' actions), with each step's mismatch causes and the wall time of the drive."""

    mismatch: list = field(default_factory=list)
    """Per step, the causes of the difference between the game's predicted next state and highway-env's."""
    seconds: float = 0.0
    frames: list = field(default_factory=list)


@dataclass
class HighwayOnlineEpisode(OnlineEpisode):
    """An online drive in highway-env (:class:`~torchstack.drive.online.assistant.OnlineEpisode`: what each
    step announced and learned), with each step's mismatch causes and the wall time of the drive."""

    mismatch: list = field(default_factory=list)
    seconds: float = 0.0


def mismatch_causes(predicted: tuple, seen: tuple, predicted_crash: bool, crashed: bool) -> list:
    """What differs between the game's prediction (``predicted`` [p, y, v], ``predicted_crash``) and what
    highway-env did (``seen``, ``crashed``): a list of ``position``, ``lane``, ``speed``, ``crash``, ``no crash``."""
    out = [name for name, a, b in zip(("position", "lane", "speed"), predicted, seen) if a != b]
    if crashed and not predicted_crash:
        out.append("crash")
    if predicted_crash and not crashed:
        out.append("no crash")
    return out


class Planner(NamedTuple):
    """What a drive in highway-env plans with (:meth:`HighwayAssistant.model_of`)."""

    utility: torch.Tensor | None
    """``[S, mL, mF]`` the planner's driver model on the planning tables (None: driver-only)."""
    w: torch.Tensor
    """``[6]`` the coefficients it sees the cars with."""
    sigma: tuple | None = None
    """What it assumes of her decisions: a model's learned engagement s_t or her sigma (SPEC 17); None: the
    scenario's."""


class HighwayAssistant:
    """Alg. 4 in highway-env for one run's config: the planning tables (the scenario under
    ``highway.lane_change``), and :meth:`drive`."""

    def __init__(self, config: Config, options: LeaderSolverOptions = LeaderSolverOptions(), parallel=LOCAL,
                 device: str = "cpu"):
        self.config = highway_config(config)
        self.tables = build_tables(dataclasses.replace(self.config.scenario, traffic=())).to(device)
        self.road = Road(self.tables)
        self.options, self.parallel = options, parallel
        self._plans = {}

    @property
    def without_cars(self) -> bool:
        """No car but hers on the road (no scenario traffic, no IDM traffic): one plan serves every step."""
        return not self.config.scenario.traffic and self.config.highway.traffic != "idm"

    def planning_model(self, model):
        """``model``'s kind on the planning tables (the same parameters plan there)."""
        return driver_model(model.kind, self.tables, self.config.train)

    def online_model(self, model):
        """The driver model an online assistant learns on in highway-env (:meth:`planning_model`)."""
        return self.planning_model(model)

    def online_road(self) -> ObservedRoad | None:
        """The road an online assistant plans and learns on among highway-env's cars: an
        :class:`~torchstack.game.layouts.ObservedRoad` whose traffic is each step's abstraction of the cars
        (:class:`HighwayWorld` observes it); None without cars."""
        return None if self.without_cars else ObservedRoad(self.tables, terms=self.road.terms)

    def model_of(self, scheme: str, k: int, model, params) -> Planner:
        """The :class:`Planner` under ``scheme``: the model's utility on the planning tables, the coefficients it
        sees the cars with and its engagement s_t (SPEC 17); her own utility, coefficients and sigma for
        ``oracle``; no utility for ``driver-only``."""
        if scheme == "oracle":
            return Planner(self.tables.driver_reward[k], driver_coefficients(self.tables, k),
                           self.config.scenario.driver_sigma(k))
        if scheme == "driver-only":
            return Planner(None, leader_coefficients(self.tables))
        on_these = self.planning_model(model)
        w = on_these.coefficients(params) if model.kind != "tabular" else leader_coefficients(self.tables)
        return Planner(on_these.utility(params).detach(), w, on_these.sigma(params))

    def _plan(self, planner: Planner, k: int, x: int, traffic: tuple):
        pc, (g, w, sigma) = self.config.plan, planner
        if not traffic:  # no car on the road: Alg. 4's time-invariant plan, made once
            key = (id(g), k, sigma)
            if key not in self._plans:
                self._plans[key] = (g, make_plan(self.tables, g, k, self.options, self.parallel, pc.terminal_value,
                                                 pc.terminal_stages, sigma))
            return self._plans[key][1], self.road
        sc = dataclasses.replace(self.tables.config, traffic=tuple(traffic))
        road = Road(dataclasses.replace(self.tables, config=sc), terms=self.road.terms)
        return traffic_plan(road, g, w, k, 0, self.options, self.parallel, pc.terminal_value, pc.terminal_stages,
                            at=x, sigma=sigma), road

    def _advance(self, ep: HighwayEpisode, info: dict, a: int, b: int, r: float, mismatch: list) -> int:
        """Add a step to ``ep`` from highway-env's ``info`` (its own crash check; q on reaching the goal);
        returns the next abstract state."""
        x2 = state_index(self.config.scenario, info["state"])
        ep.reached, ep.crashed = bool(info["reached"]) and not info["crashed"], bool(info["crashed"])
        ep.leader_actions.append(a)
        ep.driver_actions.append(b)
        ep.rewards.append(r + (float(self.tables.terminal_reward[self.tables.goal_index]) if ep.reached else 0.0))
        ep.states.append(x2)
        ep.mismatch.append(mismatch)
        return x2

    def drive_idm(self, k: int, start: tuple, seed: int = 0, max_steps: int | None = None) -> HighwayEpisode:
        """highway-env's own IDM/MOBIL car from ``start`` (no assistant, no driver: the baseline), with her
        (driver ``k``'s) utility of each of its moves: of the action pair that SPEC 2 maps to its change of
        lane and speed (the leader's keep where one does), her crash cost where none does. ``reached``: its
        cell is the goal's (it never stops)."""
        sc = self.config.scenario
        max_steps = max_steps or self.config.step_limit
        env = gymnasium.make(HIGHWAY_ID, config=self.config, start=start, max_steps=max_steps, idm_ego=True)
        t0 = time.perf_counter()
        try:
            _, info = env.reset(seed=seed)
            x = state_index(sc, info["state"])
            ep = HighwayEpisode([x], [], [], [], reached=bool(info["reached"]))
            her = self.road.her_utility(k, 0)
            for _ in range(max_steps):
                if ep.reached or ep.crashed:
                    break
                _, _, terminated, truncated, info = env.step(None)
                (_, y, v), (_, y2, v2) = state_of(sc, x), info["state"]
                pairs = [(a, b) for a in range(6) for b in range(6) if combined_targets(sc, y, v, a, b) == (y2, v2)]
                a, b = min(pairs) if pairs else (KEEP, KEEP)
                r = float(her[x, a, b]) if pairs else float(her[x].min())
                x = self._advance(ep, info, a, b, r, [] if pairs else ["unmatched"])
                if terminated or truncated:
                    break
        finally:
            env.close()
        ep.seconds = time.perf_counter() - t0
        return ep

    def drive(self, planner: Planner, k: int, start: tuple, seed: int = 0, max_steps: int | None = None,
              planner_action: str = "argmax", driver_action: str = "argmax", generator=None,
              render: bool = False) -> HighwayEpisode:
        """Driver ``k`` (0-based) from ``start`` [p, y, v] in highway-env under the ``planner``
        (:meth:`model_of`); ``render``: keep an rgb frame per step (``frames``)."""
        sc, tables = self.config.scenario, self.tables
        max_steps = max_steps or self.config.step_limit
        env = gymnasium.make(HIGHWAY_ID, config=self.config, start=start, max_steps=max_steps,
                             render_mode="rgb_array" if render else None)
        t0 = time.perf_counter()
        try:
            _, info = env.reset(seed=seed)
            x = state_index(sc, info["state"])
            ep = HighwayEpisode([x], [], [], [], reached=bool(info["reached"]))
            if render:
                ep.frames.append(env.render())
            for _ in range(max_steps):
                if ep.reached or ep.crashed:
                    break
                plan, road = self._plan(planner, k, x, info["traffic"])
                a = pick(plan.leader_policy[0, x], planner_action, generator)
                b = pick(plan.driver_response[0, x], driver_action, generator)
                st = road.stages(0)
                predicted = int(tables.next_state[x, a, b])
                predicted_crash = predicted in tables.crash_states or (st is not None and bool(st.collide[0, x, a, b]))
                her = road.her_utility(k, 0)
                r = float((her[0] if isinstance(her, tuple) else her)[x, a, b])
                _, _, terminated, truncated, info = env.step((a, b))
                x = self._advance(ep, info, a, b, r, mismatch_causes(state_of(sc, predicted), info["state"],
                                                                     predicted_crash, bool(info["crashed"])))
                if render:
                    ep.frames.append(env.render())
                if terminated or truncated:
                    break
        finally:
            env.close()
        ep.seconds = time.perf_counter() - t0
        return ep

    def drive_online(self, assistant, k: int, start: tuple, seed: int = 0, max_steps: int | None = None,
                     driver_action: str = "argmax", generator=None) -> HighwayOnlineEpisode:
        """Driver ``k`` (0-based) from ``start`` in highway-env with ``assistant`` (an
        :class:`~torchstack.drive.online.assistant.OnlineAssistant` on :attr:`tables`, :meth:`online_model`)
        learning from her answers at every step (SPEC 12): its turn at the abstract state, her answer on the
        abstraction, both actions in highway-env (:class:`HighwayWorld`), her row and the adaptation."""
        max_steps = max_steps or self.config.step_limit
        world = HighwayWorld(self, start, seed, max_steps, assistant.road)
        try:
            x = world.x
            ep = HighwayOnlineEpisode([x], [], [], [], reached=world.reached)
            for step in range(max_steps):
                if ep.reached or ep.crashed or world.done:
                    break
                turn = assistant.turn(x, world.plan_step(step), max_steps - ep.steps, generator)
                b = assistant.simulated_answer(k, turn, driver_action, generator)
                x = world.step(ep, turn.a, b, assistant.answered(ep, turn, b, k, assistant.her_utility(k, turn.step)))
            assistant.drives += 1
        finally:
            world.close()
        ep.mismatch, ep.seconds = world.mismatch, world.seconds
        return ep


class HighwayWorld:
    """highway-env as the world of a drive that the game steps first (an online drive, a person's): made at
    ``start`` [p, y, v] with ``seed``; :meth:`step` plays both actions there and corrects the episode's last
    step, the game's prediction, to what highway-env did (its next state, its crash check, q where it says the
    goal is reached), keeping the difference as the step's mismatch causes (:attr:`mismatch`)."""

    def __init__(self, sim: HighwayAssistant, start: tuple, seed: int = 0, max_steps: int | None = None,
                 road: ObservedRoad | None = None):
        self.scenario, self.tables = sim.config.scenario, sim.tables
        self.road = road if isinstance(road, ObservedRoad) else None
        """Among cars (:meth:`HighwayAssistant.online_road`): the road whose traffic each step's abstraction is."""
        self.env = gymnasium.make(HIGHWAY_ID, config=sim.config, start=start, max_steps=max_steps or sim.config.step_limit)
        self.t0 = time.perf_counter()
        _, info = self.env.reset(seed=seed)
        self.x, self.reached, self.done = state_index(self.scenario, info["state"]), bool(info["reached"]), False
        self.traffic = tuple(info["traffic"])
        """The other cars' abstraction now, ``((p, y, v), ...)`` (what the window draws)."""
        self.key = None if self.road is None else self.road.observe(self.traffic)
        self.mismatch: list = []
        self.seconds = 0.0

    def plan_step(self, step: int) -> int:
        """What the assistant plans at now, as the step it takes: among cars the key of their current abstraction
        (:class:`~torchstack.game.layouts.ObservedRoad`), else the episode ``step``."""
        return step if self.key is None else self.key

    def step(self, ep: Episode, a: int, b: int, predicted: int) -> int:
        """Both actions in highway-env after the game stepped ``ep`` to ``predicted``; returns the next state."""
        tables, sc = self.tables, self.scenario
        q = float(tables.terminal_reward[tables.goal_index])
        _, _, terminated, truncated, info = self.env.step((a, b))
        self.x = state_index(sc, info["state"])
        reached = bool(info["reached"]) and not info["crashed"]
        ep.rewards[-1] += q * (int(reached) - int(predicted == tables.goal_index))  # q where highway-env says
        predicted_crash = predicted in tables.crash_states or ep.crashed  # an obstacle, or a car (the game's step)
        ep.states[-1], ep.reached, ep.crashed = self.x, reached, bool(info["crashed"])
        self.mismatch.append(mismatch_causes(state_of(sc, predicted), info["state"], predicted_crash, ep.crashed))
        self.traffic = tuple(info["traffic"])
        if self.road is not None:
            self.key = self.road.observe(self.traffic)
        self.done = bool(terminated or truncated)
        self.seconds = time.perf_counter() - self.t0
        return self.x

    def close(self) -> None:
        self.seconds = time.perf_counter() - self.t0
        self.env.close()
