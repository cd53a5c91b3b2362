"""Typed configuration: SPEC defaults, file loading, overrides, and one-line refusals naming the field."""
import json

import pytest

import torchstack
from torchstack.config import Config, ConfigError, config_from_dict, load_config


def test_defaults_are_the_paper_scenario():
    c = torchstack.ScenarioConfig()
    assert (c.positions, c.lanes, c.velocities) == (10, 3, 3)
    assert c.obstacles == ((3, 0), (4, 1), (8, 1)) and c.goal == (9, 0, 0)
    assert c.horizon == 5 and c.sigma == (1, 0, 0, 1, 0)
    assert (c.lam, c.gamma, c.terminal_reward, c.seed) == (10.0, 0.7, 5.0, 768432)
    assert c.type_probs == (0.2, 0.3, 0.1, 0.2, 0.2) and c.num_types == 5
    assert c.driver_types[2].c1 == (1.5, 0.1) and c.driver_types[3].c4 == 1.0
    t = Config().train
    assert (t.iterations, t.alpha, t.beta, t.tasks_per_batch, t.train_trees, t.test_trees) == \
        (1500, 0.01, 0.04, 5, 10, 5)
    a = Config().adapt
    assert (a.iterations, a.trees, a.alpha) == (20, 10, 0.01)


def test_defaults_assist_and_the_paper_preset_is_the_papers_exact_setting():
    """SPEC 11: arrival and the residual model by default; configs/paper.toml is the paper's setting
    (tabular, terminal, the paper's step sizes) on the scenario of SPEC 1, nothing else changed."""
    from pathlib import Path
    c = Config()
    assert c.scenario.goal_reward == "arrival" and c.train.model == "residual"
    paper = load_config(Path(__file__).resolve().parents[2] / "configs" / "paper.toml")
    assert paper.scenario.goal_reward == "terminal" and paper.train.model == "tabular"
    assert (paper.train.alpha, paper.train.beta, paper.train.iterations, paper.adapt.alpha) == (0.01, 0.04, 1500, 0.01)
    import dataclasses
    assert dataclasses.replace(paper.scenario, goal_reward="arrival", crash_cost="distance") == c.scenario
    assert paper.scenario.crash_cost == "paper"  # SPEC 3's costs as written (the default: SPEC 14's)
    assert dataclasses.replace(paper.train, model="residual") == c.train
    assert paper.adapt.plan_choice == "adapted"  # Alg. 3 as in the paper (the default: guarded, issue 29)
    assert dataclasses.replace(paper.adapt, plan_choice="guarded") == c.adapt


def test_json_and_toml_files_and_overrides(tmp_path):
    j = tmp_path / "c.json"
    j.write_text(json.dumps({"lam": 5, "obstacles": [[2, 1]], "train": {"iterations": 7}}))
    c = load_config(j, ["gamma=0.9", "train.alpha=0.02", "goal_reward=arrival"])
    assert c.scenario.lam == 5.0 and c.scenario.obstacles == ((2, 1),)
    assert c.scenario.gamma == 0.9 and c.train.iterations == 7 and c.train.alpha == 0.02
    assert c.scenario.goal_reward == "arrival"
    t = tmp_path / "c.toml"
    t.write_text('positions = 12\ngoal = [11, 0, 0]\n[[driver_types]]\nname = "solo"\nc1 = [1, 0]\n'
                 'c2 = [0.5, 1, 1.5]\n[train]\nfirst_order = true\n')
    c = load_config(t, ["type_probs=[1.0]"])
    assert c.scenario.positions == 12 and c.scenario.driver_types[0].name == "solo"
    assert c.train.first_order is True


def test_round_trip_through_dict():
    c = load_config(None, ["lam=3", "adapt.iterations=4", "solver.grid=float32", "solver.lp_from=Infinity"])
    assert config_from_dict(json.loads(json.dumps(c.to_dict()))) == c


def test_the_solver_table_is_the_leader_solvers_options():
    """Issue 20: [solver] defaults are the solver's own (the settings docs/results.md was computed
    with), and each key reaches LeaderSolverOptions."""
    import math

    import torch

    from torchstack.game.solver import LeaderSolverOptions
    assert LeaderSolverOptions.from_config(Config().solver) == LeaderSolverOptions()
    o = LeaderSolverOptions.from_config(load_config(None, [
        "solver.grid=float32", "solver.tolerance=1e-9", "solver.iterations=12", "solver.top_k=6", "solver.basins=0",
        "solver.pool=64", "solver.resolution=8", "solver.lp_from=Infinity"]).solver)
    assert (o.grid_dtype, o.tolerance, o.iterations, o.top_k, o.basins, o.pool, o.resolution) == \
        (torch.float32, 1e-9, 12, 6, 0, 64, 8) and math.isinf(o.lp_from)


@pytest.mark.parametrize("raw, message", [
    ({"sigma": [1, 0, 1]}, r"^sigma: expected 5 values"),
    ({"sigma": [1, 0, 2, 0, 0]}, r"^sigma: values must be 0 or 1"),
    ({"obstacles": [[3, 0], [4, 5]]}, r"^obstacles\[1\]: \[4, 5\] is off the road"),
    ({"goal": [10, 0, 0]}, r"^goal: \[10, 0, 0\] is off the road"),
    ({"goal": [3, 0, 0]}, r"^goal: \[3, 0, 0\] is an obstacle cell"),
    ({"type_probs": [0.5, 0.5, 0.1, 0.1, 0.1]}, r"^type_probs: must sum to 1"),
    ({"type_probs": [0.5, 0.5]}, r"^type_probs: expected 5 values"),
    ({"lam": 0}, r"^lam: expected lambda > 0"),
    ({"lam": -2}, r"^lam: expected lambda > 0"),
    ({"gamma": 0}, r"^gamma: expected 0 < gamma <= 1"),
    ({"gamma": 1.5}, r"^gamma: expected 0 < gamma <= 1"),
    ({"colour": "red"}, r"^unknown key 'colour'"),
    ({"train": {"itters": 3}}, r"^train: unknown key 'itters'"),
    ({"train": {"model": "neural"}}, r"^train.model: expected one of 'residual', 'features', 'tabular', got 'neural'"),
    ({"train": {"trust_region": -1}}, r"^train.trust_region: expected a number >= 0, got -1"),
    ({"train": {"residual_penalty": 1.0}}, r"^train.residual_alpha 10 x train.residual_penalty 1 must be below 2"),
    ({"train": {"residual_penalty": 0.1}, "adapt": {"residual_alpha": 30}},
     r"^adapt.residual_alpha 30 x train.residual_penalty 0.1 must be below 2"),
    ({"leader_costs": {"c1": [0, 0], "c2": [1, 1, 1], "c9": 1}}, r"^leader_costs: unknown key 'c9'"),
    ({"driver_types": [{"c1": [1, 0, 3], "c2": [1, 1, 1]}], "type_probs": [1.0]},
     r"^driver_types\[0\]\.c1: expected 2 values"),
    ({"lam": "high"}, r"^lam: expected a number"),
    ({"goal_reward": "sometimes"}, r"^goal_reward: expected 'terminal' or 'arrival'"),
    ({"train": {"alpha": -1}}, r"^train\.alpha: expected a number > 0"),
    ({"train": {"driver_action": "guess"}}, r"^train\.driver_action: expected 'argmax' or 'sample'"),
    ({"solver": {"grid": "float16"}}, r"^solver\.grid: expected one of 'float64', 'float32', got 'float16'"),
    ({"solver": {"tolerance": 0}}, r"^solver\.tolerance: expected a number in \(0, 1\)"),
    ({"solver": {"top_k": 0}}, r"^solver\.top_k: expected a positive integer"),
    ({"solver": {"basins": -1}}, r"^solver\.basins: expected an integer >= 0"),
    ({"solver": {"resolution": 40}}, r"^solver\.resolution: expected 0 \(automatic\) to 20"),
    ({"solver": {"lp_from": -1}}, r"^solver\.lp_from: expected a number > 0"),
    ({"solver": {"newton": 1}}, r"^solver: unknown key 'newton'"),
])
def test_invalid_values_are_refused_with_the_field_named(raw, message):
    with pytest.raises(ConfigError, match=message) as e:
        config_from_dict(raw)
    assert "\n" not in str(e.value)


def test_bad_files_are_refused(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "nope.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{lam: 3")
    with pytest.raises(ConfigError, match="could not be parsed"):
        load_config(bad)
    with pytest.raises(ConfigError, match="expected KEY=VALUE"):
        load_config(None, ["lam"])


def test_every_shipped_config_loads_and_builds_its_tables():
    """configs/*.toml: each validates, and its tables (every driver's utility) build."""
    import glob
    import os

    from torchstack.config import load_config
    from torchstack.game.scenario import build_tables
    paths = sorted(glob.glob(os.path.join(os.path.dirname(__file__), "..", "..", "configs", "*.toml")))
    assert len(paths) >= 8
    for path in paths:
        cfg = load_config(path)
        tables = build_tables(cfg.scenario)
        assert tables.driver_reward.shape[0] == cfg.scenario.num_types, path


def test_the_sumo_table_is_read_checked_and_round_trips():
    """``[sumo]`` (SPEC 21): its defaults, an override, its checks (a game step of whole SUMO steps, a lane change no
    shorter than a step, cars no longer than a cell, a known lane-change rule), and the file layout keeps it."""
    c = load_config(None, ["sumo.cell_m=6", "sumo.lane_change_duration=2"])
    assert (c.sumo.cell_m, c.sumo.step_length, c.sumo.lane_change_duration, c.sumo.lane_change) == (6.0, 0.1, 2.0,
                                                                                                    "swept_own")
    assert c.sumo.steps_per_second == 10 and config_from_dict(json.loads(json.dumps(c.to_dict()))) == c
    for bad, message in (("sumo.step_length=0.3", "whole number"), ("sumo.step_length=0", "expected a number > 0"),
                         ("sumo.lane_change_duration=0.05", "shorter than a SUMO step"),
                         ("sumo.vehicle_length=6", "longer than a cell"), ("sumo.lane_change=diagonal", "swept"),
                         ("sumo.lanes=3", "unknown key 'lanes'")):
        with pytest.raises(ConfigError, match=message):
            load_config(None, [bad])
