"""Typed configuration: the scenario (SPEC.md section 1) and the run options.

Every number of the paper's scenario is a default here, never a constant in code.
A config file (JSON or TOML) holds the scenario keys at top level and the run
options in the tables ``train``, ``adapt``, ``plan``, ``online`` and ``solver``; unknown keys are refused.
Values are validated once, here, with a one-line :class:`ConfigError` naming the field.
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
from dataclasses import dataclass, field, fields
from typing import Any

ACTIONS = ("keep", "accelerate", "decelerate", "left", "right", "stop")
"""Action names, in table order (SPEC 1). Both players share them."""
KEEP, ACCEL, DECEL, LEFT, RIGHT, STOP = range(6)
MODELS = ("residual", "features", "tabular")
"""The driver models ``train.model`` names (``torchstack.models``)."""


class ConfigError(ValueError):
    """A configuration value is invalid; the message names the field."""


@dataclass(frozen=True)
class Costs:
    """Cost coefficients of one player (SPEC 3): c1 distance, c2 obstacle, c3 collision, c4 turning."""

    c1: tuple = (0.0, 0.0)
    c2: tuple = (0.5, 1.0, 1.5)
    c3: float = 10.0
    c4: float = 0.0


@dataclass(frozen=True)
class DriverType:
    """One driver type theta: her ground-truth cost coefficients, or her own utility table (SPEC 11)."""

    name: str
    c1: tuple = ()
    c2: tuple = ()
    c3: float = 10.0
    c4: float = 0.0
    start: tuple | None = None
    """Her start state [p, y, v] for the commands' default drive (None: the paper's start in the
    paper's scenario, else none; docs/configuration.md)."""
    utility: str | None = None
    """Absolute path of her stage utility table g^F ``[S, mL, mF]`` (``.pt`` or ``.npy``) when she is
    given by it instead of coefficients: an out-of-family driver (SPEC 11). None: c1..c4 hold."""

    @property
    def has_coefficients(self) -> bool:
        """False for a driver given by her own utility table (no true coefficients)."""
        return self.utility is None

    @property
    def costs(self) -> Costs:
        if not self.has_coefficients:
            raise ValueError(f"driver {self.name!r} is given by a utility table and has no cost coefficients")
        return Costs(self.c1, self.c2, self.c3, self.c4)


def load_utility_file(path: str, shape: tuple):
    """A driver's utility table from ``path`` (``.pt``: a tensor; ``.npy``: an array) as a float64
    tensor of ``shape`` ``[S, mL, mF]``; :class:`ConfigError` in one line if it is missing, of
    another shape, or not finite."""
    import numpy as np
    import torch
    if not os.path.isfile(path):
        raise ConfigError(f"utility file {path!r} does not exist")
    try:
        if path.endswith(".npy"):
            table = torch.from_numpy(np.load(path, allow_pickle=False))
        elif path.endswith(".pt"):
            table = torch.load(path, map_location="cpu", weights_only=True)
        else:
            raise ConfigError(f"utility file {path!r}: expected a .pt or .npy file")
    except ConfigError:
        raise
    except Exception as e:  # truncated, corrupt, pickled objects
        first = (str(e).strip().splitlines() or [type(e).__name__])[0][:120]
        raise ConfigError(f"utility file {path!r} could not be read ({first})") from None
    if not isinstance(table, torch.Tensor) or not (table.is_floating_point() or table.dtype in (torch.int32, torch.int64)):
        raise ConfigError(f"utility file {path!r} holds no numeric table")
    if tuple(table.shape) != tuple(shape):
        raise ConfigError(f"utility file {path!r}: expected shape {list(shape)} [S, mL, mF], got {list(table.shape)}")
    table = table.to(torch.float64)
    if not bool(torch.isfinite(table).all()):
        raise ConfigError(f"utility file {path!r} holds non-finite values")
    return table


def _paper_types() -> tuple:
    return (
        DriverType("type 1", (0.5, 0.01), (0.5, 1.0, 1.5), 10.0, 0.0),
        DriverType("type 2 (aggressive)", (1.0, 0.1), (1.0, 2.0, 1.5), 10.0, 0.0),
        DriverType("type 3 (aggressive)", (1.5, 0.1), (1.5, 2.5, 1.5), 10.0, 0.0),
        DriverType("type 4 (careful)", (0.5, 0.0), (0.5, 0.6, 1.5), 10.0, 1.0),
        DriverType("type 5 (careful)", (0.5, 0.01), (0.5, 0.5, 1.5), 10.0, 1.0),
    )


@dataclass(frozen=True)
class ScenarioConfig:
    """The road, the players and the game (SPEC 1). Defaults: the paper's scenario."""

    positions: int = 10
    """Number of road positions p (``dimx``)."""
    lanes: int = 3
    """Number of lanes y."""
    velocities: int = 3
    """Number of velocity levels v."""
    obstacles: tuple = ((3, 0), (4, 1), (8, 1))
    """Obstacle cells as (p, y)."""
    goal: tuple = (9, 0, 0)
    """Goal state (p, y, v)."""
    terminal_reward: float = 5.0
    """q(x_goal) for both players; q = 0 elsewhere."""
    goal_reward: str = "arrival"
    """``arrival`` (q paid once on arrival; SPEC 4a, the default from SPEC 11 on) or ``terminal``
    (q paid at T, the paper's eq. 1; ``configs/paper.toml``)."""
    horizon: int = 5
    """Decision horizon T."""
    sigma: tuple = (1, 0, 0, 1, 0)
    """Decision indicator sigma(t), t = 0..T-1: 1 where the driver decides."""
    lam: float = 10.0
    """Bounded rationality lambda of the quantal response."""
    gamma: float = 0.7
    """Discount factor."""
    leader_costs: Costs = Costs()
    """The planner's cost coefficients during data collection and meta-learning."""
    driver_types: tuple = field(default_factory=_paper_types)
    """Driver types 1..N with their ground-truth costs."""
    type_probs: tuple = (0.2, 0.3, 0.1, 0.2, 0.2)
    """Type distribution mu."""
    seed: int = 768432
    """Random seed of everything derived from this scenario."""

    @property
    def num_states(self) -> int:
        return self.positions * self.lanes * self.velocities

    @property
    def num_types(self) -> int:
        return len(self.driver_types)

    def validate(self) -> "ScenarioConfig":
        """Raise :class:`ConfigError` on the first invalid field; return self."""
        for name in ("positions", "lanes", "velocities", "horizon"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ConfigError(f"{name}: expected a positive integer, got {v!r}")
        if self.velocities < 2:
            raise ConfigError(f"velocities: expected at least 2 levels, got {self.velocities}")
        if len(self.sigma) != self.horizon:
            raise ConfigError(
                f"sigma: expected {self.horizon} values (one per step of the horizon), got {len(self.sigma)}")
        if any(s not in (0, 1) or isinstance(s, float) and s != int(s) for s in self.sigma):
            raise ConfigError(f"sigma: values must be 0 or 1, got {list(self.sigma)}")
        if not _finite(self.lam) or self.lam <= 0:
            raise ConfigError(f"lam: expected lambda > 0, got {self.lam!r}")
        if not _finite(self.gamma) or not 0 < self.gamma <= 1:
            raise ConfigError(f"gamma: expected 0 < gamma <= 1, got {self.gamma!r}")
        if not _finite(self.terminal_reward):
            raise ConfigError(f"terminal_reward: expected a finite number, got {self.terminal_reward!r}")
        if self.goal_reward not in ("terminal", "arrival"):
            raise ConfigError(f"goal_reward: expected 'terminal' or 'arrival', got {self.goal_reward!r}")
        for i, o in enumerate(self.obstacles):
            if len(o) != 2 or not (0 <= o[0] < self.positions and 0 <= o[1] < self.lanes):
                raise ConfigError(
                    f"obstacles[{i}]: {list(o)} is off the road (p in 0..{self.positions - 1}, "
                    f"y in 0..{self.lanes - 1})")
        if len(set(map(tuple, self.obstacles))) != len(self.obstacles):
            raise ConfigError("obstacles: the same cell is listed twice")
        g = self.goal
        if len(g) != 3 or not (0 <= g[0] < self.positions and 0 <= g[1] < self.lanes
                               and 0 <= g[2] < self.velocities):
            raise ConfigError(f"goal: {list(g)} is off the road (p in 0..{self.positions - 1}, "
                              f"y in 0..{self.lanes - 1}, v in 0..{self.velocities - 1})")
        if tuple(g[:2]) in set(map(tuple, self.obstacles)):
            raise ConfigError(f"goal: {list(g)} is an obstacle cell")
        _check_costs("leader_costs", self.leader_costs)
        if len(self.driver_types) < 1:
            raise ConfigError("driver_types: expected at least one driver type")
        for i, d in enumerate(self.driver_types):
            if d.has_coefficients:
                _check_costs(f"driver_types[{i}]", d.costs)
            else:
                try:
                    load_utility_file(d.utility, (self.num_states, len(ACTIONS), len(ACTIONS)))
                except ConfigError as e:
                    raise ConfigError(f"driver_types[{i}].{e}") from None
            if d.start is not None:
                st = d.start
                if len(st) != 3 or not (0 <= st[0] < self.positions and 0 <= st[1] < self.lanes
                                        and 0 <= st[2] < self.velocities):
                    raise ConfigError(f"driver_types[{i}].start: {list(st)} is off the road")
                if tuple(st[:2]) in set(map(tuple, self.obstacles)):
                    raise ConfigError(f"driver_types[{i}].start: {list(st)} is an obstacle cell")
        if len(self.type_probs) != len(self.driver_types):
            raise ConfigError(f"type_probs: expected {len(self.driver_types)} values (one per driver type), "
                              f"got {len(self.type_probs)}")
        if any(not _finite(p) or p < 0 for p in self.type_probs):
            raise ConfigError(f"type_probs: values must be >= 0, got {list(self.type_probs)}")
        if abs(sum(self.type_probs) - 1.0) > 1e-6:
            raise ConfigError(f"type_probs: must sum to 1, got sum {sum(self.type_probs):.6g}")
        if not isinstance(self.seed, int) or isinstance(self.seed, bool) or self.seed < 0:
            raise ConfigError(f"seed: expected a non-negative integer, got {self.seed!r}")
        return self


@dataclass(frozen=True)
class TrainConfig:
    """Data generation and meta-learning (SPEC 5-6, paper Alg. 1-2)."""

    iterations: int = 1500
    """Meta iterations (MAX_ITER)."""
    tasks_per_batch: int = 5
    """Driver types sampled from mu per iteration (with replacement)."""
    train_trees: int = 10
    """Training trees per task."""
    test_trees: int = 5
    """Test trees per task, disjoint from the training trees."""
    alpha: float = 0.01
    """Inner step size."""
    beta: float = 0.04
    """Outer (meta) step size."""
    first_order: bool = False
    """Drop the Hessian term of the outer gradient (first-order MAML)."""
    trees_per_type: int = 250
    """Decision trees generated per driver type."""
    driver_action: str = "argmax"
    """How the recorded driver action is taken from y: ``argmax`` (default) or ``sample``."""
    init_noise: float = 10.0
    """Initial meta utility: leader utility + init_noise * uniform(0, 1)."""
    checkpoint_every: int = 100
    """Write a periodic checkpoint every so many iterations (0: only at the end)."""
    model: str = "residual"
    """Driver model: ``residual`` (g_w plus a zero-row-mean residual r per (x, a, b), SPEC 11; the
    default, docs/results.md), ``features`` (the scenario's cost family with learned coefficients
    w, SPEC 10) or ``tabular`` (the paper's per-(x, a, b) utility, SPEC 6; ``configs/paper.toml``)."""
    features_alpha: float = 0.1
    """``features``: inner step size on w (docs/results.md, "Choosing the step sizes")."""
    features_beta: float = 0.04
    """``features``: outer (meta) step size on w."""
    features_iterations: int = 300
    """``features``: meta iterations."""
    features_init: float = 1.0
    """``features``: initial w, every coefficient uniform(0, features_init), seeded."""
    trust_region: float = 1.0
    """``features``, ``residual``: the longest step of w (Euclidean norm) in an inner, outer or
    adaptation step; 0: no limit (docs/results.md, "Roads of other sizes")."""
    residual_alpha: float = 10.0
    """``residual``: inner step size on the residual r."""
    residual_beta: float = 10.0
    """``residual``: outer (meta) step size on r."""
    residual_penalty: float = 0.1
    """``residual``: (penalty / 2) ||r||^2 added to each task's loss, holding r to 0 where data are thin."""


@dataclass(frozen=True)
class AdaptConfig:
    """Adaptation to one driver (SPEC 7, paper Alg. 3)."""

    iterations: int = 20
    """C: adaptation iterations."""
    trees: int = 10
    """K: trees sampled per iteration."""
    alpha: float = 0.01
    """Step size of the plain gradient step on the composite."""
    held_out_trees: int = 50
    """Trees of each type kept out of adaptation, for held-out evaluation."""
    features_alpha: float = 0.1
    """``features`` and ``residual`` models: step size of the gradient step on w (docs/results.md)."""
    residual_alpha: float = 10.0
    """``residual`` model: step size of the gradient step on r."""


@dataclass(frozen=True)
class PlanConfig:
    """Receding-horizon shared control (SPEC 8, paper Alg. 4)."""

    max_steps: int = 15
    """Step limit of one episode."""
    planner_action: str = "argmax"
    """``argmax`` or ``sample`` from y^L_{0,x_t}."""
    driver_action: str = "argmax"
    """``argmax`` or ``sample`` from the driver's y^F_{0,x_t}."""


EXPLORATION = ("info", "none", "epsilon")
"""``online.explore``: the information criterion of SPEC 12, no exploration, or epsilon-mixing."""


@dataclass(frozen=True)
class OnlineConfig:
    """Online adaptation from her own drives, with safe information gathering (SPEC 12, issue 18).

    The defaults of ``explore`` and ``weight`` come from the study of docs/results.md ("Learning
    from her own drives")."""

    explore: str = "info"
    """How each step's announcement is chosen: ``info`` (the plan's, or a mix of it with one other
    action where the expected information about her parameters is worth its expected cost to her),
    ``none`` (always the plan's) or ``epsilon`` (the plan's mixed with a random strategy)."""
    weight: float = 0.1
    """``info``: the value of one nat of expected information, in units of her utility."""
    mixes: tuple = (0.1, 0.2, 0.3, 0.4)
    """``info``: the weights eps of the candidate announcements (1 - eps) u* + eps e_a."""
    epsilon: float = 0.5
    """``epsilon``: the weight of the random strategy (uniform on the simplex) in every announcement."""
    margin: float = 5.0
    """Safety: an announcement other than the plan's is made only where every answer of hers that
    would collide or leave the road (given the leader's action) is predicted worse than her best
    answer by at least this much of her utility; the plan's own announcement is never refused."""
    steps: int = 3
    """Iterations of each adaptation on her rows (Gauss-Newton for w, from the previous step's estimate)."""
    guard: bool = True
    """Where the adapted model's own plan does not bring her to the goal within the steps left (as
    it predicts her) and the meta model's plan does, the step uses the meta model's plan."""
    replan_tol: float = 1e-3
    """A new plan is made when the model's utility (or lambda-hat) has moved by more than this."""
    samples: int = 16
    """``info``: posterior draws of her parameters over which the expected cost of a mix is averaged."""
    prior: float = 1.0
    """Prior standard deviation of each coefficient (and of log lambda), for the information criterion."""
    estimate_lam: bool = False
    """Estimate her rationality lambda with w (structured models) and plan with the estimate."""


GRID_PRECISIONS = ("float64", "float32")
"""``solver.grid``: the precision of the leader solver's grid values."""


@dataclass(frozen=True)
class SolverConfig:
    """The global solve of the leader subproblem (SPEC 4, paper eq. 8; docs/solver.md), used by the
    DP of training, adaptation, planning and evaluation. The defaults are the solver's (and
    docs/results.md's); ``grid = "float32"`` with ``tolerance = 1e-9`` is the faster setting that
    issue 20 measured (1.05-1.18x on a meta iteration or a planning step, docs/performance.md), with
    which results move."""

    grid: str = "float64"
    """Precision of the grid values, which only pick the candidates (their values are computed again
    in float64): ``float64`` or ``float32``."""
    tolerance: float = 1e-12
    """A refinement step is taken only if it gains more than this (relative)."""
    iterations: int = 60
    """Refinement iterations at most."""
    top_k: int = 8
    """The best grid points refined per instance."""
    basins: int = 4
    """At most this many other grid local maxima refined as well (0: none)."""
    pool: int = 128
    """The best grid points among which the other local maxima are looked for."""
    resolution: int = 0
    """Grid spacing 1/resolution; 0: the finest grid of at most ~3500 points (10 for 6 leader actions)."""
    lp_from: float = 20.0
    """From this lambda on, the strong Stackelberg strategies are candidates too (inf: never)."""

    def options(self):
        """These settings as :class:`torchstack.solver.LeaderSolverOptions`."""
        import torch

        from .solver import LeaderSolverOptions
        return LeaderSolverOptions(resolution=self.resolution or None, top_k=self.top_k, basins=self.basins,
                                   pool=self.pool, iterations=self.iterations, tolerance=self.tolerance,
                                   grid_dtype=None if self.grid == "float64" else torch.float32, lp_from=self.lp_from)


@dataclass(frozen=True)
class Config:
    """Everything a run needs: the scenario and the options of each stage."""

    scenario: ScenarioConfig = field(default_factory=ScenarioConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    adapt: AdaptConfig = field(default_factory=AdaptConfig)
    plan: PlanConfig = field(default_factory=PlanConfig)
    online: OnlineConfig = field(default_factory=OnlineConfig)
    solver: SolverConfig = field(default_factory=SolverConfig)

    def validate(self) -> "Config":
        self.scenario.validate()
        _check_positive_ints("train", self.train, ("iterations", "tasks_per_batch", "train_trees",
                                                   "test_trees", "trees_per_type", "features_iterations"))
        _check_positive_floats("train", self.train, ("alpha", "beta", "features_alpha", "features_beta",
                                                     "features_init", "residual_alpha", "residual_beta"))
        if self.train.model not in MODELS:
            raise ConfigError(f"train.model: expected one of {', '.join(map(repr, MODELS))}, got {self.train.model!r}")
        for k in ("trust_region", "residual_penalty"):
            if not _finite(getattr(self.train, k)) or getattr(self.train, k) < 0:
                raise ConfigError(f"train.{k}: expected a number >= 0, got {getattr(self.train, k)!r}")
        for where, alpha in (("train.residual_alpha", self.train.residual_alpha),
                             ("adapt.residual_alpha", self.adapt.residual_alpha)):
            if _finite(alpha) and alpha * self.train.residual_penalty >= 2:  # r <- (1 - alpha penalty) r - ...
                raise ConfigError(f"{where} {alpha:g} x train.residual_penalty {self.train.residual_penalty:g} must be "
                                  "below 2, or each step on r overshoots 0 by more than it started and diverges")
        if self.train.checkpoint_every < 0:
            raise ConfigError(f"train.checkpoint_every: expected >= 0, got {self.train.checkpoint_every}")
        if not _finite(self.train.init_noise) or self.train.init_noise < 0:
            raise ConfigError(f"train.init_noise: expected >= 0, got {self.train.init_noise!r}")
        if self.train.train_trees + self.train.test_trees > self.train.trees_per_type:
            raise ConfigError(f"train.trees_per_type: {self.train.trees_per_type} is fewer than "
                              f"train_trees + test_trees = {self.train.train_trees + self.train.test_trees}")
        for name, cfg in (("train", self.train), ("plan", self.plan)):
            for k in ("driver_action", "planner_action"):
                if hasattr(cfg, k) and getattr(cfg, k) not in ("argmax", "sample"):
                    raise ConfigError(f"{name}.{k}: expected 'argmax' or 'sample', got {getattr(cfg, k)!r}")
        _check_positive_ints("adapt", self.adapt, ("trees",))
        if self.adapt.iterations < 0:
            raise ConfigError(f"adapt.iterations: expected >= 0, got {self.adapt.iterations}")
        _check_positive_floats("adapt", self.adapt, ("alpha", "features_alpha", "residual_alpha"))
        if self.adapt.held_out_trees < 0 or self.adapt.held_out_trees + self.adapt.trees > self.train.trees_per_type:
            raise ConfigError(f"adapt.held_out_trees: {self.adapt.held_out_trees} + adapt.trees "
                              f"{self.adapt.trees} must not exceed train.trees_per_type {self.train.trees_per_type}")
        _check_positive_ints("plan", self.plan, ("max_steps",))
        self._validate_online()
        self._validate_solver()
        return self

    def _validate_solver(self) -> None:
        c = self.solver
        if c.grid not in GRID_PRECISIONS:
            raise ConfigError(f"solver.grid: expected one of {', '.join(map(repr, GRID_PRECISIONS))}, got {c.grid!r}")
        _check_positive_ints("solver", c, ("iterations", "top_k", "pool"))
        for k in ("basins", "resolution"):
            v = getattr(c, k)
            if not isinstance(v, int) or isinstance(v, bool) or v < 0:
                raise ConfigError(f"solver.{k}: expected an integer >= 0, got {v!r}")
        if c.resolution > 20:  # 1/20 is 53,130 grid points for 6 leader actions, about 15 times the default
            raise ConfigError(f"solver.resolution: expected 0 (automatic) to 20, got {c.resolution}")
        if not _finite(c.tolerance) or not 0 < c.tolerance < 1:
            raise ConfigError(f"solver.tolerance: expected a number in (0, 1), got {c.tolerance!r}")
        if isinstance(c.lp_from, bool) or not isinstance(c.lp_from, (int, float)) or math.isnan(c.lp_from) \
                or c.lp_from <= 0:
            raise ConfigError(f"solver.lp_from: expected a number > 0 (inf: never), got {c.lp_from!r}")

    def _validate_online(self) -> None:
        o = self.online
        if o.explore not in EXPLORATION:
            raise ConfigError(f"online.explore: expected one of {', '.join(map(repr, EXPLORATION))}, got {o.explore!r}")
        _check_positive_ints("online", o, ("steps", "samples"))
        _check_positive_floats("online", o, ("prior",))
        for k in ("weight", "margin", "replan_tol"):
            if not _finite(getattr(o, k)) or getattr(o, k) < 0:
                raise ConfigError(f"online.{k}: expected a number >= 0, got {getattr(o, k)!r}")
        if not _finite(o.epsilon) or not 0 <= o.epsilon <= 1:
            raise ConfigError(f"online.epsilon: expected a number in [0, 1], got {o.epsilon!r}")
        if not o.mixes or any(not _finite(m) or not 0 < m < 0.5 for m in o.mixes):
            raise ConfigError(f"online.mixes: expected numbers in (0, 0.5) (the plan's action keeps the larger "
                              f"weight), got {list(o.mixes)!r}")

    def to_dict(self) -> dict:
        """Plain nested dict in the file layout (scenario keys at top level)."""
        d = _plain(dataclasses.asdict(self.scenario))
        for t in d["driver_types"]:  # a type without a start state is written as before starts existed
            if t["start"] is None:
                del t["start"]
            if t["utility"] is None:
                del t["utility"]
            else:  # a driver given by her table has no coefficients
                for k in ("c1", "c2", "c3", "c4"):
                    del t[k]
        for name in SECTIONS:
            d[name] = _plain(dataclasses.asdict(getattr(self, name)))
        return d


SECTIONS = ("train", "adapt", "plan", "online", "solver")
"""The option tables of a config file, besides the scenario keys."""

# --------------------------------------------------------------------------- loading

def _finite(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _check_costs(where: str, c: Costs) -> None:
    if len(c.c1) != 2:
        raise ConfigError(f"{where}.c1: expected 2 values [c11, c12], got {list(c.c1)}")
    if len(c.c2) != 3:
        raise ConfigError(f"{where}.c2: expected 3 values [c21, c22, c23], got {list(c.c2)}")
    for name, vals in (("c1", c.c1), ("c2", c.c2), ("c3", (c.c3,)), ("c4", (c.c4,))):
        if any(not _finite(v) for v in vals):
            raise ConfigError(f"{where}.{name}: expected finite numbers, got {vals}")


def _check_positive_ints(section, cfg, names):
    for n in names:
        v = getattr(cfg, n)
        if not isinstance(v, int) or isinstance(v, bool) or v < 1:
            raise ConfigError(f"{section}.{n}: expected a positive integer, got {v!r}")


def _check_positive_floats(section, cfg, names):
    for n in names:
        v = getattr(cfg, n)
        if not _finite(v) or v <= 0:
            raise ConfigError(f"{section}.{n}: expected a number > 0, got {v!r}")


def _plain(obj):
    if isinstance(obj, dict):
        return {k: _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    return obj


def _tuplify(v):
    if isinstance(v, list):
        return tuple(_tuplify(x) for x in v)
    return v


_FLOAT_FIELDS = {"terminal_reward", "lam", "gamma", "alpha", "beta", "init_noise", "c3", "c4", "features_alpha",
                 "features_beta", "features_init", "trust_region", "residual_alpha", "residual_beta", "residual_penalty",
                 "tolerance", "lp_from"}


def _coerce(section: str, key: str, value, default):
    """Check a raw value against the type of its default; return it converted."""
    where = f"{section}{key}"
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {value!r}")
        return value
    if isinstance(default, int) and key not in _FLOAT_FIELDS:
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():
                return int(value)
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if isinstance(default, float) or key in _FLOAT_FIELDS:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if isinstance(default, str):
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    if isinstance(default, tuple):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        flat = []
        for v in value:
            items = v if isinstance(v, (list, tuple)) else [v]
            for x in items:
                if isinstance(x, bool) or not isinstance(x, (int, float)):
                    raise ConfigError(f"{where}: expected numbers, got {x!r}")
            flat.append(v)
        return _tuplify(list(value))
    return value


def _costs_from(where: str, raw, named: bool = False) -> dict:
    """Cost coefficients {c1, c2, c3, c4} of a table (c3, c4 default to 10 and 0)."""
    if not isinstance(raw, dict):
        raise ConfigError(f"{where}: expected a table with keys c1, c2, c3, c4, got {raw!r}")
    allowed = {"c1", "c2", "c3", "c4"} | ({"name", "start", "utility"} if named else set())
    unknown = set(raw) - allowed
    if unknown:
        raise ConfigError(f"{where}: unknown key {sorted(unknown)[0]!r} (allowed: {', '.join(sorted(allowed))})")
    for k in ("c1", "c2"):
        if k not in raw:
            raise ConfigError(f"{where}.{k}: missing")
    base = Costs()
    return {k: _coerce(where + ".", k, raw[k], getattr(base, k)) if k in raw else getattr(base, k)
            for k in ("c1", "c2", "c3", "c4")}


def _section_from(section: str, cls, raw: dict, base):
    if not isinstance(raw, dict):
        raise ConfigError(f"{section}: expected a table, got {raw!r}")
    names = {f.name for f in fields(cls)}
    unknown = set(raw) - names
    if unknown:
        raise ConfigError(f"{section}: unknown key {sorted(unknown)[0]!r} (allowed: {', '.join(sorted(names))})")
    vals = {k: _coerce(section + ".", k, v, getattr(base, k)) for k, v in raw.items()}
    return dataclasses.replace(base, **vals)


def _driver_utility(where: str, d: dict, root: str | None) -> str:
    """The absolute path of a driver's ``utility`` file (relative paths: from ``root``, the config
    file's folder, else the working directory); she then gives no coefficients."""
    mixed = sorted(k for k in ("c1", "c2", "c3", "c4") if k in d)
    if mixed:
        raise ConfigError(f"{where}: give either utility or coefficients, not both (remove {mixed[0]})")
    path = d["utility"]
    if not isinstance(path, str) or not path:
        raise ConfigError(f"{where}.utility: expected a file name (.pt or .npy), got {path!r}")
    return os.path.abspath(os.path.join(root or os.getcwd(), os.path.expanduser(path)))


def config_from_dict(raw: dict, base: Config | None = None, root: str | None = None) -> Config:
    """Build a validated :class:`Config` from the file layout, starting from ``base`` (defaults).

    ``root``: the folder relative ``utility`` files of driver types are found from (the config
    file's folder; default the working directory)."""
    base = base or Config()
    if not isinstance(raw, dict):
        raise ConfigError("config: expected a table of keys at top level")
    raw = dict(raw)
    sections = {}
    for name, cls in (("train", TrainConfig), ("adapt", AdaptConfig), ("plan", PlanConfig), ("online", OnlineConfig),
                      ("solver", SolverConfig)):
        sections[name] = _section_from(name, cls, raw.pop(name), getattr(base, name)) if name in raw \
            else getattr(base, name)
    sc = base.scenario
    names = {f.name for f in fields(ScenarioConfig)}
    unknown = set(raw) - names
    if unknown:
        raise ConfigError(f"unknown key {sorted(unknown)[0]!r} (scenario keys: {', '.join(sorted(names))}; "
                          "tables: train, adapt, plan, online, solver)")
    vals = {}
    for k, v in raw.items():
        if k == "leader_costs":
            vals[k] = Costs(**_costs_from("leader_costs", v))
        elif k == "driver_types":
            if not isinstance(v, (list, tuple)):
                raise ConfigError(f"driver_types: expected a list of tables, got {v!r}")
            types = []
            for i, d in enumerate(v):
                if isinstance(d, dict) and "utility" in d:
                    utility = _driver_utility(f"driver_types[{i}]", d, root)
                    c = _costs_from(f"driver_types[{i}]", {"c1": (), "c2": (), **d}, named=True)
                else:
                    utility, c = None, _costs_from(f"driver_types[{i}]", d, named=True)
                name = d.get("name", f"type {i + 1}")
                if not isinstance(name, str):
                    raise ConfigError(f"driver_types[{i}].name: expected a string, got {name!r}")
                start = d.get("start")
                if start is not None:
                    if not isinstance(start, (list, tuple)) or len(start) != 3 or \
                            any(isinstance(x, bool) or not isinstance(x, int) for x in start):
                        raise ConfigError(f"driver_types[{i}].start: expected [p, y, v] (three integers), got {start!r}")
                    start = tuple(start)
                types.append(DriverType(name, **c, start=start, utility=utility))
            vals[k] = tuple(types)
        else:
            vals[k] = _coerce("", k, v, getattr(sc, k))
    scenario = dataclasses.replace(sc, **vals)
    cfg = Config(scenario=scenario, **sections)
    return cfg.validate()


def config_from_json_dict(d: dict) -> Config:
    """Inverse of :meth:`Config.to_dict` (used by checkpoints and data files)."""
    return config_from_dict(d, Config())


def load_config(path: str | os.PathLike | None = None, overrides: list[str] | None = None) -> Config:
    """Load a JSON or TOML config file (or the defaults) and apply ``KEY=VALUE`` overrides.

    An override's KEY is a scenario key (``lam=5``) or ``table.key`` (``train.alpha=0.02``);
    VALUE is parsed as JSON where it can be (``sigma=[1,0,1,0,0]``), else taken as a string.
    """
    raw: dict[str, Any] = {}
    if path is not None:
        path = os.fspath(path)
        if not os.path.isfile(path):
            raise ConfigError(f"config file {path!r} does not exist")
        try:
            if path.endswith(".toml"):
                import tomllib
                with open(path, "rb") as f:
                    raw = tomllib.load(f)
            else:
                with open(path) as f:
                    raw = json.load(f)
        except (ValueError, OSError) as e:  # JSONDecodeError and TOMLDecodeError are ValueErrors
            raise ConfigError(f"config file {path!r} could not be parsed: {str(e).splitlines()[0]}") from None
    for item in overrides or []:
        if "=" not in item:
            raise ConfigError(f"override {item!r}: expected KEY=VALUE")
        key, text = item.split("=", 1)
        try:
            value = json.loads(text)
        except ValueError:
            value = text
        parts = key.strip().split(".")
        if len(parts) == 1:
            raw[parts[0]] = value
        elif len(parts) == 2 and parts[0] in SECTIONS:
            raw.setdefault(parts[0], {})
            if not isinstance(raw[parts[0]], dict):
                raise ConfigError(f"{parts[0]}: expected a table")
            raw[parts[0]][parts[1]] = value
        else:
            raise ConfigError(f"override {item!r}: KEY must be a scenario key or train.KEY / adapt.KEY / plan.KEY / "
                              "online.KEY / solver.KEY")
    return config_from_dict(raw, root=os.path.dirname(os.path.abspath(path)) if path is not None else None)
