"""The game: quantal response, the leader subproblem, and the FSE dynamic program (SPEC.md section 4).

Everything here is a pure tensor function, batched over any leading dimensions
(states, tasks, trees). Shapes: composite utilities ``A``, ``B`` are ``[..., mL, mF]``,
a leader mixed strategy ``u`` is ``[..., mL]``, a driver response ``y`` is ``[..., mF]``.

* :func:`quantal_response` -- eq. (7): y(u) = softmax(lam * B^T u).
* :func:`driver_value` -- the entropy-regularized value u^T B y + H(y)/lam of eq. (5).
* :func:`solve_leader` -- eq. (8): max over the simplex of u^T A y(u), globally, in a batch
  (:mod:`torchstack.game.solver`).
* :func:`fse_dp` -- the backward DP of eqs. (2)-(8) with the decision indicator sigma.
* :func:`driver_best_response` -- the driver's DP against an announced leader policy.

A stage's ``sigma[t]`` is 1 (she decides), 0 (she plays keep) or, for a planner that learns her
engagement (SPEC 17), a probability s_t in (0, 1) that she decides: her answer is then the mixture
s_t softmax(lam B^T u) + (1 - s_t) e_keep (:func:`engaged_stage`). 0 and 1 take today's branches.

SPEC 19 (docs/safety.md): ``allowed`` (``[S, mL]`` bool, or ``[T, S, mL]`` per stage) restricts the leader to
the allowed actions at each state (the shield: :mod:`torchstack.game.safety`'s masks), inside the DP, so that
values and plans agree; ``tremble`` eps > 0 is her trembling hand, her answer (1 - eps) (her answer) + eps / mF
(:func:`trembling_stage`). None and 0.0 are today's DP, bit for bit.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from ..config import KEEP
from .distributed import LOCAL
from .solver import LeaderSolverOptions, solve_leader
from .warm import COLD, solve_leader_warm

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


def composite(g: torch.Tensor, V_next: torch.Tensor, next_state: torch.Tensor, gamma: float,
              alive: torch.Tensor | None = None) -> torch.Tensor:
    """Composite utility g(x, a, b) + gamma V_{t+1}(f(x, a, b)) (eq. 6).

    ``g [..., S, mL, mF]``, ``V_next [..., S]``, ``next_state [S, mL, mF]`` -> ``[..., S, mL, mF]``; or
    ``next_state [P, S, mL, mF]`` with ``V_next [P, S]``: a state space of its own per leading index (the
    states some rows need, ``torchstack.learn.rows``). ``alive [S, mL, mF]`` (traffic, SPEC 14): where
    False the move ends the episode (a collision), and nothing follows it.
    """
    if next_state.dim() == 3:
        V = V_next[..., next_state]
    else:
        V = torch.gather(V_next, -1, next_state.flatten(-3)).view(next_state.shape)
    if alive is None:
        return g + gamma * V
    return g + gamma * torch.where(alive, V, torch.zeros_like(V))


def at_stage(g, t: int) -> torch.Tensor:
    """The stage-t utility of ``g``: ``g`` itself (``[..., S, mL, mF]``, the same at every stage) or
    ``g[t]`` of a sequence of T per-stage utilities (traffic, SPEC 14: time is data)."""
    return g[t] if isinstance(g, (list, tuple)) else g


def engagement(decide) -> float:
    """A stage's ``sigma[t]`` as the probability s_t that she decides: 0 or 1 (a decision indicator)
    or a float / 0-d tensor in [0, 1] (a learned engagement, SPEC 17)."""
    s = float(decide)
    if not 0.0 <= s <= 1.0:
        raise ValueError(f"an engagement is a probability in [0, 1], got {s}")
    return s


def engaged_leader_utility(A: torch.Tensor, s: float) -> torch.Tensor:
    """A' = s A + (1 - s) A[:, keep] 1^T ``[..., mL, mF]``: the leader's utility against the mixture
    answer (SPEC 17). Since softmax sums to 1, u^T A' softmax(lam B^T u) = u^T A (s y(u) + (1 - s) e_keep),
    so the global leader solver solves the mixture's subproblem unchanged."""
    return s * A + (1.0 - s) * A[..., :, KEEP:KEEP + 1]


def engaged_stage(A: torch.Tensor, B: torch.Tensor, s: float, lam: float,
                  options: LeaderSolverOptions = LeaderSolverOptions(), warm: torch.Tensor | None = None,
                  allowed: torch.Tensor | None = None):
    """One DP stage where she decides with probability ``s`` in (0, 1), else plays keep (SPEC 17).

    The leader subproblem max_u u^T A (s y(u) + (1 - s) e_keep) (on the face of ``allowed``); her value
    s (u^T B y + H(y)/lam) + (1 - s) u^T B e_keep; her answer s y(u) + (1 - s) e_keep. Shapes as
    :func:`follower_stage`'s.
    """
    vl, u = _leader(engaged_leader_utility(A, s), B, lam, options, warm, allowed)
    y, vf = engaged_answer(B, u, lam, s)
    return vl, vf, u, y


def engaged_answer(B: torch.Tensor, u: torch.Tensor, lam: float, s: float):
    """Her answer s y(u) + (1 - s) e_keep ``[..., mF]`` to ``u [..., mL]`` and her value
    s (u^T B y + H(y)/lam) + (1 - s) u^T B e_keep ``[...]``, when she decides with probability ``s``."""
    y = s * quantal_response(B, u, lam)
    y[..., KEEP] += 1.0 - s
    return y, s * driver_value(B, u, lam) + (1.0 - s) * torch.einsum("...a,...a->...", u, B[..., :, KEEP])


def trembling_leader_utility(A: torch.Tensor, s: float, eps: float) -> torch.Tensor:
    """A'' = (1 - eps) A' + eps (A 1/mF) 1^T ``[..., mL, mF]``, A' the engagement mixture's
    (:func:`engaged_leader_utility`; A itself at s = 1): the leader's utility against her trembling answer
    (1 - eps) (s y(u) + (1 - s) e_keep) + eps 1/mF (SPEC 19), the same form, so the same solver serves it."""
    inner = A if s == 1.0 else engaged_leader_utility(A, s)
    return (1.0 - eps) * inner + eps * A.mean(-1, keepdim=True)


def trembling_answer(B: torch.Tensor, u: torch.Tensor, lam: float, s: float, eps: float):
    """Her trembling answer (1 - eps) m(u) + eps 1/mF ``[..., mF]`` to ``u [..., mL]``, m(u) her answer when she
    decides with probability ``s`` (s y(u) + (1 - s) e_keep), and her value ``[...]``: (1 - eps) times her
    value of m (:func:`engaged_answer`'s; u^T B e_keep at s = 0) + eps u^T B 1/mF, the utility of a uniform
    answer (no entropy bonus: a slip is not a choice)."""
    if s == 1.0:
        y, v = quantal_response(B, u, lam), driver_value(B, u, lam)
    elif s > 0.0:
        y, v = engaged_answer(B, u, lam, s)
    else:
        y = torch.zeros(*u.shape[:-1], B.shape[-1], dtype=B.dtype, device=B.device)
        y[..., KEEP] = 1.0
        v = torch.einsum("...a,...a->...", u, B[..., :, KEEP])
    uniform = torch.einsum("...a,...a->...", u, B.mean(-1))
    return (1.0 - eps) * y + eps / B.shape[-1], (1.0 - eps) * v + eps * uniform


def trembling_stage(A: torch.Tensor, B: torch.Tensor, s: float, eps: float, lam: float,
                    options: LeaderSolverOptions = LeaderSolverOptions(), warm: torch.Tensor | None = None,
                    allowed: torch.Tensor | None = None):
    """One DP stage where her hand trembles (SPEC 19): she answers as at an engagement ``s`` (1: she decides,
    0: keep) with probability 1 - ``eps`` and uniformly at random with ``eps``. The leader subproblem on
    :func:`trembling_leader_utility` (s > 0), or at s = 0 the best allowed action against her answer
    (1 - eps) e_keep + eps/mF (the subproblem is linear in u there); V^L the leader's expected composite
    under her answer, V^F :func:`trembling_answer`'s. Shapes as :func:`follower_stage`'s."""
    At = trembling_leader_utility(A, s, eps)
    if s > 0.0:
        vl, u = _leader(At, B, lam, options, warm, allowed)
    else:
        a_star = _best_allowed(At[..., :, KEEP], allowed)
        vl = At[..., :, KEEP].gather(-1, a_star.unsqueeze(-1)).squeeze(-1)
        u = torch.nn.functional.one_hot(a_star, A.shape[-2]).to(A.dtype)
    y, vf = trembling_answer(B, u, lam, s, eps)
    return vl, vf, u, y


def tremble_of(tremble) -> float:
    """The trembling hand's eps, checked: a probability in [0, 1)."""
    eps = float(tremble)
    if not 0.0 <= eps < 1.0:
        raise ValueError(f"tremble: a probability in [0, 1), got {eps}")
    return eps


def _best_allowed(column: torch.Tensor, allowed) -> torch.Tensor:
    """The first maximum of ``column [..., mL]`` over the allowed actions (all where ``allowed`` is None)."""
    if allowed is None:
        return column.argmax(-1)
    return torch.where(allowed, column, torch.full_like(column, -math.inf)).argmax(-1)


def _leader(A, B, lam, options, warm, allowed=None):
    """The leader subproblem's ``(value, strategy)``: cold, or from the previous answers ``warm [S, mL]``;
    on the face of ``allowed`` where given."""
    if warm is None:
        return solve_leader(A, B, lam, options, allowed)
    return solve_leader_warm(A, B, lam, warm, options, allowed)[:2]


def follower_stage(A: torch.Tensor, B: torch.Tensor, decide, lam: float,
                   options: LeaderSolverOptions = LeaderSolverOptions(), warm: torch.Tensor | None = None,
                   allowed: torch.Tensor | None = None, tremble: float = 0.0):
    """One DP stage from composites ``A, B [..., S, mL, mF]``.

    Returns ``(V^L [..., S], V^F [..., S], y^L [..., S, mL], y^F [..., S, mF])``: the leader
    subproblem where the driver decides (eq. 8), else the leader's best action against keep
    (eqs. 2-4); ``decide`` strictly between 0 and 1: the mixture of both (:func:`engaged_stage`).
    ``warm [S, mL]`` (``A, B [S, mL, mF]``): the previous DP's answers at this stage, from which the leader
    subproblem is solved (:func:`~torchstack.game.warm.solve_leader_warm`); None: cold.
    ``allowed [..., S, mL]`` bool (broadcast): the shield (SPEC 19), the leader's strategy and keep-stage
    argmax over the allowed actions only; ``tremble`` eps: her trembling hand (:func:`trembling_stage`).
    """
    mL, mF = A.shape[-2:]
    s, eps = engagement(decide), tremble_of(tremble)
    if eps > 0.0:
        return trembling_stage(A, B, s, eps, lam, options, warm, allowed)
    if 0.0 < s < 1.0:
        return engaged_stage(A, B, s, lam, options, warm, allowed)
    if s == 1.0:
        vl, u = _leader(A, B, lam, options, warm, allowed)
        y = quantal_response(B, u, lam)
        vf = driver_value(B, u, lam)
        return vl, vf, u, y
    a_star = _best_allowed(A[..., :, KEEP], allowed)  # first maximum
    vl = A[..., :, KEEP].gather(-1, a_star.unsqueeze(-1)).squeeze(-1)
    vf = B[..., :, KEEP].gather(-1, a_star.unsqueeze(-1)).squeeze(-1)
    u = torch.nn.functional.one_hot(a_star, mL).to(A.dtype)
    y = torch.zeros(*A.shape[:-2], mF, dtype=A.dtype, device=A.device)
    y[..., KEEP] = 1.0
    return vl, vf, u, y


def sharded_stage(A: torch.Tensor, B: torch.Tensor, decide, lam: float,
                  options: LeaderSolverOptions = LeaderSolverOptions(), parallel=LOCAL, warm=COLD, t: int = 0,
                  outputs: int = 4, allowed: torch.Tensor | None = None, tremble: float = 0.0):
    """:func:`follower_stage` at the S states of ``A, B [S, mL, mF]``, in shards (``parallel``), the leader
    subproblems from ``warm``'s starts for stage ``t`` (:class:`~torchstack.game.warm.WarmStarts`), which keeps
    this stage's answers. Returns the first ``outputs`` of ``(V^L [S], V^F [S], y^L [S, mL], y^F [S, mF])``
    (only those are gathered from the shards; y^L as well where ``warm`` keeps it). ``allowed [S, mL]``,
    ``tremble``: :func:`follower_stage`'s."""
    u0, n = warm.starts(t, A.shape[0]), max(outputs, 2 if warm is COLD else 3)
    out = parallel.map(lambda lo, hi: follower_stage(A[lo:hi], B[lo:hi], decide, lam, options,
                                                     None if u0 is None else u0[lo:hi],
                                                     None if allowed is None else allowed[lo:hi], tremble)[:n],
                       A.shape[0])
    if warm is not COLD:
        warm.keep(t, out[2])
    return out[:outputs]


def apply_arrival(V: torch.Tensor, goal: torch.Tensor | None, q: torch.Tensor) -> torch.Tensor:
    """SPEC 4a ``arrival``: the goal ends the episode, V_t(x) = q(x) at its states (``goal``: the goal mask
    ``[..., S]`` bool, ``Tables.goal_mask``; None: ``terminal``, V unchanged)."""
    if goal is None:
        return V
    return torch.where(goal, q, V)


def fse_dp(next_state: torch.Tensor, leader_reward: torch.Tensor, driver_reward: torch.Tensor,
           terminal_reward: torch.Tensor, sigma, lam: float, gamma: float,
           arrival_goal: torch.Tensor | None = None,
           options: LeaderSolverOptions = LeaderSolverOptions(), parallel=LOCAL, alive=None,
           allowed: torch.Tensor | None = None, tremble: float = 0.0) -> FSE:
    """Feedback Stackelberg equilibrium by backward DP, batched over all states (SPEC 4).

    Args:
        next_state: ``[S, mL, mF]`` int64 dynamics.
        leader_reward, driver_reward: ``[..., S, mL, mF]`` stage utilities g^L, g^F, or each a
            sequence of T of them, one per stage (:func:`at_stage`; traffic, SPEC 14).
        alive: None, or ``[T, S, mL, mF]`` bool: False where a move ends the episode (traffic).
        terminal_reward: ``[S]`` q, paid to both players at T.
        sigma: decision indicator, length T (or her engagement s_t per stage, SPEC 17).
        arrival_goal: the goal mask ``[S]`` bool under ``arrival`` semantics (SPEC 4a); None for ``terminal``.
        parallel: where each stage's states are solved (``torchstack.game.distributed``); a batch of
            utilities (leading dimensions) is solved in this process.
        allowed: None, or the shield's mask (SPEC 19) ``[S, mL]`` bool (every stage) or ``[T, S, mL]`` (per
            stage; :meth:`torchstack.game.safety.KeepViable.plan`): the leader's strategy is 0 elsewhere.
        tremble: eps, her trembling hand (SPEC 19, :func:`trembling_stage`); 0.0: today's DP.
    """
    T = len(sigma)
    batch = torch.broadcast_shapes(at_stage(leader_reward, 0).shape[:-3], at_stage(driver_reward, 0).shape[:-3])
    S = next_state.shape[0]
    q = terminal_reward.expand(*batch, S)
    VL, VF, UL, YF = [q] * 1, [q] * 1, [], []
    for t in reversed(range(T)):
        live = None if alive is None else alive[t]
        A = composite(at_stage(leader_reward, t), VL[0], next_state, gamma, live)
        B = composite(at_stage(driver_reward, t), VF[0], next_state, gamma, live)
        A, B = torch.broadcast_tensors(A, B)
        mask = None if allowed is None else (allowed[t] if allowed.dim() == 3 else allowed)
        if batch:
            vl, vf, u, y = follower_stage(A, B, sigma[t], lam, options, allowed=mask, tremble=tremble)
        else:
            vl, vf, u, y = sharded_stage(A, B, sigma[t], lam, options, parallel, allowed=mask, tremble=tremble)
        VL.insert(0, apply_arrival(vl, arrival_goal, q))
        VF.insert(0, apply_arrival(vf, arrival_goal, q))
        UL.insert(0, u)
        YF.insert(0, y)
    d = len(batch)
    return FSE(torch.stack(VL, d), torch.stack(VF, d), torch.stack(UL, d), torch.stack(YF, d))


def driver_best_response(next_state: torch.Tensor, driver_reward: torch.Tensor, terminal_reward: torch.Tensor,
                         leader_policy: torch.Tensor, sigma, lam: float, gamma: float,
                         arrival_goal: torch.Tensor | None = None, alive=None):
    """The driver's DP against an announced leader policy u_{t,x} (SPEC 4, last paragraph).

    Args:
        driver_reward: ``[..., S, mL, mF]`` her true stage utility (or T of them, :func:`at_stage`).
        leader_policy: ``[..., T, S, mL]`` the announced y^L.
        sigma: her decision indicator, length T, or her engagement s_t per stage (SPEC 17).
        alive: as :func:`fse_dp`'s.
    Returns:
        ``(V^F [..., T+1, S], y^F [..., T, S, mF])``.
    """
    T = len(sigma)
    S, mL, mF = next_state.shape[-3:]  # [P, S, mL, mF]: one state space per plan (composite)
    batch = torch.broadcast_shapes(at_stage(driver_reward, 0).shape[:-3], leader_policy.shape[:-3])
    q = terminal_reward.expand(*batch, S)
    V, Y = [q], []
    for t in reversed(range(T)):
        B = composite(at_stage(driver_reward, t), V[0], next_state, gamma, None if alive is None else alive[t])
        u = leader_policy[..., t, :, :]
        s = engagement(sigma[t])
        if s == 1.0:
            y = quantal_response(B, u, lam)
            v = driver_value(B, u, lam)
        elif s > 0.0:  # she decides with probability s, else plays keep (SPEC 17)
            y, v = engaged_answer(B, u, lam, s)
        else:
            v = torch.einsum("...a,...a->...", u, B[..., :, KEEP])
            y = torch.zeros(*v.shape, mF, dtype=B.dtype, device=B.device)
            y[..., KEEP] = 1.0
        V.insert(0, apply_arrival(v.expand(*batch, S), arrival_goal, q))
        Y.insert(0, y.expand(*batch, S, mF))
    return torch.stack(V, dim=-2), torch.stack(Y, dim=-3)
