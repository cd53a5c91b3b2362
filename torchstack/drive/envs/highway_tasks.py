"""highway-env's own tasks on its own roads (SPEC 20, issue 43): ``exit-v0`` and ``merge-v0`` as the game's road.

``highway.task = "exit"`` (``--task exit``) or ``"merge"`` on ``--sim highway`` drives highway-env's road, cars and
resets of that environment instead of the road a scenario makes; the game the assistant plans on is read from the
same road's lane graph (:func:`task_road`), so a config for a task is that road (``configs/exit.toml``,
``configs/merge.toml``) and any other is refused in one line (:func:`check_task_road`).

**The lane graph as cells** (:func:`read_road`): every straight lane along the road at highway-env's lane spacing
(4 m) is a game lane (highway-env's lane index n at y = 4 n is game lane ``lanes - 1 - n``, SPEC 1 numbers from the
right); a cell of ``highway.cell_m`` metres is on a lane where its centre lies on one of that lane's pieces (an exit
lane that exists from 400 m to 500 m is a lane over a stretch, SPEC 20); ``positions`` are the cells whose centre is
on the road; an ``Obstacle`` is an obstacle cell. Lanes elsewhere (exit-v0's curved exit ramp, merge-v0's access
ramp before it runs beside the road) are not cells.

* ``exit``: exit-v0 (six lanes of 1 km at 26 - 3.4 n m/s, an exit lane beside them from 400 m to 500 m, then a curved
  ramp; 20 of its IDM cars, which keep their lanes; its ego at 25 m/s in the leftmost lane, where highway-env puts
  it). The goal is the exit lane's cells, and reached is highway-env's own success test (``ExitEnv._is_success``: her
  target lane is the exit lane or the ramp).
* ``merge``: merge-v0 (two lanes, an access ramp that runs beside them from 230 m to 310 m and ends at an obstacle).
  Her car is merge-v0's car on the ramp (110 m, 20 m/s, IDM toward 30 m/s): highway-env drives it along the ramp,
  where there is nothing to decide (one lane, a barrier beside it), until it is beside the road; there she takes
  over at its cell and speed, with merge-v0's cars where the ramp car's timing puts them (its own ego becomes one
  of its IDM cars). The goal is either main lane past the ramp's end.

In both, her car starts at the centre of its cell (at most half a cell from where highway-env put it) and at the
game speed nearest highway-env's.
"""
from __future__ import annotations

import math

import numpy as np

try:
    from highway_env.envs.exit_env import ExitEnv
    from highway_env.envs.merge_env import MergeEnv
    from highway_env.vehicle.behavior import IDMVehicle
    from highway_env.vehicle.objects import Obstacle
except ImportError as e:  # the optional extra
    raise ImportError("the highway-env simulator is an optional extra: pip install -e '.[highway]' "
                      "(highway-env, pygame-ce)") from e

from ...config import ConfigError
from ...config.goal import GoalRanges
from .highway import LANE_WIDTH, TorchstackHighwayEnv, grid_lane, resize_car

SOURCES = {"exit": "exit-v0", "merge": "merge-v0"}
"""Each task's highway-env environment."""

MERGE_TAKEOVER_M = 230.0
"""merge-v0's ramp runs beside the road from here (the start of its road ``b`` -> ``c``)."""


def read_road(road, cell_m: float) -> dict:
    """The scenario keys ``positions``, ``lanes``, ``lane_extents`` (``[]`` where every lane is the whole road) and
    ``obstacles`` of highway-env's ``road`` (its lane graph and objects) in cells of ``cell_m`` metres (module
    docstring)."""
    pieces = {}  # highway-env lane number -> [(x0, x1), ...]
    for _from, tos in road.network.graph.items():
        for _to, lanes in tos.items():
            for lane in lanes:
                n = grid_lane(lane)  # merge-v0's ramp is off the lane spacing, exit-v0's curved
                if n is not None:
                    pieces.setdefault(n, []).append((float(lane.start[0]), float(lane.end[0])))
    lanes = max(pieces) + 1
    positions = int(math.floor(max(x1 for p in pieces.values() for _, x1 in p) / cell_m - 0.5)) + 1

    def cells(n):  # the cells whose centre lies on one of lane n's pieces
        return [c for c in range(positions) if any(x0 <= (c + 0.5) * cell_m < x1 for x0, x1 in pieces.get(n, ()))]

    extents = []
    for y in range(lanes):
        on = cells(lanes - 1 - y)
        if not on or on != list(range(on[0], on[-1] + 1)):
            raise ConfigError(f"highway-env's lane {lanes - 1 - y} is not one stretch of cells at {cell_m:g} m")
        extents.append([on[0], on[-1]])
    whole = all(e == [0, positions - 1] for e in extents)
    obstacles = sorted({(int(o.position[0] // cell_m), lanes - 1 - int(round(o.position[1] / LANE_WIDTH)))
                        for o in road.objects if isinstance(o, Obstacle)})
    return {"positions": positions, "lanes": lanes, "lane_extents": [] if whole else extents,
            "obstacles": [list(o) for o in obstacles]}


def task_road(task: str, cell_m: float) -> dict:
    """The road keys of ``task`` (:func:`read_road` of its highway-env environment at ``cell_m``) and its
    ``goal`` (a :class:`~torchstack.config.goal.GoalRanges`): exit-v0's exit lane, or merge-v0's main lanes past the
    ramp's end."""
    env = {"exit": ExitEnv, "merge": MergeEnv}[task]()  # made and reset, its road drawn as it always is
    keys = read_road(env.road, cell_m)
    extents = keys["lane_extents"]
    if task == "exit":  # the lane of highway-env's success test, ("1", "2", lanes_count): game lane 0
        first, last = extents[0]
        keys["goal"] = GoalRanges((0, 0), (first, last))
    else:  # the main lanes (game lanes 1..) past the last cell of the ramp's lane (game lane 0)
        keys["goal"] = GoalRanges((1, keys["lanes"] - 1), (extents[0][1] + 1, keys["positions"] - 1))
    env.close()
    return keys


def check_task_road(task: str, scenario, cell_m: float) -> None:
    """ConfigError in one line where ``scenario``'s road is not ``task``'s read at ``cell_m`` (the config file to
    use is named)."""
    want = task_road(task, cell_m)
    have = {"positions": scenario.positions, "lanes": scenario.lanes,
            "lane_extents": [list(e) for e in scenario.lane_extents],
            "obstacles": [list(o) for o in scenario.obstacles], "goal": scenario.goal}
    for key, value in want.items():
        if have[key] != value:
            raise ConfigError(f"--task {task}: the config's {key} {have[key]!r} is not {SOURCES[task]}'s road at "
                              f"highway.cell_m = {cell_m:g} m ({value!r}); use configs/{task}.toml")


class _TaskEnv(TorchstackHighwayEnv):
    """What both tasks share: her car taken over at highway-env's spot, every car the game's length."""

    def _take_over(self, car) -> None:
        """Her car instead of highway-env's ``car``: at the centre of its cell, at the nearest game speed, on its lane
        (the controlled vehicle); every other car :attr:`vehicle_length` long."""
        sc, length = self.scenario, self.ts_config.highway.vehicle_length
        p, y, _ = self._cell(car)
        v = int(np.clip(np.rint(car.speed / self.cell_m), 0, sc.velocities - 1))
        self.road.vehicles.remove(car)
        for other in self.road.vehicles:
            resize_car(other, length)
        self.place_ego((p, y, v), car.lane_index)

    def _reset(self) -> None:
        raise NotImplementedError


class ExitTaskEnv(_TaskEnv, ExitEnv):
    """exit-v0's road, cars and reset with her car as the ego (module docstring)."""

    task = "exit"

    def _reset(self) -> None:
        self._create_road()
        self._create_vehicles()  # exit-v0's: its ego (here a GridVehicle, this env's action type's) and 20 IDM cars
        self._take_over(self.controlled_vehicles[0])

    def at_goal(self) -> bool:
        """highway-env's own success test (her target lane is the exit lane or its ramp)."""
        return bool(self._is_success())


class MergeTaskEnv(_TaskEnv, MergeEnv):
    """merge-v0's road and cars, her car merge-v0's ramp car from where the ramp runs beside the road (module
    docstring)."""

    task = "merge"

    def _reset(self) -> None:
        self._make_road()
        self._make_vehicles()  # merge-v0's: its ego on the main road, three IDM cars and the ramp car (the last)
        own = self.controlled_vehicles[0] if self.controlled_vehicles else self.vehicle
        self.road.vehicles[self.road.vehicles.index(own)] = car = IDMVehicle.create_from(own)
        car.target_speed = own.speed
        ramp = self.road.vehicles[-1]
        dt = 1 / self.config["simulation_frequency"]
        for _ in range(int(60 / dt)):  # highway-env drives the ramp car until the ramp runs beside the road
            if ramp.position[0] >= MERGE_TAKEOVER_M + 0.5 * self.cell_m:
                break
            self.road.act()
            self.road.step(dt)
        self._take_over(ramp)


TASK_ENVS = {"exit": ExitTaskEnv, "merge": MergeTaskEnv}
