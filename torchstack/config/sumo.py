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
from .scenario import LANE_CHANGES, ConfigError, check_fraction, check_positive_floats

SUMO_TRAFFIC = ("scenario", "flows")
"""Where SUMO's other cars come from: the scenario's traffic at constant speed, or SUMO's own flows (docs/sumo.md)."""
CAR_FOLLOWING = ("Krauss", "IDM")
"""SUMO's car-following models a driver of hers can have."""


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
    ttc_threshold: float = 3.0
    """SUMO's SSM device follows an encounter of the ego whose time to collision falls under this many seconds
    (``--device.ssm.thresholds``, SUMO's default); each drive records its smallest (``min_ttc``, docs/sumo.md)."""
    traffic: str = "scenario"
    """The other cars: ``scenario`` (its traffic, each at its constant speed in its lane) or ``flows`` (SUMO's own:
    ``flow_per_hour`` cars an hour entering at the road's start in random lanes, each driven by SUMO's
    car-following model, Krauss or IDM, and its lane-change model LC2013, its speed factor drawn per car; the
    scenario's traffic must then be empty)."""
    flow_per_hour: float = 900.0
    """``traffic = "flows"``: cars an hour entering the road, over all its lanes."""
    krauss_share: float = 0.5
    """``traffic = "flows"``: the share of the cars that follow with SUMO's Krauss model; the others with IDM."""
    speed_dev: float = 0.1
    """``traffic = "flows"``: the deviation of each car's speed factor (SUMO's ``speedDev``: a car drives at about
    factor times the road's limit, the factor drawn per car around 1)."""
    warmup: float = 30.0
    """``traffic = "flows"``: seconds SUMO's traffic drives before she enters at her start (cars within
    ``clear_cells`` of her start in her lane are taken off the road as she enters)."""
    clear_cells: int = 2
    """``traffic = "flows"``: the cells before and after her start in her lane that are cleared as she enters."""
    own_model: str = "Krauss"
    """SUMO's own driver of her car (the scheme ``sumo``; her wish in :mod:`torchstack.worlds.sumo_drivers`): its
    car-following model, ``Krauss`` or ``IDM`` (lane changes: LC2013), at SUMO's default parameters."""
    own_speed_factor: float = 1.0
    """SUMO's own driver of her car: its speed factor (it drives at about this times the road's limit)."""
    own_sigma: float = 0.5
    """SUMO's own driver of her car: its imperfection (Krauss's ``sigma``, SUMO's default 0.5; drawn from the drive's
    seed); 0: it drives as its model says, exactly."""
    lane_change: str = "swept_own"
    """The game's lane-change rule the assistant plans with in SUMO (``scenario.lane_change``'s values): by default
    highway-env's swept rule with an obstacle in its own lane up to p' at every speed, as measured in SUMO
    (``experiments/sumo_swept.py``)."""

    @property
    def steps_per_second(self) -> int:
        """SUMO steps in one game step of one second."""
        return int(round(1.0 / self.step_length))

    def validate(self) -> "SumoConfig":
        check_positive_floats("sumo", self, ("cell_m", "step_length", "lane_change_duration", "vehicle_length",
                                          "ttc_threshold"))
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
        check_choice("sumo.traffic", self.traffic, SUMO_TRAFFIC)
        check_choice("sumo.own_model", self.own_model, CAR_FOLLOWING)
        check_positive_floats("sumo", self, ("flow_per_hour", "warmup", "own_speed_factor"))
        check_fraction("sumo.krauss_share", self.krauss_share, "a share")
        check_fraction("sumo.own_sigma", self.own_sigma, "an imperfection")
        check_fraction("sumo.speed_dev", self.speed_dev, "a deviation", below_one=True)
        if isinstance(self.clear_cells, bool) or not isinstance(self.clear_cells, int) or self.clear_cells < 0:
            raise ConfigError(f"sumo.clear_cells: expected a whole number of cells >= 0, got {self.clear_cells!r}")
        return self
