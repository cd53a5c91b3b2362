"""highway-env's drivers as the human (SPEC 15 (b), issue 27): a utility nobody here wrote.

Her utility of (x, a, b) comes from highway-env's own behaviour models, evaluated on a highway-env
scene of the game state x (her car at its cell, lane and speed on the scenario's road, its obstacles):

* **speed**: IDM's acceleration a(y) in her lane (highway-env's ``IDMVehicle.acceleration``, or a
  ``LinearVehicle``'s for the aggressive and defensive presets), clipped to her model's ``ACC_MAX`` as
  highway-env clips its command, is what she wants; the step (a, b) commands (v' - v) cell_m m/s in one
  second, and she pays -((v' - v) cell_m - a(y))^2 / a_c^2 for the difference;
* **lane**: a lane change to y' is worth MOBIL's incentive, (a(y') - a(y) - gain_threshold) / a_c (the
  ``LANE_CHANGE_MIN_ACC_GAIN`` of her model; on a road without other cars the politeness terms are 0
  and every change is safe for the others), bounded by ``ACC_MAX`` / a_c; keeping her lane is worth 0;
* a move the game sends into an obstacle cell, and every step in one, costs ``crash`` (10, the scenario's c3).

(y', v') are SPEC 2's combined targets (:func:`~torchstack.game.swept.combined_targets`), a_c is
IDM's comfortable acceleration (3 m/s^2). So at the leader's keep, among keep, left and right her best
answer is MOBIL's own decision, and among keep, accelerate and decelerate the speed nearest IDM's
(``tests/drive/test_highway.py``). Her type is the model's parameters: :data:`HIGHWAY_DRIVERS`.
``experiments/make_highway_drivers.py`` writes such drivers as utility tables (``configs/highway_drivers.toml``),
so that every command takes them as drivers given by their own utility (SPEC 11).
"""
from __future__ import annotations

import dataclasses

import torch
from highway_env.vehicle.behavior import AggressiveVehicle, DefensiveVehicle, IDMVehicle

from ...config import Config
from ...game.scenario import build_tables
from ...game.swept import wish_utility
from .highway import TorchstackHighwayEnv

HIGHWAY_DRIVERS = {
    "idm": (IDMVehicle, {}),
    "idm-fast": (IDMVehicle, {"desired_speed": 15.0}),
    "idm-slow": (IDMVehicle, {"desired_speed": 5.0}),
    "idm-eager": (IDMVehicle, {"LANE_CHANGE_MIN_ACC_GAIN": 0.05}),
    "aggressive": (AggressiveVehicle, {}),
    "defensive": (DefensiveVehicle, {}),
}
"""Her model and its parameters by name: highway-env's IDM/MOBIL defaults (desired speed 10 m/s, the
game's middle speed), faster and slower desired speeds, a lane-change threshold of 0.05 m/s^2 (she changes for almost
any
gain), and highway-env's aggressive and defensive presets (linear acceleration models with MOBIL)."""


def _her_car(env, kind: str, p: int, y: int, v: int):
    """Her car of model ``kind`` at cell [p, y] at speed v; its desired speed scaled by the road's top speed over
    the paper road's 10 m/s (so on the paper's road as :data:`HIGHWAY_DRIVERS` says; on a task's road at 0-30 m/s
    three times it)."""
    cls, params = HIGHWAY_DRIVERS[kind]
    params = dict(params)
    top = (env.scenario.velocities - 1) * env.cell_m
    desired = params.pop("desired_speed", 10.0) * top / 10.0
    car = cls(env.road, env.cell_centre(p, y), speed=v * env.cell_m, target_lane_index=env.lane_at(p, y),
              target_speed=desired)
    for name, value in params.items():
        setattr(car, name, value)
    return car


def lane_accelerations(env, car) -> dict:
    """``{y': a}``: her model's acceleration (m/s^2) with her in lane y' at her position, for every lane there at
    her cell (a lane over a stretch outside it has none)."""
    out = {}
    p = int(car.position[0] // env.cell_m)
    for y2 in range(env.scenario.lanes):
        lane = env.lane_at(p, y2)
        if lane is None:
            continue
        front, rear = env.road.neighbour_vehicles(car, lane)
        out[y2] = float(car.acceleration(ego_vehicle=car, front_vehicle=front, rear_vehicle=rear))
    return out


def highway_utility(config: Config, kind: str, crash: float = 10.0) -> torch.Tensor:
    """``[S, mL, mF]`` float64: the stage utility of highway-env driver ``kind`` (:data:`HIGHWAY_DRIVERS`)
    on ``config``'s road (module docstring), under the game's dynamics of ``config.scenario``."""
    sc = dataclasses.replace(config.scenario, traffic=())
    tables = build_tables(sc)
    env = _scene(dataclasses.replace(config, scenario=sc))  # her car alone, with the obstacles
    a_c = IDMVehicle.COMFORT_ACC_MAX

    def wish(s, p, y, v):  # IDM's acceleration in each lane of her car at x, MOBIL's incentive for a change
        car = _her_car(env, kind, p, y, v)
        acc = lane_accelerations(env, car)
        gain, a_max = float(car.LANE_CHANGE_MIN_ACC_GAIN), float(car.ACC_MAX)
        if y not in acc:  # her cell is off the road (a lane over a stretch, outside it): no state she reaches
            acc = {y: 0.0}
        want = min(max(acc[y], -a_max), a_max)  # what her car would do (highway-env clips IDM's command)

        def u(y2, v2):
            speed = -(((v2 - v) * env.cell_m - want) / a_c) ** 2
            if y2 == y or y2 not in acc:  # no lane there: the game's move keeps hers (onto_lanes)
                return speed
            return speed + min(max(acc[y2] - acc[y] - gain, -a_max), a_max) / a_c  # MOBIL's incentive, bounded
        return u
    g = wish_utility(tables, wish, crash)
    env.close()
    return g


def _scene(config: Config, start=(0, 0, 0)):
    """The road of ``config`` in highway-env (a task's road where ``highway.task`` names one), reset, with no car."""
    if config.highway.task == "scenario":
        env = TorchstackHighwayEnv(config, start=start)
    else:
        from .highway_tasks import TASK_ENVS
        env = TASK_ENVS[config.highway.task](config)
    env.reset(seed=0)
    env.road.vehicles = []
    return env


def mobil_decision(config: Config, kind: str, state: tuple):
    """highway-env's own decision for her at ``state`` [p, y, v] on the road alone: ``(lanes MOBIL would
    change to, her IDM acceleration in her lane)`` (``IDMVehicle.mobil``, ``acceleration``)."""
    sc = dataclasses.replace(config.scenario, traffic=())
    env = _scene(dataclasses.replace(config, scenario=sc), start=state)
    p, y, v = state
    car = _her_car(env, kind, p, y, v)
    env.road.vehicles.append(car)
    lanes = [y2 for y2 in (y - 1, y + 1) if 0 <= y2 < sc.lanes and env.lane_at(p, y2) is not None
             and car.mobil(env.lane_at(p, y2))]
    acc = float(car.acceleration(ego_vehicle=car, front_vehicle=env.road.neighbour_vehicles(car)[0]))
    env.close()
    return lanes, acc

