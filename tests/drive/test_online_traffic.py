"""Online adaptation among traffic (SPEC 12 + SPEC 14, issue 26): the vehicles' part of her stage
utility and its closed-form derivative, the posterior loss over drives whose plans were made at
different steps, and the drive loop against Alg. 4's drives among traffic."""
import dataclasses
import math

import pytest
import torch

from torchstack.checkpoint import load_profile, save_profile
from torchstack.config import AdaptConfig, OnlineConfig, PlanConfig, ScenarioConfig, TrainConfig, terminal_stages
from torchstack.drive.online.assistant import OnlineAssistant
from torchstack.drive.planning.drives import run_traffic_episode
from torchstack.drive.planning.plans import traffic_planner
from torchstack.drive.planning.starts import start_of
from torchstack.game.layouts import Road
from torchstack.game.scenario import build_tables, obstacle_term, state_index
from torchstack.game.traffic import crash_utility, stack_stages, stage_tables, traffic_jacobian, traffic_utility
from torchstack.learn.features import true_coefficients
from torchstack.learn.models import driver_model
from torchstack.learn.reach import vehicle_part, vehicle_rows
from torchstack.learn.rows import fisher, online_loss

TRAFFIC = ((5, 0, 1), (1, 2, 1), (7, 2, 0), (0, 1, 2))


@pytest.fixture(scope="module")
def road():
    sc = dataclasses.replace(ScenarioConfig(), traffic=TRAFFIC)
    return Road(build_tables(sc))


def per_vehicle(terms, sc, step, w, c3=10.0):
    """SPEC 14's vehicles' utility at each stage, vehicle by vehicle (the cells as a list)."""
    st = stage_tables(sc, step)
    c21, c22, c23 = w[2], w[3], w[4]
    out = []
    for tau, cells in enumerate(st.vehicles):
        cost = obstacle_term(terms, c21, c22, c23, c3, [tuple(c) for c in cells.tolist()])
        cost = torch.where(terms.at_obstacle, torch.zeros_like(cost), cost)
        out.append(crash_utility(terms, st.collide[tau], w, c3, sc.gamma) - cost)
    return torch.stack(out)


def test_the_vehicles_utility_in_one_pass_equals_it_vehicle_by_vehicle(road):
    """traffic_utility over stacked steps and a batch of w equals the per-stage, per-vehicle sum, bit for
    bit (vehicles that have left the road add nothing), for steps where vehicles leave the road."""
    sc, terms = road.tables.config, road.terms
    W = torch.rand(3, 6, generator=torch.Generator().manual_seed(0), dtype=torch.float64) + 0.2
    steps = (0, 3, 8)
    got = traffic_utility(terms, stack_stages([road.stages(k) for k in steps]), W, 10.0, sc.gamma)
    assert got.shape == (3, 3, sc.horizon, road.tables.num_states, 6, 6)
    for i in range(3):
        for j, k in enumerate(steps):
            assert torch.equal(got[i, j], per_vehicle(terms, sc, k, W[i]))


def test_the_vehicles_utility_on_the_position_grid_equals_it_on_every_move(road):
    """With the road's position grid (the obstacle term once per raw next cell, gathered to the moves) the
    vehicles' utility is the same, bit for bit, on every state and on some rows (a batch of w and of steps
    whose vehicles leave the road), and its derivative in w agrees with the one on every move."""
    from torch.func import jacrev

    from torchstack.game.traffic import StageTables
    sc, terms, grid = road.tables.config, road.terms, road.grid
    assert grid.next_p.numel() < terms.next_p.numel() / 10  # a few hundred cells for 90 x 36 moves
    W = torch.rand(3, 6, generator=torch.Generator().manual_seed(1), dtype=torch.float64) * 0.9 + 0.2
    st = stack_stages([road.stages(k) for k in (0, 3, 8)])
    assert torch.equal(traffic_utility(terms, st, W, 10.0, sc.gamma, grid), traffic_utility(terms, st, W, 10.0,
                                                                                            sc.gamma))
    rows = torch.tensor([4, 40, 41, 77])[:, None, None]
    some = StageTables(0, st.collide[:, :, rows[:, 0, 0]], (), st.cells)
    on = lambda v, g: traffic_utility(terms.at(rows[:, 0, 0]), some, v, 10.0, sc.gamma, g)  # noqa: E731
    assert torch.equal(on(W, grid.at(rows[:, 0, 0])), on(W, None))
    auto = jacrev(lambda v: on(v, grid.at(rows[:, 0, 0])))(W[0])
    assert float(auto[..., 2:5].abs().max()) > 0  # the obstacle term is active near some vehicle
    assert torch.allclose(auto, jacrev(lambda v: on(v, None))(W[0]), rtol=1e-12, atol=1e-12)


def test_an_observed_roads_stage_tables_are_the_scenarios_from_the_cars_where_they_are(road):
    """An ObservedRoad (a simulator's cars read at every step, SPEC 15) gives a plan made among the cars of
    episode step k, observed where they are then, the stage tables the scenario's traffic gives at step k (cars
    that left the road padded as FAR cells); an observation without cars meets no one; plans that saw different
    numbers of cars stack (padded) and cost as the cars they saw."""
    from torchstack.game.layouts import ObservedRoad
    from torchstack.game.scenario import FAR
    from torchstack.game.traffic import vehicles_at
    sc = road.tables.config
    seen = ObservedRoad(build_tables(dataclasses.replace(sc, traffic=())), terms=road.terms)
    assert seen.has_traffic
    for k in (0, 2, 6):
        key = seen.observe(vehicles_at(sc, k).tolist())
        st, ref = seen.stages(key), road.stages(k)
        assert torch.equal(st.collide, ref.collide)
        on = ref.cells[..., 0] > FAR
        assert sorted(map(tuple, st.cells[0].tolist())) == sorted(map(tuple, ref.cells[0][on[0]].tolist()))
    empty = seen.observe([])
    assert not seen.stages(empty).collide.any()
    W = torch.tensor([0.6, 0.2, 0.5, 0.7, 1.3, 0.1], dtype=torch.float64)
    both = stack_stages([seen.stages(0), seen.stages(empty)])  # 4 cars and none: padded to 4
    extra = seen.vehicle_utility(both, W)
    assert torch.equal(extra[0], road.vehicle_utility(road.stages(0), W))
    assert float(extra[1].abs().max()) == 0.0


def test_the_vehicles_jacobian_in_closed_form_equals_autograd(road):
    """d/dw of the vehicles' part at stage 0 (obstacle terms at their next cells, a crash's c11, c12) equals
    torch.func.jacrev, where the obstacle term is active (c21, c22 < 1) and where it is not."""
    from torch.func import jacrev
    sc = road.tables.config
    states = torch.arange(0, road.tables.num_states, 3)  # a third of the states (jacrev of the whole table is slow)
    terms = road.terms.at(states)
    for w, active in ((torch.tensor([0.7, 0.2, 0.4, 0.6, 1.3, 0.8], dtype=torch.float64), True),
                      (torch.tensor([1.5, 0.1, 1.5, 2.5, 1.5, 0.0], dtype=torch.float64), False)):
        for k in (0, 4):
            st = road.stages(k).at(states)
            auto = jacrev(lambda v: traffic_utility(terms, st, v, 10.0, sc.gamma)[0])(w)
            assert torch.allclose(traffic_jacobian(terms, st, w, sc.gamma), auto, atol=1e-12)
            assert (float(auto[..., 2:5].abs().max()) > 0) == active  # the obstacle term near a vehicle, or not
            assert float(auto[..., :2].abs().max()) > 0  # a crash's distance terms


def drive_rows_among_traffic(road, model, params, drives=2):
    """Her rows from a few online drives among the vehicles (epsilon exploration: informative answers)."""
    sc = road.tables.config
    a = OnlineAssistant(road.tables, model, params, OnlineConfig(explore="epsilon", steps=1), AdaptConfig(), road=road)
    for d in range(drives):
        a.drive(2, state_index(sc, start_of(sc, 2)), torch.Generator().manual_seed(d), max_steps=6)
    return a


def test_online_loss_among_traffic_has_the_gradient_of_finite_differences(road):
    """The posterior loss's gradient in w through her stage utility among the vehicles of each row's plan
    step and her DP against plans made at different steps equals central differences (residual model)."""
    model = driver_model("residual", road.tables, TrainConfig())
    w = true_coefficients(road.tables)[3] * 0.8 + 0.05
    r = torch.zeros(road.tables.num_states, 6, 6, dtype=torch.float64)
    a = drive_rows_among_traffic(road, model, (w, r))
    rows = a.rows_now()
    assert len(torch.unique(rows[1])) > 1  # plans made at several steps
    anchor = ((w + 0.1, r), torch.tensor(math.log(10.0)))
    def f(v):
        return online_loss(model, road.tables, ((v, r), torch.tensor(math.log(10.0))), *rows, anchor=anchor,
                           road=road)
    g = torch.func.grad(f)(w)
    for i in range(6):
        e = torch.zeros(6, dtype=torch.float64)
        e[i] = 1e-6
        assert float(g[i]) == pytest.approx(float((f(w + e) - f(w - e)) / 2e-6), rel=1e-5, abs=1e-6), i
    # the vehicles matter: the loss without them differs
    assert float(online_loss(model, road.tables, ((w, r), torch.tensor(math.log(10.0))), *rows)) != \
        pytest.approx(float(f(w)))


def test_fisher_among_traffic_is_the_expected_outer_product_of_the_score(road):
    """With the vehicles' part of her stage utility and its derivative, J^T (diag y - y y^T) J equals
    sum_b y_b s_b s_b^T, s_b = d log y_b / dw by autograd (her continuation held)."""
    model = driver_model("features", road.tables)
    w = true_coefficients(road.tables)[1] * 0.7 + 0.1
    theta = (w, torch.tensor(math.log(7.0)))
    gen = torch.Generator().manual_seed(0)
    states = torch.tensor([3, 20, 31, 47])
    steps = torch.tensor([0, 1, 1, 4])
    cont = torch.randn(4, 6, 6, generator=gen, dtype=torch.float64)
    U = torch.softmax(torch.randn(4, 6, generator=gen, dtype=torch.float64), -1)
    extra, jac = vehicle_part(model, road.tables, w, road, steps, states)
    F = fisher(model, theta, states, cont + extra, U, False, jac)
    for n in range(4):
        def logp(v):
            B = model.utility_at(v, states[n:n + 1])[0] + vehicle_rows(road, v, steps[n:n + 1],
                                                                       states[n:n + 1])[0] + cont[n]
            return torch.log_softmax(7.0 * U[n] @ B, -1)
        S = torch.autograd.functional.jacobian(logp, w.clone())
        brute = torch.einsum("b,bp,bq->pq", logp(w).exp(), S, S)
        assert torch.allclose(F[n], brute, atol=1e-9), n


@pytest.mark.slow  # among the slowest of the default suite (kept under 5 min on 2 cores); CI runs the slow suite too
def test_online_drive_among_traffic_without_learning_is_alg4s_drive_among_traffic(road, tmp_path):
    """With no exploration and a prior that holds w, each online drive equals run_traffic_episode of the
    meta model's planner (a new plan every step, both with the plan table's defaults: the team value beyond
    the horizon, the shield), step for step, for every type from her start; a
    profile keeps the step each plan was made at."""
    sc = road.tables.config
    model = driver_model("features", road.tables)
    w_meta = true_coefficients(road.tables)[0]
    online = OnlineConfig(explore="none", steps=1, prior=1e-9)
    pc = PlanConfig()  # the online assistant's plans: the value beyond the horizon and the shield of the defaults
    crashed = 0
    for k in range(5):
        a = OnlineAssistant(road.tables, model, w_meta, online, AdaptConfig(), road=road)
        start = state_index(sc, start_of(sc, k))
        planner = traffic_planner(road, model.utility(w_meta), w_meta, k, terminal=pc.terminal_value,
                                  terminal_stages=terminal_stages(pc, sc), shield=pc.shield == "keep")
        ref = run_traffic_episode(road, planner, k, start, 20)
        ep = a.drive(k, start, max_steps=20)
        assert ep.states == ref.states and ep.driver_actions == ref.driver_actions, k
        assert ep.rewards == pytest.approx(ref.rewards, abs=1e-9) and (ep.reached, ep.crashed) == (ref.reached,
                                                                                                   ref.crashed)
        assert len(a.rows) == ref.steps and a.plan_steps.tolist() == list(range(ref.steps))
        crashed += ep.crashed
    save_profile(tmp_path / "her.pt", a, driver_type=4)
    assert torch.equal(load_profile(tmp_path / "her.pt", model, road.tables)["plan_steps"], a.plan_steps)


def test_a_move_into_a_vehicle_ends_the_online_drive_crashed():
    """From a state where every move meets a vehicle the online drive takes one step, crashed, and learns
    from that one answer; the guard and exploration change nothing about it."""
    from torchstack.game.traffic import collisions
    sc = dataclasses.replace(ScenarioConfig(), traffic=((5, 0, 1), (6, 1, 0), (1, 2, 1)))
    tables = build_tables(sc)
    x = state_index(sc, (6, 0, 0))
    assert bool(collisions(sc, 0)[x].all())
    model = driver_model("features", tables)
    a = OnlineAssistant(tables, model, true_coefficients(tables)[0], OnlineConfig(), AdaptConfig())
    ep = a.drive(0, x, torch.Generator().manual_seed(0), max_steps=20)
    assert ep.crashed and not ep.reached and ep.steps == 1 and len(a.rows) == 1
    ep2 = a.drive(0, state_index(sc, (0, 0, 0)), torch.Generator().manual_seed(0), max_steps=20)
    assert ep2.steps > 1 and len(a.rows) == 1 + ep2.steps  # the next drive goes on from where she is learned


def test_each_plans_states_are_those_within_the_horizon_of_its_rows_by_brute_force():
    """local_states on a 30-position road: slot 0 is the goal, each plan's set is every state within 1..T moves
    of its rows (breadth-first search), and within the set the successor table is the road's."""
    from torchstack.learn.reach import local_states
    sc = dataclasses.replace(ScenarioConfig(), positions=30, obstacles=((4, 1), (9, 0), (21, 0)), goal=(29, 0, 0))
    tables = build_tables(sc)
    ns, T = tables.next_state, sc.horizon
    rows = torch.tensor([state_index(sc, x) for x in ((0, 1, 0), (3, 2, 2), (12, 0, 1), (20, 1, 2))])
    which = torch.tensor([0, 0, 1, 2])
    loc = local_states(ns, tables.goal_mask, rows, which, 3, T)
    goal = state_index(sc, sc.goal)
    for p in range(3):
        layers, frontier = [], set()
        for x in rows[which == p].tolist():
            frontier |= set(ns[x].flatten().tolist())
        for _ in range(T):  # the states 1, 2, ..., T moves from her rows
            layers.append(frontier)
            frontier = {int(y) for x in frontier for y in ns[x].flatten().tolist()}
        want = set().union(*layers)
        mine = loc.index[p].tolist()
        assert mine[0] == goal
        assert want | {goal} == {x for x in mine if loc.local_of[p, x] == mine.index(x)}
        for x in set().union(*layers[:-1]):  # where her DP runs (stages 1..T-1): its moves stay in the set
            assert torch.equal(loc.index[p][loc.next_state[p, int(loc.local_of[p, x])]], ns[x])
    assert loc.index.shape[1] < tables.num_states / 2  # a fraction of the road


def test_her_continuations_on_each_plans_own_states_equal_those_on_every_state(road):
    """row_continuations among traffic with each plan's DP on its rows' states (the default) equals the DP on
    every state, values and their gradient in w bit for bit."""
    from torchstack.learn.reach import vehicle_coefficients
    from torchstack.learn.rows import row_continuations
    model = driver_model("residual", road.tables, TrainConfig())
    w0 = true_coefficients(road.tables)[1]
    r = torch.zeros(road.tables.num_states, 6, 6, dtype=torch.float64)
    plans, steps, which, _, _, state = drive_rows_among_traffic(road, model, (w0, r)).rows_now()
    out = []
    for local in (True, False):
        w = w0.clone().requires_grad_(True)
        p = model.with_coefficients((w0, r), w)
        c = row_continuations(road.tables, model.utility(p), 10.0, plans, which, state, road,
                              vehicle_coefficients(model, p, road.tables), steps, local=local)
        weight = torch.linspace(-1, 1, c.numel(), dtype=c.dtype).view(c.shape)
        out.append((c.detach(), torch.autograd.grad((weight * c).sum(), w)[0]))
    assert torch.equal(out[0][0], out[1][0]) and torch.equal(out[0][1], out[1][1])
