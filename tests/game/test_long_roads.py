"""Roads longer than the horizon (SPEC 14, issue 26): costs under which no crash is cheaper than driving
on, a step limit that follows the road, and the planner's value beyond its horizon."""
import dataclasses
import itertools

import pytest
import torch

from torchstack.config import Config, ConfigError, PlanConfig, ScenarioConfig, load_config, step_limit
from torchstack.drive.online.information import unsafe_outcomes
from torchstack.drive.planning.drives import run_episode
from torchstack.drive.planning.plans import make_plan
from torchstack.game.horizon import steps_to_goal, steps_value, team_value
from torchstack.game.scenario import build_tables, state_index


def road(P: int, crash_cost: str) -> ScenarioConfig:
    """The paper's road lengthened to P positions, its three obstacles repeated every 10 positions."""
    obstacles = tuple((p + 10 * k, y) for k in range((P + 9) // 10) for p, y in ((3, 0), (4, 1), (8, 1))
                      if p + 10 * k < P - 1)
    return dataclasses.replace(ScenarioConfig(), positions=P, goal=(P - 1, 0, 0), obstacles=obstacles,
                               crash_cost=crash_cost)


def cheapest_future_violations(tables) -> int:
    """States (free, not the goal) x type where the best joint future that crashes or leaves the road now
    is at least as good as the best one that drives on, under her own utility (a long team DP)."""
    unsafe = unsafe_outcomes(tables)
    free = ~tables.obstacle_mask()
    free &= ~tables.goal_mask
    bad = 0
    for g in tables.driver_reward:
        V = team_value(tables.next_state, g, tables.terminal_reward, tables.config.gamma, 200, tables.arrival_goal)
        Q = g + tables.config.gamma * V[tables.next_state]
        safe_best = torch.where(unsafe, -torch.inf, Q).flatten(1).amax(1)
        unsafe_best = torch.where(unsafe, Q, -torch.inf).flatten(1).amax(1)
        bad += int((free & (unsafe_best >= safe_best)).sum())
    return bad


@pytest.mark.parametrize("P", [10, 20, 50, 100, 200])
def test_no_crash_and_no_edge_is_ever_her_cheapest_future(P):
    """SPEC 14, cause 1: with the default costs (the distance term paid off the road and in a crash),
    on roads of 10 to 200 positions, at every state every type's best future drives on."""
    assert cheapest_future_violations(build_tables(road(P, "distance"))) == 0


def test_under_the_papers_costs_a_crash_or_the_edge_is_cheapest_somewhere():
    """The property above is not vacuous: SPEC 3's costs fail it, on the paper's road already (type 3 at
    p = 0 presses against the edge) and at more states the longer the road."""
    few, many = (cheapest_future_violations(build_tables(road(P, "paper"))) for P in (10, 50))
    assert 0 < few < many


def test_the_paper_preset_keeps_the_papers_tables(reference):
    """configs/paper.toml keeps SPEC 3's costs exactly; the default rule changes only what a state off the
    road or in a crash pays."""
    paper = build_tables(load_config("configs/paper.toml").scenario)
    assert torch.equal(paper.next_state, torch.from_numpy(reference["next_state"]).long())
    assert torch.allclose(paper.driver_reward, torch.from_numpy(reference["driver_reward"]), atol=1e-12, rtol=0)
    assert torch.allclose(paper.leader_reward, torch.from_numpy(reference["leader_reward"]), atol=1e-12, rtol=0)
    default = build_tables()
    assert torch.equal(default.next_state, paper.next_state)
    unsafe = unsafe_outcomes(paper) | paper.obstacle_mask()[:, None, None]
    same = ~unsafe
    assert torch.equal(default.driver_reward[:, same], paper.driver_reward[:, same])
    assert (default.driver_reward[:, unsafe] <= paper.driver_reward[:, unsafe]).all()  # never cheaper
    assert (default.driver_reward[:, unsafe] < paper.driver_reward[:, unsafe]).any()


def test_crash_cost_is_validated_and_old_files_keep_the_papers_rule():
    with pytest.raises(ConfigError, match="crash_cost"):
        load_config(None, ["crash_cost=gentle"])
    from torchstack.config import config_from_json_dict
    d = Config().to_dict()
    del d["crash_cost"], d["plan"]["terminal_value"]  # a checkpoint or tree file written before the keys existed
    old = config_from_json_dict(d)
    assert old.scenario.crash_cost == "paper" and old.plan.terminal_value == "none"
    assert config_from_json_dict(Config().to_dict()) == Config()


def test_the_step_limit_follows_the_road():
    assert Config().step_limit == 15  # the paper's road
    assert step_limit(PlanConfig(), road(60, "distance")) == 90
    assert step_limit(PlanConfig(max_steps=7), road(60, "distance")) == 7
    with pytest.raises(ConfigError, match="plan.max_steps"):
        load_config(None, ["plan.max_steps=-1"])
    with pytest.raises(ConfigError, match="plan.terminal_value"):
        load_config(None, ["plan.terminal_value=magic"])


def test_team_value_is_the_best_joint_play_by_brute_force():
    """V_k(x) = max over the k-step joint action sequences of the discounted utility (+ gamma^k q), on a
    short road, for k = 1, 2, 3 and every state."""
    t = build_tables(dataclasses.replace(road(6, "distance"), goal_reward="terminal"))
    g, ns, q, gamma = t.driver_reward[2], t.next_state, t.terminal_reward, 0.7
    pairs = list(itertools.product(range(6), range(6)))
    for k in (1, 2, 3):
        V = team_value(ns, g, q, gamma, k)
        for x in range(0, t.num_states, 7 if k < 3 else 25):  # 36^3 sequences a state at k = 3
            best = -float("inf")
            for seq in itertools.product(pairs, repeat=k):
                s, total = x, 0.0
                for i, (a, b) in enumerate(seq):
                    total += gamma ** i * float(g[s, a, b])
                    s = int(ns[s, a, b])
                best = max(best, total + gamma ** k * float(q[s]))
            assert float(V[x]) == pytest.approx(best, abs=1e-9)


def test_steps_to_goal_is_the_shortest_path():
    t = build_tables(road(20, "distance"))
    n = steps_to_goal(t.next_state, t.goal_mask)
    assert n[t.goal_mask].tolist() == [0]
    for x in range(t.num_states):  # one step less than the best successor, or unreachable
        succ = n[t.next_state[x].flatten()]
        succ = succ[succ >= 0]
        if not t.goal_mask[x]:
            assert int(n[x]) == (int(succ.min()) + 1 if succ.numel() else -1)
    v = steps_value(t.next_state, t.terminal_reward, 0.7, t.goal_mask)
    assert v[t.goal_mask].tolist() == [5.0] and float(v.min()) >= 0


def test_a_weak_distance_term_needs_the_value_beyond_the_horizon():
    """SPEC 14, cause 3: a driver whose c11 does not grow with the road (scaled by 9 / (P - 1)) gets a
    T-stage plan that does not bring her to the goal from the far end; with the team value it does
    (on this road: type 5 from 247 of 324 starts without, 324 with; experiments/long_road_study.py)."""
    P = 40
    sc = road(P, "distance")
    weak = tuple(dataclasses.replace(d, c1=(d.c1[0] * 9 / (P - 1), d.c1[1])) for d in sc.driver_types)
    t = build_tables(dataclasses.replace(sc, driver_types=weak))
    k, start = 4, state_index(t.config, (0, 0, 0))  # type 5 (careful), from the start of the road
    limit = step_limit(PlanConfig(), t.config)
    short = run_episode(t, make_plan(t, t.driver_reward[k], k), k, start, limit)
    long = run_episode(t, make_plan(t, t.driver_reward[k], k, terminal="team"), k, start, limit)
    assert not short.reached and long.reached and not long.crashed


def test_a_drive_into_an_obstacle_is_crashed():
    t = build_tables()
    x = state_index(t.config, (2, 0, 1))  # obstacle at [3, 0] ahead
    plan = make_plan(t, None, 0)  # driver-only: the planner keeps; type 1 drives
    ep = run_episode(t, plan, 0, x, 3)
    assert ep.crashed == any(s in t.crash_states for s in ep.states)
    forced = run_episode(t, plan, 0, x, 2, force=[{"step": 0, "action": 0}])
    assert forced.states[1] in t.crash_states and forced.crashed


def test_the_shipped_long_roads_are_the_paper_road_repeated():
    """configs/long_road.toml and experiments/configs/long{40,100}.toml (docs/results.md's long roads): the
    paper's three obstacles in every block of 10 positions, the goal at the far end, the step limit 1.5 P."""
    from torchstack.config import load_config
    for path, P in (("configs/long_road.toml", 60), ("experiments/configs/long40.toml", 40),
                    ("experiments/configs/long100.toml", 100)):
        c = load_config(path)
        assert c.scenario.positions == P and tuple(c.scenario.goal) == (P - 1, 0, 0) and c.step_limit == 3 * P // 2
        assert sorted(map(tuple, c.scenario.obstacles)) == sorted((10 * b + p, y) for b in range(P // 10)
                                                                   for p, y in ((3, 0), (4, 1), (8, 1)))
