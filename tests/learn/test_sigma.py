"""Drivers with their own decision indicators (SPEC 17, issue 29 item 1): ``driver_types[].sigma``,
validated once; her trees, her answers in the env, the oracle and the online drive honour it; a driver
whose sigma is the scenario's is today's driver bit for bit."""

import pytest
import torch

from torchstack.config import KEEP, AdaptConfig, ConfigError, OnlineConfig, load_config
from torchstack.drive.planning.plans import make_plan
from torchstack.game.scenario import build_tables, state_index
from torchstack.learn.data import generate_trees

TYPE = {"c1": [1.5, 0.1], "c2": [1.5, 2.5, 1.5]}


def scenario_with(*sigmas):
    types = [{"name": f"t{i}", **TYPE, **({} if s is None else {"sigma": list(s)})} for i, s in enumerate(sigmas)]
    import json
    return load_config(None, [f"driver_types={json.dumps(types)}",
                              f"type_probs={json.dumps([1 / len(types)] * len(types))}"])


def test_her_sigma_is_validated_in_one_line_and_defaults_to_the_scenarios():
    cfg = scenario_with(None, (1, 1, 1, 1, 1))
    assert cfg.scenario.driver_sigma(0) == cfg.scenario.sigma and cfg.scenario.driver_sigma(1) == (1, 1, 1, 1, 1)
    assert "sigma" not in cfg.to_dict()["driver_types"][0]  # files written before the key compare equal
    for bad in ((1, 1), (1, 2, 0, 0, 0)):
        with pytest.raises(ConfigError, match=r"driver_types\[0\]\.sigma"):
            scenario_with(bad)


def test_her_trees_say_keep_where_her_sigma_is_0_and_her_own_scenario_sigma_changes_nothing():
    cfg = scenario_with(None, tuple(load_config().scenario.sigma), (1, 0, 0, 0, 0))
    tables = build_tables(cfg.scenario)
    trees = [generate_trees(tables, k, 40, torch.Generator().manual_seed(0)) for k in range(3)]
    for f in ("t", "state", "leader", "action"):
        assert torch.equal(getattr(trees[0], f), getattr(trees[1], f)), f  # sigma = the scenario's: the same trees
    distracted = trees[2]
    assert bool((distracted.action[distracted.t == 3] == KEEP).all())  # her sigma(3) = 0
    assert not bool((trees[0].action[trees[0].t == 3] == KEEP).all())  # the scenario's sigma(3) = 1: she decides


def test_the_env_the_plan_and_the_oracle_honour_her_sigma():
    """Her answer is keep everywhere where her sigma(0) = 0 (env and plan); the oracle that knows her sigma
    plans differently from one that assumes the scenario's for a driver who decides at every stage."""
    import gymnasium

    import torchstack.drive.envs.assistive  # noqa: F401
    cfg = scenario_with((0, 0, 0, 0, 0), (1, 1, 1, 1, 1))
    tables = build_tables(cfg.scenario)
    plan = make_plan(tables, tables.driver_reward[0], 0)
    assert bool((plan.driver_response.argmax(-1) == KEEP).all())
    env = gymnasium.make("torchstack/AssistiveDriving-v0", config=cfg, driver_type=1, driver="sample")
    env.reset(seed=0)
    assert all(env.step(a)[4]["driver_action"] == KEEP for a in (1, 3, 0, 4))
    knows = make_plan(tables, tables.driver_reward[1], 1, sigma=cfg.scenario.driver_sigma(1))
    assumes = make_plan(tables, tables.driver_reward[1], 1)
    assert not torch.equal(knows.leader_policy, assumes.leader_policy)


def test_a_driver_who_never_decides_plays_keep_in_the_online_drive():
    from torchstack.drive.online.assistant import OnlineAssistant
    from torchstack.learn.features import true_coefficients
    from torchstack.learn.models import driver_model
    cfg = scenario_with((0, 0, 0, 0, 0), None)
    tables = build_tables(cfg.scenario)
    model = driver_model("features", tables)
    a = OnlineAssistant(tables, model, true_coefficients(tables)[1], OnlineConfig(explore="none"), AdaptConfig())
    ep = a.drive(0, state_index(cfg.scenario, (0, 0, 0)), max_steps=6)
    assert ep.driver_actions and all(b == KEEP for b in ep.driver_actions)
    assert len(a.rows) == ep.steps  # the planner assumes the scenario's sigma(0) = 1, so it learns from her keeps
