"""What every world offers: the interface between where she drives and the assistant that plans there.

A world holds the game its assistant plans on (``tables``: the scenario as the world drives it, e.g. under
highway-env's swept lane-change rule) and ``road``, what a plan made now sees
(:class:`~torchstack.game.layouts.Road`: its stage tables by ``key``, the episode step on the grid, the
observation of a simulator's cars). A drive resets it to a start, then steps it with both players' actions;
each step's :class:`Outcome` says where the car went, whether it reached the goal or crashed (and into
what), whether the world refused a manoeuvre, and where the world and the game's prediction differ. A world
draws itself (:meth:`World.frame`) for the window and for videos. Planning, online learning, the window and
evaluation take a world and never ask which one it is; adding a world is one module and one registry line
(:mod:`torchstack.worlds`).
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import ClassVar

from ..config import KEEP, Config
from ..drive.planning.starts import SCHEMES
from ..game.layouts import Road
from ..game.scenario import Tables, state_of
from ..game.swept import combined_targets


@dataclass(frozen=True)
class Outcome:
    """What one step did (flat states of the world's ``tables``)."""

    state: int
    """The state it led to."""
    predicted: int
    """The game's prediction f(x, a, b)."""
    reached: bool
    """The car reached the goal (as the world says)."""
    crashed: bool
    """The car crashed (as the world says): the drive ends."""
    done: bool = False
    """The world ended the episode (a simulator's own end: its time limit)."""
    refused: bool = False
    """The world refused the manoeuvre asked for (e.g. a lane change without a gap)."""
    mismatch: tuple = ()
    """Where the world and the game's prediction differ: ``position``, ``lane``, ``speed``, ``crash`` (the world
    crashed where the game did not predict it), ``no crash`` (the reverse), ``unmatched``."""
    crash: tuple | None = None
    """Where the car crashed and into what, ``((p, y), what)`` with ``what`` one of ``an obstacle``,
    ``a vehicle``, ``the road's edge``; None without a crash."""
    ttc: float | None = None
    """The smallest time to collision the world measured during the step, in seconds (SUMO's SSM device: the ego
    against the vehicle ahead on its path; 0 at a crash, ``inf`` where nothing was on a collision course); None where
    the world measures none."""
    actions: tuple | None = None
    """The (leader, driver) actions the step stands for where the world drove the ego itself (its own
    driver, :meth:`World.reset` with ``autopilot``); None otherwise."""


def pair_of(scenario, y: int, v: int, y2: int, v2: int) -> tuple:
    """``(a, b, matched)``: the action pair that stands for a step of the world's own driver from lane ``y`` and speed
    ``v`` to ``y2``, ``v2`` (SPEC 2's combination, :func:`~torchstack.game.swept.combined_targets`; of several, the
    first, so the leader's keep where one does), and whether any does (else keep, keep)."""
    pairs = [(i, j) for i in range(6) for j in range(6) if combined_targets(scenario, y, v, i, j) == (y2, v2)]
    a, b = min(pairs) if pairs else (KEEP, KEEP)
    return a, b, bool(pairs)


def mismatch_causes(scenario, predicted: int, seen: tuple, predicted_crash: bool, crashed: bool) -> tuple:
    """What differs between the game's prediction (flat ``predicted``, ``predicted_crash``) and what the world
    did (``seen`` [p, y, v], ``crashed``): ``position``, ``lane``, ``speed``, ``crash``, ``no crash``."""
    out = [name for name, a, b in zip(("position", "lane", "speed"), state_of(scenario, predicted), seen) if a != b]
    if crashed and not predicted_crash:
        out.append("crash")
    if predicted_crash and not crashed:
        out.append("no crash")
    return tuple(out)


class World:
    """Where she drives (module docstring). Subclasses set :attr:`name` and fill :meth:`reset` and :meth:`step`."""

    name: ClassVar[str] = ""
    """The name on the command line (``--sim``)."""
    exact: ClassVar[bool] = False
    """The world is the game itself (its next state is the game's prediction): what the robustness sweep and the
    paper's forced deviations run in."""
    schemes: ClassVar[tuple] = SCHEMES
    """The assistant's schemes it drives (the default list of ``evaluate.py``)."""
    own_schemes: ClassVar[tuple] = ()
    """Schemes the world drives by itself, without the assistant (highway-env's IDM ego: ``idm``)."""

    config: Config
    """The run's config as the assistant plans in this world."""
    tables: Tables
    """The game the assistant plans on."""
    road: Road
    """What a plan made now sees: its stage tables are ``road.stages(key)``."""

    def __init__(self):
        self.x, self.step_index, self.done, self.started = 0, 0, False, None
        self.trail: list = []

    @property
    def crash_ends(self) -> bool:
        """Whether a crash ends a drive here (a simulator's collision, a vehicle among traffic, SPEC 14); on the
        still grid an obstacle cell is absorbing instead (SPEC 2): the car stays there, paying what it costs."""
        return True

    @property
    def own_starts(self) -> bool:
        """The world places her car itself at every reset (a simulator's own task: each seed its start and its
        cars); the start :meth:`reset` is given is not used, and evaluation drives ``--episodes`` seeds instead."""
        return False

    @property
    def static(self) -> bool:
        """No other car ever drives here: one plan serves every step of every drive (Alg. 4 on a still road)."""
        return not self.road.has_traffic

    @property
    def key(self) -> int:
        """The key of the stage tables a plan made now sees (``road.stages(key)``): the episode step by default."""
        return self.step_index

    @property
    def reached(self) -> bool:
        return bool(self.tables.goal_mask[self.x])

    @property
    def seconds(self) -> float:
        """Wall time since the last reset."""
        return 0.0 if self.started is None else time.perf_counter() - self.started

    def vehicles(self) -> tuple:
        """The other cars where they are now, ``((p, y, v), ...)`` (what the window draws)."""
        return ()

    def reset(self, start: int, seed: int = 0, autopilot: bool = False, frames: bool = False,
              limit: int | None = None) -> int:
        """A new drive from flat ``start`` (``seed``: the world's own randomness); returns the state it starts in.
        ``autopilot``: the world drives the ego itself (:attr:`own_schemes`); ``frames``: :meth:`frame` is asked;
        ``limit``: the drive's step limit, where the world keeps one of its own (default the config's)."""
        raise NotImplementedError

    def step(self, a: int | None, b: int | None) -> Outcome:
        """Both players' actions (SPEC 2); ``None, None`` under ``autopilot``."""
        raise NotImplementedError

    def frame(self):
        """``[H, W, 3]`` uint8: the world's own picture now (for the window and for videos)."""
        raise NotImplementedError

    def close(self) -> None:
        """Let go of what the world holds (a simulator); it can be reset again."""

    def _begin(self, start: int) -> None:
        self.x, self.step_index, self.done, self.started = int(start), 0, False, time.perf_counter()
        self.trail = [int(start)]

    def _moved(self, outcome: Outcome) -> Outcome:
        self.x, self.step_index, self.done = outcome.state, self.step_index + 1, outcome.done
        self.trail.append(outcome.state)
        return outcome
