"""Adaptation that does not hurt: a per-driver choice between the meta and the adapted plan (issue 29).

Her trees say which model predicts her decisions better; they do not say which model plans better for
her (docs/results.md, "Adaptation that does not hurt": the adapted model fits her held-out trees better
and, for some drivers, plans worse). What the planner can compute without her is what a model expects
of a plan in the drive it is used for: from every start, the planner playing the plan's first maxima
and she answering as the model says (her response to the announced policy under the model), for the
step limit, valued with the model's utility and q at the goal. The FSE plan is optimal for the T-stage
game with its value beyond the horizon, not for that drive, and a model need not prefer its own plan
there.

``adapt.plan_choice = "guarded"``: the adapted model judges. The plans of the models on the path
from the meta parameters to the adapted ones (``adapt.plan_candidates`` points, both ends included:
v_meta + kappa (v_adapted - v_meta), kappa = 0, 1/4, ..., 1 by default) are driven under the adapted
model from every start state; the one of the highest mean value is announced (the one nearer the
adapted model on a tie). Her data pick the judge (the adapted model is the best estimate of her the
package has); the candidates keep the meta model's plan and the ones between in reach where
adaptation moved the model somewhere its own plan does not serve. ``"adapted"``: Alg. 3 as in the
paper, the adapted model plans.

The functional core (tensors in, tensors out; ``policy [T, S, mL]``, a model's ``utility [S, mL, mF]``):
:func:`closed_loop`, :func:`model_response`, :func:`plan_values`, :func:`value_matrix`,
:func:`guarded_choice`, :func:`path_point`, :func:`guard_adaptation`; :func:`guarded_plan` with a command's planner.
"""
from __future__ import annotations

import torch

from ...game.fse import driver_best_response
from ...game.scenario import Tables
from .starts import start_states


def closed_loop(tables: Tables, policy: torch.Tensor, response: torch.Tensor, utility: torch.Tensor,
                steps: int) -> tuple:
    """``(values [S], reached [S] bool)``: the drive from every state at once when the planner plays the
    first maximum of ``policy[0]`` and she the first maximum of ``response [T, S, mF]`` at stage 0 (a plan
    without traffic serves every step, SPEC 8), for at most ``steps`` steps or until the goal; a drive's
    value is the sum of ``utility`` over its steps plus q on reaching the goal (what
    :func:`~torchstack.drive.planning.run_episode` accumulates, for every start)."""
    ns, goal = tables.next_state, tables.goal_mask
    lead, her = policy[0].argmax(-1), response[0].argmax(-1)
    S = ns.shape[0]
    x = torch.arange(S, device=ns.device)
    done = goal.clone()
    value = torch.zeros(S, dtype=utility.dtype, device=utility.device)
    for _ in range(steps):
        a, b = lead[x], her[x]
        x2 = ns[x, a, b]
        arrive = goal[x2]
        q = tables.terminal_reward[x2]  # q where x2 is in the goal
        r = utility[x, a, b] + torch.where(arrive, q, torch.zeros_like(q))
        value = value + torch.where(done, torch.zeros_like(r), r)
        x = torch.where(done, x, x2)
        done = done | arrive
    return value, done


def model_response(tables: Tables, utility: torch.Tensor, policy: torch.Tensor, sigma) -> torch.Tensor:
    """``[T, S, mF]``: her answer to the announced ``policy`` when her utility is a model's (``utility``)
    and she decides at the stages of ``sigma`` (her engagement, SPEC 17), with the scenario's lambda."""
    cfg = tables.config
    _, y = driver_best_response(tables.next_state, utility, tables.terminal_reward, policy, sigma, cfg.lam, cfg.gamma,
                                tables.arrival_goal)
    return y


def plan_values(tables: Tables, policies: list, utility: torch.Tensor, sigma, starts: torch.Tensor,
                steps: int) -> tuple:
    """``(values [P], reached [P])``: for each announced policy ``[T, S, mL]`` of ``policies``, the mean over
    ``starts`` of the value a model (``utility``, ``sigma``) expects of its drive and the share of the starts
    from which it expects the goal reached (:func:`closed_loop` with her answer under the model)."""
    dtype = tables.terminal_reward.dtype
    values, reached = torch.zeros(len(policies), dtype=dtype), torch.zeros(len(policies), dtype=dtype)
    for p, policy in enumerate(policies):
        v, r = closed_loop(tables, policy, model_response(tables, utility, policy, sigma), utility, steps)
        values[p], reached[p] = v[starts].mean(), r[starts].to(dtype).mean()
    return values, reached


def value_matrix(tables: Tables, policies: list, models: list, starts: torch.Tensor, steps: int) -> tuple:
    """``(values [P, M], reached [P, M])``: the mean over ``starts`` (flat states) of the value that model m
    expects of plan p and the share of those starts from which it expects the goal reached
    (:func:`closed_loop` with her answer under the model); ``policies``: P announced ``[T, S, mL]``,
    ``models``: M pairs ``(utility [S, mL, mF], sigma)``."""
    cols = [plan_values(tables, policies, g, sigma, starts, steps) for g, sigma in models]
    return torch.stack([v for v, _ in cols], 1), torch.stack([r for _, r in cols], 1)


def guarded_choice(values: torch.Tensor) -> int:
    """The index of the plan of the highest value ``values [P]`` (what the judging model expects of each,
    :func:`plan_values`); ties go to the later one (the adapted plan is listed last)."""
    best = values.max()
    return int((values >= best).nonzero().flatten()[-1])


def path_point(p_meta, p_adapted, kappa: float):
    """The parameters ``kappa`` of the way from the meta parameters to the adapted ones, leaf by leaf:
    v_meta + kappa (v_adapted - v_meta) (0: meta, 1: adapted; a residual model's w and r alike, an engagement
    by its logits)."""
    from ...learn.meta import tree_map
    if kappa == 1.0:
        return p_adapted
    return tree_map(lambda m, a: m + kappa * (a - m), p_meta, p_adapted)


def guard_adaptation(tables: Tables, model, p_meta, p_adapted, policy_of, steps: int, points: int = 5) -> tuple:
    """``(kappa, params, values [points])``: :func:`guarded_choice` among the plans of ``points`` models on the
    path from a driver model's meta parameters to her adapted ones (:func:`path_point` at kappa = 0, 1/(points
    - 1), ..., 1; ``policy_of(params)``: the announced ``[T, S, mL]`` the planner makes with them), judged by
    the adapted model (its utility and its s_t) over every start state (``evaluate.py --starts all``'s,
    :func:`~torchstack.drive.envs.responses.start_states`); ``values``: what it expects of each."""
    kappas = [i / (points - 1) for i in range(points)]
    candidates = [path_point(p_meta, p_adapted, k) for k in kappas]
    starts = torch.tensor(start_states(tables), dtype=torch.long, device=tables.next_state.device)
    values, _ = plan_values(tables, [policy_of(p) for p in candidates], model.utility(p_adapted),
                            model.sigma(p_adapted), starts, steps)
    best = guarded_choice(values)
    return kappas[best], candidates[best], values


def guarded_plan(tables: Tables, model, p_meta, p_adapted, k: int, config, options, parallel=None) -> tuple:
    """:func:`guard_adaptation` for driver ``k`` (0-based) with the planner a command uses: Alg. 4's
    :func:`~torchstack.drive.planning.make_plan` under ``config``'s ``plan`` table (its value beyond the
    horizon, its shield and tremble, SPEC 19), the leader solver ``options``, each candidate with its own s_t;
    ``adapt.plan_candidates`` points and the step limit of ``config``. Returns ``(kappa, params, values)``."""
    from ...game.distributed import LOCAL
    from ...game.layouts import Road
    from .plans import make_plan
    pc = config.plan
    allowed = Road(tables).shield(0) if pc.shield == "keep" else None  # the plans the drive would announce

    def policy_of(p):
        return make_plan(tables, model.utility(p), k, options, parallel=parallel or LOCAL, terminal=pc.terminal_value,
                         terminal_stages=pc.terminal_stages, sigma=model.sigma(p), allowed=allowed,
                         tremble=pc.tremble).leader_policy
    return guard_adaptation(tables, model, p_meta, p_adapted, policy_of, config.step_limit,
                            config.adapt.plan_candidates)
