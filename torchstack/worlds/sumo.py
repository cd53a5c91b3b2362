"""Eclipse SUMO as the world (SPEC 21): the assistant plans on the abstraction of each SUMO state.

Optional: ``pip install -e '.[sumo]'`` (``eclipse-sumo``, ``libsumo``, ``traci``, ``sumolib``, one pinned version);
only this module and the files it writes (:mod:`torchstack.worlds.sumo_files`) import SUMO, and the registry imports
it only when the world is made.

**The road and each drive's vehicles** are files written by :mod:`torchstack.worlds.sumo_files` (the network once a
world, the routes at every reset) into a temporary folder that goes with the world, never the user's tree.

**The ego**, at each game step of one second (``1 / sumo.step_length`` SUMO steps): both players' actions
combined as SPEC 2 combines them (:func:`~torchstack.game.swept.combined_targets`: dy and dv added, a stop if
either stops, at most one lane per cell it moves) into a target lane and speed. The speed is set once, with
speedMode 0 (no safe speed, no acceleration limit: SUMO does not brake for her, so a crash can happen and is seen),
so that the car covers v' cells in the step. A lane change is asked of SUMO with changeLane, one SUMO step at a
time: SUMO changes one lane at a time, each a continuous change (``--lanechange.duration``), and the ego's lateral
speed (setMaxSpeedLat) makes the whole change, one lane or two at speed 2, take ``sumo.lane_change_duration``
seconds; the second lane of two is asked when the first is done. The ego's laneChangeMode (256) lets SUMO change
no lane on its own and makes it refuse a requested change into a car (no gap: overlapping when asked): that step's
outcome is ``refused`` and the ego drives on in the lane it is in. A change the game refuses (standing still: SUMO
would let a standing car drive sideways) is never asked of SUMO. A collision of the ego
(``simulation.getCollisions()``, every SUMO step) ends the step at once, and the drive: the state is where the ego
touched what it hit, at the speed it hit it (its centre a car length short of an obstacle ahead: one cell short of
the game's crash cell, a ``position`` mismatch), and the outcome's ``crash`` names the obstacle's cell or the car's.

**SUMO's own traffic** (``sumo.traffic = "flows"``, :func:`~torchstack.worlds.sumo_files.write_routes`) drives for
``sumo.warmup`` seconds before her car enters; the cars within ``sumo.clear_cells`` of her start in her lane are taken
off the road then. They brake for her, follow and change lanes as SUMO's models say; the assistant sees them as it
sees any car (below).

**SUMO's own driver of her car** (``reset(autopilot=True)``, the scheme ``sumo``): her car is a SUMO vehicle with
``sumo.own_model`` (Krauss by default) and LC2013 at SUMO's default parameters, driven by SUMO alone; each step's
outcome names the action pair that SPEC 2 combines into its change of lane and speed
(:func:`~torchstack.worlds.base.pair_of`; ``unmatched`` where none does). It does not know the goal, as
highway-env's IDM car does not.

**The time to collision**: SUMO's SSM device on her car (``--device.ssm``, TTC, followed below
``sumo.ttc_threshold`` s, its file in the world's folder) is read at every SUMO step; an outcome's ``ttc`` is the
step's smallest (0 at a crash, ``inf`` where she was on no collision course), a drive's ``min_ttc`` the smallest of
its steps.

**The abstraction** of a SUMO state (as highway-env's, SPEC 15): p = the cell of the ego's centre (clipped to the
road), y = its lane (SUMO's lane index: the lane its centre is in), v = the nearest speed index; every other car
on the road (the obstacles are the game's own) a traffic entry [p, y, v] from its cell and current speed, which
the assistant predicts at that speed (:class:`~torchstack.game.layouts.ObservedRoad`); where no car but hers drives,
the road is the game's still one. Per step the outcome keeps the abstraction's mismatch with the game's
prediction by cause (:func:`~torchstack.worlds.base.mismatch_causes`).

**libsumo** (SUMO in this process, no socket) runs the simulation: one simulation per process, and a second start
silently replaces the first. So a world closes its simulation (:meth:`SumoWorld.close`) at every reset, a reset of
another world closes this one's, and this one's next step then says so instead of stepping the other's. Several
SUMO worlds at once need several processes (as ``torchrun`` gives each rank its own). Measured here (docs/sumo.md):
libsumo steps a 10-vehicle scene, reading every vehicle, about 50,000 times a second and starts in under 10 ms;
traci (a SUMO process over a socket) about 360 times a second, starting in about a second.
"""
from __future__ import annotations

import dataclasses
import math
import os
import shutil
import tempfile
import weakref

try:
    import libsumo
    import sumolib  # noqa: F401 - the extra's other half, which sumo_files writes the network with
except ImportError as e:  # the optional extra
    raise ImportError("the SUMO simulator is an optional extra: pip install -e '.[sumo]' "
                      "(eclipse-sumo, libsumo, traci, sumolib)") from e

from ..config import Config, ConfigError
from ..drive.planning.starts import SCHEMES
from ..game.layouts import ObservedRoad, Road
from ..game.scenario import build_tables, state_index, state_of
from ..game.swept import combined_targets
from .base import Outcome, World, mismatch_causes, pair_of
from .sumo_files import CAR, EGO, FLOW, LANE_WIDTH, OBSTACLE, ego_depart, write_network, write_routes

EGO_LANE_CHANGE_MODE = 256
"""laneChangeMode of the ego: none of SUMO's own changes (strategic, cooperative, speed gain, keeping right: 0); a
TraCI request avoids immediate collisions (bits 8-9 = 01), so SUMO refuses a change into a car."""

_OWNER: list = [None]
"""The world whose simulation libsumo runs now (one per process)."""


def sumo_config(config: Config) -> Config:
    """The config the assistant plans with in SUMO: the scenario under ``sumo.lane_change``."""
    return dataclasses.replace(config, scenario=dataclasses.replace(config.scenario,
                                                                    lane_change=config.sumo.lane_change))


class SumoWorld(World):
    """SUMO for one run's ``config`` (module docstring); ``device``: where its tables are. It runs its simulation in
    this process with libsumo, which runs one simulation per process (a second start silently replaces the first):
    each reset closes whichever simulation runs, another world's too, and a world whose simulation was closed so
    refuses to step until it is reset."""

    name = "sumo"
    schemes = tuple(s for s in SCHEMES if s != "identifiable")
    own_schemes = ("sumo",)

    def __init__(self, config: Config, device="cpu"):
        super().__init__()
        self.config = sumo_config(config)
        if self.config.scenario.lane_extents:
            raise ConfigError("lane_extents: --sim sumo builds every lane over the whole road (lanes over a stretch "
                              "are the grid's for now)")
        self.flows = self.config.sumo.traffic == "flows"
        """SUMO's own traffic drives here (``sumo.traffic = "flows"``)."""
        if self.flows and self.config.scenario.traffic:
            raise ConfigError("sumo.traffic = \"flows\": SUMO's own cars replace the scenario's traffic, which must be "
                              "empty (traffic = [])")
        self.tables = build_tables(dataclasses.replace(self.config.scenario, traffic=())).to(device)
        static = Road(self.tables)
        cars = bool(self.config.scenario.traffic) or self.flows
        self.road = ObservedRoad(self.tables, terms=static.terms) if cars else static
        self.observed: tuple = ()
        self.places: dict = {}
        """Where each vehicle is now, in cells: id -> (x, y, v) with x the centre's position along the road in cells
        (cell p's centre at p) and y its lane plus its lateral offset in lanes (what :meth:`frame` draws)."""
        self.asked = 0
        """How many lane changes the last drive asked of SUMO."""
        self._key, self._reached, self._limit, self._cells = 0, False, 0, 0
        self.autopilot = False
        """SUMO's own models drive her car this drive (the scheme ``sumo``), no assistant."""
        self.folder = tempfile.mkdtemp(prefix="torchstack-sumo-")
        """Where its network and route files are (a temporary folder, removed with the world)."""
        self._cleanup = weakref.finalize(self, shutil.rmtree, self.folder, True)
        self._trail: list = []
        self._crash = None
        self._figure = None

    # ------------------------------------------------------------------ the simulation
    @property
    def running(self) -> bool:
        """This world's simulation is the one libsumo runs."""
        return _OWNER[0] is self

    @property
    def key(self) -> int:
        return self._key if isinstance(self.road, ObservedRoad) else self.step_index

    @property
    def reached(self) -> bool:
        return self._reached

    def vehicles(self) -> tuple:
        return self.observed

    def reset(self, start: int, seed: int = 0, autopilot: bool = False, frames: bool = False,
              limit: int | None = None) -> int:
        if _OWNER[0] is not None:  # libsumo runs one simulation per process: close whichever runs
            _OWNER[0].close()
        sc, sumo = self.tables.config, self.config.sumo
        self._limit = limit or self.config.step_limit
        cells = sc.positions + (sc.velocities - 1) * self._limit + 2  # the ego never reaches the road's end
        if cells > self._cells:
            self._network = write_network(self.folder, self.config, cells)
            self._cells = cells
        self._begin(start)
        routes = os.path.join(self.folder, "drive.rou.xml")
        self.autopilot = autopilot
        write_routes(routes, self.config, state_of(sc, start), autopilot)
        libsumo.start(["sumo", "--net-file", self._network, "--route-files", routes, "--additional-files",
                       os.path.join(self.folder, "goal.add.xml"), "--step-length", f"{sumo.step_length:g}",
                       "--lanechange.duration", f"{sumo.lane_change_duration:g}", "--collision.action", "warn",
                       "--collision.mingap-factor", "0", "--time-to-teleport", "-1", "--seed", str(int(seed)),
                       "--no-step-log", "true", "--no-warnings", "true",
                       "--device.ssm.explicit", EGO, "--device.ssm.measures", "TTC",  # her time to collision
                       "--device.ssm.thresholds", f"{sumo.ttc_threshold:g}",
                       "--device.ssm.file", os.path.join(self.folder, "ssm.xml")])
        _OWNER[0] = self
        if self.flows:  # SUMO's own traffic drives for the warm-up; she enters where no car is
            for _ in range(int(round(ego_depart(self.config) / sumo.step_length))):
                libsumo.simulationStep()
            self._clear(state_of(sc, start))
        libsumo.simulationStep()  # her car (and at time 0 every vehicle) departs where the route file puts it
        if self.flows:
            self._clear(state_of(sc, start))
        there = set(libsumo.vehicle.getIDList())
        missing = [v for v in (EGO, *self._obstacle_ids(), *self._car_ids()) if v not in there]
        if missing:
            self.close()
            raise RuntimeError(f"SUMO did not place {', '.join(missing)} at the start")
        for i, (_, _, v) in enumerate(self.config.scenario.traffic):  # its tables' scenario has none: they are observed
            vid = f"{CAR}{i}"
            libsumo.vehicle.setSpeedMode(vid, 0)
            libsumo.vehicle.setLaneChangeMode(vid, 0)
            libsumo.vehicle.setSpeed(vid, v * sumo.cell_m)
        if not autopilot:  # the bridge drives her car; under autopilot SUMO's own models do
            libsumo.vehicle.setSpeedMode(EGO, 0)
            libsumo.vehicle.setLaneChangeMode(EGO, EGO_LANE_CHANGE_MODE)
            libsumo.vehicle.setSpeed(EGO, state_of(sc, start)[2] * sumo.cell_m)
        else:  # her start's speed, which SUMO does not let a slow driver depart at
            libsumo.vehicle.setPreviousSpeed(EGO, state_of(sc, start)[2] * sumo.cell_m)
        self.asked, self._crash = 0, None
        seen = self._read()
        self.x = state_index(sc, seen)
        self.trail = [self.x]
        self._trail = [self.places[EGO]]
        self._reached = bool(self.tables.goal_mask[self.x])
        return self.x

    def _clear(self, start: tuple) -> None:
        """Take SUMO's own cars within ``sumo.clear_cells`` of her start ``[p, y, v]`` in her lane off the road."""
        p, y, _ = start
        c, half, near = self.config.sumo.cell_m, self.config.sumo.vehicle_length / 2, self.config.sumo.clear_cells
        for vid in libsumo.vehicle.getIDList():
            if vid.startswith(FLOW) and libsumo.vehicle.getLaneIndex(vid) == y and \
                    abs((libsumo.vehicle.getLanePosition(vid) - half) / c - 0.5 - p) <= near + 0.5:
                libsumo.vehicle.remove(vid)

    def _obstacle_ids(self) -> list:
        return [f"{OBSTACLE}{i}" for i in range(len(self.tables.config.obstacles))]

    def _car_ids(self) -> list:
        return [f"{CAR}{i}" for i in range(len(self.config.scenario.traffic))]

    def _read(self) -> tuple:
        """Every vehicle's place now (:attr:`places`); the traffic's abstraction (:attr:`observed`, observed on an
        ObservedRoad); returns the ego's [p, y, v]."""
        sc, c = self.tables.config, self.config.sumo.cell_m
        half = self.config.sumo.vehicle_length / 2
        self.places, cells = {}, {}
        for vid in libsumo.vehicle.getIDList():
            x = (libsumo.vehicle.getLanePosition(vid) - half) / c - 0.5
            lane = libsumo.vehicle.getLaneIndex(vid)
            speed = libsumo.vehicle.getSpeed(vid)
            self.places[vid] = (x, lane + libsumo.vehicle.getLateralLanePosition(vid) / LANE_WIDTH, speed / c)
            cells[vid] = (int(math.floor(x + 0.5)), lane, min(max(int(round(speed / c)), 0), sc.velocities - 1))
        self.observed = tuple(cells[v] for v in (*self._car_ids(), *sorted(v for v in cells if v.startswith(FLOW)))
                              if v in cells and 0 <= cells[v][0] < sc.positions)
        if isinstance(self.road, ObservedRoad):
            self._key = self.road.observe(self.observed)
        if EGO not in cells:
            raise RuntimeError("the ego left SUMO's road")
        p, y, v = cells[EGO]
        return min(max(p, 0), sc.positions - 1), y, v

    def _collision(self):
        """``((p, y), what)`` of the ego's collision in the last SUMO step: an obstacle's cell, or the cell of the
        car it hit (where that car is now); None without one."""
        for c in libsumo.simulation.getCollisions():
            if EGO in (c.collider, c.victim):
                other = c.victim if c.collider == EGO else c.collider
                if other.startswith(OBSTACLE):
                    return tuple(self.tables.config.obstacles[int(other[len(OBSTACLE):])]), "an obstacle"
                pos = libsumo.vehicle.getLanePosition(other) - self.config.sumo.vehicle_length / 2
                return (int(math.floor(pos / self.config.sumo.cell_m)), libsumo.vehicle.getLaneIndex(other)), \
                    "a vehicle"
        return None

    def _second(self, before=None, after=None) -> tuple:
        """One game step of SUMO steps (``before`` / ``after`` each: what the bridge asks of SUMO and reads back);
        stops at the ego's collision, which stops the car where it happened. Returns ``(crash, ttc)``: the
        collision (:meth:`_collision`) or None, and the smallest time to collision in the step (0 at a crash)."""
        ttc = math.inf
        for _ in range(self.config.sumo.steps_per_second):
            if before is not None:
                before()
            libsumo.simulationStep()
            if after is not None:
                after()
            crash = self._collision()
            if crash is not None:
                libsumo.vehicle.setSpeed(EGO, 0.0)
                return crash, 0.0
            ttc = min(ttc, self._ttc())
        return None, ttc

    def step(self, a: int | None, b: int | None) -> Outcome:
        if not self.running:
            raise RuntimeError("this SUMO world's simulation is not running: reset it (libsumo runs one simulation "
                               "per process, and another world's reset replaced or closed this one's)")
        sc, tables, x, sumo = self.tables.config, self.tables, self.x, self.config.sumo
        _, y, v = state_of(sc, x)
        st = self.road.stages(self.key)  # what a plan made at x saw (before this step's observation)
        refused, pair, matched = False, None, True
        if self.autopilot:  # SUMO drives her car; the pair that stands for its change of lane and speed
            crash, ttc = self._second()
        else:
            y2, v2 = combined_targets(sc, y, v, a, b)  # a lane change standing still is the game's refusal: not asked
            libsumo.vehicle.setSpeed(EGO, v2 * sumo.cell_m)
            asked, trying = y2 != y, False
            if asked:  # the whole change (one lane, or two at speed 2) in lane_change_duration
                libsumo.vehicle.setMaxSpeedLat(EGO, abs(y2 - y) * LANE_WIDTH / sumo.lane_change_duration)
                self.asked += 1

            def ask():  # on a lane: toward the next lane now (SUMO changes one lane at a time toward y2)
                nonlocal trying
                if asked and not refused and libsumo.vehicle.getLaneIndex(EGO) != y2 and \
                        abs(libsumo.vehicle.getLateralLanePosition(EGO)) < 1e-6:
                    libsumo.vehicle.changeLane(EGO, y2, sumo.step_length)
                    trying = True

            def answer():  # what SUMO made of the request: blocked (no gap) is a refusal
                nonlocal trying, refused
                if trying:
                    refused = bool(libsumo.vehicle.getLaneChangeState(EGO, 1 if y2 > y else -1)[1]
                                   & libsumo.constants.LCA_BLOCKED)
                    trying = False
            crash, ttc = self._second(ask, answer)
        crashed = crash is not None
        seen = self._read()  # at a crash: where the ego touched what it hit, at the speed it hit it
        if self.autopilot:
            a, b, matched = pair_of(sc, y, v, seen[1], seen[2])
            pair = (a, b)
        predicted = int(tables.next_state[x, a, b])
        predicted_crash = predicted in tables.crash_states or (st is not None and bool(st.collide[0, x, a, b]))
        x2 = state_index(sc, seen)
        self._reached = bool(tables.goal_mask[x2]) and not crashed
        self._trail.append(self.places[EGO])
        self._crash = crash
        done = crashed or self._reached or self.step_index + 1 >= self._limit
        mismatch = (() if matched else ("unmatched",)) if self.autopilot else \
            mismatch_causes(sc, predicted, seen, predicted_crash, crashed)
        return self._moved(Outcome(x2, predicted, self._reached, crashed, done, refused, mismatch, crash, ttc=ttc,
                                   actions=pair))

    @staticmethod
    def _ttc() -> float:
        """The ego's time to collision now (SUMO's SSM device: with the vehicle ahead on its path; ``inf`` where
        none is on a collision course)."""
        value = libsumo.vehicle.getParameter(EGO, "device.ssm.minTTC")
        return float(value) if value else math.inf

    def close(self) -> None:
        if self.running:
            libsumo.close()
            _OWNER[0] = None
        if self._figure is not None:
            import matplotlib.pyplot as plt
            plt.close(self._figure)
            self._figure = None

    # ------------------------------------------------------------------ the picture
    def frame(self):
        """``[H, W, 3]`` uint8: the road of the game (its cells, obstacles and goal) with every SUMO vehicle drawn
        where SUMO has it (between cells and lanes while it moves or changes lane), the ego's path so far."""
        import matplotlib.pyplot as plt
        import numpy as np

        from ..drive.render import draw_crash, draw_road, new_figure, speed_label
        sc = self.tables.config
        if self._figure is None:
            self._figure = new_figure(sc)
        fig = self._figure
        fig.clf()
        ax = fig.add_subplot(1, 1, 1)
        draw_road(ax, sc)
        w = self.config.sumo.vehicle_length / self.config.sumo.cell_m
        for vid, (px, py, speed) in self.places.items():
            if vid == EGO or vid.startswith(OBSTACLE) or not -1 < px < sc.positions:
                continue
            ax.add_patch(plt.Rectangle((px - w / 2, py - 0.22), w, 0.44, color="tab:red", zorder=6))
            ax.annotate(speed_label(round(speed)), (px, py), ha="center", va="center", color="white", fontsize=8,
                        zorder=7)
        if self._trail:
            pts = np.array([(min(px, sc.positions - 0.5), py) for px, py, _ in self._trail])
            ax.plot(pts[:, 0], pts[:, 1], "-", color="tab:blue", lw=2, alpha=0.5)
            px, py = pts[-1]
            ax.add_patch(plt.Rectangle((px - w / 2, py - 0.22), w, 0.44, color="tab:blue", zorder=6))
            ax.annotate(speed_label(round(self._trail[-1][2])), (px, py), ha="center", va="center", color="white",
                        fontsize=9, fontweight="bold", zorder=7)
        draw_crash(ax, self._crash)
        ax.set_title(f"SUMO, step {self.step_index}", fontsize=9)
        fig.tight_layout()
        fig.canvas.draw()
        return np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
