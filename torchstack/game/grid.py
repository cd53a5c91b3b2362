"""The simplex grid that gives the leader solver its candidates (docs/solver.md, step 1).

The grid values u^T A y(u) at every point of a simplex grid of spacing 1/r, the best points among
them and the other grid local maxima (one per basin the grid resolves). ``A, B [n, mL, mF]``.
"""
from __future__ import annotations

import math
from functools import lru_cache

import torch


@lru_cache(maxsize=16)
@torch.inference_mode(False)  # kept across calls: a normal tensor, whether the first call solved in inference mode
def _grid_points(m: int, resolution: int) -> torch.Tensor:
    """All points of the simplex in R^m with coordinates in {0, 1/r, ..., 1}: ``[C, m]`` float64."""
    pts = []

    def rec(prefix, left, slots):
        if slots == 1:
            pts.append(prefix + [left])
            return
        for i in range(left, -1, -1):
            rec(prefix + [i], left - i, slots - 1)

    rec([], resolution, m)
    return torch.tensor(pts, dtype=torch.float64) / resolution


@lru_cache(maxsize=16)
@torch.inference_mode(False)
def grid_neighbours(m: int, resolution: int) -> torch.Tensor:
    """Grid neighbours of every point of :func:`_grid_points`: ``[C, m (m - 1)]`` indices.

    The neighbours of a point move 1/r from one coordinate to another; a move that would leave
    the simplex (a coordinate at 0) names the point itself, so comparisons with it are ties.
    """
    pts = torch.round(_grid_points(m, resolution) * resolution).long()  # [C, m]
    base = (resolution + 1) ** torch.arange(m)
    keys = (pts * base).sum(-1)
    order = keys.argsort()
    pairs = [(a, b) for a in range(m) for b in range(m) if a != b]
    moves = torch.zeros(len(pairs), m, dtype=torch.long)
    for i, (a, b) in enumerate(pairs):
        moves[i, a], moves[i, b] = -1, 1
    q = pts[:, None, :] + moves  # [C, M, m]
    inside = (q >= 0).all(-1)
    pos = torch.searchsorted(keys[order], (q.clamp(min=0) * base).sum(-1)).clamp(max=keys.numel() - 1)
    own = torch.arange(pts.shape[0])[:, None].expand_as(inside)
    return torch.where(inside, order[pos], own)


def default_resolution(m: int, budget: int = 3500) -> int:
    """Finest grid resolution r whose simplex grid in R^m has at most ``budget`` points."""
    r = 1
    while math.comb(r + 1 + m - 1, m - 1) <= budget and r < 64:
        r += 1
    return r


def tie_key(f: torch.Tensor, tol: float = 1e-12) -> torch.Tensor:
    """``f`` rounded to a grid of ``tol`` (relative to its scale), so near-ties compare equal."""
    scale = tol * f.abs().amax(-1, keepdim=True).clamp(min=1.0)
    return torch.round(f / scale)


def _grid_order_key(f: torch.Tensor) -> torch.Tensor:
    """An int64 key ``[n, C]`` that orders grid points by value ``f [n, C]``, best last: values equal
    to 1e-12 (relative) are ties and go to the earlier grid point. key = tie * C + (C - 1 - index)
    with tie = :func:`tie_key` (an integer of magnitude <= 1e12, so exact for C < 9e6)."""
    C = f.shape[-1]
    return tie_key(f).long() * C + torch.arange(C - 1, -1, -1, device=f.device)


def _best_grid_points(f: torch.Tensor, k: int) -> torch.Tensor:
    """Indices ``[n, k]`` of the k best grid values ``f [n, C]``, in grid order (ties as
    :func:`_grid_order_key`)."""
    return torch.sort(torch.topk(_grid_order_key(f), k, dim=-1).indices, dim=-1).values


def basin_candidates(f: torch.Tensor, neighbours: torch.Tensor, k: int, extra: int, pool: int):
    """Candidates of :func:`solve_leader`: the ``k`` best grid points, then the best ``extra``
    other grid local maxima among the ``pool`` best points.

    ``f [n, C]`` grid values, ``neighbours [C, M]`` (:func:`grid_neighbours`). A local maximum is
    at least as good as each of its grid neighbours (and better than those earlier in grid
    order, so that a flat top counts once: in :func:`_grid_order_key`, at least each neighbour's
    key): one per basin the grid resolves (the best grid point is one; the k best points can all
    sit in its basin). Returns indices ``[n, k + extra']`` (the k best in grid order, then the
    others in grid order) and ``keep``, True where a slot is used (an instance with fewer other
    local maxima has False slots).
    """
    C = f.shape[-1]
    k, pool = min(k, C), min(max(pool, k), C)
    if extra <= 0 or pool == k:
        idx = _best_grid_points(f, k)
        return idx, torch.ones_like(idx, dtype=torch.bool)
    key = _grid_order_key(f)
    top_key, ranked = torch.topk(key, pool, dim=-1)  # [n, P] best first
    best_k = torch.sort(ranked[:, :k], dim=-1).values
    others = ranked[:, k:]
    nbr = neighbours[others]  # [n, P - k, M]
    is_max = top_key[:, k:] >= key.gather(1, nbr.flatten(1)).view(nbr.shape).amax(-1)
    extra = min(extra, pool - k)
    # the best `extra` local maxima among the others: a stable sort of the flags keeps value order
    pick = torch.sort(is_max.to(torch.int8), dim=-1, descending=True, stable=True).indices[:, :extra]
    chosen, pos = torch.sort(others.gather(1, pick), dim=-1)
    keep = is_max.gather(1, pick).gather(1, pos)
    return torch.cat([best_k, chosen], 1), torch.cat([torch.ones_like(best_k, dtype=torch.bool), keep], 1)


def _grid_values(A, B, grid, lam, chunk_elements: int = 1 << 18):
    """u^T A y(u) at every grid point: ``A, B [n, mL, mF]``, ``grid [C, mL]`` -> ``[n, C]``.

    Layout [n, mF, C] (the small action axis is never the last: reductions over a short last
    axis are slow on CPU), in chunks of instances with about ``chunk_elements`` values each, so
    that the temporaries stay small: large ones are handed back to the OS when freed and
    faulted in again at the next call, which cost as much as the arithmetic.
    """
    n, mL, mF = A.shape
    gT = grid.T.contiguous()
    step = max(1, chunk_elements // (mF * gT.shape[1]))
    out = []
    for i in range(0, n, step):
        a, b = A[i:i + step], B[i:i + step]
        z = torch.mm(b.transpose(1, 2).reshape(-1, mL), gT).view(a.shape[0], mF, -1)
        y = torch.softmax(z.mul_(lam), dim=1)
        w = torch.mm(a.transpose(1, 2).reshape(-1, mL), gT).view(a.shape[0], mF, -1)
        out.append(w.mul_(y).sum(1))
    return torch.cat(out) if len(out) > 1 else out[0]


def grid_screen(A2: torch.Tensor, B2: torch.Tensor, lam: float, options):
    """Step 1 of :func:`~torchstack.game.solver.solve_leader` for ``A2, B2 [n, mL, mF]`` with its
    ``options``: ``(grid [C, mL], its values f [n, C], the resolution r, low)``, f in ``options.grid_dtype``
    where given (``low``: a precision lower than the inputs')."""
    mL = A2.shape[1]
    r = options.resolution or default_resolution(mL)
    grid = _grid_points(mL, r).to(dtype=A2.dtype, device=A2.device)
    low = options.grid_dtype is not None and options.grid_dtype != A2.dtype
    gdt = options.grid_dtype if low else A2.dtype
    return grid, _grid_values(A2.to(gdt), B2.to(gdt), grid.to(gdt), lam), r, low
