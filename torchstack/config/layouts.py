"""The ``[layouts]`` table: the roads the training trees are drawn on (SPEC 14, "Layouts").

The driver is the same person on every road; the layout (static obstacles and traffic) is not. By
default every tree is drawn on the scenario's own layout, without its vehicles (the paper's data; a
structured model sees the vehicles with the same w when it plans). With ``count`` > 0 the trees are drawn
on ``count`` random layouts instead (``torchstack.game.layouts``), so that a structured model's
coefficients w are meta-trained on many roads and used on one it never saw. ``trees_among_traffic``
draws them among the layout's vehicles, each from a start step drawn from 0..``start_steps``-1
(docs/results.md, "Layouts never seen", measures both).
"""
from __future__ import annotations

from dataclasses import dataclass

from .scenario import ConfigError


@dataclass(frozen=True)
class LayoutsConfig:
    """Random training layouts (SPEC 14). Ranges are ``[lo, hi]``, both included."""

    count: int = 0
    """Random layouts the trees are drawn on (each tree on one, uniformly); 0: the scenario's own."""
    obstacles: tuple = (2, 4)
    """How many static obstacles a layout has, ``[lo, hi]``."""
    vehicles: tuple = (0, 0)
    """How many vehicles (traffic) a layout has, ``[lo, hi]``."""
    speeds: tuple = (0, 1)
    """The speeds a vehicle is drawn from (cells per step, each >= 0)."""
    trees_among_traffic: bool = False
    """Draw the trees among the layout's vehicles (her per-stage answers; a branch ends at a collision);
    False (the default, measured better): on the layout's road without them."""
    start_steps: int = 1
    """With ``trees_among_traffic``: each tree starts at an episode step drawn from 0..start_steps-1."""
    seed: int = 0
    """Seed of the layouts (the trees have the scenario's seed)."""

    @property
    def active(self) -> bool:
        """Trees are drawn somewhere else than on the scenario's own still road at step 0."""
        return self.count > 0 or self.trees_among_traffic

    def validate(self) -> "LayoutsConfig":
        def is_int(v):
            return isinstance(v, int) and not isinstance(v, bool)
        for name in ("count", "seed"):
            if not is_int(getattr(self, name)) or getattr(self, name) < 0:
                raise ConfigError(f"layouts.{name}: expected an integer >= 0, got {getattr(self, name)!r}")
        if not is_int(self.start_steps) or self.start_steps < 1:
            raise ConfigError(f"layouts.start_steps: expected a positive integer, got {self.start_steps!r}")
        for name in ("obstacles", "vehicles"):
            r = getattr(self, name)
            if len(r) != 2 or not all(is_int(v) and v >= 0 for v in r) or r[0] > r[1]:
                raise ConfigError(f"layouts.{name}: expected [lo, hi], integers with 0 <= lo <= hi, got {list(r)}")
        if self.start_steps > 1 and not self.trees_among_traffic:
            raise ConfigError("layouts.start_steps: more than one start step needs layouts.trees_among_traffic = true "
                              "(without the vehicles every step is the same)")
        if not self.speeds or not all(is_int(v) and v >= 0 for v in self.speeds):
            raise ConfigError(f"layouts.speeds: expected a non-empty list of integers >= 0, got {list(self.speeds)}")
        return self
