"""Drawing the road and a drive on it (matplotlib, Agg): the panels of the figures, the env's frames
and its text rendering. Views of a state, never a second copy of the dynamics."""
from __future__ import annotations

import numpy as np

from ..config import ACTIONS, ScenarioConfig
from ..game.scenario import state_of

OFF_ROAD = "off road"
"""The label of the patches over the cells where a lane does not exist (``lane_extents``, SPEC 20)."""


def draw_road(ax, scenario):
    """The road of ``scenario`` on matplotlib axes: lanes, the cells where a lane does not exist (hatched, off
    the road), obstacles, the goal (a star on each of its cells)."""
    import matplotlib.pyplot as plt
    P, L = scenario.positions, scenario.lanes
    for y in range(L + 1):
        ax.axhline(y - 0.5, color="0.6", lw=1, ls="-" if y in (0, L) else "--")
    for p, y in off_road_cells(scenario):
        ax.add_patch(plt.Rectangle((p - 0.5, y - 0.5), 1.0, 1.0, facecolor="#cfe3c3", edgecolor="0.55", hatch="//",
                                   lw=0, zorder=4, label=OFF_ROAD))
    for op, oy in scenario.obstacles:
        ax.add_patch(plt.Rectangle((op - 0.45, oy - 0.45), 0.9, 0.9, color="0.25"))
    cells = scenario.goal_cells()
    ax.plot([p for p, _ in cells], [y for _, y in cells], ls="", marker="*", ms=18 if len(cells) == 1 else 14,
            color="gold", mec="k", zorder=5)
    ax.set_xlim(-0.6, P - 0.4)
    ax.set_ylim(-0.6, L - 0.4)
    ax.set_xticks(range(P))
    ax.set_yticks(range(L))
    ax.set_xlabel("position p")
    ax.set_ylabel("lane y")
    ax.set_aspect("equal")


def off_road_cells(scenario) -> list:
    """The cells [p, y] inside the road's edges where lane y does not exist (``lane_extents``): not road."""
    return [(p, y) for y in range(scenario.lanes) for p in range(scenario.positions) if not scenario.on_road(p, y)]


def speed_label(v: int) -> str:
    """The label of a car or vehicle box: ``o`` standing, one ``>`` per cell a step up to 3, beyond that the
    number (``5>``), which still fits the box."""
    v = int(v)
    return "o" if v == 0 else ">" * v if v <= 3 else f"{v}>"


def draw_vehicles(ax, scenario, step: int):
    """The other vehicles (SPEC 14) where they are at episode ``step``: red boxes with their speed."""
    import matplotlib.pyplot as plt
    for p, y, v in scenario.traffic:
        q = p + step * v
        if q <= scenario.lane_extent(y)[1]:  # past its lane's end it has left the road
            ax.add_patch(plt.Rectangle((q - 0.35, y - 0.22), 0.7, 0.44, color="tab:red", zorder=6))
            ax.annotate(speed_label(v), (q, y), ha="center", va="center", color="white", fontsize=8, zorder=7)


CRASH = "crash"
"""The label of the crash marker on an axes (what a test, or a legend, finds it by)."""


def draw_crash(ax, crash) -> None:
    """Where a drive crashed and into what (``crash``: ``((p, y), what)``, an episode's): a red burst on the cell,
    and the words."""
    if crash is None:
        return
    (p, y), what = crash
    ax.plot([p], [y], marker="X", ms=20, color="red", mec="black", mew=1.2, zorder=9, label=CRASH)
    ax.annotate(f"crashed into {what}", (p, y), xytext=(0, 17), textcoords="offset points", ha="center",
                va="bottom", fontsize=8, color="red", fontweight="bold", zorder=9)


def render_text(scenario: ScenarioConfig, trail: list, step: int, last) -> str:
    """A text road: one line per lane (the top lane first), ``#`` obstacles, ``V`` the other vehicles
    where they are at ``step``, ``G`` the goal's cells, ``*`` cells driven through, ``~`` cells where the lane
    does not exist (off the road), the car as its velocity ``0``/``1``/``2`` (``X`` in an obstacle or a vehicle)."""
    obstacles = set(map(tuple, scenario.obstacles))
    cars = {(q + step * w, lane) for q, lane, w in scenario.traffic}
    goal, off = set(scenario.goal_cells()), set(off_road_cells(scenario))
    p, y, v = state_of(scenario, trail[-1]) if trail else (None, None, None)
    seen = {state_of(scenario, s)[:2] for s in trail[:-1]}
    lines = []
    for lane in reversed(range(scenario.lanes)):
        row = []
        for pos in range(scenario.positions):
            if (pos, lane) == (p, y):
                row.append("X" if (pos, lane) in obstacles | cars else str(v))
            elif (pos, lane) in obstacles:
                row.append("#")
            elif (pos, lane) in cars:
                row.append("V")
            elif (pos, lane) in off:
                row.append("~")
            elif (pos, lane) in goal:
                row.append("G")
            else:
                row.append("*" if (pos, lane) in seen else ".")
        lines.append(f"{lane} |{' '.join(row)}|")
    head = f"step {step}: x = [{p}, {y}, {v}]"
    if last is not None:
        a, b, r = last
        head += f", assistant {ACTIONS[a]}, driver {ACTIONS[b]}, reward {r:.3f}"
    return head + "\n" + "\n".join(lines) + "\n"


def new_figure(scenario: ScenarioConfig):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    dpi = 80
    w = 2 * round((0.75 * scenario.positions + 1.5) * dpi / 2)  # even sizes, as video codecs want
    h = 2 * round((0.75 * scenario.lanes * 0.85 + 1.3) * dpi / 2)
    return plt.figure(figsize=(w / dpi, h / dpi), dpi=dpi)


def render_frame(fig, scenario: ScenarioConfig, trail: list, step: int, last) -> np.ndarray:
    """``[H, W, 3]`` uint8: the road (:func:`draw_road`) with the drive so far and the car."""
    import matplotlib.pyplot as plt
    fig.clf()
    ax = fig.add_subplot(1, 1, 1)
    draw_road(ax, scenario)
    draw_vehicles(ax, scenario, step)
    if trail:
        pts = np.array([state_of(scenario, s) for s in trail])
        ax.plot(pts[:, 0], pts[:, 1], "-", color="tab:blue", lw=2, alpha=0.5)
        p, y, v = pts[-1]
        ax.add_patch(plt.Rectangle((p - 0.35, y - 0.22), 0.7, 0.44, color="tab:blue", zorder=6))
        ax.annotate(speed_label(v), (p, y), ha="center", va="center", color="white", fontsize=9,
                    fontweight="bold", zorder=7)
    title = f"step {step}"
    if last is not None:
        a, b, r = last
        title += f": assistant {ACTIONS[a]}, driver {ACTIONS[b]}, reward {r:.2f}"
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.canvas.draw()
    return np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
