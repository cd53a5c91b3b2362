"""Adaptation of the meta utility to one driver (SPEC.md section 7, paper Alg. 3)."""
from __future__ import annotations

import torch

from .config import AdaptConfig
from .data import Records
from .game import LeaderSolverOptions
from .meta import adapt_iteration
from .scenario import Tables


def adapt_utility(tables: Tables, g_meta: torch.Tensor, pool: Records, options: AdaptConfig,
                  generator: torch.Generator, solver: LeaderSolverOptions = LeaderSolverOptions(),
                  progress=None) -> torch.Tensor:
    """Alg. 3: C iterations, each on K trees drawn (without replacement) from ``pool``.

    ``pool`` holds the rows of one driver type; ``g_meta [S, mL, mF]`` is not modified.
    Returns the adapted utility g^F_theta ``[S, mL, mF]``.
    """
    trees = torch.unique(pool.tree)
    if trees.numel() == 0:
        raise ValueError("adaptation needs at least one decision tree of the driver")
    k = min(options.trees, trees.numel())
    g = g_meta.detach().clone()
    for _ in range(options.iterations):
        chosen = trees[torch.randperm(trees.numel(), generator=generator)[:k].to(trees.device)]
        g = adapt_iteration(tables, g, pool.select(torch.isin(pool.tree, chosen)), options.alpha, solver)
        if progress is not None:
            progress()
    return g
