"""Where she drives: one interface (:class:`World`), one module a world, one registry line a world.

* ``grid`` (:class:`GridWorld`): the game's own road, still or among the scenario's traffic (SPEC 2, 14).
* ``highway`` (:class:`~torchstack.worlds.highway.HighwayWorld`): highway-env (SPEC 15; the optional extra
  ``.[highway]``, imported only when the world is made).
* ``sumo`` (:class:`~torchstack.worlds.sumo.SumoWorld`): Eclipse SUMO through libsumo (SPEC 21; the optional extra
  ``.[sumo]``, imported only when the world is made).

:func:`make_world` makes one by its name (``--sim``); planning (:mod:`torchstack.drive.planning`), online
learning, the window and evaluation take a world and never ask which one it is.
"""
from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from .base import World

WORLDS = {
    "grid": ("torchstack.worlds.grid:GridWorld", "the grid", None),
    "highway": ("torchstack.worlds.highway:HighwayWorld", "highway-env", "highway"),
    "sumo": ("torchstack.worlds.sumo:SumoWorld", "SUMO", "sumo"),
}
"""name -> (``module:class``, what reports call it, the optional extra it needs or None)."""

TASKS = {"highway": ("exit", "merge")}
"""name -> the simulator's own tasks it drives (``--task``, its config table's ``task`` key: highway-env's exit-v0
and merge-v0, :mod:`torchstack.drive.envs.highway_tasks`)."""


def world_tasks(name: str) -> tuple:
    """The tasks of the world ``name``'s own (``--task``); none for most."""
    return TASKS.get(name, ())


def world_names() -> tuple:
    return tuple(WORLDS)


def world_title(name: str) -> str:
    """What reports call the world ``name`` (``highway-env``)."""
    return WORLDS[name][1]


def world_class(name: str):
    """The class of the world ``name``; ValueError for an unknown name, ImportError (with the install line) where
    its optional extra is missing."""
    if name not in WORLDS:
        raise ValueError(f"unknown world {name!r} (choose from {', '.join(WORLDS)})")
    path, _, extra = WORLDS[name]
    module, cls = path.split(":")
    try:
        return getattr(importlib.import_module(module), cls)
    except ImportError as e:
        if extra is None:
            raise
        raise ImportError(f"the {name} world needs the optional extra: pip install -e '.[{extra}]' ({e})") from None


def make_world(name: str, config, device="cpu") -> World:
    """The world ``name`` (``grid``, ``highway``, ``sumo``) for a run's ``config`` (its tables on ``device``)."""
    return world_class(name)(config, device)


_LAZY = {"Outcome": "base", "World": "base", "mismatch_causes": "base", "GridWorld": "grid"}


def __getattr__(name: str):
    """The interface and the grid, imported when first asked for (``--sim``'s choices need only the registry)."""
    if name in _LAZY:
        return getattr(importlib.import_module(f"{__name__}.{_LAZY[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = ["Outcome", "World", "mismatch_causes", "GridWorld", "WORLDS", "TASKS", "world_tasks", "world_names",
           "world_title", "world_class", "make_world"]
