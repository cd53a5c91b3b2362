"""The game itself: the scenario's tables, the feedback Stackelberg equilibrium DP, the leader subproblem's solver,
traffic, the keep-viable set and the shield, and the DP's sharding over processes."""
# what the game offers: the FSE DP and the leader subproblem (the tables: torchstack.game.scenario)
from .fse import (
    FSE,
    apply_arrival,
    composite,
    driver_best_response,
    driver_value,
    follower_stage,
    fse_dp,
    quantal_response,
    response_logits,
)
from .grid import default_resolution
from .solver import (
    LeaderSolverOptions,
    leader_derivatives,
    leader_objective,
    project_simplex,
    refine_candidates,
    solve_leader,
)

__all__ = [
    "FSE", "apply_arrival", "composite", "driver_best_response", "driver_value", "follower_stage", "fse_dp",
    "quantal_response", "response_logits", "LeaderSolverOptions", "default_resolution", "leader_derivatives",
    "leader_objective", "project_simplex", "refine_candidates", "solve_leader",
]
