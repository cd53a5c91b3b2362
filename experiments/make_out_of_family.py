#!/usr/bin/env python3
"""An out-of-family driver benchmark (issue 17, item 4; SPEC.md section 11).

``python experiments/make_out_of_family.py`` writes

* ``configs/out_of_family/*.npy``: one stage-utility table g^F(x, a, b) ``[S, 6, 6]`` (float64,
  the scenario's flat state order, leader action first) per driver;
* ``configs/out_of_family.toml``: the paper's scenario (``goal_reward = "arrival"``) with five
  such drivers as its driver types;
* ``configs/four_lanes_out_of_family.toml``: the scenario of ``configs/four_lanes.toml`` with
  five such drivers;

and prints, for every driver, how far she is from the structured family g_w (SPEC 10) and how
often her best response differs from her base type's (the numbers of docs/drivers.md).

Each driver is one in-family type's true utility (g = -cost with that type's coefficients) plus
one term that no w = (c11, c12, c21, c22, c23, c4) can express (a preferred lane, asymmetric
lane-change costs, a non-linear taste for speed, a braking habit, a per-(x, a, b) idiosyncrasy).
The term is zero at obstacle cells (a crash is absorbing; her tastes do not matter there), so
those rows are her base type's. Nothing here is random except the idiosyncrasy, which is drawn
from ``numpy.random.RandomState(seed)`` (a stream numpy keeps fixed across versions).

The family fit (:class:`FamilyFitter`) is the best least-squares fit of her within-row-centred
utility (the mean over b of every (x, a) row removed, since the quantal response cannot see row
means) by the centred g_w, over every non-obstacle state. For fixed (c21, c22), g_w is affine in
(c11, c12, c23, c4), so the fit is an exact non-negative least-squares problem in those four
(every support solved, the best feasible kept); (c21, c22) in [1e-3, 1]^2 (every c21 >= 1 gives
the same utility as 1, likewise c22: ``torchstack.learn.features.effective_coefficients``) are searched
on a grid and refined by a compass search from the best grid points. The objective is continuous
in (c21, c22) (-log d -> 0 as d -> 1), so the refinement converges; in-family utilities are
recovered to ~1e-9 (tests/learn/test_out_of_family.py).
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import os
import sys
from typing import Callable, NamedTuple

import numpy as np
import torch

ROOT = os.path.abspath(os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
sys.path.insert(0, ROOT)

from torchstack.config import DECEL, KEEP, STOP, ScenarioConfig, load_config  # noqa: E402
from torchstack.game.fse import driver_best_response  # noqa: E402
from torchstack.game.goal import goal_mask  # noqa: E402
from torchstack.game.scenario import (  # noqa: E402
    all_states,
    cost_terms,
    next_state_table,
    state_index,
    utility_from_coefficients,
    utility_table,
)

CONFIGS = os.path.join(ROOT, "configs")
OUT_DIR = "out_of_family"
"""The folder of the utility files, relative to ``configs/`` (the configs' own folder)."""
PAPER_STARTS = ((0, 0, 0), (0, 1, 0), (0, 0, 0), (0, 1, 0), (0, 1, 0))
"""The paper's start of types 1..5 (SPEC 9)."""
STEP_LIMIT = 15
"""Step limit of a drive (SPEC 8's default)."""


class OutOfFamilyDriver(NamedTuple):
    name: str
    """Her name in the config (``"... (type k + term)"``)."""
    description: str
    """The term, as a formula, and why a real driver might have it (one paragraph)."""
    base: int
    """0-based index of her base type in the scenario's in-family driver types."""
    utility: torch.Tensor
    """``[S, 6, 6]`` float64 stage utility g^F = g_base + term."""
    start: tuple
    """Her start [p, y, v] (her base type's)."""
    file: str
    """File name of her table under ``configs/out_of_family/``."""


# --------------------------------------------------------------------------- the scenarios


def paper_scenario() -> ScenarioConfig:
    """The paper's scenario (every key at its default) under ``arrival`` goal semantics, with SPEC 3's
    costs as written (``crash_cost = "paper"``: the drivers were made, and are shipped, under them)."""
    return dataclasses.replace(ScenarioConfig(), goal_reward="arrival", crash_cost="paper").validate()


def four_lanes_scenario() -> ScenarioConfig:
    """The scenario of ``configs/four_lanes.toml`` (its own ``arrival``), with SPEC 3's costs as written."""
    return dataclasses.replace(load_config(os.path.join(CONFIGS, "four_lanes.toml")).scenario, crash_cost="paper")


def scenario_name(config: ScenarioConfig) -> str:
    """``"paper"`` or ``"four_lanes"``: which built-in benchmark a scenario's road is."""
    road = lambda c: (c.positions, c.lanes, c.velocities, tuple(map(tuple, c.obstacles)), tuple(c.goal))  # noqa: E731
    for name, make in (("paper", paper_scenario), ("four_lanes", four_lanes_scenario)):
        if road(config) == road(make()):
            return name
    raise ValueError("no out-of-family drivers are defined for this road (only the paper's and four_lanes')")


def base_start(config: ScenarioConfig, k: int) -> tuple:
    start = config.driver_types[k].start
    if start is None:  # the paper's types carry no start in the config: the paper's (SPEC 9)
        start = PAPER_STARTS[k]
    return tuple(int(c) for c in start)


# --------------------------------------------------------------------------- the terms


@dataclasses.dataclass(frozen=True)
class Road:
    """What the terms need of a scenario, for every (s, a, b) (each ``[S, 6, 6]``)."""

    config: ScenarioConfig
    p: torch.Tensor
    y: torch.Tensor
    v: torch.Tensor
    next_y: torch.Tensor
    """y' of the raw next state (SPEC 3: unclipped, so a move off the road is seen)."""
    next_v: torch.Tensor
    """v' of the next state."""
    on_road: torch.Tensor
    """the raw next state is on the road."""
    b: torch.Tensor
    """her (the driver's) action."""
    live: torch.Tensor
    """x is not an obstacle cell (the terms are zero at obstacle cells)."""

    @staticmethod
    def of(config: ScenarioConfig) -> "Road":
        states = all_states(config)
        terms = cost_terms(config, states)
        ns = next_state_table(config, states)
        S = states.shape[0]
        shape = (S, 6, 6)
        col = lambda i: states[:, i].view(-1, 1, 1).expand(shape).double()  # noqa: E731
        obstacle = torch.zeros(S, dtype=torch.bool)
        for op, oy in config.obstacles:
            obstacle |= (states[:, 0] == op) & (states[:, 1] == oy)
        return Road(config, col(0), col(1), col(2), terms.next_y, states[ns, 2].double(),
                    terms.off_road == 0, torch.arange(6).view(1, 1, 6).expand(shape),
                    (~obstacle).view(-1, 1, 1).expand(shape))


def preferred_lane(lane: int, kappa: float) -> Callable[[Road], torch.Tensor]:
    """-kappa |y' - lane| wherever the raw next state is on the road."""
    def term(r: Road):
        return torch.where(r.on_road, -kappa * (r.next_y - lane).abs(), torch.zeros_like(r.next_y))
    return term


def asymmetric_lane_change(left: float, right: float) -> Callable[[Road], torch.Tensor]:
    """-(left max(y' - y, 0) + right max(y - y', 0)): a price per lane moved, by direction."""
    def term(r: Road):
        dy = r.next_y - r.y
        return -(left * dy.clamp(min=0) + right * (-dy).clamp(min=0))
    return term


def top_speed_taste(kappa: float) -> Callable[[Road], torch.Tensor]:
    """kappa 1[v' = top speed] (kappa < 0: she dislikes the top speed; > 0: she enjoys it)."""
    def term(r: Road):
        return kappa * (r.next_v == r.config.velocities - 1).double()
    return term


def braking_habit(kappa: float, reach: int, lanes: int = 1) -> Callable[[Road], torch.Tensor]:
    """+kappa when she brakes (b = decelerate or stop) at v > 0 with an obstacle 0..reach cells ahead
    in her lane or within ``lanes`` lanes of it."""
    def term(r: Road):
        near = torch.zeros_like(r.live)
        for op, oy in r.config.obstacles:
            near |= ((r.y - oy).abs() <= lanes) & (op - r.p >= 0) & (op - r.p <= reach)
        return kappa * (near & ((r.b == DECEL) | (r.b == STOP)) & (r.v > 0)).double()
    return term


def idiosyncrasy(scale: float, seed: int) -> Callable[[Road], torch.Tensor]:
    """scale * e(x, a, b), e iid standard normal from ``numpy.random.RandomState(seed)``."""
    def term(r: Road):
        e = np.random.RandomState(seed).standard_normal(tuple(r.p.shape))
        return scale * torch.from_numpy(e)
    return term


class Spec(NamedTuple):
    file: str
    name: str
    base: int
    term: Callable[[Road], torch.Tensor]
    description: str


IDIOSYNCRASY_SEED = 768432
"""The paper's seed; the four-lane driver uses IDIOSYNCRASY_SEED + 1."""

SPECS = {
    "paper": [
        Spec("paper_lane_keeper", "middle-lane keeper (type 1 + preferred lane 1)", 0, preferred_lane(1, 1.5),
             "g = g_1 - 1.5 |y' - 1| wherever the raw next state is on the road. She feels safest in the middle "
             "lane (room to swerve either way, nobody merging from the shoulder side) and pays 1.5 per lane away "
             "from it. The family's lane term c12 |y' - y_goal| is linear in y' (the goal lane 0 is at the edge "
             "of the road), so no w makes the middle lane the best of three."),
        Spec("paper_right_averse", "right-change averse (type 2 + right lane changes cost 2)", 1,
             asymmetric_lane_change(0.0, 2.0),
             "g = g_2 - 2 max(y - y', 0), y' the raw next lane: every lane moved right costs her 2, moving left "
             "nothing. In a left-hand-drive car the blind spot on the passenger (right) side is the larger one, "
             "so many drivers find a change to the right riskier than one to the left. The family's turning "
             "cost c4 is the same for left and right and is paid per action, not per lane moved."),
        Spec("paper_braking_habit", "hazard braker (type 3 + braking habit near obstacles)", 2,
             braking_habit(2.0, 2, 1),
             "g = g_3 + 2 [b in {decelerate, stop}, v > 0, an obstacle 0..2 cells ahead in her lane or a "
             "neighbouring one]. On sight of an obstacle near her path she brakes by reflex instead of steering "
             "round it at speed; braking there feels worth 2 to her. The family has no term in the driver's own "
             "braking (only the fixed +1 penalties), let alone one tied to what lies ahead."),
        Spec("paper_speed_anxious", "speed-anxious (type 4 + dislikes top speed)", 3, top_speed_taste(-1.5),
             "g = g_4 - 1.5 [v' = 2]. She is comfortable up to the middle speed and pays 1.5 for every step at "
             "the top speed (an anxious or inexperienced driver, or one in an old car). The family prices speed "
             "only through progress, c11 |p' - p_goal| (linear in v'), and the fixed penalties; a price on the "
             "top speed alone is a non-linear taste for speed."),
        Spec("paper_idiosyncratic", "idiosyncratic (type 5 + per-(x, a, b) noise, sd 0.7)", 4,
             idiosyncrasy(0.7, IDIOSYNCRASY_SEED),
             "g = g_5 + 0.7 e(x, a, b), e iid N(0, 1) drawn once (numpy RandomState(768432)). One person's history "
             "of places and manoeuvres: a spot she dislikes, a lane change she finds awkward at one place, a "
             "habit at one speed. No low-dimensional family expresses it; it tests how a model copes with "
             "structure-free deviations of the size of the in-family terms."),
    ],
    "four_lanes": [
        Spec("four_lanes_lane_keeper", "lane-1 commuter (commuter + preferred lane 1)", 0, preferred_lane(1, 0.75),
             "g = g_commuter - 0.75 |y' - 1| wherever the raw next state is on the road. Her exit on the daily "
             "commute is off lane 1, so she keeps to it out of habit and pays 0.75 per lane away from it, "
             "although the goal is in lane 3. The family's c12 |y' - 3| is linear in y' and cannot put the best "
             "lane inside the road."),
        Spec("four_lanes_left_averse", "left-change averse (racer + left lane changes cost 1)", 1,
             asymmetric_lane_change(1.0, 0.0),
             "g = g_racer - max(y' - y, 0): every lane moved left (towards the goal lane 3, the fast lane "
             "of right-hand traffic) costs her 1, moving right nothing. Merging into faster traffic is what "
             "many drivers dread, while dropping back to a slower lane costs them no thought. The family's c4 "
             "prices left and right alike, per action."),
        Spec("four_lanes_braking_habit", "hazard braker (nervous + braking habit near obstacles)", 2,
             braking_habit(2.0, 2, 1),
             "g = g_nervous + 2 [b in {decelerate, stop}, v > 0, an obstacle 0..2 cells ahead in her lane or a "
             "neighbouring one]. A nervous driver who brakes on sight of a hazard near her path instead of "
             "changing lanes early. The family has no braking term of the driver's own."),
        Spec("four_lanes_speed_anxious", "speed-anxious (lane keeper + dislikes top speed)", 3, top_speed_taste(-1.5),
             "g = g_lane_keeper - 1.5 [v' = 2]: a steady driver who keeps her lane and pays 1.5 for every step "
             "at the top speed. The family rewards speed only through progress, c11 |p' - p_goal| (linear in "
             "v')."),
        Spec("four_lanes_idiosyncratic", "idiosyncratic (commuter + per-(x, a, b) noise, sd 0.7)", 0,
             idiosyncrasy(0.7, IDIOSYNCRASY_SEED + 1),
             "g = g_commuter + 0.7 e(x, a, b), e iid N(0, 1) drawn once (numpy RandomState(768433)): the "
             "structure-free deviations of one person's habits, at the size of the commuter's own terms."),
    ],
}


def make_drivers(config: ScenarioConfig) -> list[OutOfFamilyDriver]:
    """The out-of-family drivers of a built-in scenario (the paper's or four_lanes'), in config order."""
    specs = SPECS[scenario_name(config)]
    road = Road.of(config)
    drivers = []
    for spec in specs:
        base = utility_table(config, config.driver_types[spec.base].costs)
        term = torch.where(road.live, spec.term(road).double(), torch.zeros_like(base))
        drivers.append(OutOfFamilyDriver(spec.name, spec.description, spec.base, (base + term).contiguous(),
                                         base_start(config, spec.base), spec.file + ".npy"))
    return drivers


# --------------------------------------------------------------------------- the family fit


class Fit(NamedTuple):
    w: torch.Tensor
    """``[6]`` the best coefficients (c11, c12, c21, c22, c23, c4), c21, c22 in [1e-3, 1]."""
    residual_rms: float
    """RMS of centred(g) - centred(g_w) over the fitted entries."""
    target_rms: float
    """RMS of centred(g) over the same entries."""


def _centre(g: torch.Tensor) -> torch.Tensor:
    return g - g.mean(-1, keepdim=True)


_SUPPORTS = torch.tensor([[(m >> i) & 1 for i in range(4)] for m in range(16)], dtype=torch.bool)
LINEAR = (0, 1, 4, 5)
"""The coefficients of w in which g_w is affine for fixed (c21, c22): c11, c12, c23, c4."""


class FamilyFitter:
    """The best within-row least-squares fit of a utility table by g_w (see the module docstring).

    ``c3`` is the family's fixed collision cost (10 for every built-in type), ``rows`` the states
    fitted (default: every non-obstacle state; at obstacle cells every g_w and every driver agree).

    On the fitted rows (no obstacle cell among them) g_w = const + c11 F11 + c12 F12 + c4 F4 +
    c23 F23(c21, c22), where const, F11, F12, F4 do not depend on (c21, c22) and are taken from the
    package's own g_w (``utility_from_coefficients``), and F23 = sum over obstacles of log d where
    0 < d = c21 dp^2 + c22 dy^2 < 1. Each (dp^2, dy^2) pair takes few values, so F23 = M h with M a
    fixed count matrix and h(c21, c22) the log d of each pair: every Gram matrix of the search is
    precomputed and one candidate (c21, c22) costs O(pairs^2). :meth:`fit` recomputes the final
    residual with ``utility_from_coefficients`` itself, so a slip in this algebra would show.
    """

    LOW, HIGH = 1e-3, 1.0

    def __init__(self, config: ScenarioConfig, c3: float = 10.0, rows: torch.Tensor | None = None):
        self.config, self.c3 = config, float(c3)
        self.terms = cost_terms(config)
        if rows is None:
            rows = Road.of(config).live[:, 0, 0]
        self.rows = rows
        w = torch.zeros(4, 6, dtype=torch.float64)
        w[:, 2:4] = 1.0
        for k, i in enumerate((0, 1, 5)):
            w[k + 1, i] = 1.0
        U = _centre(utility_from_coefficients(self.terms, w, self.c3, config.obstacles))[:, rows].reshape(4, -1)
        self.const, F = U[0], (U[1:] - U[:1]).T  # [N], [N, 3]: c11, c12, c4
        terms = self.terms.at(torch.nonzero(rows).squeeze(-1))
        dp2 = torch.stack([((terms.next_p - op) ** 2).reshape(-1) for op, _ in config.obstacles])  # [O, N]
        dy2 = torch.stack([((terms.next_y - oy) ** 2).reshape(-1) for _, oy in config.obstacles])
        keys = torch.stack([dp2.reshape(-1), dy2.reshape(-1)], -1)
        pairs, inverse = torch.unique(keys, dim=0, return_inverse=True)
        N = dp2.shape[1]
        M = torch.zeros(N, pairs.shape[0], dtype=torch.float64)
        M.index_put_((torch.arange(N).repeat(dp2.shape[0]), inverse), torch.ones(inverse.numel(), dtype=torch.float64),
                     accumulate=True)
        M[:, ((pairs[:, 0] == 0) & (pairs[:, 1] == 0))] = 0.0  # d = 0: the c3 branch, in const
        Mc = _centre(M.T.reshape(-1, 6)).reshape(M.shape[1], N).T  # centred over b (N = rows x 6 x 6, b last)
        self.pairs, self.F, self.Mc = pairs, F, Mc
        self.G_FF, self.G_FM, self.G_MM = F.T @ F, F.T @ Mc, Mc.T @ Mc

    def _h(self, cc: torch.Tensor) -> torch.Tensor:
        """``[G, P]`` log d of every (dp^2, dy^2) pair where 0 < d < 1, else 0, for (c21, c22) ``cc [G, 2]``."""
        d = cc[:, :1] * self.pairs[:, 0] + cc[:, 1:] * self.pairs[:, 1]
        near = (d > 0) & (d < 1)
        return torch.where(near, torch.log(torch.where(near, d, torch.ones_like(d))), torch.zeros_like(d))

    def _solve(self, cc: torch.Tensor, stats):
        """Exact NNLS in (c11, c12, c23, c4) for every (c21, c22) of ``cc [G, 2]``: (theta [G, 4], sse [G]).
        ``stats = (r.r, F^T r, Mc^T r)`` of the target r = centred(g) - const."""
        rr, Fr, Mr = stats
        h = self._h(cc)  # [G, P]
        G = cc.shape[0]
        FM = h @ self.G_FM.T  # [G, 3]: F^T F23
        MM = torch.einsum("gp,pq,gq->g", h, self.G_MM, h)
        order = (0, 1, None, 2)  # theta = (c11, c12, c23, c4)
        XtX = torch.empty(G, 4, 4, dtype=torch.float64)
        Xtr = torch.empty(G, 4, dtype=torch.float64)
        for i, fi in enumerate(order):
            Xtr[:, i] = h @ Mr if fi is None else Fr[fi]
            for j, fj in enumerate(order):
                if fi is None and fj is None:
                    XtX[:, i, j] = MM
                elif fi is None:
                    XtX[:, i, j] = FM[:, fj]
                elif fj is None:
                    XtX[:, i, j] = FM[:, fi]
                else:
                    XtX[:, i, j] = self.G_FF[fi, fj]
        m = _SUPPORTS.to(torch.float64)  # [16, 4]
        A = XtX[:, None] * (m[:, :, None] * m[:, None, :]) + torch.diag_embed(1.0 - m)  # unused ones pinned at 0
        theta = torch.linalg.solve(A + 1e-12 * torch.eye(4, dtype=torch.float64), Xtr[:, None] * m) * m  # [G, 16, 4]
        # sum of squares from the Gram matrix (exact to rounding; fit() recomputes the final residual directly)
        sse = rr - 2 * (theta * Xtr[:, None]).sum(-1) + torch.einsum("gsk,gkl,gsl->gs", theta, XtX, theta)
        sse = torch.where((theta >= -1e-12).all(-1), sse, torch.full_like(sse, math.inf))
        best = sse.argmin(-1)
        pick = torch.arange(G)
        return theta[pick, best].clamp(min=0.0), sse[pick, best]

    def fit(self, g: torch.Tensor, grid: int = 12, starts: int = 4, tol: float = 1e-9) -> Fit:
        y = _centre(g.to(torch.float64))[self.rows].reshape(-1)
        r = y - self.const
        stats = (r @ r, self.F.T @ r, self.Mc.T @ r)
        # grid over (c21, c22): log-spaced from LOW to HIGH (HIGH stands for every value >= 1)
        axis = torch.logspace(math.log10(self.LOW), 0.0, grid, dtype=torch.float64)
        cc = torch.cartesian_prod(axis, axis)
        _, sse = self._solve(cc, stats)
        order = sse.argsort()[:starts]
        cur, cur_sse = cc[order].clone(), sse[order].clone()
        # compass search (all starts at once), step halved when no trial improves; the objective has
        # kinks along lines c21 dp^2 + c22 dy^2 = 1: the diagonal directions let the search follow them
        h = torch.full((starts,), 0.25, dtype=torch.float64)
        dirs = torch.tensor([[1.0, 0], [-1, 0], [0, 1], [0, -1], [1, -1], [-1, 1], [1, 1], [-1, -1]],
                            dtype=torch.float64)
        rows = torch.arange(starts)
        while bool((h > tol).any()):
            trial = (cur[:, None, :] + h[:, None, None] * dirs[None]).clamp(self.LOW, self.HIGH)  # [K, D, 2]
            _, t_sse = self._solve(trial.reshape(-1, 2), stats)
            t_sse = t_sse.view(starts, len(dirs))
            best = t_sse.argmin(-1)
            better = (t_sse[rows, best] < cur_sse - 1e-15) & (h > tol)
            cur = torch.where(better[:, None], trial[rows, best], cur)
            cur_sse = torch.where(better, t_sse[rows, best], cur_sse)
            h = torch.where(better, h, h / 2)
        k = int(cur_sse.argmin())
        theta, _ = self._solve(cur[k:k + 1], stats)
        w = torch.zeros(6, dtype=torch.float64)
        w[list(LINEAR)] = theta[0]
        w[2:4] = cur[k]
        fitted = _centre(utility_from_coefficients(self.terms, w, self.c3, self.config.obstacles))[self.rows]
        res = y - fitted.reshape(-1)
        return Fit(w, float(res.pow(2).mean().sqrt()), float(y.pow(2).mean().sqrt()))


# --------------------------------------------------------------------------- behaviour


def keep_policy(config: ScenarioConfig) -> torch.Tensor:
    """``[T, S, 6]`` the leader policy "keep everywhere"."""
    u = torch.zeros(config.horizon, config.num_states, 6, dtype=torch.float64)
    u[..., KEEP] = 1.0
    return u


def best_response(config: ScenarioConfig, g: torch.Tensor) -> torch.Tensor:
    """``[S]`` her argmax action of the stage-0 quantal response to the keep-everywhere leader."""
    ns = next_state_table(config)
    q = torch.zeros(config.num_states, dtype=torch.float64)
    goal = goal_mask(config, all_states(config))
    q[goal] = config.terminal_reward
    arrival = goal if config.goal_reward == "arrival" else None
    _, Y = driver_best_response(ns, g, q, keep_policy(config), config.sigma, config.lam, config.gamma, arrival)
    return Y[0].argmax(-1)


def driving_states(config: ScenarioConfig) -> torch.Tensor:
    """``[S]`` bool: the states where she drives (neither an obstacle cell nor the goal)."""
    live = Road.of(config).live[:, 0, 0].clone()
    live[goal_mask(config, all_states(config))] = False
    return live


def own_control_reach(config: ScenarioConfig, g: torch.Tensor, steps: int = STEP_LIMIT) -> torch.Tensor:
    """``[S]`` bool: whether she reaches the goal within ``steps`` steps when she controls both
    actions (a, b), never drives into an obstacle cell, and maximizes her own discounted utility
    (value iteration to convergence; the goal absorbing and paying q on arrival). A sanity check
    that her utility still makes the goal worth driving to, not a scheme of SPEC 8. (Crashes are
    excluded because a crash cell with (stop, stop) costs 0 for ever, which an unbounded horizon
    would prefer to any drive with positive costs.)"""
    ns = next_state_table(config)
    goal = goal_mask(config, all_states(config))
    crash = ~Road.of(config).live[:, 0, 0]
    allowed = ~crash[ns]  # [S, mL, mF]
    V = torch.zeros(config.num_states, dtype=torch.float64)
    for _ in range(1000):
        Q = torch.where(allowed, g + config.gamma * V[ns], torch.full_like(g, -math.inf))
        V_new = Q.flatten(1).max(-1).values
        V_new[goal] = config.terminal_reward
        V_new[crash] = 0.0
        if torch.equal(V_new, V):
            break
        V = V_new
    Q = torch.where(allowed, g + config.gamma * V[ns], torch.full_like(g, -math.inf))
    best = Q.flatten(1).argmax(-1)
    nxt = ns.flatten(1).gather(1, best[:, None]).squeeze(1)
    x = torch.arange(config.num_states)
    reached = goal[x]
    for _ in range(steps):
        x = nxt[x]
        reached |= goal[x]
    return reached


def measure(config: ScenarioConfig, drivers: list[OutOfFamilyDriver], fitter: FamilyFitter | None = None) -> list[dict]:
    """Per driver: family fit (hers and her base type's), best-response differences, driver-only drives."""
    fitter = fitter or FamilyFitter(config)
    live = driving_states(config)
    out = []
    for d in drivers:
        base = utility_table(config, config.driver_types[d.base].costs)
        fit, base_fit = fitter.fit(d.utility), fitter.fit(base)
        term = _centre(d.utility - base)[fitter.rows]
        differ = (best_response(config, d.utility) != best_response(config, base)) & live
        reach, base_reach = own_control_reach(config, d.utility), own_control_reach(config, base)
        out.append(dict(
            name=d.name, base=d.base, file=d.file,
            residual_rms=fit.residual_rms, utility_rms=fit.target_rms, term_rms=float(term.pow(2).mean().sqrt()),
            w=[round(float(c), 4) for c in fit.w], base_residual_rms=base_fit.residual_rms,
            differ=int(differ.sum()), driving_states=int(live.sum()),
            reach_start=bool(reach[state_index(config, d.start)]), reach_all=int((reach & live).sum()),
            base_reach_all=int((base_reach & live).sum())))
    return out


# --------------------------------------------------------------------------- files


def _toml_list(xs) -> str:
    return "[" + ", ".join(str(int(x)) for x in xs) + "]"


def config_text(name: str, config: ScenarioConfig, drivers: list[OutOfFamilyDriver]) -> str:
    n = len(drivers)
    lines = [
        "# Out-of-family drivers (issue 17, item 4; SPEC 11; docs/drivers.md), written by",
        "#   python experiments/make_out_of_family.py",
        "# Each driver is an in-family type's utility plus one term no coefficients w can express; her",
        "# stage utility g^F(x, a, b) [S, 6, 6] is the file named by `utility` (relative to this folder).",
    ]
    if name == "paper":
        lines += ["# The paper's scenario: every scenario key not written here is at its default (SPEC 1).",
                  'goal_reward = "arrival"']
    else:
        c = config
        lines += ["# The scenario of configs/four_lanes.toml.",
                  f"positions = {c.positions}", f"lanes = {c.lanes}", f"velocities = {c.velocities}",
                  "obstacles = [" + ", ".join(_toml_list(o) for o in c.obstacles) + "]",
                  f"goal = {_toml_list(c.goal)}", f'goal_reward = "{c.goal_reward}"',
                  f"horizon = {c.horizon}", f"sigma = {_toml_list(c.sigma)}"]
    lines += ["# SPEC 3's costs as written, under which the drivers were made (not SPEC 14's default).",
              'crash_cost = "paper"']
    probs = [round(1.0 / n, 12)] * n
    probs[-1] = round(1.0 - sum(probs[:-1]), 12)
    lines.append("type_probs = [" + ", ".join(repr(p) for p in probs) + "]")
    for d in drivers:
        lines += ["", "[[driver_types]]", f'name = "{d.name}"', f'utility = "{OUT_DIR}/{d.file}"',
                  f"start = {_toml_list(d.start)}"]
    return "\n".join(lines) + "\n"


CONFIG_FILES = {"paper": "out_of_family.toml", "four_lanes": "four_lanes_out_of_family.toml"}


def scenarios():
    return {"paper": paper_scenario(), "four_lanes": four_lanes_scenario()}


def write_all(configs_dir: str = CONFIGS) -> dict:
    os.makedirs(os.path.join(configs_dir, OUT_DIR), exist_ok=True)
    made = {}
    for name, config in scenarios().items():
        drivers = make_drivers(config)
        for d in drivers:
            np.save(os.path.join(configs_dir, OUT_DIR, d.file), d.utility.numpy())
        with open(os.path.join(configs_dir, CONFIG_FILES[name]), "w") as f:
            f.write(config_text(name, config, drivers))
        made[name] = (config, drivers)
    return made


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--no-measure", action="store_true", help="write the files only")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    made = write_all()
    for name, (config, drivers) in made.items():
        print(f"wrote configs/{CONFIG_FILES[name]} and {len(drivers)} tables in configs/{OUT_DIR}/")
    if args.no_measure:
        return
    for name, (config, drivers) in made.items():
        print(f"\n{name}: fit of the within-row-centred utility by g_w over {int(FamilyFitter(config).rows.sum())} "
              f"non-obstacle states; best response to keep-everywhere at stage 0")
        print("| driver | base | term RMS | utility RMS | fit residual RMS | residual / term | base residual "
              "| best fit w | differing states | own control: goal from start | own control: starts (base -> her) |")
        print("| --- " * 11 + "|")
        for m in measure(config, drivers):
            print(f"| {m['name']} | {m['base'] + 1} | {m['term_rms']:.3f} | {m['utility_rms']:.3f} "
                  f"| {m['residual_rms']:.3f} | {m['residual_rms'] / m['term_rms']:.2f} "
                  f"| {m['base_residual_rms']:.1e} | {m['w']} "
                  f"| {m['differ']}/{m['driving_states']} | {'yes' if m['reach_start'] else 'no'} "
                  f"| {m['base_reach_all']} -> {m['reach_all']} |")


if __name__ == "__main__":
    main()
