"""Planning (SPEC 8, paper Alg. 4): the planner's announcement and her answer, the drives it makes, where
drives start, and the guarded choice between the meta and the adapted plan."""
from .choice import guarded_plan
from .drives import (
    DRIVERS,
    STOCHASTIC,
    Autopilot,
    Drive,
    Episode,
    PlanAssistant,
    Turn,
    drive,
    forced,
    pick,
    run_episode,
    run_traffic_episode,
    simulated_answer,
    unforced,
)
from .plans import (
    Plan,
    Planner,
    Plans,
    XSet,
    continuation,
    make_plan,
    plan_of,
    planner_of,
    planner_terminal,
    progresses,
    reachable,
    reaches,
    traffic_plan,
    traffic_planner,
    true_continuation,
)
from .starts import PAPER_FORCED, PAPER_STARTS, SCHEMES, forced_deviations, is_paper_layout, start_of, start_states

__all__ = [
    "guarded_plan", "DRIVERS", "STOCHASTIC", "Autopilot", "Drive", "Episode", "PlanAssistant", "Turn", "drive",
    "forced", "pick", "run_episode", "run_traffic_episode", "simulated_answer", "unforced", "Plan", "Planner", "Plans",
    "XSet", "planner_of", "continuation", "make_plan", "plan_of", "planner_terminal", "progresses", "reachable",
    "reaches", "traffic_plan", "traffic_planner", "true_continuation", "PAPER_FORCED", "PAPER_STARTS", "SCHEMES",
    "forced_deviations", "is_paper_layout", "start_of", "start_states",
]
