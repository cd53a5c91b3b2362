"""torchstack: Stackelberg meta-learning for shared-control assistive driving."""
__version__ = "0.1.0"

from .config import (
    ACTIONS,
    AdaptConfig,
    Config,
    ConfigError,
    Costs,
    DriverType,
    PlanConfig,
    ScenarioConfig,
    TrainConfig,
    load_config,
)
from .game.fse import FSE, driver_best_response, driver_value, fse_dp, quantal_response
from .game.scenario import Tables, action_name, build_tables, state_index, state_of
from .game.solver import LeaderSolverOptions, solve_leader

__all__ = [
    "ACTIONS", "AdaptConfig", "Config", "ConfigError", "Costs", "DriverType", "PlanConfig", "ScenarioConfig",
    "TrainConfig", "load_config", "Tables", "action_name", "build_tables", "state_index", "state_of", "FSE",
    "LeaderSolverOptions", "driver_best_response", "driver_value", "fse_dp", "quantal_response", "solve_leader",
]
