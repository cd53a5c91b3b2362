"""Eclipse SUMO as a world (SPEC 21): the road a scenario makes there, the ego driven by both players'
actions, SUMO's collisions where the game says, the lane changes the bridge refuses (standing still) and the ones
SUMO refuses (no gap), and one simulation per process (libsumo)."""
import dataclasses
import gc
import os
import tempfile

import pytest

from torchstack.config import KEEP, LEFT, RIGHT, load_config
from torchstack.drive.planning import PlanAssistant, Plans, drive, make_plan, planner_of, run_episode
from torchstack.drive.planning.starts import PAPER_STARTS
from torchstack.evaluation import DriveRecord, with_mismatch
from torchstack.game.scenario import build_tables, state_index, state_of

libsumo = pytest.importorskip("libsumo", reason="SUMO is an optional extra: pip install -e '.[sumo]'")
sumo = pytest.importorskip("torchstack.worlds.sumo")


@pytest.fixture
def world():
    """The SUMO world of a config (closed after the test)."""
    made = []

    def make(overrides):
        made.append(sumo.SumoWorld(load_config(None, overrides)))
        return made[-1]
    yield make
    for w in made:
        w.close()


def test_on_an_empty_road_every_types_drive_is_the_games_cell_for_cell(world):
    """No obstacles, no cars: the oracle's drive of each type from her start in SUMO visits the game's states step
    for step (the drive of the same plan, her own utility's under the default shield, on the game's grid), with no
    mismatch and no refusal; and a seed gives the same drive twice."""
    w = world(["obstacles=[]", "positions=14", "goal=[13,0,0]"])
    cfg = w.config
    assert w.static and not w.exact and w.crash_ends and w.tables.config.lane_change == "swept_own"
    changes = 0
    for k in range(5):
        planner = planner_of("oracle", w.tables, k)
        start = state_index(cfg.scenario, PAPER_STARTS[k])
        assistant = PlanAssistant(Plans.of(planner, k, w, cfg))
        ep = drive(w, assistant, k, start, seed=k, max_steps=cfg.step_limit)
        ref = run_episode(w.tables, assistant.plans(0, start), k, start, cfg.step_limit)  # its plan on the grid
        assert ep.states == ref.states and ep.driver_actions == ref.driver_actions, k
        assert ep.reached and not ep.crashed and not any(ep.mismatch) and ep.refused == 0 and ep.seconds > 0
        changes += w.asked
        if k == 1:
            again = drive(w, assistant, k, start, seed=k, max_steps=cfg.step_limit)
            assert again.states == ep.states and again.rewards == ep.rewards
    assert changes >= 3  # the drives change lanes in SUMO (types 2, 4, 5 start in lane 1, the goal is in lane 0)


@pytest.mark.parametrize("what", ["an obstacle", "a vehicle"])
def test_straight_into_an_obstacle_or_a_parked_car_crashes_where_the_game_says(world, what):
    """At speed 2 from [0, 1, 2] into [6, 1] (an obstacle: a SUMO vehicle on a stop; a parked car: a traffic vehicle
    at speed 0): cells 2 and 4 as the game says, then SUMO's collision in the step the game enters [6, 1], which ends
    the drive; the crash names [6, 1] and what is there. SUMO sees the contact a car length short of the cell: the
    ego's centre is still in cell 5 (the one mismatch, ``position``)."""
    w = world(["positions=12", "goal=[11,0,0]",
               *(["obstacles=[[6,1]]"] if what == "an obstacle" else ["obstacles=[]", "traffic=[[6,1,0]]"])])
    sc = w.tables.config
    assert w.static == (what == "an obstacle")
    x = w.reset(state_index(sc, (0, 1, 2)))
    if what == "a vehicle":
        assert w.vehicles() == ((6, 1, 0),)
    outs = [w.step(KEEP, KEEP) for _ in range(3)]
    assert [state_of(sc, o.state) for o in outs[:2]] == [(2, 1, 2), (4, 1, 2)]
    assert not any(o.crashed or o.mismatch or o.done for o in outs[:2])
    out = outs[2]
    assert out.crashed and out.done and out.crash == ((6, 1), what) and not out.reached
    assert "crash" not in out.mismatch and out.mismatch == ("position",) and state_of(sc, out.state) == (5, 1, 2)
    keep = PlanAssistant(lambda key, x: make_plan(w.tables, None, 0))  # driver-only: the assistant keeps, and she
    ep = drive(w, keep, 0, x, max_steps=10, force=[{"step": k, "action": KEEP} for k in range(3)])
    assert ep.crashed and ep.steps == 3 and ep.crash == ((6, 1), what)  # the drive ends at the crash


def test_a_standing_lane_change_is_refused_by_the_bridge_and_never_asked_of_sumo(world):
    """Standing still, left (by either player, or both) keeps her lane, as the game's rule says: the bridge does not
    ask SUMO, which would drive the standing car sideways if asked (SPEC 21, measured)."""
    w = world(["obstacles=[]", "positions=12", "goal=[11,0,0]"])
    sc = w.tables.config
    x = w.reset(state_index(sc, (3, 0, 0)))
    for a, b in ((LEFT, KEEP), (KEEP, LEFT), (LEFT, LEFT)):
        out = w.step(a, b)
        assert out.state == out.predicted == x and not out.refused and not out.mismatch
    assert w.asked == 0
    libsumo.vehicle.changeLane(sumo.EGO, 1, 1.0)  # what SUMO does with a standing car asked to change lanes
    for _ in range(w.config.sumo.steps_per_second):
        libsumo.simulationStep()
    assert libsumo.vehicle.getLaneIndex(sumo.EGO) == 1 and libsumo.vehicle.getSpeed(sumo.EGO) == 0


def test_a_change_sumo_refuses_for_want_of_a_gap_is_refused_and_counted(world):
    """A car alongside her in the lane she changes into (both at speed 1): SUMO refuses the change (no gap), she
    drives on in her lane; the outcome is ``refused`` (the game predicted a crash: ``no crash``), and a drive
    counts it, as its record in results.json does. A gap of a metre behind her is a gap: SUMO changes lanes there
    (the game predicts a crash)."""
    w = world(["obstacles=[]", "positions=12", "goal=[11,0,0]", "traffic=[[2,1,1]]"])
    sc = w.tables.config
    start = state_index(sc, (2, 0, 1))
    w.reset(start)
    out = w.step(LEFT, KEEP)
    assert out.refused and not out.crashed and state_of(sc, out.state) == (3, 0, 1) and w.asked == 1
    assert out.mismatch == ("lane", "no crash") and w.vehicles() == ((3, 1, 1),)
    keep = PlanAssistant(lambda key, x: make_plan(w.tables, None, 0))  # driver-only: the assistant keeps
    ep = drive(w, keep, 0, start, max_steps=2, force=[{"step": 0, "action": LEFT}, {"step": 1, "action": LEFT}])
    assert ep.refused == 2 and not ep.crashed and [state_of(sc, s)[1] for s in ep.states] == [0, 0, 0]
    record = DriveRecord.of(sc, 0, "driver-only", start, ep, exact=w.exact)  # results.json's record, its summary
    assert record.to_dict()["refused"] == 2
    assert with_mismatch([{"type": 1, "scheme": "driver-only"}], [record])[0]["refused"] == 2
    behind = world(["obstacles=[]", "positions=12", "goal=[11,0,0]", "traffic=[[1,1,1]]"])
    behind.reset(start)
    out = behind.step(LEFT, KEEP)
    assert not out.refused and not out.crashed and state_of(sc, out.state) == (3, 1, 1)


def test_a_lane_change_sweeps_its_own_lanes_next_cell_in_sumo_and_swept_own_says_so(world):
    """SUMO's car keeps to its own lane for the first half of a lane change: at speed 1, right from [4, 1, 1] with
    an obstacle at [5, 1] ahead in her own lane crashes into it, which swept_own (the SUMO world's rule) predicts and
    highway-env's swept rule does not; the paper's diagonal pass (from [2, 1, 2] right between [3, 0] and [4, 1])
    crashes into [3, 0] as both swept rules say."""
    w = world(["positions=12", "goal=[11,0,0]", "obstacles=[[5,1]]"])
    sc = w.tables.config
    x = w.reset(state_index(sc, (4, 1, 1)))
    out = w.step(KEEP, RIGHT)
    assert out.crashed and out.crash == ((5, 1), "an obstacle") and "crash" not in out.mismatch
    swept = build_tables(dataclasses.replace(sc, lane_change="swept"))
    assert state_of(sc, int(w.tables.next_state[x, KEEP, RIGHT])) == (5, 1, 0)
    assert state_of(sc, int(swept.next_state[x, KEEP, RIGHT])) == (5, 0, 1)
    paper = world([])
    x = paper.reset(state_index(paper.tables.config, (2, 1, 2)))
    out = paper.step(KEEP, RIGHT)
    assert out.crashed and out.crash == ((3, 0), "an obstacle") and "crash" not in out.mismatch


def test_libsumo_runs_one_simulation_per_process(world):
    """A second world's reset closes the first one's simulation (libsumo would silently replace it): the first
    world's next step says so; reset again, it drives."""
    a = world(["obstacles=[]", "positions=12", "goal=[11,0,0]"])
    b = world(["obstacles=[]", "positions=12", "goal=[11,0,0]"])
    start = state_index(a.tables.config, (0, 0, 1))
    a.reset(start)
    a.step(KEEP, KEEP)
    b.reset(start)
    assert b.running and not a.running
    with pytest.raises(RuntimeError, match="one simulation per process"):
        a.step(KEEP, KEEP)
    a.reset(start)
    assert state_of(a.tables.config, a.step(KEEP, KEEP).state) == (1, 0, 1) and not b.running


def test_its_files_are_in_a_temporary_folder_and_go_with_it(world, tmp_path, monkeypatch):
    """The network (netconvert's), the drive's routes and the goal are written into a temporary folder, never the
    working directory, and the folder goes when the world does; a frame is a picture of the road."""
    monkeypatch.chdir(tmp_path)
    w = sumo.SumoWorld(load_config(None, ["positions=12", "goal=[11,0,0]", "traffic=[[5,2,1]]"]))
    w.reset(state_index(w.tables.config, (0, 0, 1)))
    w.step(KEEP, KEEP)
    folder = w.folder
    assert os.path.commonpath([folder, tempfile.gettempdir()]) == tempfile.gettempdir()
    assert {"road.net.xml", "drive.rou.xml", "goal.add.xml"} <= set(os.listdir(folder))
    frame = w.frame()
    assert frame.ndim == 3 and frame.shape[2] == 3 and frame.dtype.name == "uint8" and frame.std() > 0
    assert not os.listdir(tmp_path)
    w.close()
    del w
    gc.collect()
    assert not os.path.exists(folder)


def test_sumos_own_driver_drives_her_car_and_each_step_stands_for_an_action_pair(world):
    """The scheme ``sumo``: SUMO's own models (Krauss, LC2013) drive her car, no assistant. From [0, 1, 1] behind the
    obstacle [4, 1] it does not crash (it brakes or changes lanes, as SUMO's driver does); each step's outcome names
    the action pair SPEC 2 combines into its change of lane and speed (``unmatched`` where none does), which the
    drive records, and the time to collision is measured as for the assistant's drives."""
    from torchstack.drive.planning import Autopilot
    from torchstack.game.swept import combined_targets
    w = world(["positions=12", "goal=[11,0,0]", "obstacles=[[4,1]]"])
    sc = w.tables.config
    assert w.own_schemes == ("sumo",) and "identifiable" not in w.schemes
    start = state_index(sc, (0, 1, 1))
    ep = drive(w, Autopilot(), 0, start, max_steps=10)
    assert not ep.crashed and ep.steps == 10 and ep.min_ttc is not None
    states = [state_of(sc, s) for s in ep.states]
    assert states[-1][0] > 4  # past the obstacle
    for (_, y, v), (_, y2, v2), a, b, m in zip(states, states[1:], ep.leader_actions, ep.driver_actions, ep.mismatch):
        assert m == ["unmatched"] if combined_targets(sc, y, v, a, b) != (y2, v2) else m == []
    assert any(m == [] for m in ep.mismatch)


def test_a_goal_cell_at_any_speed_is_reached_on_entering_it_and_lanes_over_a_stretch_are_refused(world):
    """SPEC 20 in SUMO: with ``goal = [4, 0]`` (any speed) a car at speed 2 reaches it when SUMO puts it in [4, 0],
    moving, and the drive ends there; the goal state [4, 0, 0] of the same road is not reached by the same moves.
    ``lane_extents`` is refused in one line (SUMO's road has every lane over its whole length)."""
    w = world(["obstacles=[]", "positions=10", "goal=[4,0]"])
    sc = w.tables.config
    w.reset(state_index(sc, (0, 0, 2)))
    first, second = w.step(KEEP, KEEP), w.step(KEEP, KEEP)
    assert state_of(sc, first.state) == (2, 0, 2) and not first.reached and not first.done
    assert state_of(sc, second.state) == (4, 0, 2) and second.reached and second.done and not second.crashed
    w2 = world(["obstacles=[]", "positions=10", "goal=[4,0,0]"])
    w2.reset(state_index(w2.tables.config, (0, 0, 2)))
    assert not any(w2.step(KEEP, KEEP).reached for _ in range(2))
    with pytest.raises(sumo.ConfigError, match="lane_extents"):
        sumo.SumoWorld(load_config(None, ["lane_extents=[[0,5],[0,9],[0,9]]", "goal=[5,0,0]"]))


@pytest.mark.slow
def test_her_time_to_collision_is_sumos_and_a_drive_keeps_its_smallest(world):
    """SUMO's SSM device measures her time to collision with what is ahead: toward a standing obstacle at [6, 1] at
    5 m/s from [0, 1, 1] it is the gap over her speed at each step's end (the 30 m between centres less a 4 m car,
    less 5 m a step: 4.2, 3.2, 2.2 s), a stop keeps the drive's smallest, and a crash is 0; the record keeps the
    drive's smallest (``min_ttc``), the summary the smallest and the near misses under 1.5 s; on an empty road she
    is never on a collision course (None)."""
    from torchstack.config import STOP
    from torchstack.evaluation.records import SHORT_TTC
    w = world(["obstacles=[[6,1]]", "positions=12", "goal=[11,0,0]"])
    sc = w.tables.config
    gap = lambda k: (30 - 4 - 5 * k) / 5  # noqa: E731 - seconds to the obstacle after step k at 5 m/s
    start = state_index(sc, (0, 1, 1))
    keep = PlanAssistant(lambda key, x: make_plan(w.tables, None, 0))  # driver-only: the assistant keeps
    eps = [drive(w, keep, 0, start, max_steps=n, force=[{"step": k, "action": a} for k, a in enumerate(acts)])
           for n, acts in ((3, [KEEP] * 3), (4, [KEEP] * 3 + [STOP]), (6, [KEEP] * 6))]
    w.reset(start)
    assert [w.step(KEEP, KEEP).ttc for _ in range(3)] == pytest.approx([gap(k) for k in (1, 2, 3)], abs=1e-6)
    assert eps[0].min_ttc == eps[1].min_ttc == pytest.approx(gap(3), abs=1e-6) and not eps[1].crashed
    assert eps[2].crashed and eps[2].min_ttc == 0
    records = [DriveRecord.of(sc, 0, "driver-only", start, ep, exact=w.exact) for ep in eps]
    assert [r.to_dict()["min_ttc"] for r in records] == pytest.approx([gap(3), gap(3), 0.0])
    row = with_mismatch([{"type": 1, "scheme": "driver-only"}], records)[0]
    assert row["min_ttc"] == 0 and row["short_ttc"] == 1 and gap(3) > SHORT_TTC
    empty = world(["obstacles=[]", "positions=12", "goal=[11,0,0]"])
    ep = drive(empty, keep, 0, start, max_steps=3, force=[{"step": k, "action": KEEP} for k in range(3)])
    assert ep.min_ttc == float("inf") and DriveRecord.of(sc, 0, "driver-only", start, ep, exact=False).to_dict()[
        "min_ttc"] is None


@pytest.mark.slow
def test_sumos_own_flows_drive_with_its_models_and_the_plans_see_them(world):
    """``sumo.traffic = "flows"``: SUMO's own cars enter the road at its start during the warm-up, each of the vType
    its model was drawn for (Krauss or IDM, LC2013), and drive as SUMO's models say; she enters where no car is
    within ``clear_cells`` of her start in her lane; the plans see them (an observed road, a key a step); a seed
    gives the same traffic twice and another seed other traffic; the scenario's own traffic beside them, or a share
    outside [0, 1], is refused in one line."""
    from torchstack.config import ConfigError
    w = world(["sumo.traffic=flows", "obstacles=[]", "positions=12", "goal=[11,0,0]", "sumo.flow_per_hour=3600",
               "sumo.krauss_share=1"])
    sc = w.tables.config
    assert not w.static and w.flows
    start = state_index(sc, (2, 1, 1))

    def traffic(seed):  # the cars in sight in three steps of hers from a reset with ``seed``
        w.reset(start, seed=seed)
        cars = [v for v in libsumo.vehicle.getIDList() if v.startswith(sumo.FLOW)]
        assert cars and {libsumo.vehicle.getTypeID(v) for v in cars} == {"flow_krauss"}
        near = [v for v in cars if libsumo.vehicle.getLaneIndex(v) == 1 and
                abs(libsumo.vehicle.getLanePosition(v) - w.config.sumo.vehicle_length / 2 - 12.5) <= 2.5 * 5]
        assert not near
        keys, seen = [w.key], []
        for _ in range(3):
            out = w.step(KEEP, KEEP)
            keys.append(w.key)
            seen.append(w.vehicles())
            assert not out.crashed
        assert len(set(keys)) == 4 and any(seen)  # a new observation (stage tables) every step, cars in sight
        return seen
    first = traffic(0)
    assert traffic(0) == first and traffic(1) != first
    idm = world(["sumo.traffic=flows", "obstacles=[]", "positions=12", "goal=[11,0,0]", "sumo.krauss_share=0"])
    idm.reset(start)
    assert {libsumo.vehicle.getTypeID(v) for v in libsumo.vehicle.getIDList() if v.startswith(sumo.FLOW)} == \
        {"flow_idm"}
    with pytest.raises(ConfigError, match="traffic"):
        world(["sumo.traffic=flows", "traffic=[[2,1,1]]"])
    with pytest.raises(ConfigError, match="krauss_share"):
        load_config(None, ["sumo.krauss_share=1.5"])


@pytest.mark.slow
def test_sumos_drivers_answer_as_sumos_own_models_decide():
    """``torchstack.worlds.sumo_drivers``: at every free state of the paper's road (``swept_own``) where one answer
    of hers, the assistant keeping, gives the lane and speed that SUMO's own driver of her car (Krauss, LC2013)
    reaches in one game step, her best answer under the SUMO driver's utility is that answer (her quantal
    response's maximum); that is most states, and where her answer leads into an obstacle the utility is the
    crash's. An IDM driver with a low speed factor wants other answers somewhere."""
    from torchstack.game.swept import combined_targets
    drivers = pytest.importorskip("torchstack.worlds.sumo_drivers")
    cfg = load_config(None, ["lane_change=swept_own"])
    g = drivers.sumo_utility(cfg)
    sc, t = cfg.scenario, build_tables(cfg.scenario)
    w = sumo.SumoWorld(dataclasses.replace(cfg, sumo=dataclasses.replace(cfg.sumo, own_sigma=0.0)))
    matched = 0
    try:
        for s in range(t.num_states):
            p, y, v = state_of(sc, s)
            if (p, y) in {tuple(o) for o in sc.obstacles}:
                continue
            lane, speed = drivers.sumo_wish(w, s)
            want = (lane, min(max(int(round(speed / cfg.sumo.cell_m)), 0), sc.velocities - 1))
            answers = [b for b in range(6) if combined_targets(sc, y, v, KEEP, b) == want
                       and int(t.next_state[s, KEEP, b]) not in t.crash_states]
            if answers:
                matched += 1
                assert int(g[s, KEEP].argmax()) in answers, (state_of(sc, s), want)
            crash = [b for b in range(6) if int(t.next_state[s, KEEP, b]) in t.crash_states]
            assert all(float(g[s, KEEP, b]) == -10.0 for b in crash)
    finally:
        w.close()
    assert matched >= 40
    slow = drivers.sumo_utility(dataclasses.replace(cfg, sumo=dataclasses.replace(cfg.sumo, own_model="IDM",
                                                                                   own_speed_factor=0.5)))
    assert bool((slow.argmax(-1) != g.argmax(-1)).any())
