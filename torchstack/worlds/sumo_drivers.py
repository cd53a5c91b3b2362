"""SUMO's own drivers as torchstack driver types (SPEC 21, issue 44 item 4): her answers as SUMO's models decide.

Optional, as :mod:`torchstack.worlds.sumo` (it drives SUMO through it). At each state x = [p, y, v] of a road (its
obstacles, no other car) SUMO's own driver of her car (:class:`~torchstack.worlds.sumo.SumoWorld`'s autopilot:
``sumo.own_model`` car-following, LC2013 lane changing, ``sumo.own_speed_factor``, no imperfection) drives one game
step from x. Where it is then is her wish (:func:`sumo_wish`): the lane y* (SUMO's lane index, as the abstraction
reads it) and the speed s* in m/s. Her stage utility of the action pair (a, b), whose combination (SPEC 2) gives
her lane y' and speed index v' (:func:`~torchstack.game.swept.combined_targets`), is

    g(x, a, b) = -((v' cell_m - s*) / a_c)^2 - [y' != y*]        (a_c = 2.6 m/s^2, SUMO's default acceleration)

and ``-crash`` where the game's move ends in an obstacle (:func:`sumo_utility`). Her quantal response to the
assistant's announcement over it (SPEC 4) is the answer of a driver who wants what SUMO's driver would do: the
speed its car-following model would take and the lane its lane-change model would take.
``experiments/make_sumo_drivers.py`` writes five of them as ``configs/sumo_drivers.toml``.
"""
from __future__ import annotations

import dataclasses

import torch

from ..config import Config
from ..game.scenario import build_tables, state_of
from ..game.swept import wish_utility
from .sumo import EGO, SumoWorld

WISH_ACCEL = 2.6
"""m/s^2: the speed error that costs her 1 (SUMO's default acceleration of a car, ``accel``)."""


def sumo_wish(world: SumoWorld, start: int) -> tuple:
    """``(y*, s*)``: the lane and the speed (m/s) of SUMO's own driver of her car one game step after flat state
    ``start`` of ``world``'s road."""
    world.reset(start, autopilot=True)
    out = world.step(None, None)
    return state_of(world.tables.config, out.state)[1], world.places[EGO][2] * world.config.sumo.cell_m


def sumo_utility(config: Config, crash: float = 10.0) -> torch.Tensor:
    """``[S, mL, mF]`` float64: the stage utility of SUMO's own driver ``config.sumo`` (``own_model``,
    ``own_speed_factor``; its imperfection set to 0) on ``config``'s road without its traffic (module docstring),
    under the game's dynamics of ``config.scenario`` (its lane-change rule; the SUMO world's is ``swept_own``)."""
    sc = dataclasses.replace(config.scenario, traffic=())
    run = dataclasses.replace(config, scenario=sc, sumo=dataclasses.replace(config.sumo, own_sigma=0.0,
                                                                            lane_change=sc.lane_change))
    world = SumoWorld(run)

    def wish(s, p, y, v):  # the lane and speed SUMO's own driver takes in one step from x
        lane, speed = sumo_wish(world, s)
        return lambda y2, v2: -((v2 * config.sumo.cell_m - speed) / WISH_ACCEL) ** 2 - float(y2 != lane)
    try:
        g = wish_utility(build_tables(sc), wish, crash)
    finally:
        world.close()
    return g
