"""The announcement of one step of online adaptation: safe information gathering (SPEC 12).

The information criterion (``online.explore = "info"``). At state x the plan announces u*. The
candidates are u* and its mixes (1 - eps) u* + eps e_a with one other action a (eps < 1/2, so the
leader still plays the plan's action). For each candidate the model predicts her answer
y = softmax(lam B^T u) (B = g_hat(x) + gamma V^F_1(f(x, ., .)), her composite under the model and
the plan), hence her expected value now, Q(u) = pi(u)^T B y (pi: the leader's play), averaged over
``online.samples`` draws of her parameters from the posterior below (where the model is unsure,
so is her answer, and the cost of a mix is what it may cost her, not what the point estimate
predicts); and the
information her answer carries about her parameters v = w (and log lam where it is estimated):
the Fisher information F(u) = J^T (diag y - y y^T) J, J = d(lam B^T u)/dv. With P the precision
of a Laplace posterior (1/prior^2 I plus the Fisher information of her rows so far), the expected
information gain of observing her answer is 1/2 log det(I + P^-1 F(u)) nats. The step announces
argmax_u [Q(u) - Q(u*)] + weight * gain(u): information is bought at her expected cost now, and
as her rows accumulate P grows, the gain shrinks and the assistant stops exploring by itself.
Safety: a candidate other than u* is admissible only where every answer b that would collide or
leave the road, given the leader's action, is predicted worse than her best answer by at least
``online.margin`` in her utility, under the estimate and under every posterior draw (the model
would have to be wrong by that much for her to take it).

Where the model learns her engagement (SPEC 17) she decides at stage 0 with probability s_0 and plays keep
otherwise: her predicted answer is the mixture s_0 y + (1 - s_0) e_keep (in Q and in F, which is then the
mixture's, given s_0), and an unsafe keep rules a mix out whatever its value.

* :func:`candidates`, :func:`leader_play`, :func:`expected_value`, :func:`safe` (with
  :func:`unsafe_outcomes`), :func:`information_gain`, :func:`choose`: pure tensor functions;
  :func:`torchstack.learn.rows.posterior_precision` gives P and :func:`torchstack.learn.rows.fisher` F.
"""
from __future__ import annotations

import torch

from ...config import KEEP
from ...game.scenario import Tables, cost_terms


def unsafe_outcomes(tables: Tables) -> torch.Tensor:
    """``[S, mL, mF]`` bool: (x, a, b) collides (the next state is an obstacle cell) or leaves the road
    (the raw next state is off it, SPEC 3), from a state that is not an obstacle cell."""
    cfg = tables.config
    off = cost_terms(cfg, tables.states.cpu()).off_road.to(tables.next_state.device) > 0
    at = tables.obstacle_mask()
    return (off | at[tables.next_state]) & ~at[:, None, None]  # at an obstacle the car does not move


def candidates(u_star: torch.Tensor, mixes) -> torch.Tensor:
    """``[1 + mL * len(mixes), mL]``: u* first, then (1 - eps) u* + eps e_a for every action a and eps."""
    mL = u_star.shape[-1]
    eye = torch.eye(mL, dtype=u_star.dtype, device=u_star.device)
    eps = torch.tensor(list(mixes), dtype=u_star.dtype, device=u_star.device)
    mixed = (1 - eps)[:, None, None] * u_star + eps[:, None, None] * eye  # [E, mL, mL]
    return torch.cat([u_star[None], mixed.reshape(-1, mL)])


def leader_play(U: torch.Tensor, how: str) -> torch.Tensor:
    """pi ``[C, mL]``: the distribution of the leader's action under each announcement ``U [C, mL]``:
    its first maximum (``argmax``, as the drives of Alg. 4) or ``U`` itself (``sample``)."""
    if how == "argmax":
        return torch.nn.functional.one_hot(U.argmax(-1), U.shape[-1]).to(U.dtype)
    return U


def expected_value(B: torch.Tensor, U: torch.Tensor, pi: torch.Tensor, lam, engagement: float = 1.0) -> torch.Tensor:
    """Q ``[..., C]``: her expected composite value pi^T B y(u) at x, for composites ``B [..., mL, mF]``
    (one per posterior draw, say) with rationality ``lam`` (a number or ``[...]``); where she decides with
    probability ``engagement`` s (SPEC 17), y = s softmax + (1 - s) e_keep."""
    lam = torch.as_tensor(lam, dtype=B.dtype, device=B.device)[..., None, None]
    y = torch.softmax(lam * torch.einsum("ca,...ab->...cb", U, B), dim=-1)
    if engagement != 1.0:
        y = engagement * y
        y[..., KEEP] += 1.0 - engagement
    return torch.einsum("ca,...ab,...cb->...c", pi, B, y)


def safe(B: torch.Tensor, U: torch.Tensor, pi: torch.Tensor, unsafe: torch.Tensor, margin: float,
         engagement: float = 1.0) -> torch.Tensor:
    """``[C]`` bool: every answer b unsafe given an action the leader may play (``unsafe [mL, mF]``)
    has B^T u at least ``margin`` below her best answer's, under the model ``B [mL, mF]`` at x, or
    under each of several models ``B [M, mL, mF]``. Where she decides with probability ``engagement`` < 1
    (SPEC 17) she plays keep otherwise, whatever its gap: an unsafe keep makes the candidate unsafe."""
    z = torch.einsum("ca,...ab->...cb", U, B)  # [..., C, mF]
    gap = z.amax(-1, keepdim=True) - z
    if engagement < 1.0:
        gap = gap.clone()
        gap[..., KEEP] = 0.0
    risky = ((pi > 0).to(B.dtype) @ unsafe.to(B.dtype)) > 0  # [C, mF]: unsafe under some played action
    bad = (risky & (gap < margin)).any(-1)
    return ~bad.reshape(-1, U.shape[0]).any(0)


def information_gain(precision: torch.Tensor, F: torch.Tensor) -> torch.Tensor:
    """1/2 log det(I + P^-1 F) ``[C]``: the expected information gain (nats) of an answer with
    Fisher information ``F [C, P, P]`` under a Gaussian posterior of precision ``P [P, P]``."""
    return 0.5 * (torch.linalg.slogdet(precision + F)[1] - torch.linalg.slogdet(precision)[1])


def choose(Q: torch.Tensor, gain: torch.Tensor, admissible: torch.Tensor, weight: float) -> int:
    """The candidate with the largest (Q - Q(u*)) + weight * gain among the admissible ones and u*
    (index 0, always admissible); ties go to the earlier candidate, so to u*."""
    score = (Q - Q[0]) + weight * gain
    score = torch.where(admissible | (torch.arange(len(Q), device=Q.device) == 0), score,
                        torch.full_like(score, -float("inf")))
    return int(score.argmax())
