"""The leader subproblem of SPEC.md section 4 (paper eq. 8), solved globally in a batch.

max over u in the simplex of f(u) = u^T A y(u), y(u) = softmax(lam B^T u), for composite
utilities ``A, B [..., mL, mF]``; a strategy ``u`` is ``[..., mL]``. Pure tensor functions.

* :func:`leader_objective`, :func:`leader_derivatives` -- f, its gradient and its Hessian.
* :func:`solve_leader` -- the global solve: grid candidates, then a monotone refinement
  (docs/solver.md).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from ..config import SOLVER_KERNELS
from .faces import face_rows, floor_off_face, floor_unused, nudge_on_face, on_face, project_simplex
from .grid import (
    basin_candidates,
    grid_neighbours,
    grid_screen,
    tie_key,
)
from .repeats import distinct_instances, drop_repeats
from .stackelberg_lp import stackelberg_lp_optima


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
    ur = u.unsqueeze(1)
    y = torch.softmax(torch.bmm(ur, B).squeeze(1).mul_(lam), dim=-1)
    w = torch.bmm(ur, A).squeeze(1)
    f = (w * y).sum(-1)
    r = y * (w - f.unsqueeze(-1))
    grad = torch.bmm(A, y.unsqueeze(-1)).squeeze(-1) + lam * torch.bmm(B, r.unsqueeze(-1)).squeeze(-1)
    Bt = B.transpose(1, 2)
    D = torch.diag_embed(y) - y.unsqueeze(-1) * y.unsqueeze(-2)
    ADB = lam * (A @ D @ Bt)
    M = torch.diag_embed(r) - r.unsqueeze(-1) * y.unsqueeze(-2) - y.unsqueeze(-1) * r.unsqueeze(-2)
    hess = ADB + ADB.transpose(1, 2) + lam * lam * (B @ M @ Bt)
    return f, grad, hess


# --------------------------------------------------------------------------- leader subproblem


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
    """A step is taken only if it gains more than this (relative); a candidate stops when none does.
    (1e-9 was measured in issue 20: 1.2-1.3x on a DP stage's solve, but results move; docs/solver.md.)"""
    grid_dtype: torch.dtype | None = None
    """The grid values (step 1, which only picks the candidates) in this precision, the candidates'
    values then again in the input's; None: the input's. (torch.float32, measured in issue 20: about
    2x on the grid values, 11-13 % on a DP stage; the reference sets hold, `python train.py
    --config configs/paper.toml` writes the same checkpoint to the bit, but near-flat optima of the
    four-lane road get other strategies, so results move: docs/solver.md.)"""
    lp_from: float = 20.0
    """From this lam on, the strong Stackelberg strategies (:func:`stackelberg_lp_optima`) are
    candidates too (issue 20: at large lam the maximum can sit in a basin next to one of them,
    thinner than the grid spacing). inf: never."""
    lp_candidates: int = 2
    """The best this many of the mF programs (by their LP value) are refined."""
    lp_iterations: int = 20
    """Simplex pivots of :func:`stackelberg_lp_optima`."""
    kernel: str = "torch"
    """The refinement's implementation: ``torch`` (batched tensor operations, any device) or
    ``numba`` (one compiled loop per candidate on the CPU, :mod:`torchstack.game.refine_kernel`;
    the optional extra ``.[fast]``). The same search; answers differ by rounding (issue 30, docs/solver.md)."""
    lp_nudge: float = 1e-5
    """The LP optima are moved this far toward the simplex's centre (they sit where driver actions
    tie, on a face). Not more: at 1e-3 the start of reference instance 123 at lam = 100 lies
    outside its basin (docs/solver.md)."""

    def __post_init__(self):
        if self.kernel not in SOLVER_KERNELS:
            raise ValueError(f"LeaderSolverOptions.kernel: expected one of {', '.join(map(repr, SOLVER_KERNELS))}, "
                             f"got {self.kernel!r}")

    @classmethod
    def from_config(cls, solver) -> "LeaderSolverOptions":
        """The options of a ``[solver]`` table (:class:`torchstack.config.SolverConfig`); a
        ``ConfigError`` where its kernel is not installed."""
        solver = solver.require_kernel()
        return cls(resolution=solver.resolution or None, top_k=solver.top_k, basins=solver.basins, pool=solver.pool,
                   iterations=solver.iterations, tolerance=solver.tolerance,
                   grid_dtype=None if solver.grid == "float64" else torch.float32, lp_from=solver.lp_from,
                   kernel=solver.kernel)


FACE_ZERO = 1e-15  # coordinates at or below this are on the face's boundary (projection rounding)

def _face_newton_directions(grad, hess, free, shifts):
    """Newton directions within the face of the simplex, for several Hessian shifts.

    On the face (coordinates ``free`` [N, m] as 0/1), solve (H - mu I) d + nu 1 = -grad with
    1^T d = 0 and d = 0 off the face, mu = shift * max|H_face|: shift 0 is Newton's step, larger
    shifts bend it toward the face gradient (a trust region in one batched solve). Directions
    are scaled to max|d| <= 1; a singular system gives d = 0. Returns ``[N, m, R]``.
    """
    N, m = grad.shape
    Hf = hess * (free.unsqueeze(-1) * free.unsqueeze(-2))
    mu = Hf.abs().amax((-1, -2)).clamp(min=1e-12)[:, None] * shifts  # [N, R]
    K0 = grad.new_zeros(N, m + 1, m + 1)
    K0[:, :m, :m] = Hf + torch.diag_embed(1 - free)
    K0[:, :m, m] = free
    K0[:, m, :m] = free
    E = torch.diag_embed(torch.cat([free, torch.zeros_like(free[:, :1])], -1)).unsqueeze(1)  # [N, 1, m+1, m+1]
    K = K0.unsqueeze(1) - mu[..., None, None] * E
    rhs = torch.cat([-grad * free, torch.zeros_like(grad[:, :1])], -1).unsqueeze(1).expand(N, shifts.numel(), m + 1)
    sol, info = torch.linalg.solve_ex(K, rhs)
    d = sol[..., :m] * free.unsqueeze(1)
    ok = (info == 0).unsqueeze(-1) & torch.isfinite(d).all(-1, keepdim=True)
    d = torch.where(ok, d, torch.zeros_like(d))
    return (d / d.abs().amax(-1, keepdim=True).clamp(min=1.0)).transpose(1, 2)


def _trial_points(A, B, u, lam, steps, fractions, shifts, factors, allowed=None):
    """The refinement's trial points for candidates ``u [N, m]``: ``[N, m, E]`` on the simplex (on the face
    of ``allowed [N, m]`` where given: the face and Newton steps move free coordinates only, the projection
    the rest)."""
    _, grad, hess = leader_derivatives(A, B, u, lam)
    free = (u > FACE_ZERO).to(u.dtype)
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
    trial = project_simplex(torch.cat(parts, -1).transpose(1, 2), None if allowed is None else allowed[:, None]
                            ).transpose(1, 2)
    return torch.where(trial > FACE_ZERO, trial, torch.zeros_like(trial))


def objective_columns(A, B, u, lam):
    """u^T A y(u) for the columns of ``u [N, m, E]`` with ``A, B [N, m, m]``: ``[N, E]``."""
    y = torch.softmax(lam * torch.bmm(B.transpose(1, 2), u), dim=1)
    return (torch.bmm(A.transpose(1, 2), u) * y).sum(1)


def refine_candidates(A: torch.Tensor, B: torch.Tensor, u: torch.Tensor, fu: torch.Tensor, lam: float,
                      options: LeaderSolverOptions = LeaderSolverOptions(), groups: torch.Tensor | None = None,
                      allowed: torch.Tensor | None = None):
    """The refinement of :func:`solve_leader`: one candidate strategy per row.

    ``A, B [N, mL, mF]``, start points ``u [N, mL]`` on the simplex with their values ``fu [N]``.
    Each iteration keeps, per row, the best of the trial points if it gains; only rows that
    gained last time are worked on (one that did not would try the same points again).
    ``groups [N]`` (optional) names rows of the same instance (equal A, B): a row whose first step
    reaches exactly the point of an earlier row of its group (about half of them do: neighbouring
    grid points step to the same vertex or face point) would repeat that row's steps, so it stops
    there and takes that row's result at the end (the same result, computed once).
    ``allowed [N, mL]`` (optional): each row stays on the face of its allowed actions (``u`` starts there).
    Returns the refined ``(u [N, mL], fu [N])`` (new tensors).
    """
    if options.kernel == "numba":  # the same search, one compiled loop per row (Numba imported only here)
        from .refine_kernel import refine_compiled
        return refine_compiled(A, B, u, fu, lam, options, groups, allowed)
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
            active = drop_repeats(active, groups, u, alias)
        Aa, Ba = A[active], B[active]
        cand = _trial_points(Aa, Ba, u[active], lam, *consts, None if allowed is None else allowed[active])
        best_f, best_e = objective_columns(Aa, Ba, cand, lam).max(-1)
        fa = fu[active]
        better = best_f > fa + options.tolerance * fa.abs().clamp(min=1.0)
        active = active[better]
        u[active] = cand[better].gather(2, best_e[better].view(-1, 1, 1).expand(-1, mL, 1)).squeeze(2)
        fu[active] = best_f[better]
    if groups is not None:  # repeats are dropped once, so an alias is never itself dropped
        u, fu = u[alias], fu[alias]
    return u, fu


def solve_leader(A: torch.Tensor, B: torch.Tensor, lam: float,
                 options: LeaderSolverOptions = LeaderSolverOptions(), allowed: torch.Tensor | None = None):
    """Solve max_{u in simplex} u^T A y(u), y(u) = softmax(lam B^T u), for a whole batch (eq. 8).

    Args:
        A: ``[..., mL, mF]`` the leader's composite utility.
        B: ``[..., mL, mF]`` the driver's composite utility.
        lam: bounded rationality lambda.
        allowed: None, or ``[..., mL]`` bool (broadcast to the batch): solve on the face u_a = 0 for the
            actions not allowed (SPEC 19's shield; :mod:`torchstack.game.faces`); the strategy is exactly 0
            there. An instance with every action allowed gets the answer of ``allowed=None`` to the bit.
    Returns:
        ``(value [...], strategy [..., mL])``; every strategy lies on the simplex. Deterministic:
        the same inputs give the same strategy (ties go to the earliest of the best grid points,
        then to the earliest of the other local maxima). Equal instances of the batch are solved once.
        Nothing is differentiated here: the solve runs in ``torch.inference_mode`` (no autograd
        bookkeeping on its small operations; the same arithmetic) and returns ordinary tensors.
    """
    return without_autograd(_solve, A, B, lam, options, allowed)


def without_autograd(solve, *args):
    """``solve(*args)`` (a tuple of tensors) in ``torch.inference_mode``, returned as ordinary tensors
    (clones) unless the caller is in inference mode itself."""
    if torch.is_inference_mode_enabled():
        return solve(*args)
    with torch.inference_mode():
        out = solve(*args)
    return tuple(x.clone() for x in out)


def _solve(A: torch.Tensor, B: torch.Tensor, lam: float, options: LeaderSolverOptions, allowed=None):
    A, B = torch.broadcast_tensors(A, B)
    mL = A.shape[-2]
    batch = A.shape[:-2]
    A2 = A.reshape(-1, *A.shape[-2:])
    B2 = B.reshape(-1, *B.shape[-2:])
    F2 = face_rows(allowed, batch, mL)  # None: no face (or every action allowed)
    first, inverse = distinct_instances(A2, B2, F2)
    rows, solve = ((A2, B2), _solve_rows) if F2 is None else ((A2, B2, F2), _solve_face_rows)
    if first is None:
        value, strategy = in_chunks(solve, rows, lam, options)
    else:  # equal instances are solved once: each row's arithmetic is its own
        value, strategy = in_chunks(solve, tuple(x[first] for x in rows), lam, options)
        value, strategy = value[inverse], strategy[inverse]
    return value.reshape(batch), strategy.reshape(*batch, mL)


_CHUNK = 256
"""Instances solved together (issue 30): each instance's arithmetic is its own, so chunks change no
bit of the answer, and their temporaries (``[n, 3003]`` grid keys, ``[rows, mL, 28]`` trial points)
stay small: large ones are handed back to the OS when freed and faulted in again at the next call
(1.3x on a batch of 1,000, docs/performance.md)."""


def in_chunks(solve, rows: tuple, *args):
    """``solve(*rows, *args)`` (a tuple of tensors with the rows' leading dimension) over chunks of
    :data:`_CHUNK` of the ``rows`` tensors' leading dimension, the results concatenated."""
    n = rows[0].shape[0]
    if n <= _CHUNK:
        return solve(*rows, *args)
    parts = [solve(*(x[i:i + _CHUNK] for x in rows), *args) for i in range(0, n, _CHUNK)]
    return tuple(torch.cat(p) for p in zip(*parts))


def _solve_face_rows(A2, B2, F2, lam, options):
    return _solve_rows(A2, B2, lam, options, F2)


def _solve_rows(A2: torch.Tensor, B2: torch.Tensor, lam: float, options: LeaderSolverOptions, F2=None):
    """:func:`solve_leader` for ``A2, B2 [n, mL, mF]`` (on the faces ``F2 [n, mL]`` bool where given,
    :mod:`torchstack.game.faces`): ``(value [n], strategy [n, mL])``."""
    n, mL = A2.shape[:2]
    grid, f, r, low = grid_screen(A2, B2, lam, options)  # [C, mL], [n, C]
    face = None if F2 is None else on_face(grid, F2)
    if face is not None:  # the points off the face below every point on it
        f = floor_off_face(f, face)
    idx, keep = basin_candidates(f, grid_neighbours(mL, r).to(A2.device), options.top_k, options.basins,
                                  options.pool)
    if face is not None:
        keep = keep & face.gather(1, idx)
    k = idx.shape[1]  # [n, k] candidates (deterministic order, see basin_candidates); keep: which are used
    u_all = grid[idx]  # [n, k, mL]
    f_all = objective_columns(A2, B2, u_all.transpose(1, 2), lam) if low else f.gather(1, idx)  # [n, k]
    if lam >= options.lp_from and options.lp_candidates > 0:  # the strong Stackelberg strategies, nudged inside
        u_lp, v_lp, ok = stackelberg_lp_optima(A2, B2, options.lp_iterations, F2)
        top = torch.topk(torch.where(ok, v_lp, torch.full_like(v_lp, -math.inf)), min(options.lp_candidates,
                                                                                      v_lp.shape[1]),
                         dim=-1).indices.sort(-1).values  # the best programs, in driver-action order
        u_lp = nudge_on_face(u_lp.gather(1, top.unsqueeze(-1).expand(-1, -1, mL)), options.lp_nudge, F2)
        u_all = torch.cat([u_all, u_lp], 1)
        f_all = torch.cat([f_all, objective_columns(A2, B2, u_lp.transpose(1, 2), lam)], 1)
        keep = torch.cat([keep, ok.gather(1, top)], 1)
        k = u_all.shape[1]
    if face is not None:  # no answer from a slot off the face
        f_all = floor_unused(f_all, keep)
    rows = keep.flatten().nonzero().squeeze(-1)
    inst = rows // k
    f_idx = f_all.flatten()
    u_c, f_c = refine_candidates(A2[inst], B2[inst], u_all.flatten(0, 1)[rows], f_idx[rows], lam, options, groups=inst,
                                 allowed=None if F2 is None else F2[inst])
    fu = f_idx.index_copy(0, rows, f_c).view(n, k)
    u = grid.new_zeros(n * k, mL).index_copy(0, rows, u_c).view(n, k, mL)
    k0 = min(options.top_k, k)
    best = tie_key(fu[:, :k0]).argmax(-1)  # the first of the (near-)maxima, in grid order
    if k > k0:  # another basin's maximum, if it is higher by more than basin_margin (relative)
        others = torch.where(keep[:, k0:], fu[:, k0:], torch.full_like(fu[:, k0:], -math.inf))
        alt_f, alt = others.max(-1)  # the first of equal ones
        top_f = fu.gather(1, best[:, None]).squeeze(-1)
        best = torch.where(alt_f > top_f + options.basin_margin * top_f.abs().clamp(min=1.0), alt + k0, best)
    value = fu.gather(-1, best[:, None]).squeeze(-1)
    strategy = u[torch.arange(n, device=A2.device), best]
    return value, strategy
