"""The scenario's typed configuration (SPEC.md section 1): the road, the players, the game.

Every number of the paper's scenario is a default here, never a constant in code. Values are
validated once, with a one-line :class:`ConfigError` naming the field. This package (``config/``)
imports nothing else of torchstack: every layer reads it (docs/architecture.md).
"""
from __future__ import annotations

import math
import os
import warnings
from dataclasses import dataclass, field

from .errors import ConfigError
from .goal import GoalRanges, check_goal, goal_cells, goal_entries

ACTIONS = ("keep", "accelerate", "decelerate", "left", "right", "stop")
"""Action names, in table order (SPEC 1). Both players share them."""
KEEP, ACCEL, DECEL, LEFT, RIGHT, STOP = range(6)
CRASH_COSTS = ("distance", "paper")
"""``crash_cost``: what a state off the road or in a crash pays (SPEC 14, "Long roads")."""
LANE_CHANGES = ("paper", "swept", "swept_own")
"""``lane_change``: which cells a lane change must find free (SPEC 2, SPEC 15, SPEC 21)."""


@dataclass(frozen=True)
class Costs:
    """Cost coefficients of one player (SPEC 3): c1 distance, c2 obstacle, c3 collision, c4 turning."""

    c1: tuple = (0.0, 0.0)
    c2: tuple = (0.5, 1.0, 1.5)
    c3: float = 10.0
    c4: float = 0.0


@dataclass(frozen=True)
class DriverType:
    """One driver type theta: her ground-truth cost coefficients, or her own utility table (SPEC 11)."""

    name: str
    c1: tuple = ()
    c2: tuple = ()
    c3: float = 10.0
    c4: float = 0.0
    start: tuple | None = None
    """Her start state [p, y, v] for the commands' default drive (None: the paper's start in the
    paper's scenario, else none; docs/configuration.md)."""
    utility: str | None = None
    """Absolute path of her stage utility table g^F ``[S, mL, mF]`` (``.pt`` or ``.npy``) when she is
    given by it instead of coefficients: an out-of-family driver (SPEC 11). None: c1..c4 hold."""
    sigma: tuple | None = None
    """Her own decision indicator sigma_theta(t), t = 0..T-1 (SPEC 17): where it is 0 she plays keep
    whatever the leader does. None: the scenario's ``sigma``, which the planner assumes for everyone."""

    @property
    def has_coefficients(self) -> bool:
        """False for a driver given by her own utility table (no true coefficients)."""
        return self.utility is None

    @property
    def costs(self) -> Costs:
        if not self.has_coefficients:
            raise ValueError(f"driver {self.name!r} is given by a utility table and has no cost coefficients")
        return Costs(self.c1, self.c2, self.c3, self.c4)


def torch_load_quietly(path: str):
    """``torch.load`` of ``path`` onto the CPU, tensors and plain containers only (``weights_only``), without the
    warning torch gives of an odd pickle protocol in a file it did not write (the callers say what is wrong in one
    line of their own)."""
    import torch
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return torch.load(path, map_location="cpu", weights_only=True)


def load_utility_file(path: str, shape: tuple):
    """A driver's utility table from ``path`` (``.pt``: a tensor; ``.npy``: an array) as a float64
    tensor of ``shape`` ``[S, mL, mF]``; :class:`ConfigError` in one line if it is missing, of
    another shape, or not finite."""
    import numpy as np
    import torch
    if not os.path.isfile(path):
        raise ConfigError(f"utility file {path!r} does not exist")
    try:
        if path.endswith(".npy"):
            table = torch.from_numpy(np.load(path, allow_pickle=False))
        elif path.endswith(".pt"):
            table = torch_load_quietly(path)
        else:
            raise ConfigError(f"utility file {path!r}: expected a .pt or .npy file")
    except ConfigError:
        raise
    except Exception as e:  # truncated, corrupt, pickled objects
        first = (str(e).strip().splitlines() or [type(e).__name__])[0][:120]
        raise ConfigError(f"utility file {path!r} could not be read ({first})") from None
    if not isinstance(table, torch.Tensor) or not (table.is_floating_point() or table.dtype in (torch.int32,
                                                                                                torch.int64)):
        raise ConfigError(f"utility file {path!r} holds no numeric table")
    if tuple(table.shape) != tuple(shape):
        raise ConfigError(f"utility file {path!r}: expected shape {list(shape)} [S, mL, mF], got {list(table.shape)}")
    table = table.to(torch.float64)
    if not bool(torch.isfinite(table).all()):
        raise ConfigError(f"utility file {path!r} holds non-finite values")
    return table


def _paper_types() -> tuple:
    return (
        DriverType("type 1", (0.5, 0.01), (0.5, 1.0, 1.5), 10.0, 0.0),
        DriverType("type 2 (aggressive)", (1.0, 0.1), (1.0, 2.0, 1.5), 10.0, 0.0),
        DriverType("type 3 (aggressive)", (1.5, 0.1), (1.5, 2.5, 1.5), 10.0, 0.0),
        DriverType("type 4 (careful)", (0.5, 0.0), (0.5, 0.6, 1.5), 10.0, 1.0),
        DriverType("type 5 (careful)", (0.5, 0.01), (0.5, 0.5, 1.5), 10.0, 1.0),
    )


@dataclass(frozen=True)
class ScenarioConfig:
    """The road, the players and the game (SPEC 1). Defaults: the paper's scenario."""

    positions: int = 10
    """Number of road positions p (``dimx``)."""
    lanes: int = 3
    """Number of lanes y."""
    velocities: int = 3
    """Number of velocity levels v."""
    obstacles: tuple = ((3, 0), (4, 1), (8, 1))
    """Obstacle cells as (p, y)."""
    lane_extents: tuple = ()
    """Where each lane exists (SPEC 20): one (first, last) position per lane, both ends included (an exit
    lane, a merge lane that ends); a cell where its lane does not exist is not road (SPEC 2's off-road rule,
    as past the road's edge). Empty (the default): every lane over the whole road."""
    traffic: tuple = ()
    """Other vehicles (SPEC 14) as (p, y, v): at cell [p, y] at episode step 0, driving v >= 0 cells a
    step in lane y (at step k at [p + k v, y]; past the last position it has left the road)."""
    goal: tuple | GoalRanges = (9, 0, 0)
    """The goal (SPEC 1, SPEC 20; :mod:`torchstack.config.goal`): a state (p, y, v), a cell (p, y) at any
    speed, a tuple of cells and states, or :class:`~torchstack.config.goal.GoalRanges` (lanes and positions).
    Reached when the car enters it; the road goes on beyond it."""
    terminal_reward: float = 5.0
    """q(x_goal) for both players; q = 0 elsewhere."""
    goal_reward: str = "arrival"
    """``arrival`` (q paid once on arrival; SPEC 4a, the default from SPEC 11 on) or ``terminal``
    (q paid at T, the paper's eq. 1; ``configs/paper.toml``)."""
    crash_cost: str = "distance"
    """``distance`` (the default, SPEC 14): a state off the road or in a crash pays the distance term
    too, at the clipped position, so that no crash and no press against the road's edge is ever
    cheaper than driving on, on a road of any length; ``paper``: SPEC 3 as written (f1 = 0 off the road,
    a crash cell costs c3, or 0 under (stop, stop); ``configs/paper.toml``)."""
    lane_change: str = "paper"
    """``paper`` (SPEC 2 as written: a lane change meets an obstacle only at its next cell, or across it
    when it stands still) or ``swept`` (SPEC 15, the cells a car sweeps in highway-env, measured there:
    a lane change from p to p' meets the first obstacle, nearest first, in the target lane and the
    lanes it crosses at p <= q <= p', and in its own lane at p < q < p' (a vehicle there: up to p');
    and the car changes at most one lane per cell it moves, none standing still). The default of ``--sim highway``'s
    planning tables. ``swept_own`` (SPEC 21, measured in SUMO, whose car keeps to its own lane for the first half
    of a lane change): ``swept`` with an obstacle in its own lane up to p' too, at every speed; the default of
    ``--sim sumo``'s planning tables."""
    horizon: int = 5
    """Decision horizon T."""
    sigma: tuple = (1, 0, 0, 1, 0)
    """Decision indicator sigma(t), t = 0..T-1: 1 where the driver decides."""
    lam: float = 10.0
    """Bounded rationality lambda of the quantal response."""
    gamma: float = 0.7
    """Discount factor."""
    leader_costs: Costs = Costs()
    """The planner's cost coefficients during data collection and meta-learning."""
    driver_types: tuple = field(default_factory=_paper_types)
    """Driver types 1..N with their ground-truth costs."""
    type_probs: tuple = (0.2, 0.3, 0.1, 0.2, 0.2)
    """Type distribution mu."""
    seed: int = 768432
    """Random seed of everything derived from this scenario."""

    @property
    def num_states(self) -> int:
        return self.positions * self.lanes * self.velocities

    def driver_sigma(self, k: int) -> tuple:
        """Driver ``k``'s (0-based) decision indicator: her own ``sigma`` or the scenario's (SPEC 17)."""
        own = self.driver_types[k].sigma
        return self.sigma if own is None else tuple(own)

    @property
    def num_types(self) -> int:
        return len(self.driver_types)

    def lane_extent(self, y: int) -> tuple:
        """``(first, last)``: the positions where lane ``y`` exists (``lane_extents``; the whole road by default)."""
        return tuple(self.lane_extents[y]) if self.lane_extents else (0, self.positions - 1)

    def on_road(self, p: int, y: int) -> bool:
        """Whether cell [p, y] is road: inside the road's edges, where its lane exists (SPEC 2, SPEC 20)."""
        if not (0 <= p < self.positions and 0 <= y < self.lanes):
            return False
        first, last = self.lane_extent(y)
        return first <= p <= last

    def goal_entries(self) -> tuple:
        """Every (p, y, v) the goal names, v None for any speed (:func:`~torchstack.config.goal.goal_entries`)."""
        return goal_entries(self.goal)

    def goal_cells(self) -> tuple:
        """The goal's distinct cells (p, y), sorted (:func:`~torchstack.config.goal.goal_cells`)."""
        return goal_cells(self.goal)

    def validate(self) -> "ScenarioConfig":
        """Raise :class:`ConfigError` on the first invalid field; return self."""
        for name in ("positions", "lanes", "velocities", "horizon"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ConfigError(f"{name}: expected a positive integer, got {v!r}")
        if self.velocities < 2:
            raise ConfigError(f"velocities: expected at least 2 levels, got {self.velocities}")
        if len(self.sigma) != self.horizon:
            raise ConfigError(
                f"sigma: expected {self.horizon} values (one per step of the horizon), got {len(self.sigma)}")
        if any(s not in (0, 1) or isinstance(s, float) and s != int(s) for s in self.sigma):
            raise ConfigError(f"sigma: values must be 0 or 1, got {list(self.sigma)}")
        if not finite(self.lam) or self.lam <= 0:
            raise ConfigError(f"lam: expected lambda > 0, got {self.lam!r}")
        if not finite(self.gamma) or not 0 < self.gamma <= 1:
            raise ConfigError(f"gamma: expected 0 < gamma <= 1, got {self.gamma!r}")
        if not finite(self.terminal_reward):
            raise ConfigError(f"terminal_reward: expected a finite number, got {self.terminal_reward!r}")
        if self.goal_reward not in ("terminal", "arrival"):
            raise ConfigError(f"goal_reward: expected 'terminal' or 'arrival', got {self.goal_reward!r}")
        if self.crash_cost not in CRASH_COSTS:
            raise ConfigError(f"crash_cost: expected {' or '.join(map(repr, CRASH_COSTS))}, got {self.crash_cost!r}")
        if self.lane_change not in LANE_CHANGES:
            raise ConfigError(f"lane_change: expected {' or '.join(map(repr, LANE_CHANGES))}, got {self.lane_change!r}")
        self._check_lane_extents()
        for i, o in enumerate(self.obstacles):
            if len(o) != 2 or not (0 <= o[0] < self.positions and 0 <= o[1] < self.lanes):
                raise ConfigError(
                    f"obstacles[{i}]: {list(o)} is off the road (p in 0..{self.positions - 1}, "
                    f"y in 0..{self.lanes - 1})")
            if not self.on_road(*o):
                raise ConfigError(f"obstacles[{i}]: {list(o)} is off the road (lane {o[1]} exists at positions "
                                  f"{self._extent_text(o[1])})")
        if len(set(map(tuple, self.obstacles))) != len(self.obstacles):
            raise ConfigError("obstacles: the same cell is listed twice")
        blocked = set(map(tuple, self.obstacles))
        for i, c in enumerate(self.traffic):
            if len(c) != 3 or any(isinstance(x, bool) or not isinstance(x, int) for x in c):
                raise ConfigError(f"traffic[{i}]: expected [p, y, v] (three integers), got {list(c)}")
            if not (0 <= c[0] < self.positions and 0 <= c[1] < self.lanes):
                raise ConfigError(f"traffic[{i}]: {list(c)} is off the road (p in 0..{self.positions - 1}, "
                                  f"y in 0..{self.lanes - 1})")
            if c[2] < 0:
                raise ConfigError(f"traffic[{i}]: speed v = {c[2]} must be >= 0 (vehicles drive forward or stand)")
            if c[2] >= self.velocities:
                raise ConfigError(f"traffic[{i}]: speed v = {c[2]} is faster than the scenario's speeds "
                                  f"(v in 0..{self.velocities - 1})")
            if not self.on_road(*c[:2]):
                raise ConfigError(f"traffic[{i}]: {list(c)} is off the road (lane {c[1]} exists at positions "
                                  f"{self._extent_text(c[1])})")
            if tuple(c[:2]) in blocked:
                raise ConfigError(f"traffic[{i}]: {list(c)} is on an obstacle cell")
            if tuple(c[:2]) in set(self.goal_cells()):
                raise ConfigError(f"traffic[{i}]: {list(c)} is on the goal cell")
        check_goal(self)
        _check_costs("leader_costs", self.leader_costs)
        if len(self.driver_types) < 1:
            raise ConfigError("driver_types: expected at least one driver type")
        for i, d in enumerate(self.driver_types):
            if d.has_coefficients:
                _check_costs(f"driver_types[{i}]", d.costs)
            else:
                try:
                    load_utility_file(d.utility, (self.num_states, len(ACTIONS), len(ACTIONS)))
                except ConfigError as e:
                    raise ConfigError(f"driver_types[{i}].{e}") from None
            if d.sigma is not None and (len(d.sigma) != self.horizon or any(x not in (0, 1) for x in d.sigma)
                                        or any(isinstance(x, bool) for x in d.sigma)):
                raise ConfigError(f"driver_types[{i}].sigma: expected {self.horizon} values, each 0 or 1 "
                                  f"(one per stage of the horizon), got {list(d.sigma)}")
            if d.start is not None:
                st = d.start
                if len(st) != 3 or not (0 <= st[0] < self.positions and 0 <= st[1] < self.lanes
                                        and 0 <= st[2] < self.velocities):
                    raise ConfigError(f"driver_types[{i}].start: {list(st)} is off the road")
                if not self.on_road(*st[:2]):
                    raise ConfigError(f"driver_types[{i}].start: {list(st)} is off the road (lane {st[1]} exists "
                                      f"at positions {self._extent_text(st[1])})")
                if tuple(st[:2]) in set(map(tuple, self.obstacles)):
                    raise ConfigError(f"driver_types[{i}].start: {list(st)} is an obstacle cell")
        if len(self.type_probs) != len(self.driver_types):
            raise ConfigError(f"type_probs: expected {len(self.driver_types)} values (one per driver type), "
                              f"got {len(self.type_probs)}")
        if any(not finite(p) or p < 0 for p in self.type_probs):
            raise ConfigError(f"type_probs: values must be >= 0, got {list(self.type_probs)}")
        if abs(sum(self.type_probs) - 1.0) > 1e-6:
            raise ConfigError(f"type_probs: must sum to 1, got sum {sum(self.type_probs):.6g}")
        if not isinstance(self.seed, int) or isinstance(self.seed, bool) or self.seed < 0:
            raise ConfigError(f"seed: expected a non-negative integer, got {self.seed!r}")
        return self

    def _extent_text(self, y: int) -> str:
        first, last = self.lane_extent(y)
        return f"{first}..{last}"

    def _check_lane_extents(self) -> None:
        ext = self.lane_extents
        if not ext:
            return
        if not isinstance(ext, (list, tuple)) or len(ext) != self.lanes:
            raise ConfigError(f"lane_extents: expected {self.lanes} values [first, last] (one per lane), got "
                              f"{len(ext) if isinstance(ext, (list, tuple)) else ext!r}")
        for y, e in enumerate(ext):
            if not isinstance(e, (list, tuple)) or len(e) != 2 or any(isinstance(x, bool) or not isinstance(x, int)
                                                                      for x in e):
                raise ConfigError(f"lane_extents[{y}]: expected [first, last] (two integer positions), got {e!r}")
            if not 0 <= e[0] <= e[1] < self.positions:
                raise ConfigError(f"lane_extents[{y}]: {list(e)} is not a stretch of the road (0 <= first <= last <= "
                                  f"{self.positions - 1})")


def finite(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _check_costs(where: str, c: Costs) -> None:
    if len(c.c1) != 2:
        raise ConfigError(f"{where}.c1: expected 2 values [c11, c12], got {list(c.c1)}")
    if len(c.c2) != 3:
        raise ConfigError(f"{where}.c2: expected 3 values [c21, c22, c23], got {list(c.c2)}")
    for name, vals in (("c1", c.c1), ("c2", c.c2), ("c3", (c.c3,)), ("c4", (c.c4,))):
        if any(not finite(v) for v in vals):
            raise ConfigError(f"{where}.{name}: expected finite numbers, got {vals}")


def check_positive_ints(section, cfg, names):
    for n in names:
        v = getattr(cfg, n)
        if not isinstance(v, int) or isinstance(v, bool) or v < 1:
            raise ConfigError(f"{section}.{n}: expected a positive integer, got {v!r}")


def check_fraction(where: str, value, what: str, below_one: bool = False) -> None:
    """``value`` is a number in [0, 1] (``below_one``: [0, 1)), or :class:`ConfigError` naming ``what`` it is."""
    if not (finite(value) and 0 <= value and (value < 1 if below_one else value <= 1)):
        raise ConfigError(f"{where}: expected {what} in [0, {'1)' if below_one else '1]'}, got {value!r}")


def check_positive_floats(section, cfg, names):
    for n in names:
        v = getattr(cfg, n)
        if not finite(v) or v <= 0:
            raise ConfigError(f"{section}.{n}: expected a number > 0, got {v!r}")
