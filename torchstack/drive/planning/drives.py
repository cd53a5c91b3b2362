"""Drives (SPEC 8, paper Alg. 4): the receding-horizon loop of the assistant's announcements and her answers,
in any world.

One loop serves every drive: at each step the assistant takes its turn at the state the world is in (an
announcement u and its own action a, planned on what the world's road shows now), she answers b (a simulated
driver from what the turn predicts of her, a person's key, a key file), the world steps with both actions and
says what happened (:class:`~torchstack.worlds.base.Outcome`), her reward is her stage utility there (plus q
at the goal), and the assistant learns from her answer where it learns (SPEC 12). A drive ends at the goal, at
a crash (where the world ends a drive there, :attr:`~torchstack.worlds.base.World.crash_ends`, or the assistant
learns from her drive), where the world ends it, or at the step limit. :class:`Drive` is that loop a step at a time (a
person's drive, SPEC 16); :func:`drive` runs it with a simulated driver.

:class:`PlanAssistant` is a planner's fixed scheme as an assistant: it announces the plan its
:class:`~torchstack.drive.planning.plans.Plans` make at each step (one plan on a still road, a new one among
traffic). A run may force her action once at a given state or step (the paper's robustness cases, SPEC 8).
:func:`run_episode` and :func:`run_traffic_episode` are the loop on the grid with one plan, or with a plan per
step among traffic.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import torch

from ...config import KEEP
from ...game.layouts import Road
from ...game.scenario import Tables
from .plans import Plan

DRIVERS = ("argmax", "sample", "asleep", "random", "noisy", "late", "worst")
"""How a simulated driver answers: her quantal response's first maximum (``argmax``) or a draw from it
(``sample``), as modelled; and the drivers who do not do what the model predicts (SPEC 19): ``asleep`` (keep,
always), ``random`` (uniform over her answers), ``noisy`` (a draw from her own quantal response at lambda / 10),
``late`` (her answer, the first maximum, to the previous step's announcement), ``worst`` (of the answers her
model gives at least 1 %, the one worst for her, by her own composite at the assistant's action)."""

STOCHASTIC = ("sample", "random", "noisy")
"""The drivers whose answers are draws (an evaluation drives each case ``--episodes`` times)."""


@dataclass
class Episode:
    """One drive: states x_0..x_n, both players' actions, the driver's accumulated reward, how it ended."""

    states: list
    leader_actions: list
    driver_actions: list
    rewards: list
    reached: bool
    forced_applied: bool = False
    notes: list = field(default_factory=list)
    crashed: bool = False
    """The drive crashed (an obstacle cell, SPEC 2; a vehicle, SPEC 14; a simulator's collision): it ended there."""
    crash: tuple | None = None
    """Where it crashed and into what, ``((p, y), what)`` (:class:`~torchstack.worlds.base.Outcome`)."""
    mismatch: list = field(default_factory=list)
    """Per step, where the world and the game's prediction differed (empty on the game's own grid)."""
    refused: int = 0
    """How many of its manoeuvres the world refused."""
    seconds: float = 0.0
    """Wall time of the drive in its world."""
    min_ttc: float | None = None
    """The smallest time to collision of the drive in seconds, where its world measures one (``Outcome.ttc``;
    ``inf``: never on a collision course); None where it measures none."""
    frames: list = field(default_factory=list)
    """The world's pictures, one per state, where asked for (videos)."""
    viable: bool | None = None
    """Her start was keep-viable (SPEC 19: the assistant alone, with her keep at every step, avoids every crash
    from there)."""
    keep_unsafe: list = field(default_factory=list)
    """Per step: the announcement put mass on an action after which her keep crashes or leaves the keep-viable
    set (SPEC 19)."""

    @property
    def steps(self) -> int:
        return len(self.leader_actions)

    @property
    def total_reward(self) -> float:
        return float(sum(self.rewards))

    def add(self, a: int, b: int, outcome, reward: float) -> None:
        """The step (a, b) and what the world made of it (an :class:`~torchstack.worlds.base.Outcome`); her
        ``reward`` without q (added here on reaching the goal, ``q``: :attr:`goal_reward`)."""
        self.leader_actions.append(a)
        self.driver_actions.append(b)
        self.rewards.append(reward)
        self.states.append(outcome.state)
        self.reached = outcome.reached
        self.crashed = self.crashed or outcome.crashed
        self.crash = self.crash or outcome.crash
        self.mismatch.append(list(outcome.mismatch))
        self.refused += int(outcome.refused)
        if outcome.ttc is not None:
            self.min_ttc = outcome.ttc if self.min_ttc is None else min(self.min_ttc, outcome.ttc)


@dataclass
class Turn:
    """One step's announcement at ``x`` (``step``: the key of the stage tables it was planned on): the announced
    ``u [mL]``, the assistant's action ``a`` (None: the world drives the ego itself), the index of the plan
    announced among an online assistant's, whether it explored, whether it is the guard's meta plan,
    ``response [mF]``: her answer to ``u`` as the plan predicts her true self (a simulated driver's; None where
    the assistant computes it on demand), and the assistant's own view of the step for the drivers who do not
    do what the model predicts (``plan``: a fixed scheme's; ``context [mL, mF]``: an online assistant's
    continuation at x)."""

    x: int
    step: int
    u: torch.Tensor | None
    a: int | None
    index: int = 0
    explored: bool = False
    fallback: bool = False
    response: torch.Tensor | None = None
    plan: Plan | None = None
    context: torch.Tensor | None = None


def pick(p: torch.Tensor, how: str, generator: torch.Generator | None) -> int:
    """An action from the distribution ``p [m]``: its first maximum (``argmax``) or a sample."""
    if how == "argmax":
        return int(p.argmax())
    return int(torch.multinomial(p, 1, generator=generator))


class PlanAssistant:
    """A planner's scheme as an assistant: ``plans(key, x) -> Plan`` (a
    :class:`~torchstack.drive.planning.plans.Plans`, or any function of the road's key and her state) made
    with her answer, the first maximum of stage 0 played (``action="sample"``: a draw); it learns nothing."""

    ends_at_crash = False
    """Its drives end at a crash where the world ends them there."""

    def __init__(self, plans, action: str = "argmax"):
        self.plans, self.action = plans, action

    def lam_of(self, k: int) -> float:
        """Her rationality (the scenario's lambda: her answers are her quantal response at it)."""
        return self.road.tables.config.lam

    def turn(self, world, x: int, steps_left: int, generator: torch.Generator | None = None) -> Turn:
        self.road = world.road  # where her composite is (her_composite)
        plan = self.plans(world.key, x)
        u = plan.leader_policy[0, x]
        return Turn(x, world.key, u, pick(u, self.action, generator), response=plan.driver_response[0, x], plan=plan)

    def her_answer(self, turn: Turn, k: int, how: str, generator: torch.Generator | None = None) -> int:
        """The simulated driver's answer (``how``: argmax or sample) to ``turn``: the plan predicted hers."""
        return pick(turn.response, how, generator)

    def her_composite(self, turn: Turn, k: int) -> torch.Tensor:
        """``[mL, mF]`` her own composite at the turn's state: her stage utility there plus gamma V^F_1 of the move,
        her values against the announced plan (0 after a move that meets a vehicle)."""
        road, x = self.road, turn.x
        t = road.tables
        V = t.config.gamma * turn.plan.her_value[1][t.next_state[x]]
        alive = road.alive(turn.step)
        if alive is not None:
            V = torch.where(alive[0, x], V, torch.zeros_like(V))
        return road.her_stage_utility(k, turn.step)[x] + V

    def predicted(self, turn: Turn) -> torch.Tensor:
        """``[mF]`` her answer at the turn's state as the planner's model predicts it (keep for driver-only)."""
        if turn.plan.predicted is None:
            return torch.nn.functional.one_hot(torch.tensor(KEEP), turn.u.shape[-1]).to(turn.u.dtype)
        return turn.plan.predicted[0, turn.x]

    def answered(self, episode: Episode, turn: Turn, b: int, k: int) -> None:
        """Nothing to learn: the scheme is fixed."""

    def finish_drive(self) -> None:
        """Nothing to count."""


class Autopilot:
    """The world's own driver of the ego (its :attr:`~torchstack.worlds.base.World.own_schemes`), no assistant."""

    ends_at_crash = False

    def turn(self, world, x: int, steps_left: int, generator=None) -> Turn:
        return Turn(x, world.key, None, None)

    def answered(self, episode, turn, b, k) -> None:
        """Nothing to learn."""

    def finish_drive(self) -> None:
        """Nothing to count."""


class Drive:
    """One drive of ``assistant`` in ``world`` from flat state ``start`` (the world reset with ``seed``), a step
    at a time: :meth:`turn` for what the assistant announces, then :meth:`answer` with her action, until
    :attr:`over`; :meth:`finish` once. ``her``: the driver type (0-based) whose stage utility is her reward and
    under which an online assistant files her rows (None: a person, reward 0 a step and q at the goal, rows under
    type 0). ``force``: forced actions (:func:`forced`); ``frames``: keep the world's picture of every state;
    ``episode``: the episode class (an online assistant's keeps more per step)."""

    def __init__(self, world, assistant, start: int, seed: int = 0, max_steps: int = 15,
                 generator: torch.Generator | None = None, her: int | None = None, force=None, frames: bool = False,
                 episode=Episode):
        self.world, self.assistant, self.generator, self.her = world, assistant, generator, her
        self.max_steps = max_steps
        autopilot = isinstance(assistant, Autopilot)
        x = world.reset(int(start), seed, autopilot=autopilot, frames=frames, limit=max_steps)
        self.episode = episode([x], [], [], [], reached=world.reached)
        self.episode.viable = bool(world.road.viable(world.key)[x])
        self._previous: Turn | None = None
        self.frames = frames
        if frames:
            self.episode.frames.append(world.frame())
        self.pending = [dict(f) for f in (force or [])]
        self.stopped: str | None = None
        """Why the drive ended before the goal, a crash or the step limit (``"quit"``, ``"script"``), else None."""
        self._turn: Turn | None = None
        self._finished = False

    @property
    def x(self) -> int:
        return self.world.x

    @property
    def steps(self) -> int:
        return self.episode.steps

    @property
    def over(self) -> bool:
        ep = self.episode
        ends = self.assistant.ends_at_crash or self.world.crash_ends
        return ep.reached or (ep.crashed and ends) or ep.steps >= self.max_steps or self.world.done \
            or self.stopped is not None

    @property
    def outcome(self) -> str:
        """How the drive ended: ``goal``, ``crash``, ``limit``, ``quit``, ``script``; ``driving`` until then."""
        ep = self.episode
        if ep.reached:
            return "goal"
        if ep.crashed:
            return "crash"
        if self.stopped is not None:
            return self.stopped
        return "limit" if ep.steps >= self.max_steps or self.world.done else "driving"

    def turn(self) -> Turn:
        """The assistant's announcement at the current state (planned once per step)."""
        if self._turn is None:
            if self.over:
                raise RuntimeError("the drive is over")
            self._turn = self.assistant.turn(self.world, self.x, self.max_steps - self.steps, self.generator)
        return self._turn

    def her_answer(self, how: str = "argmax") -> int:
        """The simulated driver's (``her``) answer to the current announcement (``how``: one of :data:`DRIVERS`),
        then any forced action."""
        turn = self.turn()
        b = simulated_answer(self.assistant, turn, self.her, how, self.generator, self._previous)
        return forced(self.pending, self.episode, turn.x, self.steps, b)

    def answer(self, b: int | None):
        """Her action ``b`` (0..5; None under the world's own driver) to the current announcement: the world
        steps with both actions (SPEC 2), her reward is her stage utility there, the assistant learns from her
        answer where it learns; returns the step's :class:`~torchstack.worlds.base.Outcome`."""
        turn, world = self.turn(), self.world
        x, a = turn.x, turn.a
        out = world.step(a, None if b is None else int(b))
        if out.actions is not None:
            a, b = out.actions
        tables = world.tables
        reward = 0.0
        if self.her is not None:
            g = world.road.her_stage_utility(self.her, turn.step)[x]
            # a move of the world's own driver that no action pair stands for: her worst
            reward = float(g.min() if "unmatched" in out.mismatch else g[a, b])
        if out.reached:
            reward += tables.arrival_reward
        self.episode.add(a, b, out, reward)
        if turn.u is not None:  # did the announcement count on her answer? (an action whose keep is not safe)
            safe = world.road.keep_safe(turn.step)[x]
            self.episode.keep_unsafe.append(bool((turn.u[~safe] > 0).any()))
        if self.frames:
            self.episode.frames.append(world.frame())
        self.assistant.answered(self.episode, turn, b, 0 if self.her is None else self.her)
        self._turn, self._previous = None, turn
        return out

    def stop(self, why: str = "quit") -> None:
        """End the drive where it is (she quit, or the key file ran out)."""
        self.stopped, self._turn = why, None

    def finish(self) -> Episode:
        """Close the drive (once): the assistant counts it, the episode gets its notes and its wall time."""
        if not self._finished:
            self.assistant.finish_drive()
            unforced(self.pending, self.episode)
            self.episode.seconds = self.world.seconds
            self._finished = True
        return self.episode


def drive(world, assistant, her: int, start: int, seed: int = 0, max_steps: int = 15, driver_action: str = "argmax",
          generator: torch.Generator | None = None, force=None, frames: bool = False, episode=Episode) -> Episode:
    """One drive of driver type ``her`` (0-based, her answers ``driver_action``: argmax or sample) with
    ``assistant`` in ``world`` from flat ``start`` (Alg. 4; :class:`Drive`); under :class:`Autopilot` the world
    drives itself."""
    d = Drive(world, assistant, start, seed, max_steps, generator, her, force, frames, episode)
    while not d.over:
        d.answer(None if isinstance(assistant, Autopilot) else d.her_answer(driver_action))
    return d.finish()


def simulated_answer(assistant, turn: Turn, k: int, how: str, generator: torch.Generator | None = None,
                     previous: Turn | None = None) -> int:
    """Driver ``k``'s (0-based) answer to ``turn`` as the simulated driver ``how`` (:data:`DRIVERS`) answers:
    argmax and sample as the assistant's plan (or her continuation against it) has her; the others from her own
    composite at the turn's state (:meth:`her_composite`), the model's prediction (:meth:`predicted`) and, for
    ``late``, the ``previous`` turn's announcement (at the first step, the turn's own)."""
    if how in ("argmax", "sample"):
        return assistant.her_answer(turn, k, how, generator)
    mF = turn.u.shape[-1]
    if how == "asleep":
        return KEEP
    if how == "random":
        return int(torch.randint(mF, (), generator=generator))
    B = assistant.her_composite(turn, k)
    lam = assistant.lam_of(k)
    if how == "noisy":
        return pick(torch.softmax(0.1 * lam * turn.u @ B, dim=-1), "sample", generator)
    if how == "late":
        u = (previous or turn).u
        return pick(torch.softmax(lam * u @ B, dim=-1), "argmax", generator)
    if how == "worst":
        likely = assistant.predicted(turn) >= 0.01
        value = torch.where(likely, B[turn.a], torch.full_like(B[turn.a], float("inf")))
        return int(value.argmin())
    raise ValueError(f"driver {how!r}: expected one of {', '.join(DRIVERS)}")


def forced(pending: list, ep: Episode, x: int, step: int, b: int) -> int:
    """Her action b, or the first pending forced action of state ``x`` or ``step`` (then no longer pending)."""
    for f in pending:
        if f.get("state") == x or f.get("step") == step:
            if b == f["action"]:
                ep.notes.append(f"forced action {f['action']} equals the driver's own choice at step {step}")
            ep.forced_applied = True
            pending.remove(f)
            return int(f["action"])
    return b


def unforced(pending: list, ep: Episode) -> Episode:
    """``ep``, with a note for each forced action that never applied."""
    for f in pending:
        ep.notes.append(f"forced action {f} never applied: the drive did not visit that state/step")
    return ep


def run_episode(tables: Tables, plan: Plan, true_type: int, start: int, max_steps: int = 15,
                planner_action: str = "argmax", driver_action: str = "argmax",
                generator: torch.Generator | None = None, force=None) -> Episode:
    """Drive ``plan`` on the still grid of ``tables`` from flat state ``start`` until the goal, a crash or
    ``max_steps`` (Alg. 4). ``force``: a list of ``{"state": s, "action": b}`` or ``{"step": k, "action": b}``:
    the driver plays b instead of her own choice, once each, the first time the drive is at state s (or at
    step k). The driver's accumulated reward is the sum of g^F_theta(x_t, u^L_t, u^F_t), plus q at the goal."""
    from ...worlds.grid import GridWorld
    world = GridWorld(None, tables=tables, road=Road(tables))
    return drive(world, PlanAssistant(lambda key, x: plan, planner_action), true_type, start, 0, max_steps,
                 driver_action, generator, force)


def run_traffic_episode(road: Road, planner, true_type: int, start: int, max_steps: int,
                        planner_action: str = "argmax", driver_action: str = "argmax",
                        generator: torch.Generator | None = None, force=None) -> Episode:
    """Drive from flat state ``start`` among the traffic of ``road`` (Alg. 4 with a new plan every step):
    ``planner(step, x) -> Plan`` (:func:`~torchstack.drive.planning.plans.traffic_planner`); ends at the goal, at
    a collision (``crashed``) or after ``max_steps``. Her reward at each step is her stage-0 utility among the
    vehicles (plus q at the goal). ``force``: forced driver actions, as :func:`run_episode`'s."""
    from ...worlds.grid import GridWorld
    world = GridWorld(None, tables=road.tables, road=road)
    return drive(world, PlanAssistant(planner, planner_action), true_type, start, 0, max_steps, driver_action,
                 generator, force)
