"""The game in highway-env (SPEC 15, issue 27): the road a scenario makes there, the combined action,
the abstraction against the game's prediction, highway-env's collisions, and the swept lane-change rule."""
import dataclasses

import pytest
import torch

from torchstack.config import ScenarioConfig, load_config
from torchstack.drive.planning.drives import run_episode
from torchstack.drive.planning.plans import make_plan
from torchstack.drive.planning.starts import PAPER_STARTS
from torchstack.game.layouts import Road
from torchstack.game.scenario import all_states, build_tables, move, state_index, state_of
from torchstack.game.swept import combined_targets
from torchstack.game.traffic import collisions

hw = pytest.importorskip("torchstack.drive.envs.highway",
                         reason="highway-env is an optional extra: pip install -e '.[highway]'")
gymnasium = pytest.importorskip("gymnasium")


def make(config, start, max_steps=15, **kw):
    return gymnasium.make(hw.HIGHWAY_ID, config=config, start=start, max_steps=max_steps, **kw)


def test_the_road_obstacles_and_cars_are_the_scenarios():
    """Lanes, cell-centre obstacles, the cars at their cells and speeds, the ego at its start; game lane y is
    highway-env's lane lanes - 1 - y; the abstraction reads it all back."""
    cfg = load_config(None, ["positions=20", "obstacles=[[4,1],[9,0]]", "traffic=[[10,0,1],[11,1,0],[0,2,2]]",
                             "goal=[19,0,0]"])
    env = make(cfg, (2, 1, 1))
    env.reset(seed=0)
    u = env.unwrapped
    c = cfg.highway.cell_m
    assert len(u.road.network.graph["0"]["1"]) == cfg.scenario.lanes
    obstacles = sorted((o.position[0], o.position[1]) for o in u.road.objects if isinstance(o, hw.Obstacle))
    assert obstacles == sorted(((p + 0.5) * c, (2 - y) * hw.LANE_WIDTH) for p, y in cfg.scenario.obstacles)
    ego = u.vehicle
    assert tuple(ego.position) == ((2 + 0.5) * c, 1 * hw.LANE_WIDTH) and ego.speed == c
    cars = sorted((v.position[0], v.position[1], v.speed) for v in u.road.vehicles if v is not ego)
    assert cars == sorted(((p + 0.5) * c, (2 - y) * hw.LANE_WIDTH, v * c) for p, y, v in cfg.scenario.traffic)
    state, traffic = u.abstract()
    assert state == (2, 1, 1) and sorted(traffic) == sorted(cfg.scenario.traffic)
    env.step((0, 0))  # a step: every car drove v cells
    assert sorted(u.abstract()[1]) == sorted((p + v, y, v) for p, y, v in cfg.scenario.traffic)


@pytest.mark.parametrize("rule", ["paper", "swept"])
def test_the_combined_action_targets_the_lane_and_speed_of_spec_2(rule):
    """combined_targets equals SPEC 2's steps 2-3 (the game's move before obstacles) for every state and action
    pair: under the swept rule exactly, under the paper rule wherever the car moves at least one cell per
    lane it changes (a car cannot drive sideways standing still, or cross two lanes at 5 m/s)."""
    sc = dataclasses.replace(ScenarioConfig(), obstacles=(), lane_change=rule)
    states = all_states(sc)
    _, y2, v2 = move(sc, states, raw=False, jumps=False)
    for s in range(len(states)):
        _, y, v = states[s].tolist()
        for a in range(6):
            for b in range(6):
                got = combined_targets(sc, y, v, a, b)
                want = (int(y2[s, a, b]), int(v2[s, a, b]))
                if rule == "swept" or abs(want[0] - y) <= want[1]:
                    assert got == want, (states[s].tolist(), a, b)


def test_on_an_empty_road_every_types_drive_is_the_games_cell_for_cell():
    """No obstacles, no cars: the oracle's drive of each type from her start in highway-env visits the
    game's states (under the swept rule) step for step, with no mismatch; and seeding gives it twice."""
    from torchstack.drive.planning import PlanAssistant, Plans, drive, planner_of
    from torchstack.worlds.highway import HighwayWorld
    cfg = load_config(None, ["obstacles=[]", "positions=14", "goal=[13,0,0]"])
    ha = HighwayWorld(cfg)
    for k in range(5):
        planner = planner_of("oracle", ha.tables, k)
        g = planner.utility
        start = state_index(cfg.scenario, PAPER_STARTS[k])
        assistant = PlanAssistant(Plans.of(planner, k, ha, cfg))
        ep = drive(ha, assistant, k, start, seed=k, max_steps=cfg.step_limit)
        allowed = Road(ha.tables).shield(0)  # the default plan.shield: keep
        ref = run_episode(ha.tables, make_plan(ha.tables, g, k, terminal=cfg.plan.terminal_value, allowed=allowed), k,
                          start, cfg.step_limit)
        assert ep.states == ref.states and ep.driver_actions == ref.driver_actions, k
        assert ep.reached and not ep.crashed and not any(ep.mismatch)
        again = drive(ha, assistant, k, start, seed=k, max_steps=cfg.step_limit)
        assert again.states == ep.states and again.rewards == ep.rewards


def test_a_model_that_learns_her_engagement_plans_with_its_s_t_in_highway_env():
    """A residual model with learned engagement (SPEC 17) drives in highway-env (no cars, the swept rule's own
    road) as the game drives with the plan made under its s_t, step for step; that plan is not the one the
    scenario's sigma gives, so a planner that dropped s_t would drive otherwise or plan otherwise."""
    from torchstack.drive.planning import PlanAssistant, Plans, drive, planner_of
    from torchstack.learn.engagement import Engaged
    from torchstack.learn.features import true_coefficients
    from torchstack.learn.models import driver_model
    from torchstack.worlds.highway import HighwayWorld
    cfg = load_config(None, ["obstacles=[]", "positions=14", "goal=[13,0,0]", "train.engagement=learned"])
    ha = HighwayWorld(cfg)
    model = driver_model("residual", ha.tables, cfg.train)
    k = 2
    params = Engaged((true_coefficients(ha.tables)[k], torch.zeros_like(ha.tables.leader_reward)),
                     torch.tensor([0.4, -2.0, 1.0, -1.5, 0.2], dtype=torch.float64))
    planner = planner_of("adapted", ha.tables, k, model, params)
    assert planner.sigma == model.sigma(params) and all(0 < s < 1 for s in planner.sigma)
    plan = make_plan(ha.tables, planner.utility, k, terminal=cfg.plan.terminal_value, sigma=planner.sigma)
    plain = make_plan(ha.tables, planner.utility, k, terminal=cfg.plan.terminal_value)
    assert not torch.equal(plan.leader_policy, plain.leader_policy)
    start = state_index(cfg.scenario, PAPER_STARTS[k])
    ep = drive(ha, PlanAssistant(Plans.of(planner, k, ha, cfg)), k, start, seed=0, max_steps=cfg.step_limit)
    ref = run_episode(ha.tables, plan, k, start, cfg.step_limit)
    assert ep.states == ref.states and ep.leader_actions == ref.leader_actions and not any(ep.mismatch)


def test_online_learning_in_highway_env_is_the_games_online_drive_where_the_abstraction_holds():
    """On the paper's road (no cars) under the swept rule, two drives in a row of an online assistant in
    highway-env (its turn, her answer, highway-env's step, her row and the adaptation) are the game's online
    drives on the same tables step for step: the same states, announcements, answers and coefficients, no
    mismatch, her rows kept; among cars it is refused in one line."""
    from torchstack.config import AdaptConfig, OnlineConfig
    from torchstack.drive.online.assistant import OnlineAssistant
    from torchstack.learn.features import true_coefficients
    from torchstack.learn.models import driver_model
    from torchstack.worlds.highway import HighwayWorld
    cfg = load_config(None)
    ha = HighwayWorld(cfg)
    model = driver_model("residual", ha.tables)
    meta = (true_coefficients(ha.tables)[0], torch.zeros_like(ha.tables.leader_reward))
    make_a = lambda: OnlineAssistant(ha.tables, model, meta, OnlineConfig(), AdaptConfig(), cfg.plan)  # noqa: E731
    a, b = make_a(), make_a()
    ga, gb = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
    k = 2
    for start in ((0, 1, 0), (2, 0, 1)):
        ep = a.drive(k, state_index(cfg.scenario, start), ga, world=ha)
        ref = b.drive(k, state_index(cfg.scenario, start), gb)
        assert ep.states == ref.states and ep.leader_actions == ref.leader_actions, start
        assert ep.driver_actions == ref.driver_actions and ep.coefficients == ref.coefficients
        assert ep.rewards == pytest.approx(ref.rewards) and ep.reached == ref.reached
        assert not any(ep.mismatch) and len(ep.mismatch) == ep.steps and ep.seconds > 0
    assert a.drives == 2 and len(a.rows) == len(b.rows) > 0


@pytest.mark.slow  # five online drives in highway-env among cars (about 25 s)
def test_online_learning_among_highway_envs_cars_is_the_games_online_drive_among_traffic():
    """Among cars at constant speed (where the abstraction holds), two online drives in highway-env, each step
    planned and learned on that step's abstraction of the cars (an ObservedRoad), are the game's online drives
    among the scenario's traffic step for step: the same states and actions, no mismatch, and the coefficients
    within the adaptation's stopping tolerance (the cars' order differs, so sums differ in the last bits). No car
    meets an obstacle: highway-env's cars brake behind one, which the game's constant speed does not predict, and
    the shield (the default) looks ahead to the road's end, so it would see the difference that a plan does not."""
    from torchstack.config import AdaptConfig, OnlineConfig
    from torchstack.drive.envs.highway import highway_config
    from torchstack.drive.online.assistant import OnlineAssistant
    from torchstack.game.layouts import ObservedRoad
    from torchstack.learn.features import true_coefficients
    from torchstack.learn.models import driver_model
    from torchstack.worlds.highway import HighwayWorld
    cfg = load_config(None, ["traffic=[[4,0,1],[0,2,1],[9,1,0]]"])
    ha = HighwayWorld(cfg)
    assert not ha.static and isinstance(ha.road, ObservedRoad) and cfg.plan.shield == "keep"
    grid = build_tables(highway_config(cfg).scenario)  # the same road under the same rule, its traffic in the game
    meta = (true_coefficients(ha.tables)[0], torch.zeros_like(ha.tables.leader_reward))
    a = OnlineAssistant(ha.tables, driver_model("residual", ha.tables), meta, OnlineConfig(), AdaptConfig(), cfg.plan,
                        road=ha.road)
    b = OnlineAssistant(grid, driver_model("residual", grid), meta, OnlineConfig(), AdaptConfig(), cfg.plan)
    ga, gb = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
    for start in ((0, 1, 0), (2, 0, 1)):
        ep = a.drive(2, state_index(cfg.scenario, start), ga, world=ha)
        ref = b.drive(2, state_index(cfg.scenario, start), gb)
        assert ep.states == ref.states and ep.leader_actions == ref.leader_actions, start
        assert ep.driver_actions == ref.driver_actions and ep.crashed == ref.crashed and not any(ep.mismatch)
        assert torch.tensor(ep.coefficients) == pytest.approx(torch.tensor(ref.coefficients), abs=1e-5)
        assert ep.rewards == pytest.approx(ref.rewards)  # her utility among the cars, as the game's drive has it
        assert ep.states[-1] != ep.states[0]  # she moved among the cars
    assert len(a.rows) == len(b.rows) > 0 and a.road.observations >= len(a.rows)  # a plan per step, on its own cars
    k, first = 3, a.road.observations  # type 4 passes near the cars: her reward is her utility among those observed
    ep = a.drive(k, state_index(cfg.scenario, (0, 1, 0)), ga, world=ha)
    q = ha.tables.arrival_reward
    hers = [float(a.road.her_utility(k, first + i)[0][x, u, v]) + q * (i == ep.steps - 1 and ep.reached)
            for i, (x, u, v) in enumerate(zip(ep.states, ep.leader_actions, ep.driver_actions))]
    static = [float(ha.tables.driver_reward[k][x, u, v]) for x, u, v in zip(ep.states, ep.leader_actions,
                                                                            ep.driver_actions)]
    assert ep.rewards == pytest.approx(hers) and sum(hers) < sum(static) - 0.1


def test_a_collision_in_highway_env_is_crashed_where_the_game_says():
    """Straight into an obstacle at speed 2: highway-env's own collision check ends the drive crashed at the
    step the game enters the obstacle cell; a car parked ahead likewise."""
    for extra in (["obstacles=[[6,1]]"], ["obstacles=[]", "traffic=[[6,1,0]]"]):
        cfg = load_config(None, ["positions=12", "goal=[11,0,0]", *extra])
        tables = build_tables(dataclasses.replace(cfg.scenario, traffic=()))
        env = make(cfg, (0, 1, 2))
        env.reset(seed=0)
        x, crashed_at = state_index(cfg.scenario, (0, 1, 2)), None
        for step in range(5):
            _, _, terminated, _, info = env.step((0, 0))
            if info["crashed"]:
                crashed_at = step
                break
            x = int(tables.next_state[x, 0, 0])
        assert crashed_at == 2 and terminated, extra  # cells 2, 4, then into 6


def test_the_papers_diagonal_pass_crashes_in_highway_env_and_the_swept_rule_says_so():
    """From [2, 1, 2] between [3, 0] and [4, 1] to [4, 0, 2] (keep, right): SPEC 2 lets it through; highway-env
    crashes; under lane_change = "swept" the game meets [3, 0] (and plans around it)."""
    cfg = load_config(None, [])
    env = make(cfg, (2, 1, 2))
    env.reset(seed=0)
    _, _, _, _, info = env.step((0, 4))
    assert info["crashed"]
    paper = build_tables(cfg.scenario)
    swept = build_tables(dataclasses.replace(cfg.scenario, lane_change="swept"))
    x = state_index(cfg.scenario, (2, 1, 2))
    assert state_of(cfg.scenario, int(paper.next_state[x, 0, 4])) == (4, 0, 2)
    assert state_of(cfg.scenario, int(swept.next_state[x, 0, 4])) == (3, 0, 0)


@pytest.mark.parametrize("what", ["obstacle", "parked car"])
def test_a_lane_change_from_a_stop_before_an_obstacle_crashes_in_highway_env_and_the_swept_rule_says_so(what):
    """SPEC 19's gap: from [7, 1, 2] stop (highway-env's car stops 1 m past its cell's centre), then right and
    accelerate (either player doing either) next to an obstacle, or a parked car, at [8, 1]: highway-env crashes
    in that step, and under lane_change = "swept" the game goes into [8, 1] (the old rule said [8, 0, 1])."""
    cfg = load_config(None, [])  # the paper's road: obstacles [3, 0], [4, 1], [8, 1]
    if what == "parked car":
        cfg = dataclasses.replace(cfg, scenario=dataclasses.replace(cfg.scenario, obstacles=((3, 0), (4, 1)),
                                                                    traffic=((8, 1, 0),)))
    sc = dataclasses.replace(cfg.scenario, lane_change="swept")
    tables = build_tables(dataclasses.replace(sc, traffic=()))
    x = state_index(sc, (7, 1, 2))
    stopped = int(tables.next_state[x, 5, 0])
    assert state_of(sc, stopped) == (7, 1, 0)
    for pair in ((4, 1), (1, 4)):
        env = make(cfg, (7, 1, 2))
        env.reset(seed=0)
        _, _, _, _, info = env.step((5, 0))
        assert not info["crashed"] and info["state"] == (7, 1, 0)
        _, _, terminated, _, info = env.step(pair)
        assert info["crashed"] and terminated, pair
        if what == "obstacle":
            assert state_of(sc, int(tables.next_state[stopped, pair[0], pair[1]])) == (8, 1, 0), pair
        else:
            assert bool(collisions(sc, 1)[stopped, pair[0], pair[1]]), pair
    # the paper's rule (SPEC 2) is unchanged: it drives on to [8, 0, 1]
    paper = build_tables(dataclasses.replace(sc, lane_change="paper", traffic=()))
    assert state_of(sc, int(paper.next_state[stopped, 4, 1])) == (8, 0, 1)


@pytest.mark.parametrize("rule", ["swept", "swept_own"])
def test_the_swept_rule_is_spec_15s_by_brute_force(rule):
    """Every (x, a, b) of a road with obstacles: under swept a lane change meets the nearest obstacle among
    the target lane's and crossed lanes' cells p <= q <= p' and its own lane's p < q < p' (from standstill,
    v = 0, p < q <= p': SPEC 19's gap), and changes at most one lane per cell it moves; without a lane change
    it is SPEC 2's move. Under swept_own (SPEC 21, measured in SUMO) its own lane's p < q <= p' at every speed."""
    sc = dataclasses.replace(ScenarioConfig(), obstacles=((3, 0), (4, 1), (8, 1), (5, 2)), lane_change=rule)
    paper = build_tables(dataclasses.replace(sc, lane_change="paper"))
    swept = build_tables(sc)
    assert (paper.next_state != swept.next_state).any()
    obstacles = set(sc.obstacles)
    DV, DY = (0, 1, -1, 0, 0, 0), (0, 0, 0, 1, -1, 0)
    from_standstill = moving = 0  # lane changes from v = 0 (v > 0) that meet their own lane's p' ([7, 1, 0], [8, 1])
    for s in range(sc.num_states):
        p, y, v = state_of(sc, s)
        if (p, y) in obstacles:
            continue
        for a in range(6):
            for b in range(6):
                got = state_of(sc, int(swept.next_state[s, a, b]))
                if a == 5 or b == 5:
                    assert got == state_of(sc, int(paper.next_state[s, a, b]))
                    continue
                v2 = min(max(v + DV[a] + DV[b], 0), 2)
                dy = max(-v2, min(v2, DY[a] + DY[b]))
                y2 = min(max(y + dy, 0), 2)
                p2 = min(p + v2, sc.positions - 1)
                if y2 == y:  # straight on: SPEC 2, no jumping forward over an obstacle at speed 2
                    jump = sorted(q for q in range(p + 1, p2) if (q, y) in obstacles and max(v, v2) >= 2)
                    assert got == ((jump[0], y, 0) if jump else (p2, y, v2)), (p, y, v, a, b)
                    continue
                lanes = range(min(y, y2), max(y, y2) + 1)
                met = sorted((q, abs(ln - y), ln) for q in range(p, p2 + 1) for ln in lanes if (q, ln) in obstacles
                             and ((p < q < p2 or ((v == 0 or rule == "swept_own") and p < q == p2)) if ln == y
                                  else True))
                want = (met[0][0], met[0][2], 0 if (met[0][0], met[0][2]) != (p2, y2) else v2) if met else (p2, y2, v2)
                assert got == want, (p, y, v, a, b)
                from_standstill += bool(met) and v == 0 and (met[0][0], met[0][2]) == (p2, y)
                moving += bool(met) and v > 0 and (met[0][0], met[0][2]) == (p2, y)
    assert from_standstill > 0 and (moving > 0) == (rule == "swept_own")


@pytest.mark.slow  # trains a small checkpoint, then drives in highway-env (about 60 s)
def test_evaluate_and_adapt_drive_in_highway_env(tmp_path):
    """evaluate.py --sim highway records crashed, reached, steps, her utility and the mismatch per step, and
    drives online (--drives); adapt.py --sim highway --video saves the drive as an mp4, --online learns from her
    drives there; the grid-only options say so in one line."""
    import json

    from test_cli import run  # noqa: E402  (tests/ is on sys.path)
    tiny = ["--set", "train.trees_per_type=30", "--set", "adapt.held_out_trees=5", "--data-dir", tmp_path / "data"]
    r = run("train.py", "--iters", 2, "--ckpt", tmp_path / "m.pt", "--logdir", tmp_path / "runs", "--no-progress",
            *tiny)
    assert r.returncode == 0, r.stderr
    r = run("evaluate.py", "--ckpt", tmp_path / "m.pt", "--sim", "highway", "--types", "1,3", "--schemes",
            "adapted,oracle,driver-only,idm", "--no-figures", "--data-dir", tmp_path / "data", "--out",
            tmp_path / "res")
    assert r.returncode == 0, r.stderr
    res = json.loads((tmp_path / "res" / "results.json").read_text())
    assert res["sim"] == "highway" and len(res["episodes"]) == 8
    assert set(res["plan_choice"]) == {"1", "3"}  # no cars: the guard chooses on the planning tables (issue 29)
    idm = [e for e in res["episodes"] if e["scheme"] == "idm"]
    assert len(idm) == 2 and not any(e["crashed"] for e in idm)  # highway-env's own car brakes for the obstacles
    for e in res["episodes"]:
        assert len(e["mismatch"]) == e["steps"] and {"crashed", "reached", "reward", "seconds"} <= set(e)
    oracle = [e for e in res["episodes"] if e["scheme"] == "oracle"]
    assert all(e["reached"] and not e["crashed"] for e in oracle)  # the swept rule plans what highway-env allows
    assert all("mismatched_steps" in s for s in res["summary"]) and "highway-env" in r.stdout
    r = run("evaluate.py", "--ckpt", tmp_path / "m.pt", "--sim", "highway", "--types", 3, "--schemes", "oracle",
            "--set", "highway.lane_change=paper", "--no-figures", "--data-dir", tmp_path / "data", "--out",
            tmp_path / "p")
    assert r.returncode == 0, r.stderr
    assert json.loads((tmp_path / "p" / "results.json").read_text())["config"]["highway"]["lane_change"] == "paper"
    r = run("adapt.py", "--type", 3, "--ckpt", tmp_path / "m.pt", "--sim", "highway", "--video", tmp_path / "vid",
            "--set", "adapt.iterations=2", "--data-dir", tmp_path / "data", "--out", tmp_path)
    assert r.returncode == 0, r.stderr
    assert "reached goal:" in r.stdout and (tmp_path / "vid" / "m.type3.highway.mp4").stat().st_size > 1000
    r = run("evaluate.py", "--ckpt", tmp_path / "m.pt", "--sim", "highway", "--types", 2, "--schemes", "online,meta",
            "--drives", 2, "--no-figures", "--data-dir", tmp_path / "data", "--out", tmp_path / "on")
    assert r.returncode == 0, r.stderr
    on = json.loads((tmp_path / "on" / "results.json").read_text())["episodes"]
    assert sorted((e["scheme"], e["drive"]) for e in on) == [(s, d) for s in ("meta", "online", "oracle")
                                                               for d in (1, 2)]
    assert all("regret" in e and len(e["mismatch"]) == e["steps"] for e in on)
    assert [e["observed_steps"] for e in on if e["scheme"] == "online"][-1] > 0  # she was learned from
    r = run("adapt.py", "--type", 2, "--ckpt", tmp_path / "m.pt", "--sim", "highway", "--online", "--drives", 1,
            "--data-dir", tmp_path / "data", "--out", tmp_path / "ao")
    assert r.returncode == 0, r.stderr
    assert "highway-env: " in r.stdout and "coefficients after the drives" in r.stdout
    for cmd in (["adapt.py", "--type", 3, "--ckpt", tmp_path / "m.pt", "--video", tmp_path / "v"],
                ["evaluate.py", "--ckpt", tmp_path / "m.pt", "--sim", "highway", "--schemes", "identifiable"]):
        r = run(*cmd, "--data-dir", tmp_path / "data")
        assert r.returncode == 2 and r.stderr.count("\n") == 1, r.stderr


def test_highway_env_drivers_choose_as_mobil_and_idm_do():
    """A highway-env driver's utility (IDM's acceleration, MOBIL's incentive): at the leader's keep, among
    keep, left and right her best answer is MOBIL's own decision (highway-env's IDMVehicle.mobil), and among
    keep, accelerate and decelerate the speed nearest her model's acceleration, at every state where none of
    those moves meets an obstacle; and the shipped tables are the ones the script makes."""
    import numpy as np

    from torchstack.drive.envs.highway_drivers import HIGHWAY_DRIVERS, highway_utility, mobil_decision
    cfg = load_config(None, ["lane_change=swept"])
    t = build_tables(cfg.scenario)
    obstacles = {tuple(o) for o in cfg.scenario.obstacles}
    for kind, (cls, _) in HIGHWAY_DRIVERS.items():
        g = highway_utility(cfg, kind)
        checked = 0
        for s in range(cfg.scenario.num_states):
            p, y, v = state_of(cfg.scenario, s)
            if (p, y) in obstacles or v == 0 or any(int(t.next_state[s, 0, b]) in t.crash_states for b in range(5)):
                continue
            lanes, acc = mobil_decision(cfg, kind, (p, y, v))
            row = g[s, 0]
            lane_b = max((0, 3, 4), key=lambda b: float(row[b]))
            assert ({0: y, 3: y + 1, 4: y - 1}[lane_b] in lanes) if lanes else lane_b == 0, (kind, p, y, v)
            speed_b = max((0, 1, 2), key=lambda b: float(row[b]))
            want = float(np.clip(acc, -cls.ACC_MAX, cls.ACC_MAX)) / cfg.highway.cell_m  # speed indices per step
            levels = {0: v, 1: min(v + 1, 2), 2: max(v - 1, 0)}
            assert abs(levels[speed_b] - v - want) <= min(abs(levels[b] - v - want) for b in (0, 1, 2)) + 1e-9
            checked += 1
        assert checked >= 20, kind
    import os
    cfg_file = load_config(os.path.join(os.path.dirname(__file__), "..", "..", "configs", "highway_drivers.toml"))
    shipped = build_tables(cfg_file.scenario).driver_reward[0]
    assert torch.allclose(shipped, highway_utility(cfg_file, "idm"), atol=1e-12)


def test_idm_traffic_is_highway_envs_own_and_the_assistant_sees_it_as_traffic():
    """highway.traffic = idm: highway-env's IDM/MOBIL cars, none on an obstacle or the goal, read as traffic
    entries at their cells and current speeds; the scenario's own traffic is not placed; seeded."""
    from highway_env.vehicle.behavior import IDMVehicle
    cfg = load_config(None, ["traffic=[[5,2,1]]", "highway.traffic=idm", "highway.idm_count=5"])
    env = make(cfg, (0, 0, 0))
    env.reset(seed=3)
    u = env.unwrapped
    cars = [v for v in u.road.vehicles if v is not u.vehicle]
    assert cars and all(isinstance(v, IDMVehicle) for v in cars)
    _, traffic = u.abstract()
    assert len(traffic) == len(cars) and not {t[:2] for t in traffic} & ({tuple(o) for o in cfg.scenario.obstacles}
                                                                          | {tuple(cfg.scenario.goal[:2])})
    again = make(cfg, (0, 0, 0))
    again.reset(seed=3)
    assert again.unwrapped.abstract() == u.abstract()



def test_a_rendered_drive_without_a_display_prints_nothing_on_stderr(capfd, monkeypatch):
    """adapt.py --sim highway --video on a machine without a display: highway-env's offscreen frames come from
    SDL's offscreen driver, and nothing is printed on the way (SDL, looking for a Wayland display first, printed
    "error: XDG_RUNTIME_DIR is invalid or not set in the environment." on a run that succeeded). The frames are
    not black (as with SDL_VIDEODRIVER=dummy), and the variable is not left set for the rest of the process."""
    import os

    import pygame

    from torchstack.drive.planning import PlanAssistant, Plans, drive, planner_of
    from torchstack.worlds.highway import HighwayWorld
    for name in ("DISPLAY", "WAYLAND_DISPLAY", "SDL_VIDEODRIVER", "XDG_RUNTIME_DIR"):
        monkeypatch.delenv(name, raising=False)
    pygame.display.quit()  # SDL's video starts afresh in this drive, as in a new process
    cfg = load_config(None, ["obstacles=[]", "positions=6", "goal=[5,0,0]"])
    ha = HighwayWorld(cfg)
    capfd.readouterr()
    try:
        ep = drive(ha, PlanAssistant(Plans.of(planner_of("oracle", ha.tables, 0), 0, ha, cfg)), 0, 0, max_steps=2,
                   frames=True)
        out, err = capfd.readouterr()
        assert err == "", err
    finally:
        pygame.display.quit()
    assert len(ep.frames) >= 2 and float(ep.frames[0].mean()) > 20  # highway-env's road drawn, not black frames
    assert "SDL_VIDEODRIVER" not in os.environ  # the variable is gone again
