"""The goal as a config value (SPEC 1, SPEC 20): one state, one cell, a list of cells, or ranges.

Four forms of ``goal`` (docs/configuration.md, "The goal"):

* ``[p, y, v]``: one state (the paper's goal, SPEC 1: a stop at [9, 0, 0]);
* ``[p, y]``: one cell, at any speed;
* ``[[p, y], [p, y, v], ...]``: a list of cells and states (the union of what each names);
* ``{lanes = [first, last], positions = [first, last], speeds = [first, last]}``: every cell of those
  lanes and positions (both ends included), at those speeds (``speeds`` optional: any speed), a
  :class:`GoalRanges`.

:func:`goal_entries` reads every form as ``(p, y, v)`` entries, ``v`` None for any speed: what the
config's checks (:func:`check_goal`) and the game's goal mask (``torchstack.game.goal``) read. Plain
Python, no torch (this package is the leaf of the layers).
"""
from __future__ import annotations

from dataclasses import dataclass

from .errors import ConfigError

FORMS = ("[p, y, v]", "[p, y]", "a list of cells [[p, y], [p, y, v], ...]",
         "{lanes = [first, last], positions = [first, last]} (speeds optional)")


@dataclass(frozen=True)
class GoalRanges:
    """The goal region of ``goal = {lanes = [first, last], positions = [first, last], speeds = ...}``: every
    cell with lane and position in those ranges (both ends included), at the speeds of ``speeds`` (None:
    any speed)."""

    lanes: tuple
    positions: tuple
    speeds: tuple | None = None


def _is_int(x) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _bad(value) -> ConfigError:
    return ConfigError(f"goal: expected {', '.join(FORMS[:-1])} or {FORMS[-1]}, got {value!r}")


def _entry(value, where: str = "goal") -> tuple:
    """One cell ``(p, y)`` or state ``(p, y, v)`` of integers."""
    if not isinstance(value, (list, tuple)) or len(value) not in (2, 3) or not all(map(_is_int, value)):
        raise ConfigError(f"{where}: expected a cell [p, y] or a state [p, y, v] (integers), got {_plain(value)!r}")
    return tuple(value)


def _range(raw: dict, key: str) -> tuple:
    r = raw[key]
    if not isinstance(r, (list, tuple)) or len(r) != 2 or not all(map(_is_int, r)):
        raise ConfigError(f"goal.{key}: expected [first, last] (two integers), got {_plain(r)!r}")
    if r[0] > r[1]:
        raise ConfigError(f"goal.{key}: {list(r)} is empty (first > last)")
    return tuple(r)


def goal_from_raw(value):
    """The goal of a config file's or ``--set``'s ``value`` in its stored form (a tuple of integers, a tuple
    of such tuples, or :class:`GoalRanges`); :class:`ConfigError` in one line on a bad shape."""
    if isinstance(value, GoalRanges):
        return value
    if isinstance(value, dict):
        unknown = sorted(set(value) - {"lanes", "positions", "speeds"})
        if unknown:
            raise ConfigError(f"goal: unknown key {unknown[0]!r} (allowed: lanes, positions, speeds)")
        for key in ("lanes", "positions"):
            if key not in value:
                raise ConfigError(f"goal.{key}: missing (a goal region needs lanes and positions)")
        speeds = _range(value, "speeds") if value.get("speeds") is not None else None
        return GoalRanges(_range(value, "lanes"), _range(value, "positions"), speeds)
    if not isinstance(value, (list, tuple)):
        raise _bad(value)
    if len(value) == 0:
        raise ConfigError("goal: the list of cells is empty")
    if all(isinstance(x, (list, tuple)) for x in value):
        return tuple(_entry(x, f"goal[{i}]") for i, x in enumerate(value))
    if any(isinstance(x, (list, tuple)) for x in value):
        raise _bad(_plain(value))
    return _entry(value)


def goal_entries(goal) -> tuple:
    """Every ``(p, y, v)`` the goal names, ``v`` None for any speed (a region: each of its cells, lanes
    fastest); :class:`ConfigError` on a bad shape."""
    goal = goal_from_raw(goal)
    if isinstance(goal, GoalRanges):
        speeds = [None] if goal.speeds is None else range(goal.speeds[0], goal.speeds[1] + 1)
        return tuple((p, y, v) for p in range(goal.positions[0], goal.positions[1] + 1)
                     for y in range(goal.lanes[0], goal.lanes[1] + 1) for v in speeds)
    entries = goal if isinstance(goal[0], tuple) else (goal,)
    return tuple((e[0], e[1], e[2] if len(e) == 3 else None) for e in entries)


def goal_cells(goal) -> tuple:
    """The distinct cells ``(p, y)`` of the goal, sorted (position first, then lane): where f1's distance is
    measured to (SPEC 20)."""
    return tuple(sorted({(p, y) for p, y, _ in goal_entries(goal)}))


def check_goal(scenario) -> None:
    """:class:`ConfigError` in one line where an entry of ``scenario.goal`` is off the road (past an edge, at a
    speed the road does not have, or where its lane does not exist: ``scenario.on_road``) or in an obstacle
    cell."""
    sc = scenario
    blocked = set(map(tuple, sc.obstacles))
    for p, y, v in goal_entries(sc.goal):
        where = [p, y] if v is None else [p, y, v]
        if not (0 <= p < sc.positions and 0 <= y < sc.lanes and (v is None or 0 <= v < sc.velocities)):
            raise ConfigError(f"goal: {where} is off the road (p in 0..{sc.positions - 1}, y in 0..{sc.lanes - 1}"
                              + ("" if v is None else f", v in 0..{sc.velocities - 1}") + ")")
        if not sc.on_road(p, y):
            first, last = sc.lane_extent(y)
            raise ConfigError(f"goal: {where} is off the road (lane {y} exists at positions {first}..{last})")
        if (p, y) in blocked:
            raise ConfigError(f"goal: {where} is an obstacle cell")


def _plain(value):
    if isinstance(value, GoalRanges):
        d = {"lanes": list(value.lanes), "positions": list(value.positions)}
        if value.speeds is not None:
            d["speeds"] = list(value.speeds)
        return d
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


def goal_plain(goal):
    """The goal as a config file writes it (lists; a region as its table)."""
    return _plain(goal)


def goal_text(goal) -> str:
    """The goal in a line of a report: ``[9, 0, 0]``, ``[[40, 2], [41, 2]]``, ``lanes 2..2, positions 66..83``."""
    if isinstance(goal, GoalRanges):
        text = f"lanes {goal.lanes[0]}..{goal.lanes[1]}, positions {goal.positions[0]}..{goal.positions[1]}"
        return text + ("" if goal.speeds is None else f", speeds {goal.speeds[0]}..{goal.speeds[1]}")
    return str(_plain(goal))
