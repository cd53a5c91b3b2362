"""Learning the driver from her drive rows (SPEC 12): her continuations, the loss, its minimum.

What an assistant sees of her is her drives: at every step the state x, the strategy u it
announced there and her action b, a row at stage 0. After every step the driver model is
adapted on all her rows so far (the posterior mode under a Gaussian prior at the meta
parameters), and the next step is planned with it (the online assistant,
:mod:`torchstack.drive.online`); recorded drives are the same rows (SPEC 16).

The functional core (tensors in, tensors out; ``theta = (params, log_lam)``, a driver model's
parameters and the log of her rationality):

* :func:`row_continuations`, :func:`drive_rows`, :func:`online_loss`, :func:`adapt_online` -- her
  rows with her continuation against the plan announced when she answered (differentiable in the
  model), the negative log-posterior of eq. (9) over them, and its minimum by Fisher scoring;
  :func:`posterior_precision`, the Laplace posterior's precision after her rows, from :func:`fisher`
  (the Fisher information of her softmax answer).

Among traffic (SPEC 14) a plan is made at every episode step (``road``: the
:class:`~torchstack.game.layouts.Road` driven, ``step``: the step a plan was made at): each plan's
stages see the vehicles of its step, a row's stage utility is the model's among the vehicles of its
plan's step (the vehicles' part with the model's own coefficients w, differentiable), and her
continuation is 0 after a move that meets a vehicle. Without a road every function is as before.
"""
from __future__ import annotations

import math

import torch
from torch.func import vjp

from ..config import KEEP
from ..game.fse import driver_best_response
from ..game.layouts import Road
from ..game.scenario import Tables
from .data import Records
from .engagement import answer_nll, engagement_logit
from .meta import inner_step, tree_map, trust_region
from .reach import (
    RowPlans,
    among,
    local_continuations,
    row_plans,
    row_stages,
    vehicle_coefficients,
    vehicle_part,
    vehicle_rows,
)

LOG_LAM_RANGE = (math.log(0.1), math.log(1000.0))
"""The range an estimated log lambda is kept in."""


def row_continuations(tables: Tables, utility: torch.Tensor, lam, plans: torch.Tensor, which: torch.Tensor,
                      states: torch.Tensor, road: Road | None = None, w: torch.Tensor | None = None,
                      steps: torch.Tensor | None = None, local: bool | RowPlans = True, sigma=None) -> torch.Tensor:
    """gamma V^F_1(f(x_n, ., .)) ``[N, mL, mF]`` of each of her rows under the driver model
    ``utility [S, mL, mF]`` and rationality ``lam``: her DP against the plan the assistant had
    announced when she answered (``plans [P, T, S, mL]``, ``which [N]`` each row's plan), for she
    weighed the future announced then. A softmax DP per plan, differentiable in the model.
    Among traffic (``road``): plan p was made at episode step ``steps[p]``, its stages among the
    vehicles of that step as the model sees them (coefficients ``w [6]``), 0 after a collision; each plan's
    DP runs on the states its rows' continuations reach (``local``, :mod:`torchstack.learn.reach`: the same
    values as on every state; their :class:`~torchstack.learn.reach.RowPlans` where the caller has them).
    ``sigma``: her engagement s_t as the model has it (SPEC 17; default the scenario's sigma); V^F_1 takes
    its stages 1..T-1 (a row answers stage 0)."""
    cfg = tables.config
    sigma = cfg.sigma if sigma is None else sigma
    ns = tables.next_state
    if not states.numel():
        return torch.zeros(0, *ns.shape[1:], dtype=utility.dtype, device=utility.device)
    if among(road) and local is not False:
        rp = local if isinstance(local, RowPlans) else row_plans(tables, road, plans, which, states, steps)
        return local_continuations(tables, utility, w, lam, rp, which, states, sigma)
    g, alive = utility, None
    if among(road):
        st, inv = road.stacked_stages(steps)
        extra = road.vehicle_utility(st, w)[inv]  # [P, T, S, mL, mF]
        g = tuple(utility + extra[:, t] for t in range(extra.shape[1]))
        alive = (~st.collide)[inv].transpose(0, 1)  # [T, P, S, mL, mF]
    V, _ = driver_best_response(ns, g, tables.terminal_reward, plans, sigma, lam, cfg.gamma,
                                tables.arrival_goal, alive=alive)  # [P, T+1, S]
    cont = cfg.gamma * V[:, 1][which[:, None, None], ns[states]]
    if alive is None:
        return cont
    return torch.where(alive[0][which, states], cont, torch.zeros_like(cont))


def drive_rows(rows: Records, policies: torch.Tensor, row_plan: torch.Tensor, mF: int,
               plan_steps: torch.Tensor | None = None):
    """Her observed steps as the loss's rows: ``(plans [P, T, S, mL] the plans they were answered
    under, steps [P] the episode step each was made at, which [N] each row's, leader [N, mL] the
    announced u, action [N, mF] one-hot, state [N])`` from ``policies [*, T, S, mL]`` (every plan
    announced), ``row_plan [N]`` (indices into it) and ``plan_steps [*]`` (default: all at step 0)."""
    used, which = torch.unique(row_plan, return_inverse=True)
    action = torch.nn.functional.one_hot(rows.action, mF).to(rows.leader.dtype)
    steps = torch.zeros(used.shape[0], dtype=torch.long, device=used.device) if plan_steps is None \
        else plan_steps[used]
    return policies[used], steps, which, rows.leader, action, rows.state


def online_loss(model, tables: Tables, theta, plans: torch.Tensor, steps: torch.Tensor, which: torch.Tensor,
                leader: torch.Tensor, action: torch.Tensor, state: torch.Tensor, anchor=None, prior: float = 1.0,
                road: Road | None = None) -> torch.Tensor:
    """The negative log-posterior of her rows: -sum_n log y_n(b_n) + 1/(2 prior^2) ||v - v_meta||^2, with y_n =
    softmax(lam B_n^T u_n),
    B_n = g_hat(x_n) + gamma V^F_1(f(x_n, ., .)) (:func:`row_continuations`, a function of the model
    too; among traffic g_hat_n is the model's stage utility among the vehicles of its plan's step,
    :func:`vehicle_rows`), lam = exp(log_lam) and v = (the model's :meth:`prior_part`, log lam, and rho_0 where it
    learns her engagement: then y_n is the mixture with keep at stage 0, SPEC 17) (``anchor``: v_meta;
    None: no prior term).

    Eq. (9) summed, not averaged, with a Gaussian prior at the meta parameters: her answers are
    near-deterministic, so a few rows alone have their maximum likelihood at extreme coefficients,
    and as her on-policy rows pile up a mean would shrink the pull of the informative ones. Her
    continuation is differentiated, not held fixed: it moves with the coefficients as much as her
    stage utility does, and a loss with it held fixed has its minimum elsewhere after each update."""
    return _loss_and_continuation(model, tables, theta, plans, steps, which, leader, action, state, anchor, prior,
                                  road)[0]


def _loss_and_continuation(model, tables: Tables, theta, plans, steps, which, leader, action, state, anchor, prior,
                           road, local=True):
    """:func:`online_loss` and, detached, her rows' continuation ``[N, mL, mF]`` it was computed with (what
    :func:`posterior_precision` takes at the same theta: one DP serves both); ``local``: as
    :func:`row_continuations`' (its RowPlans, made once for an adaptation's many evaluations)."""
    params, log_lam = theta
    lam = torch.exp(log_lam)
    g = model.utility(params)
    w = vehicle_coefficients(model, params, tables) if among(road) else None
    cont = row_continuations(tables, g, lam, plans, which, state, road, w, steps, local, model.sigma(params))
    B = g[state] + cont
    if among(road):
        stages = row_stages(local, which) if isinstance(local, RowPlans) else None  # stacked once per adaptation
        B = B + vehicle_rows(road, w, steps[which], state, stages)
    logits = lam * torch.einsum("na,nab->nb", leader, B)
    if engagement_logit(params) is None:
        loss = -(action * torch.log_softmax(logits, dim=-1)).sum()
    else:  # her answer is the mixture at stage 0 of its plan (SPEC 17)
        loss = answer_nll(logits, action, params, torch.zeros_like(state)).sum()
    if anchor is not None:
        d = _prior_vector(model, params) - _prior_vector(model, anchor[0])
        loss = loss + (0.5 / prior ** 2) * ((d * d).sum() + (log_lam - anchor[1]) ** 2)
    return loss, cont.detach()


def _prior_vector(model, params) -> torch.Tensor:
    """What the prior holds near the meta parameters: the model's :meth:`prior_part` and, where it learns her
    engagement, the logit of s_0 (the stage her rows answer; SPEC 17)."""
    rho = engagement_logit(params)
    part = model.prior_part(params)
    return part if rho is None else torch.cat([part.reshape(-1), rho[:1]])


def online_vector(model, theta, with_lam: bool) -> torch.Tensor:
    """v, what online adaptation moves: w ``[6]``, then log lambda ``with_lam``, then, where the model learns
    her engagement, rho_0 = logit s_0 (her rows answer stage 0 alone, so they say nothing of s_1..s_{T-1})."""
    params, log_lam = theta
    parts = [model.coefficients(params)] + ([log_lam.reshape(1)] if with_lam else [])
    rho = engagement_logit(params)
    return torch.cat(parts if rho is None else parts + [rho[:1]])


def with_online_vector(model, theta, v: torch.Tensor, with_lam: bool):
    """theta with :func:`online_vector`'s entries replaced by ``v``."""
    params, log_lam = theta
    out = model.with_coefficients(params, v[:6])
    rho = engagement_logit(params)
    if rho is not None:
        out = out._replace(logit=torch.cat([v[-1:], rho[1:]]))
    return out, (v[6] if with_lam else log_lam)


def project_theta(model, theta):
    """theta mapped into its valid range: the model's projection, log lambda clipped to its range."""
    params, log_lam = theta
    return model.project(params), log_lam.clamp(*LOG_LAM_RANGE)


def posterior_precision(model, tables: Tables, theta, rows: tuple, prior: float, with_lam: bool,
                        road: Road | None = None, continuation: torch.Tensor | None = None,
                        with_engagement: bool = False) -> torch.Tensor:
    """``[P, P]`` the precision of the Laplace posterior of v = w (or (w, log lam)) after her rows:
    1/prior^2 I plus the sum of their Fisher information (:func:`fisher`, with each row's
    continuation at theta), the Gauss-Newton Hessian of :func:`online_loss` in v (its stage part;
    among traffic with the vehicles' part of her stage utility and its derivative in w). ``continuation``: her
    rows' continuation at theta where the caller has it (:func:`row_continuations`; else computed here).
    ``with_engagement``: of :func:`online_vector` with rho_0 where the model learns her engagement (else of w
    and log lam, given s_0: what the information criterion asks about)."""
    plans, steps, which, leader, _, state = rows
    engaged = with_engagement and engagement_logit(theta[0]) is not None
    P = 6 + int(with_lam) + int(engaged)
    prec = torch.eye(P, dtype=leader.dtype, device=leader.device) / prior ** 2
    if not state.numel():
        return prec
    params, log_lam = tree_map(torch.Tensor.detach, theta)
    extra, jac = vehicle_part(model, tables, params, road, steps[which], state)
    cont = continuation
    if cont is None:
        w = vehicle_coefficients(model, params, tables) if among(road) else None
        cont = row_continuations(tables, model.utility(params), torch.exp(log_lam), plans, which, state, road, w, steps,
                                 sigma=model.sigma(params))
    if extra is not None:
        cont = cont + extra
    return prec + fisher(model, theta, state, cont, leader, with_lam, jac, engaged).sum(0)


def adapt_online(model, tables: Tables, theta_meta, rows: tuple, steps: int, prior: float = 1.0, start=None,
                 with_lam: bool = False, alpha: float = 0.01, tol: float = 1e-6, road: Road | None = None):
    """The maximum a posteriori parameters on her rows (:func:`online_loss`, prior centred at
    ``theta_meta``), by ``steps`` iterations from ``start`` (default ``theta_meta``; the previous
    step's estimate: the objective is the same, only the path to it is shorter).

    Structured models: Gauss-Newton (Fisher scoring) steps on v = :func:`online_vector` (w, log lambda ``with_lam``,
    rho_0 where the model learns her engagement),
    v <- project(v - t P^-1 grad), P from :func:`posterior_precision`, each step within the model's
    trust region and t halved until the projected point lowers the loss (a clipped Newton step need
    not), until a step is below ``tol`` (max norm); the residual model's r stays at the meta model's (a per-(x, a, b)
    table is not
    learned from a few drives). The tabular model: plain gradient steps of size ``alpha`` on its table.
    ``road``: the road her rows were driven on, among traffic."""
    anchor = tree_map(torch.Tensor.detach, theta_meta)
    theta = anchor if start is None else tree_map(torch.Tensor.detach, start)
    if not model.learns_coefficients:
        def loss(th, *data):
            return online_loss(model, tables, th, *data, anchor=anchor, prior=prior, road=road)
        for _ in range(steps):
            theta = tree_map(torch.Tensor.detach, inner_step(loss, theta, rows, (alpha, 0.0)))
        return theta
    radius = model.step_radius
    plans, steps_made, which, _, _, state = rows
    local = row_plans(tables, road, plans, which, state, steps_made) if among(road) and state.numel() else True

    def evaluated(base, v):  # her loss at v, its gradient on demand and her rows' continuation: one DP
        def loss(u):
            return _loss_and_continuation(model, tables, with_online_vector(model, base, u, with_lam), *rows,
                                          anchor=anchor, prior=prior, road=road, local=local)
        now, pull, cont = vjp(loss, v, has_aux=True)
        return now.detach(), lambda: pull(torch.ones_like(now))[0], cont

    v = online_vector(model, theta, with_lam)
    at = None  # the accepted trial's evaluation
    for _ in range(steps):
        now, grad_of, cont = at or evaluated(theta, v)
        g, at, grad_of = grad_of(), None, None  # its graph is freed before the trials record theirs
        step = torch.linalg.solve(posterior_precision(model, tables, theta, rows, prior, with_lam, road, cont, True), g)
        step = torch.cat([trust_region(step[:6], radius), step[6:].clamp(-1.0, 1.0)])
        now, t = float(now), 1.0
        for _ in range(8):  # backtracking: a step is taken only where the projected point lowers the loss
            trial = project_theta(model, with_online_vector(model, theta, v - t * step, with_lam))
            trial_v = online_vector(model, trial, with_lam)
            at = evaluated(trial, trial_v)  # at the point it would take (its DP then serves the next step)
            if float(at[0]) <= now:
                break
            t *= 0.5
        else:
            break  # no step lowers the loss: theta is (within 2^-8 of the step) a minimum on its range
        moved = float((trial_v - v).abs().max())
        theta, v = tree_map(torch.Tensor.detach, trial), trial_v
        if moved < tol:
            break
    return theta


def fisher(model, theta, states: torch.Tensor, cont: torch.Tensor, U: torch.Tensor, with_lam: bool,
           extra_jacobian: torch.Tensor | None = None, with_engagement: bool = False) -> torch.Tensor:
    """Fisher information ``[N, P, P]`` of her answer at each (x_n, u_n) about v = w (P = 6), or
    (w, log lam) (P = 7) ``with_lam``: J^T (diag y - y y^T) J, J = d(lam B_n^T u_n)/dv, from the
    closed-form d g_w / d w (:func:`torchstack.game.scenario.coefficient_jacobian`; d/d log lam of the
    logits is the logits). ``states [N]``, ``cont [N, mL, mF]`` (what B_n adds to the model's
    utility at x_n), ``U [N, mL]``; ``extra_jacobian [N, mL, mF, 6]``: the derivative in w of what
    ``cont`` holds besides her continuation (the vehicles' part of her stage utility, SPEC 14).

    Where the model learns her engagement (SPEC 17) her answer at stage 0 is the mixture
    p = s y + (1 - s) e_keep (s = s_0): F = sum_b (dp_b/dv)(dp_b/dv)^T / p_b, which is the above at s = 1;
    ``with_engagement`` adds v's last entry rho_0 = logit s_0, dp/drho = s (1 - s)(y - e_keep)."""
    params, log_lam = theta
    params, lam = tree_map(torch.Tensor.detach, params), torch.exp(log_lam.detach())
    dg = model.coefficient_jacobian(params, states)  # [N, mL, mF, 6]
    if extra_jacobian is not None:
        dg = dg + extra_jacobian
    J = lam * torch.einsum("na,nabp->nbp", U, dg)
    z = lam * torch.einsum("na,nab->nb", U, model.utility_at(params, states) + cont)
    if with_lam:
        J = torch.cat([J, z.unsqueeze(-1)], -1)
    y = torch.softmax(z, dim=-1)
    rho = engagement_logit(params)
    if rho is None:
        D = torch.diag_embed(y) - y.unsqueeze(-1) * y.unsqueeze(-2)
        return torch.einsum("nbp,nbc,ncq->npq", J, D, J)
    s = torch.sigmoid(rho[0])
    keep = torch.zeros_like(y)
    keep[..., KEEP] = 1.0
    dp = s * y.unsqueeze(-1) * (J - torch.einsum("nb,nbp->np", y, J).unsqueeze(-2))  # [N, mF, P]
    if with_engagement:
        dp = torch.cat([dp, (s * (1 - s) * (y - keep)).unsqueeze(-1)], -1)
    p = s * y + (1 - s) * keep
    return torch.einsum("nbp,nbq->npq", dp / p.clamp_min(1e-300).unsqueeze(-1), dp)
