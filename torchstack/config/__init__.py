"""Typed configuration: the scenario, the run options, and loading them from files and ``--set``.

A leaf of the package: it imports nothing else of torchstack, and every layer reads it.
"""
from .goal import GoalRanges, goal_plain, goal_text
from .highway import HighwayConfig
from .layouts import LayoutsConfig
from .loading import SECTIONS, Config, config_from_dict, config_from_json_dict, load_config
from .options import (
    EXPLORATION,
    GRID_PRECISIONS,
    MODELS,
    SHIELDS,
    SOLVER_KERNELS,
    TERMINAL_VALUES,
    AdaptConfig,
    OnlineConfig,
    PlanConfig,
    SolverConfig,
    TrainConfig,
    step_limit,
    terminal_stages,
)
from .scenario import (
    ACCEL,
    ACTIONS,
    CRASH_COSTS,
    DECEL,
    KEEP,
    LEFT,
    RIGHT,
    STOP,
    ConfigError,
    Costs,
    DriverType,
    ScenarioConfig,
    load_utility_file,
    torch_load_quietly,
)
from .sumo import SumoConfig

__all__ = [
    "ACCEL", "ACTIONS", "DECEL", "KEEP", "LEFT", "RIGHT", "STOP", "CRASH_COSTS", "EXPLORATION", "GRID_PRECISIONS",
    "SOLVER_KERNELS", "MODELS", "SHIELDS", "TERMINAL_VALUES",
    "SECTIONS", "AdaptConfig", "Config", "GoalRanges", "HighwayConfig", "LayoutsConfig", "ConfigError", "Costs",
    "DriverType", "OnlineConfig", "PlanConfig", "ScenarioConfig", "SolverConfig", "SumoConfig", "TrainConfig",
    "config_from_dict", "config_from_json_dict", "load_config",
    "goal_plain", "goal_text", "load_utility_file", "torch_load_quietly", "step_limit", "terminal_stages",
]
