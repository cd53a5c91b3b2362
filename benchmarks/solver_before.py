"""The leader solver as it was before issue 20 (torchstack/game/solver.py at the move out of game.py), kept for
bench.py --solver before: the side-by-side baseline of docs/performance.md. Not used by the package.

The leader subproblem of SPEC.md section 4 (paper eq. 8), solved globally in a batch.

max over u in the simplex of f(u) = u^T A y(u), y(u) = softmax(lam B^T u), for composite
utilities ``A, B [..., mL, mF]``; a strategy ``u`` is ``[..., mL]``. Pure tensor functions.

* :func:`leader_objective`, :func:`leader_derivatives` -- f, its gradient and its Hessian.
* :func:`solve_leader` -- the global solve: grid candidates, then a monotone refinement
  (docs/solver.md).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import torch


def leader_objective(A: torch.Tensor, B: torch.Tensor, u: torch.Tensor, lam: float) -> torch.Tensor:
    """u^T A y(u), the leader subproblem's objective (eq. 8). ``u [..., mL]`` -> ``[...]``."""
    y = torch.softmax(lam * torch.einsum("...ab,...a->...b", B, u), dim=-1)
    return torch.einsum("...a,...ab,...b->...", u, A, y)


def leader_derivatives(A: torch.Tensor, B: torch.Tensor, u: torch.Tensor, lam: float):
    """f(u) = u^T A y(u), its gradient and its Hessian, for ``u [N, mL]``, ``A, B [N, mL, mF]``.

    With y = softmax(lam B^T u), D = diag(y) - y y^T, w = A^T u and r = D w = y * (w - f):
    grad = A y + lam B r and Hess = lam (A D B^T + B D A^T) + lam^2 B M B^T,
    M = diag(r) - r y^T - y r^T (the derivative of D w in z = lam B^T u at fixed w).
    Returns ``(f [N], grad [N, mL], Hess [N, mL, mL])``.
    """
    y = torch.softmax(lam * torch.einsum("nab,na->nb", B, u), dim=-1)
    w = torch.einsum("nab,na->nb", A, u)
    f = (w * y).sum(-1)
    r = y * (w - f.unsqueeze(-1))
    grad = torch.einsum("nab,nb->na", A, y) + lam * torch.einsum("nab,nb->na", B, r)
    Bt = B.transpose(1, 2)
    D = torch.diag_embed(y) - y.unsqueeze(-1) * y.unsqueeze(-2)
    ADB = lam * (A @ D @ Bt)
    M = torch.diag_embed(r) - r.unsqueeze(-1) * y.unsqueeze(-2) - y.unsqueeze(-1) * r.unsqueeze(-2)
    hess = ADB + ADB.transpose(1, 2) + lam * lam * (B @ M @ Bt)
    return f, grad, hess


# --------------------------------------------------------------------------- leader subproblem


def project_simplex(v: torch.Tensor) -> torch.Tensor:
    """Euclidean projection of ``v [..., n]`` onto the probability simplex.

    With s = v sorted descending, theta = max over the j with s_j > (s_1 + ... + s_j - 1) / j of
    that ratio; the projection is max(v - theta, 0).
    """
    n = v.shape[-1]
    s, _ = torch.sort(v, dim=-1, descending=True)
    ratio = (s.cumsum(-1) - 1.0) / torch.arange(1, n + 1, dtype=v.dtype, device=v.device)
    ratio = torch.where(s > ratio, ratio, torch.full_like(ratio, -float("inf")))
    return (v - ratio.amax(-1, keepdim=True)).clamp(min=0.0)


@lru_cache(maxsize=16)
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
def _grid_neighbours(m: int, resolution: int) -> torch.Tensor:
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


@dataclass(frozen=True)
class LeaderSolverOptions:
    """Candidate grid and refinement of :func:`solve_leader` (docs/solver.md).

    The objective is non-convex and, at lam = 10, sharp; a single start or a fixed step fails
    (SPEC 4). The solver evaluates a full simplex grid (vertices and edges included), takes as
    candidates its ``top_k`` best points and up to ``basins`` other grid local maxima (points at
    least as good as each of their grid neighbours: one per basin the grid resolves) among its
    ``pool`` best points, and refines each by a monotone search: at every iteration it tries
    projected gradient steps, steps along the gradient within the current face of the simplex
    (up to its boundary), and regularized Newton steps within that face, and keeps the best
    trial only if it gains (never a step down).
    """

    resolution: int | None = None
    """Grid resolution 1/r; None picks the finest grid of at most ~3500 points (r = 10 for mL = 6)."""
    top_k: int = 8
    """The best grid points refined per instance."""
    basins: int = 4
    """At most this many more candidates: the best other grid local maxima among the ``pool``
    best points (issue 13: the ``top_k`` best can all sit in one basin). 0: the solver before."""
    pool: int = 128
    """The best grid points among which the other local maxima are looked for."""
    basin_margin: float = 1e-9
    """Another local maximum's refined value replaces the best grid points' only if higher by
    more than this (relative): a rounding tie keeps the answer of the ``top_k`` best points."""
    iterations: int = 60
    """Refinement iterations at most (a candidate stops when no trial gains; most stop within 15)."""
    steps: tuple = (1e-4, 3e-4, 1e-3, 3e-3, 1e-2, 3e-2, 0.1, 0.3, 1.0, 3.0)
    """Projected gradient steps u + s grad, projected onto the simplex (these change the face)."""
    face_fractions: tuple = (1.0, 0.5, 0.2, 0.1, 0.03, 0.01, 1e-3, 1e-4)
    """Steps along the gradient within the face, as fractions of the step that reaches its boundary."""
    newton_shifts: tuple = (0.0, 1e-3, 1e-2, 0.1, 1.0)
    """Newton steps within the face with the Hessian shifted by -mu I, mu = shift * max|H|."""
    newton_factors: tuple = (1.0, 0.5)
    """Each Newton step is tried at these multiples."""
    tolerance: float = 1e-12
    """A step is taken only if it gains more than this (relative); a candidate stops when none does."""


_ZERO = 1e-15  # coordinates at or below this are on the face's boundary (projection rounding)


def _tie_key(f: torch.Tensor, tol: float = 1e-12) -> torch.Tensor:
    """``f`` rounded to a grid of ``tol`` (relative to its scale), so near-ties compare equal."""
    scale = tol * f.abs().amax(-1, keepdim=True).clamp(min=1.0)
    return torch.round(f / scale)


def _grid_order_key(f: torch.Tensor) -> torch.Tensor:
    """An int64 key ``[n, C]`` that orders grid points by value ``f [n, C]``, best last: values equal
    to 1e-12 (relative) are ties and go to the earlier grid point. key = tie * C + (C - 1 - index)
    with tie = :func:`_tie_key` (an integer of magnitude <= 1e12, so exact for C < 9e6)."""
    C = f.shape[-1]
    return _tie_key(f).long() * C + torch.arange(C - 1, -1, -1, device=f.device)


def _best_grid_points(f: torch.Tensor, k: int) -> torch.Tensor:
    """Indices ``[n, k]`` of the k best grid values ``f [n, C]``, in grid order (ties as
    :func:`_grid_order_key`)."""
    return torch.sort(torch.topk(_grid_order_key(f), k, dim=-1).indices, dim=-1).values


def _basin_candidates(f: torch.Tensor, neighbours: torch.Tensor, k: int, extra: int, pool: int):
    """Candidates of :func:`solve_leader`: the ``k`` best grid points, then the best ``extra``
    other grid local maxima among the ``pool`` best points.

    ``f [n, C]`` grid values, ``neighbours [C, M]`` (:func:`_grid_neighbours`). A local maximum is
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


def _face_newton_directions(grad, hess, free, shifts):
    """Newton directions within the face of the simplex, for several Hessian shifts.

    On the face (coordinates ``free`` [N, m] as 0/1), solve (H - mu I) d + nu 1 = -grad with
    1^T d = 0 and d = 0 off the face, mu = shift * max|H_face|: shift 0 is Newton's step, larger
    shifts bend it toward the face gradient (a trust region in one batched solve). Directions
    are scaled to max|d| <= 1; a singular system gives d = 0. Returns ``[N, m, R]``.
    """
    N, m = grad.shape
    R = shifts.numel()
    mask2 = free.unsqueeze(-1) * free.unsqueeze(-2)
    Hf = hess * mask2
    mu = Hf.abs().amax((-1, -2)).clamp(min=1e-12)[:, None] * shifts  # [N, R]
    K = torch.zeros(N, R, m + 1, m + 1, dtype=grad.dtype, device=grad.device)
    K[..., :m, :m] = (Hf + torch.diag_embed(1 - free)).unsqueeze(1) - mu[..., None, None] * torch.diag_embed(free).unsqueeze(1)
    K[..., :m, m] = free.unsqueeze(1)
    K[..., m, :m] = free.unsqueeze(1)
    rhs = torch.cat([-grad * free, torch.zeros_like(grad[:, :1])], -1).unsqueeze(1).expand(N, R, m + 1)
    sol, info = torch.linalg.solve_ex(K, rhs)
    d = sol[..., :m] * free.unsqueeze(1)
    ok = (info == 0).unsqueeze(-1) & torch.isfinite(d).all(-1, keepdim=True)
    d = torch.where(ok, d, torch.zeros_like(d))
    return (d / d.abs().amax(-1, keepdim=True).clamp(min=1.0)).transpose(1, 2)


def _trial_points(A, B, u, lam, steps, fractions, shifts, factors):
    """The refinement's trial points for candidates ``u [N, m]``: ``[N, m, E]`` on the simplex."""
    _, grad, hess = leader_derivatives(A, B, u, lam)
    free = (u > _ZERO).to(u.dtype)
    g_face = (grad - (grad * free).sum(-1, keepdim=True) / free.sum(-1, keepdim=True)) * free
    # the longest step along g_face that stays in the face: the first free coordinate to reach 0
    reach = torch.where(g_face < 0, u / (-g_face).clamp(min=1e-300), torch.full_like(u, float("inf")))
    t_max = reach.amin(-1, keepdim=True)
    t_max = torch.where(torch.isfinite(t_max), t_max, torch.zeros_like(t_max))
    ue = u.unsqueeze(-1)
    parts = [ue + grad.unsqueeze(-1) * steps, ue + g_face.unsqueeze(-1) * (t_max * fractions).unsqueeze(1)]
    if shifts.numel():
        d = _face_newton_directions(grad, hess, free, shifts)  # [N, m, R]
        parts.append((ue.unsqueeze(-1) + d.unsqueeze(-1) * factors).flatten(2))
    trial = project_simplex(torch.cat(parts, -1).transpose(1, 2)).transpose(1, 2)
    return torch.where(trial > _ZERO, trial, torch.zeros_like(trial))


def _objective_columns(A, B, u, lam):
    """u^T A y(u) for the columns of ``u [N, m, E]`` with ``A, B [N, m, m]``: ``[N, E]``."""
    y = torch.softmax(lam * torch.bmm(B.transpose(1, 2), u), dim=1)
    return (torch.bmm(A.transpose(1, 2), u) * y).sum(1)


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


def refine_candidates(A: torch.Tensor, B: torch.Tensor, u: torch.Tensor, fu: torch.Tensor, lam: float,
                      options: LeaderSolverOptions = LeaderSolverOptions(), groups: torch.Tensor | None = None):
    """The refinement of :func:`solve_leader`: one candidate strategy per row.

    ``A, B [N, mL, mF]``, start points ``u [N, mL]`` on the simplex with their values ``fu [N]``.
    Each iteration keeps, per row, the best of the trial points if it gains; only rows that
    gained last time are worked on (one that did not would try the same points again).
    ``groups [N]`` (optional) names rows of the same instance (equal A, B): a row whose first step
    reaches exactly the point of an earlier row of its group (about half of them do: neighbouring
    grid points step to the same vertex or face point) would repeat that row's steps, so it stops
    there and takes that row's result at the end (the same result, computed once).
    Returns the refined ``(u [N, mL], fu [N])`` (new tensors).
    """
    u, fu = u.clone(), fu.clone()
    N, mL = u.shape
    consts = [torch.tensor(c, dtype=A.dtype, device=A.device)
              for c in (options.steps, options.face_fractions, options.newton_shifts, options.newton_factors)]
    active = torch.arange(N, device=A.device)
    alias = torch.arange(N, device=A.device)  # the row whose result each row takes
    for it in range(options.iterations):
        if not active.numel():
            break
        if groups is not None and it == 1:  # the first step sends neighbouring starts to the same point
            active = _drop_repeats(active, groups, u, alias)
        Aa, Ba = A[active], B[active]
        cand = _trial_points(Aa, Ba, u[active], lam, *consts)  # [Na, mL, E]
        best_f, best_e = _objective_columns(Aa, Ba, cand, lam).max(-1)
        fa = fu[active]
        better = best_f > fa + options.tolerance * fa.abs().clamp(min=1.0)
        active = active[better]
        u[active] = cand[better].gather(2, best_e[better].view(-1, 1, 1).expand(-1, mL, 1)).squeeze(2)
        fu[active] = best_f[better]
    if groups is not None:  # repeats are dropped once, so an alias is never itself dropped
        u, fu = u[alias], fu[alias]
    return u, fu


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


def solve_leader(A: torch.Tensor, B: torch.Tensor, lam: float,
                 options: LeaderSolverOptions = LeaderSolverOptions()):
    """Solve max_{u in simplex} u^T A y(u), y(u) = softmax(lam B^T u), for a whole batch (eq. 8).

    Args:
        A: ``[..., mL, mF]`` the leader's composite utility.
        B: ``[..., mL, mF]`` the driver's composite utility.
        lam: bounded rationality lambda.
    Returns:
        ``(value [...], strategy [..., mL])``; every strategy lies on the simplex. Deterministic:
        the same inputs give the same strategy (ties go to the earliest of the best grid points,
        then to the earliest of the other local maxima).
    """
    A, B = torch.broadcast_tensors(A, B)
    mL = A.shape[-2]
    batch = A.shape[:-2]
    A2 = A.reshape(-1, *A.shape[-2:])
    B2 = B.reshape(-1, *B.shape[-2:])
    n = A2.shape[0]
    r = options.resolution or default_resolution(mL)
    grid = _grid_points(mL, r).to(dtype=A.dtype, device=A.device)  # [C, mL]
    f = _grid_values(A2, B2, grid, lam)  # [n, C]
    idx, keep = _basin_candidates(f, _grid_neighbours(mL, r).to(A.device), options.top_k, options.basins,
                                  options.pool)
    k = idx.shape[1]  # [n, k] candidates (deterministic order, see _basin_candidates); keep: which are used
    rows = keep.flatten().nonzero().squeeze(-1)
    inst = rows // k
    f_idx = f.gather(1, idx).flatten()
    u_c, f_c = refine_candidates(A2[inst], B2[inst], grid[idx.flatten()[rows]], f_idx[rows], lam, options, groups=inst)
    fu = f_idx.index_copy(0, rows, f_c).view(n, k)
    u = grid.new_zeros(n * k, mL).index_copy(0, rows, u_c).view(n, k, mL)
    k0 = min(options.top_k, k)
    best = _tie_key(fu[:, :k0]).argmax(-1)  # the first of the (near-)maxima, in grid order
    if k > k0:  # another basin's maximum, if it is higher by more than basin_margin (relative)
        others = torch.where(keep[:, k0:], fu[:, k0:], torch.full_like(fu[:, k0:], -math.inf))
        alt_f, alt = others.max(-1)  # the first of equal ones
        top_f = fu.gather(1, best[:, None]).squeeze(-1)
        best = torch.where(alt_f > top_f + options.basin_margin * top_f.abs().clamp(min=1.0), alt + k0, best)
    value = fu.gather(-1, best[:, None]).squeeze(-1)
    strategy = u[torch.arange(n, device=A.device), best]
    return value.reshape(batch), strategy.reshape(*batch, mL)
