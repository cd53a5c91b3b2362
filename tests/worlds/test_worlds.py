"""The worlds behind one interface (torchstack.worlds): the grid is the game itself, highway-env says what it did and
where the game's prediction differs, the registry makes them by name, and one drive loop serves every world."""
import dataclasses

import pytest
import torch

from torchstack.config import KEEP, STOP, load_config
from torchstack.game.scenario import state_index, state_of
from torchstack.worlds import WORLDS, GridWorld, make_world, world_class, world_names


def test_the_grid_steps_as_the_games_tables_say():
    """Every step of the grid is next_state[x, a, b]; an obstacle cell is a crash into an obstacle that does not end the
    drive on a still road (SPEC 2: absorbing); the goal is reached on entering it; the key is the episode step."""
    config = load_config(None)
    world = GridWorld(config)
    t, gen = world.tables, torch.Generator().manual_seed(0)
    assert world.exact and world.static and not world.crash_ends
    for _ in range(200):
        x = int(torch.randint(t.num_states, (), generator=gen))
        if x in t.crash_states:
            continue
        a, b = (int(v) for v in torch.randint(6, (2,), generator=gen))
        world.reset(x)
        out = world.step(a, b)
        x2 = int(t.next_state[x, a, b])
        assert (out.state, out.predicted, world.x, world.key) == (x2, x2, x2, 1)
        assert out.crashed == (x2 in t.crash_states) and out.reached == bool(t.goal_mask[x2]) and not out.mismatch
        if out.crashed:
            assert out.crash == (tuple(state_of(config.scenario, x2)[:2]), "an obstacle")
    x = state_index(config.scenario, (2, 0, 1))  # straight into the obstacle at [3, 0]
    world.reset(x)
    assert world.step(KEEP, KEEP).crash == ((3, 0), "an obstacle")


def test_among_traffic_a_vehicle_ends_the_drive_and_plans_see_its_step():
    """Among the scenario's traffic a move that meets a vehicle is a crash into a vehicle (SPEC 14's collision rule),
    a crash ends the drive, and the key of what a plan sees is the episode step (the road's stage tables)."""
    config = load_config(None, ["traffic=[[4,0,0]]", "obstacles=[]"])
    world = GridWorld(config)
    assert not world.static and world.crash_ends
    world.reset(state_index(config.scenario, (2, 0, 2)))
    assert world.vehicles() == ((4, 0, 0),)
    out = world.step(KEEP, KEEP)
    assert out.crashed and out.crash[1] == "a vehicle"
    assert bool(world.road.stages(0).collide[0, state_index(config.scenario, (2, 0, 2)), KEEP, KEEP])
    world.reset(state_index(config.scenario, (0, 1, 0)))
    world.step(STOP, STOP)
    assert world.key == 1 and world.road.stages(world.key).step == 1


def test_the_registry_makes_worlds_by_name():
    assert world_names() == tuple(WORLDS) and {"grid", "highway", "sumo"} <= set(WORLDS)
    assert isinstance(make_world("grid", load_config(None)), GridWorld)
    with pytest.raises(ValueError, match="unknown world 'sumo-x'"):
        world_class("sumo-x")


@pytest.mark.parametrize("name, module", [("highway", "highway_env"), ("sumo", "libsumo")])
def test_a_missing_optional_extra_is_one_line_with_its_install_command(monkeypatch, name, module):
    """A world whose simulator is not installed says how to install it; the commands print it in one line."""
    import importlib

    from torchstack.cli import UsageError, world_of
    real = importlib.import_module

    def fake(path, *a, **k):
        if path == f"torchstack.worlds.{name}":
            raise ImportError(f"No module named {module!r}")
        return real(path, *a, **k)
    monkeypatch.setattr(importlib, "import_module", fake)
    with pytest.raises(UsageError, match=rf"pip install -e '\.\[{name}\]'"):
        world_of(name, load_config(None))


def test_highway_env_says_where_it_took_the_car_and_what_the_game_predicted():
    """A step in highway-env: its next state is the abstraction of the ego it returns, the mismatch names what
    differs from the game's prediction; straight into an obstacle it crashes into the obstacle, which ends the drive;
    its own driver (autopilot, the idm scheme) moves the ego and says which action pair stands for its move."""
    pytest.importorskip("highway_env")
    config = load_config(None, ["positions=12", "goal=[11,0,0]", "obstacles=[[6,1]]"])
    world = make_world("highway", config)
    assert not world.exact and world.static and world.crash_ends and world.own_schemes == ("idm",)
    sc = world.tables.config
    try:
        x = world.reset(state_index(sc, (0, 1, 2)), seed=0)
        assert state_of(sc, x) == (0, 1, 2) and world.vehicles() == ()
        outs = [world.step(KEEP, KEEP) for _ in range(3)]
        assert [state_of(sc, o.state)[:2] for o in outs[:2]] == [(2, 1), (4, 1)] and not outs[0].mismatch
        assert outs[2].crashed and outs[2].crash == ((6, 1), "an obstacle") and outs[2].done
        world.reset(state_index(sc, (0, 0, 1)), seed=0, autopilot=True)
        out = world.step(None, None)
        a, b = out.actions
        y, v = state_of(sc, world.trail[0])[1:]
        from torchstack.game.swept import combined_targets
        assert out.mismatch or combined_targets(sc, y, v, a, b) == tuple(state_of(sc, out.state)[1:])
    finally:
        world.close()


def test_one_drive_loop_for_every_world():
    """The same assistant and driver drive in the grid and in highway-env on an empty road, and the drives are the
    same step for step (the abstraction holds there); the episode keeps the world's mismatch and seconds."""
    pytest.importorskip("highway_env")
    from torchstack.drive.planning import PlanAssistant, Plans, drive, planner_of
    config = load_config(None, ["obstacles=[]", "positions=10", "goal=[9,0,0]"])
    highway = make_world("highway", config)
    grid = GridWorld(dataclasses.replace(config, scenario=highway.tables.config), tables=highway.tables)
    start, k = state_index(highway.tables.config, (0, 1, 0)), 2
    eps = []
    for world in (grid, highway):
        plans = Plans.of(planner_of("oracle", world.tables, k), k, world, config)
        eps.append(drive(world, PlanAssistant(plans), k, start, seed=0, max_steps=config.step_limit))
    highway.close()
    assert eps[0].states == eps[1].states and eps[0].rewards == pytest.approx(eps[1].rewards) and eps[1].reached
    assert not any(eps[1].mismatch) and eps[1].seconds > 0 and len(eps[1].mismatch) == eps[1].steps


def test_a_goal_region_is_reached_on_entering_it_at_any_speed():
    """SPEC 20: on the shipped exit-lane road the goal is the exit's last stretch at any speed: the grid says
    ``reached`` on the first step into it, whatever the speed, the drive ends there with q paid once, and the
    road goes on beyond it (a step past the region is no goal)."""
    from torchstack.drive.planning import make_plan, run_episode
    config = load_config("configs/exit_lane.toml")
    sc, world = config.scenario, GridWorld(config)
    t = world.tables
    for pyv, a, reached in (((7, 0, 2), KEEP, True), ((8, 0, 1), KEEP, True), ((9, 1, 1), 4, True),
                            ((11, 0, 0), KEEP, True), ((8, 1, 2), KEEP, False), ((6, 1, 2), 4, False)):
        world.reset(state_index(sc, pyv))
        assert world.step(a, KEEP).reached == reached, pyv
    world.reset(state_index(sc, (11, 1, 2)))
    out = world.step(KEEP, KEEP)
    assert not out.reached and state_of(sc, out.state)[0] == 13  # past the exit the road goes on
    k = 1  # the racer, with her own utility as the plan's model: she takes the exit
    plan = make_plan(t, t.driver_reward[k], k)
    ep = run_episode(t, plan, k, state_index(sc, sc.driver_types[k].start), max_steps=config.step_limit)
    p, y, v = state_of(sc, ep.states[-1])
    assert ep.reached and (p, y) in set(sc.goal_cells()) and v > 0
    assert not any(bool(t.goal_mask[s]) for s in ep.states[:-1])
    g = t.driver_reward[k]
    stages = sum(float(g[x, a, b]) for x, a, b in zip(ep.states, ep.leader_actions, ep.driver_actions))
    assert abs(ep.total_reward - (stages + sc.terminal_reward)) < 1e-9
