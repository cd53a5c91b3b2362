"""The run options, one table each (SPEC 4-8, 10-12): ``train``, ``adapt``, ``plan``, ``online``, ``solver``.

Each table validates its own values (``validate``, one-line :class:`ConfigError`); the checks that
join two tables are :meth:`torchstack.config.Config.validate`'s.
"""
from __future__ import annotations

import importlib.util
import math
from dataclasses import dataclass

from .scenario import ConfigError, check_fraction, check_positive_floats, check_positive_ints, finite

MODELS = ("residual", "features", "tabular")
ENGAGEMENTS = ("fixed", "learned")
"""``train.engagement``: her engagement s_t fixed at the scenario's sigma, or learned (SPEC 17)."""
TERMINAL_VALUES = ("none", "team", "steps")
PLAN_CHOICES = ("guarded", "adapted")
"""``adapt.plan_choice``: which plan serves an adapted driver (:mod:`torchstack.drive.planning.choice`)."""
"""``plan.terminal_value``: the planner's value beyond its horizon (:mod:`torchstack.game.horizon`)."""
"""The driver models ``train.model`` names (``torchstack.learn.models``)."""


def check_choice(where: str, value, choices: tuple) -> None:
    if value not in choices:
        raise ConfigError(f"{where}: expected {' or '.join(map(repr, choices))}, got {value!r}")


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
    engagement: str = "fixed"
    """Her engagement s_t, the probability that she decides at stage t (SPEC 17): ``fixed`` at the
    scenario's ``sigma`` (the paper's model, every result as before) or ``learned`` with the structured
    models (meta values meta-learned, adapted per driver; ``configs/attention.toml``)."""
    engagement_init: float = 0.5
    """``learned``: the initial s_t at every stage."""
    engagement_alpha: float = 10.0
    """``learned``: inner step size on the logits of s_t."""
    engagement_beta: float = 10.0
    """``learned``: outer (meta) step size on the logits of s_t."""
    drives_residual_scale: float = 0.1
    """``train.py --drives``: the residual model's steps on r from drive rows are ``residual_alpha`` and
    ``residual_beta`` times this (a person's few rows at few states make each step on r about ten times a
    tree task's; docs/results.md, "Meta-learning from drives")."""

    def validate(self) -> "TrainConfig":
        check_positive_ints("train", self, ("iterations", "tasks_per_batch", "train_trees", "test_trees",
                                             "trees_per_type", "features_iterations"))
        check_positive_floats("train", self, ("alpha", "beta", "features_alpha", "features_beta", "features_init",
                                               "residual_alpha", "residual_beta"))
        if self.model not in MODELS:
            raise ConfigError(f"train.model: expected one of {', '.join(map(repr, MODELS))}, got {self.model!r}")
        for k in ("trust_region", "residual_penalty"):
            if not finite(getattr(self, k)) or getattr(self, k) < 0:
                raise ConfigError(f"train.{k}: expected a number >= 0, got {getattr(self, k)!r}")
        if finite(self.residual_alpha) and self.residual_alpha * self.residual_penalty >= 2:
            raise ConfigError(f"train.residual_alpha {self.residual_alpha:g} x train.residual_penalty "
                              f"{self.residual_penalty:g} must be below 2, or each step on r overshoots 0 by more "
                              "than it started and diverges")
        if self.checkpoint_every < 0:
            raise ConfigError(f"train.checkpoint_every: expected >= 0, got {self.checkpoint_every}")
        if not finite(self.init_noise) or self.init_noise < 0:
            raise ConfigError(f"train.init_noise: expected >= 0, got {self.init_noise!r}")
        if self.train_trees + self.test_trees > self.trees_per_type:
            raise ConfigError(f"train.trees_per_type: {self.trees_per_type} is fewer than "
                              f"train_trees + test_trees = {self.train_trees + self.test_trees}")
        check_choice("train.driver_action", self.driver_action, ("argmax", "sample"))
        check_choice("train.engagement", self.engagement, ENGAGEMENTS)
        check_positive_floats("train", self, ("engagement_alpha", "engagement_beta", "drives_residual_scale"))
        if not (finite(self.engagement_init) and 0 < self.engagement_init < 1):
            raise ConfigError(f"train.engagement_init: expected a probability strictly between 0 and 1, "
                              f"got {self.engagement_init!r}")
        if self.engagement == "learned" and self.model == "tabular":
            raise ConfigError('train.engagement = "learned" needs a structured driver model '
                              '(train.model = "residual" or "features"); the tabular model has none to learn it with')
        return self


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
    engagement_alpha: float = 30.0
    """``train.engagement = "learned"``: step size of the gradient step on the logits of her engagement s_t
    (the lowest held-out cross-entropy of 3, 10, 30, 100 over 5 seeds: docs/results.md, "Learning her engagement")."""

    plan_choice: str = "guarded"
    """Which plan serves her after adaptation (adaptation that does not hurt,
    :mod:`torchstack.drive.planning.choice`): ``guarded`` (the default: among the plans of the models on the path
    from the meta parameters to the adapted ones, the one the adapted model expects most of in the drives
    from every start; docs/results.md, "Adaptation that does not hurt") or ``adapted`` (Alg. 3 as in the paper: the
    adapted model's; ``configs/paper.toml``).
    Among cars (scenario or IDM traffic) the adapted model plans; ``--sim highway`` without cars chooses on
    highway-env's planning tables."""
    plan_candidates: int = 5
    """``guarded``: the points on that path, both ends included (5: kappa = 0, 1/4, 1/2, 3/4, 1; 2: the meta
    and the adapted model only)."""

    def validate(self) -> "AdaptConfig":
        check_choice("adapt.plan_choice", self.plan_choice, PLAN_CHOICES)
        if not isinstance(self.plan_candidates, int) or isinstance(self.plan_candidates, bool) \
                or self.plan_candidates < 2:
            raise ConfigError(f"adapt.plan_candidates: expected an integer >= 2 (the meta and the adapted model at "
                              f"least), got {self.plan_candidates!r}")
        check_positive_ints("adapt", self, ("trees",))
        if self.iterations < 0:
            raise ConfigError(f"adapt.iterations: expected >= 0, got {self.iterations}")
        check_positive_floats("adapt", self, ("alpha", "features_alpha", "residual_alpha", "engagement_alpha"))
        if self.held_out_trees < 0:
            raise ConfigError(f"adapt.held_out_trees: expected >= 0, got {self.held_out_trees}")
        return self


@dataclass(frozen=True)
class PlanConfig:
    """Receding-horizon shared control (SPEC 8, paper Alg. 4)."""

    max_steps: int = 0
    """Step limit of one episode; 0 (the default): follows the road, max(15, ceil(1.5 positions)) (15 on
    the paper's road; SPEC 14: a 60-position road takes more than 15 steps), :func:`step_limit`."""
    planner_action: str = "argmax"
    """``argmax`` or ``sample`` from y^L_{0,x_t}."""
    driver_action: str = "argmax"
    """``argmax`` or ``sample`` from the driver's y^F_{0,x_t}."""
    terminal_value: str = "team"
    """What the planner's DP takes as V_T beyond its horizon (SPEC 14, :mod:`torchstack.game.horizon`):
    ``team`` (the default: the best joint play under its model, over ``terminal_stages`` stages; the
    study of docs/results.md, "Roads longer than the horizon"), ``none`` (q, SPEC 8;
    ``configs/paper.toml``) or ``steps`` (gamma^n q, n the fewest steps to the goal)."""
    terminal_stages: int = 0
    """Stages of the ``team`` value; 0: twice the road's positions."""
    shield: str = "keep"
    """SPEC 19: ``keep`` (the default) restricts every plan, inside the DP, to the actions after which her keep
    (the answer of a driver who does not decide) stays in the keep-viable set (where none does, to those after
    which the fewest of her answers crash; :mod:`torchstack.game.safety`, docs/safety.md); ``none``: the plans of
    SPEC 4 and 8 as they are (``configs/paper.toml``, the paper's parity)."""
    tremble: float = 0.0
    """SPEC 19's trembling hand, eps in [0, 1): the plans price that she answers uniformly at random with
    probability eps (her answer (1 - eps) softmax + eps / mF in the DP, the leader's subproblem and V^F); 0: she
    answers as modelled."""

    def validate(self) -> "PlanConfig":
        check_choice("plan.driver_action", self.driver_action, ("argmax", "sample"))
        check_choice("plan.planner_action", self.planner_action, ("argmax", "sample"))
        check_choice("plan.terminal_value", self.terminal_value, TERMINAL_VALUES)
        check_choice("plan.shield", self.shield, SHIELDS)
        check_fraction("plan.tremble", self.tremble, "a probability", below_one=True)
        for k in ("max_steps", "terminal_stages"):
            v = getattr(self, k)
            if not isinstance(v, int) or isinstance(v, bool) or v < 0:
                raise ConfigError(f"plan.{k}: expected an integer >= 0 (0: from the road), got {v!r}")
        return self


def step_limit(plan: PlanConfig, scenario) -> int:
    """The step limit of one drive: ``plan.max_steps``, or where it is 0 max(15, ceil(1.5 positions))."""
    return plan.max_steps or max(15, math.ceil(1.5 * scenario.positions))


def terminal_stages(plan: PlanConfig, scenario) -> int:
    """Stages of the ``team`` value beyond the horizon: ``plan.terminal_stages``, or 2 positions."""
    return plan.terminal_stages or 2 * scenario.positions


SHIELDS = ("keep", "none")
"""``plan.shield``: SPEC 19's shield on her keep, or none."""

EXPLORATION = ("info", "none", "epsilon")
"""``online.explore``: the information criterion of SPEC 12, no exploration, or epsilon-mixing."""


@dataclass(frozen=True)
class OnlineConfig:
    """Online adaptation from her own drives, with safe information gathering (SPEC 12).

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

    def validate(self) -> "OnlineConfig":
        if self.explore not in EXPLORATION:
            raise ConfigError(f"online.explore: expected one of {', '.join(map(repr, EXPLORATION))}, "
                              f"got {self.explore!r}")
        check_positive_ints("online", self, ("steps", "samples"))
        check_positive_floats("online", self, ("prior",))
        for k in ("weight", "margin", "replan_tol"):
            if not finite(getattr(self, k)) or getattr(self, k) < 0:
                raise ConfigError(f"online.{k}: expected a number >= 0, got {getattr(self, k)!r}")
        if not finite(self.epsilon) or not 0 <= self.epsilon <= 1:
            raise ConfigError(f"online.epsilon: expected a number in [0, 1], got {self.epsilon!r}")
        if not self.mixes or any(not finite(m) or not 0 < m < 0.5 for m in self.mixes):
            raise ConfigError(f"online.mixes: expected numbers in (0, 0.5) (the plan's action keeps the larger "
                              f"weight), got {list(self.mixes)!r}")
        return self


GRID_PRECISIONS = ("float64", "float32")
"""``solver.grid``: the precision of the leader solver's grid values."""
SOLVER_KERNELS = ("torch", "numba")
"""``solver.kernel``: the implementation of the leader solver's refinement."""


@dataclass(frozen=True)
class SolverConfig:
    """The global solve of the leader subproblem (SPEC 4, paper eq. 8; docs/solver.md), used by the
    DP of training, adaptation, planning and evaluation. The defaults are the solver's (and
    docs/results.md's); ``grid = "float32"`` with ``tolerance = 1e-9`` is the faster setting that
    the leader-solve speed round measured (1.05-1.18x on a meta iteration or a planning step,
    docs/performance.md), with which results move."""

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
    kernel: str = "torch"
    """The refinement's implementation: ``torch`` (batched tensor operations) or ``numba`` (one
    compiled loop per candidate, the optional extra ``.[fast]``; the same search, answers that differ
    by rounding, so results move: docs/performance.md, "The refinement compiled")."""
    warm_every: int = 0
    """Meta-training's guarded warm starts (docs/solver.md, "Guarded warm starts"): each meta iteration's
    leader subproblems solved from the previous iteration's answers, a cold DP every this many iterations;
    0: every DP cold."""

    def require_kernel(self) -> "SolverConfig":
        """Self, or a one-line :class:`ConfigError` where ``kernel = "numba"`` and Numba is not installed
        (checked where a solver is made, after ``--set`` overrides: a checkpoint trained with Numba still
        loads without it, and ``--set solver.kernel=torch`` runs it)."""
        if self.kernel == "numba" and importlib.util.find_spec("numba") is None:
            raise ConfigError("solver.kernel = 'numba' needs Numba, which is not installed: pip install -e .[fast] "
                              "(or --set solver.kernel=torch)")
        return self

    def validate(self) -> "SolverConfig":
        if self.grid not in GRID_PRECISIONS:
            raise ConfigError(f"solver.grid: expected one of {', '.join(map(repr, GRID_PRECISIONS))}, "
                              f"got {self.grid!r}")
        if self.kernel not in SOLVER_KERNELS:
            raise ConfigError(f"solver.kernel: expected one of {', '.join(map(repr, SOLVER_KERNELS))}, "
                              f"got {self.kernel!r}")
        check_positive_ints("solver", self, ("iterations", "top_k", "pool"))
        for k in ("basins", "resolution", "warm_every"):
            v = getattr(self, k)
            if not isinstance(v, int) or isinstance(v, bool) or v < 0:
                raise ConfigError(f"solver.{k}: expected an integer >= 0, got {v!r}")
        if self.resolution > 20:  # 1/20 is 53,130 grid points for 6 leader actions, about 15 times the default
            raise ConfigError(f"solver.resolution: expected 0 (automatic) to 20, got {self.resolution}")
        if not finite(self.tolerance) or not 0 < self.tolerance < 1:
            raise ConfigError(f"solver.tolerance: expected a number in (0, 1), got {self.tolerance!r}")
        if isinstance(self.lp_from, bool) or not isinstance(self.lp_from, (int, float)) or math.isnan(self.lp_from) \
                or self.lp_from <= 0:
            raise ConfigError(f"solver.lp_from: expected a number > 0 (inf: never), got {self.lp_from!r}")
        return self
