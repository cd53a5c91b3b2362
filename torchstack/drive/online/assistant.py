"""One driver's online assistant (SPEC 12): her rows, the parameters adapted on them, the plan.

The shell around :mod:`torchstack.learn.rows` (the adaptation) and
:mod:`torchstack.drive.online.information` (what each step announces): it keeps her rows, the plans they
were answered under, the adapted parameters and the plan across steps and drives;
:func:`torchstack.checkpoint.save_profile` / :func:`~torchstack.checkpoint.load_profile` carry them
between runs. ``online.guard``: where the adapted model's own plan no longer brings her to the goal
in the steps left (as it predicts her) and the meta model's does, the step uses the meta model's.

Among traffic (SPEC 14) a plan is made at every step with the vehicles where they will be (the
model sees them with its own coefficients), each plan's step is kept beside it (her rows' DPs are
against the plans they were answered under, among the vehicles of their steps), a move that meets
a vehicle is unsafe to explore toward and ends the drive (``crashed``), and the guard asks of a
plan that it meets no vehicle and gains ground within its horizon (:func:`~torchstack.drive.planning.plans.progresses`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch

from ...config import KEEP, AdaptConfig, ConfigError, OnlineConfig, PlanConfig, step_limit
from ...game.distributed import LOCAL
from ...game.layouts import Road
from ...game.scenario import Tables
from ...game.solver import LeaderSolverOptions
from ...learn.data import Records
from ...learn.meta import tree_map
from ...learn.reach import vehicle_coefficients, vehicle_part, vehicle_rows
from ...learn.rows import LOG_LAM_RANGE, adapt_online, drive_rows, fisher, online_loss, posterior_precision
from ..planning.drives import Episode, Turn, pick
from ..planning.plans import continuation, plan_of, progresses, reaches, true_continuation
from .information import candidates, choose, expected_value, information_gain, leader_play, safe, unsafe_outcomes


@dataclass
class OnlineEpisode(Episode):
    """One drive of the online assistant (a :class:`torchstack.drive.planning.Episode`) and, per step, the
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

    ``params_meta``: the driver model's meta parameters (``torchstack.learn.models``); ``rows`` and
    ``theta``: where a profile left off (default: no rows, the meta parameters); ``road``: the
    :class:`~torchstack.game.layouts.Road` of ``tables`` (default: made here; share one to share its
    cached stage tables)."""

    def __init__(self, tables: Tables, model, params_meta, online: OnlineConfig, adapt: AdaptConfig,
                 plan: PlanConfig = PlanConfig(), options: LeaderSolverOptions = LeaderSolverOptions(),
                 parallel=LOCAL, rows: Records | None = None, theta=None, drives: int = 0,
                 policies: torch.Tensor | None = None, row_plan: torch.Tensor | None = None,
                 plan_steps: torch.Tensor | None = None, road: Road | None = None):
        self.tables, self.model, self.online, self.plan_cfg = tables, model, online, plan
        self.road = road if road is not None and road.has_traffic else Road(tables) if tables.config.traffic else None
        self._safety = self.road if self.road is not None else road if road is not None else Road(tables)
        """The road whose shield the plans keep to (the still road's, where there is no traffic)."""
        self.options, self.parallel = options, parallel
        self.engaged = getattr(model, "engaged", False)
        """Whether the model learns her engagement (SPEC 17): then s_0 is adapted with w, the plans take its s_t."""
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
        self.plan_steps = torch.zeros(self.policies.shape[0], dtype=torch.long, device=dev) if plan_steps is None \
            else plan_steps
        """``[P]`` the episode step each announced plan was made at (0 without traffic)."""
        self._rows_cache = None
        self.theta = self.theta_meta if theta is None else theta
        self.drives = drives
        self.unsafe_table = unsafe_outcomes(tables)
        self._plan, self._planned, self._true, self._meta = None, None, None, {}
        self.plans_made = 0
        if not model.learns_coefficients and (online.explore == "info" or online.estimate_lam):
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
        """w now, None for a model that learns no coefficients (the tabular one)."""
        return self.model.coefficients(self.params) if self.model.learns_coefficients else None

    def plan(self, step: int = 0, x: int | None = None):
        """``(policy [T, S, mL], V^F [T+1, S], her predicted y^F [T, S, mF])`` under the current
        parameters (its index in ``policies``: ``_plan_index``). A plan is kept until
        the model's utility or lambda-hat moves by more than ``online.replan_tol`` (max norm); among
        traffic, a plan is made at every episode ``step``, on X_set of her state ``x`` (``plan_of``)."""
        g, lam, s = self.model.utility(self.params).detach(), self.lam_hat, self.model.sigma(self.params)
        step, x = (step, x) if self.road is not None else (0, None)
        if self._planned is not None:
            g0, lam0, s0, step0 = self._planned
            if (step, x) == step0 and float((g - g0).abs().max()) <= self.online.replan_tol \
                    and max(abs(lam - lam0), *(abs(a - b) for a, b in zip(s, s0))) <= self.online.replan_tol:
                return self._plan
        self._plan = self._plan_with(self.params, g, lam, step, x)
        self._planned = (g, lam, s, (step, x))
        self.plans_made += 1
        self._plan_index = self._announced_index(self._plan[0], step)
        return self._plan

    def _plan_with(self, params, g: torch.Tensor, lam: float, step: int, x: int | None = None):
        w = vehicle_coefficients(self.model, params, self.tables).detach() if self.road is not None else None
        pc = self.plan_cfg
        return plan_of(self.tables, g, lam, self.options, self.parallel, pc.terminal_value, pc.terminal_stages,
                       self.road, w, step, x, self.model.sigma(params), self.allowed(step), pc.tremble)

    def allowed(self, step: int) -> torch.Tensor | None:
        """``[T, S, mL]`` the shield's mask of a plan made at ``step`` (``plan.shield``, SPEC 19), or None."""
        if self.plan_cfg.shield != "keep":
            return None
        return self._safety.shield(step)

    def _announced_index(self, policy: torch.Tensor, step: int = 0) -> int:
        """The index of ``policy [T, S, mL]`` (made at episode ``step``) among the plans announced so far,
        added if new (an earlier plan announced again, such as the guard's, shares its DP in the loss)."""
        if self.policies.shape[0]:
            same = ((self.policies - policy).abs().flatten(1).amax(1) <= 1e-12) & (self.plan_steps == step)
            if bool(same.any()):
                return int(same.nonzero()[0, 0])
        self.policies = torch.cat([self.policies, policy[None]])
        self.plan_steps = torch.cat([self.plan_steps, torch.tensor([step], device=self.plan_steps.device)])
        return self.policies.shape[0] - 1

    def rows_now(self):
        """Her rows for the loss (:func:`drive_rows`), kept while no row is added."""
        if self._rows_cache is None or self._rows_cache[0] != len(self.rows):
            self._rows_cache = (len(self.rows), drive_rows(self.rows, self.policies, self.row_plan,
                                                           self.tables.next_state.shape[2], self.plan_steps))
        return self._rows_cache[1]

    def her_continuation(self, k: int, index: int) -> torch.Tensor:
        """Her own gamma V^F_1 ``[S, mL, mF]`` against announced plan ``index`` (kept while it is the same)."""
        if self._true is None or self._true[0] != (k, index):
            self._true = ((k, index), true_continuation(self.tables, k, self.policies[index], self.road,
                                                        int(self.plan_steps[index])))
        return self._true[1]

    def meta_plan(self, step: int = 0, x: int | None = None):
        """The meta model's plan (with the scenario's lambda) and its index among the announced plans:
        the fallback of ``online.guard`` (among traffic, the one made at ``step``, on X_set of ``x``)."""
        key = (step, x) if self.road is not None else (0, None)
        if key not in self._meta:
            params = self.theta_meta[0]
            plan = self._plan_with(params, self.model.utility(params).detach(), float(torch.exp(self.theta_meta[1])),
                                   *key)
            self._meta = {key: (plan, self._announced_index(plan[0], key[0]))}  # among traffic the next is new
        return self._meta[key]

    def unsafe_at(self, x: int, step: int) -> torch.Tensor:
        """``[mL, mF]`` bool: the outcomes at ``x`` that explore must not risk (:func:`unsafe_outcomes`; among
        traffic also a move that meets a vehicle)."""
        unsafe = self.unsafe_table[x]
        return unsafe if self.road is None else unsafe | self.road.stages(step).collide[0, x]

    def stage_utility_at(self, params, x: int, step: int) -> torch.Tensor:
        """``[..., mL, mF]`` the model's stage utility at ``x`` (among the vehicles of ``step``; ``params``
        may be a batch of coefficients' draws)."""
        here = torch.tensor([x], device=self.tables.next_state.device)
        g = self.model.utility_at(params, here)[..., 0, :, :]
        if self.road is None:
            return g
        w = vehicle_coefficients(self.model, params, self.tables)
        return g + vehicle_rows(self.road, w, torch.tensor([step], device=here.device), here)[..., 0, :, :]

    def announce(self, x: int, policy: torch.Tensor, cont: torch.Tensor, generator: torch.Generator | None,
                 step: int = 0):
        """The announcement at ``x`` (``online.explore``) and whether it differs from the plan's (among
        traffic: a plan made at episode ``step``, her utility among its vehicles). A mix stays inside the shield
        (``plan.shield``, SPEC 19): it puts no mass on an action the plan may not announce."""
        o, u_star = self.online, policy[0, x]
        if o.explore == "none":
            return u_star, False
        mask = self.allowed(step)
        inside = None if mask is None else mask[0, x]
        B = self.stage_utility_at(self.params, x, step).detach() + cont[x]
        unsafe, how = self.unsafe_at(x, step), self.plan_cfg.planner_action
        s0 = self.model.sigma(self.params)[0] if self.engaged else 1.0  # she decides at stage 0 (SPEC 17)
        if o.explore == "epsilon":
            d = -torch.log(torch.rand(u_star.shape[-1], generator=generator, dtype=u_star.dtype)).to(u_star.device)
            if inside is not None:
                d = torch.where(inside, d, torch.zeros_like(d))
            u = (1 - o.epsilon) * u_star + o.epsilon * d / d.sum()
            ok = bool(safe(B, u[None], leader_play(u[None], how), unsafe, o.margin, s0)[0])
            return (u, True) if ok else (u_star, False)
        U = candidates(u_star, o.mixes)
        pi = leader_play(U, how)
        precision = self.precision()
        Bs, lams = self.posterior_rows(x, cont, precision, step)  # [M, mL, mF], [M]
        Q = expected_value(Bs, U, pi, lams, s0).mean(0)
        admissible = safe(B, U, pi, unsafe, o.margin, s0) & safe(Bs, U, pi, unsafe, o.margin, s0)
        if inside is not None:
            admissible = admissible & ~(U[:, ~inside] > 0).any(-1)
        states = torch.full((U.shape[0],), x, dtype=torch.long, device=U.device)
        extra, jac = vehicle_part(self.model, self.tables, self.params, self.road,
                                  torch.tensor([step], device=U.device), states[:1])
        here = cont[x] if extra is None else cont[x] + extra[0]
        jac = None if jac is None else jac.expand(U.shape[0], *jac.shape[1:])
        F = fisher(self.model, self.theta, states, here.expand(U.shape[0], *cont.shape[1:]), U, o.estimate_lam, jac)
        c = choose(Q, information_gain(precision, F), admissible, o.weight)
        return U[c], c != 0 and not torch.equal(U[c], u_star)

    def posterior_rows(self, x: int, cont: torch.Tensor, precision: torch.Tensor, step: int = 0):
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
        Bs = self.stage_utility_at(W, x, step) + cont[x]
        lams = torch.exp(draws[:, 6].clamp(*LOG_LAM_RANGE)) if o.estimate_lam else torch.full((o.samples,),
                                                                                              self.lam_hat)
        return Bs.detach(), lams

    def precision(self) -> torch.Tensor:
        """The Laplace posterior precision of v after her rows so far (:func:`posterior_precision`)."""
        return posterior_precision(self.model, self.tables, self.theta, self.rows_now(), self.online.prior,
                                   self.online.estimate_lam, self.road)

    def observe(self, x: int, u: torch.Tensor, b: int, k: int, index: int, first_of_drive: bool = False,
                step: int = 0) -> None:
        """Add her answer ``b`` to ``u`` at ``x`` (under announced plan ``index``, made at episode ``step``) and
        adapt on all her rows from the previous estimate; at a drive's first step also from the meta
        parameters, keeping the one with the lower loss (the loss is not convex; once a drive bounds the
        cost of a second fit)."""
        one = lambda v: torch.tensor([v], device=u.device)  # noqa: E731
        self.rows = Records.cat([self.rows, Records(one(k), one(self.drives), one(0), one(x), u[None].detach(), one(b),
                                                    step=one(step))])
        self.row_plan = torch.cat([self.row_plan, one(index)])
        o, rows = self.online, self.rows_now()
        starts = (self.theta, None) if first_of_drive else (self.theta,)
        fits = [adapt_online(self.model, self.tables, self.theta_meta, rows, o.steps, o.prior, start=start,
                             with_lam=o.estimate_lam, alpha=self.adapt.alpha, road=self.road) for start in starts]
        if len(fits) > 1:  # the better of the warm and the meta start (the loss is not convex; a tie keeps the warm)
            fits.sort(key=lambda th: float(online_loss(self.model, self.tables, th, *rows, anchor=self.theta_meta,
                                                       prior=o.prior, road=self.road)))
        self.theta = fits[0]

    def _succeeds(self, plan, x: int, step: int, steps_left: int) -> bool:
        """What ``online.guard`` asks of a plan: it brings her to the goal in the steps left, as it
        predicts her (among traffic: it meets no vehicle and gains ground within its horizon)."""
        policy, _, response = plan
        if self.road is None:
            return reaches(self.tables, policy, response, x, steps_left)
        return progresses(self.road, step, policy, response, x, steps_left)

    def turn(self, world, x: int, steps_left: int, generator: torch.Generator | None = None) -> Turn:
        """What it announces and plays at ``x`` in ``world`` (its key: the plan's step; ``steps_left``): the plan
        or the guard's."""
        step = world.key
        (policy, VF, response), index = self.plan(step, x), self._plan_index
        fallback = False
        if self.online.guard and not self._succeeds((policy, VF, response), x, step, steps_left):
            meta, meta_index = self.meta_plan(step, x)
            if self._succeeds(meta, x, step, steps_left):
                (policy, VF, response), index, fallback = meta, meta_index, True
        cont = continuation(self.tables, VF[1], None if self.road is None else self.road.alive(step)[0])
        u, explored = (policy[0, x], False) if fallback else self.announce(x, policy, cont, generator, step)
        return Turn(x, step, u, pick(u, self.plan_cfg.planner_action, generator), index, bool(explored), fallback,
                    context=cont[x])

    def answered(self, ep: OnlineEpisode, turn: Turn, b: int, k: int) -> None:
        """Her answer ``b`` to ``turn`` (the step is in ``ep`` already): what the step announced and whether her
        answer was unsafe, then adaptation on her rows (filed under type ``k``) where the planner assumes she
        decides, and the parameters after it."""
        x, a, step = turn.x, turn.a, turn.step
        ep.announced.append(turn.u.tolist())
        ep.explored.append(turn.explored)
        ep.unsafe.append(bool(self.unsafe_at(x, step)[a, b]))
        ep.fallback.append(turn.fallback)
        if self.engaged or self.tables.config.sigma[0]:  # where it assumes she decides, or learns whether she does
            self.observe(x, turn.u, b, k, turn.index, first_of_drive=ep.steps == 1, step=step)
        c = self.coefficients()
        ep.coefficients.append(None if c is None else c.tolist())
        ep.lam_hat.append(self.lam_hat)

    ends_at_crash = True
    """Its drives end at a crash in every world (her rows stop there)."""

    def finish_drive(self) -> None:
        """A drive of hers ended: her next rows are of her next drive."""
        self.drives += 1

    def her_utility(self, k: int, step: int) -> torch.Tensor:
        """Type ``k``'s own stage utility ``[S, mL, mF]`` at episode ``step`` (among traffic, its vehicles')."""
        return self.tables.driver_reward[k] if self.road is None else self.road.her_utility(k, step)[0]

    def her_composite(self, turn: Turn, k: int) -> torch.Tensor:
        """``[mL, mF]`` type ``k``'s own composite at the turn's state, her continuation against the announced plan."""
        return self.her_utility(k, turn.step)[turn.x] + self.her_continuation(k, turn.index)[turn.x]

    def predicted(self, turn: Turn) -> torch.Tensor:
        """``[mF]`` her answer to the turn's announcement as the model predicts it (lambda-hat)."""
        B = self.stage_utility_at(self.params, turn.x, turn.step).detach() + turn.context
        return torch.softmax(self.lam_hat * turn.u @ B, dim=-1)

    def lam_of(self, k: int) -> float:
        """Her rationality (the scenario's lambda)."""
        return self.tables.config.lam

    def her_answer(self, turn: Turn, k: int, how: str, generator: torch.Generator | None = None) -> int:
        """Type ``k``'s answer to ``turn`` (``argmax`` or ``sample`` of her quantal response, with her own
        continuation against the announced plan); keep where her own sigma is 0 (SPEC 17)."""
        cfg, x = self.tables.config, turn.x
        if not cfg.driver_sigma(k)[0]:
            return KEEP
        B = self.her_utility(k, turn.step)[x] + self.her_continuation(k, turn.index)[x]
        return pick(torch.softmax(cfg.lam * turn.u @ B, dim=-1), how, generator)

    def world(self):
        """The grid it learns on (its tables and its road) as a world to drive in."""
        from ...worlds.grid import GridWorld
        return GridWorld(None, tables=self.tables, road=self.road if self.road is not None else Road(self.tables))

    def drive(self, k: int, start: int, generator: torch.Generator | None = None, driver_action: str | None = None,
              max_steps: int | None = None, world=None, seed: int = 0) -> OnlineEpisode:
        """One drive of driver ``k`` (0-based) from flat state ``start`` in ``world`` (default: the grid it learns
        on, :meth:`world`; reset with ``seed``), learning at every step; a crash ends it."""
        from ..planning.drives import drive
        max_steps = max_steps or step_limit(self.plan_cfg, self.tables.config)
        return drive(world or self.world(), self, k, start, seed, max_steps,
                     driver_action or self.plan_cfg.driver_action,
                     generator, episode=OnlineEpisode)
