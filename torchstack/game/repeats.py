"""Repeats the leader solver computes once (torchstack.game.solver): equal instances of a batch, and
candidates of one instance that meet after their first refinement step. Pure tensor functions."""
from __future__ import annotations

import torch


def _drop_repeats(active: torch.Tensor, groups: torch.Tensor, u: torch.Tensor, alias: torch.Tensor) -> torch.Tensor:
    """``active`` without the rows that sit exactly where an earlier active row of their group
    sits; ``alias`` (in place) points each dropped row at that earlier row."""
    key = torch.cat([groups[active, None].to(u.dtype), u[active]], 1)
    _, inverse = torch.unique(key, dim=0, return_inverse=True)
    pos = torch.arange(active.numel(), device=u.device)
    first = torch.full((int(inverse.max()) + 1,), active.numel(), dtype=torch.long, device=u.device)
    rep = first.scatter_reduce(0, inverse, pos, "amin")[inverse]  # position of the first row with the same key
    repeat = rep != pos
    alias[active[repeat]] = active[rep[repeat]]
    return active[~repeat]


def _distinct_instances(A: torch.Tensor, B: torch.Tensor, allowed: torch.Tensor | None = None):
    """``(first [d], inverse [n])`` where ``A, B [n, mL, mF]`` repeat instances (A and B both equal, and
    the faces ``allowed [n, mL]`` where given):
    the first row of each distinct instance, in row order, and which of them each row is;
    ``(None, None)`` where all rows are distinct. (In the planner's DP stages about 1 state in 11
    has the composites of another: the same road ahead and the same values.)"""
    n = A.shape[0]
    if n < 2:
        return None, None
    parts = [A.detach().flatten(1), B.detach().flatten(1)] + ([] if allowed is None else [allowed.to(A.dtype)])
    _, inverse = torch.unique(torch.cat(parts, 1), dim=0, return_inverse=True)
    d = int(inverse.max()) + 1
    if d == n:
        return None, None
    rows = torch.arange(n, device=A.device)
    first = torch.full((d,), n, dtype=torch.long, device=A.device).scatter_reduce(0, inverse, rows, "amin")
    order = torch.argsort(first)  # the distinct instances in the order of their first rows
    rank = torch.empty_like(order).scatter_(0, order, torch.arange(d, device=A.device))
    return first[order], rank[inverse]
