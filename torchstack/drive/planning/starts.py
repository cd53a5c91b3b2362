"""Where drives start, and the paper's cases (SPEC 8-9): the schemes, each type's start state, the paper's
forced deviations, and every state a drive may start from."""
from __future__ import annotations

from ...config import ScenarioConfig
from ...game.scenario import Tables

SCHEMES = ("adapted", "meta", "driver-only", "oracle", "scratch", "identifiable")
"""adapted: the adapted utility; meta: the meta utility; driver-only: the planner announces and
plays keep; oracle: the true utility; scratch: adapted from an uninformed (zero) utility;
identifiable: her true utility with its per-(x, a) row means (which no data identify, SPEC 10)
replaced by the adapted model's, the best that her choices can teach (issue 17)."""

PAPER_STARTS = {0: (0, 0, 0), 1: (0, 1, 0), 2: (0, 0, 0), 3: (0, 1, 0), 4: (0, 1, 0)}
"""Start state of each type in the paper's Fig. 3 (0-based type -> [p, y, v]; SPEC 9)."""

PAPER_FORCED = {2: [((3, 2, 2), 2), ((6, 0, 2), 3)], 4: [((2, 1, 2), 2)]}
"""The paper's forced deviations (SPEC 8): type 3 decelerates at [3,2,2] and turns left at
[6,0,2]; type 5 decelerates at [2,1,2]. 0-based type -> [(state, action)]."""


def is_paper_layout(scenario: ScenarioConfig) -> bool:
    """True where the road, obstacles, goal and the number of types are the paper's, so that its
    start states and forced deviations (:data:`PAPER_STARTS`, :data:`PAPER_FORCED`) mean something."""
    paper = ScenarioConfig()
    return all(getattr(scenario, k) == getattr(paper, k)
               for k in ("positions", "lanes", "velocities", "goal", "lane_extents")) \
        and set(map(tuple, scenario.obstacles)) == set(map(tuple, paper.obstacles)) \
        and scenario.num_types == paper.num_types


def start_of(scenario: ScenarioConfig, k: int):
    """The start state [p, y, v] of 0-based type ``k``: her ``start`` in the config, else her start in
    the paper (paper layout only), else None."""
    own = scenario.driver_types[k].start
    if own is not None:
        return tuple(own)
    return PAPER_STARTS.get(k) if is_paper_layout(scenario) else None


def forced_deviations(scenario: ScenarioConfig) -> dict:
    """The paper's forced deviations where they apply (the paper's layout), else none."""
    return PAPER_FORCED if is_paper_layout(scenario) else {}


def start_states(tables: Tables) -> list[int]:
    """Every flat state a drive may start from: on the road, off the obstacles and not in the goal
    (``evaluate.py --starts all``)."""
    free = tables.road_mask() & ~tables.obstacle_mask() & ~tables.goal_mask
    return free.nonzero().flatten().tolist()
