"""Her six actions as keys (SPEC 16): the keyboard's bindings, the legend shown on screen, and key
files (one action a line, named as in SPEC 1) for scripted drives. Pure: no pygame, no file reading."""
from __future__ import annotations

from ...config import ACCEL, ACTIONS, DECEL, KEEP, LEFT, RIGHT, STOP

BINDINGS = (("up", ACCEL), ("down", DECEL), ("left", LEFT), ("right", RIGHT), ("space", KEEP), ("s", STOP))
"""``(pygame key name, action)``: the arrows steer as on a road drawn from left to right (left is +y, up
on the screen; SPEC 2), space keeps, ``s`` stops."""

QUIT_KEYS = ("escape", "q")
"""Keys that end the drive where it is (her rows so far are kept)."""


def legend() -> list[str]:
    """The key legend, one line per action, as the window shows it."""
    shown = {"up": "Up", "down": "Down", "left": "Left", "right": "Right", "space": "Space", "s": "S"}
    return [f"{shown[key]:<5}  {ACTIONS[a]}" for key, a in BINDINGS] + ["Esc    end the drive"]


def action_of_key(name: str) -> int | None:
    """The action bound to a key (pygame's ``key.name``), or None."""
    for key, a in BINDINGS:
        if key == name:
            return a
    return None


class KeyFileError(ValueError):
    """A key file that cannot be read as actions; the message names the line."""


def parse_keys(text: str, source: str = "key file") -> list[int]:
    """The actions of a key file: one action a line, named as in SPEC 1 (``keep``, ``accelerate``,
    ``decelerate``, ``left``, ``right``, ``stop``; any case); blank lines and ``#`` comments (whole
    lines or after an action) are skipped. A bad name raises :class:`KeyFileError` with its line number."""
    actions = []
    for n, line in enumerate(text.splitlines(), start=1):
        name = line.split("#", 1)[0].strip().lower()
        if not name:
            continue
        if name not in ACTIONS:
            raise KeyFileError(f"{source} line {n}: {name!r} is not an action (expected one of {', '.join(ACTIONS)})")
        actions.append(ACTIONS.index(name))
    if not actions:
        raise KeyFileError(f"{source} holds no action (one a line: {', '.join(ACTIONS)})")
    return actions


def format_keys(actions) -> str:
    """A key file of ``actions`` (what :func:`parse_keys` reads back)."""
    return "".join(ACTIONS[int(a)] + "\n" for a in actions)
