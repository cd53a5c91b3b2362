"""SPEC 11: the residual driver model g_w + r, drivers given by their own utility table, and the
trust region of the structured models' steps."""
import numpy as np
import pytest
import torch
from test_cli import run  # noqa: E402  (the commands as subprocesses, tests/ is on sys.path)

from torchstack.config import ConfigError, load_config
from torchstack.learn.data import generate_dataset
from torchstack.learn.features import (
    FeatureModel,
    Structure,
    features_loss,
    features_meta_iteration,
    rows_of,
    stage_values,
)
from torchstack.learn.meta import maml_grads, trust_region
from torchstack.learn.models import ResidualModel, StructuredModel

LAM = 10.0


def _rows(paper_tables, w, r):
    model = FeatureModel.of(paper_tables)
    d = generate_dataset(paper_tables, 20, seed=4)
    train = [d.of_trees(3, torch.arange(6)), d.of_trees(1, torch.arange(6, 12))]
    test = [d.of_trees(3, torch.arange(12, 15)), d.of_trees(1, torch.arange(15, 18))]
    VF = stage_values(paper_tables, model.utility(w) + r)
    return model, train, test, rows_of(model, paper_tables, train, VF)[0], rows_of(model, paper_tables, test, VF)[0]


def _task(rows, j):
    return tuple(type(x)(*(t[j] for t in x)) if isinstance(x, tuple) else x[j] for x in rows)


W = torch.tensor([0.6, 0.05, 0.35, 0.45, 1.2, 0.5])  # no d = c21 dp^2 + c22 dy^2 at the kink d = 1


def test_zero_residual_is_exactly_the_features_model(paper_tables):
    """r = 0: the same utility, loss, outer gradient of w and meta step as the features model."""
    model, train, test, tr, te = _rows(paper_tables, W, 0.0)
    zero = torch.zeros_like(paper_tables.leader_reward)
    assert torch.equal(ResidualModel(paper_tables).utility((W, zero)), StructuredModel(paper_tables).utility(W))
    loss = Structure().loss(model, LAM)
    assert loss((W, zero), *_task(tr, 0)) == loss(W, *_task(tr, 0))
    # with r held still (its steps 0), the outer gradient in w and the new w are the features model's
    g_f, l_f = maml_grads(loss, W.expand(2, -1), tr, te, 0.1, False, Structure().project)
    g_r, l_r = maml_grads(loss, (W.expand(2, -1), zero.expand(2, *zero.shape)), tr, te, (0.1, 0.0), False,
                          Structure().project, (0.0, None))
    assert torch.allclose(g_r[0], g_f, atol=1e-13, rtol=0) and torch.allclose(l_r, l_f, atol=1e-13, rtol=0)
    w_f, s_f = features_meta_iteration(model, paper_tables, W, train, test, 0.1, 0.04)
    (w_r, r_r), s_r = features_meta_iteration(model, paper_tables, (W, zero), train, test, (0.1, 0.0), (0.04, 0.0))
    assert torch.allclose(w_r, w_f, atol=1e-13, rtol=0) and torch.equal(r_r, zero)
    assert abs(s_r.loss - s_f.loss) < 1e-12


def test_residual_outer_gradient_equals_finite_differences(paper_tables):
    """d/d(w, r) of L_test(project(params - alpha grad L_train)) (second order) against central
    differences, on w and on residual entries at states with data."""
    gen = torch.Generator().manual_seed(1)
    r0 = 0.3 * torch.randn(paper_tables.leader_reward.shape, generator=gen)
    r0 = r0 - r0.mean(-1, keepdim=True)
    model, _, _, tr, te = _rows(paper_tables, W, r0)
    st = Structure(penalty=0.05)
    loss = st.loss(model, LAM)
    alpha = (0.05, 2.0)
    trj, tej = _task(tr, 0), _task(te, 0)

    def objective(w, r):
        from torchstack.learn.meta import adapted_test_loss
        return adapted_test_loss((w, r), trj, tej, alpha, False, loss, st.project, (0.0, None))

    (gw, gr), _ = maml_grads(loss, (W[None], r0[None]), _task_batch(tr), _task_batch(te), alpha, False, st.project,
                             (0.0, None))
    gw, gr = gw[0], gr[0]
    h = 1e-5
    for i in range(6):
        e = torch.zeros(6)
        e[i] = h
        fd = (objective(W + e, r0) - objective(W - e, r0)) / (2 * h)
        assert abs(float(fd) - float(gw[i])) < 1e-6 * max(1.0, abs(float(fd))), (i, fd, gw[i])
    s = int(trj[5][0])  # a state with a training row; an entry whose row mean is kept at 0 by the projection
    checked = 0
    for a, b in ((0, 1), (3, 4), (1, 0)):
        e = torch.zeros_like(r0)
        e[s, a, b], e[s, a, (b + 1) % 6] = h, -h  # a direction inside the zero-row-mean space
        fd = (objective(W, r0 + e) - objective(W, r0 - e)) / (2 * h)
        an = float((gr * e).sum()) / h
        assert abs(float(fd) - an) < 1e-6 * max(1.0, abs(float(fd))), (a, b, fd, an)
        checked += abs(an) > 1e-8
    assert checked  # the residual has a gradient there at all


def _task_batch(rows):
    return tuple(type(x)(*(t[:1] for t in x)) if isinstance(x, tuple) else x[:1] for x in rows)


def test_residual_training_and_adaptation_keep_zero_row_means_and_lower_the_loss(paper_tables):
    cfg = load_config(None, ["train.trees_per_type=40", "adapt.held_out_trees=10"])
    model = ResidualModel(paper_tables, cfg.train)
    d = generate_dataset(paper_tables, 24, seed=3)
    params = model.initial(cfg.train, torch.Generator().manual_seed(0))
    assert torch.equal(params[1], torch.zeros_like(params[1]))
    alpha, beta, _ = model.steps(cfg.train)
    first = None
    for i in range(5):
        train = [d.of_trees(k, torch.arange(4 * i, 4 * i + 4)) for k in (1, 2, 3)]
        test = [d.of_trees(k, torch.arange(20, 24)) for k in (1, 2, 3)]
        params, stats = model.meta_iteration(params, train, test, alpha, beta)
        first = stats.loss if first is None else first
    assert stats.loss < first
    w, r = params
    assert float(r.abs().max()) > 1e-3 and float(r.mean(-1).abs().max()) < 1e-12
    mine = d.select((d.driver_type == 2) & (d.tree < 12))
    before = features_loss(params, *_task(rows_of(model.features, paper_tables, [mine], stage_values(
        paper_tables, model.utility(params)))[0], 0), model.features, LAM)
    adapted = model.adapt_iteration(params, mine, model.adapt_alpha(cfg.adapt))
    after = features_loss(adapted, *_task(rows_of(model.features, paper_tables, [mine], stage_values(
        paper_tables, model.utility(params)))[0], 0), model.features, LAM)
    assert after < before and float(adapted[1].mean(-1).abs().max()) < 1e-12
    assert params[1] is r and torch.equal(params[1], r)  # the meta parameters are not modified in place


def test_trust_region_limits_long_steps_only():
    short = torch.tensor([0.3, -0.4])
    assert torch.equal(trust_region(short, 1.0), short) and torch.equal(trust_region(short, 0.0), short)
    long = torch.tensor([3.0, 4.0])
    assert torch.allclose(trust_region(long, 1.0), torch.tensor([0.6, 0.8]), atol=1e-15)
    g = torch.func.grad(lambda s: trust_region(s, 1.0).sum())(torch.zeros(2))
    assert bool(torch.isfinite(g).all())  # no 0/0 at a zero step (a task without rows)


def test_trust_region_bounds_adaptation_on_a_long_road():
    """On a 40-position road the distance term is large; every adaptation step of w stays within
    the trust region, and without it a step can be longer."""
    cfg = load_config(None, ["positions=40", "goal=[39,0,0]", "type_probs=[1.0]",
                             'driver_types=[{"c1": [1.5, 0.1], "c2": [1.5, 2.5, 1.5]}]'])  # type 3 alone
    from torchstack.game.scenario import build_tables
    tables = build_tables(cfg.scenario)
    mine = generate_dataset(tables, 4, seed=0)
    w = torch.full((6,), 0.2)
    lengths = {}
    for radius in (0.0, 0.1):
        m = StructuredModel(tables, load_config(None, [f"train.trust_region={radius}"]).train)
        lengths[radius] = float((m.adapt_iteration(w, mine, 0.1) - w).norm())
    assert lengths[0.1] <= 0.1 + 1e-12 and lengths[0.0] > 0.1


# --------------------------------------------------------------------------- drivers given by a table


def _write_table(path, table):
    if str(path).endswith(".npy"):
        np.save(path, table.numpy())
    else:
        torch.save(table, path)


@pytest.mark.parametrize("ext", [".npy", ".pt"])
def test_a_driver_given_by_her_table_equals_the_driver_with_those_coefficients(paper_tables, tmp_path, ext):
    """Type 3's own table as a file: the same utility, the same trees; the file's path is read from
    the config file's folder, and the data key follows the contents, not the path."""
    from torchstack.checkpoint import data_key
    from torchstack.game.scenario import build_tables
    (tmp_path / "sub").mkdir()
    _write_table(tmp_path / "sub" / f"her{ext}", paper_tables.driver_reward[2])
    (tmp_path / "c.toml").write_text('type_probs = [1.0]\n[[driver_types]]\nname = "her"\n'
                                     f'utility = "sub/her{ext}"\nstart = [0, 0, 0]\n')
    cfg = load_config(tmp_path / "c.toml")
    d = cfg.scenario.driver_types[0]
    assert not d.has_coefficients and d.utility == str(tmp_path / "sub" / f"her{ext}")
    t = build_tables(cfg.scenario)
    assert torch.equal(t.driver_reward[0], paper_tables.driver_reward[2])
    coeff = load_config(None, ["type_probs=[1.0]", 'driver_types=[{"c1": [1.5, 0.1], "c2": [1.5, 2.5, 1.5]}]',
                               "crash_cost=paper"])  # her table is paper_tables' (SPEC 3's costs as written)
    a = generate_dataset(t, 5, seed=1)
    b = generate_dataset(build_tables(coeff.scenario), 5, seed=1)
    assert torch.equal(a.action, b.action) and torch.equal(a.state, b.state)
    # the round trip through a checkpoint's dict keeps her; moving the file keeps the data key
    from torchstack.config import config_from_json_dict
    assert config_from_json_dict(cfg.to_dict()) == cfg
    key = data_key(cfg)
    (tmp_path / "other").mkdir()
    _write_table(tmp_path / "other" / f"her{ext}", paper_tables.driver_reward[2])
    moved = ["type_probs=[1.0]", f'driver_types=[{{"name": "her", "utility": "{tmp_path}/other/her{ext}", '
                                 '"start": [0, 0, 0]}]']
    assert data_key(load_config(None, moved)) == key
    _write_table(tmp_path / "other" / f"her{ext}", paper_tables.driver_reward[1])
    assert data_key(load_config(None, moved)) != key


def test_bad_utility_files_are_refused_in_one_line(tmp_path):
    np.save(tmp_path / "small.npy", np.zeros((10, 6, 6)))
    bad = np.zeros((90, 6, 6))
    bad[3, 1, 2] = np.nan
    np.save(tmp_path / "nan.npy", bad)
    (tmp_path / "junk.pt").write_bytes(b"not a tensor")
    np.save(tmp_path / "ok.npy", np.zeros((90, 6, 6)))
    cases = {
        "missing.npy": r"^driver_types\[0\]\.utility file .*missing\.npy' does not exist$",
        "small.npy": r"^driver_types\[0\]\.utility file .*: expected shape \[90, 6, 6\] \[S, mL, mF\], "
                     r"got \[10, 6, 6\]$",
        "nan.npy": r"^driver_types\[0\]\.utility file .* holds non-finite values$",
        "junk.pt": r"^driver_types\[0\]\.utility file .* could not be read",
    }
    for name, pattern in cases.items():
        with pytest.raises(ConfigError, match=pattern):
            load_config(None, ["type_probs=[1.0]", f'driver_types=[{{"utility": "{tmp_path / name}"}}]'])
    with pytest.raises(ConfigError, match=r"^driver_types\[0\]: give either utility or coefficients, not both"):
        load_config(None, ["type_probs=[1.0]", f'driver_types=[{{"utility": "{tmp_path / "ok.npy"}", "c4": 1}}]'])


@pytest.mark.slow  # among the slowest of the default suite (kept under 5 min on 2 cores); CI runs the slow suite too
def test_adapt_on_a_utility_driver_says_she_has_no_true_coefficients(paper_tables, tmp_path):
    np.save(tmp_path / "her.npy", paper_tables.driver_reward[4].numpy())
    cfg = tmp_path / "c.toml"
    cfg.write_text('type_probs = [0.5, 0.5]\n[[driver_types]]\nname = "her"\nutility = "her.npy"\nstart = [0, 1, 0]\n'
                   '[[driver_types]]\nname = "type 1"\nc1 = [0.5, 0.01]\nc2 = [0.5, 1, 1.5]\n')
    tiny = ["--set", "train.trees_per_type=30", "--set", "adapt.held_out_trees=5", "--data-dir", tmp_path / "data"]
    r = run("train.py", "--config", cfg, "--set", "train.model=residual", "--iters", 3, "--ckpt", tmp_path / "m.pt",
            "--logdir", tmp_path / "runs",
            "--no-progress", *tiny)
    assert r.returncode == 0, r.stderr
    r = run("adapt.py", "--type", 1, "--ckpt", tmp_path / "m.pt", "--set", "adapt.iterations=2", "--data-dir",
            tmp_path / "data")
    assert r.returncode == 0, r.stderr
    assert "has no true coefficients" in r.stdout and "residual r: rms" in r.stdout and "reached goal:" in r.stdout
    assert "nearest driver type: 2" in r.stdout  # the only type with coefficients
    ck = torch.load(tmp_path / "m.type1.adapted.pt", weights_only=True)
    assert ck["model"] == "residual" and ck["residual"].shape == (90, 6, 6)
    from torchstack.game.scenario import build_tables
    model = FeatureModel.of(build_tables(load_config(cfg).scenario))
    assert torch.allclose(ck["utility"], model.utility(ck["coefficients"]) + ck["residual"], atol=0, rtol=0)


@pytest.mark.slow  # among the slowest of the default suite (kept under 5 min on 2 cores); CI runs the slow suite too
def test_evaluate_a_residual_checkpoint_every_scheme(tmp_path):
    """evaluate.py on a residual checkpoint: every scheme runs (scratch adapts from (w_init, 0)), and
    the held-out cross-entropy is reported per scheme, on her held-out trees (checked for the
    oracle against predictive_loss of her true utility on those rows)."""
    import json
    tiny = ["--set", "train.trees_per_type=30", "--set", "adapt.held_out_trees=5", "--data-dir", tmp_path / "data"]
    r = run("train.py", "--iters", 3, "--ckpt", tmp_path / "m.pt", "--logdir", tmp_path / "runs", "--no-progress",
            "--set", "train.model=residual", *tiny)
    assert r.returncode == 0, r.stderr
    r = run("evaluate.py", "--ckpt", tmp_path / "m.pt", "--types", "2,4", "--set", "adapt.iterations=2", "--no-figures",
            "--out", tmp_path / "res", *tiny[4:])
    assert r.returncode == 0, r.stderr
    res = json.loads((tmp_path / "res" / "results.json").read_text())
    assert res["model"] == "residual" and set(res["coefficients"]) == {"2", "4"}
    assert {s["scheme"] for s in res["summary"]} == {"adapted", "meta", "driver-only", "oracle", "scratch",
                                                     "identifiable"}
    from torchstack.checkpoint import load_checkpoint
    from torchstack.game.scenario import build_tables
    from torchstack.learn.meta import predictive_loss
    from torchstack.training import held_out, load_or_generate_data
    cfg = load_checkpoint(str(tmp_path / "m.pt"))["config"]
    tables = build_tables(cfg.scenario)
    kept = held_out(cfg, load_or_generate_data(cfg, tables, str(tmp_path / "data"))[0])
    for t, ce in res["held_out_cross_entropy"].items():
        assert set(ce) == {"adapted", "meta", "scratch", "oracle"} and all(v > 0 for v in ce.values()), t
        k = int(t) - 1
        assert abs(ce["oracle"] - predictive_loss(tables, tables.driver_reward[k], kept.of_type(k))) < 1e-12
    assert "## Held-out cross-entropy" in (tmp_path / "res" / "results.md").read_text()


def test_an_old_checkpoint_keeps_its_own_config(paper_tables, tmp_path):
    """A checkpoint written before the defaults changed (no model key, a train table without the new
    keys, terminal goal semantics) still loads as the tabular model under terminal, as it was made."""
    from pathlib import Path

    from torchstack.checkpoint import load_checkpoint, make_checkpoint, save_atomic
    paper = load_config(Path(__file__).resolve().parents[2] / "configs" / "paper.toml")
    ck = make_checkpoint("meta", paper, paper_tables.leader_reward, iteration=1)
    for k in ("model", "trust_region", "residual_alpha", "residual_beta", "residual_penalty"):
        del ck["config"]["train"][k]
    del ck["config"]["adapt"]["residual_alpha"]
    save_atomic(ck, str(tmp_path / "old.pt"))
    got = load_checkpoint(str(tmp_path / "old.pt"), kind="meta")
    assert got["model"] == "tabular" and got["config"].scenario.goal_reward == "terminal"
    assert got["config"].train.model == "tabular"  # so a resumed run trains the model it holds
    assert torch.equal(got["params"], paper_tables.leader_reward)
