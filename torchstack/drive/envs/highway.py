"""The game in highway-env (SPEC 15, issue 27): a scenario as a highway-env road, and its abstraction.

Optional: ``pip install -e .[highway]`` (highway-env, pygame-ce); the core package does not import
this module. ``import torchstack.drive.envs.highway`` registers ``torchstack/Highway-v0``::

    env = gymnasium.make("torchstack/Highway-v0", config=config, start=(0, 0, 0), render_mode="rgb_array")
    env.reset(seed=0)
    env.step((leader_action, driver_action))   # both players' actions, combined as SPEC 2 says

The road (``[highway]``, :class:`~torchstack.config.HighwayConfig`): ``lanes`` straight lanes of
highway-env's 4 m, ``positions`` cells of ``cell_m`` metres, the scenario's obstacles as highway-env
``Obstacle`` objects at their cell centres, its traffic as highway-env vehicles at their cells and
speeds (v cells a step: v * cell_m m/s, constant; or, ``highway.traffic = "idm"``, highway-env's own
IDM/MOBIL cars), each goal cell as a ``Landmark``. Game lane y is
highway-env's lane ``lanes - 1 - y`` (highway-env numbers its lanes from the left, SPEC 1 from the right).

One env step is one policy step of one second, ``simulation_frequency`` simulation steps. Its action
is the pair (a, b) of the leader's and the driver's actions (:class:`CombinedAction`): as SPEC 2
combines them (dy and dv added; stop if either stops) into the ego's target lane and target speed
index, which its controllers track (:class:`GridVehicle`: highway-env's ``ControlledVehicle`` with
the speed time constant ``highway.tau_acc``). ``terminated`` when the ego crashes (highway-env's own
collision check) or its abstract state is the goal; ``truncated`` at the step limit; the reward is 0
(what a drive is worth is her utility on the abstraction, :mod:`torchstack.worlds.highway`).

The abstraction (:meth:`TorchstackHighwayEnv.abstract`): p = the cell of the ego's centre (clipped to
the road), y = its nearest lane, v = the nearest speed index of its speed along the road; every other car a traffic
entry
[p, y, v] from its cell and current speed (SPEC 14). The assistant plans on it at every step.
"""
from __future__ import annotations

import contextlib
import dataclasses
import os

import numpy as np
import torch
from gymnasium import spaces

try:
    from highway_env.envs.common.abstract import AbstractEnv
    from highway_env.envs.common.action import ActionType
    from highway_env.envs.common.observation import observation_factory
    from highway_env.road.lane import StraightLane
    from highway_env.road.road import Road, RoadNetwork
    from highway_env.vehicle.behavior import IDMVehicle
    from highway_env.vehicle.controller import ControlledVehicle
    from highway_env.vehicle.kinematics import Vehicle
    from highway_env.vehicle.objects import Landmark, Obstacle
except ImportError as e:  # the optional extra
    raise ImportError("the highway-env simulator is an optional extra: pip install -e '.[highway]' "
                      "(highway-env, pygame-ce)") from e

from ...config import ACTIONS, Config, ConfigError
from ...game.goal import goal_mask
from ...game.lanes import onto_lanes
from ...game.scenario import all_states, state_index
from ...game.swept import combined_targets
from . import HIGHWAY_ID  # noqa: F401  (the id it is registered under, by the package)

LANE_WIDTH = StraightLane.DEFAULT_WIDTH
class GridVehicle(ControlledVehicle):
    """The ego car: highway-env's ``ControlledVehicle`` (its lateral controller, its kinematics) whose speed
    controller tracks the game's cells: within a step the reference ``ref_x`` moves from the centre of its
    cell at the target speed, and the car's forward speed is pulled to it with time constant ``tau_acc``
    (highway-env's own speed controller, 0.6 s on the speed alone, lags a car that accelerates half a
    cell behind the game's p' = p + v' per speed index, and a lane change's diagonal loses ground)."""

    TAU_HEADING = 0.1  # [s] (highway-env's 0.2)
    TAU_LATERAL = 0.3  # [s] (highway-env's 0.6: a lane change then ends a step with the car 0.8 m off its lane)
    TAU_PURSUIT = 0.5 * TAU_HEADING
    KP_HEADING = 1 / TAU_HEADING
    KP_LATERAL = 1 / TAU_LATERAL

    def __init__(self, road, position, heading=0, speed=0, target_lane_index=None, target_speed=None, route=None,
                 tau_acc: float = 0.1, length: float = Vehicle.LENGTH):
        super().__init__(road, position, heading, speed, target_lane_index, target_speed, route)
        self.tau_acc = tau_acc
        resize_car(self, length)
        self.speed_index = 0
        self.ref_x = float(self.position[0])
        self.ref_speed = float(self.speed)

    @property
    def color(self):  # highway-env's renderer: green, red once crashed
        return (200, 0, 0) if self.crashed else (50, 200, 0)

    def speed_control(self, target_speed: float) -> float:
        forward = max(np.cos(self.heading), 0.5)
        want = (self.ref_speed + (self.ref_x - self.position[0]) / (3 * self.tau_acc)) / forward
        return (max(want, 0.0) - self.speed) / self.tau_acc

    def step(self, dt: float) -> None:
        super().step(dt)
        self.ref_x += self.ref_speed * dt


def grid_lane(lane) -> int | None:
    """highway-env's lane number n of ``lane`` where it is a game lane: a straight lane along the road at y = 4 n
    (highway-env's lane spacing); None for any other (a curved ramp, a ramp off the lane spacing)."""
    if not isinstance(lane, StraightLane) or abs(lane.start[1] - lane.end[1]) > 1e-6 or lane.end[0] <= lane.start[0]:
        return None
    n = lane.start[1] / LANE_WIDTH
    return int(round(n)) if abs(n - round(n)) < 1e-6 else None


def resize_car(obj, length: float) -> None:
    """A highway-env car or object ``length`` metres long (its collision box follows)."""
    obj.LENGTH = length
    obj.diagonal = float(np.sqrt(length ** 2 + obj.WIDTH ** 2))


class CombinedAction(ActionType):
    """Both players' actions ``(a, b)`` (``MultiDiscrete([6, 6])``), combined as SPEC 2 into the ego's
    target lane and speed (:func:`~torchstack.game.swept.combined_targets`), from its abstract lane and speed index."""

    def space(self) -> spaces.Space:
        return spaces.MultiDiscrete([len(ACTIONS), len(ACTIONS)])

    @property
    def vehicle_class(self):
        return GridVehicle

    def act(self, action) -> None:
        env, ego = self.env, self.controlled_vehicle
        a, b = (int(v) for v in np.asarray(action).reshape(2))
        sc = env.scenario
        y = env.game_lane(ego.target_lane_index[2])
        y2, v2 = combined_targets(sc, y, ego.speed_index, a, b)
        p = env.abstract()[0][0]
        _, y2 = onto_lanes(sc, *(torch.tensor(c) for c in (p, y, p + v2, y2)))  # a lane not there: toward hers
        ego.target_lane_index = env.lane_of(ego, int(y2))
        ego.speed_index = v2
        ego.target_speed = ego.ref_speed = v2 * env.cell_m
        ego.ref_x = (p + 0.5) * env.cell_m  # from the centre of the cell it is in


class TorchstackHighwayEnv(AbstractEnv):
    """A torchstack scenario as a highway-env road (module docstring). ``config``: a
    :class:`~torchstack.config.Config` (or a ScenarioConfig, a config file path, None); ``start``: the
    ego's [p, y, v]; ``max_steps``: default the config's step limit."""

    task: str | None = None
    """The highway-env task whose road and cars this env drives (:mod:`~torchstack.drive.envs.highway_tasks`);
    None: the road the scenario makes."""

    def __init__(self, config=None, start=(0, 0, 0), max_steps: int | None = None, render_mode: str | None = None,
                 idm_ego: bool = False):
        from .responses import as_config
        self.idm_ego = idm_ego
        """The ego is highway-env's own IDM/MOBIL car (desired speed the top one) and takes no actions
        (``step(None)``): the baseline a highway-env user would compare with."""
        self.ts_config: Config = as_config(config)
        self.scenario = self.ts_config.scenario
        if self.scenario.lane_extents and self.task is None:
            raise ConfigError("lane_extents: --sim highway builds every lane over the whole road (lanes over a stretch "
                              "are the grid's for now)")
        self._goal = goal_mask(self.scenario, all_states(self.scenario)).tolist()
        hw = self.ts_config.highway
        self.cell_m = float(hw.cell_m)
        self.start = tuple(int(v) for v in start)
        state_index(self.scenario, self.start)  # on the road, or a one-line error
        self.max_steps = self.ts_config.step_limit if max_steps is None else int(max_steps)
        # the view follows the ego: twice the road's length and width, so that all of it is in view; on a task's long
        # road the 300 m around her car (4 pixels a metre), a third of them behind her
        length = self.scenario.positions * self.cell_m
        scaling = 4.0 if self.task is not None else 1200 / (2 * length + 20)
        super().__init__(config={
            "simulation_frequency": hw.simulation_frequency, "policy_frequency": 1,
            "screen_width": 1200,
            "screen_height": int(2 * 4.0 * (self.scenario.lanes + (self.task is not None)) * scaling) + 40,
            "scaling": scaling, "centering_position": [0.33 if self.task is not None else 0.5, 0.5],
            "observation": {"type": "Kinematics", "vehicles_count": 1 + max(len(self.scenario.traffic), hw.idm_count),
                            "absolute": True, "normalize": False},
        }, render_mode=render_mode)

    # lane numbering: game lane y (0 on the right) <-> highway-env lane index (0 on the left)
    def highway_lane(self, y: int) -> int:
        return self.scenario.lanes - 1 - int(y)

    def game_lane(self, lane: int) -> int:
        return self.scenario.lanes - 1 - int(lane)

    def lane_of(self, vehicle, y: int) -> tuple:
        """highway-env's index of game lane ``y`` for ``vehicle``: on the road it drives on where that road has the
        lane, else on the next straight road that has it (a lane that begins ahead: an exit lane); on the
        scenario's road, one road with every lane."""
        lane = self.highway_lane(y)
        net = self.road.network
        _from, _to, _ = vehicle.lane_index
        roads = [(_from, _to)] + [(_to, nxt) for nxt in net.graph.get(_to, {})
                                  if isinstance(net.graph[_to][nxt][0], StraightLane)]
        for a, b in roads:
            if lane < len(net.graph[a][b]):
                return a, b, lane
        return vehicle.target_lane_index

    def lane_at(self, p: int, y: int) -> tuple | None:
        """highway-env's index of the straight lane that is game lane ``y`` at cell ``p``'s centre, None where there is
        none (a lane over a stretch, outside it)."""
        lane, x = self.highway_lane(y), (p + 0.5) * self.cell_m
        for a, tos in self.road.network.graph.items():
            for b, lanes in tos.items():
                if lane < len(lanes) and grid_lane(lanes[lane]) == lane \
                        and lanes[lane].start[0] <= x < lanes[lane].end[0]:
                    return a, b, lane
        return None

    def cell_centre(self, p: int, y: int) -> np.ndarray:
        return np.array([(p + 0.5) * self.cell_m, self.highway_lane(y) * LANE_WIDTH], dtype=np.float64)

    def define_spaces(self) -> None:
        self.observation_type = observation_factory(self, self.config["observation"])
        self.action_type = CombinedAction(self)
        self.observation_space = self.observation_type.space()
        self.action_space = self.action_type.space()

    def _reset(self) -> None:
        sc, hw = self.scenario, self.ts_config.highway
        net = RoadNetwork.straight_road_network(sc.lanes, length=(sc.positions + 20) * self.cell_m,
                                                speed_limit=sc.velocities * self.cell_m)
        self.road = Road(network=net, np_random=self.np_random, record_history=False)
        for p, y in sc.obstacles:
            block = Obstacle(self.road, self.cell_centre(p, y))
            block.color = (40, 40, 40)
            self.road.objects.append(block)
        for gp, gy in sc.goal_cells():
            goal = Landmark(self.road, self.cell_centre(gp, gy))
            resize_car(goal, self.cell_m)
            self.road.objects.append(goal)
        self.place_ego(self.start, ("0", "1", self.highway_lane(self.start[1])))
        p, y = self.start[:2]
        if hw.traffic == "idm":  # highway-env's own cars, placed as it places them
            blocked = {tuple(o) for o in sc.obstacles} | set(sc.goal_cells()) | {(p, y)}
            for _ in range(hw.idm_count):
                car = IDMVehicle.create_random(self.road, spacing=1 / hw.idm_density)
                car.randomize_behavior()
                resize_car(car, hw.vehicle_length)
                q, yj, _ = self._cell(car)
                if 0 <= q < sc.positions and (q, yj) not in blocked:
                    self.road.vehicles.append(car)
            return
        for q, yj, vj in sc.traffic:
            car = Vehicle(self.road, self.cell_centre(q, yj), speed=vj * self.cell_m)
            resize_car(car, hw.vehicle_length)
            self.road.vehicles.append(car)

    def place_ego(self, state: tuple, lane_index: tuple) -> None:
        """Her car at the centre of cell [p, y] of ``state`` [p, y, v] on highway-env's lane ``lane_index``, at
        speed v: the game's :class:`GridVehicle`, or highway-env's IDM car (``idm_ego``, its desired speed the
        top one); the controlled vehicle."""
        hw, sc = self.ts_config.highway, self.scenario
        p, y, v = state
        lane = self.road.network.get_lane(lane_index)
        position = lane.position(lane.local_coordinates(np.array([(p + 0.5) * self.cell_m, 0.0]))[0], 0.0)
        if self.idm_ego:
            ego = IDMVehicle(self.road, position, speed=v * self.cell_m, target_lane_index=lane_index,
                             target_speed=(sc.velocities - 1) * self.cell_m)
            resize_car(ego, hw.vehicle_length)
        else:
            ego = GridVehicle(self.road, position, speed=v * self.cell_m, target_lane_index=lane_index,
                              target_speed=v * self.cell_m, tau_acc=hw.tau_acc, length=hw.vehicle_length)
            ego.speed_index = v
        self.controlled_vehicles = [ego]
        self.road.vehicles.append(ego)

    def abstract(self) -> tuple:
        """``(state [p, y, v], traffic ((p, y, v), ...))``: the game state of the ego and every other car
        still on the road (module docstring)."""
        sc = self.scenario
        ego = self.vehicle
        return self._cell(ego), tuple(c for c in (self._cell(o) for o in self.road.vehicles if o is not ego)
                                      if 0 <= c[0] < sc.positions)

    def _cell(self, vehicle) -> tuple:
        sc = self.scenario
        p = int(np.floor(vehicle.position[0] / self.cell_m))
        lane = int(np.clip(np.rint(vehicle.position[1] / LANE_WIDTH), 0, sc.lanes - 1))
        forward = vehicle.speed * np.cos(vehicle.heading)  # along the road
        v = int(np.clip(np.rint(forward / self.cell_m), 0, sc.velocities - 1))
        return (min(max(p, 0), sc.positions - 1) if vehicle is self.vehicle else p), self.game_lane(lane), v

    def at_goal(self) -> bool:
        """The abstract state is in the goal (the IDM ego, which never stops: its cell is a goal cell)."""
        state = self.abstract()[0]
        if self.idm_ego:
            return tuple(state[:2]) in set(self.scenario.goal_cells())
        return self._goal[state_index(self.scenario, state)]

    def _reward(self, action) -> float:
        return 0.0

    def _is_terminated(self) -> bool:
        return bool(self.vehicle.crashed) or self.at_goal()

    def _is_truncated(self) -> bool:
        return self.time >= self.max_steps

    def crash(self):
        """Where the ego crashed and into what, ``((p, y), "an obstacle" | "a vehicle")`` (the cell of what it hit:
        highway-env marks both parties of a collision crashed), None where it did not."""
        ego = self.vehicle
        if not ego.crashed:
            return None
        solid = [o for o in (*self.road.objects, *self.road.vehicles) if o is not ego and getattr(o, "solid", True)]
        hit = [o for o in solid if getattr(o, "crashed", False)]
        if not hit and solid:  # highway-env crashes a car on a predicted overlap too, marking only the car: the nearest
            hit = [min(solid, key=lambda o: float(np.linalg.norm(o.position - ego.position)))]
        if hit:
            p, y, _ = self._cell(hit[0])
            return (p, y), "an obstacle" if isinstance(hit[0], Obstacle) else "a vehicle"
        return self._cell(ego)[:2], "the road's edge"

    def _info(self, obs, action=None) -> dict:
        state, traffic = self.abstract()
        return {"crashed": bool(self.vehicle.crashed), "reached": self.at_goal(), "state": state, "traffic": traffic,
                "speed": float(self.vehicle.speed), "crash": self.crash()}

    def render(self):
        """highway-env's frame. Its first offscreen frame starts SDL's video; without a display SDL tries Wayland
        first, prints "error: XDG_RUNTIME_DIR is invalid or not set in the environment." (on a run that succeeds)
        and ends on its offscreen driver: that driver is named for that start (not ``dummy``, with which
        highway-env draws black frames), and only where no display and no driver are set."""
        if self.viewer is not None or self.render_mode == "human":
            return super().render()
        with _offscreen_video():
            return super().render()


@contextlib.contextmanager
def _offscreen_video():
    """``SDL_VIDEODRIVER=offscreen`` while SDL's video starts, where no display (X11 or Wayland) and no driver is
    set; the environment as it was afterwards (SDL reads the variable only when its video starts)."""
    here = not any(os.environ.get(k) for k in ("SDL_VIDEODRIVER", "DISPLAY", "WAYLAND_DISPLAY"))
    if here:
        os.environ["SDL_VIDEODRIVER"] = "offscreen"
    try:
        yield
    finally:
        if here:
            os.environ.pop("SDL_VIDEODRIVER", None)


def highway_config(config: Config) -> Config:
    """The config the assistant plans with in the simulator: the scenario under ``highway.lane_change``."""
    return dataclasses.replace(config, scenario=dataclasses.replace(config.scenario,
                                                                    lane_change=config.highway.lane_change))
