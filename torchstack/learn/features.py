"""The structured driver model g_w (SPEC.md section 10): meta-learning and adaptation of w.

The driver's utility is the scenario's own cost family of SPEC 3, g_w(x, a, b) = -cost(x, a, b; w),
with w = (c11, c12, c21, c22, c23, c4) learned (c3 and the speed/stop penalties fixed). The
per-(x, a) offsets that the quantal response cannot see (docs/results.md) are then tied to the
within-row differences that it can see, so what the data identify is what steers the planner.

Alg. 1-3 with w in place of the per-(t, x) composites:

* the DP under the current w (data-collection leader utility g^L) gives V^F_{t+1} at every
  sigma = 1 stage; it is held fixed (detached) while w moves, as the composites' V^F is in SPEC 6;
* the loss of a task is eq. (9) over all its rows at sigma = 1 stages:
  -(1/N) sum_n log softmax(lam (g_w(x_n) + gamma V^F_{t_n+1}(f(x_n, ., .)))^T u_n)[b_n];
* meta-learning: the MAML step of :func:`torchstack.learn.meta.maml_grads` (inner w - alpha grad L_train,
  projected onto the valid range; outer gradient through it, second order unless first_order);
* adaptation: C plain projected gradient steps, each on K trees with a fresh DP.

Her engagement (SPEC 17, ``train.engagement = "learned"``): the parameters are then
:class:`Engaged` ``(core, logit [T])``, s_t = sigmoid(logit_t) the probability that she decides at
stage t; the DP uses the mixture answer s_t y + (1 - s_t) e_keep at every stage, the rows of every
stage count, and a row's likelihood is the mixture's (:func:`answer_nll`).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch.func import vmap

from ..game.distributed import LOCAL
from ..game.scenario import COEFFICIENTS, CostTerms, Tables, coefficient_vector, cost_terms, utility_from_coefficients
from ..game.solver import LeaderSolverOptions
from ..game.warm import COLD
from .data import Records
from .engagement import LOGIT_BOUND, Engaged, answer_nll, planner_sigma
from .meta import MetaStats, inner_step, maml_grads, per_leaf, successive_dp, tree_map, trust_region

LOWER = torch.tensor([0.0, 0.0, 1e-3, 1e-3, 0.0, 0.0], dtype=torch.float64)
"""The valid range of w = (c11, c12, c21, c22, c23, c4): every coefficient >= 0, and c21, c22 > 0
(at c21 = 0 or c22 = 0 the obstacle term -c23 log d has no finite value next to an obstacle)."""


def project(w: torch.Tensor) -> torch.Tensor:
    """w clipped to its valid range (:data:`LOWER`); ``[..., 6]``."""
    return torch.maximum(w, LOWER.to(w.dtype).to(w.device))


@dataclass(frozen=True)
class FeatureModel:
    """What the structured model needs of one scenario: its cost terms and the fixed c3."""

    terms: CostTerms
    """SPEC 3's coefficient-free terms, ``[S, mL, mF]`` each."""
    c3: float
    """The collision / off-road cost, fixed (the leader's c3; every paper type has the same)."""
    obstacles: tuple
    """The scenario's obstacle cells (p, y)."""

    @staticmethod
    def of(tables: Tables) -> "FeatureModel":
        cfg = tables.config
        return FeatureModel(cost_terms(cfg, tables.states.cpu()).to(tables.next_state.device),
                            float(cfg.leader_costs.c3),
                            tuple(map(tuple, cfg.obstacles)))

    def utility(self, w: torch.Tensor) -> torch.Tensor:
        """g_w ``[S, mL, mF]`` (or ``[..., S, mL, mF]`` for ``w [..., 6]``)."""
        return utility_from_coefficients(self.terms, w, self.c3, self.obstacles)


def true_coefficients(tables: Tables) -> torch.Tensor:
    """``[N, 6]`` the coefficients of every driver type (type 1 first); NaN rows for drivers given by
    a utility table (SPEC 11: out of family, no true coefficients)."""
    nan = torch.full((len(COEFFICIENTS),), float("nan"), dtype=torch.float64)
    return torch.stack([coefficient_vector(d.costs) if d.has_coefficients else nan
                        for d in tables.config.driver_types]).to(tables.next_state.device)


def effective_coefficients(w: torch.Tensor) -> torch.Tensor:
    """w mapped to what the utility can tell apart on an integer grid: ``[..., 6]``.

    Offsets to an obstacle are integers, so d = c21 dp^2 + c22 dy^2 is either 0, or at least c21
    (dp != 0) or c22 (dy != 0): every c21 >= 1 gives the same utility, so does every c22 >= 1, and
    c23 matters only while one of them is below 1. The coefficient errors of docs/results.md are
    measured on these (min(c21, 1), min(c22, 1), c23 if either is below 1, else 0).
    """
    c21, c22 = w[..., 2].clamp(max=1.0), w[..., 3].clamp(max=1.0)
    c23 = torch.where((c21 < 1) | (c22 < 1), w[..., 4], torch.zeros_like(w[..., 4]))
    return torch.stack([w[..., 0], w[..., 1], c21, c22, c23, w[..., 5]], -1)


def nearest_type(w: torch.Tensor, tables: Tables) -> int | None:
    """0-based driver type whose (effective) coefficients are nearest to ``w [6]`` (Euclidean), among
    the types with coefficients; None if no type has any."""
    d = (effective_coefficients(true_coefficients(tables)) - effective_coefficients(w.to(tables.next_state.device)))
    dist = d.norm(dim=-1)
    if bool(dist.isnan().all()):
        return None
    return int(torch.where(dist.isnan(), torch.full_like(dist, float("inf")), dist).argmin())


def initial_coefficients(generator: torch.Generator, spread: float = 1.0) -> torch.Tensor:
    """w_init: every coefficient uniform(0, spread), seeded (``train.features_init``).

    Below 1, so that the obstacle term starts where it has a gradient (at c21, c22 >= 1 it has none:
    ``effective_coefficients``)."""
    return project(spread * torch.rand(len(COEFFICIENTS), generator=generator, dtype=torch.float64))


# --------------------------------------------------------------------------- rows and the loss


def rows_of(model: FeatureModel, tables: Tables, tasks: list[Records], VF_next: dict):
    """The observations of each task at the sigma = 1 stages, padded, with their continuation values.

    ``VF_next``: stage t -> V^F_{t+1} ``[S]`` from the DP under the current model. Returns
    ``(rows, count [J], state [J, N])``; ``rows`` is the tuple (a tree for ``torch.func``)
    ``(terms [J, N, mL, mF] per field, continuation [J, N, mL, mF], leader [J, N, mL],
    action [J, N, mF] one-hot, weight [J, N], state [J, N], stage [J, N])``, weight = 1/N_j on real rows,
    0 on padding.
    """
    ns, gamma = tables.next_state, tables.config.gamma
    mL, mF = ns.shape[1:]
    dev, dtype = ns.device, tables.terminal_reward.dtype
    picked = []
    for rec in tasks:
        keep = torch.zeros(len(rec), dtype=torch.bool, device=dev)
        for t in VF_next:
            keep |= rec.t == t
        picked.append(rec.select(keep))
    count = torch.tensor([len(r) for r in picked], device=dev)
    N = max(int(count.max()) if count.numel() else 0, 1)
    J = len(tasks)
    state = torch.zeros(J, N, dtype=torch.long, device=dev)
    stage = torch.zeros(J, N, dtype=torch.long, device=dev)
    cont = torch.zeros(J, N, mL, mF, dtype=dtype, device=dev)
    leader = torch.zeros(J, N, mL, dtype=dtype, device=dev)
    action = torch.zeros(J, N, mF, dtype=dtype, device=dev)
    weight = torch.zeros(J, N, dtype=dtype, device=dev)
    for j, rec in enumerate(picked):
        n = len(rec)
        if not n:
            continue
        state[j, :n], stage[j, :n] = rec.state, rec.t
        for t, V in VF_next.items():
            at = rec.t == t
            cont[j, :n][at] = gamma * V[ns[rec.state[at]]]
        leader[j, :n] = rec.leader
        action[j, torch.arange(n, device=dev), rec.action] = 1.0
        weight[j, :n] = 1.0 / n
    return (model.terms.at(state), cont, leader, action, weight, state, stage), count, state


def split(params):
    """``(w, r)`` of a structured model's parameters: w alone (``features``, r None) or the residual
    model's pair (:class:`torchstack.learn.models.ResidualModel`); of :class:`Engaged` ones, their core's."""
    if isinstance(params, Engaged):
        params = params.core
    return (params, None) if isinstance(params, torch.Tensor) else params


def structured_utility(model: FeatureModel, params) -> torch.Tensor:
    """``[S, mL, mF]`` the utility of a structured model's parameters: g_w, or g_w + r."""
    w, r = split(params)
    return model.utility(w) if r is None else model.utility(w) + r


def row_losses(params, terms: CostTerms, cont: torch.Tensor, leader: torch.Tensor, action: torch.Tensor,
               state: torch.Tensor, model: FeatureModel, lam: float, stage: torch.Tensor | None = None) -> torch.Tensor:
    """-log y_n(b_n) of each row: B_n = g_w(x_n) [+ r(x_n)] + gamma V^F_{t_n+1}(f(x_n, ., .)) (the
    continuation ``cont`` held fixed), y_n = softmax(lam B_n^T u_n) (mixed with keep by her engagement at
    the row's ``stage``, :func:`answer_nll`). ``params``: w ``[6]``, the residual model's
    ``(w [6], r [S, mL, mF])``, or either :class:`Engaged`; rows ``[N, ...]`` -> ``[N]``."""
    w, r = split(params)
    B = utility_from_coefficients(terms, w, model.c3, model.obstacles) + cont
    if r is not None:
        B = B + r[state]
    return answer_nll(lam * torch.einsum("...na,...nab->...nb", leader, B), action, params, stage)


def features_loss(params, terms: CostTerms, cont: torch.Tensor, leader: torch.Tensor, action: torch.Tensor,
                  weight: torch.Tensor, state: torch.Tensor, stage: torch.Tensor, model: FeatureModel, lam: float,
                  penalty: float = 0.0) -> torch.Tensor:
    """Eq. (9) of one task over its rows, sum_n weight_n (-log y_n(b_n)); for the residual model
    plus (penalty / 2) ||r||^2, which holds r to 0 where the data do not pull it away."""
    ce = (weight * row_losses(params, terms, cont, leader, action, state, model, lam, stage)).sum()
    r = split(params)[1]
    return ce if r is None or not penalty else ce + 0.5 * penalty * (r * r).sum()


def stage_values(tables: Tables, g: torch.Tensor, options: LeaderSolverOptions = LeaderSolverOptions(),
                 parallel=LOCAL, leader=None, alive=None, sigma=None, warm=COLD) -> dict:
    """V^F_{t+1} ``[S]`` at every sigma = 1 stage t, from the DP with driver model ``g [S, mL, mF]``
    and the data-collection leader utility (the values the successive estimation sees); among traffic
    per-stage ``g`` and ``leader`` and ``alive`` (:func:`~torchstack.learn.meta.successive_dp`).
    ``sigma``: the model's engagement (:func:`planner_sigma`): then every stage's; ``warm``: as successive_dp's."""
    values = {}

    def record(t, B, VF):
        values[t] = VF
        return None

    successive_dp(tables, g, record, options, parallel, leader, alive, sigma, warm)
    return values


@dataclass(frozen=True)
class Structure:
    """How the MAML step treats one structured model's parameters (w, or the residual model's (w, r)).

    The one place where the features and residual models differ inside meta-learning and adaptation:
    the projection onto the valid range, the trust region on each leaf's step and the penalty on r.
    """

    radius: float = 0.0
    """Trust region on each step of w (inner, outer and adaptation steps): ``train.trust_region``."""
    penalty: float = 0.0
    """(penalty / 2) ||r||^2 in the residual model's loss (``train.residual_penalty``)."""

    def project(self, params):
        if isinstance(params, Engaged):
            return Engaged(self.project(params.core), params.logit.clamp(-LOGIT_BOUND, LOGIT_BOUND))
        w, r = split(params)
        return project(w) if r is None else (project(w), r - r.mean(-1, keepdim=True))

    def radii(self, params):
        if isinstance(params, Engaged):
            return (self.radii(params.core), None)
        return self.radius if isinstance(params, torch.Tensor) else (self.radius, None)

    def loss(self, model: FeatureModel, lam: float):
        def loss(params, terms, cont, leader, action, weight, state, stage):
            return features_loss(params, terms, cont, leader, action, weight, state, stage, model, lam, self.penalty)
        return loss


def _expand(params, J: int):
    return tree_map(lambda p: p.detach().expand(J, *p.shape), params)


def features_meta_iteration(model: FeatureModel, tables: Tables, w_meta, train: list[Records],
                            test: list[Records], alpha, beta, first_order: bool = False,
                            watch=(), options: LeaderSolverOptions = LeaderSolverOptions(), parallel=LOCAL,
                            structure: Structure = Structure(), warm=COLD):
    """One iteration of Alg. 1-2 for a structured model (SPEC 10, and SPEC 11's residual model).

    One DP under ``w_meta`` gives the continuation values; each task's inner step
    w'_j = project(w - alpha grad L_train,j(w)) and the outer step
    w <- project(w - (beta / J) sum_j (I - alpha H_train,j) grad L_test,j(w'_j)) over the tasks
    with training rows (a task with no test row uses its training rows), each step of w within
    the trust region ``structure.radius``. ``w_meta``: w ``[6]`` or ``(w, r)``, with ``alpha``,
    ``beta`` one number or one per leaf; not modified. Returns ``(params, MetaStats)``; the losses
    are post-inner-step test losses, mean over rows (``loss_at``: over the rows at each watched
    state). ``parallel`` shards the DP's leader subproblems (``torchstack.game.distributed``); the MAML
    step over a handful of tasks is computed alike on every process.
    """
    lam = tables.config.lam
    VF = stage_values(tables, structured_utility(model, w_meta), options, parallel,
                      sigma=planner_sigma(w_meta, tables.config.sigma), warm=warm)
    (tr, n_tr, _), (te, n_te, _) = rows_of(model, tables, train, VF), rows_of(model, tables, test, VF)
    loss = structure.loss(model, lam)

    def per_row(params, rows):
        return row_losses(params, *rows[:4], rows[5], model, lam, rows[6])
    return maml_rows_step(loss, per_row, w_meta, train, (tr, n_tr), (te, n_te), alpha, beta, first_order, watch,
                          structure)


def maml_rows_step(loss, per_row, w_meta, train: list[Records], tr_rows, te_rows, alpha, beta, first_order, watch,
                   structure: Structure):
    """The MAML step of a structured model over the rows of J tasks (:func:`features_meta_iteration`'s).

    ``loss(params, *rows)`` a task's loss, ``per_row(params, rows) -> [N]`` its per-row losses (for
    ``watch``); ``tr_rows``, ``te_rows``: ``(rows, count [J])``, rows a tuple whose fields 4 and 5 are
    the weights and states ``[J, N]``. Returns ``(params, MetaStats)``."""
    (tr, n_tr), (te, n_te) = tr_rows, te_rows
    tr, te = _pad_to_same(tr, te)
    use_train = (n_te == 0) & (n_tr > 0)  # Alg. 2: a task without test rows is tested on its training rows
    te = _where_task(use_train, tr, te)
    J = len(train)
    radius = structure.radii(w_meta)
    p0 = tree_map(torch.Tensor.detach, w_meta)
    grads, losses = maml_grads(loss, _expand(p0, J), tr, te, alpha, first_order, structure.project, radius)
    has = (n_tr > 0).to(te[4].dtype)
    step = tree_map(lambda g, b: b / J * (g.detach() * has.view(-1, *[1] * (g.dim() - 1))).sum(0), grads,
                    per_leaf(beta, p0))
    p_new = structure.project(tree_map(lambda p, d, r: p - trust_region(d, r), p0, step, per_leaf(radius, p0)))
    losses = losses.detach()
    n = max(float(has.sum()), 1.0)
    stats_loss = float((losses * has).sum()) / n if has.any() else float("nan")
    loss_at = {}
    if watch:  # the per-row test losses at the watched states, after each task's inner step
        def one(p, train_rows, test_rows):
            return per_row(inner_step(loss, p, train_rows, alpha, first_order, structure.project, radius), test_rows)
        rows = vmap(one)(_expand(p0, J), tr, te)
        s_te = te[5]
        for s in watch:
            m = (s_te == int(s)) & (te[4] > 0) & has.bool()[:, None]
            loss_at[int(s)] = float(rows[m].mean()) if m.any() else float("nan")
    types = [int(r.driver_type[0]) if len(r) else -1 for r in train]
    per_type = {}
    for j, k in enumerate(types):
        if k >= 0 and has[j]:
            per_type.setdefault(k, []).append(float(losses[j]))
    return p_new, MetaStats(stats_loss, loss_at, {k: sum(v) / len(v) for k, v in per_type.items()})


def _pad_to_same(a: tuple, b: tuple):
    """Two row sets padded with weight-0 rows to the same N."""
    N = max(a[1].shape[1], b[1].shape[1])

    def pad(t, n):
        return torch.cat([t, t.new_zeros(t.shape[0], n, *t.shape[2:])], 1) if n else t

    def rows(r):
        n = N - r[1].shape[1]
        return (CostTerms(*(pad(t, n) for t in r[0])), *(pad(t, n) for t in r[1:]))
    return rows(a), rows(b)


def _where_task(mask: torch.Tensor, a: tuple, b: tuple) -> tuple:
    """Per task j: ``a``'s rows where ``mask[j]``, else ``b``'s."""
    def pick(x, y):
        m = mask.view(-1, *([1] * (x.dim() - 1)))
        return torch.where(m, x, y)
    terms = CostTerms(*(pick(x, y) for x, y in zip(a[0], b[0])))
    return (terms, *(pick(x, y) for x, y in zip(a[1:], b[1:])))


def features_adapt_iteration(model: FeatureModel, tables: Tables, w, data: Records, alpha,
                             options: LeaderSolverOptions = LeaderSolverOptions(), parallel=LOCAL,
                             structure: Structure = Structure()):
    """One iteration of Alg. 3 for a structured model: the DP under ``w`` (w ``[6]`` or ``(w, r)``),
    then one projected gradient step (within the trust region) on the loss of ``data``, one
    driver's rows. Returns the new parameters."""
    VF = stage_values(tables, structured_utility(model, w), options, parallel, sigma=planner_sigma(w,
                                                                                                   tables.config.sigma))
    (terms, *rest), _, _ = rows_of(model, tables, [data], VF)
    one = (CostTerms(*(t[0] for t in terms)), *(t[0] for t in rest))  # the one task's rows
    p = tree_map(torch.Tensor.detach, w)
    new = inner_step(structure.loss(model, tables.config.lam), p, one, alpha, project=structure.project,
                     radius=structure.radii(p))
    return tree_map(torch.Tensor.detach, new)
