"""A person drives (SPEC 16): one drive, a step at a time, her answer given from outside.

The drive is :class:`~torchstack.drive.planning.drives.Drive`'s loop, the same code as a simulated online
drive: the assistant's side of each step is :class:`~torchstack.drive.online.assistant.OnlineAssistant`'s own
(:meth:`~OnlineAssistant.turn`: the plan, the guard, the announcement and its action;
:meth:`~OnlineAssistant.answered`: SPEC 12's adaptation on her rows), the world steps both actions (SPEC 2). Her answer
comes from a key, a key file or a
simulated twin (:meth:`PersonDrive.twin_answer`, for tests and demos). A person has no type: her rows
are filed under type 0 and her reward is not known (0 per step, q at the goal) unless a ``twin`` type
(0-based) stands for her in reports.
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass

import torch

from ...config import step_limit
from ...learn.engagement import leaves_of
from ..online.assistant import OnlineAssistant, OnlineEpisode
from ..planning.drives import Drive
from .recording import Recording


@dataclass
class Row:
    """One step of her drive as the recording keeps it: where (``state``, episode ``step``), what the
    assistant announced (``announced [mL]``, from plan ``plan [T, S, mL]`` made at ``plan_step``) and played
    (``assistant``), her ``action``, whether she let the time run out (``timed_out``: keep), the state it led
    to, and the parameters after the step's adaptation (``coefficients``: w, None for the tabular model)."""

    drive: int
    step: int
    state: int
    announced: torch.Tensor
    assistant: int
    action: int
    plan: torch.Tensor
    plan_step: int
    explored: bool
    fallback: bool
    timed_out: bool
    next_state: int
    coefficients: list | None
    log_lam: float


class PersonDrive(Drive):
    """One drive of a person with an online ``assistant`` from flat state ``start`` in ``world`` (default: the grid
    it learns on; a simulator's world is reset with ``seed`` and its next state and crash stand): call
    :meth:`turn` for what the assistant announces, then :meth:`answer` with her action, until :attr:`over`;
    :meth:`finish` once (:class:`~torchstack.drive.planning.drives.Drive`); ``frames``: keep the world's pictures
    (the window shows a simulator's beside the grid)."""

    def __init__(self, assistant: OnlineAssistant, start: int, twin: int | None = None,
                 generator: torch.Generator | None = None, max_steps: int | None = None, world=None, seed: int = 0,
                 frames: bool = False):
        self.twin = twin
        max_steps = max_steps or step_limit(assistant.plan_cfg, assistant.tables.config)
        super().__init__(world if world is not None else assistant.world(), assistant, start, seed, max_steps,
                         generator, her=twin, frames=frames, episode=OnlineEpisode)
        self.index = assistant.drives + 1
        """This drive's number among hers (1-based)."""
        self.timed_out: list[bool] = []
        """Per step: she let the time run out (and played keep)."""

    @property
    def step(self) -> int:
        return self.episode.steps

    def twin_answer(self, how: str = "argmax") -> int:
        """The simulated twin's answer to the current announcement (``twin`` must be set)."""
        return self.assistant.her_answer(self.turn(), self.twin, how, self.generator)

    def answer(self, b: int, timed_out: bool = False) -> Row:
        """Her action ``b`` (0..5) to the current announcement: both actions step the car (SPEC 2), the
        assistant adapts to her rows (SPEC 12); returns the step's :class:`Row`."""
        if not 0 <= int(b) < self.assistant.tables.next_state.shape[2]:
            raise ValueError(f"action {b} is not one of the driver's actions")
        turn, a = self.turn(), self.assistant
        out = super().answer(int(b))
        c = self.episode.coefficients[-1]
        self.timed_out.append(bool(timed_out))
        return Row(self.index, turn.step, turn.x, turn.u.detach().clone(), turn.a, int(b), a.policies[turn.index],
                   int(a.plan_steps[turn.index]), turn.explored, turn.fallback, bool(timed_out), out.state, c,
                   float(a.theta[1]))


def params_digest(kind: str, params) -> str:
    """16 hex digits of SHA-256 over a driver model's name and parameters: which meta model a drive began from."""
    h = hashlib.sha256(kind.encode())
    for p in leaves_of(params):  # w, (w, r), or either with her engagement's logits last (SPEC 17)
        h.update(p.detach().cpu().to(torch.float64).contiguous().numpy().tobytes())
    return h.hexdigest()[:16]


def twin_recording(assistant, twin: int, starts: list, drives: int, generator: torch.Generator,
                   max_steps: int | None = None, source: str | None = None, meta: str = ""):
    """A simulated person's recording (tests, experiments): the twin of type ``twin`` (0-based, argmax answers)
    drives ``drives`` drives with ``assistant`` (an :class:`~torchstack.drive.online.assistant.OnlineAssistant`),
    each from a start drawn (``generator``) from the flat states ``starts``, every row recorded as drive.py does."""
    rec = Recording(assistant.tables)
    for _ in range(drives):
        start = starts[int(torch.randint(len(starts), (), generator=generator))]
        drive = PersonDrive(assistant, start, twin=twin, generator=generator, max_steps=max_steps)
        rec.begin(start, source, meta, assistant.model.kind, twin=twin)
        while not drive.over:
            rec.add(drive.answer(drive.twin_answer()), assistant.theta)
        drive.finish()
        rec.end(drive.outcome, assistant.theta)
    return rec
