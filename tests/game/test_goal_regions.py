"""SPEC 20: a goal region is a set of states (``Tables.goal_mask``): q is paid there, ``arrival`` ends the DP
there, f1 is the distance to it; one state keeps SPEC 1's goal to the bit."""
import dataclasses
import itertools

import pytest
import torch

from torchstack.config import GoalRanges, ScenarioConfig
from torchstack.game.fse import driver_best_response, fse_dp
from torchstack.game.horizon import steps_to_goal, team_value
from torchstack.game.scenario import build_tables, cost_terms, state_of

TINY = dict(positions=5, lanes=2, velocities=2, obstacles=((2, 1),), horizon=3, sigma=(0, 0, 0), gamma=0.9)


def tiny(**kw) -> ScenarioConfig:
    return dataclasses.replace(ScenarioConfig(), **{**TINY, **kw})


def same_tables(a, b) -> bool:
    return all(torch.equal(getattr(a, f), getattr(b, f)) for f in
               ("next_state", "leader_reward", "driver_reward", "terminal_reward", "states", "goal_mask"))


def test_a_list_of_the_papers_goal_is_the_papers_goal_to_the_bit():
    paper = build_tables()
    listed = build_tables(dataclasses.replace(ScenarioConfig(), goal=((9, 0, 0),)))
    assert same_tables(paper, listed) and paper.goal_mask.nonzero().flatten().tolist() == [81]
    for t in (paper, listed):
        assert t.terminal_reward.nonzero().flatten().tolist() == [81]
    a, b = (fse_dp(t.next_state, t.leader_reward, t.driver_reward[2], t.terminal_reward, t.config.sigma,
                   t.config.lam, t.config.gamma, t.arrival_goal) for t in (paper, listed))
    assert all(torch.equal(getattr(a, f), getattr(b, f)) for f in
               ("leader_value", "driver_value", "leader_policy", "driver_response"))


def test_a_cell_goal_is_the_list_of_its_cells_at_every_speed():
    cell = build_tables(tiny(goal=(4, 0)))
    speeds = build_tables(tiny(goal=((4, 0, 0), (4, 0, 1))))
    ranges = build_tables(tiny(goal=GoalRanges((0, 0), (4, 4))))
    assert same_tables(cell, speeds) and same_tables(cell, ranges)
    assert [state_of(cell.config, s) for s in cell.goal_mask.nonzero().flatten().tolist()] == [(4, 0, 0), (4, 0, 1)]
    assert torch.equal(cell.terminal_reward, 5.0 * cell.goal_mask.double())
    # against the one state [4, 0, 0]: its other speed is a goal state too, and that is the only difference
    one = build_tables(tiny(goal=(4, 0, 0)))
    assert torch.equal(one.next_state, cell.next_state) and torch.equal(one.driver_reward, cell.driver_reward)
    assert (cell.goal_mask & ~one.goal_mask).nonzero().flatten().tolist() == [(4 * 2 + 0) * 2 + 1]


def brute_distance(cells, p, y):
    """The offsets to the nearest of ``cells``: fewest steps, then fewest positions, then the first."""
    return min(((abs(p - cp), abs(y - cy)) for cp, cy in cells), key=lambda d: (d[0] + d[1], d[0]))


@pytest.mark.parametrize("crash_cost", ["paper", "distance"])
def test_f1_is_the_distance_to_the_region_and_0_inside(crash_cost):
    """f1 = c11 |p' - p_g| + c12 |y' - y_g| to the region's nearest cell: 0 inside, and for a rectangle of cells the
    smallest c11 dp + c12 dy over its cells for any coefficients; the road goes on beyond the region."""
    box = dataclasses.replace(ScenarioConfig(), positions=12, obstacles=((2, 0),), crash_cost=crash_cost,
                              goal=GoalRanges((1, 2), (6, 8)))
    cells = box.goal_cells()
    terms = cost_terms(box)
    on = terms.off_road == 0
    ps, ys = terms.next_p[on].long().tolist(), terms.next_y[on].long().tolist()
    got = list(zip(terms.distance_p[on].long().tolist(), terms.distance_y[on].long().tolist()))
    assert got == [brute_distance(cells, p, y) for p, y in zip(ps, ys)]
    inside = torch.tensor([(p, y) in set(cells) for p, y in zip(ps, ys)])
    assert bool((terms.distance_p[on][inside] == 0).all()) and bool((terms.distance_y[on][inside] == 0).all())
    assert bool(((terms.distance_p[on] + terms.distance_y[on])[~inside] > 0).all())
    g = torch.Generator().manual_seed(0)
    for c11, c12 in torch.rand(5, 2, generator=g, dtype=torch.float64).tolist():
        f1 = c11 * terms.distance_p[on] + c12 * terms.distance_y[on]
        best = torch.tensor([min(c11 * abs(p - cp) + c12 * abs(y - cy) for cp, cy in cells) for p, y in zip(ps, ys)])
        assert torch.allclose(f1, best, atol=1e-12)
    # beyond the region (positions 9..11) is road, and a car in the region drives on through it
    t = build_tables(box)
    beyond = (t.states[:, 0] >= 9) & (t.states[:, 2] == 0)  # standing there: the raw next cell is itself
    assert bool(t.road_mask().all()) and bool((terms.off_road[beyond][:, 0, 0] == 0).all())
    assert bool((t.terminal_reward[t.states[:, 0] >= 9] == 0).all())
    moving = [s for s in t.goal_mask.nonzero().flatten().tolist() if state_of(box, s)[2] == 2]
    assert all(state_of(box, int(t.next_state[s, 0, 0]))[0] == state_of(box, s)[0] + 2 for s in moving)
    # a list of cells that is no rectangle: still 0 inside, and the fewest steps to one of its cells outside
    odd = dataclasses.replace(box, goal=((7, 0), (9, 2), (11, 1, 0)))
    terms = cost_terms(odd)
    got = list(zip(terms.distance_p[on].long().tolist(), terms.distance_y[on].long().tolist()))
    assert got == [brute_distance(odd.goal_cells(), p, y) for p, y in zip(ps, ys)]


REGION = ((3, 0), (3, 1), (1, 1, 0))
"""A tiny road's goal: both cells at position 3 at any speed, and one state behind the obstacle."""


def brute_leader_value(t, x, stages):
    """Under sigma = 0 (she keeps) the leader's best value from ``x`` over every sequence of its actions: its
    utility summed until the drive enters a goal state (q there, arrival), q at the end (0 off the goal)."""
    goal = {s for s in range(t.num_states) if state_of(t.config, s) in _goal_states(t.config)}
    gamma, q = t.config.gamma, t.config.terminal_reward
    if x in goal:
        return q
    best = -float("inf")
    for seq in itertools.product(range(6), repeat=stages):
        s, v = x, 0.0
        for k, a in enumerate(seq):
            s2 = int(t.next_state[s, a, 0])
            v += gamma ** k * float(t.leader_reward[s, a, 0])
            s = s2
            if s in goal:
                v += gamma ** (k + 1) * q
                break
        best = max(best, v)
    return best


def _goal_states(sc):
    """The goal's states written out by hand from ``REGION`` (not from the package)."""
    return {(3, 0, 0), (3, 0, 1), (3, 1, 0), (3, 1, 1), (1, 1, 0)}


def test_a_region_goals_dp_against_brute_force():
    t = build_tables(tiny(goal=REGION, leader_costs=ScenarioConfig().driver_types[2].costs))
    assert {state_of(t.config, s) for s in t.goal_mask.nonzero().flatten().tolist()} == _goal_states(t.config)
    sc = t.config
    fse = fse_dp(t.next_state, t.leader_reward, t.leader_reward, t.terminal_reward, sc.sigma, sc.lam, sc.gamma,
                 t.arrival_goal)
    for x in range(t.num_states):
        assert abs(float(fse.leader_value[0, x]) - brute_leader_value(t, x, sc.horizon)) < 1e-12, state_of(sc, x)
    # the team DP over two stages against every sequence of joint actions, vectorized
    g = t.driver_reward[0]
    V = team_value(t.next_state, g, t.terminal_reward, sc.gamma, 2, t.arrival_goal)
    goal, q = t.goal_mask, sc.terminal_reward
    pairs = torch.cartesian_prod(torch.arange(6), torch.arange(6))
    for x in range(t.num_states):
        if goal[x]:
            assert float(V[x]) == q
            continue
        best = -float("inf")
        for (a0, b0), (a1, b1) in itertools.product(pairs.tolist(), repeat=2):
            x1 = int(t.next_state[x, a0, b0])
            v = float(g[x, a0, b0])
            if goal[x1]:
                v += sc.gamma * q
            else:
                x2 = int(t.next_state[x1, a1, b1])
                v += sc.gamma * float(g[x1, a1, b1]) + sc.gamma ** 2 * (q if goal[x2] else 0.0)
            best = max(best, v)
        assert abs(float(V[x]) - best) < 1e-12
    n = steps_to_goal(t.next_state, t.goal_mask)
    assert bool((n[t.goal_mask] == 0).all()) and int(n[(0 * 2 + 0) * 2 + 0]) == 2  # [0, 0, 0]: two steps to p = 3


def test_her_answer_stops_at_every_goal_state():
    """Her DP against an announced policy (SPEC 4, sigma 1 and 0 stages) on the region goal, against a per-state
    loop that applies arrival at each goal state by hand."""
    sc = tiny(goal=REGION, sigma=(1, 0, 1))
    t = build_tables(sc)
    g = torch.Generator().manual_seed(3)
    policy = torch.softmax(torch.randn(sc.horizon, t.num_states, 6, generator=g, dtype=torch.float64), -1)
    V, _ = driver_best_response(t.next_state, t.driver_reward[1], t.terminal_reward, policy, sc.sigma, sc.lam,
                                sc.gamma, t.arrival_goal)
    goal = [state_of(sc, s) in _goal_states(sc) for s in range(t.num_states)]
    Vn = [float(v) for v in t.terminal_reward]
    for tau in reversed(range(sc.horizon)):
        now = []
        for s in range(t.num_states):
            B = t.driver_reward[1][s] + sc.gamma * torch.tensor(Vn, dtype=torch.float64)[t.next_state[s]]
            u = policy[tau, s]
            if sc.sigma[tau]:
                y = torch.softmax(sc.lam * (B.T @ u), 0)
                v = float(u @ B @ y - (y * torch.log(y)).sum() / sc.lam)
            else:
                v = float(u @ B[:, 0])
            now.append(sc.terminal_reward if goal[s] else v)
        assert torch.allclose(V[tau], torch.tensor(now, dtype=torch.float64), atol=1e-10)
        Vn = now
    terminal = build_tables(dataclasses.replace(sc, goal_reward="terminal"))
    assert terminal.arrival_goal is None and torch.equal(terminal.goal_mask, t.goal_mask)
