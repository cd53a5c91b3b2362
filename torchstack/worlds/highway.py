"""highway-env as the world (SPEC 15): the assistant plans on the abstraction of each simulator state.

Its game is the scenario under ``highway.lane_change`` (:func:`~torchstack.drive.envs.highway.highway_config`:
the swept rule measured there) without the scenario's traffic; the cars are highway-env's
(:class:`~torchstack.drive.envs.highway.TorchstackHighwayEnv`: the scenario's traffic at constant speed, or its
own IDM/MOBIL cars), and what a plan made now sees is their abstraction at this step
(:class:`~torchstack.game.layouts.ObservedRoad`: each car a traffic entry [p, y, v] with its current speed,
predicted from here, SPEC 14). A step plays both actions there; highway-env moves every car and checks
collisions, and the next state is the abstraction of the ego it returns. Per step the outcome keeps the
abstraction's **mismatch** with the game's prediction, by cause (``position``, ``lane``, ``speed`` of the next
state, ``crash``: highway-env says crashed and the game did not predict it, ``no crash``: the reverse).

Its own driver (``autopilot``, the scheme ``idm``): highway-env's IDM/MOBIL ego, no assistant; each of its
steps stands for the action pair that SPEC 2 maps to its change of lane and speed (the leader's keep where
one does; ``unmatched`` where none does).
"""
from __future__ import annotations

import dataclasses

import gymnasium

from ..config import Config
from ..drive.envs import HIGHWAY_ID, TASK_IDS
from ..drive.envs.highway import highway_config
from ..drive.planning.starts import SCHEMES
from ..game.layouts import ObservedRoad, Road
from ..game.scenario import build_tables, state_index, state_of
from .base import Outcome, World, mismatch_causes, pair_of


class HighwayWorld(World):
    """highway-env for one run's ``config`` (module docstring); ``device``: where its tables are."""

    name = "highway"
    schemes = tuple(s for s in SCHEMES if s != "identifiable")
    own_schemes = ("idm",)

    def __init__(self, config: Config, device="cpu"):
        super().__init__()
        self.config = highway_config(config)
        hw = self.config.highway
        self.task = None if hw.task == "scenario" else hw.task
        if self.task is not None:  # highway-env's own road, cars and resets: the config must be that road
            from ..drive.envs.highway_tasks import check_task_road
            check_task_road(self.task, self.config.scenario, hw.cell_m)
        self.tables = build_tables(dataclasses.replace(self.config.scenario, traffic=())).to(device)
        static = Road(self.tables)
        cars = bool(self.config.scenario.traffic) or hw.traffic == "idm" or self.task is not None
        self.road = ObservedRoad(self.tables, terms=static.terms) if cars else static
        self.env, self.observed, self.autopilot = None, (), False
        self._key = 0

    @property
    def key(self) -> int:
        return self._key if isinstance(self.road, ObservedRoad) else self.step_index

    @property
    def own_starts(self) -> bool:
        return self.task is not None

    def vehicles(self) -> tuple:
        return self.observed

    def reset(self, start: int, seed: int = 0, autopilot: bool = False, frames: bool = False,
              limit: int | None = None) -> int:
        self.close()
        self.autopilot = autopilot
        self.env = gymnasium.make(TASK_IDS.get(self.task, HIGHWAY_ID), config=self.config,
                                  start=state_of(self.tables.config, start), max_steps=limit or self.config.step_limit,
                                  idm_ego=autopilot, render_mode="rgb_array" if frames else None)
        _, info = self.env.reset(seed=seed)
        self._begin(state_index(self.tables.config, info["state"]))  # a task's start is highway-env's
        self._reached = bool(info["reached"])
        self._observe(info)
        return self.x

    @property
    def reached(self) -> bool:
        return self._reached

    def _observe(self, info: dict) -> None:
        self.observed = tuple(info["traffic"])
        if isinstance(self.road, ObservedRoad):
            self._key = self.road.observe(self.observed)

    def step(self, a: int | None, b: int | None) -> Outcome:
        sc, tables, x = self.tables.config, self.tables, self.x
        actions = None
        if self.autopilot:  # its own car moves; the pair that stands for its change of lane and speed
            _, _, terminated, truncated, info = self.env.step(None)
            (_, y, v), (_, y2, v2) = state_of(sc, x), info["state"]
            a, b, _ = actions = pair_of(sc, y, v, y2, v2)
        predicted = int(tables.next_state[x, a, b])
        st = self.road.stages(self.key)
        predicted_crash = predicted in tables.crash_states or (st is not None and bool(st.collide[0, x, a, b]))
        if not self.autopilot:
            _, _, terminated, truncated, info = self.env.step((a, b))
        crashed = bool(info["crashed"])
        reached = bool(info["reached"]) and not crashed
        x2 = state_index(sc, info["state"])
        mismatch = (() if actions[2] else ("unmatched",)) if self.autopilot else \
            mismatch_causes(sc, predicted, info["state"], predicted_crash, crashed)
        crash = info["crash"] if crashed else None
        self._reached = reached
        self._observe(info)
        return self._moved(Outcome(x2, predicted, reached, crashed, bool(terminated or truncated), mismatch=mismatch,
                                   crash=crash, actions=None if actions is None else actions[:2]))

    def frame(self):
        return self.env.render()

    def close(self) -> None:
        if self.env is not None:
            self.env.close()
            self.env = None
