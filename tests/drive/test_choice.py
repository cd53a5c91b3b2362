"""Issue 29, item 4: the guarded choice between the meta and the adapted plan (torchstack.drive.planning.choice)."""
import pytest
import torch

import torchstack
from torchstack.checkpoint import CheckpointError, load_checkpoint, model_checkpoint, save_atomic
from torchstack.config import ConfigError, load_config
from torchstack.config.loading import config_from_json_dict
from torchstack.drive.planning.choice import (
    closed_loop,
    guard_adaptation,
    guarded_choice,
    model_response,
    path_point,
    plan_values,
)
from torchstack.drive.planning.drives import run_episode
from torchstack.drive.planning.plans import make_plan
from torchstack.drive.planning.starts import start_states
from torchstack.learn.features import true_coefficients
from torchstack.learn.models import driver_model


@pytest.fixture(scope="module")
def tables():
    return torchstack.build_tables()


def _residual(tables, k):
    """The residual model at driver k's own coefficients (r = 0)."""
    model = driver_model("residual", tables)
    return model, (true_coefficients(tables)[k], torch.zeros_like(tables.leader_reward))


def test_the_closed_loop_of_every_start_is_run_episode_from_each(tables):
    k, steps = 1, 15
    noisy = tables.driver_reward[k] + torch.randn(tables.driver_reward[k].shape,
                                                  generator=torch.Generator().manual_seed(3))
    for model in (noisy, tables.driver_reward[k], None):  # a plan for another utility, the oracle's, driver-only
        plan = make_plan(tables, model, k)
        values, reached = closed_loop(tables, plan.leader_policy, plan.driver_response, tables.driver_reward[k], steps)
        for x in range(tables.config.num_states):
            ep = run_episode(tables, plan, k, x, steps)
            assert values[x].item() == pytest.approx(ep.total_reward, abs=1e-12), x
            assert bool(reached[x]) == ep.reached, x


def test_her_answer_under_her_own_utility_is_make_plans(tables):
    k = 3
    plan = make_plan(tables, tables.driver_reward[0], k)
    y = model_response(tables, tables.driver_reward[k], plan.leader_policy, tables.config.driver_sigma(k))
    assert torch.equal(y, plan.driver_response)


def test_guarded_choice_takes_the_best_and_the_adapted_plan_on_a_tie():
    assert guarded_choice(torch.tensor([1.0, 0.5])) == 0
    assert guarded_choice(torch.tensor([0.5, 1.0])) == 1
    assert guarded_choice(torch.tensor([1.0, 1.0])) == 1


@pytest.mark.parametrize("k", [0, 3, 4])  # type 4: another plan is better for her
def test_judged_by_her_own_model_the_guard_takes_the_plan_she_does_better_with(tables, k):
    """With the adapted model at her own coefficients (her utility) and another type's as the meta model, the
    guard's choice among the plans of the models at kappa = 0, 1/2, 1 of the way is the plan of the highest
    mean reward over every start, driven by run_episode with her true answers (brute force)."""
    model, mine = _residual(tables, k)
    _, other = _residual(tables, (k + 1) % 5)
    assert torch.allclose(model.utility(mine), tables.driver_reward[k])
    steps = tables.config.horizon * 3
    policy_of = lambda p: make_plan(tables, model.utility(p), k, terminal="team").leader_policy  # noqa: E731
    kappa, chosen, values = guard_adaptation(tables, model, other, mine, policy_of, steps, points=3)
    starts = start_states(tables)
    truth = []
    for c in (0.0, 0.5, 1.0):
        p = path_point(other, mine, c)
        assert torch.allclose(p[0], other[0] + c * (mine[0] - other[0]))
        plan = make_plan(tables, model.utility(p), k, terminal="team")
        truth.append(sum(run_episode(tables, plan, k, x, steps).total_reward for x in starts) / len(starts))
    assert values.tolist() == pytest.approx(truth, abs=1e-9)
    best = max(i for i, v in enumerate(truth) if v >= max(truth))
    assert kappa == (0.0, 0.5, 1.0)[best]
    assert torch.equal(chosen[0], path_point(other, mine, kappa)[0])
    same, _, v = guard_adaptation(tables, model, mine, mine, policy_of, steps, points=2)
    assert same == 1.0 and v[0] == v[1]


def test_plan_values_count_the_starts_that_reach_the_goal(tables):
    k = 0
    driver_only = make_plan(tables, None, k)
    oracle = make_plan(tables, tables.driver_reward[k], k, terminal="team")
    starts = torch.tensor(start_states(tables))
    _, reached = plan_values(tables, [driver_only.leader_policy, oracle.leader_policy], tables.driver_reward[k],
                             tables.config.driver_sigma(k), starts, 15)
    brute = [sum(run_episode(tables, p, k, int(x), 15).reached for x in starts) / len(starts)
             for p in (driver_only, oracle)]
    assert reached.tolist() == pytest.approx(brute)
    assert reached[1] > reached[0]


def test_plan_choice_is_validated_and_old_files_keep_alg_3():
    with pytest.raises(ConfigError, match="adapt.plan_choice"):
        load_config(None, ["adapt.plan_choice=sometimes"])
    with pytest.raises(ConfigError, match="adapt.plan_candidates"):
        load_config(None, ["adapt.plan_candidates=1"])
    assert load_config(None).adapt.plan_choice == "guarded"
    assert load_config("configs/paper.toml").adapt.plan_choice == "adapted"
    d = load_config(None).to_dict()
    d["adapt"].pop("plan_choice")
    assert config_from_json_dict(d).adapt.plan_choice == "adapted"  # a checkpoint from before the choice existed


def test_an_adapted_checkpoint_whose_guarded_plan_is_another_models_plans_with_it(tables, tmp_path):
    """load_assistant of an adapted checkpoint whose guarded plan is the model kappa < 1 of the way announces that
    model's plan (its plan_utility and plan_sigma); a damaged choice is refused in one line."""
    from torchstack.assistants import load_assistant
    config = load_config(None)
    model, mine = _residual(tables, 2)
    _, meta = _residual(tables, 0)
    half = path_point(meta, mine, 0.5)
    extra = dict(plan_kappa=0.5, plan_utility=model.utility(half).detach(),
                 plan_sigma=torch.tensor([float(s) for s in config.scenario.sigma]))
    path = tmp_path / "a.pt"
    save_atomic(model_checkpoint("adapted", config, model, mine, driver_type=3, **extra), str(path))
    a = load_assistant(str(path))
    assert a.plan_kappa == 0.5
    assert torch.equal(a.utility, model.utility(half))
    assert torch.equal(a.params[0], mine[0])  # her adapted coefficients stay in the file
    same = tmp_path / "c.pt"
    save_atomic(model_checkpoint("adapted", config, model, mine, plan_kappa=1.0), str(same))
    assert torch.equal(load_assistant(str(same)).utility, model.utility(mine))
    for n, bad in enumerate(({"plan_kappa": 0.0}, {**extra, "plan_kappa": 1.5}, {**extra,
                                                                                 "plan_utility": torch.ones(3)})):
        p = tmp_path / f"b{n}.pt"
        save_atomic(model_checkpoint("adapted", config, model, mine, **bad), str(p))
        with pytest.raises(CheckpointError, match="damaged plan choice"):
            load_checkpoint(str(p))


def test_load_assistant_adapted_under_the_guard_plans_with_the_chosen_model(tables, tmp_path):
    """load_assistant(adapt=True) adapts (Alg. 3), then announces the plan of the model plan_kappa of the way
    from the meta parameters to the adapted ones; with plan_choice = adapted, the adapted model's."""
    import dataclasses

    from torchstack.assistants import load_assistant
    config = load_config(None, ["train.trees_per_type=60", "adapt.held_out_trees=10", "adapt.iterations=3"])
    model, meta = _residual(tables, 0)
    path = tmp_path / "meta.pt"
    save_atomic(model_checkpoint("meta", config, model, meta), str(path))
    a = load_assistant(str(path), driver_type=3, adapt=True, data_dir=str(tmp_path / "data"), config=config)
    assert a.plan_kappa in (0.0, 0.25, 0.5, 0.75, 1.0)
    assert torch.allclose(a.utility, model.utility(path_point(meta, a.params, a.plan_kappa)))
    plain = dataclasses.replace(config, adapt=dataclasses.replace(config.adapt, plan_choice="adapted"))
    b = load_assistant(str(path), driver_type=3, adapt=True, data_dir=str(tmp_path / "data"), config=plain)
    assert b.plan_kappa is None and torch.equal(b.utility, model.utility(b.params))
    assert torch.equal(b.params[0], a.params[0])  # the same adaptation either way
