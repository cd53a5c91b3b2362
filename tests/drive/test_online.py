"""Online adaptation from her own drives (SPEC 12, issue 18): the rows, the information criterion,
safety, lambda-hat, the drive loop against Alg. 4's drives, and profiles."""
import math

import pytest
import torch

from torchstack.checkpoint import load_profile, save_profile
from torchstack.config import AdaptConfig, ConfigError, OnlineConfig, TrainConfig
from torchstack.drive.online.assistant import OnlineAssistant
from torchstack.drive.online.information import candidates, choose, information_gain, safe, unsafe_outcomes
from torchstack.drive.planning.drives import run_episode
from torchstack.drive.planning.plans import make_plan
from torchstack.drive.planning.starts import start_of
from torchstack.game.layouts import Road
from torchstack.game.scenario import state_index
from torchstack.learn.features import true_coefficients
from torchstack.learn.models import driver_model
from torchstack.learn.rows import adapt_online, drive_rows, fisher, online_loss


@pytest.fixture(scope="module")
def features(paper_tables):
    return driver_model("features", paper_tables)


def test_fisher_is_the_expected_outer_product_of_the_score(paper_tables, features):
    """J^T (diag y - y y^T) J equals sum_b y_b s_b s_b^T, s_b = d log y_b / dv, by autograd per answer."""
    g = torch.Generator().manual_seed(0)
    w = true_coefficients(paper_tables)[2] * 0.7 + 0.1
    theta = (w, torch.tensor(math.log(7.0)))
    states = torch.tensor([1, 20, 31, 57])
    cont = torch.randn(4, 6, 6, generator=g)
    U = torch.softmax(torch.randn(4, 6, generator=g), -1)
    for with_lam in (False, True):
        F = fisher(features, theta, states, cont, U, with_lam)
        for n in range(4):
            def logp(v):
                lam = torch.exp(v[6]) if with_lam else 7.0
                B = features.utility_at(v[:6], states[n:n + 1])[0] + cont[n]
                return torch.log_softmax(lam * U[n] @ B, -1)
            v = torch.cat([w, theta[1].reshape(1)]) if with_lam else w.clone()
            S = torch.autograd.functional.jacobian(logp, v)  # [mF, P]
            y = logp(v).exp()
            brute = torch.einsum("b,bp,bq->pq", y, S, S)
            assert torch.allclose(F[n], brute, atol=1e-10), (n, with_lam)


def test_coefficient_jacobian_equals_autograd(paper_tables, features):
    """The closed-form d g_w / d w equals torch.func.jacrev of utility_from_coefficients, at
    coefficients where the obstacle term is active (c21, c22 < 1) and where it is not."""
    from torch.func import jacrev

    from torchstack.game.scenario import coefficient_jacobian, utility_from_coefficients
    f = features.features
    states = torch.arange(paper_tables.num_states)
    for w in (torch.tensor([0.7, 0.2, 0.4, 0.6, 1.3, 0.8]), torch.tensor([1.0, 0.1, 1.5, 2.5, 1.5, 0.0])):
        auto = jacrev(lambda v: utility_from_coefficients(f.terms.at(states), v, f.c3, f.obstacles))(w)
        assert torch.allclose(coefficient_jacobian(f.terms.at(states), w, f.obstacles), auto, atol=1e-12)


def test_information_gain_and_choice():
    """The gain is 1/2 log det(I + P^-1 F) (checked on a diagonal case by hand), is 0 without
    information, and the choice trades it against the expected cost, never taking an inadmissible one."""
    P = torch.diag(torch.tensor([1.0, 4.0]))
    F = torch.stack([torch.zeros(2, 2), torch.diag(torch.tensor([3.0, 0.0])), torch.diag(torch.tensor([0.0, 4.0]))])
    gain = information_gain(P, F)
    assert torch.allclose(gain, torch.tensor([0.0, 0.5 * math.log(4.0), 0.5 * math.log(2.0)]))
    Q = torch.tensor([1.0, 0.5, 0.9])
    ok = torch.tensor([True, True, True])
    assert choose(Q, gain, ok, weight=0.0) == 0  # no value on information: the plan's announcement
    assert choose(Q, gain, ok, weight=1.0) == 2  # 0.35 nats for 0.1 beats 0.69 for 0.5
    assert choose(Q, gain, ok, weight=3.0) == 1  # at 3 per nat the larger gain is worth its cost
    assert choose(Q, gain, torch.tensor([True, True, False]), weight=1.0) == 1
    assert choose(Q, gain, torch.tensor([False, False, False]), weight=100.0) == 0  # u* is always admissible


def test_candidates_keep_the_plans_action_on_top():
    u = torch.nn.functional.one_hot(torch.tensor(2), 6).double()
    U = candidates(u, (0.1, 0.4))
    assert U.shape == (13, 6) and torch.equal(U[0], u)
    assert torch.allclose(U.sum(-1), torch.ones(13)) and bool((U >= 0).all())
    assert bool((U.argmax(-1) == 2).all())


def test_safety_margin_on_a_hand_built_row():
    """An answer that is unsafe under the played action must be predicted at least `margin` worse."""
    B = torch.tensor([[0.0, -10.0], [0.0, 0.0]])  # action 0 played, answer 1 collides
    unsafe = torch.tensor([[False, True], [False, False]])
    U = torch.tensor([[1.0, 0.0], [0.6, 0.4], [0.3, 0.7]])
    pi = torch.nn.functional.one_hot(U.argmax(-1), 2).double()
    # gaps of answer 1: 10, 6, 3; the third plays action 1, under which nothing is unsafe
    assert safe(B, U, pi, unsafe, 5.0).tolist() == [True, True, True]
    assert safe(B, U, pi, unsafe, 7.0).tolist() == [True, False, True]
    assert safe(B, U, U, unsafe, 7.0).tolist() == [True, False, False]  # sampled play: action 0 may be played


def test_unsafe_outcomes_of_the_paper_road(paper_tables):
    unsafe = unsafe_outcomes(paper_tables)
    sc = paper_tables.config
    right, left, keep = 4, 3, 0
    assert bool(unsafe[state_index(sc, (0, 0, 0)), keep, right])  # off the road to the right
    assert not bool(unsafe[state_index(sc, (0, 0, 0)), left, right])  # the two turns cancel
    assert bool(unsafe[state_index(sc, (2, 0, 1)), keep, keep])  # into the obstacle at [3, 0]
    assert not bool(unsafe[state_index(sc, (3, 0, 0))].any())  # already at the obstacle: nothing new


def synthetic_rows(tables, model, w, lam, n, seed):
    """Answers of a driver with utility g_w at random states to random announcements, under a
    random announced plan (her continuation is her DP against it), as the loss takes them."""
    from torchstack.learn.data import Records, random_leader_policies
    from torchstack.learn.rows import row_continuations
    g = torch.Generator().manual_seed(seed)
    S = tables.num_states
    plans = random_leader_policies(1, len(tables.config.sigma), S, 6, g)
    states = torch.randint(0, S, (n,), generator=g)
    U = torch.softmax(2 * torch.randn(n, 6, generator=g), -1)
    which = torch.zeros(n, dtype=torch.long)
    util = model.utility(w)
    B = util[states] + row_continuations(tables, util, lam, plans, which, states)
    b = torch.multinomial(torch.softmax(lam * torch.einsum("na,nab->nb", U, B), -1), 1, generator=g)[:, 0]
    return drive_rows(Records(which, which, which, states, U, b), plans, which, 6)


@pytest.mark.slow  # among the slowest of the default suite (which ran 11.7 min on a fresh clone today; target 5 min)
def test_lambda_hat_recovers_her_rationality(paper_tables, features):
    """Fisher scoring on (w, log lambda) from lambda = 3 reaches the maximum likelihood estimate:
    lambda-hat near her 10 and w near hers, from answers to random announcements."""
    w = true_coefficients(paper_tables)[1]
    data = synthetic_rows(paper_tables, features, w, 10.0, 3000, seed=1)
    theta0 = (w, torch.tensor(math.log(3.0)))
    fitted = adapt_online(features, paper_tables, theta0, data, 30, prior=100.0, with_lam=True)
    grid = torch.linspace(math.log(5.0), math.log(20.0), 301)  # the likelihood's maximum in lambda at the fitted w
    mle = float(grid[torch.stack([online_loss(features, paper_tables, (fitted[0], g),
                                              *data) for g in grid]).argmin()].exp())
    assert float(torch.exp(fitted[1])) == pytest.approx(mle, rel=0.01)
    assert float(torch.exp(fitted[1])) == pytest.approx(10.0, rel=0.15)
    assert float((fitted[0] - w).abs().max()) < 0.2
    assert online_loss(features, paper_tables, fitted, *data) < online_loss(features, paper_tables, theta0, *data)


def test_online_loss_gradient_through_her_continuation(paper_tables):
    """The posterior loss's gradient in w, through her stage utility and her DP against the announced
    plans, equals central finite differences (residual model, r held)."""
    model = driver_model("residual", paper_tables, TrainConfig())
    w = true_coefficients(paper_tables)[3] * 0.8 + 0.05
    r = 0.1 * torch.randn(paper_tables.num_states, 6, 6, generator=torch.Generator().manual_seed(2))
    r = r - r.mean(-1, keepdim=True)
    data = synthetic_rows(paper_tables, model, (w, r), 10.0, 60, seed=4)
    anchor = ((w + 0.1, r), torch.tensor(math.log(10.0)))
    def f(v):
        return online_loss(model, paper_tables, ((v, r), torch.tensor(math.log(10.0))), *data, anchor=anchor)
    g = torch.func.grad(f)(w)
    for i in range(6):
        e = torch.zeros(6)
        e[i] = 1e-6
        assert float(g[i]) == pytest.approx(float((f(w + e) - f(w - e)) / 2e-6), rel=1e-5, abs=1e-6), i


def test_online_drive_without_learning_is_alg4s_drive(paper_tables, features):
    """With no exploration and a prior that does not let w move, each drive equals run_episode of the meta
    plan, step for step (her answer, the rewards, the goal), for every type from her paper start."""
    sc = paper_tables.config
    w_meta = true_coefficients(paper_tables)[0]
    online = OnlineConfig(explore="none", steps=1, prior=1e-9)  # a prior that holds w at the meta model's
    for k in range(5):
        assistant = OnlineAssistant(paper_tables, features, w_meta, online, AdaptConfig())
        start = state_index(sc, start_of(sc, k))
        shield = Road(paper_tables).shield(0)  # the default plan.shield: keep
        ref = run_episode(paper_tables, make_plan(paper_tables, features.utility(w_meta), k, allowed=shield), k, start)
        ep = assistant.drive(k, start)
        assert ep.states == ref.states and ep.driver_actions == ref.driver_actions
        assert ep.rewards == pytest.approx(ref.rewards, abs=1e-9) and ep.reached == ref.reached
        assert not any(ep.explored) and len(assistant.rows) == ref.steps


@pytest.mark.slow  # one of the two slowest of the default suite, which ran 6 min on a fresh clone (target 5)
def test_exploration_teaches_her_coefficients_safely(paper_tables, features):
    """Starting from type 1's coefficients, three drives of type 3 with the information criterion
    move c11 toward hers (1.5) further than three drives without exploration; no explored step is
    unsafe."""
    sc = paper_tables.config
    w0 = true_coefficients(paper_tables)[0]
    start = state_index(sc, start_of(sc, 2))
    moved = {}
    for explore in ("none", "info"):
        assistant = OnlineAssistant(paper_tables, features, w0, OnlineConfig(explore=explore, weight=1.0),
                                    AdaptConfig())
        explored = 0
        for _ in range(3):
            ep = assistant.drive(2, start, torch.Generator().manual_seed(0))
            explored += sum(ep.explored)
            assert not any(e and u for e, u in zip(ep.explored, ep.unsafe))
        moved[explore] = (float(assistant.coefficients()[0]), explored)
    assert moved["none"][1] == 0 and moved["info"][1] > 0
    assert abs(moved["info"][0] - 1.5) < abs(moved["none"][0] - 1.5) - 0.05, moved


def test_tabular_model_refuses_the_information_criterion(paper_tables):
    tab = driver_model("tabular", paper_tables)
    with pytest.raises(ConfigError, match="online.explore"):
        OnlineAssistant(paper_tables, tab, paper_tables.leader_reward, OnlineConfig(), AdaptConfig())
    with pytest.raises(ConfigError, match="estimate_lam"):
        OnlineAssistant(paper_tables, tab, paper_tables.leader_reward,
                        OnlineConfig(explore="none", estimate_lam=True), AdaptConfig())
    # epsilon-mixing and no exploration work for it
    a = OnlineAssistant(paper_tables, tab, paper_tables.driver_reward[0], OnlineConfig(explore="epsilon"),
                        AdaptConfig())
    ep = a.drive(0, state_index(paper_tables.config, (0, 0, 0)), torch.Generator().manual_seed(0), max_steps=2)
    assert ep.steps == 2 and len(a.rows) == 2


def test_adapt_and_evaluate_learn_online_with_the_tabular_model(capsys, tmp_path):
    """adapt.py --online and evaluate.py --schemes online take a tabular checkpoint (no coefficients, no learned
    engagement) with online.explore = none: one drive each, printed and recorded without an engagement."""
    import json

    from commands import _cli, _command

    from torchstack.checkpoint import model_checkpoint, save_atomic
    from torchstack.config import load_config
    from torchstack.game.scenario import build_tables
    from torchstack.learn.models import model_of
    config = load_config(None, ["train.model=tabular"])
    tables = build_tables(config.scenario)
    ck = tmp_path / "tab.pt"
    save_atomic(model_checkpoint("meta", config, model_of(config, tables), tables.driver_reward[0].clone(),
                                 iteration=0), ck)
    sets = ["--set", "online.explore=none"]
    code, out, err = _cli(capsys, _command("adapt"), ["--type", 2, "--ckpt", ck, "--online", "--drives", 1, "--out",
                                                      tmp_path / "a", "--logdir", tmp_path / "runs", *sets], "adapt.py")
    assert code == 0, err
    assert "reached goal" in out and "engagement" not in out
    code, _, err = _cli(capsys, _command("evaluate"), ["--ckpt", ck, "--types", 2, "--schemes", "online", "--drives", 1,
                                                       "--out", tmp_path / "e", *sets], "evaluate.py")
    assert code == 0, err
    episodes = json.load(open(tmp_path / "e" / "results.json"))["episodes"]
    online = [e for e in episodes if e["scheme"] == "online"]
    assert len(online) == 1 and "engagement" not in online[0] and online[0]["coefficients"] is None


@pytest.mark.slow  # among the slowest of the default suite (which ran 11.7 min on a fresh clone today; target 5 min)
def test_profile_round_trip_continues_the_same_learning(paper_tables, tmp_path):
    """Two drives in one session equal one drive, a profile written and read, then the second."""
    model = driver_model("residual", paper_tables, TrainConfig())
    params = (true_coefficients(paper_tables)[0], torch.zeros(paper_tables.num_states, 6, 6))
    sc = paper_tables.config
    online, adapt = OnlineConfig(weight=1.0), AdaptConfig()
    start = state_index(sc, start_of(sc, 2))
    one = OnlineAssistant(paper_tables, model, params, online, adapt)
    one.drive(2, start, torch.Generator().manual_seed(3))
    path = tmp_path / "her.pt"
    save_profile(path, one, driver_type=2)
    second_a = one.drive(2, start, torch.Generator().manual_seed(4))
    prof = load_profile(path, model, paper_tables)
    prof.pop("driver_type")
    two = OnlineAssistant(paper_tables, model, params, online, adapt, **prof)
    second_b = two.drive(2, start, torch.Generator().manual_seed(4))
    assert second_a.states == second_b.states and second_a.explored == second_b.explored
    assert second_a.coefficients[-1] == pytest.approx(second_b.coefficients[-1], abs=1e-12)
    assert len(two.rows) == len(one.rows) and two.drives == 2


def _fisher_scoring_reference(model, tables, theta_meta, rows, steps, prior, with_lam, tol=1e-6):
    """adapt_online's iteration written plainly (as before issue 30): the loss with its gradient at
    every iterate, then each backtracking trial's loss on its own."""
    from torch.func import grad_and_value

    from torchstack.learn.meta import tree_map, trust_region
    from torchstack.learn.rows import (
        _loss_and_continuation,
        online_vector,
        posterior_precision,
        project_theta,
        with_online_vector,
    )
    anchor = tree_map(torch.Tensor.detach, theta_meta)
    theta = anchor
    for _ in range(steps):
        def loss_v(v, parts=False):
            out = _loss_and_continuation(model, tables, with_online_vector(model, theta, v, with_lam), *rows,
                                         anchor=anchor, prior=prior, road=None)
            return out if parts else out[0]
        v = online_vector(model, theta, with_lam)
        g, (now, cont) = grad_and_value(lambda u: loss_v(u, parts=True), has_aux=True)(v)
        step = torch.linalg.solve(posterior_precision(model, tables, theta, rows, prior, with_lam, None, cont, True), g)
        step = torch.cat([trust_region(step[:6], model.step_radius), step[6:].clamp(-1.0, 1.0)])
        now, t = float(now), 1.0
        for _ in range(8):
            trial = project_theta(model, with_online_vector(model, theta, v - t * step, with_lam))
            trial_v = online_vector(model, trial, with_lam)
            if float(loss_v(trial_v)) <= now:
                break
            t *= 0.5
        else:
            break
        moved = float((trial_v - v).abs().max())
        theta = tree_map(torch.Tensor.detach, trial)
        if moved < tol:
            break
    return theta


@pytest.mark.parametrize("kind, with_lam, centred", [("features", True, True), ("residual", False, True),
                                                     ("residual", True, False)])
def test_adaptation_reuses_the_accepted_trials_dp(paper_tables, kind, with_lam, centred, monkeypatch):
    """adapt_online takes the gradient at an accepted trial from that trial's own evaluation (issue 30):
    fewer of her DPs, and here the same estimate to the bit as the plain iteration. (A trial is now
    evaluated at its projected point, which differs from the plain iteration's only where the projection
    re-centres a residual r, by rounding; the uncentred r below is such a case.)"""
    import torchstack.learn.rows as online
    model = driver_model(kind, paper_tables, TrainConfig())
    w = true_coefficients(paper_tables)[1]
    r = 0.1 * torch.randn(paper_tables.num_states, 6, 6, generator=torch.Generator().manual_seed(3))
    r = r - r.mean(-1, keepdim=True) if centred else r + 0.05
    params = w * 0.8 + 0.1 if kind == "features" else (w * 0.8 + 0.1, r)
    rows = synthetic_rows(paper_tables, model, w if kind == "features" else (w, r), 10.0, 40, seed=5)
    theta_meta = (params, torch.tensor(math.log(6.0)))
    calls = []
    plain = online._loss_and_continuation
    monkeypatch.setattr(online, "_loss_and_continuation", lambda *a, **k: calls.append(1) or plain(*a, **k))
    want = _fisher_scoring_reference(model, paper_tables, theta_meta, rows, 6, 1.0, with_lam)
    n_plain = len(calls)
    got = adapt_online(model, paper_tables, theta_meta, rows, 6, 1.0, with_lam=with_lam)
    n_now = len(calls) - n_plain
    same = []
    online.tree_map(lambda a, b: same.append(torch.equal(a, b)), got, want)
    assert all(same) and len(same) == (3 if kind == "residual" else 2)
    assert not torch.equal(got[0][0] if kind == "residual" else got[0], theta_meta[0][0] if kind == "residual"
                           else theta_meta[0])  # it moved
    assert n_now < n_plain, (n_now, n_plain)
