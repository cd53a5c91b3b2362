"""Layouts: the roads one driver drives on (SPEC 14, "Layouts").

A layout is a scenario's static obstacles and traffic; the driver is the same person on each. A
:class:`Road` is one layout's tables with what its traffic adds at each episode step (the per-stage
utilities of a plan made there, cached); :func:`draw_layouts` draws random layouts for the training
trees (the ``[layouts]`` table); :func:`training_roads` is the list of roads a run's trees are drawn on.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import torch

from ..config import Config, ConfigError, LayoutsConfig, ScenarioConfig
from .safety import KeepViable, keep_viable
from .scenario import FAR, CostTerms, Tables, build_tables, coefficient_vector, cost_terms
from .traffic import PositionGrid, StageTables, position_grid, stack_stages, stage_tables, traffic_utility


def leader_coefficients(tables: Tables) -> torch.Tensor:
    """``[6]``: the leader's coefficients, what a model or a driver without coefficients sees vehicles with."""
    return coefficient_vector(tables.config.leader_costs).to(tables.terminal_reward.device)


def driver_coefficients(tables: Tables, k: int) -> torch.Tensor:
    """``[6]``: driver ``k``'s (0-based) true coefficients, or the leader's for one given by her table."""
    d = tables.config.driver_types[k]
    return coefficient_vector(d.costs).to(tables.terminal_reward.device) if d.has_coefficients \
        else leader_coefficients(tables)


KEPT_OBSERVATIONS = 16
"""How many of a simulator's observations' per-key tables (her per-stage utilities, the keep-viable sets) a road
keeps made (:meth:`Road._kept`); each observation's stage tables are kept (her rows are answered under them)."""


@dataclass
class Road:
    """One layout's tables, with its traffic's stage tables cached per episode step (the layout of step
    k is the same for every drive, every scheme and every type)."""

    tables: Tables
    terms: CostTerms = None
    _stages: dict = field(default_factory=dict)
    _hers: dict = field(default_factory=dict)
    """Kept per-stage utilities: hers by (type, step), the leader's by ("leader", step)."""

    def __post_init__(self):
        if self.terms is None:
            self.terms = cost_terms(self.tables.config, self.tables.states.cpu()).to(self.tables.next_state.device)
        self._grid = None
        self._viable = {}

    def keep_viable(self, step: int) -> KeepViable:
        """The keep-viable sets of what a plan made at ``step`` sees (SPEC 19: its vehicles, from that step on; one
        set on a still road), made once (:func:`~torchstack.game.safety.keep_viable`)."""
        if None not in self._viable:
            t = self.tables
            self._viable[None] = keep_viable(t.config, t.next_state, arrival_goal=t.arrival_goal)
        return self._viable[None]

    def shield(self, step: int) -> torch.Tensor:
        """``[T, S, mL]`` bool: the shield's mask of a plan made at ``step`` (SPEC 19), stage tau that of step
        step + tau: the actions after which her keep stays keep-viable (where none does, those after which the
        fewest of her answers crash); the ``allowed`` of :func:`~torchstack.game.fse.fse_dp`."""
        return self.keep_viable(step).plan(self._first(step), self.tables.config.horizon)

    def keep_safe(self, step: int) -> torch.Tensor:
        """``[S, mL]`` bool: A_safe now, for a plan made at ``step``: the actions after which her keep does not crash
        and stays keep-viable (SPEC 19; empty at a state outside the set)."""
        kv = self.keep_viable(step)
        return kv.keep_safe[kv.row(self._first(step))]

    def viable(self, step: int) -> torch.Tensor:
        """``[S]`` bool: the states from which the assistant alone, with her keep at every step, avoids every crash
        (V of a plan made at ``step``, at that step)."""
        kv = self.keep_viable(step)
        return kv.viable[kv.row(self._first(step))]

    def _first(self, step: int) -> int:
        """The episode step of the keep-viable sets that ``step`` starts at."""
        return step

    @property
    def grid(self) -> PositionGrid:
        """The raw next positions of its moves, where its vehicles' obstacle term is computed (made once)."""
        if self._grid is None:
            self._grid = position_grid(self.terms)
        return self._grid

    @property
    def has_traffic(self) -> bool:
        return bool(self.tables.config.traffic)

    def stages(self, step: int) -> StageTables | None:
        """What the traffic adds to a plan made at episode ``step`` (None without traffic)."""
        if not self.has_traffic:
            return None
        if step not in self._stages:
            st = stage_tables(self.tables.config, step, self.tables.states.cpu())
            self._stages[step] = st.to(self.tables.next_state.device)
        return self._stages[step]

    def stacked_stages(self, steps: torch.Tensor) -> tuple:
        """``(stages, inverse [P])``: the stage tables of plans made at ``steps [P]``, each distinct step's once
        (:func:`stack_stages`), and which of them each plan's is."""
        known, inverse = torch.unique(steps, return_inverse=True)
        return stack_stages([self.stages(k) for k in known.tolist()]), inverse

    def alive(self, step: int) -> torch.Tensor | None:
        """``[T, S, mL, mF]`` bool, False where a move of a plan made at ``step`` meets a vehicle (None: no traffic)."""
        st = self.stages(step)
        return None if st is None else st.alive

    def utility(self, g: torch.Tensor, w: torch.Tensor, step: int):
        """The T per-stage utilities ``[S, mL, mF]`` of a player with static utility ``g`` and
        coefficients ``w [6]`` for a plan made at ``step``; ``g`` itself without traffic."""
        if not self.has_traffic:
            return g
        extra = self.vehicle_utility(self.stages(step), w)
        return tuple(g + extra[tau] for tau in range(self.tables.config.horizon))

    def vehicle_utility(self, stages: StageTables, w: torch.Tensor, at: torch.Tensor | None = None) -> torch.Tensor:
        """What its vehicles add to the stage utilities of ``stages`` under coefficients ``w`` (:func:`traffic_utility`,
        on its :attr:`grid`), at the rows of the states ``at`` (an index into its states; default all of them)."""
        cfg = self.tables.config
        terms, grid = (self.terms, self.grid) if at is None else (self.terms.at(at), self.grid.at(at))
        return traffic_utility(terms, stages, w, float(cfg.leader_costs.c3), cfg.gamma, grid)

    def her_utility(self, k: int, step: int):
        """Driver ``k``'s (0-based) own per-stage utilities for a plan made at ``step`` (kept)."""
        return self._kept(self._hers, (k, step), lambda: self.utility(self.tables.driver_reward[k],
                                                                       driver_coefficients(self.tables, k), step))

    def her_stage_utility(self, k: int, step: int) -> torch.Tensor:
        """``[S, mL, mF]`` driver ``k``'s (0-based) utility of the move now, for a plan made at ``step`` (its stage 0:
        her reward for the step)."""
        g = self.her_utility(k, step)
        return g[0] if isinstance(g, tuple) else g

    @property
    def steps_shared(self) -> bool:
        """Whether a key's stage tables are the same in every drive (an episode step of the scenario's traffic), so
        that one plan made at a key serves every drive; a simulator's observations are each its own."""
        return True

    def leader_utility(self, step: int):
        """The data-collection leader's per-stage utilities (g^L among the vehicles) at ``step`` (kept: every
        meta iteration asks for them)."""
        return self._kept(self._hers, ("leader", step), lambda: self.utility(self.tables.leader_reward,
                                                                              leader_coefficients(self.tables), step))

    def _kept(self, cache: dict, key, make):
        """``cache[key]``, made by ``make()`` the first time. Where each key is one observation's
        (:attr:`steps_shared` False: a simulator's cars), only the :data:`KEPT_OBSERVATIONS` latest are kept (made
        again if asked for later): a study of thousands of drives kept every one, 16 GB on merge-v0's road."""
        if key in cache:
            return cache[key]
        cache[key] = value = make()
        while not self.steps_shared and len(cache) > KEPT_OBSERVATIONS:
            cache.pop(next(iter(cache)))
        return value


@dataclass
class ObservedRoad(Road):
    """A road whose vehicles are read from a simulator at every step (SPEC 15), not the scenario's: each
    observation's vehicles ``[(p, y, v), ...]`` are predicted from there at their current speeds (SPEC 14:
    a plan made then sees them at step tau of its stages), and their stage tables are kept under a key of
    their own (:meth:`observe`), which every function that takes a road and an episode step takes as the
    step (a plan made at that observation, her rows answered under it)."""

    def __post_init__(self):
        super().__post_init__()
        self._observed: list = []
        self._configs: list = []

    @property
    def has_traffic(self) -> bool:
        return True

    @property
    def steps_shared(self) -> bool:
        return False

    @property
    def observations(self) -> int:
        """How many observations it keeps (the keys 0..n-1 of :meth:`observe`)."""
        return len(self._observed)

    def observe(self, traffic) -> int:
        """The key of the stage tables of a plan made among ``traffic`` (at step 0 of their prediction)."""
        sc = dataclasses.replace(self.tables.config, traffic=tuple(tuple(int(c) for c in t) for t in traffic))
        states = self.tables.states.cpu()
        if sc.traffic:
            st = stage_tables(sc, 0, states)
        else:  # no car in sight: no collision, one vehicle far off the road (its obstacle term is 0)
            S, mL, mF = self.tables.next_state.shape
            st = StageTables(0, torch.zeros(sc.horizon, S, mL, mF, dtype=torch.bool), (),
                             torch.full((sc.horizon, 1, 2), FAR, dtype=torch.float64))
        self._observed.append(st.to(self.tables.next_state.device))
        self._configs.append(sc)
        return len(self._observed) - 1

    def stages(self, step: int) -> StageTables:
        return self._observed[step]

    def keep_viable(self, step: int) -> KeepViable:
        """The keep-viable sets among the cars of observation ``step``, predicted from there (made once a key)."""
        t = self.tables
        return self._kept(self._viable, step,
                          lambda: keep_viable(self._configs[step], t.next_state, arrival_goal=t.arrival_goal))

    def _first(self, step: int) -> int:
        return 0  # an observation's cars are where it saw them at step 0 of their prediction


@dataclass(frozen=True)
class RoadUnion(Tables):
    """Several roads' games as one game of K * S states (road k's state x is k * S + x): the DP of each
    road, solved in one batch. ``goals [K * S]`` bool: each road's goal mask, side by side (the ``goal_mask``)."""

    goals: torch.Tensor = None

    @property
    def goal_mask(self) -> torch.Tensor:
        return self.goals


def road_union(tables: list) -> RoadUnion:
    """The :class:`RoadUnion` of roads of one size (their dynamics, utilities and q side by side)."""
    S = tables[0].num_states
    cat = lambda f: torch.cat([getattr(t, f) for t in tables], -3)  # noqa: E731
    ns = torch.cat([t.next_state + k * S for k, t in enumerate(tables)])
    goals = torch.cat([t.goal_mask for t in tables])
    return RoadUnion(tables[0].config, ns, cat("leader_reward"), cat("driver_reward"),
                     torch.cat([t.terminal_reward for t in tables]), torch.cat([t.states for t in tables]), goals)


def draw_layouts(scenario: ScenarioConfig, layouts: LayoutsConfig, tries: int = 1000) -> tuple:
    """``layouts.count`` random layouts of ``scenario``: each the scenario with new ``obstacles`` and
    ``traffic`` (counts uniform in their ``[lo, hi]`` ranges, cells uniform among those off the goal,
    off the drivers' start cells and off each other, speeds uniform in ``layouts.speeds``), seeded by
    ``layouts.seed``. A layout whose obstacles close every lane at one position is drawn again."""
    g = torch.Generator().manual_seed(layouts.seed)
    P, L = scenario.positions, scenario.lanes
    forbidden = set(scenario.goal_cells()) | {tuple(d.start[:2]) for d in scenario.driver_types if d.start}
    cells = [(p, y) for p in range(P) for y in range(L) if (p, y) not in forbidden and scenario.on_road(p, y)]

    def count(lo_hi):
        lo, hi = lo_hi
        return lo + int(torch.randint(hi - lo + 1, (), generator=g))

    out = []
    for i in range(layouts.count):
        for _ in range(tries):
            n_o, n_v = count(layouts.obstacles), count(layouts.vehicles)
            if n_o + n_v > len(cells):
                raise ConfigError(f"layouts: {n_o} obstacles and {n_v} vehicles do not fit on the road's "
                                  f"{len(cells)} free cells")
            pick = [cells[j] for j in torch.randperm(len(cells), generator=g)[:n_o + n_v].tolist()]
            obstacles = tuple(sorted(pick[:n_o]))
            lanes_at = [[y for y in range(L) if scenario.on_road(p, y)] for p in range(P)]
            closed = any(lanes and all((p, y) in obstacles for y in lanes) for p, lanes in enumerate(lanes_at))
            if not closed:
                break
        else:
            raise ConfigError(f"layouts: no layout with {list(layouts.obstacles)} obstacles leaves the road open "
                              f"after {tries} tries")
        speeds = [layouts.speeds[j] for j in torch.randint(len(layouts.speeds), (n_v,), generator=g).tolist()]
        traffic = tuple(sorted((p, y, v) for (p, y), v in zip(pick[n_o:], speeds)))
        out.append(dataclasses.replace(scenario, obstacles=obstacles, traffic=traffic).validate())
    return tuple(out)


def draws_on_roads(config: Config) -> bool:
    """The run's trees are drawn on roads (:func:`training_roads`) rather than on the scenario's own still road
    (SPEC 5): on random layouts, or among the vehicles (``layouts.trees_among_traffic``)."""
    return bool(config.layouts.count) or (config.layouts.trees_among_traffic and bool(config.scenario.traffic))


def training_roads(config: Config, tables: Tables) -> tuple:
    """The roads a run's trees are drawn on: the scenario's own (``tables``), or its random layouts; each
    without its vehicles unless ``layouts.trees_among_traffic``."""
    among = config.layouts.trees_among_traffic
    if not config.layouts.count:
        own = tables if among or not tables.config.traffic else \
            build_tables(dataclasses.replace(tables.config, traffic=())).to(tables.next_state.device)
        return (Road(own),)
    dev = tables.next_state.device
    return tuple(Road(build_tables(sc if among else dataclasses.replace(sc, traffic=())).to(dev))
                 for sc in draw_layouts(config.scenario, config.layouts))
