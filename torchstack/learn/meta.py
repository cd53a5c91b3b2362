"""Successive meta-learning of the driver's utility (SPEC.md section 6, paper Alg. 1-2).

The parameter of one meta-learning task T(t, x) is the driver's composite utility
B_{t,x} = g^F(x) + gamma V^F_{t+1}(f(x, ., .)) (eq. 6). Its loss is the cross-entropy of the
observed actions under the quantal response (eq. 9). The MAML step (eqs. 11-12) is written
with ``torch.func``: the inner step is ``grad`` of the loss, the outer gradient is ``grad`` of
the post-inner-step test loss, so it differentiates through the inner step and carries the
full second-order term (I - alpha H_train) grad_test. ``vmap`` batches it over tasks and states.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import partial

import torch
from torch import nn
from torch.func import grad, grad_and_value, vmap

from ..config import KEEP
from ..game.distributed import LOCAL
from ..game.fse import apply_arrival, at_stage, composite, sharded_stage
from ..game.scenario import Tables
from ..game.solver import LeaderSolverOptions
from ..game.warm import COLD
from .data import Records, StageBatch, pack_stage, stage_states

# --------------------------------------------------------------------------- losses and the MAML step


def stage_loss(B: torch.Tensor, leader: torch.Tensor, action: torch.Tensor, weight: torch.Tensor,
               lam: float) -> torch.Tensor:
    """Cross-entropy of observed driver actions at one (t, x) (eq. 9).

    ``B [mL, mF]``, ``leader [N, mL]`` the announced u, ``action [N, mF]`` one-hot, ``weight [N]``
    (1/N on real rows, 0 on padding) -> scalar. Zero when there is no row.
    """
    logp = torch.log_softmax(lam * leader @ B, dim=-1)
    return -(weight * (action * logp).sum(-1)).sum()


def tree_map(fn, *trees):
    """``fn`` leaf by leaf over parameters that are a tensor or a (nested) tuple of tensors (a driver
    model's parameters: the tabular utility, w, the residual model's (w, r), or either with her
    engagement, :class:`~torchstack.learn.features.Engaged`, whose type is kept)."""
    if isinstance(trees[0], tuple):
        leaves = [tree_map(fn, *leaf) for leaf in zip(*trees)]
        return type(trees[0])(*leaves) if hasattr(trees[0], "_fields") else tuple(leaves)
    return fn(*trees)


def per_leaf(value, params):
    """A step size (or any per-leaf setting) given once for all leaves, or per leaf as a (nested) tuple."""
    if not isinstance(params, tuple):
        return value
    if isinstance(value, tuple):
        return tuple(per_leaf(v, p) for v, p in zip(value, params))
    return tuple(per_leaf(value, p) for p in params)


def trust_region(step: torch.Tensor, radius: float | None) -> torch.Tensor:
    """``step`` scaled down to Euclidean norm ``radius`` where it is longer (item 5 of issue 17: a fixed
    step that suits one road overshoots on a longer one); ``radius`` None or 0: unchanged. Where the
    step is shorter it is returned exactly (scale 1.0), and the derivative stays finite at step = 0."""
    if not radius:
        return step
    norm = torch.sqrt((step * step).sum() + 1e-30)
    return step * (radius / torch.clamp(norm, min=radius))


def inner_step(loss, params, train, alpha, first_order: bool = False, project=None, radius=None):
    """One inner gradient step params - alpha grad loss(params, *train) (eq. 10, Alg. 3).

    ``loss(params, *data) -> scalar`` is a driver model's loss; ``params`` a tensor or a tuple of
    tensors; ``alpha`` a step size, or one per leaf; ``radius`` (optional, per leaf) a trust region on
    each leaf's step (:func:`trust_region`); ``project`` (optional) maps the step back into the
    model's valid range. With ``first_order`` the gradient is a constant, so a derivative taken
    through this step drops the Hessian term.
    """
    g = grad(loss)(params, *train)
    if first_order:
        g = tree_map(torch.Tensor.detach, g)
    new = tree_map(lambda p, d, a, r: p - trust_region(a * d, r), params, g, per_leaf(alpha, params),
                   per_leaf(radius, params))
    return new if project is None else project(new)


def adapted_test_loss(params, train, test, alpha, first_order: bool = False, loss=None, project=None, radius=None):
    """L(params - alpha grad L(params; train); test): the MAML objective of one task (eqs. 10-11).

    ``loss(params, *data)`` is the model's loss (the tabular model: :func:`stage_loss` with lam
    bound); its gradient in ``params`` is the full second-order MAML gradient.
    """
    return loss(inner_step(loss, params, train, alpha, first_order, project, radius), *test)


def maml_grads(loss, params, train, test, alpha, first_order: bool = False, project=None, radius=None):
    """Outer gradients and post-inner-step test losses of a batch of tasks, by one ``vmap``.

    ``params [P, ...]``: one copy per task (or per (task, state) pair); ``train``/``test``: tuples
    of tensors (or trees of them) with the same leading P. Returns ``(grads [P, ...], losses [P])``,
    grads_p = (I - alpha H_train,p) grad L_test,p(params'_p), the second-order term included
    unless ``first_order``. The one MAML step of the package: both driver models use it.
    """
    per_task = vmap(grad_and_value(adapted_test_loss), in_dims=(0, 0, 0, None, None, None, None, None))
    return per_task(params, train, test, alpha, first_order, loss, project, radius)


def maml_task_grads(B: torch.Tensor, train: StageBatch, test: StageBatch, alpha: float, lam: float,
                    first_order: bool = False):
    """Per-task outer gradients and test losses at every state of one stage.

    ``B [nx, mL, mF]``; ``train``/``test`` batches of J tasks over the same nx states.
    Returns ``(grads [J, nx, mL, mF], losses [J, nx])``: grads_j = (I - alpha H_train,j) grad
    L_test,j(B'_j), the second-order term included unless ``first_order``.
    """
    # one vmap over the J * nx (task, state) pairs: each pair gets its own copy of B[x], so
    # its gradient is that task's alone (one level of vmap costs less than two nested ones)
    J, nx = train.count.shape
    pairs = lambda b: b.reshape(J * nx, *b.shape[2:])  # noqa: E731
    tr = (pairs(train.leader), pairs(train.action), pairs(train.weight))
    te = (pairs(test.leader), pairs(test.action), pairs(test.weight))
    grads, losses = maml_grads(partial(stage_loss, lam=lam), pairs(B.expand(J, *B.shape)), tr, te, alpha,
                               first_order)
    return grads.view(J, *B.shape), losses.view(J, nx)


def plain_step(B: torch.Tensor, batch: StageBatch, alpha: float, lam: float) -> torch.Tensor:
    """One gradient step on the composites of one task (Alg. 3): ``B [nx, mL, mF]``."""
    g = vmap(grad(stage_loss), in_dims=(0, 0, 0, 0, None))(B, batch.leader[0], batch.action[0],
                                                              batch.weight[0], lam)
    return B - alpha * g


def _pad_rows(b: StageBatch, N: int) -> StageBatch:
    n = N - b.leader.shape[2]
    if n == 0:
        return b
    pad = torch.nn.functional.pad
    return StageBatch(b.states, pad(b.leader, (0, 0, 0, n)), pad(b.action, (0, 0, 0, n)),
                      pad(b.weight, (0, n)), b.count)


def with_test_fallback(train: StageBatch, test: StageBatch) -> StageBatch:
    """A task with no test row at (t, x) uses its training rows as test rows (Alg. 2)."""
    N = max(train.leader.shape[2], test.leader.shape[2])
    tr, te = _pad_rows(train, N), _pad_rows(test, N)
    empty = (te.count == 0) & (tr.count > 0)
    e2, e3 = empty[..., None], empty[..., None, None]
    return StageBatch(te.states, torch.where(e3, tr.leader, te.leader), torch.where(e3, tr.action, te.action),
                      torch.where(e2, tr.weight, te.weight), torch.where(empty, tr.count, te.count))


def maml_update(B: torch.Tensor, train: StageBatch, test: StageBatch, alpha: float, beta: float, lam: float,
                first_order: bool = False):
    """The outer update of eq. (12) at the nx states of one stage.

    B <- B - (beta / J) sum_theta (I - alpha H_train,theta) grad L_test,theta(B'_theta), over the
    J tasks of the batch; a task with no training row at (t, x) contributes nothing, a task with
    no test row there uses its training rows (Alg. 2). ``B [nx, mL, mF]``.
    Returns ``(B_new [nx, mL, mF], test losses [J, nx], has_train [J, nx] as 0/1)``.
    """
    grads, losses = maml_task_grads(B, train, with_test_fallback(train, test), alpha, lam, first_order)
    grads = grads.detach()  # B is an nn.Parameter: keep autograd from recording the update
    has = (train.count > 0).to(grads.dtype)
    B_new = B.detach() - beta / train.count.shape[0] * (grads * has[..., None, None]).sum(0)
    return B_new, losses.detach(), has


# --------------------------------------------------------------------------- the successive DP


def initial_meta_utility(tables: Tables, noise: float, generator: torch.Generator) -> torch.Tensor:
    """g^F_init = g^L + noise * uniform(0, 1), seeded (SPEC 6)."""
    return tables.leader_reward + noise * torch.rand(tables.leader_reward.shape, generator=generator,
                                                     dtype=tables.leader_reward.dtype)


@dataclass(frozen=True)
class MetaStats:
    """What one meta iteration measured: the post-inner-step test loss before the outer update."""

    loss: float
    """Mean over (t, x, task with training rows) of L(B'_theta; D^test)."""
    loss_at: dict
    """The same mean at particular states (flat index -> loss; NaN where no data)."""
    loss_per_type: dict
    """The same mean per driver type of the batch (0-based type -> loss)."""


def successive_dp(tables: Tables, g: torch.Tensor, estimate=None,
                  options: LeaderSolverOptions = LeaderSolverOptions(), parallel=LOCAL, leader=None,
                  alive=None, sigma=None, warm=COLD) -> torch.Tensor:
    """The backward DP of Alg. 1 and Alg. 3 with a driver model that is estimated on the way.

    At each sigma = 1 stage t, ``estimate(t, B, VF_next)`` may return ``(X, B_new)``: new composites
    ``[nx, mL, mF]`` at the states X; then g(X) <- B_new - gamma V^F_{t+1}(f(X)) (eq. 6) and the
    stage is solved with the new composites. ``estimate`` returning None changes nothing. The
    leader's utility is the data-collection g^L. Returns the new ``g [S, mL, mF]`` (a copy);
    the values of stage 0 are not part of the result, so the last stage's subproblem is skipped.
    ``parallel`` (``torchstack.game.distributed``) says where each stage's leader subproblems are solved.
    Among traffic (SPEC 14) ``g`` and ``leader`` (default g^L) may be T per-stage utilities and ``alive``
    ``[T, S, mL, mF]`` says where a move ends the episode; ``estimate`` then sees them and changes nothing.
    ``sigma``: the decision indicator of the DP (default the scenario's), or a structured model's
    engagement s_t in (0, 1) per stage (SPEC 17), with which ``estimate`` sees every stage.
    ``warm`` (:class:`~torchstack.game.warm.WarmStarts`): leader subproblems solved from the previous DP's answers.
    """
    cfg = tables.config
    sigma = cfg.sigma if sigma is None else sigma
    ns, q = tables.next_state, tables.terminal_reward
    gL = tables.leader_reward if leader is None else leader
    arrival = tables.arrival_goal
    g = g.detach().clone() if isinstance(g, torch.Tensor) else g
    VL, VF = q, q
    for t in reversed(range(cfg.horizon)):
        live = None if alive is None else alive[t]
        A = composite(at_stage(gL, t), VL, ns, cfg.gamma, live)
        B = composite(at_stage(g, t), VF, ns, cfg.gamma, live)
        if sigma[t] and estimate is not None:
            update = estimate(t, B, VF)
            if update is not None:
                X, B_new = update
                g[X] = B_new - cfg.gamma * VF[ns[X]]
                B = B.clone()
                B[X] = B_new
        if t == 0:
            break  # nothing uses V_0 (the DP returns g), so stage 0's leader subproblem is not solved
        vl, vf = sharded_stage(A, B, sigma[t], cfg.lam, options, parallel, warm, t, outputs=2)
        VL, VF = apply_arrival(vl, arrival, q), apply_arrival(vf, arrival, q)
    warm.done()
    return g


def meta_iteration(tables: Tables, g_meta: torch.Tensor, train: list[Records], test: list[Records],
                   alpha: float, beta: float, first_order: bool = False, watch=(),
                   options: LeaderSolverOptions = LeaderSolverOptions(), parallel=LOCAL, warm=COLD):
    """One iteration of Alg. 1 with the MAML step of Alg. 2 at every sigma = 1 stage.

    Args:
        g_meta: ``[S, mL, mF]`` the current meta utility (not modified).
        train, test: per task of the batch, its training and test rows.
        watch: flat states whose loss is reported separately.
        parallel: where the states of a stage are worked on (``torchstack.game.distributed``).
    Returns:
        ``(new g_meta [S, mL, mF], MetaStats)``.
    """
    cfg = tables.config
    mF = tables.next_state.shape[2]
    sums = {"all": [0.0, 0], **{("at", int(s)): [0.0, 0] for s in watch}}
    types = [int(r.driver_type[0]) if len(r) else -1 for r in train]

    def add(key, losses, has):
        acc = sums.setdefault(key, [0.0, 0])
        acc[0] += float((losses * has).sum())
        acc[1] += int(has.sum())

    def estimate(t, B, VF):
        X = stage_states(train, t)
        if not X.numel():
            return None
        tr, te, BX = pack_stage(train, t, X, mF), pack_stage(test, t, X, mF), B[X]

        def shard(lo, hi):  # the MAML step at states lo..hi-1 of X (losses and has with states first)
            b, losses, has = maml_update(nn.Parameter(BX[lo:hi]), tr.of_states(lo, hi), te.of_states(lo, hi),
                                         alpha, beta, cfg.lam, first_order)
            return b, losses.T, has.T
        B_new, losses, has = parallel.map(shard, X.numel())
        losses, has = losses.T, has.T
        add("all", losses, has)
        for s in watch:
            hit = (X == int(s)).nonzero()
            if hit.numel():
                i = int(hit[0, 0])
                add(("at", int(s)), losses[:, i], has[:, i])
        for j, k in enumerate(types):
            add(("type", k), losses[j], has[j])
        return X, B_new

    g = successive_dp(tables, g_meta, estimate, options, parallel, warm=warm)
    mean = lambda a: a[0] / a[1] if a[1] else float("nan")  # noqa: E731
    stats = MetaStats(mean(sums["all"]), {int(s): mean(sums[("at", int(s))]) for s in watch},
                      {key[1]: mean(v) for key, v in sums.items() if isinstance(key, tuple) and key[0] == "type"
                       and key[1] >= 0})
    return g, stats


def adapt_iteration(tables: Tables, g: torch.Tensor, data: Records, alpha: float,
                    options: LeaderSolverOptions = LeaderSolverOptions(), parallel=LOCAL) -> torch.Tensor:
    """One iteration of Alg. 3: DP with the current utility, a plain gradient step on the
    composite at each sigma = 1 stage and state with data. Returns a new ``[S, mL, mF]``."""
    mF = tables.next_state.shape[2]

    def estimate(t, B, VF):
        X = stage_states([data], t)
        if not X.numel():
            return None
        batch, BX = pack_stage([data], t, X, mF), B[X]
        new, = parallel.map(lambda lo, hi: (plain_step(nn.Parameter(BX[lo:hi]), batch.of_states(lo, hi), alpha,
                                                       tables.config.lam).detach(),), X.numel())
        return X, new

    return successive_dp(tables, g, estimate, options, parallel)


@torch.no_grad()
def predictive_loss(tables: Tables, g: torch.Tensor, data: Records,
                    options: LeaderSolverOptions = LeaderSolverOptions(), parallel=LOCAL, sigma=None) -> float:
    """Mean cross-entropy per observed sigma = 1 row of ``data`` under the driver model ``g``.

    The composites come from the DP with ``g`` (and the data-collection leader utility), as in
    the losses of Alg. 1-3; lower is a better prediction of the recorded actions. ``sigma``: a
    model's engagement s_t (SPEC 17): then every stage's rows, under the mixture answer.
    """
    lam = tables.config.lam
    acc = [0.0, 0]
    sigma = tables.config.sigma if sigma is None else sigma

    def estimate(t, B, VF):
        keep = data.t == t
        logp = torch.log_softmax(lam * torch.einsum("na,nab->nb", data.leader[keep], B[data.state[keep]]), -1)
        s = float(sigma[t])
        if s < 1.0:  # she decides with probability s, else plays keep
            logp = torch.log(s * logp.exp() + (1.0 - s) * torch.nn.functional.one_hot(torch.tensor(KEEP),
                                                                                      logp.shape[-1]))
        acc[0] += float(-logp.gather(1, data.action[keep, None]).sum())
        acc[1] += int(keep.sum())
        return None

    successive_dp(tables, g, estimate, options, parallel, sigma=sigma)
    return acc[0] / max(acc[1], 1)


def offset_free_distance(g_hat: torch.Tensor, g_true: torch.Tensor, states: torch.Tensor) -> float:
    """RMS distance between two utilities on ``states`` after removing per-(x, a) offsets.

    Adding r(x, a) to every driver action b of a row leaves the quantal response
    softmax(lam B^T u) unchanged, so no data can identify it; the distance compares
    g(x, a, b) - mean_b g(x, a, b) only. ``g_* [S, mL, mF]``, ``states [n]``.
    """
    d = (g_hat - g_true)[states]
    d = d - d.mean(-1, keepdim=True)
    return float(d.pow(2).mean().sqrt())


def replace_row_means(g: torch.Tensor, source: torch.Tensor) -> torch.Tensor:
    """``g`` with its per-(x, a) row means mean_b g(x, a, b) replaced by those of ``source``.

    The row means are what no data identify (:func:`offset_free_distance`); this takes them from
    another model (the structured one: g = g_w + a residual with zero row means, issue 12) and keeps
    the within-row part that the data did identify. ``g``, ``source``: ``[..., S, mL, mF]``.
    """
    return g - g.mean(-1, keepdim=True) + source.mean(-1, keepdim=True)
