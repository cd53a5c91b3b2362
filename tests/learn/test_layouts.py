"""Layouts (SPEC 14, issue 26): random training layouts, trees drawn among traffic at their start step,
and a structured model learned from rows on many roads, used on a road it never saw."""
import dataclasses

import pytest
import torch

from torchstack.config import Config, ConfigError, LayoutsConfig, ScenarioConfig, load_config
from torchstack.game.fse import at_stage, composite, driver_best_response
from torchstack.game.layouts import Road, draw_layouts, draws_on_roads, road_union, training_roads
from torchstack.game.scenario import build_tables, coefficient_vector, state_index
from torchstack.learn.data import TreeIndex, generate_dataset, generate_trees, random_leader_policies
from torchstack.learn.features import stage_values
from torchstack.learn.layouts import road_rows, road_utility, road_values, roads_predictive_loss
from torchstack.learn.models import driver_model, model_of

SMALL = ["positions=8", "obstacles=[[3,1]]", "goal=[7,0,0]", "traffic=[[4,0,1],[1,2,1]]"]
LAYOUTS = ["layouts.count=3", "layouts.obstacles=[1,2]", "layouts.vehicles=[1,2]", "layouts.trees_among_traffic=true",
           "layouts.start_steps=2",
           "train.trees_per_type=12", "train.train_trees=6", "train.test_trees=3", "adapt.held_out_trees=2",
           "adapt.trees=5"]


@pytest.fixture(scope="module")
def small():
    config = load_config(None, SMALL + LAYOUTS)
    tables = build_tables(config.scenario)
    roads = training_roads(config, tables)
    return config, tables, roads, generate_dataset(tables, 12, 5, roads=roads, start_steps=2)


def test_layouts_are_drawn_in_range_reproducibly_and_leave_the_road_open():
    sc = load_config("configs/traffic.toml").scenario
    lay = LayoutsConfig(count=20, obstacles=(2, 6), vehicles=(1, 4), speeds=(0, 2), seed=3)
    a, b = draw_layouts(sc, lay), draw_layouts(sc, lay)
    assert a == b and a != draw_layouts(sc, dataclasses.replace(lay, seed=4)) and len(a) == 20
    starts = {tuple(d.start[:2]) for d in sc.driver_types if d.start}
    for layout in a:
        assert 2 <= len(layout.obstacles) <= 6 and 1 <= len(layout.traffic) <= 4
        assert all(v in (0, 2) for _, _, v in layout.traffic)
        cells = list(map(tuple, layout.obstacles)) + [tuple(c[:2]) for c in layout.traffic]
        assert len(set(cells)) == len(cells) and tuple(sc.goal[:2]) not in cells and not starts & set(cells)
        assert all(sum((p, y) in set(map(tuple, layout.obstacles)) for y in range(sc.lanes)) < sc.lanes
                   for p in range(sc.positions))
        assert dataclasses.replace(layout, obstacles=sc.obstacles, traffic=sc.traffic) == sc  # nothing else moved


def test_the_layouts_table_is_validated_in_one_line():
    for bad, match in ((["layouts.vehicles=[3,1]"], "layouts.vehicles"), (["layouts.speeds=[]"], "layouts.speeds"),
                       (["layouts.start_steps=0"], "layouts.start_steps"),
                       (["layouts.start_steps=2"], "trees_among_traffic"),
                       (["layouts.count=2", "train.model=tabular"], "tabular"),
                       (["layouts.nope=1"], "unknown key 'nope'")):
        with pytest.raises(ConfigError, match=match) as e:
            load_config(None, bad)
        assert "\n" not in str(e.value)
    with pytest.raises(ConfigError, match="do not fit"):
        draw_layouts(load_config(None, ["positions=3", "obstacles=[]", "goal=[2,0,0]"]).scenario,
                     LayoutsConfig(count=1, obstacles=(8, 8), vehicles=(2, 2)))


def test_the_paper_default_draws_its_trees_as_before():
    assert not draws_on_roads(Config())
    assert all(driver_model(kind, build_tables()).roads is None for kind in ("tabular", "features", "residual"))
    t = build_tables()
    a, b = generate_dataset(t, 6, 1), generate_dataset(t, 6, 1, roads=None, start_steps=1)
    assert all(torch.equal(x, y) for x, y in zip(a.to_dict().values(), b.to_dict().values()))
    assert not a.layout.any() and not a.step.any()


def test_by_default_the_trees_are_drawn_on_the_road_without_its_vehicles():
    """A scenario with traffic, or random layouts with vehicles: the trees are the still road's (the paper's
    data on that road) unless layouts.trees_among_traffic; the vehicles' layout is then only the planner's."""
    config = load_config(None, SMALL)
    tables = build_tables(config.scenario)
    assert not draws_on_roads(config) and model_of(config, tables).roads is None
    import tempfile

    from torchstack.training import load_or_generate_data
    with tempfile.TemporaryDirectory() as folder:
        got, _, _ = load_or_generate_data(dataclasses.replace(config, train=dataclasses.replace(
            config.train, trees_per_type=15)), tables, folder)
    still = build_tables(dataclasses.replace(config.scenario, traffic=()))
    want = generate_dataset(still, 15, config.scenario.seed)
    assert all(torch.equal(a, b) for a, b in zip(got.to_dict().values(), want.to_dict().values()))
    lay = load_config(None, SMALL + ["layouts.count=2", "layouts.vehicles=[1,2]"])
    roads = training_roads(lay, tables)
    assert draws_on_roads(lay) and all(not r.has_traffic for r in roads)
    assert [r.tables.config.obstacles for r in roads] == [s.obstacles for s in draw_layouts(lay.scenario, lay.layouts)]


def test_trees_among_traffic_are_her_answers_at_their_start_step_and_stop_at_a_collision(small):
    config, tables, roads, d = small
    sc = config.scenario
    assert set(d.layout.tolist()) <= {0, 1, 2} and set(d.step.tolist()) == {0, 1}
    for k in range(sc.num_types):  # every row of a tree says the same road and step
        for tree in torch.unique(d.of_type(k).tree).tolist():
            rows = d.of_trees(k, torch.tensor([tree]))
            assert len(torch.unique(rows.layout * 10 + rows.step)) == 1
    road = next(r for r in roads if r.has_traffic)
    step, k, n = 1, 2, 6
    rec = generate_trees(road.tables, k, n, torch.Generator().manual_seed(4), road=road, step=step)
    g = torch.Generator().manual_seed(4)  # the same draws, her answer computed here
    ns, S = road.tables.next_state, road.tables.num_states
    x0 = torch.randint(S, (n,), generator=g)
    u = random_leader_policies(n, sc.horizon, S, 6, g)
    alive = road.alive(step)
    _, y = driver_best_response(ns, road.her_utility(k, step), road.tables.terminal_reward, u, sc.sigma, sc.lam,
                                sc.gamma, road.tables.arrival_goal, alive=alive)
    assert torch.equal(rec.step, torch.full_like(rec.tree, step))
    hits = 0
    for i in range(n):
        rows = rec.select(rec.tree == i)
        assert rows.state[rows.t == 0].tolist() == [int(x0[i])]
        for t in range(sc.horizon):
            x = rows.state[rows.t == t]
            assert torch.equal(rows.action[rows.t == t], y[i, t, x].argmax(-1))
            if t + 1 < sc.horizon:  # the next stage's states: the moves that meet no vehicle
                b = rows.action[rows.t == t]
                nxt = {int(ns[x[j], a, b[j]]) for j in range(x.numel()) for a in range(6) if alive[t][x[j], a, b[j]]}
                hits += sum(not bool(alive[t][x[j], a, b[j]]) for j in range(x.numel()) for a in range(6))
                assert set(rows.state[rows.t == t + 1].tolist()) == nxt
    assert hits > 0  # some branch did end at a vehicle


def test_rows_on_many_roads_are_the_tables_of_their_road_and_step(small):
    """B of every row (its road's obstacles and vehicles as hazards, its collisions, its continuation from the
    batched DP) equals the composite of its road's per-stage tables, for a residual model's (w, r)."""
    config, tables, roads, d = small
    gen = torch.Generator().manual_seed(0)
    w = torch.rand(6, generator=gen) * 0.8 + 0.1
    r = torch.randn(tables.num_states, 6, 6, generator=gen) * 0.1
    params = (w, r - r.mean(-1, keepdim=True))
    tasks = [d.of_type(k) for k in range(3)]
    keys = sorted({(int(a), int(b)) for rec in tasks for a, b in zip(rec.layout, rec.step)})
    VF = road_values(roads, params, keys, 10.0)
    for lay, step in keys:  # the batched DP is each road's own DP
        road = roads[lay]
        own = stage_values(road.tables, road.utility(road_utility(road, params, 10.0), w, step),
                           leader=road.leader_utility(step), alive=road.alive(step))
        assert all(torch.allclose(own[t], VF[(lay, step)][t], atol=1e-12) for t in own)
    (terms, cont, leader, action, weight, state, hazards, collide, _), count = road_rows(roads, tasks, VF,
                                                                                         config.scenario.gamma)
    from torchstack.game.scenario import utility_from_coefficients
    from torchstack.game.traffic import crash_utility
    B = utility_from_coefficients(terms, w, 10.0, hazards) + crash_utility(terms, collide, w, 10.0,
                                                                           config.scenario.gamma) \
        + cont + params[1][state]
    gamma = config.scenario.gamma
    for j, rec in enumerate(tasks):
        kept = rec.select((rec.t == 0) | (rec.t == 3))
        assert int(count[j]) == len(kept)
        for n in range(len(kept)):
            lay, step, t, x = (int(v[n]) for v in (kept.layout, kept.step, kept.t, kept.state))
            road = roads[lay]
            g = road.utility(road_utility(road, params, 10.0), w, step)
            full = composite(at_stage(g, t), VF[(lay, step)][t], road.tables.next_state, gamma, road.alive(step)[t])
            assert torch.allclose(B[j, n], full[x], atol=1e-10)


def test_the_road_union_is_each_road_side_by_side():
    a, b = build_tables(), build_tables(dataclasses.replace(ScenarioConfig(), obstacles=((5, 2),)))
    u = road_union([a, b])
    S = a.num_states
    assert torch.equal(u.next_state[S:] - S, b.next_state)
    assert torch.equal(u.arrival_goal.nonzero().flatten(), torch.tensor([state_index(a.config, a.config.goal),
                                                                         S + state_index(b.config, b.config.goal)]))
    va, vb, vu = (stage_values(t, t.driver_reward[2]) for t in (a, b, u))
    assert all(torch.equal(vu[t][:S], va[t]) and torch.allclose(vu[t][S:], vb[t], atol=1e-12) for t in va)


def test_a_task_is_a_driver_on_one_road_and_adaptation_there_predicts_her_better(small):
    config, tables, roads, d = small
    from torchstack.training import sample_batch
    pool = TreeIndex.build(d)
    types, train, test = sample_batch(config, pool, torch.Generator().manual_seed(1))
    for rec in train + test:
        assert len(rec) == 0 or len(torch.unique(rec.layout * 100 + rec.step)) == 1
    model = model_of(config, tables)
    assert model.roads is not None and len(model.roads) == 3
    k = 2
    mine = d.of_type(k)
    hold = mine.select(mine.tree >= 9)
    w0 = torch.full((6,), 0.3)
    w = w0
    for _ in range(6):
        w = model.adapt_iteration(w, mine.select(mine.tree < 9), 0.3)
    before, after = (roads_predictive_loss(roads, 10.0, p, hold) for p in (w0, w))
    assert after < before - 0.05
    true = coefficient_vector(config.scenario.driver_types[k].costs)
    assert (w - true).norm() < (w0 - true).norm()


@pytest.mark.slow
def test_a_checkpoint_from_random_layouts_drives_a_layout_it_never_saw(tmp_path):
    """train.py on random layouts; evaluate.py on another layout by --set alone (the check relaxed for the
    layout, documented); a checkpoint of one layout still refuses another layout in one line."""
    import json

    from test_cli import run  # noqa: E402  (tests/ is on sys.path)
    common = [x for s in SMALL for x in ("--set", s)] + ["--data-dir", tmp_path / "data"]
    lay = [x for s in LAYOUTS for x in ("--set", s)]
    r = run("train.py", *common, *lay, "--iters", 2, "--ckpt", tmp_path / "m.pt", "--logdir", tmp_path / "runs",
            "--no-progress")
    assert r.returncode == 0, r.stderr
    new = ["--set", "obstacles=[[2,2],[5,1]]", "--set", "traffic=[[3,0,1]]"]
    r = run("evaluate.py", "--ckpt", tmp_path / "m.pt", *new, "--types", 1, "--schemes", "adapted,oracle",
            "--starts", "0,0,0;0,1,0", "--no-figures", "--set", "adapt.iterations=2", "--data-dir", tmp_path / "data",
            "--out", tmp_path / "res")
    assert r.returncode == 0, r.stderr
    res = json.loads((tmp_path / "res" / "results.json").read_text())
    assert res["config"]["obstacles"] == [[2, 2], [5, 1]] and res["config"]["traffic"] == [[3, 0, 1]]
    assert {e["scheme"] for e in res["episodes"]} == {"adapted", "oracle"}
    r = run("train.py", *common, *lay[-10:-6], *lay[-4:], "--iters", 1,
            "--ckpt", tmp_path / "one.pt", "--logdir", tmp_path / "runs", "--no-progress")
    assert r.returncode == 0, r.stderr
    r = run("evaluate.py", "--ckpt", tmp_path / "one.pt", *new, "--types", 1, "--no-figures", "--out", tmp_path / "x")
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "obstacles" in r.stderr


def test_on_one_still_road_the_rows_of_many_roads_are_spec_10s_rows():
    """The layouts' meta iteration on the scenario's own road without traffic is the features model's
    (the obstacle term from a tensor of cells, no crash term), for the residual model."""
    from torchstack.learn.features import features_meta_iteration
    from torchstack.learn.layouts import roads_meta_iteration
    t = build_tables()
    model = model_of(Config(), t)
    d = generate_dataset(t, 12, seed=2)
    train, test = [d.of_trees(k, torch.arange(6)) for k in (0, 2)], [d.of_trees(k, torch.arange(6, 9)) for k in (0, 2)]
    w = torch.full((6,), 0.4)
    params = (w, torch.zeros_like(t.leader_reward))
    a, sa = features_meta_iteration(model.features, t, params, train, test, (0.1, 1.0), (0.04, 1.0), watch=[0],
                                    structure=model.structure)
    b, sb = roads_meta_iteration((Road(t),), model.features.c3, params, train, test, (0.1, 1.0), (0.04, 1.0),
                                 watch=[0], structure=model.structure)
    assert torch.allclose(a[0], b[0], atol=1e-12) and torch.allclose(a[1], b[1], atol=1e-12)
    assert abs(sa.loss - sb.loss) < 1e-12 and abs(sa.loss_at[0] - sb.loss_at[0]) < 1e-12


def test_a_meta_iteration_on_many_roads_lowers_the_test_loss(small):
    """Tasks on roads with different numbers of obstacles and vehicles in one batch (train and test rows
    with different hazards); a large number of iterations is not needed to see the loss fall."""
    config, tables, roads, d = small
    from torchstack.training import sample_batch
    model = model_of(config, tables)
    pool = TreeIndex.build(d)
    gen = torch.Generator().manual_seed(3)
    params = model.initial(config.train, gen)
    alpha, beta, _ = model.steps(config.train)
    batches = [sample_batch(config, pool, gen)[1:] for _ in range(3)]
    first = [model.meta_iteration(params, tr, te, alpha, beta)[1].loss for tr, te in batches]
    for _ in range(8):
        for tr, te in batches:
            params, _ = model.meta_iteration(params, tr, te, alpha, beta)
    last = [model.meta_iteration(params, tr, te, alpha, beta)[1].loss for tr, te in batches]
    assert all(torch.isfinite(p).all() for p in params) and sum(last) < sum(first) - 0.1
