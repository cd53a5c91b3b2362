"""The keep-viable set of SPEC 19 (torchstack.game.safety), against a brute-force search over the leader's
action sequences with her keep at every step, on small roads: static under both lane-change rules, and
among traffic with a standing vehicle."""
import dataclasses
import functools

import pytest
import torch
from test_traffic import brute_collision

from torchstack.config import KEEP, ScenarioConfig
from torchstack.game.safety import (
    crash_cells,
    crash_moves,
    fewest_crashes,
    keep_viable,
    shield_mask,
    static_step,
    viable_fixed_point,
)
from torchstack.game.scenario import build_tables, state_index, state_of

DV = (0, 1, -1, 0, 0, 0)
DY = (0, 0, 0, 1, -1, 0)
STOP = 5
EXTRA = 4
"""Steps beyond K the brute force looks (from K on the road is static and stopping is safe: 1 would do)."""


def small(traffic=(), rule="paper", **kw):
    base = dict(positions=6, lanes=3, velocities=3, obstacles=((2, 1), (4, 0), (4, 2)), goal=(5, 1, 0), horizon=3,
                sigma=(1, 0, 1), traffic=traffic, lane_change=rule)
    base.update(kw)
    return dataclasses.replace(ScenarioConfig(), **base).validate()


TRAFFIC = dict(positions=6, lanes=2, velocities=3, obstacles=((3, 0),), goal=(5, 0, 0),
               traffic=((0, 1, 2), (4, 1, 0), (1, 0, 1)))
"""A fast car behind in lane 1, a standing one ahead of it, a slow one in lane 0 behind an obstacle."""


class Brute:
    """SPEC 19's definitions written out for single moves: a move crashes where it ends in an obstacle cell
    (the package's next state, SPEC 2), its raw next state is off the road (SPEC 3: the lane unclipped, and
    with ``past_end`` the position uncapped) or it meets a vehicle (test_traffic's brute_collision)."""

    def __init__(self, sc, past_end=True, arrival=True):
        self.sc, self.past_end = sc, past_end
        self.tables = build_tables(sc)
        self.ns = self.tables.next_state.tolist()
        self.S = self.tables.num_states
        self.obstacles = set(map(tuple, sc.obstacles))
        self.goal = state_index(sc, sc.goal) if arrival else None
        self.K = static_step(sc)

    def in_crash_cell(self, x, k):
        p, y, _ = state_of(self.sc, x)
        cars = {(q + k * v, yj) for q, yj, v in self.sc.traffic if q + k * v < self.sc.positions}
        return (p, y) in self.obstacles or (p, y) in cars

    def crash(self, x, a, b, k):
        p, y, v = state_of(self.sc, x)
        if (p, y) in self.obstacles:
            return False  # crashed already: the car does not move
        if state_of(self.sc, self.ns[x][a][b])[:2] in self.obstacles:
            return True
        if a != STOP and b != STOP:
            v2 = min(max(v + DV[a] + DV[b], 0), self.sc.velocities - 1)
            dy = DY[a] + DY[b]
            if self.sc.lane_change == "swept":
                dy = max(-v2, min(v2, dy))
            if not 0 <= y + dy < self.sc.lanes or (self.past_end and p + v2 >= self.sc.positions):
                return True
        return bool(self.sc.traffic) and brute_collision(self.sc, (p, y, v), a, b, k)

    @functools.lru_cache(maxsize=None)
    def moves_from(self, x, k):
        """The keep moves from x at step k that do not crash: ``[(a, next)]``."""
        return [(a, self.ns[x][a][KEEP]) for a in range(6) if not self.crash(x, a, KEEP, k)]

    def survives(self, x, k, last):
        """Some leader action sequence from x at step k, her keep at every step, avoids every crash until
        step ``last`` (a depth-first search over the sequences; the goal ends the drive)."""
        if self.in_crash_cell(x, k):
            return False
        if k == last or x == self.goal:
            return True
        return any(self.survives(nxt, k + 1, last) for _, nxt in self.moves_from(x, k))

    def viable(self, k):
        last = max(self.K, k) + EXTRA
        return torch.tensor([self.survives(x, k, last) for x in range(self.S)])

    def keep_safe(self, k):
        last = max(self.K, k) + EXTRA
        out = torch.zeros(self.S, 6, dtype=torch.bool)
        for x in range(self.S):
            if x == self.goal:
                out[x] = True
                continue
            for a, nxt in self.moves_from(x, k):
                out[x, a] = self.survives(nxt, k + 1, last)
        return out

    def fallback(self, k):
        counts = torch.tensor([[sum(self.crash(x, a, b,
                                               k) for b in range(6)) for a in range(6)] for x in range(self.S)])
        return counts == counts.min(-1, keepdim=True).values


def check(sc, steps, past_end=True):
    """The package's sets at ``steps`` against the brute force; returns (the brute viable sets, the brute A_safe)."""
    brute = Brute(sc, past_end)
    goal = None if brute.goal is None else brute.tables.goal_mask
    kv = keep_viable(sc, brute.tables.next_state, past_end=past_end, arrival_goal=goal)
    assert kv.static_step == brute.K
    out = []
    for k in steps:
        row = kv.row(k)
        crash = torch.tensor([[[brute.crash(x, a, b, k) for b in range(6)] for a in range(6)] for x in range(brute.S)])
        assert torch.equal(kv.crash[row], crash), k
        assert torch.equal(kv.free[row], torch.tensor([not brute.in_crash_cell(x, k) for x in range(brute.S)])), k
        V, safe = brute.viable(k), brute.keep_safe(k)
        assert torch.equal(kv.viable[row], V), (k, [state_of(sc, x) for x in (kv.viable[row] != V).nonzero().flatten()])
        assert torch.equal(kv.keep_safe[row], safe), k
        want = torch.where(safe.any(-1, keepdim=True), safe, brute.fallback(k))
        assert torch.equal(kv.allowed[row], want), k
        assert bool(kv.allowed[row].any(-1).all())
        out.append((V, safe))
    return kv, out


@pytest.mark.parametrize("rule", ["paper", "swept"])
@pytest.mark.parametrize("past_end", [True, False])
def test_the_static_keep_viable_set_is_the_brute_force_one(rule, past_end):
    """A static road (6 positions, 3 lanes, 3 speeds, 3 obstacles): V, A_safe, the fallback and the crash
    table are the brute force's; stopping is always keep-safe there, so V is every free state, and A_safe
    excludes the actions after which her keep drives into an obstacle (or, under the swept rule, sweeps
    one) or off the road."""
    sc = small(rule=rule)
    kv, [(V, safe)] = check(sc, [0], past_end)
    free = kv.free[0]
    assert torch.equal(V, free) and bool(safe[free, STOP].all())
    into = torch.tensor([state_of(sc, int(n))[:2] in {(2, 1), (4, 0), (4, 2)}
                         for n in build_tables(sc).next_state[:, :, KEEP].flatten()]).view(-1, 6)
    assert bool((into & free[:, None] & ~safe).any()) and not bool((into & safe).any())
    # the lane edge: right in lane 0 is never keep-safe while moving (standing, the swept rule changes no lane)
    lane0 = torch.tensor([state_of(sc, x)[1] == 0 and state_of(sc, x)[2] > 0 for x in range(kv.free.shape[1])])
    assert not bool(safe[lane0 & free, 4].any())


def test_the_swept_rule_forbids_more_than_the_grid_rule():
    """Under the swept rule a lane change past an obstacle's cell crashes (SPEC 15): from [1, 0, 2] (obstacle
    [2, 1] ahead in the next lane) left with her keep is safe under the paper's rule, not under the swept one."""
    x = state_index(small(), (1, 0, 2))
    grid, swept = keep_viable(small()).keep_safe[0], keep_viable(small(rule="swept")).keep_safe[0]
    assert bool(grid[x, 3]) and not bool(swept[x, 3])
    # (not a subset: standing, the swept rule changes no lane, so right in lane 0 stays on the road there)
    x0 = state_index(small(), (0, 0, 0))
    assert not bool(grid[x0, 4]) and bool(swept[x0, 4])


@pytest.mark.parametrize("rule", ["paper", "swept"])
def test_the_keep_viable_sets_among_traffic_are_the_brute_force_ones(rule):
    """Among traffic (a fast car from behind, a standing car, a slow one), at every episode step up to K and
    beyond it: V_k, A_safe at step k, the fallback and the crash tables are the brute force's, and some free
    states are not viable (a car from behind that she cannot leave the lane for): the sets are not trivial."""
    sc = small(rule=rule, **TRAFFIC)
    K = static_step(sc)
    assert K == 5  # (0, 1, 2) leaves the road at step 3, (1, 0, 1) at step 5
    kv, rows = check(sc, range(K + 2))
    not_viable = sum(int((kv.free[kv.row(k)] & ~V).sum()) for k, (V, _) in enumerate(rows))
    assert not_viable > 0
    assert kv.allowed.shape == (K + 1, kv.free.shape[1], 6)


def test_a_plan_sees_the_mask_of_step_k_plus_tau():
    sc = small(**TRAFFIC)
    kv = keep_viable(sc)
    plan = kv.plan(1, 4)
    assert plan.shape == (4, kv.free.shape[1], 6)
    for tau in range(4):
        assert torch.equal(plan[tau], kv.allowed[min(1 + tau, kv.static_step)])
    assert torch.equal(kv.at(50), kv.allowed[-1])


def test_the_arrival_goal_is_viable_and_allows_everything():
    """Under arrival the drive ends at the goal: a car that will drive through the goal cell later does not
    make arriving there unsafe. Here a car in the goal's lane reaches its cell at step 4 (an obstacle beside
    it, so a car standing there cannot leave its way): the goal is viable at
    every other step (at step 4 it is the car's cell), and the shield allows every action there."""
    sc = small(positions=6, lanes=2, velocities=3, obstacles=((5, 1),), goal=(5, 0, 0), traffic=((1, 0, 1),))
    goal = state_index(sc, sc.goal)
    with_goal = keep_viable(sc, arrival_goal=build_tables(sc).goal_mask)
    assert with_goal.viable[:, goal].tolist() == [True, True, True, True, False, True]
    assert torch.equal(with_goal.viable[:, goal], with_goal.free[:, goal]) and bool(with_goal.allowed[:, goal].all())
    plain = keep_viable(sc)
    assert plain.viable[:4, goal].tolist() == [False] * 4  # without the arrival rule the car drives into her there


def test_the_building_blocks():
    """The fixed point on a hand-made chain, the fallback's count, and the shield's choice between them."""
    # states 0 -> 1 -> 2 -> 3 (3 is a crash cell), 4 stays put: action 0 moves on, action 1 stays
    next_keep = torch.tensor([[1, 0], [2, 1], [3, 3], [3, 3], [4, 4]])
    safe_keep = torch.tensor([[True, True], [True, True], [True, False], [False, False], [True, True]])
    free = torch.tensor([True, True, True, False, True])
    V = viable_fixed_point(next_keep, safe_keep, free)
    assert V.tolist() == [True, True, False, False, True]
    crash = torch.zeros(2, 3, 4, dtype=torch.bool)
    crash[0, 0, :3] = True
    crash[0, 1, :1] = True
    crash[0, 2, :1] = True
    assert fewest_crashes(crash).tolist() == [[False, True, True], [True, True, True]]
    safe = torch.tensor([[False, False, False], [False, True, False]])
    assert shield_mask(safe, crash).tolist() == [[False, True, True], [False, True, False]]


def test_crash_cells_and_moves_of_the_paper_road():
    """On the paper's road: C is the 9 obstacle states; at [7, 0, 2] (SPEC 19's highway-env case: announced
    left, her keep drove into the obstacle at [8, 1], 4 of her 6 answers crash under the swept rule) left
    with her keep crashes under the swept rule only; after stop none of her answers crashes."""
    for rule in ("paper", "swept"):
        sc = dataclasses.replace(ScenarioConfig(), lane_change=rule).validate()
        assert int(crash_cells(sc).sum()) == 9
        c = crash_moves(sc)
        x = state_index(sc, (7, 0, 2))
        assert bool(c[x, 3, KEEP]) == (rule == "swept") and not bool(c[x, STOP].any())
        if rule == "swept":
            assert int(c[x, 3].sum()) == 4
