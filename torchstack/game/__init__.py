"""The game itself: the scenario's tables, the feedback Stackelberg equilibrium DP, the leader subproblem's solver, and the DP's sharding over processes."""
# The FSE's names, also the old module path ``torchstack.game`` (now ``torchstack.game.fse``), kept for one release.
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
from .solver import (
    LeaderSolverOptions,
    default_resolution,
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
