"""Learning her engagement (SPEC 17, issue 29 item 2): s_t, the probability that she decides at stage t,
as a parameter of the structured models; the mixture answer s y + (1 - s) e_keep in the DP, the leader
subproblem, V^F and the losses; the adapted checkpoint keeps it. With s at sigma (0 or 1) everything is
as before, bit for bit."""
from pathlib import Path

import numpy as np
import pytest
import torch

from torchstack.config import KEEP, ConfigError, load_config
from torchstack.game.fse import (
    driver_best_response,
    driver_value,
    engaged_leader_utility,
    follower_stage,
    fse_dp,
    quantal_response,
)
from torchstack.game.scenario import build_tables
from torchstack.game.solver import leader_objective
from torchstack.learn.engagement import Engaged, answer_nll

LAM = 10.0
REFERENCE = Path(__file__).resolve().parents[1] / "data" / "leader_reference_engagement.npz"


def _instances(n=40, seed=0):
    gen = torch.Generator().manual_seed(seed)
    return -10 * torch.rand(n, 6, 6, generator=gen, dtype=torch.float64), \
        -10 * torch.rand(n, 6, 6, generator=gen, dtype=torch.float64)


def test_sigma_given_as_floats_0_and_1_is_todays_dp_bit_for_bit(paper_tables):
    """s fixed at sigma takes today's branches: the DP with sigma = (1.0, 0.0, ...) is the DP with the
    integers, every value, policy and answer identical."""
    t = paper_tables
    sigma = t.config.sigma
    a = fse_dp(t.next_state, t.leader_reward, t.driver_reward[2], t.terminal_reward, sigma, LAM, t.config.gamma,
               t.arrival_goal)
    b = fse_dp(t.next_state, t.leader_reward, t.driver_reward[2], t.terminal_reward, tuple(float(s) for s in sigma),
               LAM, t.config.gamma, t.arrival_goal)
    for f in ("leader_value", "driver_value", "leader_policy", "driver_response"):
        assert torch.equal(getattr(a, f), getattr(b, f)), f
    V1, Y1 = driver_best_response(t.next_state, t.driver_reward[2], t.terminal_reward, a.leader_policy, sigma, LAM,
                                  t.config.gamma, t.arrival_goal)
    V2, Y2 = driver_best_response(t.next_state, t.driver_reward[2], t.terminal_reward, a.leader_policy,
                                  tuple(map(float, sigma)), LAM, t.config.gamma, t.arrival_goal)
    assert torch.equal(V1, V2) and torch.equal(Y1, Y2)


def test_the_mixture_stage_is_the_mixture_of_both_branches():
    """Where she decides with probability s: her answer is s y(u) + (1 - s) e_keep at the leader's u, her
    value s (her value if she decides) + (1 - s) (her value of keep), the leader's the objective of the
    mixture at u; and as s -> 1 and s -> 0 the stage tends to the decide and keep branches."""
    A, B = _instances()
    s = 0.3
    vl, vf, u, y = follower_stage(A, B, s, LAM)
    yq = quantal_response(B, u, LAM)
    mix = s * yq + (1 - s) * torch.nn.functional.one_hot(torch.tensor(KEEP), 6).double()
    assert torch.allclose(y, mix, atol=1e-14) and torch.allclose(y.sum(-1), torch.ones(40), atol=1e-14)
    assert torch.allclose(vl, torch.einsum("na,nab,nb->n", u, A, mix), atol=1e-12)
    keep_value = torch.einsum("na,na->n", u, B[..., KEEP])
    assert torch.allclose(vf, s * driver_value(B, u, LAM) + (1 - s) * keep_value, atol=1e-12)
    for near, branch in ((1 - 1e-9, 1), (1e-9, 0)):
        got, want = follower_stage(A, B, near, LAM), follower_stage(A, B, branch, LAM)
        assert torch.allclose(got[0], want[0], atol=1e-6) and torch.allclose(got[1], want[1], atol=1e-6)
    with pytest.raises(ValueError, match="probability"):
        follower_stage(A, B, 1.5, LAM)


def test_the_mixture_subproblem_reaches_150_start_slsqp_on_400_reference_instances():
    """SPEC 17's leader subproblem max_u u^T A (s y(u) + (1 - s) e_keep), 200 random and 200 DP instances
    with s ~ U(0.02, 0.98) (benchmarks/leader_reference.py --engagement): the default solver is never
    short of 150-start SLSQP on the mixture objective itself (-1e-9) nor of the reference (-1e-4), and
    its value is the mixture objective at its strategy."""
    ref = np.load(REFERENCE)
    A, B = torch.from_numpy(ref["A"]).double(), torch.from_numpy(ref["B"]).double()
    s = torch.from_numpy(ref["s"])
    assert A.shape == (400, 6, 6) and float(s.min()) > 0 and float(s.max()) < 1
    vl = torch.empty(400, dtype=torch.float64)
    u = torch.empty(400, 6, dtype=torch.float64)
    for i in range(400):  # each instance with its own s
        vl[i], _, u[i], _ = follower_stage(A[i], B[i], float(s[i]), float(ref["lam"]))
    short = ref["slsqp"] - vl.numpy()
    assert short.max() <= 1e-9, f"instance {int(short.argmax())} short of SLSQP by {short.max():.3g}"
    assert (vl.numpy() - ref["reference"]).min() >= -1e-4
    objective = leader_objective(engaged_leader_utility(A, s[:, None, None]), B, u, float(ref["lam"]))
    assert torch.allclose(vl, objective, atol=1e-12, rtol=0)


def test_the_mixture_likelihood_and_its_gradient():
    """-log of her answer under s softmax(z) + (1 - s) e_keep, and its gradient in the logits of s and in
    z by central finite differences."""
    gen = torch.Generator().manual_seed(1)
    z = torch.randn(30, 6, generator=gen, dtype=torch.float64)
    b = torch.randint(6, (30,), generator=gen)
    b[:10] = KEEP
    action = torch.nn.functional.one_hot(b, 6).double()
    stage = torch.randint(5, (30,), generator=gen)
    rho = torch.randn(5, generator=gen, dtype=torch.float64)
    params = Engaged(torch.zeros(6, dtype=torch.float64), rho)
    s = torch.sigmoid(rho)[stage]
    p = s[:, None] * torch.softmax(z, -1) + (1 - s[:, None]) * torch.nn.functional.one_hot(torch.tensor(KEEP), 6)
    assert torch.allclose(answer_nll(z, action, params, stage), -torch.log((p * action).sum(-1)), atol=1e-12)
    assert torch.equal(answer_nll(z, action, torch.zeros(6), stage),
                       -(action * torch.log_softmax(z, -1)).sum(-1))  # no engagement: today's cross-entropy

    def loss(r, zz):
        return answer_nll(zz, action, Engaged(params.core, r), stage).sum()
    g_rho, g_z = torch.func.grad(loss, argnums=(0, 1))(rho, z)
    eps = 1e-6
    for i in range(5):
        e = torch.zeros(5, dtype=torch.float64)
        e[i] = eps
        assert abs(float(g_rho[i]) - float((loss(rho + e, z) - loss(rho - e, z)) / (2 * eps))) < 1e-6
    e = torch.zeros_like(z)
    e[3, 2] = eps
    assert abs(float(g_z[3, 2]) - float((loss(rho, z + e) - loss(rho, z - e)) / (2 * eps))) < 1e-6


def test_learned_engagement_is_refused_for_the_tabular_model_and_validated():
    with pytest.raises(ConfigError, match="needs a structured driver model"):
        load_config(None, ["train.model=tabular", "train.engagement=learned"])
    with pytest.raises(ConfigError, match="train.engagement_init"):
        load_config(None, ["train.engagement=learned", "train.engagement_init=1.0"])
    with pytest.raises(ConfigError, match="train.engagement"):
        load_config(None, ["train.engagement=sometimes"])


@pytest.mark.slow  # 10-30 s: two commands end to end
def test_train_and_adapt_learn_her_engagement_and_the_adapted_checkpoint_keeps_it(tmp_path):
    """train.py with train.engagement = "learned" on configs/attention.toml, then adapt.py: it prints s_t
    beside her sigma, and the adapted checkpoint holds ``engagement [T]``, read back as the parameters
    it was saved from (bit for bit through its logits); a damaged engagement is refused in one line."""
    from test_cli import TINY, run

    from torchstack.checkpoint import CheckpointError, load_checkpoint, save_atomic
    root = Path(__file__).resolve().parents[2]
    conf = ["--config", root / "configs" / "attention.toml", "--set", "train.engagement=learned"]
    r = run("train.py", "--iters", 4, "--ckpt", tmp_path / "meta.pt", "--logdir", tmp_path / "runs",
            "--data-dir", tmp_path / "data", "--no-progress", *conf, *TINY)
    assert r.returncode == 0, r.stderr
    r = run("adapt.py", "--type", 3, "--ckpt", tmp_path / "meta.pt", "--out", tmp_path / "out", "--data-dir",
            tmp_path / "data", "--iters", 3)
    assert r.returncode == 0, r.stderr
    assert "engagement s_t (adapted; her sigma; meta): t0 " in r.stdout and "t4 " in r.stdout
    path = next((tmp_path / "out").glob("*.type3.adapted.pt"))
    raw = torch.load(path, weights_only=True)
    assert raw["engagement"].shape == (5,) and bool(((raw["engagement"] > 0) & (raw["engagement"] < 1)).all())
    ck = load_checkpoint(str(path))
    assert isinstance(ck["params"], Engaged) and torch.equal(ck["params"].logit, raw["engagement_logit"])
    assert torch.allclose(torch.sigmoid(ck["params"].logit), raw["engagement"], atol=0, rtol=0)
    raw["engagement"] = torch.tensor([0.5, 1.0, 0.2, 0.1, 0.3])
    save_atomic(raw, str(tmp_path / "bad.pt"))
    with pytest.raises(CheckpointError, match="no valid engagement"):
        load_checkpoint(str(tmp_path / "bad.pt"))


def _attention(*extra):
    root = Path(__file__).resolve().parents[2]
    return load_config(root / "configs" / "attention.toml",
                       ["train.engagement=learned", "train.trees_per_type=40", "adapt.held_out_trees=10",
                        "train.checkpoint_every=0", *extra])


@pytest.mark.slow  # 20-50 s: three adaptations of 10 iterations
def test_adaptation_moves_her_engagement_toward_her_sigma_at_every_stage(tmp_path):
    """From the initial s_t = 0.5, Alg. 3 on a driver's trees raises s_t where she decides and lowers it
    where she plays keep whatever the leader does, for the attentive, the paper's and the distracted
    driver; every stage's rows count (her keep rows at a stage of sigma 0 are data now)."""
    from torchstack.learn.adaptation import adapt_parameters
    from torchstack.learn.features import rows_of, stage_values
    from torchstack.learn.models import model_of
    from torchstack.training import fresh_state, load_or_generate_data, training_pool
    cfg = _attention("adapt.iterations=10")
    tables = build_tables(cfg.scenario)
    records, _, _ = load_or_generate_data(cfg, tables, str(tmp_path / "data"))
    model = model_of(cfg, tables)
    p0 = fresh_state(cfg, tables).params
    assert torch.allclose(model.engagement(p0), torch.full((5,), 0.5, dtype=torch.float64))
    pool = training_pool(cfg, records)
    VF = stage_values(tables, model.utility(p0), sigma=model.sigma(p0))
    assert sorted(VF) == [0, 1, 2, 3, 4]
    _, count, _ = rows_of(model.features, tables, [pool.of_type(2)], VF)
    assert int(count[0]) == len(pool.of_type(2))  # every row, the stages of sigma 0 included
    for k in range(3):
        p = adapt_parameters(model, p0, pool.of_type(k), cfg.adapt, torch.Generator().manual_seed(0))
        s_hat, sigma = model.engagement(p), cfg.scenario.driver_sigma(k)
        for t, (a, b) in enumerate(zip(s_hat.tolist(), sigma)):
            assert (a > 0.5) if b else (a < 0.5), (k, t, s_hat.tolist(), sigma)


def test_a_run_that_learns_her_engagement_resumes_bit_for_bit(tmp_path):
    from torchstack.checkpoint import load_checkpoint
    from torchstack.training import fresh_state, load_or_generate_data, state_from_checkpoint, train
    cfg = _attention("train.features_iterations=4")
    tables = build_tables(cfg.scenario)
    records, _, _ = load_or_generate_data(cfg, tables, str(tmp_path / "data"))
    straight = train(cfg, tables, records, fresh_state(cfg, tables), str(tmp_path / "a.pt"), progress=False)
    train(cfg, tables, records, fresh_state(cfg, tables), str(tmp_path / "b.pt"), progress=False, stop_after=2)
    resumed = train(cfg, tables, records, state_from_checkpoint(load_checkpoint(str(tmp_path / "b.pt")), "cpu"),
                    str(tmp_path / "b.pt"), progress=False)
    assert isinstance(straight.params, Engaged) and isinstance(resumed.params, Engaged)
    assert torch.equal(straight.params.logit, resumed.params.logit)
    assert all(torch.equal(a, b) for a, b in zip(straight.params.core, resumed.params.core))
    assert not torch.equal(straight.params.logit, fresh_state(cfg, tables).params.logit)  # it moved


# --------------------------------------------------------------------------- learning her engagement from her drives


def _engaged_model(*sets):
    """The residual model that learns her engagement on the paper's road, and a parameter set of it."""
    from torchstack.learn.models import model_of
    cfg = load_config(None, ["train.engagement=learned", *sets])
    tables = build_tables(cfg.scenario)
    model = model_of(cfg, tables)
    gen = torch.Generator().manual_seed(3)
    r = 0.3 * torch.randn(tables.leader_reward.shape, generator=gen, dtype=torch.float64)
    w = torch.tensor([1.4, 0.6, 0.8, 1.1, 0.5, 0.7], dtype=torch.float64)
    return cfg, tables, model, model.project(Engaged((w, r), torch.tensor([0.8, -0.4, 1.2, 0.3, -1.0])))


def test_the_fisher_information_of_the_mixture_is_the_expected_outer_product_of_its_score():
    """F(v) of her answer at stage 0 where she decides with probability s_0 (v = w, log lambda, rho_0) equals
    sum_b p_b (d log p_b / dv)(d log p_b / dv)^T with the score by autograd of the mixture likelihood; its (w,
    log lambda) block is what the information criterion takes; at s_0 = 1 it is the softmax's J^T (diag y - y y^T) J."""
    from torchstack.learn.rows import fisher
    _, tables, model, params = _engaged_model()
    gen = torch.Generator().manual_seed(5)
    N, (mL, mF) = 7, tables.next_state.shape[1:]
    states = torch.randint(tables.num_states, (N,), generator=gen)
    cont = torch.randn(N, mL, mF, generator=gen, dtype=torch.float64)
    U = torch.softmax(3 * torch.randn(N, mL, generator=gen, dtype=torch.float64), -1)
    log_lam = torch.tensor(0.7, dtype=torch.float64)

    def logp(v, n, b):  # log p(b) of row n as a function of v = (w, log lambda, rho_0)
        p = Engaged((v[:6], params.core[1]), torch.cat([v[7:], params.logit[1:]]))
        z = torch.exp(v[6]) * U[n] @ (model.utility_at(p, states[n:n + 1])[0] + cont[n])
        return -answer_nll(z, torch.nn.functional.one_hot(torch.tensor(b), mF).double(), p, torch.tensor(0))
    v = torch.cat([params.core[0], log_lam[None], params.logit[:1]])
    F = fisher(model, (params, log_lam), states, cont, U, True, with_engagement=True)
    assert F.shape == (N, 8, 8)
    for n in range(N):
        want = torch.zeros(8, 8, dtype=torch.float64)
        for b in range(mF):
            score = torch.func.grad(logp)(v, n, b)
            want += torch.exp(logp(v, n, b)) * torch.outer(score, score)
        assert torch.allclose(F[n], want, rtol=1e-9, atol=1e-12), n
    block = fisher(model, (params, log_lam), states, cont, U, True)
    assert torch.allclose(block, F[:, :7, :7], rtol=1e-12, atol=1e-14)
    sure = params._replace(logit=torch.full_like(params.logit, 40.0))  # s = 1 - 4e-18
    assert torch.allclose(fisher(model, (sure, log_lam), states, cont, U, True),
                          fisher(model, (params.core, log_lam), states, cont, U, True), rtol=1e-9, atol=1e-12)


def test_online_adaptation_learns_her_engagement_at_the_stage_her_rows_answer():
    """An online assistant of a model that learns her engagement (SPEC 17, SPEC 12): over two drives from the same
    meta parameters the driver who always decides raises s_0 and the driver who never does (all keep) lowers it,
    each to the maximum of her posterior in (w, rho_0); s_1..s_4 stay the meta model's (her rows answer stage 0
    alone); the assistant plans with the adapted s_t."""
    import dataclasses

    from torchstack.drive.online.assistant import OnlineAssistant
    from torchstack.drive.planning.plans import plan_of
    from torchstack.learn.rows import adapt_online, online_loss, online_vector, project_theta, with_online_vector
    cfg, _, model, p = _engaged_model()
    sc = cfg.scenario
    asleep = dataclasses.replace(sc.driver_types[2], name="asleep", sigma=(0, 0, 0, 0, 0))
    sc = dataclasses.replace(sc, driver_types=(*sc.driver_types, asleep), type_probs=(1 / 6,) * 6)
    tables = build_tables(sc)
    model = type(model)(tables, cfg.train)
    s_meta = model.engagement(p)
    s0 = {}
    for k in (2, 5):  # type 3 (sigma 1 0 0 1 0) and the asleep driver
        a = OnlineAssistant(tables, model, p, cfg.online, cfg.adapt, cfg.plan)
        for _ in range(2):
            a.drive(k, 0)
        s_hat = model.engagement(a.params)
        assert torch.equal(s_hat[1:], s_meta[1:]), k
        s0[k] = float(s_hat[0])
        rows = a.rows_now()
        if k == 5:
            assert bool((rows[4].argmax(-1) == KEEP).all()) and len(a.rows) >= 6

        fit = adapt_online(model, tables, a.theta_meta, rows, 60, cfg.online.prior, start=a.theta, tol=1e-9)
        assert abs(float(model.engagement(fit[0])[0]) - float(s_hat[0])) < 0.05  # the drive's 3 steps a row: near it

        def loss(v):
            return float(online_loss(model, tables, with_online_vector(model, fit, v, False), *rows,
                                     anchor=a.theta_meta, prior=cfg.online.prior))
        v = online_vector(model, fit, False)
        assert v.shape == (7,)
        here = loss(v)
        for i in range(7):  # a minimum in every direction of v that stays in its range
            for h in (1e-3, -1e-3):
                e = torch.zeros(7, dtype=torch.float64)
                e[i] = h
                inside = torch.equal(online_vector(model, project_theta(model, with_online_vector(model, fit, v + e,
                                                                                              False)), False), v + e)
                assert not inside or loss(v + e) >= here - 1e-9, (k, i, h)
        policy = a.plan(0)[0]
        want = plan_of(tables, model.utility(a.params).detach(), a.lam_hat, a.options, a.parallel,
                       cfg.plan.terminal_value, cfg.plan.terminal_stages, sigma=model.sigma(a.params),
                       allowed=a.allowed(0))[0]
        assert torch.equal(policy, want)
    assert s0[2] > float(s_meta[0]) + 0.05 and s0[5] < float(s_meta[0]) - 0.3, (s0, s_meta)


def test_profiles_and_recordings_keep_her_learned_engagement(tmp_path):
    """An online assistant whose model learns her engagement: its profile and its drive recording read back the
    parameters with the logits of s_t, bit for bit (a fixed model refuses the profile in one line), and the
    digest of a meta model tells its engagement apart."""
    from torchstack.checkpoint import CheckpointError, load_profile, save_profile
    from torchstack.drive.online.assistant import OnlineAssistant
    from torchstack.drive.pilot.person import params_digest, twin_recording
    from torchstack.drive.pilot.recording import Recording
    from torchstack.learn.models import model_of
    cfg, tables, model, p = _engaged_model()
    a = OnlineAssistant(tables, model, p, cfg.online, cfg.adapt, cfg.plan)
    rec = twin_recording(a, 2, [0], 1, torch.Generator().manual_seed(0), max_steps=4)
    save_profile(str(tmp_path / "her.pt"), a, driver_type=2)

    def same(x, y):
        return isinstance(x, Engaged) and torch.equal(x.logit, y.logit) and \
            all(torch.equal(u, v) for u, v in zip(x.core, y.core))
    assert same(load_profile(str(tmp_path / "her.pt"), model, tables)["theta"][0], a.params)
    back = Recording.from_payload(rec.payload("test"), tables)
    assert back.engaged and same(back.assistant_state()["theta"][0], a.params)
    assert not torch.equal(a.params.logit, p.logit)  # her rows moved s_0
    fixed = model_of(load_config(None), tables)
    with pytest.raises(CheckpointError, match="engagement learned"):
        load_profile(str(tmp_path / "her.pt"), fixed, tables)
    assert params_digest("residual", p) != params_digest("residual", p.core)


def test_an_unsafe_keep_rules_out_a_mix_where_she_may_not_decide():
    """safe(): keep is unsafe under the action the mix may play and 10 below her best answer; at margin 5 the mix
    is safe where she always decides, and not where she decides with probability 0.6 (she keeps otherwise)."""
    from torchstack.drive.online.information import leader_play, safe
    B = torch.zeros(6, 6, dtype=torch.float64)
    B[:, KEEP] = -10.0
    unsafe = torch.zeros(6, 6, dtype=torch.bool)
    unsafe[1, KEEP] = True
    U = torch.tensor([[1.0, 0, 0, 0, 0, 0], [0.75, 0.25, 0, 0, 0, 0]], dtype=torch.float64)
    pi = leader_play(U, "sample")  # the mix may play action 1
    assert safe(B, U, pi, unsafe, 5.0).tolist() == [True, True]
    assert safe(B, U, pi, unsafe, 5.0, engagement=0.6).tolist() == [True, False]
    assert safe(B, U, leader_play(U, "argmax"), unsafe, 5.0, engagement=0.6).tolist() == [True, True]
