"""Traffic (SPEC 14, issue 26): vehicles, collisions, per-stage utilities, and Alg. 4 among them."""
import dataclasses

import pytest
import torch

from torchstack.config import ConfigError, ScenarioConfig, load_config
from torchstack.drive.planning.drives import run_episode, run_traffic_episode
from torchstack.drive.planning.plans import make_plan, traffic_plan, traffic_planner
from torchstack.game.fse import driver_best_response, fse_dp
from torchstack.game.layouts import Road, driver_coefficients
from torchstack.game.scenario import (
    build_tables,
    coefficient_vector,
    cost_terms,
    state_index,
    state_of,
    utility_from_coefficients,
)
from torchstack.game.traffic import collisions, stage_tables, traffic_utility, vehicles_at

DV = (0, 1, -1, 0, 0, 0)
DY = (0, 0, 0, 1, -1, 0)
TRAFFIC = ((5, 0, 1), (1, 2, 1), (7, 2, 0), (0, 1, 2))


def scenario(traffic=TRAFFIC, **kw):
    return dataclasses.replace(ScenarioConfig(), traffic=traffic, **kw)


def brute_collision(sc, x, a, b, k) -> bool:
    """SPEC 14's rule, written out for one move (under lane_change = "swept" also SPEC 15's: at most one lane
    per cell moved, and a lane change meets a vehicle of its own lane ahead of p up to p')."""
    p, y, v = x
    swept = sc.lane_change == "swept"
    if (p, y) in set(map(tuple, sc.obstacles)):
        return False
    if a == 5 or b == 5:
        p2, y2 = p, y
    else:
        v2 = min(max(v + DV[a] + DV[b], 0), sc.velocities - 1)
        dy = DY[a] + DY[b]
        if swept:
            dy = max(-v2, min(v2, dy))
        y2 = min(max(y + dy, 0), sc.lanes - 1)
        p2 = min(p + v2, sc.positions - 1)
    for q0, yj, vj in sc.traffic:
        q = q0 + k * vj
        if q >= sc.positions:
            continue  # it has left the road
        meets = min(p, p2) <= q + vj and max(p, p2) >= q
        across = y < yj < y2 or y > yj > y2
        if swept and y2 != y and yj == y:  # leaving its own lane over the cells ahead of p up to p'
            across = min(p, p2) + 1 <= q + vj and max(p, p2) >= q and max(p, p2) > min(p, p2)
        if meets and (y2 == yj or across):
            return True
    return False


def test_traffic_is_validated_in_one_line():
    for bad, msg in [("[[2,1,-1]]", "speed"), ("[[3,0,1]]", "obstacle"), ("[[9,0,0]]", "goal"),
                     ("[[12,0,1]]", "off the road"), ("[[1,1]]", "three integers")]:
        with pytest.raises(ConfigError, match=f"traffic\\[0\\].*{msg}"):
            load_config(None, [f"traffic={bad}"])


def test_a_vehicle_faster_than_the_scenarios_speeds_is_refused_in_one_line():
    # the paper's scenario has speeds 0..2; a vehicle at 9 cells a step was accepted
    with pytest.raises(ConfigError) as e:
        load_config(None, ["traffic=[[1,0,9]]"])
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith("traffic[0]:") and "0..2" in msg, msg
    assert load_config(None, ["traffic=[[1,0,2]]"]).scenario.traffic == ((1, 0, 2),)  # the fastest allowed
    # the random layouts' vehicles too, refused under their own key (not as a drawn layout's traffic[i])
    with pytest.raises(ConfigError, match=r"^layouts\.speeds: .*0\.\.2"):
        load_config(None, ["layouts.count=2", "layouts.speeds=[0,3]"])


def test_vehicles_drive_at_their_speed_and_leave_the_road():
    sc = scenario()
    assert vehicles_at(sc, 0).tolist() == [list(c) for c in TRAFFIC]
    assert vehicles_at(sc, 3).tolist() == [[8, 0, 1], [4, 2, 1], [7, 2, 0], [6, 1, 2]]
    assert vehicles_at(sc, 5).tolist() == [[6, 2, 1], [7, 2, 0]]  # two have passed the last position


@pytest.mark.parametrize("k,rule", [(0, "paper"), (2, "paper"), (4, "paper"), (0, "swept"), (3, "swept")])
def test_collisions_are_spec_14s_rule_by_brute_force(k, rule):
    assert_brute_force(scenario(traffic=TRAFFIC + ((3, 1, 0),), lane_change=rule), k)


def assert_brute_force(sc, k):
    """:func:`collisions` at step ``k`` is :func:`brute_collision` at every (x, a, b), and some move collides."""
    hit = collisions(sc, k)
    for s in range(sc.num_states):
        x = state_of(sc, s)
        for a in range(6):
            for b in range(6):
                assert bool(hit[s, a, b]) == brute_collision(sc, x, a, b, k), (x, a, b, k)
    assert hit.any()


def test_a_standing_vehicle_costs_what_an_obstacle_costs_where_no_one_collides():
    """f2 at a vehicle's next cell is SPEC 3's obstacle term: a vehicle with v = 0 at [6, 1] adds to the
    road exactly what an obstacle there adds to f2, for every move that does not collide with it."""
    sc = scenario(traffic=((6, 1, 0),))
    base = dataclasses.replace(sc, traffic=())
    terms = cost_terms(base)
    w = coefficient_vector(base.driver_types[2].costs)
    st = stage_tables(sc, 0)
    with_vehicle = utility_from_coefficients(terms, w, 10.0, base.obstacles) + traffic_utility(terms, st, w, 10.0,
                                                                                               0.7)[0]
    as_obstacle = utility_from_coefficients(terms, w, 10.0, base.obstacles + ((6, 1),))
    free = ~st.collide[0] & ~terms.at_obstacle
    assert torch.allclose(with_vehicle[free], as_obstacle[free], atol=1e-12, rtol=0)
    crash = st.collide[0] & ~terms.at_obstacle
    assert (with_vehicle[crash] < as_obstacle[crash] - 10.0).all()  # c3 and a crash's future on top


def test_traffic_utility_is_differentiable_in_w():
    sc = scenario()
    terms = cost_terms(dataclasses.replace(sc, traffic=()))
    st = stage_tables(sc, 1)
    w = torch.tensor([0.7, 0.2, 0.6, 0.5, 1.2, 0.3], requires_grad=True)
    weights = torch.randn(sc.horizon, 90, 6, 6, generator=torch.Generator().manual_seed(0))
    f = lambda v: (traffic_utility(terms, st, v, 10.0, 0.7) * weights).sum()  # noqa: E731
    g, = torch.autograd.grad(f(w), w)
    for i in range(6):
        e = torch.zeros(6)
        e[i] = 1e-6
        fd = (f(w.detach() + e) - f(w.detach() - e)) / 2e-6
        assert float(g[i]) == pytest.approx(float(fd), rel=1e-5, abs=1e-6)


def test_no_traffic_no_stage_tables_and_alg4_unchanged():
    t = build_tables()
    assert stage_tables(t.config, 0) is None
    road = Road(t)
    for k in range(5):
        start = state_index(t.config, (0, 1, 0))
        static = run_episode(t, make_plan(t, t.driver_reward[k], k), k, start, 15)
        # a traffic scenario whose only vehicle left the road before the drive: the same drive
        gone = build_tables(scenario(traffic=((9, 2, 2),)))
        moving = Road(gone)
        ep = run_traffic_episode(moving, lambda step, x: traffic_plan(moving, gone.driver_reward[k],
                                 driver_coefficients(gone, k), k, step + 1), k, start, 15)
        assert ep.states == static.states and ep.rewards == static.rewards and not ep.crashed
    assert road.tables is t


def test_her_answer_among_traffic_is_her_dp_with_per_stage_utilities():
    """driver_best_response with T per-stage utilities and alive masks is the recursion written out."""
    sc = scenario()
    t = build_tables(sc)
    road = Road(t)
    her = road.utility(t.driver_reward[1], driver_coefficients(t, 1), 2)
    alive = road.stages(2).alive
    policy = torch.softmax(torch.randn(sc.horizon, 90, 6, generator=torch.Generator().manual_seed(1)), -1)
    V, Y = driver_best_response(t.next_state, her, t.terminal_reward, policy, sc.sigma, sc.lam, sc.gamma,
                                t.arrival_goal, alive=alive)
    Vn = t.terminal_reward
    for tau in reversed(range(sc.horizon)):
        B = her[tau] + sc.gamma * torch.where(alive[tau], Vn[t.next_state], torch.zeros(()))
        if sc.sigma[tau]:
            y = torch.softmax(sc.lam * torch.einsum("sa,sab->sb", policy[tau], B), -1)
            v = torch.einsum("sa,sab,sb->s", policy[tau], B, y) - (y * torch.log(y.clamp(min=1e-300))).sum(-1) / sc.lam
        else:
            v = torch.einsum("sa,sa->s", policy[tau], B[:, :, 0])
        v = v.clone()
        v[t.goal_mask] = t.terminal_reward[t.goal_mask]
        assert torch.allclose(V[tau], v, atol=1e-9)
        Vn = v
    fse = fse_dp(t.next_state, her, her, t.terminal_reward, sc.sigma, sc.lam, sc.gamma, t.arrival_goal, alive=alive)
    assert fse.leader_policy.shape == (sc.horizon, 90, 6)


@pytest.mark.slow  # 11 s; the default suite is kept under 5 min on 2 cores
def test_the_oracle_reaches_the_goal_among_traffic_without_a_crash():
    """Among traffic the oracle (her true utility, a new plan every step) brings every type to the goal
    from the paper's starts without a crash; driver-only brings none."""
    sc = scenario(traffic=((4, 0, 1), (2, 2, 1), (6, 1, 0), (0, 0, 2), (0, 2, 2)))
    t = build_tables(sc)
    road = Road(t)
    for k in range(5):
        for start in ((0, 0, 0), (0, 1, 0), (1, 2, 0)):
            s = state_index(sc, start)
            w = driver_coefficients(t, k)
            ep = run_traffic_episode(road, lambda step, x: traffic_plan(road, t.driver_reward[k], w, k, step), k, s, 15)
            assert ep.reached and not ep.crashed, (k, start)
            dr = run_traffic_episode(road, lambda step, x: traffic_plan(road, None, None, k, step), k, s, 15)
            assert not dr.reached


def test_a_vehicle_that_drives_into_her_ends_the_drive_crashed():
    """She stands in lane 1 at p = 2 and keeps; a vehicle at [0, 1] with v = 2 reaches her in the first step."""
    sc = scenario(traffic=((0, 1, 2),))
    t = build_tables(sc)
    road = Road(t)
    keep = torch.zeros(sc.horizon, 90, 6)
    keep[..., 0] = 1.0
    from torchstack.drive.planning.plans import Plan
    ep = run_traffic_episode(road, lambda step, x: Plan(keep, keep), 0, state_index(sc, (2, 1, 0)), 15)
    assert ep.crashed and ep.steps == 1 and not ep.reached
    her = road.utility(t.driver_reward[0], driver_coefficients(t, 0), 0)[0]
    assert ep.rewards == [float(her[state_index(sc, (2, 1, 0)), 0, 0])]
    assert ep.rewards[0] < -10.0  # c3 and what a crash costs ever after


def test_a_plan_on_the_reachable_states_is_the_plan_at_its_state():
    """SPEC 8's X_set: the FSE solved on the states reachable from x within the horizon gives, at x, the
    announcement and her answer of the FSE over every state (with the value beyond the horizon too)."""
    sc = scenario(positions=20, goal=(19, 0, 0), obstacles=((3, 0), (4, 1), (8, 1), (13, 0), (14, 1)),
                  traffic=((5, 0, 1), (2, 2, 1), (11, 1, 0)))
    t = build_tables(sc)
    road = Road(t)
    w = driver_coefficients(t, 2)
    for step, pyv in ((0, (0, 1, 0)), (2, (4, 2, 2)), (5, (10, 0, 1)), (1, (16, 1, 2))):
        x = state_index(sc, pyv)
        full = traffic_plan(road, t.driver_reward[2], w, 2, step, terminal="team")
        part = traffic_plan(road, t.driver_reward[2], w, 2, step, terminal="team", at=x)
        assert torch.allclose(part.leader_policy[0, x], full.leader_policy[0, x], atol=1e-9)
        assert torch.allclose(part.driver_response[0, x], full.driver_response[0, x], atol=1e-9)
    start = state_index(sc, (0, 0, 0))
    everywhere = run_traffic_episode(road, traffic_planner(road, t.driver_reward[2], w, 2, terminal="team"), 2, start,
                                     30)
    reach = run_traffic_episode(road, traffic_planner(road, t.driver_reward[2], w, 2, terminal="team", local=True), 2,
                                start, 30)
    assert reach.states == everywhere.states and reach.reached and not reach.crashed


@pytest.mark.slow  # among the slowest of the default suite (which ran 11.7 min on a fresh clone today; target 5 min)
def test_the_commands_drive_among_traffic_and_refuse_what_does_not_take_it(tmp_path):
    """train.py, adapt.py and evaluate.py on a scenario with traffic: adapt.py drives her with a new plan
    every step and saves a strip of frames; evaluate.py counts crashes and leaves out the starts where
    every move meets a vehicle; online learning drives among them (evaluate.py --schemes online, adapt.py
    --online); the vector env says in one line that it does not take traffic."""
    import json

    from test_cli import run  # noqa: E402  (tests/ is on sys.path)
    cfg = tmp_path / "t.toml"
    cfg.write_text("traffic = [[5, 0, 1], [6, 1, 0], [1, 2, 1]]\n")  # [6, 0, v]: every move meets one
    tiny = ["--set", "train.trees_per_type=30", "--set", "adapt.held_out_trees=5", "--data-dir", tmp_path / "data"]
    r = run("train.py", "--config", cfg, "--iters", 2, "--ckpt", tmp_path / "m.pt", "--logdir", tmp_path / "runs",
            "--no-progress", *tiny)
    assert r.returncode == 0, r.stderr
    r = run("adapt.py", "--type", 3, "--ckpt", tmp_path / "m.pt", "--set", "adapt.iterations=2", "--data-dir",
            tmp_path / "data", "--out", tmp_path)
    assert r.returncode == 0, r.stderr
    assert "reached goal:" in r.stdout and (tmp_path / "m.type3.trajectory.png").is_file()
    r = run("evaluate.py", "--ckpt", tmp_path / "m.pt", "--types", 3, "--schemes", "oracle,driver-only", "--starts",
            "all", "--no-figures", "--data-dir", tmp_path / "data", "--out", tmp_path / "res")
    assert r.returncode == 0, r.stderr
    res = json.loads((tmp_path / "res" / "results.json").read_text())
    sc = dataclasses.replace(ScenarioConfig(), traffic=((5, 0, 1), (6, 1, 0), (1, 2, 1)))
    doomed = collisions(sc, 0).flatten(1).all(1)
    starts = {state_index(sc, e["start"]) for e in res["episodes"]}
    assert doomed.any() and not any(bool(doomed[s]) for s in starts)
    assert all("crashed" in e for e in res["episodes"]) and all("crashed" in s for s in res["summary"])
    oracle = [e for e in res["episodes"] if e["scheme"] == "oracle"]
    assert not any(e["reached"] and e["crashed"] for e in oracle)
    r = run("evaluate.py", "--ckpt", tmp_path / "m.pt", "--types", 3, "--schemes", "meta", "--drives", 3,
            "--no-figures", "--data-dir", tmp_path / "data", "--out", tmp_path / "drives")
    assert r.returncode == 0, r.stderr
    eps = json.loads((tmp_path / "drives" / "results.json").read_text())["episodes"]
    assert sorted(e["drive"] for e in eps if e["scheme"] == "meta") == [1, 2, 3]
    assert all("crashed" in e and "regret" in e for e in eps)
    r = run("evaluate.py", "--ckpt", tmp_path / "m.pt", "--types", 3, "--schemes", "oracle", "--sweep", "--data-dir",
            tmp_path / "data", "--out", tmp_path / "fig")
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "fig" / "drive_type3_oracle.png").stat().st_size > 10_000  # the drive as a strip of frames
    sweep = json.loads((tmp_path / "fig" / "results.json").read_text())["sweep"]
    assert sweep and all("crashed" in c for sw in sweep for c in sw["cases"])
    assert sum(len(sw["cases"]) for sw in sweep) == 5 * sum(sw["baseline_steps"] for sw in sweep)
    r = run("evaluate.py", "--ckpt", tmp_path / "m.pt", "--types", 3, "--schemes", "online,oracle", "--drives", 2,
            "--no-figures", "--data-dir", tmp_path / "data", "--out", tmp_path / "online")
    assert r.returncode == 0, r.stderr
    eps = json.loads((tmp_path / "online" / "results.json").read_text())["episodes"]
    online = [e for e in eps if e["scheme"] == "online"]
    assert len(online) == 2 and all("crashed" in e and "regret" in e and e["observed_steps"] for e in online)
    assert online[1]["observed_steps"] == online[0]["steps"] + online[1]["steps"]
    r = run("adapt.py", "--type", 3, "--ckpt", tmp_path / "m.pt", "--online", "--data-dir", tmp_path / "data",
            "--out", tmp_path / "ao", "--profile", tmp_path / "her.pt")
    assert r.returncode == 0, r.stderr
    assert "drive 1:" in r.stdout and "(oracle" in r.stdout and (tmp_path / "ao" / "m.type3.online.png").is_file()
    assert (tmp_path / "her.pt").is_file()
    import gymnasium

    import torchstack.drive.envs.assistive  # noqa: F401  (registers the env)
    with pytest.raises(ValueError, match="traffic"):
        gymnasium.make_vec("torchstack/AssistiveDriving-v0", 2, vectorization_mode="vector_entry_point", config=sc,
                           driver_type=1)


def test_the_env_among_traffic_observes_the_vehicles_and_the_assistant_drives_as_alg_4():
    """The observation carries each vehicle (q, y, v) at the current step (q = positions once it has left);
    with the argmax driver the assistant's episode is run_traffic_episode's with a plan from the car's
    state at every step; a collision ends the episode with info crashed."""
    import gymnasium
    import numpy as np

    import torchstack.drive.envs.assistive  # noqa: F401  (registers the env)
    from torchstack.drive.envs.assistant import StackelbergAssistant
    sc = scenario()
    t = build_tables(sc)
    env = gymnasium.make("torchstack/AssistiveDriving-v0", config=sc, driver_type=3, driver="argmax",
                         render_mode="rgb_array")
    assert env.observation_space.nvec.tolist() == [10, 3, 3] + [11, 3, 3] * 4
    obs, _ = env.reset(seed=0, options={"start": [0, 0, 0]})
    assert obs.tolist() == [0, 0, 0, 5, 0, 1, 1, 2, 1, 7, 2, 0, 0, 1, 2]
    assert env.observation_space.contains(obs)
    road = Road(t)
    for k in (2, 0):  # the oracle and her own answer; type 1
        agent = StackelbergAssistant(t, t.driver_reward[k], coefficients=driver_coefficients(t, k))
        env = gymnasium.make("torchstack/AssistiveDriving-v0", config=sc, driver_type=k + 1, driver="argmax")
        for start in ([0, 0, 0], [2, 1, 1]):
            ep = agent.drive(env, options={"start": start})
            ref = run_traffic_episode(road, traffic_planner(road, t.driver_reward[k], driver_coefficients(t, k), k,
                                                            local=True), k, state_index(sc, start), 15)
            assert ep.states == ref.states and ep.driver_actions == ref.driver_actions
            assert ep.crashed == ref.crashed and ep.reached == ref.reached
            assert np.allclose(ep.rewards, ref.rewards)
    env = gymnasium.make("torchstack/AssistiveDriving-v0", config=sc, driver_type=1, driver="argmax")
    env.reset(options={"start": [6, 0, 0]})  # the vehicle [5, 0, 1] drives into her if she stays
    env.unwrapped.announce(None)
    _, _, terminated, truncated, info = env.step(5)  # stop: she stays, and it meets her
    assert info["crashed"] and terminated and not truncated


def _labels_inside_their_boxes(fig, ax):
    """Each white speed label of the axes (a vehicle's, or the car's) lies within the box drawn under it,
    measured in the rendered figure (pixels)."""
    from matplotlib.patches import Rectangle
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    boxes = [r.get_window_extent(renderer) for r in ax.patches if isinstance(r, Rectangle) and r.get_zorder() == 6]
    labels = [t for t in ax.texts if t.get_zorder() == 7]
    assert labels, "no speed labels drawn"
    for t in labels:
        e = t.get_window_extent(renderer)
        box = min(boxes, key=lambda b: abs((b.x0 + b.x1) / 2 - (e.x0 + e.x1) / 2)
                  + abs((b.y0 + b.y1) / 2 - (e.y0 + e.y1) / 2))
        assert box.x0 <= e.x0 and e.x1 <= box.x1 and box.y0 <= e.y0 and e.y1 <= box.y1, \
            (t.get_text(), tuple(e.extents), tuple(box.extents))


@pytest.mark.parametrize("velocities", [3, 4, 6, 10])
def test_the_fastest_vehicles_speed_label_fits_its_box(velocities, monkeypatch):
    """The figures (the env's frames, the drive strips of evaluate.py and adapt.py) label each vehicle, and
    the car, with its speed inside its box; at the fastest speed a scenario allows the label overflowed."""
    import matplotlib.pyplot as plt

    from torchstack import plots
    from torchstack.drive.render import new_figure, render_frame
    v = velocities - 1
    sc = scenario(traffic=((2, 0, v),), velocities=velocities).validate()
    fast = state_index(sc, (1, 2, v))
    fig = new_figure(sc)
    render_frame(fig, sc, [fast], 0, None)
    _labels_inside_their_boxes(fig, fig.axes[0])
    plt.close(fig)
    seen = []

    def check(fig, path):
        _labels_inside_their_boxes(fig, fig.axes[0])
        seen.append(path)
        plt.close(fig)
    monkeypatch.setattr(plots, "_save", check)
    plots.save_drive_strip("strip.png", sc, [fast])
    assert seen == ["strip.png"]


@pytest.mark.parametrize("rule", ["paper", "swept"])
def test_collisions_on_a_long_road_check_each_vehicle_near_it_only_and_miss_none(rule):
    """Each vehicle is checked on the states whose moves can span its cells only: on a 40-position road with
    vehicles spread along it (most states far from each), still SPEC 14's rule move by move."""
    traffic = ((2, 0, 1), (9, 1, 0), (14, 2, 3), (20, 0, 2), (27, 1, 1), (31, 2, 0), (38, 0, 0), (33, 1, 3))
    sc = dataclasses.replace(ScenarioConfig(), positions=40, velocities=4, obstacles=((5, 2), (24, 1)),
                             goal=(39, 0, 0), traffic=traffic, lane_change=rule)
    for k in (0, 2):
        assert_brute_force(sc, k)


def test_a_simulators_road_keeps_the_latest_observations_tables_only_and_makes_them_again_alike():
    """An ObservedRoad (a simulator's cars, each observation its own key) keeps her per-stage utilities and the
    keep-viable sets of its latest observations only (a study of thousands of drives kept every one), and one asked
    for again is made again equal; its stage tables are all kept; a still road's keys are never let go."""
    from torchstack.game.layouts import KEPT_OBSERVATIONS, ObservedRoad, Road
    tables = build_tables(ScenarioConfig())
    road = ObservedRoad(tables)
    keys = [road.observe([(q % 8, q % 3, 1)]) for q in range(KEPT_OBSERVATIONS + 4)]
    first = [t.clone() for t in road.her_utility(2, keys[0])]
    viable = road.viable(keys[0]).clone()
    for k in keys:
        road.her_utility(2, k)
        road.viable(k)
    assert len(road._hers) == KEPT_OBSERVATIONS and len(road._viable) == KEPT_OBSERVATIONS
    assert (2, keys[0]) not in road._hers and road.observations == len(keys)
    assert all(torch.equal(a, b) for a, b in zip(first, road.her_utility(2, keys[0])))
    assert torch.equal(viable, road.viable(keys[0]))
    grid = Road(build_tables(scenario()))
    for k in range(KEPT_OBSERVATIONS + 4):
        grid.her_utility(0, k)
    assert len(grid._hers) == KEPT_OBSERVATIONS + 4
