"""The game: quantal response, the leader subproblem, and the FSE dynamic program (SPEC.md section 4).

Everything here is a pure tensor function, batched over any leading dimensions
(states, tasks, trees). Shapes: composite utilities ``A``, ``B`` are ``[..., mL, mF]``,
a leader mixed strategy ``u`` is ``[..., mL]``, a driver response ``y`` is ``[..., mF]``.

* :func:`quantal_response` -- eq. (7): y(u) = softmax(lam * B^T u).
* :func:`driver_value` -- the entropy-regularized value u^T B y + H(y)/lam of eq. (5).
* :func:`solve_leader` -- eq. (8): max over the simplex of u^T A y(u), globally, in a batch.
* :func:`fse_dp` -- the backward DP of eqs. (2)-(8) with the decision indicator sigma.
* :func:`driver_best_response` -- the driver's DP against an announced leader policy.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import torch

from .config import KEEP

# --------------------------------------------------------------------------- quantal response


def response_logits(B: torch.Tensor, u: torch.Tensor, lam: float) -> torch.Tensor:
    """lam * B^T u: ``B [..., mL, mF]``, ``u [..., mL]`` -> ``[..., mF]``."""
    return lam * torch.einsum("...ab,...a->...b", B, u)


def quantal_response(B: torch.Tensor, u: torch.Tensor, lam: float) -> torch.Tensor:
    """The driver's quantal response y(u) = softmax(lam * B^T u) (paper eq. 7). ``[..., mF]``."""
    return torch.softmax(response_logits(B, u, lam), dim=-1)


def driver_value(B: torch.Tensor, u: torch.Tensor, lam: float) -> torch.Tensor:
    """The driver's regularized value u^T B y(u) + H(y(u))/lam (eq. 5 at its maximizer). ``[...]``.

    At y = softmax(z), z = lam B^T u, this equals logsumexp(z)/lam, which is how it is computed.
    """
    return torch.logsumexp(response_logits(B, u, lam), dim=-1) / lam


def leader_objective(A: torch.Tensor, B: torch.Tensor, u: torch.Tensor, lam: float) -> torch.Tensor:
    """u^T A y(u), the leader subproblem's objective (eq. 8). ``u [..., mL]`` -> ``[...]``."""
    y = quantal_response(B, u, lam)
    return torch.einsum("...a,...ab,...b->...", u, A, y)


def _objective_and_grad(A, B, u, lam):
    """f(u) = u^T A y(u) and its gradient A y + lam B (y * (w - y.w)), w = A^T u."""
    y = quantal_response(B, u, lam)
    Ay = torch.einsum("...ab,...b->...a", A, y)
    f = (u * Ay).sum(-1)
    w = torch.einsum("...ab,...a->...b", A, u)
    r = y * (w - (y * w).sum(-1, keepdim=True))
    g = Ay + lam * torch.einsum("...ab,...b->...a", B, r)
    return f, g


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


def default_resolution(m: int, budget: int = 3500) -> int:
    """Finest grid resolution r whose simplex grid in R^m has at most ``budget`` points."""
    r = 1
    while math.comb(r + 1 + m - 1, m - 1) <= budget and r < 64:
        r += 1
    return r


@dataclass(frozen=True)
class LeaderSolverOptions:
    """Candidate grid and refinement of :func:`solve_leader`.

    The objective is non-convex and, at lam = 10, sharp; a single start or a fixed step fails
    (SPEC 4). The solver evaluates a full simplex grid (vertices and edges included), keeps the
    ``top_k`` best points, and refines each by monotone projected gradient ascent in which
    several step sizes are tried at once and the best kept (never a step down).
    """

    resolution: int | None = None
    """Grid resolution 1/r; None picks the finest grid of at most ~3500 points (r = 10 for mL = 6)."""
    top_k: int = 8
    """Grid points refined per instance."""
    iterations: int = 60
    """Refinement iterations at most (it stops earlier when no candidate gains)."""
    steps: tuple = (1e-4, 3e-4, 1e-3, 3e-3, 1e-2, 3e-2, 0.1, 0.3, 1.0, 3.0)
    """Step sizes tried at every refinement iteration."""
    tolerance: float = 1e-12
    """A step is taken only if it gains more than this (relative); refinement ends when none does."""


def _tie_key(f: torch.Tensor, tol: float = 1e-12) -> torch.Tensor:
    """``f`` rounded to a grid of ``tol`` (relative to its scale), so near-ties compare equal."""
    scale = tol * f.abs().amax(-1, keepdim=True).clamp(min=1.0)
    return torch.round(f / scale)


def solve_leader(A: torch.Tensor, B: torch.Tensor, lam: float,
                 options: LeaderSolverOptions = LeaderSolverOptions()):
    """Solve max_{u in simplex} u^T A y(u), y(u) = softmax(lam B^T u), for a whole batch (eq. 8).

    Args:
        A: ``[..., mL, mF]`` the leader's composite utility.
        B: ``[..., mL, mF]`` the driver's composite utility.
        lam: bounded rationality lambda.
    Returns:
        ``(value [...], strategy [..., mL])``; every strategy lies on the simplex. Deterministic:
        the same inputs give the same strategy (ties go to the earliest grid candidate).
    """
    A, B = torch.broadcast_tensors(A, B)
    mL = A.shape[-2]
    batch = A.shape[:-2]
    A2 = A.reshape(-1, *A.shape[-2:])
    B2 = B.reshape(-1, *B.shape[-2:])
    n = A2.shape[0]
    r = options.resolution or default_resolution(mL)
    grid = _grid_points(mL, r).to(dtype=A.dtype, device=A.device)  # [C, mL]
    # Objective on the whole grid. Layout [n, mF, C]: the small action axis is never the last
    # (reductions over a short last axis are slow on CPU).
    gT = grid.T.contiguous()
    y = torch.softmax(lam * torch.matmul(B2.transpose(1, 2), gT), dim=1)
    f = (torch.matmul(A2.transpose(1, 2), gT) * y).sum(1)  # [n, C]
    k = min(options.top_k, grid.shape[0])
    # the k best grid points; among equal values the earlier grid point first (stable sort)
    # (values equal to 1e-12 count as ties, so rounding noise does not pick the winner)
    idx = torch.sort(_tie_key(f), dim=-1, descending=True, stable=True).indices[:, :k]
    idx, _ = torch.sort(idx, dim=-1)  # candidate order = grid order, for deterministic ties
    # Refinement in the layout [n, m, K] (K candidates last): the bilinear forms are batched
    # matrix products and the softmax runs over a middle axis, both fast on CPU.
    u = grid[idx].transpose(1, 2)  # [n, mL, k]
    At, Bt = A2.transpose(1, 2), B2.transpose(1, 2)
    steps = torch.tensor(options.steps, dtype=A.dtype, device=A.device)
    E = steps.numel()

    def objective(u):  # u [n, mL, K] -> f [n, K], y [n, mF, K], w = A^T u [n, mF, K]
        y = torch.softmax(lam * torch.bmm(Bt, u), dim=1)
        w = torch.bmm(At, u)
        return (w * y).sum(1), y, w

    def gradient(f, y, w):  # grad of u^T A y(u): A y + lam B (y * (w - y.w)), and y.w = f
        return torch.bmm(A2, y) + lam * torch.bmm(B2, y * (w - f.unsqueeze(1)))

    fu, y, w = objective(u)
    for _ in range(options.iterations):
        g = gradient(fu, y, w)
        trial = u.unsqueeze(-1) + g.unsqueeze(-1) * steps  # [n, mL, k, E]
        cand = project_simplex(trial.permute(0, 2, 3, 1)).permute(0, 3, 1, 2).reshape(n, mL, k * E)
        fc = objective(cand)[0].view(n, k, E)
        best_f, best_e = fc.max(-1)
        better = best_f > fu + options.tolerance * fu.abs().clamp(min=1.0)
        if not bool(better.any()):
            break
        new_u = cand.view(n, mL, k, E).gather(3, best_e.view(n, 1, k, 1).expand(n, mL, k, 1)).squeeze(3)
        u = torch.where(better.unsqueeze(1), new_u, u)
        fu, y, w = objective(u)
    best = _tie_key(fu).argmax(-1)  # the first of the (near-)maxima, in grid order
    value = fu.gather(-1, best[:, None]).squeeze(-1)
    strategy = u.gather(2, best.view(n, 1, 1).expand(n, mL, 1)).squeeze(2)
    return value.reshape(batch), strategy.reshape(*batch, mL)


# --------------------------------------------------------------------------- dynamic programming


@dataclass(frozen=True)
class FSE:
    """Result of the backward DP (SPEC 4). Shapes with S states, horizon T."""

    leader_value: torch.Tensor
    """``[..., T+1, S]`` V^L_t(x)."""
    driver_value: torch.Tensor
    """``[..., T+1, S]`` V^F_t(x)."""
    leader_policy: torch.Tensor
    """``[..., T, S, mL]`` y^L_{t,x}."""
    driver_response: torch.Tensor
    """``[..., T, S, mF]`` y^F_{t,x} (one-hot on keep where sigma(t) = 0)."""


def composite(g: torch.Tensor, V_next: torch.Tensor, next_state: torch.Tensor, gamma: float) -> torch.Tensor:
    """Composite utility g(x, a, b) + gamma V_{t+1}(f(x, a, b)) (eq. 6).

    ``g [..., S, mL, mF]``, ``V_next [..., S]``, ``next_state [S, mL, mF]`` -> ``[..., S, mL, mF]``.
    """
    return g + gamma * V_next[..., next_state]


def follower_stage(A: torch.Tensor, B: torch.Tensor, decide: bool, lam: float,
                   options: LeaderSolverOptions = LeaderSolverOptions()):
    """One DP stage from composites ``A, B [..., S, mL, mF]``.

    Returns ``(V^L [..., S], V^F [..., S], y^L [..., S, mL], y^F [..., S, mF])``: the leader
    subproblem where the driver decides (eq. 8), else the leader's best action against keep
    (eqs. 2-4).
    """
    mL, mF = A.shape[-2:]
    if decide:
        vl, u = solve_leader(A, B, lam, options)
        y = quantal_response(B, u, lam)
        vf = driver_value(B, u, lam)
        return vl, vf, u, y
    a_star = A[..., :, KEEP].argmax(-1)  # first maximum
    vl = A[..., :, KEEP].gather(-1, a_star.unsqueeze(-1)).squeeze(-1)
    vf = B[..., :, KEEP].gather(-1, a_star.unsqueeze(-1)).squeeze(-1)
    u = torch.nn.functional.one_hot(a_star, mL).to(A.dtype)
    y = torch.zeros(*A.shape[:-2], mF, dtype=A.dtype, device=A.device)
    y[..., KEEP] = 1.0
    return vl, vf, u, y


def apply_arrival(V: torch.Tensor, goal: int | None, q: torch.Tensor) -> torch.Tensor:
    """SPEC 4a ``arrival``: the goal ends the episode, V_t(x_goal) = q(x_goal)."""
    if goal is None:
        return V
    V = V.clone()
    V[..., goal] = q[..., goal]
    return V


def fse_dp(next_state: torch.Tensor, leader_reward: torch.Tensor, driver_reward: torch.Tensor,
           terminal_reward: torch.Tensor, sigma, lam: float, gamma: float,
           arrival_goal: int | None = None,
           options: LeaderSolverOptions = LeaderSolverOptions()) -> FSE:
    """Feedback Stackelberg equilibrium by backward DP, batched over all states (SPEC 4).

    Args:
        next_state: ``[S, mL, mF]`` int64 dynamics.
        leader_reward, driver_reward: ``[..., S, mL, mF]`` stage utilities g^L, g^F.
        terminal_reward: ``[S]`` q, paid to both players at T.
        sigma: decision indicator, length T.
        arrival_goal: flat goal index under ``arrival`` semantics (SPEC 4a); None for ``terminal``.
    """
    T = len(sigma)
    batch = torch.broadcast_shapes(leader_reward.shape[:-3], driver_reward.shape[:-3])
    S = next_state.shape[0]
    q = terminal_reward.expand(*batch, S)
    VL, VF, UL, YF = [q] * 1, [q] * 1, [], []
    for t in reversed(range(T)):
        A = composite(leader_reward, VL[0], next_state, gamma)
        B = composite(driver_reward, VF[0], next_state, gamma)
        A, B = torch.broadcast_tensors(A, B)
        vl, vf, u, y = follower_stage(A, B, bool(sigma[t]), lam, options)
        VL.insert(0, apply_arrival(vl, arrival_goal, q))
        VF.insert(0, apply_arrival(vf, arrival_goal, q))
        UL.insert(0, u)
        YF.insert(0, y)
    d = len(batch)
    return FSE(torch.stack(VL, d), torch.stack(VF, d), torch.stack(UL, d), torch.stack(YF, d))


def driver_best_response(next_state: torch.Tensor, driver_reward: torch.Tensor, terminal_reward: torch.Tensor,
                         leader_policy: torch.Tensor, sigma, lam: float, gamma: float,
                         arrival_goal: int | None = None):
    """The driver's DP against an announced leader policy u_{t,x} (SPEC 4, last paragraph).

    Args:
        driver_reward: ``[..., S, mL, mF]`` her true stage utility.
        leader_policy: ``[..., T, S, mL]`` the announced y^L.
    Returns:
        ``(V^F [..., T+1, S], y^F [..., T, S, mF])``.
    """
    T = len(sigma)
    S, mL, mF = next_state.shape
    batch = torch.broadcast_shapes(driver_reward.shape[:-3], leader_policy.shape[:-3])
    q = terminal_reward.expand(*batch, S)
    V, Y = [q], []
    for t in reversed(range(T)):
        B = composite(driver_reward, V[0], next_state, gamma)
        u = leader_policy[..., t, :, :]
        if sigma[t]:
            y = quantal_response(B, u, lam)
            v = driver_value(B, u, lam)
        else:
            v = torch.einsum("...a,...a->...", u, B[..., :, KEEP])
            y = torch.zeros(*v.shape, mF, dtype=B.dtype, device=B.device)
            y[..., KEEP] = 1.0
        V.insert(0, apply_arrival(v.expand(*batch, S), arrival_goal, q))
        Y.insert(0, y.expand(*batch, S, mF))
    return torch.stack(V, dim=-2), torch.stack(Y, dim=-3)
