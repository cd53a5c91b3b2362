"""Driver models: what the planner learns of the driver, behind one small interface.

A driver model is a pair of pure parts: its parameters (the tabular utility ``[S, mL, mF]`` of
the paper, or the coefficient vector ``w [6]`` of SPEC 10) and a map from parameters to the
utility table ``[S, mL, mF]`` that the DP and the planner use. The training loop, adaptation,
checkpoints and the commands ask the model for these and never test which model it is.

* :class:`TabularModel` (``train.model = "tabular"``, the default): SPEC 6-7, the paper's method.
* :class:`StructuredModel` (``train.model = "features"``): SPEC 10, g_w from the scenario's costs.
"""
from __future__ import annotations

import torch

from .config import AdaptConfig, Config, TrainConfig
from .data import Records
from .distributed import LOCAL
from .features import FeatureModel, features_adapt_iteration, features_meta_iteration, initial_coefficients
from .game import LeaderSolverOptions
from .meta import adapt_iteration, initial_meta_utility, meta_iteration
from .scenario import COEFFICIENTS, Tables

MODELS = ("tabular", "features")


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

    def __init__(self, tables: Tables):
        self.tables = tables

    def initial(self, train: TrainConfig, generator: torch.Generator) -> torch.Tensor:
        """g^L + init_noise * uniform(0, 1) (SPEC 6)."""
        return initial_meta_utility(self.tables, train.init_noise, generator)

    def utility(self, params: torch.Tensor) -> torch.Tensor:
        return params

    def uninformed(self, train: TrainConfig, seed: int) -> torch.Tensor:
        """Where the ``scratch`` scheme adapts from: the zero utility."""
        return torch.zeros_like(self.tables.leader_reward)

    def meta_iteration(self, params, train: list[Records], test: list[Records], alpha, beta, first_order=False,
                       watch=(), options: LeaderSolverOptions = LeaderSolverOptions(), parallel=LOCAL):
        return meta_iteration(self.tables, params, train, test, alpha, beta, first_order, watch, options, parallel)

    def adapt_iteration(self, params, data: Records, alpha: float,
                        options: LeaderSolverOptions = LeaderSolverOptions(), parallel=LOCAL):
        return adapt_iteration(self.tables, params, data, alpha, options, parallel)

    def describe(self, params) -> dict:
        """Scalars to log besides the losses (none for the tabular model)."""
        return {}


class StructuredModel(_StepSizes):
    """SPEC 10: the parameters are w = (c11, c12, c21, c22, c23, c4); the utility is g_w."""

    kind = "features"
    train_keys = ("features_alpha", "features_beta", "features_iterations")
    adapt_key = "features_alpha"

    def __init__(self, tables: Tables):
        self.tables = tables
        self.features = FeatureModel.of(tables)

    def initial(self, train: TrainConfig, generator: torch.Generator) -> torch.Tensor:
        """Every coefficient uniform(0, train.features_init), seeded."""
        return initial_coefficients(generator, train.features_init).to(self.tables.next_state.device)

    def utility(self, params: torch.Tensor) -> torch.Tensor:
        return self.features.utility(params)

    def uninformed(self, train: TrainConfig, seed: int) -> torch.Tensor:
        """Where the ``scratch`` scheme adapts from: the initial w of meta-training with this seed."""
        return self.initial(train, torch.Generator().manual_seed(seed))

    def meta_iteration(self, params, train, test, alpha, beta, first_order=False, watch=(),
                       options: LeaderSolverOptions = LeaderSolverOptions(), parallel=LOCAL):
        return features_meta_iteration(self.features, self.tables, params, train, test, alpha, beta, first_order,
                                       watch, options, parallel)

    def adapt_iteration(self, params, data: Records, alpha: float,
                        options: LeaderSolverOptions = LeaderSolverOptions(), parallel=LOCAL):
        return features_adapt_iteration(self.features, self.tables, params, data, alpha, options, parallel)

    def describe(self, params) -> dict:
        return {f"coefficients/{name}": float(v) for name, v in zip(COEFFICIENTS, params.tolist())}


def model_class(kind: str):
    """The class of the driver model named ``kind`` (``train.model``)."""
    classes = {cls.kind: cls for cls in (TabularModel, StructuredModel)}
    if kind not in classes:
        raise ValueError(f"unknown driver model {kind!r} (choose from {', '.join(MODELS)})")
    return classes[kind]


def driver_model(kind: str, tables: Tables):
    """The driver model named ``kind`` (``train.model``) for a scenario's tables."""
    return model_class(kind)(tables)


def model_of(config: Config, tables: Tables):
    return driver_model(config.train.model, tables)
