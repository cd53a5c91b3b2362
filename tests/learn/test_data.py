"""SPEC 5: decision trees of driver responses."""
import torch

from torchstack.game.fse import driver_best_response
from torchstack.learn.data import TreeIndex, generate_dataset, generate_trees, pack_stage, stage_states


def test_tree_invariants(paper_tables):
    t = paper_tables
    cfg = t.config
    rec = generate_trees(t, 2, 30, torch.Generator().manual_seed(3))
    for tree in range(30):
        r = rec.select(rec.tree == tree)
        assert int((r.t == 0).sum()) == 1  # X_0 has one state
        for step in range(1, cfg.horizon):
            parents = r.select(r.t == step - 1)
            reach = set(t.next_state[parents.state[:, None], torch.arange(6)[None, :],
                                     parents.action[:, None]].flatten().tolist())
            here = r.state[r.t == step].tolist()
            assert set(here) == reach and len(here) == len(set(here))  # distinct, all reachable
    assert torch.allclose(rec.leader.sum(-1), torch.ones(len(rec))) and (rec.leader > 0).all()
    off = torch.tensor([cfg.sigma[int(s)] == 0 for s in rec.t])
    assert (rec.action[off] == 0).all()  # keep where sigma = 0
    assert set(rec.action[~off].tolist()) - {0} != set()  # real decisions elsewhere


def test_recorded_action_is_the_most_likely_response(paper_tables):
    t = paper_tables
    cfg = t.config
    g = torch.Generator().manual_seed(4)
    rec = generate_trees(t, 0, 5, g)
    # regenerate the same policies from the same seed and check the argmax by an independent DP call
    g = torch.Generator().manual_seed(4)
    torch.randint(90, (5,), generator=g)
    u = torch.rand(5, cfg.horizon, 90, 6, generator=g)
    u = u / u.sum(-1, keepdim=True)
    _, y = driver_best_response(t.next_state, t.driver_reward[0], t.terminal_reward, u, cfg.sigma, cfg.lam, cfg.gamma,
                                t.arrival_goal)
    assert torch.equal(rec.action, y[rec.tree, rec.t, rec.state].argmax(-1))
    assert torch.allclose(rec.leader, u[rec.tree, rec.t, rec.state])


def test_trees_are_reproducible_and_sampling_differs(paper_tables):
    a = generate_dataset(paper_tables, 20, seed=9)
    b = generate_dataset(paper_tables, 20, seed=9)
    for f in ("driver_type", "tree", "t", "state", "leader", "action"):
        assert torch.equal(getattr(a, f), getattr(b, f))
    c = generate_dataset(paper_tables, 20, seed=10)
    assert not torch.equal(a.leader[:5], c.leader[:5])
    s = generate_dataset(paper_tables, 20, seed=9, driver_action="sample")
    assert torch.equal(s.leader[: len(a)][:10], a.leader[:10])  # same policies, drawn actions
    assert set(s.driver_type.tolist()) == set(range(5))


def test_pack_stage_groups_rows_by_task_and_state(paper_tables):
    d = generate_dataset(paper_tables, 12, seed=1)
    tasks = [d.of_trees(0, torch.arange(6)), d.of_trees(4, torch.arange(6, 12))]
    X = stage_states(tasks, 3)
    b = pack_stage(tasks, 3, X, 6)
    for j, r in enumerate(tasks):
        for i, s in enumerate(X.tolist()):
            rows = r.select((r.t == 3) & (r.state == s))
            assert b.count[j, i] == len(rows)
            n = len(rows)
            if n:
                assert torch.allclose(b.weight[j, i, :n], torch.full((n,), 1.0 / n))
                assert torch.equal(b.leader[j, i, :n], rows.leader)
                assert torch.equal(b.action[j, i, :n].argmax(-1), rows.action)
            assert (b.weight[j, i, n:] == 0).all()


def test_tree_index_selects_the_same_rows_in_the_same_order(paper_tables):
    d = generate_dataset(paper_tables, 20, seed=3)
    pool = d.select(d.tree < 17)  # a training pool: not every tree id, as after the held-out split
    index = TreeIndex.build(pool)
    g = torch.Generator().manual_seed(0)
    for k in range(5):
        for n in (0, 1, 10):
            trees = torch.randperm(17, generator=g)[:n]
            a, b = pool.of_trees(k, trees), index.of_trees(k, trees)
            assert len(a) == len(b) and (n == 0 or len(a) > 0)
            for f in ("driver_type", "tree", "t", "state", "leader", "action"):
                assert torch.equal(getattr(a, f), getattr(b, f)), f
