"""SPEC 20 at the config edge: the goal's forms and lanes over a stretch, each checked once with one line."""
import json

import pytest

from torchstack.checkpoint import data_key
from torchstack.config import ConfigError, GoalRanges, config_from_json_dict, goal_text, load_config

EXIT = ["positions=12", "lane_extents=[[0,11],[0,11],[4,7]]", "obstacles=[[3,0]]"]
"""A road with an exit lane (lane 2) from position 4 to 7."""


def test_the_goal_forms_load_and_write_back(tmp_path):
    """Each form loads into its stored form, is written back as the file wrote it (a checkpoint's config), and
    reloads to the same config."""
    cases = {
        "[9, 0]": ((9, 0), "[9, 0]"),
        "[[9, 0], [9, 2, 1]]": (((9, 0), (9, 2, 1)), "[[9, 0], [9, 2, 1]]"),
        "{lanes = [0, 1], positions = [9, 9]}": (GoalRanges((0, 1), (9, 9)), "lanes 0..1, positions 9..9"),
        "{lanes = [2, 2], positions = [5, 9], speeds = [0, 1]}": (GoalRanges((2, 2), (5, 9), (0, 1)),
                                                                  "lanes 2..2, positions 5..9, speeds 0..1"),
    }
    for i, (toml, (stored, text)) in enumerate(cases.items()):
        path = tmp_path / f"goal{i}.toml"
        path.write_text(f"goal = {toml}\n")
        cfg = load_config(path)
        assert cfg.scenario.goal == stored and goal_text(cfg.scenario.goal) == text
        again = config_from_json_dict(json.loads(json.dumps(cfg.to_dict())))
        assert again == cfg
    assert load_config(None, ["goal=[9,0,0]"]).scenario.goal == (9, 0, 0)
    assert load_config(None, ['goal={"lanes": [0, 1], "positions": [9, 9]}']).scenario.goal == GoalRanges((0, 1),
                                                                                                             (9, 9))


def test_a_region_names_each_cell_of_its_ranges():
    sc = load_config(None, [*EXIT, 'goal={"lanes": [1, 2], "positions": [6, 7]}']).scenario
    assert sc.goal_cells() == ((6, 1), (6, 2), (7, 1), (7, 2))
    assert sc.goal_entries() == ((6, 1, None), (6, 2, None), (7, 1, None), (7, 2, None))
    assert [sc.on_road(p, 2) for p in range(12)] == [False] * 4 + [True] * 4 + [False] * 4


def test_existing_configs_are_written_and_keyed_as_before():
    """A config without the new keys writes its file as before (no ``lane_extents``, the goal [p, y, v]), so its
    cached trees keep their names (the keys of the tree files written before SPEC 20)."""
    before = {None: "3ccfacb05192d5f1", "configs/paper.toml": "28bcd70f7b137f69",
              "configs/traffic.toml": "a2e15dd197d8022e", "configs/four_lanes.toml": "46dfaeeaa6503c5a"}
    for path, key in before.items():
        cfg = load_config(path)
        d = cfg.to_dict()
        assert "lane_extents" not in d and len(d["goal"]) == 3
        assert data_key(cfg) == key, path
    whole = load_config(None, ["lane_extents=[[0,9],[0,9],[0,9]]"])
    assert whole.to_dict()["lane_extents"] == [[0, 9], [0, 9], [0, 9]] and data_key(whole) != before[None]


@pytest.mark.parametrize("overrides, message", [
    (["goal=[10,0]"], r"^goal: \[10, 0\] is off the road \(p in 0\.\.9, y in 0\.\.2\)$"),
    (["goal=[9,0,3]"], r"^goal: \[9, 0, 3\] is off the road \(p in 0\.\.9, y in 0\.\.2, v in 0\.\.2\)$"),
    (["goal=[4,1]"], r"^goal: \[4, 1\] is an obstacle cell$"),
    (['goal={"lanes": [0, 1], "positions": [8, 9]}'], r"^goal: \[8, 1\] is an obstacle cell$"),
    (['goal=[[9,0],[3,0,1]]'], r"^goal: \[3, 0, 1\] is an obstacle cell$"),
    (["goal=[]"], r"^goal: the list of cells is empty$"),
    (['goal={"lanes": [1, 0], "positions": [8, 9]}'], r"^goal\.lanes: \[1, 0\] is empty \(first > last\)$"),
    (['goal={"lanes": [0, 1]}'], r"^goal\.positions: missing"),
    (['goal={"lanes": [0, 1], "positions": [9, 9], "speed": [0, 0]}'], r"^goal: unknown key 'speed'"),
    (['goal={"lanes": [0], "positions": [9, 9]}'], r"^goal\.lanes: expected \[first, last\]"),
    (["goal=[9]"], r"^goal: expected a cell \[p, y\] or a state \[p, y, v\]"),
    (["goal=[[9,0],5]"], r"^goal: expected \[p, y, v\], \[p, y\]"),
    (["goal=[[9,0],[9,1,0,0]]"], r"^goal\[1\]: expected a cell \[p, y\] or a state"),
    (["goal=[9.0,0]"], r"^goal: expected a cell"),
    (["goal=north"], r"^goal: expected"),
    (["lane_extents=[[0,9],[0,9]]"], r"^lane_extents: expected 3 values \[first, last\] \(one per lane\), got 2$"),
    (["lane_extents=[[0,9],[0,9],[5]]"], r"^lane_extents\[2\]: expected \[first, last\]"),
    (["lane_extents=[[0,9],[0,9],[6,5]]"], r"^lane_extents\[2\]: \[6, 5\] is not a stretch of the road"),
    (["lane_extents=[[0,9],[0,9],[5,12]]"], r"^lane_extents\[2\]: \[5, 12\] is not a stretch of the road"),
    ([*EXIT, "goal=[9,2]"], r"^goal: \[9, 2\] is off the road \(lane 2 exists at positions 4\.\.7\)$"),
    ([*EXIT, 'goal={"lanes": [1, 2], "positions": [7, 8]}'], r"^goal: \[8, 2\] is off the road \(lane 2 exists"),
    ([*EXIT, "goal=[11,0,0]", "obstacles=[[2,2]]"], r"^obstacles\[0\]: \[2, 2\] is off the road \(lane 2 exists "
                                                    r"at positions 4\.\.7\)$"),
    ([*EXIT, "goal=[11,0,0]", "traffic=[[8,2,1]]"], r"^traffic\[0\]: \[8, 2, 1\] is off the road"),
    (['goal={"lanes": [0, 1], "positions": [9, 9]}', "traffic=[[9,1,0]]"], r"^traffic\[0\]: \[9, 1, 0\] is on the "
                                                                            r"goal cell$"),
    ([*EXIT, "goal=[11,0,0]", "type_probs=[1.0]",
      'driver_types=[{"c1": [0.5, 0.01], "c2": [0.5, 1, 1.5], "start": [1, 2, 0]}]'],
     r"^driver_types\[0\]\.start: \[1, 2, 0\] is off the road \(lane 2 exists at positions 4\.\.7\)$"),
])
def test_bad_goals_and_lanes_are_refused_in_one_line(overrides, message):
    with pytest.raises(ConfigError, match=message) as e:
        load_config(None, overrides)
    assert "\n" not in str(e.value)


def test_the_shipped_exit_lane_config():
    """``configs/exit_lane.toml``: one lane exists over a stretch only, and the goal region is on it."""
    sc = load_config("configs/exit_lane.toml").scenario
    assert isinstance(sc.goal, GoalRanges)
    exits = [y for y in range(sc.lanes) if sc.lane_extent(y) != (0, sc.positions - 1)]
    assert len(exits) == 1
    first, last = sc.lane_extent(exits[0])
    assert 0 < first and last < sc.positions - 1
    assert all(y == exits[0] and first <= p <= last for p, y in sc.goal_cells())
