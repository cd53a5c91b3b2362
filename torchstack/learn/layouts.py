"""A structured model learned from trees drawn on many roads (SPEC 14, "Layouts").

Each tree of :class:`~torchstack.learn.data.Records` says the road it was drawn on (``layout``, an index
into the run's roads, :func:`torchstack.game.layouts.training_roads`) and its start ``step``. The
coefficients w (and the residual r, per state) are the same on every road; what differs per road is
its dynamics, its cost terms, its obstacles, and at each stage the vehicles. So each row carries its own:

* the cost terms of its road at its state, and its *hazards* ``[M, 2]``: the road's static obstacles
  and the vehicles' next cells at its stage (padded with :data:`~torchstack.game.scenario.FAR` cells),
  where the obstacle term f2 looks; its ``collide [mL, mF]``: which moves meet a vehicle;
* its continuation gamma V^F_{t+1}(f(x, a, b)) from one DP per (road, step) of the batch under the
  current model (0 after a collision).

B_n = g_w(x_n; hazards_n) + crash_n(w) + continuation_n [+ r(x_n)], and the loss is eq. (9) as for
one road (:func:`torchstack.learn.features.features_loss`). On the scenario's own road without traffic
the rows and the loss are those of :mod:`torchstack.learn.features` (the models use that path there).
"""
from __future__ import annotations

import torch

from ..game.distributed import LOCAL
from ..game.fse import at_stage
from ..game.layouts import Road, road_union
from ..game.scenario import FAR, CostTerms, utility_from_coefficients
from ..game.solver import LeaderSolverOptions
from ..game.traffic import crash_utility
from .data import Records
from .engagement import answer_nll, planner_sigma
from .features import Structure, maml_rows_step, split, stage_values
from .meta import inner_step, tree_map


def road_utility(road: Road, params, c3: float) -> torch.Tensor:
    """``[S, mL, mF]`` a structured model's static utility on one road (g_w with its obstacles, + r)."""
    w, r = split(params)
    g = utility_from_coefficients(road.terms, w, c3, road.tables.config.obstacles)
    return g if r is None else g + r


def road_values(roads: tuple, params, keys, c3: float, options: LeaderSolverOptions = LeaderSolverOptions(),
                parallel=LOCAL) -> dict:
    """``(layout, step) -> {t: V^F_{t+1} [S]}`` for each key: the DP of each road at each start step under
    the model ``params`` and the data-collection leader (both among that step's vehicles), all keys in one
    batched DP (:func:`~torchstack.game.layouts.road_union`)."""
    keys = list(keys)
    w = split(params)[0]
    T = roads[0].tables.config.horizon
    g, gl, alive = [], [], []
    for lay, step in keys:
        road = roads[lay]
        g.append(road.utility(road_utility(road, params, c3), w, step))
        gl.append(road.leader_utility(step))
        live = road.alive(step)
        alive.append(torch.ones((T, *road.tables.next_state.shape), dtype=torch.bool,
                                device=road.tables.next_state.device) if live is None else live)
    traffic = any(roads[lay].has_traffic for lay, _ in keys)

    def side_by_side(parts):
        if not traffic:
            return torch.cat(parts, -3)
        return tuple(torch.cat([at_stage(p, t) for p in parts], -3) for t in range(T))
    union = road_union([roads[lay].tables for lay, _ in keys])
    V = stage_values(union, side_by_side(g), options, parallel, side_by_side(gl),
                     torch.cat(alive, 1) if traffic else None, planner_sigma(params, roads[0].tables.config.sigma))
    S = roads[0].tables.num_states
    return {key: {t: v[i * S:(i + 1) * S] for t, v in V.items()} for i, key in enumerate(keys)}


def _hazards(road: Road, step: int, t: int) -> torch.Tensor:
    """``[M, 2]`` float64 cells where f2 looks at stage ``t`` of a plan made at ``step``."""
    cells = [list(map(float, o)) for o in road.tables.config.obstacles]
    st = road.stages(step)
    if st is not None:
        cells += st.vehicles[t].tolist()
    return torch.tensor(cells, dtype=torch.float64).view(-1, 2)


def road_rows(roads: tuple, tasks: list[Records], VF: dict, gamma: float):
    """The observations of each task at the sigma = 1 stages, each with its road's terms, hazards,
    collisions and continuation (module docstring). Returns ``(rows, count [J])``, ``rows`` the tuple
    ``(terms, cont [J, N, mL, mF], leader [J, N, mL], action [J, N, mF], weight [J, N], state [J, N],
    hazards [J, N, M, 2], collide [J, N, mL, mF] bool, stage [J, N])``."""
    ns0 = roads[0].tables.next_state
    mL, mF = ns0.shape[1:]
    dev, dtype = ns0.device, roads[0].tables.terminal_reward.dtype
    stages = sorted({t for v in VF.values() for t in v})
    picked = [rec.select(torch.isin(rec.t, torch.tensor(stages, device=rec.t.device))) for rec in tasks]
    groups = sorted({(int(a), int(b), int(c)) for r in picked for a, b, c in zip(r.layout, r.step, r.t)})
    hazard = {g: _hazards(roads[g[0]], g[1], g[2]) for g in groups}
    M = max(len(r.tables.config.obstacles) + len(r.tables.config.traffic) for r in roads) or 1  # one size: every batch
    count = torch.tensor([len(r) for r in picked], device=dev)
    J, N = len(tasks), max(int(count.max()) if count.numel() else 0, 1)
    state = torch.zeros(J, N, dtype=torch.long, device=dev)
    stage = torch.zeros(J, N, dtype=torch.long, device=dev)
    cont = torch.zeros(J, N, mL, mF, dtype=dtype, device=dev)
    leader = torch.zeros(J, N, mL, dtype=dtype, device=dev)
    action = torch.zeros(J, N, mF, dtype=dtype, device=dev)
    weight = torch.zeros(J, N, dtype=dtype, device=dev)
    hazards = torch.full((J, N, M, 2), FAR, dtype=dtype, device=dev)
    collide = torch.zeros(J, N, mL, mF, dtype=torch.bool, device=dev)
    terms = CostTerms(*(torch.zeros(J, N, *f.shape[1:], dtype=f.dtype, device=dev) for f in roads[0].terms))
    for j, rec in enumerate(picked):
        n = len(rec)
        if not n:
            continue
        state[j, :n], stage[j, :n], leader[j, :n], weight[j, :n] = rec.state, rec.t, rec.leader, 1.0 / n
        action[j, torch.arange(n, device=dev), rec.action] = 1.0
        for lay, step, t in groups:
            at = ((rec.layout == lay) & (rec.step == step) & (rec.t == t)).nonzero().flatten()
            if not at.numel():
                continue
            road, x = roads[lay], rec.state[at]
            V = gamma * VF[(lay, step)][t][road.tables.next_state[x]]
            st = road.stages(step)
            if st is not None:
                collide[j, at] = st.collide[t][x]
                V = torch.where(collide[j, at], torch.zeros_like(V), V)
            cont[j, at] = V
            h = hazard[(lay, step, t)].to(dev)
            hazards[j, at, :h.shape[0]] = h
            for f, src in zip(terms, road.terms):
                f[j, at] = src[x]
    return (terms, cont, leader, action, weight, state, hazards, collide, stage), count


def road_row_losses(params, terms: CostTerms, cont, leader, action, state, hazards, collide, stage, c3: float,
                    lam: float, gamma: float) -> torch.Tensor:
    """-log y_n(b_n) of each row on its own road (module docstring; her engagement at the row's
    ``stage``, :func:`~torchstack.learn.features.answer_nll`); rows ``[N, ...]`` -> ``[N]``."""
    w, r = split(params)
    B = utility_from_coefficients(terms, w, c3, hazards) + crash_utility(terms, collide, w, c3, gamma) + cont
    if r is not None:
        B = B + r[state]
    return answer_nll(lam * torch.einsum("...na,...nab->...nb", leader, B), action, params, stage)


def road_loss(structure: Structure, c3: float, lam: float, gamma: float):
    """Eq. (9) of one task over rows on many roads, with the residual model's penalty (``structure``)."""
    def loss(params, terms, cont, leader, action, weight, state, hazards, collide, stage):
        ce = (weight * road_row_losses(params, terms, cont, leader, action, state, hazards, collide, stage, c3, lam,
                                       gamma)).sum()
        r = split(params)[1]
        return ce if r is None or not structure.penalty else ce + 0.5 * structure.penalty * (r * r).sum()
    return loss


def _keys(*record_sets) -> list:
    return sorted({(int(a), int(b)) for recs in record_sets for r in recs for a, b in zip(r.layout, r.step)})


def roads_meta_iteration(roads: tuple, c3: float, w_meta, train: list[Records], test: list[Records], alpha, beta,
                         first_order: bool = False, watch=(), options: LeaderSolverOptions = LeaderSolverOptions(),
                         parallel=LOCAL, structure: Structure = Structure()):
    """:func:`~torchstack.learn.features.features_meta_iteration` on trees drawn on many roads: one DP per
    (road, step) of the batch, rows on their own roads, the same MAML step."""
    cfg = roads[0].tables.config
    VF = road_values(roads, w_meta, _keys(train, test), c3, options, parallel)
    tr, te = road_rows(roads, train, VF, cfg.gamma), road_rows(roads, test, VF, cfg.gamma)
    loss = road_loss(structure, c3, cfg.lam, cfg.gamma)

    def per_row(params, rows):
        return road_row_losses(params, *rows[:4], *rows[5:], c3, cfg.lam, cfg.gamma)
    return maml_rows_step(loss, per_row, w_meta, train, tr, te, alpha, beta, first_order, watch, structure)


def roads_adapt_iteration(roads: tuple, c3: float, w, data: Records, alpha,
                          options: LeaderSolverOptions = LeaderSolverOptions(), parallel=LOCAL,
                          structure: Structure = Structure()):
    """:func:`~torchstack.learn.features.features_adapt_iteration` on one driver's trees drawn on many roads."""
    cfg = roads[0].tables.config
    VF = road_values(roads, w, _keys([data]), c3, options, parallel)
    (terms, *rest), _ = road_rows(roads, [data], VF, cfg.gamma)
    one = (CostTerms(*(t[0] for t in terms)), *(t[0] for t in rest))
    p = tree_map(torch.Tensor.detach, w)
    new = inner_step(road_loss(structure, c3, cfg.lam, cfg.gamma), p, one, alpha, project=structure.project,
                     radius=structure.radii(p))
    return tree_map(torch.Tensor.detach, new)


@torch.no_grad()
def roads_predictive_loss(roads: tuple, c3: float, params, data: Records,
                          options: LeaderSolverOptions = LeaderSolverOptions(), parallel=LOCAL) -> float:
    """:func:`~torchstack.learn.meta.predictive_loss` of a structured model's ``params`` (or a driver's
    true coefficients w) on trees drawn on many roads: mean cross-entropy per observed sigma = 1 row."""
    cfg = roads[0].tables.config
    VF = road_values(roads, params, _keys([data]), c3, options, parallel)
    rows, count = road_rows(roads, [data], VF, cfg.gamma)
    if not int(count[0]):
        return float("nan")
    losses = road_row_losses(params, *rows[:4], *rows[5:], c3, cfg.lam, cfg.gamma)[0]
    return float((losses * (rows[4][0] > 0)).sum()) / int(count[0])
