"""Adaptation of the meta model to one driver (SPEC.md sections 7 and 10, paper Alg. 3)."""
from __future__ import annotations

import torch

from ..config import AdaptConfig
from ..game.distributed import LOCAL
from ..game.scenario import Tables
from ..game.solver import LeaderSolverOptions
from .data import Records
from .meta import tree_map
from .models import TabularModel


def adapt_parameters(model, params_meta: torch.Tensor, pool: Records, options: AdaptConfig,
                     generator: torch.Generator, solver: LeaderSolverOptions = LeaderSolverOptions(),
                     progress=None, alpha: float | None = None, parallel=LOCAL) -> torch.Tensor:
    """Alg. 3 for any driver model (``torchstack.learn.models``): C iterations, each on K trees drawn
    (without replacement) from ``pool``, the rows of one driver type.

    ``params_meta`` (the tabular utility ``[S, mL, mF]``, w ``[6]`` or the residual model's (w, r))
    is not modified; the step size is the model's (``adapt.alpha`` / ``adapt.features_alpha``,
    with ``adapt.residual_alpha`` for r) unless ``alpha`` is given.
    ``parallel`` shards each iteration's DP (``torchstack.game.distributed``). Returns the adapted parameters.
    """
    trees = torch.unique(pool.tree)
    if trees.numel() == 0:
        raise ValueError("adaptation needs at least one decision tree of the driver")
    alpha = model.adapt_alpha(options) if alpha is None else alpha
    k = min(options.trees, trees.numel())
    p = tree_map(lambda t: t.detach().clone(), params_meta)
    for _ in range(options.iterations):
        chosen = trees[torch.randperm(trees.numel(), generator=generator)[:k].to(trees.device)]
        p = model.adapt_iteration(p, pool.select(torch.isin(pool.tree, chosen)), alpha, solver, parallel)
        if progress is not None:
            progress()
    return p


def adapt_utility(tables: Tables, g_meta: torch.Tensor, pool: Records, options: AdaptConfig,
                  generator: torch.Generator, solver: LeaderSolverOptions = LeaderSolverOptions(),
                  progress=None) -> torch.Tensor:
    """Alg. 3 for the tabular model: the adapted utility g^F_theta ``[S, mL, mF]``."""
    return adapt_parameters(TabularModel(tables), g_meta, pool, options, generator, solver, progress)
