"""Meta-learning from the recorded drives of several people (SPEC 16, issue 28 item 3b): train.py --drives DIR,
the MAML step on drive rows (torchstack.learn.drives), its gradient, its one-line errors."""

import pytest
import torch
from commands import _cli, _command  # the commands run in this process, as run_main runs them

from torchstack.config import Config, load_config
from torchstack.game.scenario import build_tables
from torchstack.learn.models import model_of

PEOPLE = (0, 2, 4)
"""The simulated people: twins of types 1, 3 and 5 (0-based), one recording each."""


@pytest.fixture(scope="module")
def train_main():
    return _command("train")


@pytest.fixture(scope="module")
def people(tmp_path_factory):
    """Three simulated people's drives (2 drives each, at most 6 steps, from seeded random starts on the road's
    first four positions, off the obstacles), driven through the recording code with an online assistant of an
    uninformed meta model: the folder and the recordings."""
    from torchstack.checkpoint import save_recording
    from torchstack.drive.pilot.person import twin_recording
    from torchstack.drive.pilot.session import online_assistant
    from torchstack.drive.planning.starts import start_states
    from torchstack.game.scenario import state_of
    torch.set_default_dtype(torch.float64)
    config = Config()
    tables = build_tables(config.scenario)
    model = model_of(config, tables)
    params = model.initial(config.train, torch.Generator().manual_seed(1))
    folder = tmp_path_factory.mktemp("drives")
    starts = [s for s in start_states(tables) if state_of(config.scenario, s)[0] <= 3]
    gen = torch.Generator().manual_seed(2)
    recordings = []
    for i, k in enumerate(PEOPLE):
        a = online_assistant(config, {"model": model.kind, "params": params}, tables, model=model)
        recordings.append(twin_recording(a, k, starts, 2, gen, 6, "meta.pt"))
        save_recording(folder / f"person{i}.drives.pt", recordings[-1])
    return folder, recordings


def _setting(kind="features", *sets):
    config = load_config(None, [f"train.model={kind}", *sets])
    tables = build_tables(config.scenario)
    return config, tables, model_of(config, tables)


def test_drive_data_and_splits(people):
    """Every row of every person, against its own plan; a person's split is by drives, disjoint, seeded."""
    from torchstack.learn.drives import drive_data, split_rows
    _, recordings = people
    data = drive_data(recordings)
    assert len(data.rows) == sum(len(r) for r in recordings) and data.people == 3
    for j, rec in enumerate(recordings):
        idx = data.of_person(j)
        assert torch.equal(data.rows.state[idx], rec.rows["state"]) and torch.equal(data.rows.action[idx],
                                                                                    rec.rows["action"])
        assert torch.equal(data.plans[data.which[idx]], rec.policies[rec.rows["plan"]])
    split = lambda s: split_rows(data, [0, 1, 2, 1], 2 / 3, torch.Generator().manual_seed(s))  # noqa: E731
    tr, te = split(0)
    for j, a, b in zip([0, 1, 2, 1], tr, te):
        assert len(a) and torch.isin(a, data.of_person(j)).all() and not torch.isin(a, b).any()
        assert set(data.rows.tree[a].tolist()).isdisjoint(data.rows.tree[b].tolist())  # by drives
        assert len(a) + len(b) == len(data.of_person(j))
    assert all(torch.equal(x, y) for x, y in zip(split(0)[0], tr))


@pytest.mark.parametrize("kind", ["features", "residual"])
def test_meta_iterations_on_drives_lower_the_drive_test_loss(people, kind):
    """From the seeded initial parameters, 20 meta iterations on the three people's drives lower the post-inner-step
    test loss on a fixed split of every person's drives (continuations under each model)."""
    p0, p, loss = _meta_trained(people, kind)
    before, after = loss(p0), loss(p)
    assert after < 0.8 * before, (before, after)


def _meta_trained(people, kind, *sets):
    """(initial parameters, after 20 meta iterations on the three people's drives, the post-inner-step test loss
    over four seeded splits of every person's drives)."""
    from torchstack.learn.drives import drive_data, drives_iterate, drives_test_loss
    config, tables, model = _setting(kind, *sets)
    data = drive_data(people[1])
    gen = torch.Generator().manual_seed(config.scenario.seed)
    p0 = model.initial(config.train, gen)
    iterate = drives_iterate(model, tables, data, config.train)
    p = p0
    for _ in range(20):
        p, stats = iterate(p, gen, ())
        assert set(stats.loss_per_type) <= {0, 1, 2}

    def loss(params):
        return sum(drives_test_loss(model, tables, params, data, config.train, torch.Generator().manual_seed(s))
                   for s in range(4)) / 4
    return p0, p, loss


def test_maml_gradient_on_drive_rows_is_the_derivative_of_the_post_inner_step_test_loss(people):
    """Three tasks (one per person): the outer step's direction (p0 - p') / beta equals the central finite
    difference of their mean test loss after the inner step, in each coefficient, with the rows' continuations
    held fixed (SPEC 6)."""
    from torchstack.learn.drives import drive_batch, drive_data, drives_meta_iteration, split_rows
    config, tables, model = _setting("features")
    data = drive_data(people[1])
    tr, te = split_rows(data, [0, 1, 2], 0.5, torch.Generator().manual_seed(0))
    w0 = torch.tensor([1.6, 0.3, 0.5, 1.2, 0.4, 0.3])
    batch = drive_batch(model, tables, w0, data, tr, te)
    alpha, beta = 0.1, 1e-7

    def loss(w):
        return drives_meta_iteration(model, tables, w, data, tr, te, alpha, 0.0, batch=batch)[1].loss
    w1, stats = drives_meta_iteration(model, tables, w0, data, tr, te, alpha, beta, batch=batch)
    assert stats.loss == pytest.approx(loss(w0), rel=1e-12)
    grad = (w0 - w1) / beta
    h = 1e-5
    fd = torch.tensor([(loss(w0 + h * e) - loss(w0 - h * e)) / (2 * h) for e in torch.eye(6)])
    assert grad.abs().max() > 1e-3  # the case carries a gradient
    assert torch.allclose(grad, fd, rtol=1e-4, atol=1e-6), (grad, fd)


def test_meta_learning_from_drives_learns_her_engagement_at_stage_0_alone(people):
    """train.engagement = "learned" (SPEC 17) on drive rows: every row answers stage 0 of its plan, so 20 meta
    iterations move s_0 from its initial 0.5 and lower the drive test loss, while s_1..s_4 get no gradient and
    stay at 0.5 bit for bit; the outer step in rho_0 is the central finite difference of the post-inner-step test loss
    (the rows' continuations held fixed)."""
    from torchstack.learn.drives import drive_batch, drive_data, drives_meta_iteration, split_rows
    from torchstack.learn.engagement import Engaged
    p0, p, loss = _meta_trained(people, "residual", "train.engagement=learned")
    assert isinstance(p, Engaged) and torch.equal(p.logit[1:], p0.logit[1:])
    assert abs(float(torch.sigmoid(p.logit[0])) - 0.5) > 0.05, torch.sigmoid(p.logit)
    assert loss(p) < 0.8 * loss(p0)
    data = drive_data(people[1])
    config, tables, model = _setting("features", "train.engagement=learned")
    tr, te = split_rows(data, [0, 1, 2], 0.5, torch.Generator().manual_seed(0))
    q0 = Engaged(torch.tensor([1.6, 0.3, 0.5, 1.2, 0.4, 0.3]), torch.tensor([0.4, -0.2, 0.1, 0.3, -0.5]))
    batch = drive_batch(model, tables, q0, data, tr, te)
    alpha, beta = (0.1, 3.0), (1e-7, 1e-7)

    def post(r0):
        q = q0._replace(logit=torch.cat([r0.reshape(1), q0.logit[1:]]))
        return drives_meta_iteration(model, tables, q, data, tr, te, alpha, (0.0, 0.0), batch=batch)[1].loss
    q1, _ = drives_meta_iteration(model, tables, q0, data, tr, te, alpha, beta, batch=batch)
    grad = (q0.logit - q1.logit) / beta[1]
    h = 1e-5
    fd = (post(q0.logit[0] + h) - post(q0.logit[0] - h)) / (2 * h)
    assert abs(float(grad[0])) > 1e-3 and float(grad[0]) == pytest.approx(fd, rel=1e-4, abs=1e-6)
    assert torch.equal(grad[1:], torch.zeros(4, dtype=grad.dtype))


def test_train_drives_end_to_end_and_adapt_accepts_it(capsys, train_main, people, tmp_path):
    """train.py --drives DIR writes a meta checkpoint (seeded: the same seed, the same parameters) with its logs;
    adapt.py --type 3 --ckpt accepts it."""
    folder, _ = people
    args = ["--drives", folder, "--iters", 4, "--no-progress", "--logdir", tmp_path / "runs", "--data-dir",
            tmp_path / "data", "--set", "train.trees_per_type=60"]
    code, out, err = _cli(capsys, train_main, [*args, "--ckpt", tmp_path / "a.pt"], "train.py")
    assert code == 0, err
    assert "drives: " in out and "of 3 people" in out and "done: 4 iterations" in out and "checkpoint: " in out
    assert not (tmp_path / "data").exists() or not any((tmp_path / "data").iterdir())  # no trees made
    code, _, err = _cli(capsys, train_main, [*args, "--ckpt", tmp_path / "b.pt"], "train.py")
    assert code == 0, err
    a, b = (torch.load(tmp_path / n, weights_only=True) for n in ("a.pt", "b.pt"))
    assert a["kind"] == "meta" and a["model"] == "residual" and a["iteration"] == 4
    assert torch.equal(a["utility"], b["utility"]) and torch.equal(a["coefficients"], b["coefficients"])
    assert len(a["history"]) == 4 and all("loss_person_" in "".join(h) for h in a["history"])
    assert list((tmp_path / "runs").iterdir())  # TensorBoard logs
    code, out, err = _cli(capsys, _command("adapt"), ["--type", 3, "--ckpt", tmp_path / "a.pt", "--iters", 2,
                                                      "--data-dir", tmp_path / "data", "--out", tmp_path / "ad"],
                          "adapt.py")
    assert code == 0, err
    assert "reached goal" in out


def test_train_and_adapt_from_drives_learn_her_engagement(capsys, train_main, people, tmp_path):
    """train.py --drives DIR with train.engagement = "learned" keeps s_t in its checkpoint (s_1..s_4 at their
    initial 0.5: drive rows answer stage 0 alone); adapt.py --drives FILE --type 1 on it adapts s_0 with w (online
    adaptation's posterior mode), prints s_t beside her twin's sigma, drives her twin, and keeps ``engagement``."""
    folder, _ = people
    code, out, err = _cli(capsys, train_main, ["--drives", folder, "--iters", 4, "--no-progress", "--logdir",
                                               tmp_path / "runs", "--ckpt", tmp_path / "m.pt", "--set",
                                               "train.engagement=learned"], "train.py")
    assert code == 0, err
    meta = torch.load(tmp_path / "m.pt", weights_only=True)
    assert meta["engagement"].shape == (5,) and torch.equal(meta["engagement"][1:], torch.full((4,), 0.5,
                                                                                               dtype=torch.float64))
    code, out, err = _cli(capsys, _command("adapt"), ["--ckpt", tmp_path / "m.pt", "--drives",
                                                      folder / "person0.drives.pt", "--type", 1, "--out", tmp_path],
                          "adapt.py")
    assert code == 0, err
    assert "engagement s_t (adapted; her sigma; meta): t0 " in out and "her twin (type 1)" in out
    ad = torch.load(tmp_path / "m.person0.drives.adapted.pt", weights_only=True)
    assert torch.equal(ad["engagement"][1:], meta["engagement"][1:])
    assert abs(float(ad["engagement"][0]) - float(meta["engagement"][0])) > 1e-3


def _bad_folders(people, tmp_path):
    folder, _ = people
    one = tmp_path / "one"
    one.mkdir()
    (one / "p.drives.pt").write_bytes((folder / "person0.drives.pt").read_bytes())
    foreign, broken = tmp_path / "foreign", tmp_path / "broken"
    for d in (foreign, broken):
        d.mkdir()
        for i in range(2):
            (d / f"p{i}.drives.pt").write_bytes((folder / f"person{i}.drives.pt").read_bytes())
    torch.save({"format": "something else"}, foreign / "q.pt")
    (broken / "r.pt").write_bytes(b"not a recording")
    return [([tmp_path / "none"], "not a folder"), ([one], "at least 2 people"),
            ([foreign], "q.pt"), ([broken], "r.pt"),
            ([folder, "--set", "train.model=tabular"], "tabular model"),
            ([folder, "--set", "positions=12"], "another scenario"),
            ([folder, "--resume", folder / "person0.drives.pt"], "--resume")]


def test_bad_inputs_give_one_line(capsys, train_main, people, tmp_path):
    for argv, says in _bad_folders(people, tmp_path):
        code, _, err = _cli(capsys, train_main, ["--drives", *argv, "--ckpt", tmp_path / "x.pt", "--logdir",
                                                 tmp_path / "runs", "--no-progress"], "train.py")
        assert code == 2 and err.count("\n") == 1 and err.startswith("train.py: error: ") and says in err, (argv, err)
        assert not (tmp_path / "x.pt").exists()
