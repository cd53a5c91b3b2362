"""SPEC 10: the structured driver model g_w, its MAML step, adaptation, checkpoints and commands."""
import json

import pytest
import torch
from test_cli import run  # noqa: E402  (the commands as subprocesses, tests/ is on sys.path)
from torch.autograd.functional import hessian, jacobian

from torchstack.config import Config
from torchstack.game.scenario import coefficient_vector
from torchstack.learn.data import generate_dataset
from torchstack.learn.features import (
    FeatureModel,
    effective_coefficients,
    features_adapt_iteration,
    features_loss,
    features_meta_iteration,
    nearest_type,
    project,
    rows_of,
    stage_values,
    true_coefficients,
)
from torchstack.learn.meta import maml_grads, predictive_loss

LAM = 10.0


def test_g_w_is_the_reference_table_of_each_type_at_its_coefficients(paper_tables, reference):
    model = FeatureModel.of(paper_tables)
    w = true_coefficients(paper_tables)  # [5, 6], batched
    got = model.utility(w)
    want = torch.from_numpy(reference["driver_reward"])
    assert got.shape == want.shape
    assert (got - want).abs().max() < 1e-12
    leader = model.utility(coefficient_vector(paper_tables.config.leader_costs))
    assert (leader - torch.from_numpy(reference["leader_reward"])).abs().max() < 1e-12


def test_g_w_gradient_matches_finite_differences(paper_tables):
    model = FeatureModel.of(paper_tables)
    w = torch.tensor([0.7, 0.2, 0.4, 0.7, 1.3, 0.6])  # c21, c22 < 1: the obstacle term has a gradient
    weights = torch.randn(paper_tables.leader_reward.shape, generator=torch.Generator().manual_seed(0))
    f = lambda v: (model.utility(v) * weights).sum()  # noqa: E731
    g = torch.func.grad(f)(w)
    for i in range(6):
        e = torch.zeros(6)
        e[i] = 1e-6
        fd = (f(w + e) - f(w - e)) / 2e-6
        assert abs(float(g[i]) - float(fd)) < 1e-5 * max(1.0, abs(float(fd))), (i, g[i], fd)
    # at c22 >= 1 (every paper type with c22 >= 1 looks the same) the obstacle term carries no gradient in c22
    w_flat = w.clone()
    w_flat[3] = 1.5
    assert float(torch.func.grad(f)(w_flat)[3]) == 0.0
    assert torch.equal(model.utility(w_flat), model.utility(torch.cat([w_flat[:3], torch.tensor([2.5]), w_flat[4:]])))


def _task_rows(paper_tables):
    model = FeatureModel.of(paper_tables)
    d = generate_dataset(paper_tables, 20, seed=4)
    train = [d.of_trees(3, torch.arange(6)), d.of_trees(0, torch.arange(6, 12))]
    test = [d.of_trees(3, torch.arange(12, 15)), d.of_trees(0, torch.arange(15, 18))]
    w = torch.tensor([0.6, 0.05, 0.45, 0.55, 1.2, 0.5])
    VF = stage_values(paper_tables, model.utility(w))
    return model, w, rows_of(model, paper_tables, train, VF), rows_of(model, paper_tables, test, VF), train, test


def test_features_maml_gradient_equals_the_second_order_formula(paper_tables):
    """(I - alpha H_train) grad L_test(w') against torch.autograd.functional, task by task."""
    model, w, (tr, _, _), (te, _, _), _, _ = _task_rows(paper_tables)
    alpha = 0.01
    loss = lambda v, *rows: features_loss(v, *rows, model, LAM)  # noqa: E731
    for first_order in (False, True):
        grads, _ = maml_grads(loss, w.expand(2, -1), tr, te, alpha, first_order, project)
        for j in range(2):
            def rj(rows):
                return tuple(type(x)(*(t[j] for t in x)) if isinstance(x, tuple) else x[j] for x in rows)
            trj, tej = rj(tr), rj(te)
            g_tr = jacobian(lambda v: loss(v, *trj), w)
            w1 = w - alpha * g_tr
            assert bool((w1 > 0.01).all())  # the projection is inactive: the formula holds as is
            g_te = jacobian(lambda v: loss(v, *tej), w1)
            want = g_te if first_order else (torch.eye(6) - alpha * hessian(lambda v: loss(v, *trj), w)) @ g_te
            assert torch.allclose(grads[j], want, atol=1e-8, rtol=1e-7), (first_order, j, grads[j], want)
            assert bool(torch.isfinite(grads[j]).all())


def test_meta_iteration_moves_w_and_stays_in_range(paper_tables):
    model, w, _, _, train, test = _task_rows(paper_tables)
    w2, stats = features_meta_iteration(model, paper_tables, w, train, test, 0.01, 0.04, watch=[0])
    assert not torch.equal(w2, w) and bool((w2 >= project(w2)).all()) and torch.equal(project(w2), w2)
    assert stats.loss > 0 and set(stats.loss_per_type) == {0, 3}
    # far outside the valid range, the outer step is projected back
    w3, _ = features_meta_iteration(model, paper_tables, w, train, test, 0.01, 1e4)
    assert torch.equal(project(w3), w3)


def test_adaptation_recovers_the_turning_cost_of_a_careful_driver(paper_tables):
    """From the coefficients of type 1 (c4 = 0), a few steps on type-4 data raise c4 toward her 1.0
    and lower the held-out cross-entropy; the coefficient error falls."""
    model = FeatureModel.of(paper_tables)
    d = generate_dataset(paper_tables, 40, seed=9)
    mine, hold = d.select((d.driver_type == 3) & (d.tree < 30)), d.select((d.driver_type == 3) & (d.tree >= 30))
    truth = true_coefficients(paper_tables)
    w = truth[0].clone()
    w[3] = 0.8  # c22 below 1, where it has a gradient
    ce0 = predictive_loss(paper_tables, model.utility(w), hold)
    err0 = float((effective_coefficients(w) - effective_coefficients(truth[3])).norm())
    for _ in range(6):
        w = features_adapt_iteration(model, paper_tables, w, mine, 0.1)
    assert float(w[5]) > 0.3
    assert predictive_loss(paper_tables, model.utility(w), hold) < ce0
    assert float((effective_coefficients(w) - effective_coefficients(truth[3])).norm()) < err0


def test_nearest_type_and_effective_coefficients(paper_tables):
    truth = true_coefficients(paper_tables)
    for k in range(5):
        assert nearest_type(truth[k], paper_tables) == k
    eff = effective_coefficients(truth)
    assert eff[1, 2] == 1.0 and eff[1, 3] == 1.0 and eff[1, 4] == 0.0  # type 2: no obstacle term is ever active
    assert eff[3, 4] == 1.5  # type 4: c21 = 0.5 < 1, so c23 matters


# --------------------------------------------------------------------------- commands


TINY = ["--set", "train.trees_per_type=40", "--set", "adapt.held_out_trees=10", "--set", "train.checkpoint_every=2",
        "--set", "train.model=features"]


@pytest.fixture(scope="module")
def features_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("features")
    r = run("train.py", "--iters", 6, "--ckpt", d / "f.pt", "--logdir", d / "runs", "--data-dir", d / "data",
            "--no-progress", *TINY)
    assert r.returncode == 0, r.stderr
    return d, r


def test_train_features_checkpoint_and_coefficient_scalars(features_run):
    d, r = features_run
    assert "meta coefficients: c11 = " in r.stdout
    ck = torch.load(d / "f.pt", weights_only=True)
    assert ck["model"] == "features" and ck["coefficients"].shape == (6,) and ck["iteration"] == 6
    model = FeatureModel.of(__import__("torchstack").build_tables())
    assert torch.equal(ck["utility"], model.utility(ck["coefficients"]))
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    acc = EventAccumulator(str(next((d / "runs").iterdir())))
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    assert {"loss/test", "coefficients/c11", "coefficients/c4", "coefficients/c22"} <= tags
    assert len(acc.Scalars("coefficients/c4")) == 6


def test_features_resume_equals_straight_run(features_run, tmp_path):
    d, _ = features_run
    from torchstack.checkpoint import load_checkpoint
    from torchstack.config import load_config
    from torchstack.game.scenario import build_tables
    from torchstack.training import fresh_state, load_or_generate_data, state_from_checkpoint, train
    cfg = load_config(None, ["train.trees_per_type=40", "adapt.held_out_trees=10", "train.model=features",
                             "train.features_iterations=6", "train.checkpoint_every=0"])
    tables = build_tables(cfg.scenario)
    records, _, _ = load_or_generate_data(cfg, tables, str(d / "data"))
    straight = train(cfg, tables, records, fresh_state(cfg, tables), str(tmp_path / "a.pt"), progress=False)
    train(cfg, tables, records, fresh_state(cfg, tables), str(tmp_path / "b.pt"), progress=False, stop_after=3)
    ck = load_checkpoint(str(tmp_path / "b.pt"))
    assert ck["iteration"] == 3 and ck["model"] == "features"
    resumed = train(cfg, tables, records, state_from_checkpoint(ck, "cpu"), str(tmp_path / "b.pt"), progress=False)
    assert torch.equal(straight.params, resumed.params)


def test_adapt_features_prints_coefficients_and_nearest_type(features_run, tmp_path):
    d, _ = features_run
    r = run("adapt.py", "--type", 4, "--ckpt", d / "f.pt", "--data-dir", d / "data", "--out", tmp_path, "--iters", 2)
    assert r.returncode == 0, r.stderr
    assert "features model adapted" in r.stdout and "alpha=0.1" in r.stdout
    assert "c4 = " in r.stdout and "(true 1; meta " in r.stdout and "nearest driver type: " in r.stdout
    ad = torch.load(tmp_path / "f.type4.adapted.pt", weights_only=True)
    assert ad["model"] == "features" and ad["kind"] == "adapted" and ad["driver_type"] == 4
    meta = torch.load(d / "f.pt", weights_only=True)
    assert not torch.equal(ad["coefficients"], meta["coefficients"])


@pytest.mark.slow  # among the slowest of the default suite (kept under 5 min on 2 cores); CI runs the slow suite too
def test_evaluate_features_checkpoint_with_coefficients_and_regret(features_run, tmp_path):
    d, _ = features_run
    r = run("evaluate.py", "--ckpt", d / "f.pt", "--data-dir", d / "data", "--out", tmp_path, "--types", "2,4",
            "--set", "adapt.iterations=2", "--no-figures")
    assert r.returncode == 0, r.stderr
    res = json.loads((tmp_path / "results.json").read_text())
    assert res["model"] == "features" and set(res["coefficients"]) == {"2", "4"}
    oracle = {s["type"]: s for s in res["summary"] if s["scheme"] == "oracle"}
    for s in res["summary"]:
        assert s["mean_regret"] is not None
        assert abs(s["mean_regret"] - (oracle[s["type"]]["mean_reward"] - s["mean_reward"])) < 1e-9
    assert "## Coefficients" in (tmp_path / "results.md").read_text()


def test_train_refuses_to_resume_a_features_checkpoint_as_tabular(features_run, tmp_path):
    d, _ = features_run
    r = run("train.py", "--resume", d / "f.pt", "--set", "train.model=tabular", "--set", "train.trees_per_type=40",
            "--set", "adapt.held_out_trees=10", "--data-dir", d / "data", "--logdir", tmp_path, "--no-progress")
    assert r.returncode == 2 and "Traceback" not in r.stderr and "features model" in r.stderr, r.stderr


@pytest.mark.slow  # end to end, among the slowest of the default suite (10 min on a fresh clone today; target 5)
def test_a_four_type_scenario_runs_end_to_end(tmp_path):
    """Every type of the checkpoint's scenario by default, and no silent paper start state."""
    cfg = {"positions": 8, "lanes": 2, "velocities": 3, "obstacles": [[4, 0]], "goal": [7, 1, 0],
           "horizon": 3, "sigma": [1, 0, 1], "type_probs": [0.25, 0.25, 0.25, 0.25],
           "driver_types": [{"name": f"t{i}", "c1": [0.5 + 0.3 * i, 0.1], "c2": [0.5, 0.5, 1.0], "c4": i % 2,
                             **({"start": [0, 0, 0]} if i < 3 else {})} for i in range(4)],
           "train": {"trees_per_type": 30, "model": "features"}, "adapt": {"held_out_trees": 5}}
    path = tmp_path / "four.json"
    path.write_text(json.dumps(cfg))
    r = run("train.py", "--config", path, "--iters", 3, "--ckpt", tmp_path / "m.pt", "--logdir", tmp_path / "runs",
            "--data-dir", tmp_path / "data", "--no-progress")
    assert r.returncode == 0, r.stderr
    r = run("evaluate.py", "--ckpt", tmp_path / "m.pt", "--data-dir", tmp_path / "data", "--out", tmp_path / "e",
            "--starts", "all", "--set", "adapt.iterations=1", "--no-figures", "--schemes", "adapted,oracle")
    assert r.returncode == 0, r.stderr
    res = json.loads((tmp_path / "e" / "results.json").read_text())
    assert {s["type"] for s in res["summary"]} == {1, 2, 3, 4} and res["forced"] == []
    before = sorted(p.name for p in tmp_path.iterdir())
    r = run("adapt.py", "--type", 4, "--ckpt", tmp_path / "m.pt", "--data-dir", tmp_path / "data")
    assert r.returncode == 2 and "type 4 has no start state" in r.stderr and "\n" not in r.stderr.strip()
    r = run("evaluate.py", "--ckpt", tmp_path / "m.pt", "--data-dir", tmp_path / "data", "--out", tmp_path / "p")
    assert r.returncode == 2 and "--starts paper: type 4 has no start state" in r.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == before
    r = run("adapt.py", "--type", 2, "--ckpt", tmp_path / "m.pt", "--data-dir", tmp_path / "data", "--iters", 1,
            "--out", tmp_path / "a")
    assert r.returncode == 0 and "reached goal: " in r.stdout, r.stderr


def test_config_checks_for_the_model_and_start_states():
    from torchstack.config import ConfigError, load_config
    with pytest.raises(ConfigError, match="train.model: expected one of 'residual', 'features', 'tabular'"):
        load_config(None, ["train.model=neural"])
    with pytest.raises(ConfigError, match=r"driver_types\[0\].start: \[3, 0, 0\] is an obstacle cell"):
        load_config(None, ['driver_types=[{"c1": [1, 0], "c2": [1, 1, 1], "start": [3, 0, 0]}]', "type_probs=[1]"])
    assert "start" not in Config().to_dict()["driver_types"][0]  # the default layout (and data hash) is unchanged


def test_replace_row_means_keeps_the_within_row_part():
    from torchstack.learn.meta import offset_free_distance, replace_row_means
    g = torch.randn(7, 6, 6, generator=torch.Generator().manual_seed(1))
    src = torch.randn(7, 6, 6, generator=torch.Generator().manual_seed(2))
    out = replace_row_means(g, src)
    assert torch.allclose(out.mean(-1), src.mean(-1), atol=1e-12)
    assert offset_free_distance(out, g, torch.arange(7)) < 1e-12


@pytest.mark.slow  # end to end, among the slowest of the default suite (10 min on a fresh clone today; target 5)
def test_evaluate_tabular_with_offsets_from_a_features_checkpoint(features_run, tmp_path):
    d, _ = features_run
    tiny = [*TINY[:-2], "--set", "train.model=tabular"]  # the same, tabular
    r = run("train.py", "--iters", 2, "--ckpt", tmp_path / "t.pt", "--logdir", tmp_path / "runs", "--data-dir",
            d / "data",
            "--no-progress", *tiny)
    assert r.returncode == 0, r.stderr
    common = ["--data-dir", d / "data", "--types", "1", "--schemes", "adapted,meta,oracle", "--set",
              "adapt.iterations=1",
              "--no-figures"]
    r = run("adapt.py", "--type", 5, "--ckpt", tmp_path / "t.pt", "--data-dir", d / "data", "--out", tmp_path,
            "--iters", 1)
    assert r.returncode == 0, r.stderr
    if "reached goal: no" in r.stdout:  # the tabular model says why, in one line, and what to try
        assert "why: the tabular model's per-(x, a) offsets" in r.stdout and "python train.py" in r.stdout
    r = run("evaluate.py", "--ckpt", tmp_path / "t.pt", "--offsets-from", d / "f.pt", "--out", tmp_path / "o", *common)
    assert r.returncode == 0, r.stderr
    assert json.loads((tmp_path / "o" / "results.json").read_text())["offsets_from"].endswith("f.pt")
    r = run("evaluate.py", "--ckpt", d / "f.pt", "--offsets-from", tmp_path / "t.pt", "--out", tmp_path / "p", *common)
    assert r.returncode == 2 and "the option is for tabular ones" in r.stderr and not (tmp_path / "p").exists()
