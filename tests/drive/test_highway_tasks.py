"""highway-env's own tasks (SPEC 20, issue 43): exit-v0 and merge-v0 read into the game's road, their resets with her
car, lanes over a stretch as the game has them, highway-env's own success test and crashes against the game's."""
import dataclasses
import time

import pytest

from torchstack.config import ConfigError, load_config
from torchstack.config.goal import GoalRanges
from torchstack.game.scenario import build_tables, state_index, state_of

tasks = pytest.importorskip("torchstack.drive.envs.highway_tasks",
                            reason="highway-env is an optional extra: pip install -e '.[highway]'")
gymnasium = pytest.importorskip("gymnasium")
from torchstack.config import ACTIONS  # noqa: E402
from torchstack.drive.envs import TASK_IDS  # noqa: E402

KEEP, LEFT, RIGHT = ACTIONS.index("keep"), ACTIONS.index("left"), ACTIONS.index("right")


def cells(x0, x1, cell=6.0):
    """The cells whose centre lies in [x0, x1) (the rule the reader states), computed here on their own."""
    return [c for c in range(400) if x0 <= (c + 0.5) * cell < x1]


def test_the_lane_graphs_are_read_into_the_shipped_configs():
    """exit-v0: six lanes of 1 km and an exit lane from 400 to 500 m (game lane 0); merge-v0: two lanes of 460 m and
    the ramp's lane beside them from 230 to 310 m, ending at its obstacle; the goals as the module says; the shipped
    configs are exactly those roads."""
    road, exit_lane = cells(0, 1000), cells(400, 500)
    want = {"positions": len(road), "lanes": 7,
            "lane_extents": [[exit_lane[0], exit_lane[-1]]] + [[0, road[-1]]] * 6, "obstacles": [],
            "goal": GoalRanges((0, 0), (exit_lane[0], exit_lane[-1]))}
    assert tasks.task_road("exit", 6.0) == want
    road, ramp = cells(0, 460), cells(230, 310)
    want = {"positions": len(road), "lanes": 3, "lane_extents": [[ramp[0], ramp[-1]], [0, road[-1]], [0, road[-1]]],
            "obstacles": [[310 // 6, 0]], "goal": GoalRanges((1, 2), (ramp[-1] + 1, road[-1]))}
    assert tasks.task_road("merge", 6.0) == want
    for task in ("exit", "merge"):
        cfg = load_config(f"configs/{task}.toml")
        assert cfg.highway.task == task
        tasks.check_task_road(task, cfg.scenario, cfg.highway.cell_m)


def test_another_road_is_refused_in_one_line():
    cfg = load_config("configs/exit.toml")
    wrong = dataclasses.replace(cfg.scenario, lane_extents=((60, 82),) + cfg.scenario.lane_extents[1:])
    with pytest.raises(ConfigError, match=r"lane_extents .* use configs/exit.toml") as e:
        tasks.check_task_road("exit", wrong, 6.0)
    assert "\n" not in str(e.value)
    with pytest.raises(ConfigError, match="positions"):
        tasks.check_task_road("merge", cfg.scenario, 6.0)


def make(task, cars=True, seed=0):
    cfg = load_config(f"configs/{task}.toml")
    env = gymnasium.make(TASK_IDS[task], config=cfg, max_steps=30)
    if not cars:
        env.unwrapped.config["vehicles_count"] = 0
    env.reset(seed=seed)
    return cfg, env.unwrapped


def test_exit_resets_put_her_where_exit_v0_puts_its_ego():
    """Her car in the leftmost lane (game lane 6) at the game speed nearest exit-v0's 25 m/s, at its cell's centre,
    among its 20 cars; the same seed the same scene, another seed another."""
    scenes = []
    for seed in (0, 0, 1):
        cfg, env = make("exit", seed=seed)
        (p, y, v), traffic = env.abstract()
        assert (y, v) == (6, 4) and 15 <= p <= 30 and len(traffic) == 20
        assert env.vehicle.position[0] == pytest.approx((p + 0.5) * cfg.highway.cell_m)
        assert env.vehicle.speed == 4 * cfg.highway.cell_m and env.vehicle.lane_index == ("0", "1", 0)
        scenes.append(traffic)
    assert scenes[0] == scenes[1] and scenes[0] != scenes[2]


def drive(cfg, env, actions):
    """Step the env with each (a, b); per step the game's prediction and what highway-env did."""
    sc = dataclasses.replace(cfg.scenario, lane_change=cfg.highway.lane_change)
    tables = build_tables(sc)
    out = []
    for a, b in actions:
        x = state_index(sc, env.abstract()[0])
        predicted = state_of(sc, int(tables.next_state[x, a, b]))
        _, _, terminated, _, info = env.step((a, b))
        out.append((predicted, info["state"], info["reached"], info["crashed"], terminated))
        if terminated:
            break
    return out


def test_a_change_into_the_exit_lane_before_it_begins_falls_back_and_the_exit_is_highway_envs_success():
    """On exit-v0's road without cars: changing right from the start, the car reaches game lane 1 and stays there
    while the exit lane has not begun (the game's rule for lanes over a stretch); at the exit lane a change right is
    highway-env's own success. Every step where highway-env put the car is the game's next state."""
    cfg, env = make("exit", cars=False)
    steps = drive(cfg, env, [(RIGHT, RIGHT)] * 4)
    assert [s[1][1] for s in steps] == [4, 2, 1, 1]  # two lanes a step, then no lane 0 before position 67
    n = 0
    while env.abstract()[0][0] + 4 < 67:
        steps += drive(cfg, env, [(KEEP, KEEP)])
        n += 1
    assert not env.at_goal()
    last = drive(cfg, env, [(RIGHT, KEEP)])
    steps += last
    assert all(tuple(pred) == tuple(seen) for pred, seen, *_ in steps)
    (_, (p, y, _), reached, crashed, terminated), = last
    assert y == 0 and 67 <= p <= 82 and reached and terminated and not crashed and env._is_success()


def test_merge_resets_her_on_the_ramp_and_its_end_crashes_where_the_game_says():
    """Her car is merge-v0's ramp car where the ramp runs beside the road ([38, 0], at its speed), among merge-v0's
    four other cars; keeping her lane she hits its obstacle at [51, 0] as the game predicts; merging left she
    reaches the main lanes past the ramp: the goal."""
    cfg, env = make("merge")
    (p, y, v), traffic = env.abstract()
    assert (p, y) == (38, 0) and v == 3 and len(traffic) == 4
    assert env.vehicle.lane_index == ("b", "c", 2)
    env.road.vehicles = [env.vehicle]  # alone, so that the outcome is the road's
    steps = drive(cfg, env, [(KEEP, KEEP)] * 8)
    pred, seen, reached, crashed, terminated = steps[-1]
    assert crashed and terminated and not reached and env.crash() == ((51, 0), "an obstacle")
    assert all(tuple(a) == tuple(b) for a, b, *_ in steps[:-1])
    assert tuple(pred[:2]) == (51, 0)  # the game's move into the obstacle cell
    cfg, env = make("merge")
    env.road.vehicles = [env.vehicle]
    steps = drive(cfg, env, [(LEFT, KEEP)] + [(KEEP, KEEP)] * 8)
    assert steps[-1][2] and not any(s[3] for s in steps) and all(tuple(a) == tuple(b) for a, b, *_ in steps)


@pytest.mark.slow  # trains a small checkpoint on merge-v0's road, then drives its resets (about 60 s)
def test_evaluate_and_adapt_drive_highway_envs_own_task(tmp_path):
    """evaluate.py --sim highway --task merge drives each driver --episodes seeds of merge-v0's resets (records
    from her takeover state, episode = seed offset), the oracle reaching the main lanes; --starts does not go with a
    task, nor --task with the grid (one line each); adapt.py --task merge --video saves her drive."""
    import json

    from test_cli import run  # noqa: E402  (tests/ is on sys.path)
    tiny = ["--config", "configs/merge.toml", "--set", "train.trees_per_type=30", "--set", "adapt.held_out_trees=5",
            "--data-dir", tmp_path / "data"]
    r = run("train.py", "--iters", 2, "--ckpt", tmp_path / "m.pt", "--logdir", tmp_path / "runs", "--no-progress",
            *tiny)
    assert r.returncode == 0, r.stderr
    r = run("evaluate.py", "--ckpt", tmp_path / "m.pt", "--sim", "highway", "--task", "merge", "--types", 1,
            "--schemes", "oracle,driver-only,idm", "--episodes", 2, "--seed", 5, "--no-figures", "--data-dir",
            tmp_path / "data", "--out", tmp_path / "res")
    assert r.returncode == 0, r.stderr
    res = json.loads((tmp_path / "res" / "results.json").read_text())
    assert res["starts"] == "task" and res["config"]["highway"]["task"] == "merge"
    eps = res["episodes"]
    assert sorted((e["scheme"], e["episode"]) for e in eps) == [(s, i) for s in ("driver-only", "idm", "oracle")
                                                               for i in (0, 1)]
    assert all(e["start"][:2] == [38, 0] for e in eps)
    assert all(e["reached"] and not e["crashed"] for e in eps if e["scheme"] == "oracle")
    r = run("adapt.py", "--type", 1, "--ckpt", tmp_path / "m.pt", "--sim", "highway", "--task", "merge", "--video",
            tmp_path / "vid", "--set", "adapt.iterations=2", "--data-dir", tmp_path / "data", "--out", tmp_path)
    assert r.returncode == 0, r.stderr
    assert "reached goal:" in r.stdout and any(p.stat().st_size > 1000 for p in (tmp_path / "vid").iterdir())
    (tmp_path / "k.keys").write_text("left\nkeep\nkeep\n")  # drive.py --realtime: a step a second, her keys
    t0 = time.monotonic()
    r = run("drive.py", "--ckpt", tmp_path / "m.pt", "--sim", "highway", "--task", "merge", "--realtime", "--keys",
            tmp_path / "k.keys", "--headless")
    assert r.returncode == 0, r.stderr
    line = [x for x in r.stdout.splitlines() if x.startswith("real time: ")]
    steps = int(line[0].split(" of ")[1].split()[0])
    assert steps >= 1 and time.monotonic() - t0 >= steps * 1.0 and "a step every 1 s" in line[0]
    for cmd in (["evaluate.py", "--ckpt", tmp_path / "m.pt", "--sim", "highway", "--task", "merge", "--starts", "all"],
                ["evaluate.py", "--ckpt", tmp_path / "m.pt", "--task", "merge"],
                ["evaluate.py", "--ckpt", tmp_path / "m.pt", "--sim", "highway", "--task", "exit"],
                ["drive.py", "--ckpt", tmp_path / "m.pt", "--realtime", "--step-time", 1, "--keys", tmp_path / "k.keys",
                 "--headless"]):
        out = ["--out", tmp_path / "bad"] if cmd[0] == "evaluate.py" else []
        r = run(*cmd, "--data-dir", tmp_path / "data", *out)
        assert r.returncode == 2 and r.stderr.count("\n") == 1, r.stderr
        assert ("--starts" in r.stderr or "--task" in r.stderr or "--realtime" in r.stderr), r.stderr


def test_highway_envs_drivers_on_the_merge_road_choose_as_mobil_and_idm_do():
    """configs/merge_drivers.toml: highway-env's IDM/MOBIL driver on merge-v0's road. At the leader's keep, among keep,
    left and right her best answer is MOBIL's own decision (on the ramp: merge; its lanes where they exist), among
    keep, accelerate and decelerate the speed nearest IDM's (its obstacle at the ramp's end braked for as a car
    ahead), at states where none of those moves crashes; a change toward the ramp's lane where it does not exist
    scores as keeping her lane; the shipped table is the one the script makes."""
    import numpy as np
    import torch
    from highway_env.vehicle.behavior import IDMVehicle

    from torchstack.drive.envs.highway_drivers import highway_utility, mobil_decision
    cfg = load_config("configs/merge_drivers.toml")
    sc = cfg.scenario
    t = build_tables(sc)
    g = highway_utility(cfg, "idm")
    assert torch.allclose(t.driver_reward[0], g, atol=1e-5)  # the shipped float32 table
    top, checked, merges = sc.velocities - 1, 0, 0
    for p, y, v in [(p, 0, v) for p in range(38, 50, 2) for v in (1, 3, 5)] + [(p, y, v) for p in (20, 45, 60)
                                                                            for y in (1, 2) for v in (2, 4)]:
        s = state_index(sc, (p, y, v))
        if any(int(t.next_state[s, 0, b]) in t.crash_states for b in range(5)):
            continue
        lanes, acc = mobil_decision(cfg, "idm", (p, y, v))
        row = g[s, 0]
        lane_b = max((0, 3, 4), key=lambda b: float(row[b]))
        assert ({0: y, 3: y + 1, 4: y - 1}[lane_b] in lanes) if lanes else lane_b == 0, (p, y, v, lanes)
        merges += y == 0 and lane_b == 3
        speed_b = max((0, 1, 2), key=lambda b: float(row[b]))
        want = float(np.clip(acc, -IDMVehicle.ACC_MAX, IDMVehicle.ACC_MAX)) / cfg.highway.cell_m
        levels = {0: v, 1: min(v + 1, top), 2: max(v - 1, 0)}
        assert abs(levels[speed_b] - v - want) <= min(abs(levels[b] - v - want) for b in (0, 1, 2)) + 1e-9
        checked += 1
    assert checked >= 15 and merges > 0
    s = state_index(sc, (20, 1, 3))  # no ramp lane at 20: right keeps her lane, so it scores as keep
    assert float(g[s, 0, RIGHT]) == pytest.approx(float(g[s, 0, KEEP]))
