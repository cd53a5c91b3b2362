"""SPEC 6-7: the MAML step against an independent Hessian, and meta-learning / adaptation behaviour."""
import pytest
import torch
from torch.autograd.functional import hessian, jacobian

from torchstack.learn.data import generate_dataset, pack_stage, stage_states
from torchstack.learn.meta import adapt_iteration, initial_meta_utility, maml_update, meta_iteration, predictive_loss

LAM, ALPHA, BETA = 10.0, 0.01, 0.04


def _ce(B, rows):
    """Cross-entropy of eq. (9) written directly: mean over rows of -log softmax(lam B^T u)[b]."""
    if len(rows) == 0:
        return B.sum() * 0.0
    logits = LAM * rows.leader @ B
    return -torch.log_softmax(logits, -1).gather(1, rows.action[:, None]).mean()


def _batch_case(paper_tables):
    d = generate_dataset(paper_tables, 30, seed=2)
    train = [d.of_trees(0, torch.arange(5)), d.of_trees(3, torch.arange(5, 10)), d.of_trees(1, torch.arange(0))]
    test = [d.of_trees(0, torch.arange(10, 13)), d.of_trees(3, torch.arange(0)), d.of_trees(1, torch.arange(13, 16))]
    # task 3 has no training rows at all; task 2 has no test rows (falls back to its training rows)
    X = stage_states(train[:2], 3)[:6]
    return train, test, X


def _independent_update(B, train, test, X, first_order):
    """(I - alpha H_train) grad L_test(B') by torch.autograd.functional, state by state, task by task."""
    out = B.clone()
    for i, s in enumerate(X.tolist()):
        total = torch.zeros_like(B[i])
        for tr_all, te_all in zip(train, test):
            tr = tr_all.select((tr_all.t == 3) & (tr_all.state == s))
            te = te_all.select((te_all.t == 3) & (te_all.state == s))
            if len(tr) == 0:
                continue
            if len(te) == 0:
                te = tr
            b0 = B[i].clone()
            g_tr = jacobian(lambda b: _ce(b, tr), b0)
            B1 = b0 - ALPHA * g_tr
            g_te = jacobian(lambda b: _ce(b, te), B1).reshape(-1)
            if first_order:
                total += g_te.view_as(b0)
            else:
                H = hessian(lambda b: _ce(b, tr), b0).reshape(36, 36)
                total += ((torch.eye(36) - ALPHA * H) @ g_te).view_as(b0)
        out[i] = B[i] - BETA / len(train) * total
    return out


def test_meta_gradient_equals_independent_second_order_formula(paper_tables):
    train, test, X = _batch_case(paper_tables)
    B = torch.randn(len(X), 6, 6, generator=torch.Generator().manual_seed(0))
    trb, teb = pack_stage(train, 3, X, 6), pack_stage(test, 3, X, 6)
    for first_order in (False, True):
        got, _, has = maml_update(torch.nn.Parameter(B.clone()), trb, teb, ALPHA, BETA, LAM, first_order)
        want = _independent_update(B, train, test, X, first_order)
        assert torch.allclose(got, want, atol=1e-6, rtol=0), (first_order, (got - want).abs().max())
        assert (has[2] == 0).all()
    so, _, _ = maml_update(torch.nn.Parameter(B.clone()), trb, teb, ALPHA, BETA, LAM, False)
    fo, _, _ = maml_update(torch.nn.Parameter(B.clone()), trb, teb, ALPHA, BETA, LAM, True)
    assert (so - fo).abs().max() > 1e-8  # the Hessian term is really there


def _short_training(tables, iters, seed=0, first_order=False):
    d = generate_dataset(tables, 60, seed=seed)
    g = initial_meta_utility(tables, 10.0, torch.Generator().manual_seed(seed))
    gen = torch.Generator().manual_seed(seed + 1)
    probs = torch.tensor(tables.config.type_probs)
    losses = []
    for _ in range(iters):
        types = torch.multinomial(probs, 5, replacement=True, generator=gen).tolist()
        tr, te = [], []
        for k in types:
            perm = torch.randperm(40, generator=gen)
            tr.append(d.of_trees(k, perm[:10]))
            te.append(d.of_trees(k, perm[10:15]))
        g, stats = meta_iteration(tables, g, tr, te, ALPHA, BETA, first_order)
        losses.append(stats.loss)
    return d, g, losses


@pytest.mark.slow  # one of the two slowest of the default suite, which ran 6 min on a fresh clone (target 5)
def test_short_meta_training_lowers_the_test_loss_and_adaptation_helps(paper_tables):
    t = paper_tables
    d, g_meta, losses = _short_training(t, 50)
    first, last = sum(losses[:10]) / 10, sum(losses[-10:]) / 10
    assert last < 0.8 * first, (first, last)
    g_before = g_meta.clone()
    gen = torch.Generator().manual_seed(5)
    for k in (1, 4):  # types 2 and 5
        pool = d.select((d.driver_type == k) & (d.tree < 40))
        held = d.select((d.driver_type == k) & (d.tree >= 40))
        g = g_meta
        for _ in range(20):
            trees = torch.randperm(40, generator=gen)[:10]
            g = adapt_iteration(t, g, pool.of_trees(k, trees), 0.01)  # the paper's step size
        assert predictive_loss(t, g, held) < predictive_loss(t, g_meta, held)
    assert torch.equal(g_meta, g_before)  # the meta utility is never modified in place


def test_quantal_response_cannot_see_per_row_offsets_and_the_distance_ignores_them(paper_tables):
    from torchstack.game.fse import quantal_response
    from torchstack.learn.meta import offset_free_distance
    g = torch.Generator().manual_seed(3)
    B = torch.randn(40, 6, 6, generator=g)
    u = torch.rand(40, 6, generator=g)
    u = u / u.sum(-1, keepdim=True)
    r = 5 * torch.randn(40, 6, 1, generator=g)  # r(x, a), the same for every driver action b
    assert torch.allclose(quantal_response(B + r, u, LAM), quantal_response(B, u, LAM), atol=1e-12)
    true = paper_tables.driver_reward[2]
    offsets = 3 * torch.randn(90, 6, 1, generator=g)
    states = torch.arange(90)
    assert offset_free_distance(true + offsets, true, states) < 1e-12
    assert offset_free_distance(true + 0.1 * torch.randn(90, 6, 6, generator=g), true, states) > 0.05


def test_meta_learning_and_adaptation_never_change_the_per_row_means(paper_tables):
    """The gradient of eq. (9) sums to zero over the driver's actions, so g(x, a, .) keeps the row
    means of its initialization: the offsets that the data cannot identify stay as initialized."""
    t = paper_tables
    d, g_meta, _ = _short_training(t, 5)
    g0 = initial_meta_utility(t, 10.0, torch.Generator().manual_seed(0))
    assert (g_meta - g0).abs().max() > 0.1
    assert torch.allclose(g_meta.mean(-1), g0.mean(-1), atol=1e-10)
    g = adapt_iteration(t, g_meta, d.select(d.driver_type == 1), 0.3)
    assert (g - g_meta).abs().max() > 1e-3
    assert torch.allclose(g.mean(-1), g0.mean(-1), atol=1e-10)
