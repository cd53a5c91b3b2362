"""Learning the driver from her own drives: online adaptation with safe information gathering
(SPEC.md section 12, issue 18).

What an assistant sees of her is her drives: at every step the state x, the strategy u it
announced there and her action b, a row at stage 0. After every step the driver model is
adapted on all her rows so far (the posterior mode under a Gaussian prior at the meta
parameters), and the next step is planned with it.

The functional core (tensors in, tensors out; ``theta = (params, log_lam)``, a driver model's
parameters and the log of her rationality):

* :func:`plan_of`, :func:`reaches` -- the FSE under a driver model (Alg. 4): the announcement, her
  V^F and predicted response; whether the drive it predicts reaches the goal;
* :func:`row_continuations`, :func:`drive_rows`, :func:`online_loss`, :func:`adapt_online` -- her
  rows with her continuation against the plan announced when she answered (differentiable in the
  model), the negative log-posterior of eq. (9) over them, and its minimum by Fisher scoring;
* :func:`candidates`, :func:`expected_value`, :func:`safe`, :func:`fisher`,
  :func:`posterior_precision`, :func:`information_gain`, :func:`choose` -- the announcement of one
  step (the information criterion below).

:class:`OnlineAssistant` is the shell: it keeps one driver's rows, the plans they were answered
under, the adapted parameters and the plan across steps and drives;
:func:`torchstack.checkpoint.save_profile` / :func:`~torchstack.checkpoint.load_profile` carry them
between runs. ``online.guard``: where the adapted model's own plan no longer brings her to the goal
in the steps left (as it predicts her) and the meta model's does, the step uses the meta model's.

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
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from torch.func import grad_and_value

from .config import KEEP, AdaptConfig, ConfigError, OnlineConfig, PlanConfig
from .data import Records
from .distributed import LOCAL
from .game import LeaderSolverOptions, driver_best_response, fse_dp
from .meta import inner_step, tree_map, trust_region
from .planning import Episode, pick
from .scenario import Tables, cost_terms

LOG_LAM_RANGE = (math.log(0.1), math.log(1000.0))
"""The range an estimated log lambda is kept in."""


# --------------------------------------------------------------------------- plans and outcomes


def plan_of(tables: Tables, utility: torch.Tensor, lam: float, options: LeaderSolverOptions = LeaderSolverOptions(),
            parallel=LOCAL):
    """The planner's FSE with driver model ``utility [S, mL, mF]`` as both players' utility (Alg. 4)
    and rationality ``lam``: ``(announced y^L [T, S, mL], her V^F under the model [T+1, S], her
    predicted response y^F [T, S, mF])``."""
    cfg = tables.config
    fse = fse_dp(tables.next_state, utility, utility, tables.terminal_reward, cfg.sigma, lam, cfg.gamma,
                 tables.arrival_goal, options, parallel)
    return fse.leader_policy, fse.driver_value, fse.driver_response


def reaches(tables: Tables, policy: torch.Tensor, response: torch.Tensor, x: int, steps: int) -> bool:
    """Whether the drive from ``x`` that a plan predicts (both players' first maxima at stage 0 of
    ``policy [T, S, mL]`` and ``response [T, S, mF]``) reaches the goal within ``steps`` steps."""
    goal = tables.goal_index
    lead, her = policy[0].argmax(-1), response[0].argmax(-1)
    for _ in range(steps):
        if x == goal:
            return True
        x = int(tables.next_state[x, lead[x], her[x]])
    return x == goal


def continuation(tables: Tables, VF1: torch.Tensor) -> torch.Tensor:
    """gamma V^F_1(f(x, a, b)) ``[S, mL, mF]`` from her values at stage 1 ``[S]``."""
    return tables.config.gamma * VF1[tables.next_state]


def true_continuation(tables: Tables, k: int, policy: torch.Tensor) -> torch.Tensor:
    """Her own gamma V^F_1(f(x, ., .)) ``[S, mL, mF]``: driver ``k`` (0-based) best-responding to the
    announced ``policy [T, S, mL]`` with her true utility and the scenario's lambda."""
    cfg = tables.config
    V, _ = driver_best_response(tables.next_state, tables.driver_reward[k], tables.terminal_reward, policy,
                                cfg.sigma, cfg.lam, cfg.gamma, tables.arrival_goal)
    return continuation(tables, V[1])


def unsafe_outcomes(tables: Tables) -> torch.Tensor:
    """``[S, mL, mF]`` bool: (x, a, b) collides (the next state is an obstacle cell) or leaves the road
    (the raw next state is off it, SPEC 3), from a state that is not an obstacle cell."""
    cfg = tables.config
    off = cost_terms(cfg, tables.states.cpu()).off_road.to(tables.next_state.device) > 0
    at = tables.obstacle_mask()
    return (off | at[tables.next_state]) & ~at[:, None, None]  # at an obstacle the car does not move


# --------------------------------------------------------------------------- rows and adaptation


def row_continuations(tables: Tables, utility: torch.Tensor, lam, plans: torch.Tensor, which: torch.Tensor,
                      states: torch.Tensor) -> torch.Tensor:
    """gamma V^F_1(f(x_n, ., .)) ``[N, mL, mF]`` of each of her rows under the driver model
    ``utility [S, mL, mF]`` and rationality ``lam``: her DP against the plan the assistant had
    announced when she answered (``plans [P, T, S, mL]``, ``which [N]`` each row's plan), for she
    weighed the future announced then. A softmax DP per plan, differentiable in the model."""
    cfg = tables.config
    ns = tables.next_state
    if not states.numel():
        return torch.zeros(0, *ns.shape[1:], dtype=utility.dtype, device=utility.device)
    V, _ = driver_best_response(ns, utility, tables.terminal_reward, plans, cfg.sigma, lam, cfg.gamma,
                                tables.arrival_goal)  # [P, T+1, S]
    return cfg.gamma * V[:, 1][which[:, None, None], ns[states]]


def drive_rows(rows: Records, policies: torch.Tensor, row_plan: torch.Tensor, mF: int):
    """Her observed steps as the loss's rows: ``(plans [P, T, S, mL] the plans they were answered
    under, which [N] each row's, leader [N, mL] the announced u, action [N, mF] one-hot, state [N])``
    from ``policies [*, T, S, mL]`` (every plan announced) and ``row_plan [N]`` (indices into it)."""
    used, which = torch.unique(row_plan, return_inverse=True)
    action = torch.nn.functional.one_hot(rows.action, mF).to(rows.leader.dtype)
    return policies[used], which, rows.leader, action, rows.state


def online_loss(model, tables: Tables, theta, plans: torch.Tensor, which: torch.Tensor, leader: torch.Tensor,
                action: torch.Tensor, state: torch.Tensor, anchor=None, prior: float = 1.0) -> torch.Tensor:
    """The negative log-posterior of her rows: -sum_n log y_n(b_n) + 1/(2 prior^2) ||v - v_meta||^2, with y_n = softmax(lam B_n^T u_n),
    B_n = g_hat(x_n) + gamma V^F_1(f(x_n, ., .)) (:func:`row_continuations`, a function of the model
    too), lam = exp(log_lam) and v = (the model's :meth:`prior_part`, log lam) (``anchor``: v_meta;
    None: no prior term).

    Eq. (9) summed, not averaged, with a Gaussian prior at the meta parameters: her answers are
    near-deterministic, so a few rows alone have their maximum likelihood at extreme coefficients,
    and as her on-policy rows pile up a mean would shrink the pull of the informative ones. Her
    continuation is differentiated, not held fixed: it moves with the coefficients as much as her
    stage utility does, and a loss with it held fixed has its minimum elsewhere after each update."""
    params, log_lam = theta
    lam = torch.exp(log_lam)
    g = model.utility(params)
    B = g[state] + row_continuations(tables, g, lam, plans, which, state)
    logp = torch.log_softmax(lam * torch.einsum("na,nab->nb", leader, B), dim=-1)
    loss = -(action * logp).sum()
    if anchor is not None:
        d = model.prior_part(params) - model.prior_part(anchor[0])
        loss = loss + (0.5 / prior ** 2) * ((d * d).sum() + (log_lam - anchor[1]) ** 2)
    return loss


def project_theta(model, theta):
    """theta mapped into its valid range: the model's projection, log lambda clipped to its range."""
    params, log_lam = theta
    return model.project(params), log_lam.clamp(*LOG_LAM_RANGE)


def posterior_precision(model, tables: Tables, theta, rows: tuple, prior: float, with_lam: bool) -> torch.Tensor:
    """``[P, P]`` the precision of the Laplace posterior of v = w (or (w, log lam)) after her rows:
    1/prior^2 I plus the sum of their Fisher information (:func:`fisher`, with each row's
    continuation at theta), the Gauss-Newton Hessian of :func:`online_loss` in v (its stage part)."""
    plans, which, leader, _, state = rows
    P = 6 + int(with_lam)
    prec = torch.eye(P, dtype=leader.dtype, device=leader.device) / prior ** 2
    if not state.numel():
        return prec
    params, log_lam = tree_map(torch.Tensor.detach, theta)
    cont = row_continuations(tables, model.utility(params), torch.exp(log_lam), plans, which, state)
    return prec + fisher(model, theta, state, cont, leader, with_lam).sum(0)


def adapt_online(model, tables: Tables, theta_meta, rows: tuple, steps: int, prior: float = 1.0, start=None,
                 with_lam: bool = False, alpha: float = 0.01, tol: float = 1e-6):
    """The maximum a posteriori parameters on her rows (:func:`online_loss`, prior centred at
    ``theta_meta``), by ``steps`` iterations from ``start`` (default ``theta_meta``; the previous
    step's estimate: the objective is the same, only the path to it is shorter).

    Structured models: Gauss-Newton (Fisher scoring) steps on v = w (and log lambda ``with_lam``),
    v <- project(v - t P^-1 grad), P from :func:`posterior_precision`, each step within the model's
    trust region and t halved until the projected point lowers the loss (a clipped Newton step need
    not), until a step is below ``tol`` (max norm); the residual model's r stays at the meta model's (a per-(x, a, b) table is not
    learned from a few drives). The tabular model: plain gradient steps of size ``alpha`` on its table."""
    anchor = tree_map(torch.Tensor.detach, theta_meta)
    theta = anchor if start is None else tree_map(torch.Tensor.detach, start)
    if model.kind == "tabular":
        loss = lambda th, *data: online_loss(model, tables, th, *data, anchor=anchor, prior=prior)  # noqa: E731
        for _ in range(steps):
            theta = tree_map(torch.Tensor.detach, inner_step(loss, theta, rows, (alpha, 0.0)))
        return theta
    radius = model.step_radius
    for _ in range(steps):
        params, log_lam = theta
        w = model.coefficients(params)

        def loss_v(v):
            lam_part = v[6] if with_lam else log_lam
            return online_loss(model, tables, (model.with_coefficients(params, v[:6]), lam_part), *rows,
                               anchor=anchor, prior=prior)
        v = torch.cat([w, log_lam.reshape(1)]) if with_lam else w
        g, now = grad_and_value(loss_v)(v)
        step = torch.linalg.solve(posterior_precision(model, tables, theta, rows, prior, with_lam), g)
        step = torch.cat([trust_region(step[:6], radius), step[6:].clamp(-1.0, 1.0)])
        now, t = float(now), 1.0
        for _ in range(8):  # backtracking: a step is taken only where the projected point lowers the loss
            w_new = w - t * step[:6]
            lam_new = (log_lam - t * step[6]) if with_lam else log_lam
            trial = project_theta(model, (model.with_coefficients(params, w_new), lam_new))
            trial_v = torch.cat([model.coefficients(trial[0]), trial[1].reshape(1)]) if with_lam \
                else model.coefficients(trial[0])
            if float(loss_v(trial_v)) <= now:
                break
            t *= 0.5
        else:
            break  # no step lowers the loss: theta is (within 2^-8 of the step) a minimum on its range
        moved = float((trial_v - v).abs().max())
        theta = tree_map(torch.Tensor.detach, trial)
        if moved < tol:
            break
    return theta


# --------------------------------------------------------------------------- the announcement of one step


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


def expected_value(B: torch.Tensor, U: torch.Tensor, pi: torch.Tensor, lam) -> torch.Tensor:
    """Q ``[..., C]``: her expected composite value pi^T B y(u) at x, for composites ``B [..., mL, mF]``
    (one per posterior draw, say) with rationality ``lam`` (a number or ``[...]``)."""
    lam = torch.as_tensor(lam, dtype=B.dtype, device=B.device)[..., None, None]
    y = torch.softmax(lam * torch.einsum("ca,...ab->...cb", U, B), dim=-1)
    return torch.einsum("ca,...ab,...cb->...c", pi, B, y)


def safe(B: torch.Tensor, U: torch.Tensor, pi: torch.Tensor, unsafe: torch.Tensor, margin: float) -> torch.Tensor:
    """``[C]`` bool: every answer b unsafe given an action the leader may play (``unsafe [mL, mF]``)
    has B^T u at least ``margin`` below her best answer's, under the model ``B [mL, mF]`` at x, or
    under each of several models ``B [M, mL, mF]``."""
    z = torch.einsum("ca,...ab->...cb", U, B)  # [..., C, mF]
    gap = z.amax(-1, keepdim=True) - z
    risky = ((pi > 0).to(B.dtype) @ unsafe.to(B.dtype)) > 0  # [C, mF]: unsafe under some played action
    bad = (risky & (gap < margin)).any(-1)
    return ~bad.reshape(-1, U.shape[0]).any(0)


def fisher(model, theta, states: torch.Tensor, cont: torch.Tensor, U: torch.Tensor, with_lam: bool) -> torch.Tensor:
    """Fisher information ``[N, P, P]`` of her answer at each (x_n, u_n) about v = w (P = 6), or
    (w, log lam) (P = 7) ``with_lam``: J^T (diag y - y y^T) J, J = d(lam B_n^T u_n)/dv, from the
    closed-form d g_w / d w (:func:`torchstack.scenario.coefficient_jacobian`; d/d log lam of the
    logits is the logits). ``states [N]``, ``cont [N, mL, mF]``, ``U [N, mL]``."""
    params, log_lam = theta
    params, lam = tree_map(torch.Tensor.detach, params), torch.exp(log_lam.detach())
    dg = model.coefficient_jacobian(params, states)  # [N, mL, mF, 6]
    J = lam * torch.einsum("na,nabp->nbp", U, dg)
    z = lam * torch.einsum("na,nab->nb", U, model.utility_at(params, states) + cont)
    if with_lam:
        J = torch.cat([J, z.unsqueeze(-1)], -1)
    y = torch.softmax(z, dim=-1)
    D = torch.diag_embed(y) - y.unsqueeze(-1) * y.unsqueeze(-2)
    return torch.einsum("nbp,nbc,ncq->npq", J, D, J)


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


# --------------------------------------------------------------------------- the shell


@dataclass
class OnlineEpisode(Episode):
    """One drive of the online assistant (a :class:`torchstack.planning.Episode`) and, per step, the
    announcement, whether it explored, whether her answer was unsafe, whether the guard used the
    meta model's plan, and the coefficients and lambda-hat after the step's adaptation."""

    announced: list = field(default_factory=list)
    explored: list = field(default_factory=list)
    unsafe: list = field(default_factory=list)
    fallback: list = field(default_factory=list)
    coefficients: list = field(default_factory=list)
    lam_hat: list = field(default_factory=list)


def empty_rows(tables: Tables) -> Records:
    dev, mL = tables.next_state.device, tables.next_state.shape[1]
    z = torch.zeros(0, dtype=torch.long, device=dev)
    return Records(z, z, z, z, torch.zeros(0, mL, dtype=tables.terminal_reward.dtype, device=dev), z)


class OnlineAssistant:
    """One driver's online assistant (SPEC 12): her rows, the parameters adapted on them, the plan.

    ``params_meta``: the driver model's meta parameters (``torchstack.models``); ``rows`` and
    ``theta``: where a profile left off (default: no rows, the meta parameters)."""

    def __init__(self, tables: Tables, model, params_meta, online: OnlineConfig, adapt: AdaptConfig,
                 plan: PlanConfig = PlanConfig(), options: LeaderSolverOptions = LeaderSolverOptions(),
                 parallel=LOCAL, rows: Records | None = None, theta=None, drives: int = 0,
                 policies: torch.Tensor | None = None, row_plan: torch.Tensor | None = None):
        self.tables, self.model, self.online, self.plan_cfg = tables, model, online, plan
        self.options, self.parallel = options, parallel
        dtype, dev = tables.terminal_reward.dtype, tables.next_state.device
        self.theta_meta = (tree_map(torch.Tensor.detach, params_meta),
                           torch.tensor(math.log(tables.config.lam), dtype=dtype, device=dev))
        self.adapt = adapt
        self.rows = empty_rows(tables) if rows is None else rows
        shape = (0, len(tables.config.sigma), *tables.next_state.shape[:2])
        self.policies = torch.zeros(shape, dtype=dtype, device=dev) if policies is None else policies
        """``[P, T, S, mL]`` every plan announced so far (her rows' continuations are taken against them)."""
        self.row_plan = torch.zeros(0, dtype=torch.long, device=dev) if row_plan is None else row_plan
        """``[N]`` the plan each of her rows was answered under."""
        self._rows_cache = None
        self.theta = self.theta_meta if theta is None else theta
        self.drives = drives
        self.unsafe_table = unsafe_outcomes(tables)
        self._plan, self._planned, self._true, self._meta = None, None, None, None
        self.plans_made = 0
        structured = model.kind != "tabular"
        if not structured and (online.explore == "info" or online.estimate_lam):
            what = "online.explore = 'info'" if online.explore == "info" else "online.estimate_lam"
            raise ConfigError(f"{what} needs a driver model with coefficients (train.model = features or residual); "
                              "for the tabular model use --set online.explore=none or epsilon")

    @property
    def params(self):
        """The driver model's current (adapted) parameters."""
        return self.theta[0]

    @property
    def lam_hat(self) -> float:
        return float(torch.exp(self.theta[1]))

    def coefficients(self):
        return self.model.coefficients(self.params) if self.model.kind != "tabular" else None

    def plan(self):
        """``(policy [T, S, mL], V^F [T+1, S], her predicted y^F [T, S, mF])`` under the current
        parameters (its index in ``policies``: ``_plan_index``). A plan is kept until
        the model's utility or lambda-hat moves by more than ``online.replan_tol`` (max norm)."""
        g, lam = self.model.utility(self.params).detach(), self.lam_hat
        if self._planned is not None:
            g0, lam0 = self._planned
            if float((g - g0).abs().max()) <= self.online.replan_tol and abs(lam - lam0) <= self.online.replan_tol:
                return self._plan
        self._plan = plan_of(self.tables, g, lam, self.options, self.parallel)
        self._planned = (g, lam)
        self.plans_made += 1
        self._plan_index = self._announced_index(self._plan[0])
        return self._plan

    def _announced_index(self, policy: torch.Tensor) -> int:
        """The index of ``policy [T, S, mL]`` among the plans announced so far, added if new (an
        earlier plan announced again, such as the guard's, shares its DP in the loss)."""
        if self.policies.shape[0]:
            same = (self.policies - policy).abs().flatten(1).amax(1) <= 1e-12
            if bool(same.any()):
                return int(same.nonzero()[0, 0])
        self.policies = torch.cat([self.policies, policy[None]])
        return self.policies.shape[0] - 1

    def rows_now(self):
        """Her rows for the loss (:func:`drive_rows`), kept while no row is added."""
        if self._rows_cache is None or self._rows_cache[0] != len(self.rows):
            self._rows_cache = (len(self.rows), drive_rows(self.rows, self.policies, self.row_plan,
                                                           self.tables.next_state.shape[2]))
        return self._rows_cache[1]

    def her_continuation(self, k: int, index: int) -> torch.Tensor:
        """Her own gamma V^F_1 ``[S, mL, mF]`` against announced plan ``index`` (kept while it is the same)."""
        if self._true is None or self._true[0] != (k, index):
            self._true = ((k, index), true_continuation(self.tables, k, self.policies[index]))
        return self._true[1]

    def meta_plan(self):
        """The meta model's plan (with the scenario's lambda) and its index among the announced plans:
        the fallback of ``online.guard``."""
        if self._meta is None:
            plan = plan_of(self.tables, self.model.utility(self.theta_meta[0]).detach(), float(torch.exp(self.theta_meta[1])),
                           self.options, self.parallel)
            self._meta = (plan, self._announced_index(plan[0]))
        return self._meta

    def announce(self, x: int, policy: torch.Tensor, cont: torch.Tensor, generator: torch.Generator | None):
        """The announcement at ``x`` (``online.explore``) and whether it differs from the plan's."""
        o, u_star = self.online, policy[0, x]
        if o.explore == "none":
            return u_star, False
        B = self.model.utility_at(self.params, torch.tensor([x], device=cont.device))[0].detach() + cont[x]
        unsafe, lam, how = self.unsafe_table[x], self.lam_hat, self.plan_cfg.planner_action
        if o.explore == "epsilon":
            d = -torch.log(torch.rand(u_star.shape[-1], generator=generator, dtype=u_star.dtype)).to(u_star.device)
            u = (1 - o.epsilon) * u_star + o.epsilon * d / d.sum()
            ok = bool(safe(B, u[None], leader_play(u[None], how), unsafe, o.margin)[0])
            return (u, True) if ok else (u_star, False)
        U = candidates(u_star, o.mixes)
        pi = leader_play(U, how)
        precision = self.precision()
        Bs, lams = self.posterior_rows(x, cont, precision)  # [M, mL, mF], [M]
        Q = expected_value(Bs, U, pi, lams).mean(0)
        admissible = safe(B, U, pi, unsafe, o.margin) & safe(Bs, U, pi, unsafe, o.margin)
        states = torch.full((U.shape[0],), x, dtype=torch.long, device=U.device)
        F = fisher(self.model, self.theta, states, cont[x].expand(U.shape[0], *cont.shape[1:]), U, o.estimate_lam)
        c = choose(Q, information_gain(precision, F), admissible, o.weight)
        return U[c], c != 0 and not torch.equal(U[c], u_star)

    def posterior_rows(self, x: int, cont: torch.Tensor, precision: torch.Tensor):
        """Her composite at ``x`` ``[M, mL, mF]`` and lambda ``[M]`` under ``online.samples`` draws of v
        from the Laplace posterior N(v-hat, P^-1) (projected into the valid range), seeded by the
        number of her rows, so that a drive is reproducible."""
        o, params, log_lam = self.online, self.params, self.theta[1]
        w = self.model.coefficients(params)
        v = torch.cat([w, log_lam.reshape(1)]) if o.estimate_lam else w
        L = torch.linalg.cholesky(torch.linalg.inv(precision))
        g = torch.Generator().manual_seed(1 + len(self.rows))
        z = torch.randn(o.samples, v.shape[0], generator=g, dtype=v.dtype).to(v.device)
        draws = v + z @ L.T
        W = self.model.project(self.model.with_coefficients(params, draws[:, :6]))
        here = torch.tensor([x], device=cont.device)
        Bs = self.model.utility_at(W, here)[:, 0] + cont[x]
        lams = torch.exp(draws[:, 6].clamp(*LOG_LAM_RANGE)) if o.estimate_lam else torch.full((o.samples,), self.lam_hat)
        return Bs.detach(), lams

    def precision(self) -> torch.Tensor:
        """The Laplace posterior precision of v after her rows so far (:func:`posterior_precision`)."""
        return posterior_precision(self.model, self.tables, self.theta, self.rows_now(), self.online.prior,
                                   self.online.estimate_lam)

    def observe(self, x: int, u: torch.Tensor, b: int, k: int, index: int, first_of_drive: bool = False) -> None:
        """Add her answer ``b`` to ``u`` at ``x`` (under announced plan ``index``) and adapt on all her rows from
        the previous estimate; at a drive's first step also from the meta parameters, keeping the one
        with the lower loss (the loss is not convex; once a drive bounds the cost of a second fit)."""
        one = lambda v: torch.tensor([v], device=u.device)  # noqa: E731
        self.rows = Records.cat([self.rows, Records(one(k), one(self.drives), one(0), one(x), u[None].detach(), one(b))])
        self.row_plan = torch.cat([self.row_plan, one(index)])
        o, rows = self.online, self.rows_now()
        starts = (self.theta, None) if first_of_drive else (self.theta,)
        fits = [adapt_online(self.model, self.tables, self.theta_meta, rows, o.steps, o.prior, start=start,
                             with_lam=o.estimate_lam, alpha=self.adapt.alpha) for start in starts]
        losses = [float(online_loss(self.model, self.tables, th, *rows, anchor=self.theta_meta, prior=o.prior))
                  for th in fits]
        self.theta = fits[int(losses[-1] < losses[0])]  # the better of the warm and the meta start (not convex)

    def drive(self, k: int, start: int, generator: torch.Generator | None = None, driver_action: str | None = None,
              max_steps: int | None = None) -> OnlineEpisode:
        """One drive of driver ``k`` (0-based) from flat state ``start``, learning at every step."""
        tables, cfg = self.tables, self.tables.config
        how_b = driver_action or self.plan_cfg.driver_action
        max_steps = max_steps or self.plan_cfg.max_steps
        g_true = tables.driver_reward[k]
        x = int(start)
        ep = OnlineEpisode([x], [], [], [], reached=(x == tables.goal_index))
        for _ in range(max_steps):
            if ep.reached:
                break
            (policy, VF, response), index = self.plan(), self._plan_index
            fallback = False
            if self.online.guard and not reaches(tables, policy, response, x, max_steps - ep.steps):
                meta, meta_index = self.meta_plan()
                if reaches(tables, meta[0], meta[2], x, max_steps - ep.steps):
                    (policy, VF, response), index, fallback = meta, meta_index, True
            cont = continuation(tables, VF[1])
            u, explored = (policy[0, x], False) if fallback else self.announce(x, policy, cont, generator)
            a = pick(u, self.plan_cfg.planner_action, generator)
            if cfg.sigma[0]:
                y = torch.softmax(cfg.lam * u @ (g_true[x] + self.her_continuation(k, index)[x]), dim=-1)
                b = pick(y, how_b, generator)
            else:
                b = KEEP
            x2 = ep.step(tables, g_true, x, a, b)
            ep.announced.append(u.tolist())
            ep.explored.append(bool(explored))
            ep.unsafe.append(bool(self.unsafe_table[x, a, b]))
            ep.fallback.append(fallback)
            if cfg.sigma[0]:
                self.observe(x, u, b, k, index, first_of_drive=ep.steps == 1)
            c = self.coefficients()
            ep.coefficients.append(None if c is None else c.tolist())
            ep.lam_hat.append(self.lam_hat)
            x = x2
        self.drives += 1
        return ep
