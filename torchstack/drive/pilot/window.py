"""The window a person drives in (SPEC 16), with pygame-ce (the optional ``highway`` extra; the package
imports without it): the road, her car, the obstacles, the other vehicles, the goal, the assistant's
announcement, what the last step did, the keys, and at the end her result and coefficients.

:class:`Frame` is what one picture shows (made by :func:`frame_of` from a drive); :func:`draw` paints it
on any pygame ``Surface`` (a window's, or one made without a display: :func:`render`); :class:`Window`
is the display and her keys."""
from __future__ import annotations

import os
import sys
import time
from dataclasses import dataclass, field

from ...config import ACTIONS, KEEP, ScenarioConfig
from ...game.scenario import COEFFICIENTS, state_of
from ..render import off_road_cells
from .keys import QUIT_KEYS, action_of_key, legend

INK, PAPER, ROAD, LINE = (30, 30, 36), (246, 246, 242), (214, 216, 220), (150, 150, 156)
OBSTACLE, GOAL, CAR, VEHICLE, TRAIL = (60, 60, 66), (240, 196, 40), (38, 110, 220), (210, 50, 50), (150, 185, 235)
OFF_ROAD = PAPER
"""Where a lane does not exist: painted as beside the road."""
ACCENT, GOOD, BAD = (160, 70, 10), (20, 130, 60), (190, 30, 30)
OUTCOMES = {"goal": "reached the goal", "crash": "crashed", "limit": "stopped at the step limit",
            "quit": "ended by her (Esc)", "script": "ended: the key file ran out"}


def has_display() -> bool:
    """Whether a window can be shown: an X or Wayland display on Linux and the BSDs (SDL's ``dummy`` driver
    shows nothing), else the platform's own."""
    driver = os.environ.get("SDL_VIDEODRIVER", "")
    if driver == "dummy":
        return False
    if sys.platform.startswith(("linux", "freebsd", "openbsd", "netbsd")) and driver in ("", "x11", "wayland"):
        return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    return True


def require_pygame():
    """pygame, or ImportError with the install line."""
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
    try:
        import pygame
    except ImportError:
        raise ImportError("pygame is not installed: pip install -e '.[highway]' (or pip install pygame-ce), or "
                          "drive without a window: --keys FILE --headless") from None
    return pygame


@dataclass
class Frame:
    """What one picture shows: the road of ``scenario`` at episode ``step`` with the states driven
    (``trail``, flat), the announcement at the last of them (``announced [mL]`` and the assistant's own
    action; None once the drive is over), the last step (``last``: assistant's action, hers, whether she
    timed out), how the drive stands (``outcome``), and her coefficients now beside the meta model's."""

    scenario: ScenarioConfig
    drive: int
    step: int
    max_steps: int
    trail: list
    announced: list | None = None
    assistant: int | None = None
    explored: bool = False
    fallback: bool = False
    last: tuple | None = None
    outcome: str = "driving"
    coefficients: list | None = None
    meta: list | None = None
    true: list | None = None
    step_time: float | None = None
    notes: list = field(default_factory=list)
    vehicles: tuple | None = None
    """The other cars ``((p, y, v), ...)`` where they are now, where a simulator says (None: the scenario's
    traffic at ``step``, SPEC 14)."""
    crash: tuple | None = None
    """Where the drive crashed and into what, ``((p, y), what)``; None where it did not."""
    picture: object = None
    """``[H, W, 3]`` uint8: the simulator's own picture of her car now (drawn below the road), or None."""


def frame_of(drive, meta=None, true=None, step_time=None) -> Frame:
    """The frame of a :class:`~torchstack.drive.pilot.person.PersonDrive` now (its announcement planned if it
    goes on); ``meta`` / ``true``: the meta model's and her twin's coefficients, for the table."""
    ep, tables = drive.episode, drive.assistant.tables
    turn = None if drive.over else drive.turn()
    last = (ep.leader_actions[-1], ep.driver_actions[-1], drive.timed_out[-1]) if ep.steps else None
    c = drive.assistant.coefficients()
    return Frame(tables.config, drive.index, ep.steps, drive.max_steps, list(ep.states),
                 None if turn is None else turn.u.tolist(), None if turn is None else turn.a,
                 bool(turn and turn.explored), bool(turn and turn.fallback), last, drive.outcome,
                 None if c is None else c.tolist(), meta, true, step_time,
                 vehicles=drive.world.vehicles(), crash=ep.crash, picture=ep.frames[-1] if ep.frames else None)


PICTURE_HEIGHT = 180
"""The height of the simulator's picture below the road (where there is one)."""


def frame_size(scenario: ScenarioConfig, picture: bool = False) -> tuple:
    """The window's size for a road of ``scenario`` (with room for a simulator's picture below it)."""
    cell = _cell(scenario)
    return max(scenario.positions * cell + 2 * 60, 960), 56 + scenario.lanes * cell + 34 + 310 + \
        (PICTURE_HEIGHT + 12 if picture else 0)


def _cell(scenario: ScenarioConfig) -> int:
    return max(26, min(64, 1180 // scenario.positions, 300 // scenario.lanes))


_FONTS: dict = {}


def _font(pygame, size: int, bold: bool = False, mono: bool = False):
    key = (size, bold, mono)
    if key not in _FONTS:
        if not pygame.font.get_init():
            pygame.font.init()
        names = "dejavusansmono,liberationmono,menlo,consolas,couriernew" if mono else \
            "dejavusans,liberationsans,helvetica,arial"
        _FONTS[key] = pygame.font.SysFont(names, size, bold=bold)  # pygame's own font where none of these is found
    return _FONTS[key]


def _text(pygame, surface, text: str, pos, size=16, color=INK, bold=False, anchor="topleft", mono=False):
    img = _font(pygame, size, bold, mono).render(text, True, color)
    rect = img.get_rect(**{anchor: pos})
    surface.blit(img, rect)
    return rect


def draw(surface, frame: Frame) -> None:
    """Paint ``frame`` on the pygame ``surface`` (of :func:`frame_size`)."""
    pygame = require_pygame()
    sc, cell = frame.scenario, _cell(frame.scenario)
    W, _ = surface.get_size()
    surface.fill(PAPER)
    x0, y0 = (W - sc.positions * cell) // 2, 56
    here = state_of(sc, frame.trail[-1])
    _text(pygame, surface, f"drive {frame.drive}    step {frame.step} of at most {frame.max_steps}    "
                           f"x = [p {here[0]}, lane {here[1]}, v {here[2]}]", (24, 16), 20, bold=True)

    def cell_rect(p, y, inset=0):  # lane 0 at the bottom: left (+y) is up on the screen, the road runs to the right
        return pygame.Rect(x0 + p * cell + inset, y0 + (sc.lanes - 1 - y) * cell + inset, cell - 2 * inset,
                           cell - 2 * inset)
    pygame.draw.rect(surface, ROAD, (x0, y0, sc.positions * cell, sc.lanes * cell))
    for y in range(sc.lanes + 1):
        pygame.draw.line(surface, LINE, (x0, y0 + y * cell), (x0 + sc.positions * cell, y0 + y * cell),
                         3 if y in (0, sc.lanes) else 1)
    for p in range(sc.positions + 1):
        pygame.draw.line(surface, LINE, (x0 + p * cell, y0), (x0 + p * cell, y0 + sc.lanes * cell), 1)
    for p in range(0, sc.positions, 1 if sc.positions <= 20 else 5):
        _text(pygame, surface, str(p), (x0 + p * cell + cell // 2, y0 + sc.lanes * cell + 4), 13, LINE, anchor="midtop")
    for y in range(sc.lanes):
        _text(pygame, surface, f"lane {y}", (x0 - 6, cell_rect(0, y).centery), 13, LINE, anchor="midright")
    for p, y in off_road_cells(sc):  # where a lane does not exist (SPEC 20): not road
        pygame.draw.rect(surface, OFF_ROAD, cell_rect(p, y))
    for gp, gy in sc.goal_cells():
        pygame.draw.rect(surface, GOAL, cell_rect(gp, gy, 2))
        _text(pygame, surface, "goal", cell_rect(gp, gy).center, max(10, min(15, cell // 4)), INK, True, "center")
    for op, oy in sc.obstacles:
        pygame.draw.rect(surface, OBSTACLE, cell_rect(op, oy, 3))
    for s in frame.trail[:-1]:
        p, y, _ = state_of(sc, s)
        pygame.draw.circle(surface, TRAIL, cell_rect(p, y).center, max(3, cell // 9))
    cars = [(p + frame.step * v, y, v) for p, y, v in sc.traffic] if frame.vehicles is None else frame.vehicles
    for q, y, v in cars:  # the other vehicles where they are at this step (SPEC 14; a simulator's, SPEC 15)
        if sc.on_road(q, y):
            _car(pygame, surface, cell_rect(q, y), VEHICLE, v)
    _car(pygame, surface, cell_rect(here[0], here[1]), CAR, here[2], "you")
    if frame.crash is not None:  # where she crashed: a red cross over the cell
        r = cell_rect(*frame.crash[0], 2)
        for a, b in ((r.topleft, r.bottomright), (r.topright, r.bottomleft)):
            pygame.draw.line(surface, BAD, a, b, max(3, cell // 8))
    below = y0 + sc.lanes * cell + 34
    if frame.picture is not None:  # the simulator's own picture of her car, below the grid
        below = _picture(pygame, surface, frame.picture, below - 10, W) + 24
    _panel(pygame, surface, frame, 24, below)


def _picture(pygame, surface, picture, top: int, width: int) -> int:
    """Blit the rgb ``picture`` scaled to fit ``PICTURE_HEIGHT`` and the width, centred; returns its bottom."""
    import numpy as np
    img = pygame.surfarray.make_surface(np.ascontiguousarray(np.asarray(picture, dtype=np.uint8).swapaxes(0, 1)))
    w, h = img.get_size()
    k = min((width - 48) / w, PICTURE_HEIGHT / h)
    img = pygame.transform.smoothscale(img, (max(1, int(w * k)), max(1, int(h * k))))
    rect = img.get_rect(midtop=(width // 2, top))
    surface.blit(img, rect)
    return rect.bottom


def _car(pygame, surface, rect, color, v, label=""):
    body = rect.inflate(-rect.w // 6, -rect.h // 3)
    pygame.draw.rect(surface, color, body, border_radius=max(2, rect.w // 10))
    speed = ">" * int(v) or "o"
    text = f"{label} {speed}" if label else speed
    size = max(10, min(16, rect.h // 4))
    if label and _font(pygame, size, True).size(text)[0] > body.w - 4:
        text = speed  # a narrow cell: her speed alone (her car is the blue one)
    _text(pygame, surface, text, body.center, size, PAPER, True, "center")


def _panel(pygame, surface, f: Frame, x, y):
    if f.announced is not None:
        _text(pygame, surface, f"Assistant: {ACTIONS[f.assistant]}", (x, y), 26, ACCENT, True)
        mix = sorted(((p, ACTIONS[i]) for i, p in enumerate(f.announced) if p > 5e-3), reverse=True)
        _text(pygame, surface, "announced: " + ", ".join(f"{n} {p:.2f}" for p, n in mix)
              + ("   (a mix, to learn about you)" if f.explored else "")
              + ("   (the meta model's plan: the guard)" if f.fallback else ""), (x, y + 34))
        wait = "press a key" + (f" (after {f.step_time:g} s: keep)" if f.step_time else "")
        _text(pygame, surface, f"Your move: {wait}. Your action and the assistant's add up: both move the car.",
              (x, y + 58))
    else:
        good = f.outcome == "goal"
        how = OUTCOMES.get(f.outcome, f.outcome)
        if f.crash is not None:
            (cp, cy), what = f.crash
            how = f"crashed into {what} at [{cp}, {cy}]"
        _text(pygame, surface, f"Drive {f.drive} {how} after {f.step} steps", (x, y), 26, GOOD if good else BAD, True)
        _text(pygame, surface, "press a key or close the window", (x, y + 34))
    if f.last is not None:
        a, b, timed_out = f.last
        now = state_of(f.scenario, f.trail[-1])
        _text(pygame, surface, f"Last step: assistant {ACTIONS[a]} + you {ACTIONS[b]}"
              + (" (no key in time)" if timed_out else "") + f"  ->  [{now[0]}, {now[1]}, {now[2]}]", (x, y + 82))
    for i, line in enumerate(f.notes):
        _text(pygame, surface, line, (x, y + 106 + 20 * i), 15, ACCENT)
    top = y + 134
    _text(pygame, surface, "keys", (x, top), 16, bold=True)
    for i, line in enumerate(legend()):
        _text(pygame, surface, line, (x, top + 22 + 19 * i), 15, mono=True)
    if f.coefficients is not None:
        cx = x + 300
        _text(pygame, surface, "her coefficients w: now, meta" + (", true" if f.true else ""), (cx, top), 16, bold=True)
        for i, name in enumerate(COEFFICIENTS):
            cols = [f.coefficients[i]] + ([f.meta[i]] if f.meta else []) + ([f.true[i]] if f.true else [])
            _text(pygame, surface, f"{name:<4}" + "".join(f"{v:8.2f}" for v in cols), (cx, top + 22 + 19 * i), 15,
                  mono=True)
    lx = x + 640
    _text(pygame, surface, "on the road", (lx, top), 16, bold=True)
    for i, (color, what) in enumerate(((CAR, "her car (> per speed)"), (VEHICLE, "another vehicle"),
                                       (OBSTACLE, "obstacle"), (GOAL, _goal_legend(f.scenario)),
                                       (TRAIL, "where she drove"))):
        pygame.draw.rect(surface, color, (lx, top + 25 + 19 * i, 14, 12))
        _text(pygame, surface, what, (lx + 22, top + 22 + 19 * i), 15)


def _goal_legend(scenario) -> str:
    entries = scenario.goal_entries()
    return "the goal (stop there)" if len(entries) == 1 and entries[0][2] == 0 else "the goal"


def render(frame: Frame):
    """``frame`` on a new Surface, without a display (a screenshot: ``pygame.image.save``)."""
    pygame = require_pygame()
    surface = pygame.Surface(frame_size(frame.scenario, frame.picture is not None))
    draw(surface, frame)
    return surface


class Window:
    """The display she drives in: :meth:`show` a frame, :meth:`wait_key` for her action."""

    def __init__(self, scenario: ScenarioConfig, title: str = "torchstack: drive with the assistant",
                 picture: bool = False):
        self.pygame = pygame = require_pygame()
        pygame.display.init()
        self.screen = pygame.display.set_mode(frame_size(scenario, picture))
        pygame.display.set_caption(title)

    def show(self, frame: Frame) -> None:
        draw(self.screen, frame)
        self.pygame.display.flip()
        self.pygame.event.clear(self.pygame.KEYDOWN)  # a key pressed before she saw this frame does not count

    def wait_key(self, timeout: float | None = None, any_key: bool = False):
        """Her next key: ``("key", action)``, ``("timeout", keep)`` after ``timeout`` seconds, or ``("quit", None)``
        (Esc, q or the window closed). Keys without an action are ignored (``any_key``: ``("key", None)``)."""
        for kind, a in self._keys(None if timeout is None else time.monotonic() + timeout):
            if kind == "quit" or a is not None or any_key:
                return kind, a
        return "timeout", KEEP

    def latest_key(self, until: float):
        """Her last key before the monotonic time ``until`` (a real-time step: the period runs out whatever she
        does): ``("key", action)``, ``("timeout", keep)`` where she pressed none, or ``("quit", None)`` at once."""
        got = None
        for kind, a in self._keys(until):
            if kind == "quit":
                return kind, a
            got = a if a is not None else got
        return ("key", got) if got is not None else ("timeout", KEEP)

    def _keys(self, end: float | None):
        """Her keys until the monotonic time ``end`` (None: for ever): ``("key", action or None)`` each, and
        ``("quit", None)`` for Esc, q or the window closed."""
        pygame = self.pygame
        while True:
            left = None if end is None else end - time.monotonic()
            if left is not None and left <= 0:
                return
            ev = pygame.event.wait(100 if left is None else max(1, min(100, int(left * 1000))))
            if ev.type == pygame.QUIT:
                yield "quit", None
            elif ev.type == pygame.KEYDOWN:
                name = pygame.key.name(ev.key)
                yield ("quit", None) if name in QUIT_KEYS else ("key", action_of_key(name))

    def pause(self, seconds: float) -> bool:
        """Keep the window alive for ``seconds`` (a scripted step); False if she closed it."""
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            for ev in self.pygame.event.get():
                if ev.type == self.pygame.QUIT:
                    return False
            time.sleep(min(0.02, max(0.0, end - time.monotonic())))
        return True

    def close(self) -> None:
        self.pygame.display.quit()
