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
* meta-learning: the MAML step of :func:`torchstack.meta.maml_grads` (inner w - alpha grad L_train,
  projected onto the valid range; outer gradient through it, second order unless first_order);
* adaptation: C plain projected gradient steps, each on K trees with a fresh DP.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from .data import Records
from .distributed import LOCAL
from .game import LeaderSolverOptions
from .meta import MetaStats, inner_step, maml_grads, successive_dp
from .scenario import COEFFICIENTS, CostTerms, Tables, coefficient_vector, cost_terms, utility_from_coefficients

LOWER = torch.tensor([0.0, 0.0, 1e-3, 1e-3, 0.0, 0.0])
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
        return FeatureModel(cost_terms(cfg, tables.states.cpu()).to(tables.next_state.device), float(cfg.leader_costs.c3),
                            tuple(map(tuple, cfg.obstacles)))

    def utility(self, w: torch.Tensor) -> torch.Tensor:
        """g_w ``[S, mL, mF]`` (or ``[..., S, mL, mF]`` for ``w [..., 6]``)."""
        return utility_from_coefficients(self.terms, w, self.c3, self.obstacles)


def true_coefficients(tables: Tables) -> torch.Tensor:
    """``[N, 6]`` the coefficients of every driver type (type 1 first)."""
    return torch.stack([coefficient_vector(d.costs) for d in tables.config.driver_types]).to(tables.next_state.device)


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


def nearest_type(w: torch.Tensor, tables: Tables) -> int:
    """0-based driver type whose (effective) coefficients are nearest to ``w [6]`` (Euclidean)."""
    d = (effective_coefficients(true_coefficients(tables)) - effective_coefficients(w.to(tables.next_state.device)))
    return int(d.norm(dim=-1).argmin())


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
    action [J, N, mF] one-hot, weight [J, N])``, weight = 1/N_j on real rows, 0 on padding.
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
    cont = torch.zeros(J, N, mL, mF, dtype=dtype, device=dev)
    leader = torch.zeros(J, N, mL, dtype=dtype, device=dev)
    action = torch.zeros(J, N, mF, dtype=dtype, device=dev)
    weight = torch.zeros(J, N, dtype=dtype, device=dev)
    for j, rec in enumerate(picked):
        n = len(rec)
        if not n:
            continue
        state[j, :n] = rec.state
        for t, V in VF_next.items():
            at = rec.t == t
            cont[j, :n][at] = gamma * V[ns[rec.state[at]]]
        leader[j, :n] = rec.leader
        action[j, torch.arange(n, device=dev), rec.action] = 1.0
        weight[j, :n] = 1.0 / n
    return (model.terms.at(state), cont, leader, action, weight), count, state


def row_losses(w: torch.Tensor, terms: CostTerms, cont: torch.Tensor, leader: torch.Tensor, action: torch.Tensor,
               model: FeatureModel, lam: float) -> torch.Tensor:
    """-log y_n(b_n) of each row: B_n = g_w(x_n) + gamma V^F_{t_n+1}(f(x_n, ., .)) (the continuation
    ``cont`` held fixed), y_n = softmax(lam B_n^T u_n). ``w [6]`` with rows ``[N, ...]`` -> ``[N]``,
    or per-task ``w [J, 6]`` with rows ``[J, N, ...]`` -> ``[J, N]``."""
    B = utility_from_coefficients(terms, w, model.c3, model.obstacles) + cont
    logp = torch.log_softmax(lam * torch.einsum("...na,...nab->...nb", leader, B), dim=-1)
    return -(action * logp).sum(-1)


def features_loss(w: torch.Tensor, terms: CostTerms, cont: torch.Tensor, leader: torch.Tensor,
                  action: torch.Tensor, weight: torch.Tensor, model: FeatureModel, lam: float) -> torch.Tensor:
    """Eq. (9) of one task over its rows: ``w [6]``, rows ``[N, ...]`` -> sum_n weight_n (-log y_n(b_n))."""
    return (weight * row_losses(w, terms, cont, leader, action, model, lam)).sum()


def stage_values(tables: Tables, g: torch.Tensor, options: LeaderSolverOptions = LeaderSolverOptions(),
                 parallel=LOCAL) -> dict:
    """V^F_{t+1} ``[S]`` at every sigma = 1 stage t, from the DP with driver model ``g [S, mL, mF]``
    and the data-collection leader utility (the values the successive estimation sees)."""
    values = {}

    def record(t, B, VF):
        values[t] = VF
        return None

    successive_dp(tables, g, record, options, parallel)
    return values


def _loss_fn(model: FeatureModel, lam: float):
    def loss(w, terms, cont, leader, action, weight):
        return features_loss(w, terms, cont, leader, action, weight, model, lam)
    return loss


def features_meta_iteration(model: FeatureModel, tables: Tables, w_meta: torch.Tensor, train: list[Records],
                            test: list[Records], alpha: float, beta: float, first_order: bool = False,
                            watch=(), options: LeaderSolverOptions = LeaderSolverOptions(), parallel=LOCAL):
    """One iteration of Alg. 1-2 for the structured model (SPEC 10).

    One DP under ``w_meta`` gives the continuation values; each task's inner step
    w'_j = project(w - alpha grad L_train,j(w)) and the outer step
    w <- project(w - (beta / J) sum_j (I - alpha H_train,j) grad L_test,j(w'_j)) over the tasks
    with training rows (a task with no test row uses its training rows). ``w_meta [6]`` is not
    modified. Returns ``(w [6], MetaStats)``; the losses are post-inner-step test losses, mean
    over rows (``loss_at``: over the rows at each watched state). ``parallel`` shards the DP's
    leader subproblems (``torchstack.distributed``); the MAML step over a handful of tasks is
    computed alike on every process.
    """
    lam = tables.config.lam
    VF = stage_values(tables, model.utility(w_meta), options, parallel)
    (tr, n_tr, s_tr), (te, n_te, s_te) = rows_of(model, tables, train, VF), rows_of(model, tables, test, VF)
    tr, te, s_tr, s_te = _pad_to_same(tr, te, s_tr, s_te)
    use_train = (n_te == 0) & (n_tr > 0)  # Alg. 2: a task without test rows is tested on its training rows
    te, s_te = _where_task(use_train, tr, te), torch.where(use_train[:, None], s_tr, s_te)
    J = len(train)
    loss = _loss_fn(model, lam)
    w0 = w_meta.detach()
    grads, losses = maml_grads(loss, w0.expand(J, -1), tr, te, alpha, first_order, project)
    has = (n_tr > 0).to(w0.dtype)
    w_new = project(w0 - beta / J * (grads.detach() * has[:, None]).sum(0))
    losses = losses.detach()
    n = max(float(has.sum()), 1.0)
    stats_loss = float((losses * has).sum()) / n if has.any() else float("nan")
    loss_at = {}
    if watch:  # the per-row test losses at the watched states, after each task's inner step
        W = w0.expand(J, -1).clone().requires_grad_(True)
        with torch.enable_grad():
            g_in, = torch.autograd.grad((row_losses(W, *tr[:4], model, lam) * tr[4]).sum(), W)
        per_row = row_losses(project(w0 - alpha * g_in), *te[:4], model, lam)
        for s in watch:
            m = (s_te == int(s)) & (te[4] > 0) & has.bool()[:, None]
            loss_at[int(s)] = float(per_row[m].mean()) if m.any() else float("nan")
    types = [int(r.driver_type[0]) if len(r) else -1 for r in train]
    per_type = {}
    for j, k in enumerate(types):
        if k >= 0 and has[j]:
            per_type.setdefault(k, []).append(float(losses[j]))
    return w_new, MetaStats(stats_loss, loss_at, {k: sum(v) / len(v) for k, v in per_type.items()})


def _pad_to_same(a: tuple, b: tuple, sa: torch.Tensor, sb: torch.Tensor):
    """Two row sets (and their states) padded with weight-0 rows to the same N."""
    N = max(sa.shape[1], sb.shape[1])

    def pad(t, n):
        return torch.cat([t, t.new_zeros(t.shape[0], n, *t.shape[2:])], 1) if n else t

    def rows(r, n):
        return (CostTerms(*(pad(t, n) for t in r[0])), *(pad(t, n) for t in r[1:]))
    na, nb = N - sa.shape[1], N - sb.shape[1]
    return rows(a, na), rows(b, nb), pad(sa, na), pad(sb, nb)


def _where_task(mask: torch.Tensor, a: tuple, b: tuple) -> tuple:
    """Per task j: ``a``'s rows where ``mask[j]``, else ``b``'s."""
    def pick(x, y):
        m = mask.view(-1, *([1] * (x.dim() - 1)))
        return torch.where(m, x, y)
    terms = CostTerms(*(pick(x, y) for x, y in zip(a[0], b[0])))
    return (terms, *(pick(x, y) for x, y in zip(a[1:], b[1:])))


def features_adapt_iteration(model: FeatureModel, tables: Tables, w: torch.Tensor, data: Records, alpha: float,
                             options: LeaderSolverOptions = LeaderSolverOptions(), parallel=LOCAL) -> torch.Tensor:
    """One iteration of Alg. 3 for the structured model: the DP under ``w``, then one projected
    gradient step on the loss of ``data`` (one driver's rows). Returns a new ``w [6]``."""
    VF = stage_values(tables, model.utility(w), options, parallel)
    (terms, *rest), _, _ = rows_of(model, tables, [data], VF)
    one = (CostTerms(*(t[0] for t in terms)), *(t[0] for t in rest))  # the one task's rows
    return inner_step(_loss_fn(model, tables.config.lam), w.detach(), one, alpha, project=project).detach()
