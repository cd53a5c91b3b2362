"""The game's own road as the world (SPEC 2, 14): the grid, still or among the scenario's traffic.

Its next state is the game's prediction f(x, a, b) (``next_state``), a crash is an obstacle cell (SPEC 2,
step 1) or a move that meets a vehicle (SPEC 14), the goal is the game's, and the vehicles of episode step
k are where SPEC 14 puts them; what a plan made at step k sees is the road's stage tables of step k.
"""
from __future__ import annotations

from ..config import Config
from ..game.layouts import Road
from ..game.scenario import Tables, build_tables, state_of
from .base import Outcome, World


class GridWorld(World):
    """The grid of ``config``'s scenario (with its traffic, if any). ``tables`` / ``road``: the ones to share
    (an assistant's; default: built here on ``device``)."""

    name = "grid"
    exact = True

    def __init__(self, config: Config, device="cpu", tables: Tables | None = None, road: Road | None = None):
        super().__init__()
        self.config = config
        self.tables = tables if tables is not None else build_tables(config.scenario).to(device)
        self.road = road if road is not None else Road(self.tables)
        self._figure = None

    @property
    def crash_ends(self) -> bool:
        return self.road.has_traffic

    def vehicles(self) -> tuple:
        sc = self.tables.config
        return tuple((p + self.step_index * v, y, v) for p, y,
                     v in sc.traffic if p + self.step_index * v <= sc.lane_extent(y)[1])

    def reset(self, start: int, seed: int = 0, autopilot: bool = False, frames: bool = False,
              limit: int | None = None) -> int:
        if autopilot:
            raise ValueError("the grid has no driver of its own")
        self._begin(start)
        return self.x

    def step(self, a: int, b: int) -> Outcome:
        t, x = self.tables, self.x
        x2 = int(t.next_state[x, a, b])
        st = self.road.stages(self.key)
        hit = st is not None and bool(st.collide[0, x, a, b])
        crashed = x2 in t.crash_states or hit
        crash = None
        if crashed:
            p, y, _ = state_of(t.config, x2)
            crash = ((p, y), "an obstacle" if x2 in t.crash_states else "a vehicle")
        return self._moved(Outcome(x2, x2, bool(t.goal_mask[x2]), crashed, crash=crash))

    def frame(self):
        from ..drive.render import new_figure, render_frame
        if self._figure is None:
            self._figure = new_figure(self.tables.config)
        return render_frame(self._figure, self.tables.config, self.trail, self.step_index, None)

    def close(self) -> None:
        if self._figure is not None:
            import matplotlib.pyplot as plt
            plt.close(self._figure)
            self._figure = None
