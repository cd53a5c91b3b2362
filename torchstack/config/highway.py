"""The ``[highway]`` table: how a scenario becomes a highway-env road (SPEC 15; ``--sim highway``).

A cell is ``cell_m`` metres long and a lane 4 m wide (highway-env's); velocity index v is the target
speed v * cell_m per policy step of one second (``simulation_frequency`` simulation steps each); the
ego car tracks its target speed with time constant ``tau_acc`` (highway-env's own cars: 0.6 s, under
which a car that accelerates lags half a cell behind the game per speed index). The assistant plans
on the abstraction of each highway-env state with the game's dynamics under ``lane_change``
(``swept`` by default: a lane change in a simulator sweeps both lanes, SPEC 15).
"""
from __future__ import annotations

from dataclasses import dataclass

from .options import check_choice
from .scenario import LANE_CHANGES, ConfigError, check_positive_floats, check_positive_ints

HIGHWAY_TRAFFIC = ("scenario", "idm")
"""Where highway-env's other cars come from: the scenario's traffic at constant speed, or highway-env's own
IDM/MOBIL cars (``idm_count`` of them, placed by highway-env at ``idm_density``)."""

HIGHWAY_TASKS = ("scenario", "exit", "merge")
"""The road highway-env drives: the one the scenario makes, or highway-env's own ``exit-v0`` or ``merge-v0`` with its
cars and resets (its road read into the game's, which the config must be: ``configs/exit.toml``, ``merge.toml``)."""


@dataclass(frozen=True)
class HighwayConfig:
    """The road a scenario makes in highway-env (SPEC 15)."""

    cell_m: float = 5.0
    """The length of a cell in metres."""
    simulation_frequency: int = 15
    """Simulation steps per second (one policy step is one second)."""
    tau_acc: float = 0.1
    """The ego car's speed controller time constant in seconds (highway-env's ControlledVehicle: 0.6)."""
    vehicle_length: float = 4.0
    """Every car's length in metres (highway-env's: 5.0, a whole cell, so that cars in adjacent cells touch)."""
    lane_change: str = "swept"
    """The game's lane-change rule the assistant plans with in the simulator (``scenario.lane_change``'s values)."""
    traffic: str = "scenario"
    """The other cars: ``scenario`` (its traffic, at constant speed) or ``idm`` (highway-env's IDM/MOBIL cars
    instead, which brake, follow and change lanes; the assistant predicts them from their current speeds)."""
    idm_count: int = 4
    """``traffic = "idm"``: how many cars highway-env places (one behind the other ahead of the ego, as its
    ``create_random`` does; a car placed on an obstacle, the goal or beyond the road is left out)."""
    idm_density: float = 1.0
    """``traffic = "idm"``: highway-env's vehicles density (the spacing between them is divided by it)."""
    task: str = "scenario"
    """The road and cars (``--task``): ``scenario`` (the road the scenario makes, its traffic as ``traffic`` says) or
    highway-env's own task ``exit`` (exit-v0) or ``merge`` (merge-v0): its road, its cars, its resets (each seed its
    own start and traffic), the game's road read from its lane graph (:mod:`torchstack.drive.envs.highway_tasks`)."""

    def validate(self) -> "HighwayConfig":
        check_positive_floats("highway", self, ("cell_m", "tau_acc", "vehicle_length"))
        check_positive_ints("highway", self, ("simulation_frequency", "idm_count"))
        check_positive_floats("highway", self, ("idm_density",))
        if self.vehicle_length > self.cell_m:
            raise ConfigError(f"highway.vehicle_length {self.vehicle_length:g} m: longer than a cell "
                              f"(highway.cell_m {self.cell_m:g} m)")
        check_choice("highway.lane_change", self.lane_change, LANE_CHANGES)
        check_choice("highway.traffic", self.traffic, HIGHWAY_TRAFFIC)
        check_choice("highway.task", self.task, HIGHWAY_TASKS)
        return self
