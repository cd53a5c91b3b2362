"""SPEC 20: lanes that exist over a stretch. A cell where its lane does not exist is not road, by SPEC 2's
off-road rule exactly as a cell past the road's edge: the same tables as a road that ends there, or as a
narrower road beside it."""
import dataclasses

import pytest
import torch

from torchstack.config import ScenarioConfig, load_config
from torchstack.game.safety import crash_moves, keep_viable, static_step
from torchstack.game.scenario import build_tables, cost_terms, state_index, state_of
from torchstack.game.traffic import stage_tables

TABLES = ("next_state", "leader_reward", "driver_reward", "terminal_reward", "goal_mask")


def scenario(**kw) -> ScenarioConfig:
    return dataclasses.replace(ScenarioConfig(), **kw).validate()


@pytest.mark.parametrize("crash_cost", ["paper", "distance"])
@pytest.mark.parametrize("lane_change", ["paper", "swept"])
def test_lanes_that_end_together_are_the_roads_end(crash_cost, lane_change):
    """Every lane ending at position 6 of 10: on positions 0..6 the tables, the traffic and the keep-viable sets
    are those of a road of 7 positions (the flat indices agree there), and no move leaves them."""
    common = dict(obstacles=((3, 0), (4, 1)), goal=(6, 0, 0), traffic=((1, 2, 1), (5, 1, 0)), crash_cost=crash_cost,
                  lane_change=lane_change)
    ended = build_tables(scenario(positions=10, lane_extents=((0, 6),) * 3, **common))
    short = build_tables(scenario(positions=7, **common))
    n = short.num_states
    assert int(ended.next_state[:n].max()) < n
    for f in TABLES:
        a, b = getattr(ended, f), getattr(short, f)
        assert torch.equal(a[..., :n, :, :] if a.dim() > 1 else a[:n], b), f
    assert not bool(ended.road_mask()[n:].any()) and bool(ended.road_mask()[:n].all())
    assert static_step(ended.config) == static_step(short.config)
    for k in range(4):
        assert torch.equal(stage_tables(ended.config, k).collide[:, :n], stage_tables(short.config, k).collide)
    assert torch.equal(crash_moves(ended.config)[:n], crash_moves(short.config))
    kv_e, kv_s = (keep_viable(t.config, t.next_state, arrival_goal=t.arrival_goal) for t in (ended, short))
    assert torch.equal(kv_e.viable[:, :n], kv_s.viable) and torch.equal(kv_e.allowed[:, :n], kv_s.allowed)


@pytest.mark.parametrize("crash_cost", ["paper", "distance"])
def test_a_lane_that_ends_is_the_side_edge_beyond_it(crash_cost):
    """The top lane of three exists on positions 0..4 only: from position 5 on, every state of the two lanes left
    moves and pays exactly as on a road of two lanes (a change to the left is clipped, and seen off the road)."""
    common = dict(positions=10, obstacles=((6, 0), (8, 1)), goal=(9, 0, 0), crash_cost=crash_cost)
    three = build_tables(scenario(lanes=3, lane_extents=((0, 9), (0, 9), (0, 4)), **common))
    two = build_tables(scenario(lanes=2, **common))
    c3, c2 = three.config, two.config
    for p in range(5, 10):
        for y in range(2):
            for v in range(3):
                x3, x2 = state_index(c3, (p, y, v)), state_index(c2, (p, y, v))
                moved = [state_of(c3, s) for s in three.next_state[x3].flatten().tolist()]
                assert moved == [state_of(c2, s) for s in two.next_state[x2].flatten().tolist()], (p, y, v)
                assert torch.equal(three.leader_reward[x3], two.leader_reward[x2])
                assert torch.equal(three.driver_reward[:, x3], two.driver_reward[:, x2])
    off = cost_terms(c3).off_road
    x = state_index(c3, (5, 1, 0))
    assert float(off[x, 3, 0]) == 1.0 and float(off[x, 0, 0]) == 0.0  # left into the missing cell [5, 2]: off the road


def test_an_exit_lane_is_entered_where_it_exists():
    """An exit lane (lane 2) on positions 4..7 of 12: a change into it before it begins is clipped back, one
    inside it is taken, driving past its end is capped at its last cell (as at the road's end), and a change into it
    after it has ended is clipped back; the cells where it does not exist pay c3 (off the road)."""
    sc = load_config(None, ["positions=12", "lane_extents=[[0,11],[0,11],[4,7]]", "obstacles=[[3,0]]",
                            "goal=[11,0,0]"]).scenario
    t = build_tables(sc)
    KEEP, ACCEL, LEFT, RIGHT = 0, 1, 3, 4

    def step(pyv, a, b=KEEP):
        return state_of(sc, int(t.next_state[state_index(sc, pyv), a, b]))
    assert step((2, 1, 1), LEFT) == (3, 1, 1)  # p' = 3: the exit lane has not begun
    assert step((3, 1, 1), LEFT) == (4, 2, 1)
    assert step((1, 0, 2), LEFT, LEFT) == (3, 1, 2)  # two lanes left: the second is not there yet
    assert step((6, 2, 2), KEEP) == (7, 2, 2)  # capped at its last cell
    assert step((7, 2, 1), ACCEL) == (7, 2, 2)
    assert step((7, 2, 2), RIGHT) == (9, 1, 2)
    assert step((6, 1, 2), LEFT) == (7, 2, 2)  # into it near its end: capped at its last cell
    assert step((8, 1, 1), LEFT) == (9, 1, 1)  # it ended behind the car
    terms = cost_terms(sc)
    x = state_index(sc, (7, 2, 1))
    assert float(terms.off_road[x, KEEP, KEEP]) == 1.0 and float(terms.off_road[x, RIGHT, KEEP]) == 0.0
    g = t.driver_reward[0][x]
    assert float(g[KEEP, KEEP]) <= -10.0  # f3 = c3 for the raw next cell [8, 2]
    assert not bool(t.road_mask()[state_index(sc, (2, 2, 0))]) and bool(t.road_mask()[state_index(sc, (5, 2, 0))])
    for x in t.road_mask().nonzero().flatten().tolist():  # no move from the road leaves it
        assert bool(t.road_mask()[t.next_state[x]].all()), state_of(sc, x)


def test_a_vehicle_leaves_the_road_where_its_lane_ends():
    sc = load_config(None, ["positions=12", "lane_extents=[[0,11],[0,11],[4,7]]", "goal=[11,0,0]",
                            "traffic=[[5,2,1],[2,0,1]]"]).scenario
    from torchstack.game.traffic import vehicles_at
    assert vehicles_at(sc, 2).tolist() == [[7, 2, 1], [4, 0, 1]]
    assert vehicles_at(sc, 3).tolist() == [[5, 0, 1]]  # past position 7 the exit's vehicle is gone
    assert static_step(sc) == 10  # the lane-0 vehicle leaves at step 10 (position 12)
