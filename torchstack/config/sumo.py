"""The ``[sumo]`` table: how a scenario becomes an Eclipse SUMO road (SPEC 21; ``--sim sumo``).

A cell is ``cell_m`` metres long (lanes are SUMO's 3.2 m); velocity index v is the speed v * cell_m m/s, held
for one game step of one second, which is ``1 / step_length`` SUMO steps. The ego changes lane in
``lane_change_duration`` seconds (SUMO's ``--lanechange.duration``: a continuous lane change, not a jump); every
car is ``vehicle_length`` metres long. The assistant plans on the abstraction of each SUMO state with the game's
dynamics under ``lane_change`` (``swept_own`` by default: a lane change in SUMO sweeps both lanes, its own up to
the next cell at every speed, SPEC 15 and 21).
"""
from __future__ import annotations

from dataclasses import dataclass

from .options import check_choice
from .scenario import LANE_CHANGES, ConfigError, check_positive_floats


@dataclass(frozen=True)
class SumoConfig:
    """The road a scenario makes in SUMO (SPEC 21)."""

    cell_m: float = 5.0
    """The length of a cell in metres."""
    step_length: float = 0.1
    """SUMO's step in seconds (``--step-length``); one game step of one second is ``1 / step_length`` of them."""
    lane_change_duration: float = 1.0
    """How long the ego's lane change takes in seconds (SUMO's ``--lanechange.duration``). At 1 s (one game step)
    a change ends within the step it was asked in, as the game's does; longer, the car is still on its old lane's
    side when the next step starts, and SUMO ignores a new change until the first is done (docs/sumo.md)."""
    vehicle_length: float = 4.0
    """Every car's length in metres (the ego, the obstacles, the traffic; SUMO's default is 5, a whole cell)."""
    lane_change: str = "swept_own"
    """The game's lane-change rule the assistant plans with in SUMO (``scenario.lane_change``'s values): by default
    highway-env's swept rule with an obstacle in its own lane up to p' at every speed, as measured in SUMO
    (``experiments/sumo_swept.py``)."""

    @property
    def steps_per_second(self) -> int:
        """SUMO steps in one game step of one second."""
        return int(round(1.0 / self.step_length))

    def validate(self) -> "SumoConfig":
        check_positive_floats("sumo", self, ("cell_m", "step_length", "lane_change_duration", "vehicle_length"))
        if self.step_length > 1 or abs(self.steps_per_second * self.step_length - 1) > 1e-9:
            raise ConfigError(f"sumo.step_length {self.step_length:g} s: one game step (1 s) must be a whole number "
                              "of SUMO steps (0.1, 0.05, 0.5, ...)")
        if self.lane_change_duration < self.step_length:
            raise ConfigError(f"sumo.lane_change_duration {self.lane_change_duration:g} s: shorter than a SUMO step "
                              f"(sumo.step_length {self.step_length:g} s)")
        if self.vehicle_length > self.cell_m:
            raise ConfigError(f"sumo.vehicle_length {self.vehicle_length:g} m: longer than a cell "
                              f"(sumo.cell_m {self.cell_m:g} m)")
        check_choice("sumo.lane_change", self.lane_change, LANE_CHANGES)
        return self
