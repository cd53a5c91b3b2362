"""Driver models: what the planner learns of the driver, behind one small interface.

A driver model is a pair of pure parts: its parameters (the tabular utility ``[S, mL, mF]`` of
the paper, the coefficient vector ``w [6]`` of SPEC 10, or the residual model's pair
``(w [6], r [S, mL, mF])`` of SPEC 11) and a map from parameters to the utility table
``[S, mL, mF]`` that the DP and the planner use. The training loop, adaptation, checkpoints and
the commands ask the model for these and never test which model it is.

* :class:`ResidualModel` (``train.model = "residual"``, the default): SPEC 11, g_w + r.
* :class:`StructuredModel` (``train.model = "features"``): SPEC 10, g_w from the scenario's costs.
* :class:`TabularModel` (``train.model = "tabular"``, ``configs/paper.toml``): SPEC 6-7, the paper's method.
"""
from __future__ import annotations

import torch

from ..config import MODELS, AdaptConfig, Config, TrainConfig
from ..game.distributed import LOCAL
from ..game.layouts import draws_on_roads, leader_coefficients, training_roads
from ..game.scenario import COEFFICIENTS, Tables, coefficient_jacobian, utility_from_coefficients
from ..game.solver import LeaderSolverOptions
from ..game.warm import COLD
from .data import Records
from .engagement import Engaged, engagement_logit, planner_sigma
from .features import (
    FeatureModel,
    Structure,
    features_adapt_iteration,
    features_meta_iteration,
    initial_coefficients,
    split,
    structured_utility,
)
from .layouts import roads_adapt_iteration, roads_meta_iteration
from .meta import adapt_iteration, initial_meta_utility, meta_iteration, tree_map


def params_to(params, device):
    """A model's parameters (a tensor or a tuple of tensors) on ``device``."""
    return tree_map(lambda p: p.to(device), params)


def params_finite(params) -> bool:
    """True when every number of a model's parameters is finite."""
    found = []
    tree_map(found.append, params)
    return all(bool(torch.isfinite(p).all()) for p in found)


class _StepSizes:
    """The config keys of a model's step sizes, and their values (the one place that names them)."""

    train_keys: tuple
    """The ``train`` keys of the inner and outer step sizes and the iteration count."""
    adapt_key: str
    """The ``adapt`` key of the adaptation step size."""

    @classmethod
    def steps(cls, train: TrainConfig) -> tuple:
        """(alpha, beta, iterations) of meta-learning."""
        return tuple(getattr(train, k) for k in cls.train_keys)

    @classmethod
    def adapt_alpha(cls, adapt: AdaptConfig) -> float:
        return getattr(adapt, cls.adapt_key)


class TabularModel(_StepSizes):
    """The paper's model: the parameters are the utility table itself (SPEC 6-7)."""

    kind = "tabular"
    train_keys = ("alpha", "beta", "iterations")
    adapt_key = "alpha"

    def __init__(self, tables: Tables, train: TrainConfig | None = None, roads: tuple | None = None):
        self.tables = tables
        self.roads = None  # its table is of one road without vehicles: [layouts] and trees among traffic refuse it

    def initial(self, train: TrainConfig, generator: torch.Generator) -> torch.Tensor:
        """g^L + init_noise * uniform(0, 1) (SPEC 6)."""
        return initial_meta_utility(self.tables, train.init_noise, generator)

    def utility(self, params: torch.Tensor) -> torch.Tensor:
        return params

    def uninformed(self, train: TrainConfig, seed: int) -> torch.Tensor:
        """Where the ``scratch`` scheme adapts from: the zero utility."""
        return torch.zeros_like(self.tables.leader_reward)

    def meta_iteration(self, params, train: list[Records], test: list[Records], alpha, beta, first_order=False,
                       watch=(), options: LeaderSolverOptions = LeaderSolverOptions(), parallel=LOCAL, warm=COLD):
        """One meta iteration (Alg. 1-2); ``warm``: the training loop's warm starts
        (:class:`~torchstack.game.warm.WarmStarts`)."""
        return meta_iteration(self.tables, params, train, test, alpha, beta, first_order, watch, options, parallel,
                              warm)

    def adapt_iteration(self, params, data: Records, alpha: float,
                        options: LeaderSolverOptions = LeaderSolverOptions(), parallel=LOCAL):
        return adapt_iteration(self.tables, params, data, alpha, options, parallel)

    def utility_at(self, params, states: torch.Tensor) -> torch.Tensor:
        """``[N, mL, mF]`` the utility's rows at ``states [N]`` (differentiable in ``params``)."""
        return params[states]

    learns_coefficients = False
    """Its parameters hold no cost coefficients (it learns the table whole)."""

    def coefficients(self, params) -> torch.Tensor:
        """``[6]``: the coefficients it sees vehicles with (SPEC 14), the leader's: it learns none of its own."""
        return leader_coefficients(self.tables)

    def on(self, tables: Tables) -> "TabularModel":
        """The same model on other tables of the same size (a world's: the same parameters plan there)."""
        return TabularModel(tables)

    def prior_part(self, params) -> torch.Tensor:
        """What online adaptation's prior holds near the meta parameters (SPEC 12): the table."""
        return params

    def sigma(self, params) -> tuple:
        """What the planner assumes of her decisions: the scenario's sigma (SPEC 17: no engagement to learn)."""
        return tuple(self.tables.config.sigma)

    def engagement(self, params) -> None:
        """No learned engagement (SPEC 17): s stays at the scenario's sigma."""
        return None

    def describe(self, params) -> dict:
        """Scalars to log besides the losses (none for the tabular model)."""
        return {}

    def checkpoint_fields(self, params) -> dict:
        """What a checkpoint keeps besides the utility table (the tabular model's parameters are it)."""
        return {}


class StructuredModel(_StepSizes):
    """SPEC 10: the parameters are w = (c11, c12, c21, c22, c23, c4); the utility is g_w."""

    kind = "features"
    train_keys = ("features_alpha", "features_beta", "features_iterations")
    adapt_key = "features_alpha"

    def __init__(self, tables: Tables, train: TrainConfig | None = None, roads: tuple | None = None):
        self.tables = tables
        self.features = FeatureModel.of(tables)
        train = train or TrainConfig()
        self.structure = Structure(radius=train.trust_region, penalty=train.residual_penalty)
        self.engaged = train.engagement == "learned"
        """Whether the parameters carry her engagement s_t (SPEC 17: :class:`~torchstack.learn.features.Engaged`)."""
        self.engagement_init = train.engagement_init
        self.roads = roads
        """The roads its trees are drawn on (``torchstack.learn.layouts``), or None: the scenario's own
        road without traffic, every tree at step 0 (SPEC 10's rows)."""

    def initial(self, train: TrainConfig, generator: torch.Generator):
        """Every coefficient uniform(0, train.features_init), seeded (and s_t = train.engagement_init)."""
        return self.engage(initial_coefficients(generator, train.features_init).to(self.tables.next_state.device))

    def engage(self, core, engagement: torch.Tensor | None = None):
        """``core`` (w, or (w, r)) with her engagement where the model learns one: ``engagement [T]`` (s_t;
        default ``train.engagement_init`` at every stage)."""
        if not self.engaged:
            return core
        T = self.tables.config.horizon
        s = torch.full((T,), self.engagement_init, dtype=torch.float64) if engagement is None else engagement
        return Engaged(core, torch.logit(s.to(torch.float64)).to(self.tables.next_state.device))

    core_steps = classmethod(_StepSizes.steps.__func__)
    core_adapt_alpha = classmethod(_StepSizes.adapt_alpha.__func__)

    def steps(self, train: TrainConfig) -> tuple:
        """(alpha, beta, iterations) of meta-learning; with her engagement, each step size a pair (core's, s's)."""
        alpha, beta, total = self.core_steps(train)
        if self.engaged:
            return (alpha, train.engagement_alpha), (beta, train.engagement_beta), total
        return alpha, beta, total

    def adapt_alpha(self, adapt: AdaptConfig):
        alpha = self.core_adapt_alpha(adapt)
        return (alpha, adapt.engagement_alpha) if self.engaged else alpha

    def utility(self, params) -> torch.Tensor:
        return structured_utility(self.features, params)

    def sigma(self, params) -> tuple:
        """What the planner assumes of her decisions: the learned engagement s_t, else the scenario's sigma."""
        return planner_sigma(params, self.tables.config.sigma)

    def engagement(self, params) -> torch.Tensor | None:
        """``[T]`` the learned s_t, or None where the model keeps s at the scenario's sigma."""
        rho = engagement_logit(params)
        return None if rho is None else torch.sigmoid(rho.detach())

    @property
    def step_radius(self) -> float:
        """The trust region on each step of the coefficients w (``train.trust_region``; 0: none)."""
        return self.structure.radius

    def uninformed(self, train: TrainConfig, seed: int) -> torch.Tensor:
        """Where the ``scratch`` scheme adapts from: the initial w of meta-training with this seed."""
        return self.initial(train, torch.Generator().manual_seed(seed))

    def meta_iteration(self, params, train, test, alpha, beta, first_order=False, watch=(),
                       options: LeaderSolverOptions = LeaderSolverOptions(), parallel=LOCAL, warm=COLD):
        if self.roads is not None:  # one DP per road: cold
            return roads_meta_iteration(self.roads, self.features.c3, params, train, test, alpha, beta, first_order,
                                        watch, options, parallel, self.structure)
        return features_meta_iteration(self.features, self.tables, params, train, test, alpha, beta, first_order,
                                       watch, options, parallel, self.structure, warm)

    def adapt_iteration(self, params, data: Records, alpha: float,
                        options: LeaderSolverOptions = LeaderSolverOptions(), parallel=LOCAL):
        if self.roads is not None:
            return roads_adapt_iteration(self.roads, self.features.c3, params, data, alpha, options, parallel,
                                         self.structure)
        return features_adapt_iteration(self.features, self.tables, params, data, alpha, options, parallel,
                                        self.structure)

    learns_coefficients = True
    """Its parameters hold the cost coefficients w (reports show them beside hers)."""

    def coefficients(self, params) -> torch.Tensor:
        """w ``[6]``: the cost coefficients the model has learned."""
        return split(params)[0]

    def on(self, tables: Tables):
        """The same model on other tables (a world's: the same parameters plan there; its trees' roads stay here)."""
        out = type(self)(tables)
        out.structure, out.engaged, out.engagement_init = self.structure, self.engaged, self.engagement_init
        return out

    def with_coefficients(self, params, w: torch.Tensor):
        """The parameters with w replaced (what the information criterion differentiates)."""
        return params._replace(core=w) if isinstance(params, Engaged) else w

    def prior_part(self, params) -> torch.Tensor:
        """What online adaptation's prior holds near the meta parameters: w (r has its penalty)."""
        return self.coefficients(params)

    def utility_at(self, params, states: torch.Tensor) -> torch.Tensor:
        w, r = split(params)
        f = self.features
        g = utility_from_coefficients(f.terms.at(states), w, f.c3, f.obstacles)
        return g if r is None else g + r[states]

    def coefficient_jacobian(self, params, states: torch.Tensor) -> torch.Tensor:
        """d g_hat / d w ``[N, mL, mF, 6]`` at ``states [N]`` (r does not depend on w)."""
        f = self.features
        return coefficient_jacobian(f.terms.at(states), self.coefficients(params), f.obstacles)

    def project(self, params):
        return self.structure.project(params)

    def describe(self, params) -> dict:
        out = {f"coefficients/{name}": float(v) for name, v in zip(COEFFICIENTS, self.coefficients(params).tolist())}
        s = self.engagement(params)
        return out if s is None else {**out, **{f"engagement/s{t}": float(v) for t, v in enumerate(s.tolist())}}

    def checkpoint_fields(self, params) -> dict:
        rho = engagement_logit(params)
        out = {"coefficients": self.coefficients(params).detach().cpu()}
        if rho is None:
            return out
        return {**out, "engagement": torch.sigmoid(rho.detach()).cpu(), "engagement_logit": rho.detach().cpu()}


class ResidualModel(StructuredModel):
    """SPEC 11: g_hat = g_w + r, the parameters (w [6], r [S, mL, mF]); r has zero mean over the
    driver's actions b in every (x, a) row (the offsets no data identify come from g_w), starts at
    0 and is held to 0 by ``train.residual_penalty`` where the data are thin."""

    kind = "residual"
    train_keys = (("features_alpha", "residual_alpha"), ("features_beta", "residual_beta"), "features_iterations")
    adapt_key = "features_alpha"

    @classmethod
    def core_steps(cls, train: TrainConfig) -> tuple:
        """((alpha_w, alpha_r), (beta_w, beta_r), iterations)."""
        def pick(k):
            return tuple(getattr(train, n) for n in k) if isinstance(k, tuple) else getattr(train, k)
        return tuple(pick(k) for k in cls.train_keys)

    @classmethod
    def core_adapt_alpha(cls, adapt: AdaptConfig) -> tuple:
        return (adapt.features_alpha, adapt.residual_alpha)

    def initial(self, train: TrainConfig, generator: torch.Generator):
        """w as the features model's (seeded), r = 0 (and s_t = train.engagement_init)."""
        w = initial_coefficients(generator, train.features_init).to(self.tables.next_state.device)
        return self.engage((w, torch.zeros_like(self.tables.leader_reward)))

    def with_coefficients(self, params, w: torch.Tensor):
        if isinstance(params, Engaged):
            return params._replace(core=(w, params.core[1]))
        return (w, params[1])

    def describe(self, params) -> dict:
        r = split(params)[1]
        return {**super().describe(params), "residual/rms": float(r.pow(2).mean().sqrt()),
                "residual/max": float(r.abs().max())}

    def checkpoint_fields(self, params) -> dict:
        return {**super().checkpoint_fields(params), "residual": split(params)[1].detach().cpu()}


def model_class(kind: str):
    """The class of the driver model named ``kind`` (``train.model``)."""
    classes = {cls.kind: cls for cls in (TabularModel, StructuredModel, ResidualModel)}
    if kind not in classes:
        raise ValueError(f"unknown driver model {kind!r} (choose from {', '.join(MODELS)})")
    return classes[kind]


def driver_model(kind: str, tables: Tables, train: TrainConfig | None = None, roads: tuple | None = None):
    """The driver model named ``kind`` (``train.model``) for a scenario's tables; ``train``: the run's
    training options (the structured models' trust region and penalty; default: the defaults); ``roads``:
    those its trees are drawn on (:func:`model_of`)."""
    return model_class(kind)(tables, train, roads)


def model_of(config: Config, tables: Tables):
    """The run's driver model, learning from trees drawn where ``config`` draws them: on the scenario's own
    road (``tables``) or its random ``[layouts]``, at the layouts' start steps, among the traffic."""
    roads = training_roads(config, tables) if draws_on_roads(config) else None
    return driver_model(config.train.model, tables, config.train, roads)
